//! Docker cannot run here, so the deployment files are checked for what can
//! be checked without it: every YAML parses and says what it must, the
//! ConfigMap's TOML is a valid service configuration, and the Dockerfile
//! builds with the README's setup step and starts the binary with flags it has.

use std::path::{Path, PathBuf};
use yaml_rust2::{Yaml, YamlLoader};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn docs(path: &Path) -> Vec<Yaml> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    YamlLoader::load_from_str(&text).unwrap_or_else(|e| panic!("{} does not parse: {e}", path.display()))
}

fn yaml_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            yaml_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "yaml" || e == "yml") {
            out.push(p);
        }
    }
}

#[test]
fn every_yaml_under_docker_parses() {
    let mut files = Vec::new();
    yaml_files(&root().join("docker"), &mut files);
    assert!(files.len() >= 6, "{files:?}");
    for f in &files {
        assert!(!docs(f).is_empty(), "{} is empty", f.display());
    }
}

/// Applies YAML merge keys (`<<: *anchor`), which compose files use and the
/// parser leaves as plain keys.
fn merged(y: &Yaml) -> Yaml {
    match y {
        Yaml::Hash(h) => {
            let mut out = yaml_rust2::yaml::Hash::new();
            if let Some(base) = h.get(&Yaml::String("<<".into()))
                && let Yaml::Hash(b) = merged(base)
            {
                out.extend(b);
            }
            for (k, v) in h {
                if k.as_str() != Some("<<") {
                    out.insert(k.clone(), merged(v));
                }
            }
            Yaml::Hash(out)
        }
        Yaml::Array(a) => Yaml::Array(a.iter().map(merged).collect()),
        other => other.clone(),
    }
}

#[test]
fn compose_runs_two_replicas_on_postgres_behind_a_ring_hash_envoy() {
    let compose = &merged(&docs(&root().join("docker/compose.yaml"))[0]);
    let services = &compose["services"];
    for name in ["postgres", "replica-a", "replica-b", "envoy"] {
        assert!(!services[name].is_badvalue(), "compose lacks {name}");
    }
    for replica in ["replica-a", "replica-b"] {
        let url = services[replica]["environment"]["CYLINDTRACK__STORE__URL"].as_str();
        assert!(url.is_some_and(|u| u.starts_with("postgres://")), "{replica}: {url:?}");
        assert_eq!(services[replica]["environment"]["CYLINDTRACK__STORE__REPLICA_ID"].as_str(), Some(replica));
        // Listening on 0.0.0.0 in a container, so with keys: from the secret.
        assert_eq!(
            services[replica]["environment"]["CYLINDTRACK__AUTH__KEYS_FILE"].as_str(),
            Some("/run/secrets/keys")
        );
        assert_eq!(services[replica]["secrets"][0].as_str(), Some("keys"), "{replica} mounts the keys secret");
    }
    assert_eq!(compose["secrets"]["keys"]["file"].as_str(), Some("./keys.toml"));
    let envoy = &docs(&root().join("docker/envoy.yaml"))[0];
    let clusters = envoy["static_resources"]["clusters"].as_vec().unwrap();
    assert!(clusters.iter().all(|c| c["lb_policy"].as_str() == Some("RING_HASH")));
    let text = std::fs::read_to_string(root().join("docker/envoy.yaml")).unwrap();
    assert_eq!(text.matches("header_name: x-session-id").count(), 2, "both listeners hash on the session header");
}

#[test]
fn kubernetes_manifests_have_their_kinds_and_a_valid_config() {
    let mut kinds = Vec::new();
    let mut files = Vec::new();
    let mut service_configs = 0;
    yaml_files(&root().join("docker/k8s"), &mut files);
    for f in &files {
        for d in docs(f) {
            kinds.push(
                d["kind"].as_str().unwrap_or_else(|| panic!("{}: a document without kind", f.display())).to_string(),
            );
            // The router's ConfigMap holds Envoy's configuration instead.
            if d["kind"].as_str() == Some("ConfigMap") && d["metadata"]["name"].as_str() == Some("cylindtrack") {
                service_configs += 1;
                let toml = d["data"]["cylindtrack.toml"].as_str().unwrap();
                let dir = tempfile::tempdir().unwrap();
                let path = dir.path().join("c.toml");
                std::fs::write(&path, toml).unwrap();
                let config = cylindtrack::service::config::ServiceConfig::load(Some(&path)).unwrap();
                assert!(config.store.url.starts_with("postgres://"));
                // On 0.0.0.0 with keys from the mounted Secret and TLS from the
                // mounted certificates: the safe-default check lets it start.
                let keys = config.auth.keys_file.as_ref().expect("a keys file");
                assert!(keys.starts_with("/etc/cylindtrack/keys"), "{keys:?}");
                assert!(config.tls.cert.is_some() && config.tls.key.is_some() && config.tls.validate().is_ok());
                assert!(config.check_exposure(false).is_err() && config.check_exposure(true).is_ok());
            }
        }
    }
    assert_eq!(service_configs, 1, "one ConfigMap named cylindtrack holds cylindtrack.toml");
    kinds.sort();
    kinds.dedup();
    // StatefulSet: the replicas; Deployment: the router in front of them.
    assert_eq!(kinds, ["ConfigMap", "Deployment", "PodDisruptionBudget", "Service", "StatefulSet"]);
}

#[test]
fn the_dockerfile_builds_with_the_readme_setup_step_and_runs_flags_the_binary_has() {
    let dockerfile = std::fs::read_to_string(root().join("docker/Dockerfile")).unwrap();
    let runs: Vec<&str> = dockerfile.lines().filter_map(|l| l.strip_prefix("RUN ")).collect();
    assert!(runs.contains(&"make build"), "{runs:?}");
    assert!(dockerfile.matches("\nFROM ").count() + usize::from(dockerfile.starts_with("FROM ")) >= 2, "multi-stage");
    // `make build` is the release build whose binary the runtime stage copies.
    let makefile = std::fs::read_to_string(root().join("Makefile")).unwrap();
    let recipe = makefile.split("\nbuild:\n").nth(1).and_then(|r| r.lines().next()).unwrap().trim();
    assert_eq!(recipe, "$(CARGO) build --release");
    assert!(dockerfile.contains("COPY --from=build /src/target/release/cylindtrack "));
    let entry = dockerfile.lines().find_map(|l| l.strip_prefix("ENTRYPOINT ")).unwrap();
    let args: Vec<String> = serde_json::from_str(entry).unwrap();
    assert_eq!(&args[..2], ["cylindtrack", "serve"]);
    let help =
        std::process::Command::new(env!("CARGO_BIN_EXE_cylindtrack")).args(["serve", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    for flag in args.iter().filter(|a| a.starts_with("--")) {
        assert!(help.contains(flag.as_str()), "serve has no {flag}");
    }
}

/// The replicas' health check: exec form, so it needs no shell in the image.
fn compose_health_check() -> Vec<String> {
    let compose = &merged(&docs(&root().join("docker/compose.yaml"))[0]);
    let test = compose["services"]["replica-a"]["healthcheck"]["test"].as_vec().expect("a health check in exec form");
    test.iter().map(|a| a.as_str().expect("string arguments").to_string()).collect()
}

#[test]
fn the_compose_health_check_runs_the_binary_and_tells_a_ready_server_from_a_gone_one() {
    let test = compose_health_check();
    assert_eq!(&test[..3], ["CMD", "/usr/local/bin/cylindtrack", "health"], "{test:?}");
    let dockerfile = std::fs::read_to_string(root().join("docker/Dockerfile")).unwrap();
    assert!(dockerfile.contains(&format!(" {}\n", test[1])), "the image does not copy {}", test[1]);
    // The check's own arguments, pointed at a server of this test's.
    let health = |url: &str| {
        let mut args = test[2..].to_vec();
        let at = args.iter().position(|a| a == "--url").expect("the check names its URL") + 1;
        args[at] = url.to_string();
        std::process::Command::new(env!("CARGO_BIN_EXE_cylindtrack")).args(args).output().unwrap()
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let config = cylindtrack::service::config::ServiceConfig {
        grpc_addr: "127.0.0.1:0".into(),
        http_addr: "127.0.0.1:0".into(),
        ..Default::default()
    };
    let server = rt.block_on(cylindtrack::service::start(config)).unwrap();
    let url = format!("http://{}/readyz", server.http_addr);
    let ready = health(&url);
    assert_eq!(ready.status.code(), Some(0), "{}", String::from_utf8_lossy(&ready.stderr));
    rt.block_on(server.shutdown()).unwrap();
    // Docker reads 1 as unhealthy (2 is reserved).
    let gone = health(&url);
    let why = String::from_utf8_lossy(&gone.stderr);
    assert_eq!(gone.status.code(), Some(1), "{why}");
    assert!(why.starts_with("cylindtrack health: "), "{why}");
}
