//! Raw HTTP/1.1 requests against a running server, as a client without an
//! HTTP library sends them (the tests see exactly the bytes on the wire).
#![allow(dead_code)]

use cylindtrack::service::Server;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// One HTTP/1.1 request; `content_type` `None` sends no such header.
pub async fn request(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: &str,
) -> (u16, String, String) {
    let header = content_type.map(|c| format!("content-type: {c}"));
    request_with(addr, method, path, header.as_slice().iter().map(String::as_str).collect::<Vec<_>>().as_slice(), body)
        .await
}

/// A request with a JSON body; the answer parsed as JSON (or kept as a
/// string when it is not).
pub async fn json(server: &Server, method: &str, path: &str, body: &str) -> (u16, serde_json::Value) {
    let (status, _, body) = request(server.http_addr, method, path, Some("application/json"), body).await;
    (status, serde_json::from_str(&body).unwrap_or(serde_json::Value::String(body)))
}

/// One server-sent event.
#[derive(Debug, Clone)]
pub struct SseEvent {
    pub event: String,
    pub id: Option<String>,
    pub data: String,
}

impl SseEvent {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.data).unwrap_or_else(|e| panic!("event data is not JSON ({e}): {}", self.data))
    }
}

/// A raw HTTP/1.1 event-stream client: the response head, then events as
/// the bytes arrive (chunked transfer decoded).
pub struct SseClient {
    stream: tokio::net::TcpStream,
    buffer: Vec<u8>,
    /// Decoded body bytes not yet parsed into events.
    body: String,
    pub status: u16,
    pub head: String,
    ended: bool,
}

impl SseClient {
    /// `GET path` with extra header lines (`"name: value"`); a small receive
    /// buffer when `small_buffer`, so that a client that stops reading
    /// backs up into the server quickly.
    pub async fn connect(addr: std::net::SocketAddr, path: &str, headers: &[&str], small_buffer: bool) -> SseClient {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        if small_buffer {
            socket.set_recv_buffer_size(4096).unwrap();
        }
        let mut stream = socket.connect(addr).await.unwrap();
        let extra: String = headers.iter().map(|h| format!("{h}\r\n")).collect();
        let req = format!("GET {path} HTTP/1.1\r\nhost: test\r\naccept: text/event-stream\r\n{extra}\r\n");
        stream.write_all(req.as_bytes()).await.unwrap();
        let mut client =
            SseClient { stream, buffer: Vec::new(), body: String::new(), status: 0, head: String::new(), ended: false };
        while !client.buffer.windows(4).any(|w| w == b"\r\n\r\n") {
            assert!(client.fill().await > 0, "the server closed before the response head");
        }
        let at = client.buffer.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
        client.head = String::from_utf8_lossy(&client.buffer[..at]).to_ascii_lowercase();
        client.status = client.head[9..12].parse().unwrap();
        client.buffer.drain(..at + 4);
        client
    }

    async fn fill(&mut self) -> usize {
        let mut chunk = [0u8; 65536];
        let n = self.stream.read(&mut chunk).await.unwrap_or(0);
        self.buffer.extend_from_slice(&chunk[..n]);
        n
    }

    /// The whole body of a non-streaming answer (an error).
    pub async fn rest(mut self) -> String {
        let length = self
            .head
            .lines()
            .find_map(|l| l.strip_prefix("content-length:"))
            .and_then(|v| v.trim().parse::<usize>().ok());
        if let Some(length) = length {
            while self.buffer.len() < length && self.fill().await > 0 {}
            return String::from_utf8_lossy(&self.buffer).to_string();
        }
        while self.fill().await > 0 {}
        let mut out = String::new();
        self.decode_chunks(&mut out);
        out
    }

    fn decode_chunks(&mut self, out: &mut String) {
        loop {
            let Some(line_end) = self.buffer.windows(2).position(|w| w == b"\r\n") else { return };
            let size_text = String::from_utf8_lossy(&self.buffer[..line_end]).to_string();
            let size = usize::from_str_radix(size_text.trim(), 16).unwrap_or(0);
            if size == 0 && !size_text.trim().is_empty() {
                self.ended = true;
                self.buffer.clear();
                return;
            }
            if self.buffer.len() < line_end + 2 + size + 2 {
                return;
            }
            out.push_str(&String::from_utf8_lossy(&self.buffer[line_end + 2..line_end + 2 + size]));
            self.buffer.drain(..line_end + 2 + size + 2);
        }
    }

    /// The next event (keep-alive comments skipped); `None` when the
    /// stream ended.
    pub async fn next(&mut self) -> Option<SseEvent> {
        loop {
            if let Some(at) = self.body.find("\n\n") {
                let block: String = self.body.drain(..at + 2).collect();
                let mut event = SseEvent { event: "message".into(), id: None, data: String::new() };
                let mut data = Vec::new();
                for line in block.lines() {
                    if let Some(v) = line.strip_prefix("event:") {
                        event.event = v.trim().into();
                    } else if let Some(v) = line.strip_prefix("id:") {
                        event.id = Some(v.trim().into());
                    } else if let Some(v) = line.strip_prefix("data:") {
                        data.push(v.strip_prefix(' ').unwrap_or(v).to_string());
                    }
                }
                if data.is_empty() && event.id.is_none() {
                    continue; // a comment (keep-alive)
                }
                event.data = data.join("\n");
                return Some(event);
            }
            if self.ended {
                return None;
            }
            let mut decoded = String::new();
            self.decode_chunks(&mut decoded);
            if !decoded.is_empty() {
                self.body.push_str(&decoded);
                continue;
            }
            if self.fill().await == 0 {
                return None;
            }
        }
    }

    /// The next event, at most `secs` seconds away (a hang is a failure).
    pub async fn next_within(&mut self, secs: u64) -> Option<SseEvent> {
        tokio::time::timeout(std::time::Duration::from_secs(secs), self.next()).await.expect("an event in time")
    }
}

/// One HTTP/1.1 request with header lines (`"name: value"`).
pub async fn request_with(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    headers: &[&str],
    body: &str,
) -> (u16, String, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let extra: String = headers.iter().map(|h| format!("{h}\r\n")).collect();
    let req = format!(
        "{method} {path} HTTP/1.1\r\nhost: test\r\nconnection: close\r\n{extra}content-length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    let status = out[9..12].parse().unwrap();
    let (head, body) = out.split_once("\r\n\r\n").map(|(h, b)| (h.to_string(), b.to_string())).unwrap_or_default();
    (status, head.to_ascii_lowercase(), body)
}
