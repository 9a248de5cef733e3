//! The Python client package (`clients/python`): its wheel builds from the
//! repository (stubs generated from `proto/` by the build, no download), and
//! its own tests pass against real `cylindtrack serve` processes started by
//! them: output identical to offline `track`, sessions and history, in-band
//! errors, reconnect after kill -9 and after a lost answer, API keys, TLS and
//! mutual TLS, no server, the README's example, and
//! `examples/fleet_backend.py` writing two cameras' tracks to PostgreSQL
//! through a server kill and its own restart. The venv comes from
//! `tools/setup_venv.sh`; under make test it never
//! skips (tests/tiers/mod.rs).

#[macro_use]
mod tiers;

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?} does not start: {e}"));
    let text = format!("{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{cmd:?} failed ({}):\n{text}", out.status);
    text
}

fn python() -> PathBuf {
    tiers::venv_python()
}

fn only_wheel(dir: &Path) -> PathBuf {
    let wheels: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "whl"))
        .collect();
    assert_eq!(wheels.len(), 1, "one wheel expected in {}: {wheels:?}", dir.display());
    wheels[0].clone()
}

#[test]
fn the_python_client_wheel_builds_and_passes_its_tests_against_a_real_server() {
    needs!("python_package", Pip);
    let python = python();
    let dir = tempfile::tempdir().unwrap();
    let dist = dir.path().join("dist");
    let site = dir.path().join("site");
    // No build isolation: the build requirements (setuptools, grpcio-tools)
    // are the venv's pinned ones, so the build downloads nothing.
    run_ok(
        Command::new(&python)
            .args(["-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--disable-pip-version-check", "-w"])
            .arg(&dist)
            .arg(root().join("clients/python")),
    );
    let wheel = only_wheel(&dist);
    let name = wheel.file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.starts_with(&format!("cylindtrack_client-{}-", env!("CARGO_PKG_VERSION"))), "{name}");
    run_ok(
        Command::new(&python)
            .args(["-m", "pip", "install", "--no-deps", "--disable-pip-version-check", "--quiet", "--target"])
            .arg(&site)
            .arg(&wheel),
    );
    // The tests import the installed package, never the source tree.
    let tests = root().join("clients/python/tests");
    let report = run_ok(
        Command::new(&python)
            .args(["-m", "unittest", "discover", "-v", "-s"])
            .arg(&tests)
            .env("PYTHONPATH", std::env::join_paths([&site, &tests]).unwrap())
            .env("CYLINDTRACK_BIN", env!("CARGO_BIN_EXE_cylindtrack"))
            .env("PYTHONDONTWRITEBYTECODE", "1"),
    );
    let ran: usize =
        report.lines().find_map(|l| l.strip_prefix("Ran ")?.split_whitespace().next()?.parse().ok()).unwrap_or(0);
    assert!(ran >= 11, "the client's tests did not all run ({ran}):\n{report}");
}
