//! Helpers shared by the process tests (store, detector): server processes, clients, a scene.
#![allow(dead_code)]

use cylindtrack::geometry::{BBox, ErpFrame};
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::tracker::{Detection, Preset, StepOutput, Tracker};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// `cylindtrack serve` as a process; SIGKILLed when dropped.
pub struct ServerProcess {
    pub child: Child,
    pub grpc: String,
    pub http: String,
}

impl ServerProcess {
    /// Starts a server with these `CYLINDTRACK__*` overrides; its log goes to `log`.
    pub fn start(env: &[(&str, String)], log: &Path) -> ServerProcess {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_cylindtrack"));
        cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(log).unwrap());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let field = |name: &str| line.split_whitespace().find_map(|w| w.strip_prefix(name)).map(str::to_string);
        let (Some(grpc), Some(http)) = (field("grpc="), field("http=")) else {
            let _ = child.kill();
            panic!("serve did not announce its addresses: {line:?}\n{}", std::fs::read_to_string(log).unwrap());
        };
        ServerProcess { child, grpc, http }
    }

    pub fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// Waits for the process to exit while the test's runtime keeps driving
    /// its client connections (a blocking wait would stall their shutdown).
    pub async fn exited(&mut self) -> std::process::ExitStatus {
        for _ in 0..600 {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("the server did not exit");
    }

    pub fn signal(&self, sig: &str) {
        assert!(Command::new("kill").arg(sig).arg(self.child.id().to_string()).status().unwrap().success());
    }

    pub async fn client(&self) -> TrackingServiceClient<Channel> {
        connect(&self.grpc).await
    }

    pub async fn metric(&self, name: &str) -> f64 {
        metric(&self.http, name).await
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A gRPC client for a server at `addr` (`host:port`).
pub async fn connect(addr: impl std::fmt::Display) -> TrackingServiceClient<Channel> {
    TrackingServiceClient::connect(format!("http://{addr}")).await.unwrap()
}

pub async fn http(addr: &str, method: &str, path: &str) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!("{method} {path} HTTP/1.1\r\nhost: test\r\nconnection: close\r\ncontent-length: 0\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    let status = out[9..12].parse().unwrap();
    (status, out.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default())
}

/// A metric's value from `/metrics` (0 when absent).
pub async fn metric(http_addr: &str, name: &str) -> f64 {
    let (_, body) = http(http_addr, "GET", "/metrics").await;
    body.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')).map(|v| v.trim().parse().unwrap()))
        .unwrap_or(0.0)
}

/// Polls `cond` every 50 ms, up to `tries` times.
pub async fn eventually<F, Fut>(tries: usize, what: &str, mut cond: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    for _ in 0..tries {
        if cond().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("gave up waiting for {what}");
}

/// Five people walking across the panorama at distinct depths.
pub fn scene(frame: u64) -> Vec<(f64, f64, f64, f64, f64, f64)> {
    (0..5)
        .map(|k| {
            let k = k as f64;
            (100.0 + 300.0 * k + 4.0 * frame as f64, 100.0 + 20.0 * k, 40.0, 100.0, 0.9, 2.0 + 0.5 * k)
        })
        .collect()
}

pub fn frame_msg(frame: u64) -> pb::Frame {
    let items = scene(frame)
        .into_iter()
        .map(|(x, y, w, h, score, depth)| pb::Detection {
            r#box: Some(pb::Box { x, y, w, h }),
            score,
            depth: Some(depth),
            ..Default::default()
        })
        .collect();
    pb::Frame {
        frame_index: frame,
        input: Some(pb::frame::Input::Detections(pb::Detections { items })),
        ..Default::default()
    }
}

pub fn open_msg(id: &str) -> pb::SessionOpen {
    pb::SessionOpen { session_id: id.into(), width: 2048, height: 480, fps: 30.0, ..Default::default() }
}

/// The library tracker over frames 1..=last, as a server that never stopped.
pub fn reference(last: u64) -> Vec<StepOutput> {
    let mut t = Tracker::new(Preset::Cylindtrack.config(), ErpFrame::new(2048.0, 480.0).unwrap(), 30.0).unwrap();
    (1..=last)
        .map(|f| {
            let dets: Vec<Detection> = scene(f)
                .into_iter()
                .map(|(x, y, w, h, s, d)| Detection::new(BBox::new(x, y, w, h), s).with_depth(d))
                .collect();
            t.step(f, &dets, None).unwrap()
        })
        .collect()
}

/// The response equals the reference step exactly (ids, boxes, state).
pub fn assert_same(got: &pb::TrackResponse, want: &StepOutput) {
    assert!(got.error.is_none(), "frame {}: {:?}", got.frame_index, got.error);
    assert_eq!(got.frame_index, want.frame);
    assert_eq!(got.tracks.len(), want.tracks.len(), "frame {}", want.frame);
    for (g, w) in got.tracks.iter().zip(&want.tracks) {
        assert_eq!(g.id, w.id, "frame {}", want.frame);
        let b = g.r#box.unwrap();
        assert_eq!((b.x, b.y, b.w, b.h), (w.bbox.x, w.bbox.y, w.bbox.w, w.bbox.h), "frame {}", want.frame);
        assert_eq!((g.theta, g.theta_velocity, g.depth), (w.theta, w.theta_velocity, w.depth), "frame {}", want.frame);
    }
}

/// A stream the test feeds frame by frame.
pub struct Stream {
    tx: mpsc::Sender<pb::TrackRequest>,
    rx: tonic::Streaming<pb::TrackResponse>,
}

impl Stream {
    pub async fn open(c: &mut TrackingServiceClient<Channel>, id: &str) -> Result<Stream, tonic::Status> {
        Self::open_with(c, open_msg(id)).await
    }

    /// A stream opened with this session request.
    pub async fn open_with(
        c: &mut TrackingServiceClient<Channel>,
        open: pb::SessionOpen,
    ) -> Result<Stream, tonic::Status> {
        let (tx, rx) = mpsc::channel(16);
        tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.unwrap();
        let rx = c.track(ReceiverStream::new(rx)).await?.into_inner();
        Ok(Stream { tx, rx })
    }

    pub async fn frame(&mut self, f: u64) -> Result<pb::TrackResponse, tonic::Status> {
        self.send(frame_msg(f)).await
    }

    /// Sends one frame and waits for its response.
    pub async fn send(&mut self, frame: pb::Frame) -> Result<pb::TrackResponse, tonic::Status> {
        self.tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame)) }).await.unwrap();
        self.rx.message().await.map(|m| m.expect("a response per frame"))
    }
}
