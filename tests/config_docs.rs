//! docs/configuration.md against the binary: every key `serve
//! --print-config` prints is documented in its section with the default it
//! prints, and every documented key exists (a `(unset)` default is a key the
//! binary leaves out).

use std::collections::BTreeMap;

/// Keys whose default is the machine's, documented in words.
const MACHINE_DEFAULTS: &[&str] = &["detector.threads"];

/// `section.key` -> the default as TOML writes it, from the printed file.
fn printed_defaults() -> BTreeMap<String, String> {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_cylindtrack"));
    command.args(["serve", "--print-config"]).current_dir(env!("CARGO_MANIFEST_DIR"));
    for (name, _) in std::env::vars() {
        if name.starts_with("CYLINDTRACK") {
            command.env_remove(name);
        }
    }
    let out = command.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table: toml::Table = String::from_utf8(out.stdout).unwrap().parse().unwrap();
    let mut flat = BTreeMap::new();
    for (key, value) in table {
        match value {
            toml::Value::Table(section) => {
                for (inner, value) in section {
                    match value {
                        // A sub-section (`[fleet.fuser]`) has a heading of its own.
                        toml::Value::Table(sub) if !sub.is_empty() => {
                            for (leaf, value) in sub {
                                flat.insert(format!("{key}.{inner}.{leaf}"), render(&value));
                            }
                        }
                        value => {
                            flat.insert(format!("{key}.{inner}"), render(&value));
                        }
                    }
                }
            }
            value => {
                flat.insert(key, render(&value));
            }
        }
    }
    flat
}

fn render(value: &toml::Value) -> String {
    match value {
        toml::Value::Table(t) if t.is_empty() => "{}".to_string(),
        other => other.to_string(),
    }
}

/// `section.key` -> the Default column, from the tables under each
/// `## [section]` (or `## Top level`) heading.
fn documented_defaults() -> BTreeMap<String, String> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/configuration.md")).unwrap();
    let mut section: Option<String> = None;
    let mut in_settings_table = false;
    let mut found = BTreeMap::new();
    for line in text.lines() {
        // Only `Key | Default | Meaning` tables list settings (others list
        // the fields of an entry, such as one API key).
        if line.starts_with("| Key | Default |") {
            in_settings_table = true;
            continue;
        }
        if !line.starts_with('|') {
            in_settings_table = false;
        }
        if let Some(heading) = line.strip_prefix("## ") {
            section = if heading == "Top level" {
                Some(String::new())
            } else {
                heading.strip_prefix('[').and_then(|h| h.strip_suffix(']')).map(str::to_string)
            };
            continue;
        }
        let Some(section) = section.as_ref().filter(|_| in_settings_table) else { continue };
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        if cells.len() < 4 || !cells[1].starts_with('`') {
            continue;
        }
        let key = cells[1].trim_matches('`');
        let full = if section.is_empty() { key.to_string() } else { format!("{section}.{key}") };
        let default = cells[2];
        let default = default.strip_prefix('`').and_then(|d| d.strip_suffix('`')).unwrap_or(default);
        assert!(found.insert(full.clone(), default.to_string()).is_none(), "{full} is documented twice");
    }
    found
}

#[test]
fn every_setting_is_documented_with_the_default_the_binary_prints() {
    let printed = printed_defaults();
    let documented = documented_defaults();
    assert!(printed.len() > 60 && printed.contains_key("limits.max_sessions"), "{printed:?}");
    for (key, value) in &printed {
        let doc = documented.get(key).unwrap_or_else(|| panic!("{key} = {value} is not in docs/configuration.md"));
        if MACHINE_DEFAULTS.contains(&key.as_str()) {
            continue;
        }
        assert_eq!(doc, value, "docs/configuration.md gives {key} the default {doc}; the binary prints {value}");
    }
    for (key, doc) in &documented {
        if !printed.contains_key(key) {
            assert_eq!(
                doc, "(unset)",
                "docs/configuration.md documents {key} = {doc}, which the binary does not print"
            );
        }
    }
    let cores = std::thread::available_parallelism().unwrap().get().to_string();
    assert_eq!(printed["detector.threads"], cores, "detector.threads defaults to the number of cores");
}
