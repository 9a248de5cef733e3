"""Shared fixtures: the `cylindtrack` command (the reference the bindings
must agree with) and simulated sequences written by it."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


def cli() -> str:
    explicit = os.environ.get("CYLINDTRACK_BIN")
    if explicit:
        return explicit
    for profile in ("debug", "release"):
        candidate = ROOT / "target" / profile / "cylindtrack"
        if candidate.exists():
            return str(candidate)
    pytest.fail("no cylindtrack binary: build it (cargo build) or set CYLINDTRACK_BIN")


def run_cli(*args: str) -> str:
    done = subprocess.run([cli(), *args], check=True, capture_output=True, text=True)
    return done.stdout


@pytest.fixture(scope="session")
def sequences(tmp_path_factory) -> dict:
    """Simulated sequences by name: the seam crossings, a crowd, a turning
    camera (with its ego yaw file)."""
    root = tmp_path_factory.mktemp("sim")
    out = {}
    for scenario, seed, frames in (("seam", 3, 150), ("crowd", 2, 120), ("turning", 1, 120)):
        run_cli("simulate", "--scenario", scenario, "--seed", str(seed), "--frames", str(frames), "--out", str(root))
        out[scenario] = root / f"{scenario}-{seed}"
    return out
