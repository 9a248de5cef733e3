//! The Python client example (`tools/client_example.py`) against the real
//! server process: streaming a scene through `cylindtrack serve` must give
//! byte for byte the file that `cylindtrack track` writes offline (same IDs,
//! same boxes, same formatting).
//!
//! The client's venv (grpcio, grpcio-tools, protobuf from
//! `tools/requirements.txt`) is built by `tools/setup_venv.sh`; this test
//! runs it and fails when it cannot (without Python and pip at all it is
//! left out, except under make test).

#[macro_use]
mod tiers;

mod serve_common;

use serve_common::{Server, output_within};
use std::path::PathBuf;
use std::process::{Command, Output};
use std::time::Duration;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn cylindtrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
}

fn python() -> PathBuf {
    tiers::venv_python()
}

fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?} does not start: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn python_client_streams_the_same_tracks_as_the_offline_command() {
    needs!("python_client", Pip);
    let python = python();
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("det.txt");
    let offline = dir.path().join("offline.txt");
    let online = dir.path().join("online.txt");

    // A synthetic 3840x1920 panorama, objects crossing the seam.
    run_ok(
        cylindtrack()
            .args(["bench", "scene", "--objects", "30", "--frames", "200", "--seed", "7"])
            .arg("--out")
            .arg(&det),
    );
    run_ok(
        cylindtrack()
            .args(["track", "--width", "3840", "--height", "1920", "--fps", "30"])
            .arg("--detections")
            .arg(&det)
            .arg("--out")
            .arg(&offline),
    );

    let mut server = Server::start::<&str>(&dir.path().join("serve.log"), &[]);
    let out = output_within(
        Command::new(&python)
            .arg(root().join("tools/client_example.py"))
            .args(["--target", &server.grpc_addr, "--width", "3840", "--height", "1920", "--fps", "30"])
            .args(["--session", "python-client-test/cam-0", "--timeout", "60"])
            .arg("--detections")
            .arg(&det)
            .arg("--out")
            .arg(&online),
        Duration::from_secs(120),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "client failed ({}):\n{stderr}\nserver log:\n{}", out.status, server.log_text());
    let summary = stderr.lines().find(|l| l.starts_with("cylindtrack client:")).expect("a summary line");
    assert!(summary.contains("frames=200 ") && summary.contains("rtt_p50_ms="), "{summary}");

    let want = std::fs::read_to_string(&offline).unwrap();
    let got = std::fs::read_to_string(&online).unwrap();
    let rows = want.lines().count();
    assert!(rows > 4000, "the scene should give ~30 tracks a frame, got {rows} rows");
    if got != want {
        let (i, (w, g)) = want
            .lines()
            .zip(got.lines())
            .enumerate()
            .find(|(_, (w, g))| w != g)
            .unwrap_or((rows.min(got.lines().count()), ("<end>", "<end>")));
        panic!(
            "online and offline tracks differ ({} vs {} rows); first difference at line {}:\n  offline: {w}\n  online:  {g}",
            rows,
            got.lines().count(),
            i + 1
        );
    }

    let status = server.terminate().expect("the server stops on SIGTERM");
    assert!(status.success(), "serve exited with {status} after SIGTERM\nserver log:\n{}", server.log_text());
}
