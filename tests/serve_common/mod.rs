//! `cylindtrack serve` as a child process for the tests that drive it from
//! outside (Python and k6 clients, the examples), and a deadline for the
//! commands they run.
#![allow(dead_code)]

use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// `cylindtrack serve` on ephemeral ports. Dropping it (also while a failed
/// assertion unwinds) sends SIGTERM and waits, so no server outlives the test.
pub struct Server {
    child: Option<Child>,
    pub grpc_addr: String,
    pub http_addr: String,
    log: PathBuf,
}

impl Server {
    /// Starts a server logging to `log`, with `extra` arguments after the
    /// addresses (e.g. `--config FILE`).
    pub fn start<S: AsRef<OsStr>>(log: &Path, extra: &[S]) -> Server {
        let stderr = std::fs::File::create(log).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
            .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
            // Its own store, next to its log: sessions of another run are not restored.
            .arg("--data-dir")
            .arg(log.with_extension("data"))
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("cylindtrack serve starts");
        // The guard exists before the first line is read: a server that never
        // announces itself is still stopped.
        let stdout = child.stdout.take().unwrap();
        let mut server =
            Server { child: Some(child), grpc_addr: String::new(), http_addr: String::new(), log: log.to_path_buf() };
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut reader = BufReader::new(stdout);
            let mut line = String::new();
            let _ = reader.read_line(&mut line);
            let _ = tx.send(line);
            // Keep draining so that the server never writes into a closed pipe.
            let _ = std::io::copy(&mut reader, &mut std::io::sink());
        });
        let line = rx.recv_timeout(Duration::from_secs(30)).unwrap_or_default();
        let addr = |prefix: &str| line.split_whitespace().find_map(|w| w.strip_prefix(prefix)).map(str::to_string);
        match (addr("grpc="), addr("http=")) {
            (Some(grpc), Some(http)) if line.starts_with("cylindtrack serving ") => {
                server.grpc_addr = grpc;
                server.http_addr = http;
            }
            _ => panic!("serve did not announce its addresses: {line:?}\nserver log:\n{}", server.log_text()),
        }
        server
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGTERM, then wait for the drain; SIGKILL only if it does not stop.
    pub fn terminate(&mut self) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Ok(Some(status)) = child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        child.wait().ok();
        None
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.terminate();
    }
}

/// Runs a command with a deadline; kills it (and fails) past the deadline.
pub fn output_within(cmd: &mut Command, limit: Duration) -> Output {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{cmd:?} does not start: {e}"));
    let mut pipes = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let out_reader = std::thread::spawn(move || {
        let mut buf = Vec::new();
        let _ = pipes.0.read_to_end(&mut buf);
        buf
    });
    let err_reader = std::thread::spawn(move || {
        let mut buf = Vec::new();
        let _ = pipes.1.read_to_end(&mut buf);
        buf
    });
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            let stderr = err_reader.join().unwrap();
            panic!("{cmd:?} ran past {limit:?}; stderr:\n{}", String::from_utf8_lossy(&stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Output { status, stdout: out_reader.join().unwrap(), stderr: err_reader.join().unwrap() }
}
