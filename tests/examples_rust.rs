//! `examples/tonic_client.rs` against a real `cylindtrack serve` process:
//! what it prints must be what the library's offline tracker gives for the
//! same scene, the person who crosses the seam must keep one id, its key must
//! reach the server on every call, and a target with no server must fail
//! with a message that names it.
//!
//! The example binary is built by this test (a no-op when `cargo test` has
//! just built it), so it never runs a stale one and never skips.

use cylindtrack::geometry::{BBox, ErpFrame};
use cylindtrack::service::auth::hash_key;
use cylindtrack::tracker::{Detection, Preset, Tracker};
mod serve_common;

use serve_common::{Server, output_within};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};
use std::time::Duration;

const WIDTH: f64 = 1920.0;
const HEIGHT: f64 = 960.0;
const FPS: f64 = 30.0;
const FRAMES: u64 = 45;
const KEY: &str = "ct_example-test-key";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The example's scene, written out again here so that the expected tracks
/// do not come from the code under test.
fn scene(f: u64) -> Vec<Detection> {
    let person = |x: f64, y: f64| Detection::new(BBox::new(x.rem_euclid(WIDTH), y, 60.0, 160.0), 0.9);
    vec![person(600.0 + 4.0 * f as f64, 400.0), person(1750.0 + 6.0 * f as f64, 420.0)]
}

/// The centre of the seam-crossing person's box in frame `f`.
fn crosser_centre(f: u64) -> f64 {
    (1750.0 + 6.0 * f as f64 + 30.0).rem_euclid(WIDTH)
}

/// The lines the example should print, from the library's tracker with the
/// session's preset (the default, `gated`), geometry and fps.
fn offline_lines() -> Vec<String> {
    let frame = ErpFrame::new(WIDTH, HEIGHT).unwrap();
    let mut tracker = Tracker::new(Preset::DEFAULT.config(), frame, FPS).unwrap();
    (1..=FRAMES)
        .map(|f| {
            let out = tracker.step(f, &scene(f), None).unwrap();
            let mut line = format!("frame {f}");
            for t in &out.tracks {
                let b = t.bbox;
                line += &format!(" | {} {:.2} {:.2} {:.2} {:.2}", t.id, b.x, b.y, b.w, b.h);
            }
            line
        })
        .collect()
}

/// (id, x, y, w, h) of every track on an output line.
fn tracks(line: &str) -> Vec<(u64, f64, f64, f64, f64)> {
    line.split(" | ")
        .skip(1)
        .map(|t| {
            let v: Vec<&str> = t.split(' ').collect();
            assert_eq!(v.len(), 5, "a track is `id x y w h`: {t:?} in {line:?}");
            let n = |i: usize| v[i].parse::<f64>().unwrap_or_else(|e| panic!("{:?} in {line:?}: {e}", v[i]));
            (v[0].parse().unwrap(), n(1), n(2), n(3), n(4))
        })
        .collect()
}

/// Builds the example through cargo and returns the binary cargo names:
/// this finds it wherever the target directory is, and rebuilds it when
/// its source changed since the last `cargo test`. Once per test process,
/// so that the tests do not queue on cargo's lock.
fn example_binary() -> PathBuf {
    static BINARY: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BINARY.get_or_init(build_example).clone()
}

fn build_example() -> PathBuf {
    let mut cargo = Command::new(env!("CARGO"));
    cargo
        .args(["build", "--example", "tonic_client", "--message-format=json-render-diagnostics", "--manifest-path"])
        .arg(root().join("Cargo.toml"));
    let out = output_within(&mut cargo, Duration::from_secs(900));
    assert!(
        out.status.success(),
        "cargo build --example tonic_client failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == "tonic_client")
        .find_map(|m| m["executable"].as_str().map(PathBuf::from))
        .unwrap_or_else(|| panic!("cargo built no tonic_client executable:\n{}", String::from_utf8_lossy(&out.stderr)))
}

fn run_example(binary: &Path, args: &[&str]) -> (ExitStatus, String, String) {
    let out = output_within(Command::new(binary).args(args), Duration::from_secs(60));
    (out.status, String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn example_tracks_through_a_real_server_as_the_offline_tracker_does() {
    let binary = example_binary();
    let dir = tempfile::tempdir().unwrap();
    // A server that wants a key: the example's interceptor must put it on
    // the stream and on CloseSession, or one of them is refused.
    let config = dir.path().join("serve.toml");
    let keys = format!(
        "[[auth.keys]]\nname = \"example\"\nsha256 = \"{}\"\ntenant = \"examples\"\nrole = \"writer\"\n",
        hash_key(KEY)
    );
    std::fs::write(&config, keys).unwrap();
    let mut server = Server::start(&dir.path().join("serve.log"), &[OsStr::new("--config"), config.as_os_str()]);
    let target = format!("http://{}", server.grpc_addr);

    let frames = FRAMES.to_string();
    let args = ["--target", &target, "--api-key", KEY, "--session", "examples-rust/cam-0", "--frames", &frames];
    let (status, stdout, stderr) = run_example(&binary, &args);
    assert!(status.success(), "the example failed ({status}):\n{stderr}\nserver log:\n{}", server.log_text());
    assert!(stderr.contains("\"examples-rust/cam-0\" closed: true"), "CloseSession's answer: {stderr}");

    let got: Vec<&str> = stdout.lines().collect();
    assert_eq!(got.len() as u64, FRAMES, "one line per frame sent:\n{stdout}");
    let want = offline_lines();
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g, w, "frame {}: the served tracks differ from the offline tracker's", i + 1);
    }

    // The crosser is the track whose box centre is near its detection's,
    // measured around the panorama.
    let mut crosser_ids = std::collections::BTreeSet::new();
    let (mut straddled, mut before, mut after) = (false, false, false);
    for (f, line) in (1..=FRAMES).zip(&got) {
        let near: Vec<_> = tracks(line)
            .into_iter()
            .filter(|&(_, x, _, w, _)| {
                let d = (x + w / 2.0 - crosser_centre(f)).rem_euclid(WIDTH);
                d.min(WIDTH - d) < 60.0
            })
            .collect();
        assert!(near.len() <= 1, "frame {f}: more than one track on the crosser: {line}");
        for (id, x, _, w, _) in near {
            crosser_ids.insert(id);
            straddled |= x < 0.0 || x + w > WIDTH;
            before |= x > WIDTH / 2.0 && x + w <= WIDTH;
            after |= (0.0..WIDTH / 2.0).contains(&x);
        }
    }
    assert_eq!(crosser_ids.len(), 1, "the seam-crossing person should keep one id, got {crosser_ids:?}:\n{stdout}");
    assert!(
        before && straddled && after,
        "the crosser's track should go from the right edge across the seam:\n{stdout}"
    );

    // The same call without the key: refused, exit status non-zero.
    let (status, _, stderr) = run_example(&binary, &["--target", &target, "--session", "examples-rust/no-key"]);
    assert!(!status.success(), "without --api-key the example should fail:\n{stderr}");
    assert!(stderr.contains(&target) && stderr.contains("no credential"), "{stderr}");

    let status = server.terminate().expect("the server stops on SIGTERM");
    assert!(status.success(), "serve exited with {status} after SIGTERM\nserver log:\n{}", server.log_text());
}

#[test]
fn example_without_a_server_fails_naming_the_target() {
    let binary = example_binary();
    // A port that was free a moment ago: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let target = format!("http://127.0.0.1:{port}");
    let (status, stdout, stderr) = run_example(&binary, &["--target", &target]);
    assert!(!status.success(), "the example should fail with no server at {target}:\n{stdout}{stderr}");
    assert!(stderr.contains(&format!("cannot connect to the service at {target}")), "{stderr}");
    assert!(stdout.is_empty(), "no frame lines without a server: {stdout}");
}
