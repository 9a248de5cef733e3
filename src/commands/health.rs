//! `cylindtrack health`: GET a URL of a running server and exit 0 when it
//! answers 200, 1 otherwise. The container's health check runs it, so the
//! image needs neither a shell that can open sockets (its `/bin/sh` is dash,
//! which has no `/dev/tcp`) nor curl. Plain HTTP/1.1 over `std::net`: no
//! async runtime to start, and no TLS (a listener on TLS is probed by the
//! orchestrator's own HTTPS check, as `docker/k8s/statefulset.yaml` does).

use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// What `health` was asked.
#[derive(clap::Args, Debug, Clone)]
pub struct HealthArgs {
    /// The URL to GET (http:// only).
    #[arg(long, default_value = "http://127.0.0.1:8080/readyz")]
    pub url: String,
    /// Seconds for connecting, sending and reading the answer, together.
    #[arg(long, default_value_t = 2.0)]
    pub timeout: f64,
}

/// Enough of an answer for its status line and `/readyz`'s components.
const MAX_ANSWER: usize = 8192;

const TIMED_OUT: &str = "no answer within the timeout";

/// Checks once and returns the process's exit status: 0 healthy, 1 not
/// (Docker reserves 2, which the other commands' errors exit with). The
/// status line goes to stdout, a failure's reason to stderr: Docker keeps
/// both in the container's health log.
pub fn run(args: &HealthArgs) -> i32 {
    match check(&args.url, args.timeout) {
        Ok(status) => {
            println!("{}: {status}", args.url);
            0
        }
        Err(why) => {
            eprintln!("cylindtrack health: {}: {why}", args.url);
            1
        }
    }
}

/// GETs `url`: the status line when it is 200, what went wrong otherwise.
pub fn check(url: &str, timeout_secs: f64) -> Result<String, String> {
    // An hour bounds it so that adding it to the clock cannot overflow; NaN
    // fails both comparisons.
    let valid = timeout_secs > 0.0 && timeout_secs <= 3600.0;
    if !valid {
        return Err(format!("--timeout must be more than 0 and at most 3600 seconds, got {timeout_secs}"));
    }
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_secs);
    let (authority, path) = split_url(url)?;
    let mut stream = connect(authority, deadline)?;
    let request = format!(
        "GET {path} HTTP/1.1\r\nHost: {authority}\r\nUser-Agent: cylindtrack-health\r\nConnection: close\r\n\r\n"
    );
    stream.set_write_timeout(Some(remaining(deadline)?)).map_err(|e| format!("cannot set a write timeout: {e}"))?;
    stream.write_all(request.as_bytes()).map_err(|e| format!("cannot send the request: {e}"))?;
    let answer = read_answer(&mut stream, deadline)?;
    let text = String::from_utf8_lossy(&answer);
    let status_line = text.lines().next().unwrap_or("").trim_end();
    let mut words = status_line.split_whitespace();
    let code = match (words.next(), words.next()) {
        (Some(version), Some(code)) if version.starts_with("HTTP/") => code,
        _ => return Err(format!("not an HTTP answer: {status_line}")),
    };
    if code == "200" {
        return Ok(status_line.to_string());
    }
    // `/readyz` names the component that is not ready in its body.
    let body: String =
        text.split_once("\r\n\r\n").map(|(_, body)| body.trim()).unwrap_or("").chars().take(500).collect();
    if body.is_empty() {
        Err(format!("answered {status_line}"))
    } else {
        Err(format!("answered {status_line}: {body}"))
    }
}

/// `http://host[:port][/path]` into the authority and the path (`/` when
/// there is none).
fn split_url(url: &str) -> Result<(&str, &str), String> {
    let Some(rest) = url.strip_prefix("http://") else {
        return Err(
            "only http:// URLs can be checked (probe a TLS listener with the orchestrator's HTTPS check)".into()
        );
    };
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    if authority.is_empty() {
        return Err("the URL names no host".into());
    }
    Ok((authority, path))
}

/// The authority with HTTP's port 80 when it names none (`[::1]` is an IPv6
/// address without a port).
fn with_port(authority: &str) -> String {
    let has_port = match authority.strip_prefix('[') {
        Some(rest) => rest.contains("]:"),
        None => authority.contains(':'),
    };
    if has_port { authority.to_string() } else { format!("{authority}:80") }
}

/// Connects to the first address of `authority` that accepts before the deadline.
fn connect(authority: &str, deadline: Instant) -> Result<TcpStream, String> {
    let addrs = with_port(authority).to_socket_addrs().map_err(|e| format!("cannot resolve {authority}: {e}"))?;
    let mut failure = format!("{authority} resolves to no address");
    for addr in addrs {
        match TcpStream::connect_timeout(&addr, remaining(deadline)?) {
            Ok(stream) => return Ok(stream),
            Err(e) => failure = format!("cannot connect to {addr}: {e}"),
        }
    }
    Err(failure)
}

/// The time left before the deadline; an error once there is none (a zero
/// socket timeout would mean none at all).
fn remaining(deadline: Instant) -> Result<Duration, String> {
    let left = deadline.saturating_duration_since(Instant::now());
    if left.is_zero() { Err(TIMED_OUT.to_string()) } else { Ok(left) }
}

/// Reads until the server closes, `MAX_ANSWER` bytes or the deadline; what
/// came before a timeout or a reset is kept, since the status line is all
/// that is needed.
fn read_answer(stream: &mut TcpStream, deadline: Instant) -> Result<Vec<u8>, String> {
    let mut answer = Vec::new();
    let mut chunk = [0u8; 1024];
    let mut failure = "the server closed the connection without an answer".to_string();
    while answer.len() < MAX_ANSWER {
        let left = match remaining(deadline) {
            Ok(left) => left,
            Err(e) => {
                failure = e;
                break;
            }
        };
        stream.set_read_timeout(Some(left)).map_err(|e| format!("cannot set a read timeout: {e}"))?;
        match stream.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => answer.extend_from_slice(&chunk[..n]),
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                failure = TIMED_OUT.to_string();
                break;
            }
            Err(e) => {
                failure = format!("the connection failed: {e}");
                break;
            }
        }
    }
    if answer.is_empty() { Err(failure) } else { Ok(answer) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    /// A server that reads one request, sends `answer` and closes; its URL.
    fn answering(answer: &'static str) -> String {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        std::thread::spawn(move || {
            let (mut conn, _) = listener.accept().unwrap();
            // The whole request first: closing with unread bytes would reset
            // the connection and could drop the answer.
            let mut request = Vec::new();
            let mut chunk = [0u8; 256];
            while !request.windows(4).any(|w| w == b"\r\n\r\n") {
                match conn.read(&mut chunk) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => request.extend_from_slice(&chunk[..n]),
                }
            }
            conn.write_all(answer.as_bytes()).unwrap();
        });
        format!("http://{addr}/readyz")
    }

    #[test]
    fn a_200_is_healthy_and_anything_else_names_the_status_and_body() {
        let ok = check(&answering("HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\n{}"), 5.0);
        assert_eq!(ok, Ok("HTTP/1.1 200 OK".to_string()));
        let busy = "HTTP/1.1 503 Service Unavailable\r\ncontent-length: 17\r\n\r\n{\"ready\": false}\n";
        let err = check(&answering(busy), 5.0).unwrap_err();
        assert_eq!(err, "answered HTTP/1.1 503 Service Unavailable: {\"ready\": false}");
        let err = check(&answering("SSH-2.0-OpenSSH\r\n"), 5.0).unwrap_err();
        assert!(err.starts_with("not an HTTP answer"), "{err}");
    }

    #[test]
    fn nothing_listening_or_a_silent_server_is_unhealthy_within_the_timeout() {
        let closed = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
        let err = check(&format!("http://{closed}/readyz"), 5.0).unwrap_err();
        assert!(err.starts_with(&format!("cannot connect to {closed}")), "{err}");

        // Accepted by the kernel's backlog while it lives, never answered.
        let silent = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/readyz", silent.local_addr().unwrap());
        let started = Instant::now();
        assert_eq!(check(&url, 0.3), Err(TIMED_OUT.to_string()));
        assert!(started.elapsed() < Duration::from_secs(3), "{:?}", started.elapsed());
    }

    #[test]
    fn urls_and_timeouts_outside_what_it_does_are_refused() {
        assert!(check("https://127.0.0.1:8080/readyz", 2.0).unwrap_err().contains("only http://"));
        assert!(check("http:///readyz", 2.0).unwrap_err().contains("no host"));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e30] {
            assert!(check("http://127.0.0.1:8080/readyz", bad).unwrap_err().contains("--timeout"), "{bad}");
        }
        assert_eq!(split_url("http://localhost:8080"), Ok(("localhost:8080", "/")));
        assert_eq!(split_url("http://[::1]:8080/readyz?x=1"), Ok(("[::1]:8080", "/readyz?x=1")));
        assert_eq!(with_port("localhost"), "localhost:80");
        assert_eq!(with_port("[::1]"), "[::1]:80");
        assert_eq!(with_port("[::1]:8080"), "[::1]:8080");
        assert_eq!(with_port("127.0.0.1:8080"), "127.0.0.1:8080");
    }
}
