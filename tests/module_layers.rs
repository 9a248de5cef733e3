//! The layering the architecture promises, read off the sources: no import
//! circle between the crate's top-level modules, nothing below the service
//! imports from it, and the repository cites only documents it holds.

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
    assert!(graph.contains_key("service") && graph.contains_key("session"), "{graph:?}");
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
    for lower in ["session", "store", "detector", "tracker", "geometry", "motion", "eval", "sim", "io", "progress"] {
        let used = graph.get(lower).unwrap_or_else(|| panic!("no module {lower}"));
        for upper in ["service", "client", "commands"] {
            assert!(!used.contains(upper), "{lower} imports {upper}: {used:?}");
        }
    }
}

#[test]
fn the_repository_cites_only_what_it_holds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![root.join("README.md"), root.join("proto/cylindtrack/v1/tracking.proto")];
    rust_files(&root.join("src"), &mut files);
    for entry in std::fs::read_dir(root.join("docs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            files.push(path);
        }
    }
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        assert!(
            !text.contains("../shared") && !text.contains("SPEC."),
            "{} cites outside the repository",
            file.display()
        );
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
