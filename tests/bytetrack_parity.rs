//! The `bytetrack` preset against official ByteTrack semantics (the PyPI
//! package `bytetracker==0.3.2`, patched at run time where it departs from
//! ifzhang/ByteTrack: see `tools/bytetrack_parity.py`), on generated scenes:
//! IDs must be equal and boxes equal to our output's two decimals.
//!
//! Scores of exactly 0.5 are split differently on purpose (docs/method.md §6: `s >=
//! tau_h` is high; the original drops it), so the comparison runs with
//! `strict_high_threshold=true`, the setting that restores the original rule.
//!
//! The reference venv is built by `tools/setup_venv.sh` (`make python-env`);
//! the test builds it when missing and fails if it cannot.

#[macro_use]
mod tiers;

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn python() -> PathBuf {
    tiers::venv_python()
}

#[test]
fn bytetrack_preset_reproduces_official_bytetrack_ids_and_boxes() {
    needs!("bytetrack_parity", Pip);
    let bin = Path::new(env!("CARGO_BIN_EXE_cylindtrack"));
    let out = Command::new(python())
        .arg(root().join("tools/bytetrack_parity.py"))
        .arg("--check")
        .arg("--bin")
        .arg(bin)
        .output()
        .expect("the parity script runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "parity failed:\n{stdout}\n{stderr}");
    let summary = stdout.lines().find(|l| l.starts_with("bytetrack parity:")).expect("a summary line");
    assert!(summary.contains(" 0 failed") && !summary.contains(": 0 passed"), "{summary}");
}
