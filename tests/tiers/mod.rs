//! Test tiers: what a suite needs from the machine beyond the Rust
//! toolchain, and what happens when it is missing.
//!
//! `cargo test` on a machine with only Rust runs every self-contained test;
//! a suite whose prerequisite is absent says once, on stderr, that it was
//! left out and why, and its tests return. `make test` sets
//! `CYLINDTRACK_TEST_EVERYTHING=1`: there a missing prerequisite fails the
//! test, naming it, so CI never passes with a suite left out.
#![allow(dead_code)]

use std::io::Write;
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

/// Something beyond the Rust toolchain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// PostgreSQL at `CYLINDTRACK_TEST_PG` (default 127.0.0.1:5432).
    Postgres,
    /// NATS with JetStream on 127.0.0.1:4222.
    Nats,
    /// Debian's Chromium and Node.js, for the browser test.
    Chromium,
    /// Python 3 with pip: the reference venvs and the ONNX Runtime library
    /// are installed from PyPI by the tools/setup_*.sh scripts.
    Pip,
}

fn answers(addr: &str) -> Result<(), String> {
    let addrs: Vec<SocketAddr> = addr.to_socket_addrs().map_err(|e| e.to_string())?.collect();
    for a in &addrs {
        if TcpStream::connect_timeout(a, Duration::from_secs(1)).is_ok() {
            return Ok(());
        }
    }
    Err(format!("nothing answers on {addr}"))
}

fn runs(program: &str, args: &[&str]) -> bool {
    Command::new(program).args(args).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

impl Need {
    const ALL: [Need; 4] = [Need::Postgres, Need::Nats, Need::Chromium, Need::Pip];

    /// [`Need::check`], once per test binary.
    fn verdict(self) -> &'static Result<(), String> {
        static VERDICTS: [OnceLock<Result<(), String>>; Need::ALL.len()] = [const { OnceLock::new() }; Need::ALL.len()];
        VERDICTS[self as usize].get_or_init(|| self.check())
    }

    /// Why it is missing, or `Ok` when this machine has it.
    pub fn check(self) -> Result<(), String> {
        match self {
            Need::Postgres => {
                let url =
                    std::env::var("CYLINDTRACK_TEST_PG").unwrap_or_else(|_| "postgres://x@127.0.0.1:5432/t".into());
                let host_port = url.rsplit_once('@').map_or(url.as_str(), |(_, rest)| rest);
                let host_port = host_port.split('/').next().unwrap_or(host_port);
                answers(host_port).map_err(|e| format!("PostgreSQL: {e} (`.ci/run` starts the machine's cluster)"))
            }
            Need::Nats => answers("127.0.0.1:4222").map_err(|e| {
                format!("NATS with JetStream: {e} (`nats-server -a 127.0.0.1 -p 4222 -js`; `.ci/run` starts it)")
            }),
            Need::Chromium => {
                let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
                if !Path::new(&chromium).is_file() {
                    Err(format!("Chromium: no {chromium} (`make browser-env` installs Debian's)"))
                } else if !runs("node", &["--version"]) {
                    Err("Node.js: `node` does not run (`make browser-env` needs it for playwright-core)".into())
                } else {
                    Ok(())
                }
            }
            Need::Pip => {
                if runs("python3", &["-m", "pip", "--version"]) {
                    Ok(())
                } else {
                    Err("Python 3 with pip: `python3 -m pip` does not run (the setup scripts install from PyPI)".into())
                }
            }
        }
    }
}

/// Whether `suite` can run here. When it cannot, the first call says so on
/// stderr (not captured by the test harness) and every call returns `false`,
/// so each test returns at once; under `CYLINDTRACK_TEST_EVERYTHING=1` it
/// panics instead, naming what is missing.
pub fn can_run(suite: &str, needs: &[Need]) -> bool {
    let missing: Vec<&str> = needs.iter().filter_map(|n| n.verdict().as_ref().err().map(String::as_str)).collect();
    if missing.is_empty() {
        return true;
    }
    let why = missing.join("; ");
    if std::env::var_os("CYLINDTRACK_TEST_EVERYTHING").is_some_and(|v| v == "1") {
        panic!("suite {suite} cannot run here, and make test runs every suite: {why}");
    }
    static SAID: OnceLock<()> = OnceLock::new();
    SAID.get_or_init(|| {
        let _ = writeln!(std::io::stderr(), "note: suite {suite} left out: needs {why}");
    });
    false
}

/// The first statement of a test in a suite with prerequisites.
macro_rules! needs {
    ($suite:expr, $($need:ident),+) => {
        if !$crate::tiers::can_run($suite, &[$($crate::tiers::Need::$need),+]) {
            return;
        }
    };
}

/// The interpreter of the project's `.venv` (or `$VENV`), built first by
/// `tools/setup_venv.sh` (idempotent, once per test binary).
pub fn venv_python() -> std::path::PathBuf {
    static READY: OnceLock<std::path::PathBuf> = OnceLock::new();
    READY
        .get_or_init(|| {
            let root = Path::new(env!("CARGO_MANIFEST_DIR"));
            let out = Command::new("bash").arg(root.join("tools/setup_venv.sh")).output().expect("bash runs");
            assert!(
                out.status.success(),
                "tools/setup_venv.sh failed:\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            std::env::var_os("VENV")
                .map(std::path::PathBuf::from)
                .unwrap_or_else(|| root.join(".venv"))
                .join("bin/python")
        })
        .clone()
}
