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
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let content_type = content_type.map(|c| format!("content-type: {c}\r\n")).unwrap_or_default();
    let req = format!(
        "{method} {path} HTTP/1.1\r\nhost: test\r\nconnection: close\r\n{content_type}content-length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    let status = out[9..12].parse().unwrap();
    let (head, body) = out.split_once("\r\n\r\n").map(|(h, b)| (h.to_string(), b.to_string())).unwrap_or_default();
    (status, head.to_ascii_lowercase(), body)
}

/// A request with a JSON body; the answer parsed as JSON (or kept as a
/// string when it is not).
pub async fn json(server: &Server, method: &str, path: &str, body: &str) -> (u16, serde_json::Value) {
    let (status, _, body) = request(server.http_addr, method, path, Some("application/json"), body).await;
    (status, serde_json::from_str(&body).unwrap_or(serde_json::Value::String(body)))
}
