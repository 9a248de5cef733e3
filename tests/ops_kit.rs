//! The operators' kit against a running server: every metric the Grafana
//! dashboard (docker/grafana/cylindtrack.json) and the Prometheus alerting
//! rules (docker/prometheus/alerts.yml) query is served by `/metrics` of a
//! server with a store and the reference detector, and the rules file has
//! the structure Prometheus loads.

#[macro_use]
mod tiers;

mod detector_common;

use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb};
use cylindtrack::service::{self, config::ServiceConfig};
use detector_common::{root, setup};
use std::collections::BTreeSet;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The metric names an expression names (`cylindtrack_*`, `process_*`).
fn metric_names(expr: &str) -> BTreeSet<String> {
    let mut names = BTreeSet::new();
    let bytes = expr.as_bytes();
    let mut i = 0;
    while i < bytes.len() {
        let rest = &expr[i..];
        let starts_word = i == 0 || !(bytes[i - 1].is_ascii_alphanumeric() || bytes[i - 1] == b'_');
        if starts_word && (rest.starts_with("cylindtrack_") || rest.starts_with("process_")) {
            let len = rest.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(rest.len());
            names.insert(rest[..len].to_string());
            i += len;
        } else {
            i += 1;
        }
    }
    names
}

fn dashboard_exprs() -> Vec<String> {
    let text = std::fs::read_to_string(root().join("docker/grafana/cylindtrack.json")).unwrap();
    let dashboard: serde_json::Value = serde_json::from_str(&text).expect("the dashboard is JSON");
    let panels = dashboard["panels"].as_array().expect("panels");
    assert!(panels.len() >= 8, "{} panels", panels.len());
    let mut exprs = Vec::new();
    for p in panels {
        assert!(p["title"].is_string() && p["gridPos"].is_object(), "{p}");
        for t in p["targets"].as_array().expect("targets") {
            exprs.push(t["expr"].as_str().expect("a PromQL expression").to_string());
        }
    }
    exprs
}

/// The rules file as Prometheus reads it: groups of named rules, each an
/// alert with an expression, a duration, a severity and a summary.
fn rule_exprs() -> Vec<String> {
    use yaml_rust2::YamlLoader;
    let text = std::fs::read_to_string(root().join("docker/prometheus/alerts.yml")).unwrap();
    let docs = YamlLoader::load_from_str(&text).expect("the rules file is YAML");
    let groups = docs[0]["groups"].as_vec().expect("groups");
    let mut exprs = Vec::new();
    for g in groups {
        assert!(g["name"].as_str().is_some(), "a group has a name");
        for r in g["rules"].as_vec().expect("rules") {
            let alert = r["alert"].as_str().expect("an alert name");
            let expr = r["expr"].as_str().unwrap_or_else(|| panic!("{alert}: expr"));
            let duration = r["for"].as_str().unwrap_or_else(|| panic!("{alert}: for"));
            assert!(
                duration.ends_with('m') || duration.ends_with('s') || duration.ends_with('h'),
                "{alert}: {duration}"
            );
            assert!(
                matches!(r["labels"]["severity"].as_str(), Some("info" | "warning" | "critical")),
                "{alert}: severity"
            );
            assert!(r["annotations"]["summary"].as_str().is_some(), "{alert}: summary");
            exprs.push(expr.to_string());
        }
    }
    assert!(exprs.len() >= 6, "{} rules", exprs.len());
    exprs
}

/// What a PromQL parser would refuse first: unbalanced brackets and quotes.
fn assert_balanced(expr: &str) {
    let mut stack = Vec::new();
    let mut quoted = false;
    for c in expr.chars() {
        match c {
            '"' => quoted = !quoted,
            '(' | '[' | '{' if !quoted => stack.push(c),
            ')' | ']' | '}' if !quoted => {
                let open = stack.pop().unwrap_or_else(|| panic!("unbalanced {c} in {expr}"));
                let expected = match c {
                    ')' => '(',
                    ']' => '[',
                    _ => '{',
                };
                assert_eq!(open, expected, "{expr}");
            }
            _ => {}
        }
    }
    assert!(stack.is_empty() && !quoted, "unbalanced {expr}");
}

async fn metrics_text(addr: std::net::SocketAddr) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

#[tokio::test]
async fn every_metric_the_dashboard_and_alerts_query_is_served() {
    needs!("ops_kit", Pip);
    setup("setup_ort.sh");
    let dir = tempfile::tempdir().unwrap();
    let mut config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    config.store.url = format!("sqlite://{}", dir.path().join("s.db").display());
    config.detector.model = Some(root().join("models/reference/detector.onnx"));
    config.detector.threads = 1;
    let server = service::start(config).await.unwrap();
    // A frame and a refused frame, so that the labelled series exist.
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let open = pb::SessionOpen { session_id: "ops".into(), width: 2048, height: 1024, ..Default::default() };
    c.create_session(pb::CreateSessionRequest { open: Some(open) }).await.unwrap();
    let frame = |i| pb::TrackFrameRequest {
        session_id: "ops".into(),
        frame: Some(pb::Frame { frame_index: i, ..Default::default() }),
    };
    c.track_frame(frame(2)).await.unwrap();
    assert!(c.track_frame(frame(1)).await.is_err());
    let text = metrics_text(server.http_addr).await;
    let served: BTreeSet<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| l.split(['{', ' ']).next().unwrap())
        .collect();
    let mut queried = BTreeSet::new();
    for expr in dashboard_exprs().iter().chain(rule_exprs().iter()) {
        assert_balanced(expr);
        queried.extend(metric_names(expr));
    }
    assert!(queried.len() >= 20, "{queried:?}");
    let missing: Vec<&String> = queried.iter().filter(|m| !served.contains(m.as_str())).collect();
    assert!(missing.is_empty(), "queried but not served: {missing:?}\nserved: {served:?}");
    // The SLO rules read the 10 ms bucket by its exact label.
    assert!(text.contains("cylindtrack_frame_seconds_bucket{le=\"0.01\"}"), "no le=\"0.01\" bucket");
    server.shutdown().await.unwrap();
}

#[test]
fn metric_names_are_read_from_expressions() {
    let names =
        metric_names("sum(rate(cylindtrack_frames_total[1m])) / on() process_cpu_seconds_total + x_cylindtrack_no");
    assert_eq!(names.into_iter().collect::<Vec<_>>(), ["cylindtrack_frames_total", "process_cpu_seconds_total"]);
}
