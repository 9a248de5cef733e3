//! `cylindtrack serve` as a process and `cylindtrack stream` against it: the
//! service answers exactly what the offline command writes.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

fn cylindtrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
}

/// Stops the server even when an assertion fails.
struct ServerProcess(Child);

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = Command::new("kill").arg("-TERM").arg(self.0.id().to_string()).status();
        let _ = self.0.wait();
    }
}

/// `cylindtrack serve` on free loopback ports with `extra` arguments, and
/// its gRPC address from the line it prints.
fn serve(extra: &[&str]) -> (ServerProcess, String) {
    let (server, grpc, _) = serve_http(extra);
    (server, grpc)
}

#[test]
fn streamed_tracks_equal_offline_tracks_and_sigterm_stops_the_server() {
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("det.txt");
    assert!(
        cylindtrack()
            .args(["bench", "scene", "--objects", "25", "--frames", "120", "--seed", "5", "--out"])
            .arg(&det)
            .status()
            .unwrap()
            .success()
    );
    let offline = dir.path().join("offline.txt");
    assert!(
        cylindtrack()
            .args(["track", "--width", "3840", "--height", "1920", "--detections"])
            .arg(&det)
            .arg("--out")
            .arg(&offline)
            .status()
            .unwrap()
            .success()
    );

    // Its own store: sessions of another run are not restored.
    let data = dir.path().join("data");
    let (mut server, grpc) = serve(&["--data-dir", data.to_str().unwrap()]);

    let stream = |extra: &[&str]| {
        let online = dir.path().join("online.txt");
        let out = cylindtrack()
            .args(["stream", "--target", &grpc, "--width", "3840", "--height", "1920", "--detections"])
            .arg(&det)
            .arg("--out")
            .arg(&online)
            .args(extra)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{stderr}");
        (std::fs::read_to_string(&online).unwrap(), stderr)
    };
    let a = std::fs::read_to_string(&offline).unwrap();
    assert!(a.lines().count() > 1000);
    let (b, summary) = stream(&[]);
    assert_eq!(a, b, "the service must answer what the offline tracker writes");
    let ids: std::collections::HashSet<&str> = a.lines().map(|l| l.split(',').nth(1).unwrap()).collect();
    assert!(
        summary.contains("120 frames") && summary.contains(&format!("{} tracks", ids.len())),
        "one summary line: {summary}"
    );
    // Each run without --session is a session of its own, so the same
    // command runs again (it used to reuse one id and refuse frame 1).
    assert_eq!(stream(&[]).0, a);
    // --close ends the named session, so the same id starts afresh.
    assert_eq!(stream(&["--session", "named/cam-0", "--close"]).0, a);
    assert_eq!(stream(&["--session", "named/cam-0"]).0, a);

    // A stream against a server that is gone fails with a clear message.
    let _ = Command::new("kill").arg("-TERM").arg(server.0.id().to_string()).status();
    let exit = server.0.wait().unwrap();
    assert!(exit.success(), "SIGTERM drains and exits cleanly: {exit:?}");
    let out = cylindtrack()
        .args(["stream", "--target", &grpc, "--width", "3840", "--height", "1920", "--detections"])
        .arg(&det)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("cannot connect"), "{stderr}");
    assert!(stderr.contains(&grpc) && stderr.contains("cylindtrack serve"), "names the address and a fix: {stderr}");
}

/// [`serve`], with the HTTP address too.
fn serve_http(extra: &[&str]) -> (ServerProcess, String, String) {
    let mut child = cylindtrack()
        .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let field =
        |name: &str| line.split_whitespace().find_map(|w| w.strip_prefix(name)).expect("address line").to_string();
    let (grpc, http) = (field("grpc="), field("http="));
    (ServerProcess(child), grpc, http)
}

/// The session ids `GET /v1/sessions` lists.
fn listed_sessions(http: &str) -> Vec<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(http).unwrap();
    s.write_all(b"GET /v1/sessions HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let body = text.split("\r\n\r\n").nth(1).unwrap_or_default();
    let v: serde_json::Value = serde_json::from_str(body).unwrap_or_else(|_| panic!("{text}"));
    v.as_array().unwrap().iter().map(|s| s["session_id"].as_str().unwrap().to_string()).collect()
}

/// A load run closes the sessions it opened, unless told to keep them, so
/// that runs do not pile up sessions in the listing and the store.
#[test]
fn loadgen_closes_the_sessions_it_opened_unless_told_to_keep_them() {
    let dir = tempfile::tempdir().unwrap();
    let store = format!("sqlite://{}", dir.path().join("l.db").display());
    let (_server, grpc, http) = serve_http(&["--store-url", &store]);
    let run = |extra: &[&str]| {
        let out = cylindtrack()
            .args(["loadgen", "--target", &grpc, "--sessions", "3", "--frames", "20", "--json"])
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    run(&[]);
    assert_eq!(listed_sessions(&http), Vec::<String>::new(), "closed, and not listed as stored either");
    run(&["--keep-sessions"]);
    assert_eq!(listed_sessions(&http).len(), 3, "kept");
}

/// A server killed in the middle of a load run makes `loadgen` fail and
/// count the frames that got no answer, never report a clean run.
#[test]
fn loadgen_reports_a_server_that_died_mid_run() {
    let (mut server, grpc) = serve(&["--store-url", "none"]);
    // 4 sessions x 200 frames at 50 frames/s: 4 s of load, killed after 1.
    let load = cylindtrack()
        .args(["loadgen", "--target", &grpc, "--sessions", "4", "--frames", "200", "--rate", "50", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(1));
    let _ = Command::new("kill").arg("-KILL").arg(server.0.id().to_string()).status();
    let _ = server.0.wait();
    let out = load.wait_with_output().unwrap();
    assert!(!out.status.success(), "loadgen succeeded against a dead server");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the report is still written");
    let unanswered = report["frames_unanswered"].as_u64().unwrap();
    assert!(unanswered > 0 && unanswered < 800, "{report}");
    assert_eq!(report["frames_answered"].as_u64().unwrap() + unanswered, 800, "{report}");
    assert!(!report["errors"].as_object().unwrap().is_empty(), "the streams' ends are errors: {report}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("got no response"), "{stderr}");
}
