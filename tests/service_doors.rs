//! The doors under slow and hostile clients: slowloris sockets and idle
//! connections are closed, a body declared over the limit is refused before
//! it is sent, large bodies in flight are bounded in bytes, a request that dribbles
//! its body times out, HTTP/2 streams per connection are capped, and at the
//! descriptor limit the accept loop waits instead of spinning.

use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, Server, config::ServiceConfig};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn config() -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.limits.header_read_timeout_secs = 1.0;
    c.limits.idle_timeout_secs = 2.0;
    c.limits.request_timeout_secs = 1.5;
    c.limits.max_message_bytes = 8 << 20;
    c.limits.max_body_bytes_in_flight = 8 << 20;
    c
}

/// Reads until the server closes the socket (or `within` passes): whatever
/// it answered, and whether it closed.
async fn until_closed(s: &mut TcpStream, within: Duration) -> (String, bool) {
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return (String::from_utf8_lossy(&out).into_owned(), true),
            Ok(Ok(n)) => out.extend_from_slice(&buf[..n]),
            Err(_) => return (String::from_utf8_lossy(&out).into_owned(), false),
        }
    }
}

#[tokio::test]
async fn slow_and_idle_connections_are_closed() {
    let server = service::start(config()).await.unwrap();
    // 100 slowloris sockets: a request line and one header, then nothing.
    let mut slow = Vec::new();
    for _ in 0..100 {
        let mut s = TcpStream::connect(server.http_addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n").await.unwrap();
        slow.push(s);
    }
    // A connection that sent nothing, on each door (gRPC: no preface).
    let mut silent_http = TcpStream::connect(server.http_addr).await.unwrap();
    let mut silent_grpc = TcpStream::connect(server.grpc_addr).await.unwrap();
    // A kept-alive connection after one answered request.
    let mut kept = TcpStream::connect(server.http_addr).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n").await.unwrap();
    let mut buf = [0u8; 512];
    let n = kept.read(&mut buf).await.unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));

    let mut closed = 0;
    for s in &mut slow {
        closed += usize::from(until_closed(s, Duration::from_secs(10)).await.1);
    }
    assert_eq!(closed, 100, "slowloris sockets closed by the header timeout");
    assert!(until_closed(&mut silent_http, Duration::from_secs(10)).await.1, "a silent HTTP connection");
    assert!(until_closed(&mut silent_grpc, Duration::from_secs(10)).await.1, "a silent gRPC connection");
    assert!(until_closed(&mut kept, Duration::from_secs(10)).await.1, "an idle kept-alive connection");
    // And the door still serves.
    let mut s = TcpStream::connect(server.http_addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").await.unwrap();
    assert!(until_closed(&mut s, Duration::from_secs(5)).await.0.starts_with("HTTP/1.1 200"));
    server.shutdown().await.unwrap();
}

async fn post_head(server: &Server, length: usize) -> TcpStream {
    let mut s = TcpStream::connect(server.http_addr).await.unwrap();
    let head = format!(
        "POST /v1/sessions/x/images?frame_index=1 HTTP/1.1\r\nhost: x\r\ncontent-type: image/png\r\ncontent-length: {length}\r\n\r\n"
    );
    s.write_all(head.as_bytes()).await.unwrap();
    s
}

#[tokio::test]
async fn bodies_are_bounded_before_they_are_read() {
    let server = service::start(config()).await.unwrap();
    let limit = config().limits.max_message_bytes;
    // Declared over the limit: refused on the head alone.
    let mut s = post_head(&server, limit + 1).await;
    let (answer, _) = until_closed(&mut s, Duration::from_secs(5)).await;
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.contains("limits.max_message_bytes") && answer.contains("RESOURCE_EXHAUSTED"), "{answer}");

    // Two 4 MiB bodies being read fill the 8 MiB budget; a third is refused
    // at once.
    let mut reading = Vec::new();
    for _ in 0..2 {
        let mut s = post_head(&server, 4 << 20).await;
        s.write_all(&[0u8; 1024]).await.unwrap();
        reading.push(s);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut third = post_head(&server, 4 << 20).await;
    let (answer, _) = until_closed(&mut third, Duration::from_secs(1)).await;
    assert!(answer.starts_with("HTTP/1.1 429") && answer.contains("limits.max_body_bytes_in_flight"), "{answer}");
    // The two that dribble their bodies run out of request time.
    for s in &mut reading {
        let (answer, _) = until_closed(s, Duration::from_secs(10)).await;
        assert!(answer.starts_with("HTTP/1.1 408") && answer.contains("limits.request_timeout_secs"), "{answer}");
    }
    // Their room is back: a small and a large body go through.
    let mut s = TcpStream::connect(server.http_addr).await.unwrap();
    let body = r#"{"session_id":"x","width":2048,"height":1024}"#;
    let req = format!(
        "POST /v1/sessions HTTP/1.1\r\nhost: x\r\nconnection: close\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    assert!(until_closed(&mut s, Duration::from_secs(5)).await.0.starts_with("HTTP/1.1 200"));
    let mut s = post_head(&server, 2 << 20).await;
    s.write_all(&vec![0u8; 2 << 20]).await.unwrap();
    let (answer, _) = until_closed(&mut s, Duration::from_secs(10)).await;
    assert!(answer.contains("detector") && !answer.contains("limits.max_body_bytes_in_flight"), "{answer}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn http2_streams_per_connection_are_capped() {
    let mut c = config();
    c.limits.max_concurrent_streams = 2;
    c.limits.idle_timeout_secs = 60.0;
    let server = service::start(c).await.unwrap();
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let open = |id: &str| pb::TrackRequest {
        kind: Some(track_request::Kind::Open(pb::SessionOpen {
            session_id: id.into(),
            width: 2048,
            height: 1024,
            ..Default::default()
        })),
    };
    let frame =
        pb::TrackRequest { kind: Some(track_request::Kind::Frame(pb::Frame { frame_index: 1, ..Default::default() })) };
    let mut held = Vec::new();
    for id in ["a", "b"] {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(open(id)).await.unwrap();
        tx.send(frame.clone()).await.unwrap();
        let mut client = TrackingServiceClient::new(channel.clone());
        let mut inbound = client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
        assert_eq!(inbound.message().await.unwrap().unwrap().frame_index, 1);
        held.push((tx, inbound));
    }
    // A third stream on the same connection waits for a free one.
    let mut client = TrackingServiceClient::new(channel.clone());
    let third = tokio::spawn(async move {
        let requests = tokio_stream::iter([open("c"), frame]);
        let mut inbound = client.track(requests).await.unwrap().into_inner();
        inbound.message().await.unwrap().unwrap().frame_index
    });
    tokio::time::sleep(Duration::from_millis(700)).await;
    assert!(!third.is_finished(), "a third concurrent stream was served");
    held.pop(); // ends stream b: the client half-closes and drops its response
    let answered = tokio::time::timeout(Duration::from_secs(10), third).await.expect("served once a stream ended");
    assert_eq!(answered.unwrap(), 1);
    drop(held);
    server.shutdown().await.unwrap();
}

/// At the descriptor limit the server keeps its CPU and, once descriptors
/// are free again, answers health checks.
#[test]
fn the_accept_loop_waits_at_the_descriptor_limit() {
    let dir = tempfile::tempdir().unwrap();
    let conf = dir.path().join("service.toml");
    std::fs::write(&conf, "grpc_addr = \"127.0.0.1:0\"\nhttp_addr = \"127.0.0.1:0\"\n[store]\nurl = \"none\"\n")
        .unwrap();
    let mut child = std::process::Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -n 64 && exec {} serve --config {}", env!("CARGO_BIN_EXE_cylindtrack"), conf.display()))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
    let addr =
        |door: &str| line.split_whitespace().find_map(|w| w.strip_prefix(&format!("{door}="))).unwrap().to_string();
    let (grpc, http) = (addr("grpc"), addr("http"));
    let pid = child.id();
    let cpu_ticks = || {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
        let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
        fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap()
    };
    // Fill the server's descriptors on both doors.
    let mut held = Vec::new();
    for i in 0..200 {
        let target = if i % 2 == 0 { &grpc } else { &http };
        if let Ok(s) = std::net::TcpStream::connect(target) {
            held.push(s);
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let before = cpu_ticks();
    std::thread::sleep(Duration::from_secs(2));
    let used = cpu_ticks() - before;
    // 2 s at 100 % of a core is 200 ticks (USER_HZ = 100).
    assert!(used < 60, "the server used {used} ticks of CPU in 2 s while out of descriptors");
    held.clear();
    let healthy = (0..50).any(|_| {
        std::thread::sleep(Duration::from_millis(200));
        let Ok(mut s) = std::net::TcpStream::connect(&http) else { return false };
        let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
        use std::io::{Read, Write};
        let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n");
        let mut out = String::new();
        let _ = s.read_to_string(&mut out);
        out.starts_with("HTTP/1.1 200")
    });
    let _ = child.kill();
    let _ = child.wait();
    assert!(healthy, "health checks answer once descriptors are free");
}
