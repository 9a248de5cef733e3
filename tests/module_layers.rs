//! The layering the architecture promises, read off the sources, where Cargo
//! cannot see it: the crates under `crates/` cannot import the service
//! because Cargo will not let them, but inside this package only the text
//! says who uses whom. No file imports a file that imports it back (directly
//! or through others), nothing below the service imports from it, and the
//! repository cites only documents it holds.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Top-level module -> the top-level modules its files name as `crate::x`.
fn imports() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for file in files {
        let relative = file.strip_prefix(&src).unwrap();
        let top =
            relative.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
        if top == "main" || top == "lib" {
            continue;
        }
        let text = std::fs::read_to_string(&file).unwrap();
        let used = graph.entry(top.clone()).or_default();
        let mut rest = text.as_str();
        while let Some(at) = rest.find("crate::") {
            rest = &rest[at + "crate::".len()..];
            let name: String = rest.chars().take_while(|c| c.is_ascii_lowercase() || *c == '_').collect();
            if !name.is_empty() && name != top {
                used.insert(name);
            }
        }
    }
    graph
}

#[test]
fn top_level_modules_form_no_circle() {
    let graph = imports();
    assert!(graph.contains_key("service") && graph.contains_key("commands"), "{graph:?}");
    // Depth-first search for a back edge, reporting the circle it closes.
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) {
        if done.contains(node) {
            return;
        }
        if let Some(start) = path.iter().position(|n| n == node) {
            panic!("import circle: {} -> {node}", path[start..].join(" -> "));
        }
        path.push(node.to_string());
        for next in graph.get(node).into_iter().flatten() {
            visit(next, graph, path, done);
        }
        path.pop();
        done.insert(node.to_string());
    }
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        visit(node, &graph, &mut Vec::new(), &mut done);
    }
}

#[test]
fn nothing_below_the_service_imports_from_it() {
    let graph = imports();
    for lower in ["progress", "error"] {
        let used = graph.get(lower).unwrap_or_else(|| panic!("no module {lower}"));
        for upper in ["service", "client", "commands"] {
            assert!(!used.contains(upper), "{lower} imports {upper}: {used:?}");
        }
    }
}

/// A file's module path (`src/service/wire/json.rs` -> `service::wire::json`;
/// `mod.rs` and `lib.rs` stand for their directory).
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let mut parts: Vec<String> =
        file.strip_prefix(src).unwrap().with_extension("").iter().map(|c| c.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts
}

/// The text with comments and string literals blanked out (same length,
/// so that offsets still line up), for a scan that reads only code.
fn code_only(text: &str) -> String {
    let bytes = text.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i..].starts_with(b"//") {
            while i < bytes.len() && bytes[i] != b'\n' {
                out.push(b' ');
                i += 1;
            }
        } else if bytes[i] == b'"' && !(i > 0 && bytes[i - 1] == b'\'') {
            out.push(b' ');
            i += 1;
            while i < bytes.len() && bytes[i] != b'"' {
                let skip = if bytes[i] == b'\\' { 2 } else { 1 };
                for _ in 0..skip.min(bytes.len() - i) {
                    out.push(if bytes[i] == b'\n' { b'\n' } else { b' ' });
                    i += 1;
                }
            }
            out.push(b' ');
            i += 1;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn is_ident(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

/// The paths a `use` tree names, from just after `use ` (groups expanded:
/// `a::{b, c::d}` gives `a::b` and `a::c::d`).
fn use_paths(text: &str, mut at: usize, prefix: &[String], out: &mut Vec<Vec<String>>) -> usize {
    let b = text.as_bytes();
    let mut path = prefix.to_vec();
    loop {
        while at < b.len() && (b[at] as char).is_whitespace() {
            at += 1;
        }
        if at < b.len() && b[at] == b'{' {
            at += 1;
            loop {
                while at < b.len() && ((b[at] as char).is_whitespace() || b[at] == b',') {
                    at += 1;
                }
                if at >= b.len() || b[at] == b'}' {
                    return at + 1;
                }
                at = use_paths(text, at, &path, out);
            }
        }
        let start = at;
        while at < b.len() && (is_ident(b[at] as char) || b[at] == b'*') {
            at += 1;
        }
        if start == at {
            return at;
        }
        path.push(text[start..at].to_string());
        if text[at..].starts_with("::") {
            at += 2;
            continue;
        }
        out.push(path);
        return at;
    }
}

struct Sources {
    /// Module path -> its code (comments and strings blanked).
    code: BTreeMap<Vec<String>, String>,
}

impl Sources {
    fn read() -> Self {
        let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        let code = files
            .iter()
            .filter(|f| f.file_name().unwrap() != "main.rs")
            .map(|f| (module_of(&src, f), code_only(&std::fs::read_to_string(f).unwrap())))
            .collect();
        Self { code }
    }

    /// What a module re-exports: name -> the path it names.
    fn reexports(&self, module: &[String]) -> BTreeMap<String, Vec<String>> {
        let mut found = BTreeMap::new();
        let Some(code) = self.code.get(module) else { return found };
        let mut rest = 0;
        while let Some(at) = code[rest..].find("pub use ").or_else(|| code[rest..].find("pub(crate) use ")) {
            let start = rest + at + code[rest + at..].find("use ").unwrap() + 4;
            let mut paths = Vec::new();
            rest = use_paths(code, start, &[], &mut paths).max(start + 1);
            for path in paths {
                found.insert(path.last().unwrap().clone(), path);
            }
        }
        found
    }

    /// The file a path used in `module` lands in: the deepest module it
    /// names, followed through re-exports; `None` outside this package.
    fn resolve(&self, module: &[String], path: &[String], hops: usize) -> Option<Vec<String>> {
        let (mut at, rest): (Vec<String>, &[String]) = match path.first().map(String::as_str) {
            Some("crate") => (Vec::new(), &path[1..]),
            Some("super") => {
                let ups = path.iter().take_while(|s| *s == "super").count();
                (module[..module.len().saturating_sub(ups)].to_vec(), &path[ups..])
            }
            Some("self") => (module.to_vec(), &path[1..]),
            Some(first) if self.code.contains_key(&[module, &[first.to_string()]].concat()) => (module.to_vec(), path),
            _ => return None,
        };
        for segment in rest {
            let child = [at.as_slice(), std::slice::from_ref(segment)].concat();
            if self.code.contains_key(&child) {
                at = child;
                continue;
            }
            if hops < 8
                && let Some(target) = self.reexports(&at).get(segment)
                && let Some(file) = self.resolve(&at, target, hops + 1)
            {
                return Some(file);
            }
            break;
        }
        Some(at)
    }

    /// File -> the files it imports (`use` trees and inline `crate::`,
    /// `super::` paths; inline `mod` blocks such as tests count for their
    /// file, with `super` read from inside them).
    fn file_graph(&self) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
        let mut graph = BTreeMap::new();
        for (module, code) in &self.code {
            let depth = inline_module_depth(code);
            let mut used = BTreeSet::new();
            let mut add = |at: usize, mut path: Vec<String>| {
                let mut inner = depth[at];
                while inner > 0 && path.first().is_some_and(|s| s == "super") {
                    path.remove(0);
                    inner -= 1;
                }
                if path.is_empty() || (inner > 0 && path[0] != "crate") {
                    return;
                }
                if let Some(file) = self.resolve(module, &path, 0)
                    && &file != module
                {
                    used.insert(file);
                }
            };
            for (at, _) in code.match_indices("use ") {
                if at > 0 && is_ident(code[..at].chars().next_back().unwrap()) {
                    continue;
                }
                let mut paths = Vec::new();
                use_paths(code, at + 4, &[], &mut paths);
                for path in paths {
                    add(at, path);
                }
            }
            for start in ["crate::", "super::"] {
                for (at, _) in code.match_indices(start) {
                    if at > 0 && is_ident(code[..at].chars().next_back().unwrap()) {
                        continue;
                    }
                    let tail: String = code[at..].chars().take_while(|c| is_ident(*c) || *c == ':').collect();
                    add(at, tail.split("::").filter(|s| !s.is_empty()).map(String::from).collect());
                }
            }
            graph.insert(module.clone(), used);
        }
        graph
    }
}

/// For each byte of a file, how many inline `mod name { ... }` blocks it is in.
fn inline_module_depth(code: &str) -> Vec<usize> {
    let mut depth = vec![0; code.len() + 1];
    let b = code.as_bytes();
    for (at, _) in code.match_indices("mod ") {
        if at > 0 && is_ident(b[at - 1] as char) {
            continue;
        }
        let name_end = at + 4 + code[at + 4..].chars().take_while(|c| is_ident(*c)).count();
        let open = name_end + code[name_end..].chars().take_while(|c| c.is_whitespace()).count();
        if b.get(open) != Some(&b'{') {
            continue;
        }
        let (mut level, mut i) = (1, open + 1);
        while level > 0 && i < b.len() {
            match b[i] {
                b'{' => level += 1,
                b'}' => level -= 1,
                _ => {}
            }
            i += 1;
        }
        for d in &mut depth[open + 1..i] {
            *d += 1;
        }
    }
    depth
}

#[test]
fn no_file_imports_a_file_that_imports_it_back() {
    let sources = Sources::read();
    let graph = sources.file_graph();
    let name = |m: &Vec<String>| if m.is_empty() { "lib".to_string() } else { m.join("/") };
    // The scan sees what it must: these edges exist today.
    let service = |f: &str| vec!["service".to_string(), f.to_string()];
    assert!(graph[&service("frames")].contains(&service("sessions")), "{:?}", graph[&service("frames")]);
    assert!(graph[&service("http")].contains(&vec!["service".into(), "wire".into(), "errors".into()]));
    fn visit(
        node: &Vec<String>,
        graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        path: &mut Vec<Vec<String>>,
        done: &mut BTreeSet<Vec<String>>,
        name: &dyn Fn(&Vec<String>) -> String,
    ) {
        if done.contains(node) {
            return;
        }
        if let Some(start) = path.iter().position(|n| n == node) {
            let circle: Vec<String> = path[start..].iter().chain([node]).map(name).collect();
            panic!("import circle between files: {}", circle.join(" -> "));
        }
        path.push(node.clone());
        for next in graph.get(node).into_iter().flatten() {
            visit(next, graph, path, done, name);
        }
        path.pop();
        done.insert(node.clone());
    }
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        visit(node, &graph, &mut Vec::new(), &mut done, &name);
    }
}

#[test]
fn the_file_scan_finds_a_circle_through_a_reexport() {
    // The same scan on a made-up package: `a` re-exports `b::Thing`, and
    // `b` uses `super::Other`, defined in `a` itself.
    let code = |t: &str| code_only(t);
    let sources = Sources {
        code: BTreeMap::from([
            (vec![], code("pub mod a;")),
            (vec!["a".into()], code("mod b;\npub use b::Thing;\npub struct Other;")),
            (vec!["a".into(), "b".into()], code("use super::Other; // \"crate::x\"\npub struct Thing(Other);")),
        ]),
    };
    let graph = sources.file_graph();
    assert!(graph[&vec!["a".to_string()]].contains(&vec!["a".to_string(), "b".to_string()]), "{graph:?}");
    assert!(graph[&vec!["a".to_string(), "b".to_string()]].contains(&vec!["a".to_string()]), "{graph:?}");
}

#[test]
fn the_repository_cites_only_what_it_holds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![
        root.join("README.md"),
        root.join("CONTRIBUTING.md"),
        root.join("proto/cylindtrack/v1/tracking.proto"),
        root.join("bindings/python/README.md"),
    ];
    for code in ["src", "crates", "tests", "benches", "bindings"] {
        rust_files(&root.join(code), &mut files);
    }
    for entry in std::fs::read_dir(root.join("docs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            files.push(path);
        }
    }
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        // The product cites docs/method.md §N, never how it was built.
        let outside = ["../shared", "SPEC.", "SPEC §", "the issue", "issue's", "tables/"];
        if file.file_name().is_some_and(|n| n != "module_layers.rs") {
            for phrase in outside {
                assert!(!text.contains(phrase), "{} cites outside the repository ({phrase:?})", file.display());
            }
            for digit in '0'..='9' {
                assert!(!text.contains(&format!("SPEC {digit}")), "{} cites SPEC {digit}", file.display());
            }
        }
        let mut rest = text.as_str();
        while let Some(at) = rest.find("docs/") {
            rest = &rest[at..];
            let cited: String = rest.chars().take_while(|c| c.is_ascii_alphanumeric() || "/_.-".contains(*c)).collect();
            let cited = cited.trim_end_matches('.');
            if cited.ends_with(".md") {
                assert!(root.join(cited).is_file(), "{} cites {cited}, which is not in the repository", file.display());
            }
            rest = &rest[5..];
        }
    }
}

#[test]
fn the_tracker_crate_links_nothing_async_networked_or_io() {
    let crates = normal_dependencies("cylindtrack-core");
    assert!(crates.contains("cylindtrack-core") && crates.contains("nalgebra"), "{crates:?}");
    assert!(crates.len() <= 15, "cylindtrack-core pulls in {} crates: {crates:?}", crates.len());
    for heavy in HEAVY.iter().chain(&["serde_json"]) {
        assert!(!crates.contains(*heavy), "cylindtrack-core depends on {heavy}");
    }
}

/// What the service needs and a library user must not be made to link.
const HEAVY: &[&str] = &["tokio", "tonic", "axum", "sqlx", "ort", "prometheus", "hyper", "async-nats", "plotters"];

/// The evaluator is what the Python bindings link beside the tracker: the
/// same bar, files being its business.
#[test]
fn the_evaluator_crate_links_the_tracker_and_nothing_of_the_service() {
    let crates = normal_dependencies("cylindtrack-eval");
    assert!(crates.contains("cylindtrack-core") && crates.contains("rust-ini"), "{crates:?}");
    assert!(!crates.contains("cylindtrack"), "cylindtrack-eval depends on the service: {crates:?}");
    for heavy in HEAVY {
        assert!(!crates.contains(*heavy), "cylindtrack-eval depends on {heavy}");
    }
}

/// The Python extension links the two crates above and PyO3, never the
/// service (a wheel with tonic, sqlx and ort in it would be the service).
#[test]
fn the_python_extension_links_no_part_of_the_service() {
    let crates = normal_dependencies("cylindtrack-python");
    assert!(crates.contains("cylindtrack-core") && crates.contains("cylindtrack-eval"), "{crates:?}");
    assert!(crates.contains("pyo3") && !crates.contains("cylindtrack"), "{crates:?}");
    for heavy in HEAVY {
        assert!(!crates.contains(*heavy), "cylindtrack-python depends on {heavy}");
    }
}

/// The API crate is what a Rust client links for the messages: a gRPC
/// client needs tonic (and so tokio and hyper), never the store, the
/// detector, the HTTP server or the bus.
#[test]
fn the_api_crate_links_the_messages_and_none_of_the_services_machinery() {
    let crates = normal_dependencies("cylindtrack-api");
    assert!(crates.contains("cylindtrack-core") && crates.contains("prost"), "{crates:?}");
    assert!(!crates.contains("cylindtrack") && !crates.contains("cylindtrack-eval"), "{crates:?}");
    for heavy in ["sqlx", "ort", "axum", "async-nats", "prometheus", "plotters", "image", "rustls"] {
        assert!(!crates.contains(heavy), "cylindtrack-api depends on {heavy}");
    }
}

/// The simulator, the detector and the store are libraries below the
/// service: no door or bus in them (the detector's pool and the store's
/// writer do use tokio and prometheus's metric types, which they hand out).
#[test]
fn the_simulator_the_detector_and_the_store_link_none_of_the_doors() {
    for package in ["cylindtrack-sim", "cylindtrack-detector", "cylindtrack-store"] {
        let crates = normal_dependencies(package);
        assert!(crates.contains("cylindtrack-core") && !crates.contains("cylindtrack"), "{package}: {crates:?}");
        for heavy in ["tonic", "axum", "hyper", "async-nats", "rustls"] {
            assert!(!crates.contains(heavy), "{package} depends on {heavy}");
        }
        let database = package == "cylindtrack-store";
        assert_eq!(crates.contains("sqlx"), database, "{package} and sqlx");
    }
    assert!(!normal_dependencies("cylindtrack-sim").contains("ort"), "the simulator links ONNX Runtime");
}

/// The crates `package` links (its normal dependencies, itself included).
fn normal_dependencies(package: &str) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args(["tree", "--offline", "-p", package, "-e", "normal", "--prefix", "none"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .map(str::to_string)
        .collect()
}
