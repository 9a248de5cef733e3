//! A bare tonic echo of the same messages, the baseline the service's
//! throughput is measured against: it reads the same requests and answers
//! every frame with a response of the service's shape and size (one output
//! track per detection with every field set, timings and the session id),
//! computed from the detection alone, without a tracker or sessions. The
//! ratio then compares what the service does per frame beyond moving those
//! bytes through tonic.

use crate::service::proto::tracking_service_server::{TrackingService, TrackingServiceServer};
use crate::service::proto::{self as pb, track_request};
use crate::{Error, Result};
use std::f64::consts::TAU;
use std::net::SocketAddr;
use std::pin::Pin;
use std::time::Instant;
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

#[derive(Default)]
pub struct EchoService;

/// The cylindrical state read off a box: `(theta, y, a, h)`.
fn box_state(b: &pb::Box, width: f64) -> [f64; 4] {
    [TAU * ((b.x + 0.5 * b.w) / width - 0.5), b.y + 0.5 * b.h, b.w / b.h.max(f64::MIN_POSITIVE), b.h]
}

/// A full output track from one detection: the state read off its box, and
/// velocities as the change from the previous frame's detection at the same
/// position in the list (zero where nothing moves, as a filter's would be, so
/// the two encode to the same fields).
fn echo_track(
    index: usize,
    d: &pb::Detection,
    previous: Option<&pb::Detection>,
    width: f64,
    frame_index: u64,
) -> pb::TrackOut {
    let b = d.r#box.unwrap_or_default();
    let [theta, y, a, h] = box_state(&b, width);
    let [d_theta, d_y, d_a, d_h] = match previous.and_then(|p| p.r#box.as_ref()) {
        Some(p) => {
            let [pt, py, pa, ph] = box_state(p, width);
            [crate::geometry::wrap(theta - pt), y - py, a - pa, h - ph]
        }
        None => [0.0; 4],
    };
    let depth_velocity = d.depth.map(|r| previous.and_then(|p| p.depth).map_or(0.0, |q| r - q));
    pb::TrackOut {
        id: index as u64 + 1,
        r#box: Some(b),
        theta,
        theta_velocity: d_theta,
        y_center: y,
        aspect: a,
        height: h,
        y_center_velocity: d_y,
        aspect_velocity: d_a,
        height_velocity: d_h,
        depth: d.depth,
        depth_velocity,
        observed_depth: d.depth,
        score: d.score,
        class_id: d.class_id,
        state: pb::TrackState::Tracked as i32,
        age: frame_index,
        hits: frame_index,
        ground_x: d.depth.map(|r| r * theta.sin()),
        ground_z: d.depth.map(|r| r * theta.cos()),
        map: None,
        fleet_id: 0,
    }
}

/// Answers one frame; `previous` holds the last frame's detections and is
/// replaced by this frame's.
fn echo(frame: pb::Frame, session_id: &str, width: f64, previous: &mut Vec<pb::Detection>) -> pb::TrackResponse {
    let start = Instant::now();
    let tracks = match frame.input {
        Some(pb::frame::Input::Detections(d)) => {
            let tracks = d
                .items
                .iter()
                .enumerate()
                .map(|(i, det)| echo_track(i, det, previous.get(i), width, frame.frame_index))
                .collect();
            *previous = d.items;
            tracks
        }
        _ => Vec::new(),
    };
    let elapsed_us = start.elapsed().as_micros() as u64 + 1;
    pb::TrackResponse {
        frame_index: frame.frame_index,
        tracks,
        timings: Some(pb::Timings { tracker_us: elapsed_us, server_us: elapsed_us, ..Default::default() }),
        session_id: session_id.to_string(),
        ..Default::default()
    }
}

type EchoStream = Pin<Box<dyn Stream<Item = Result<pb::TrackResponse, Status>> + Send>>;

#[tonic::async_trait]
impl TrackingService for EchoService {
    type TrackStream = EchoStream;

    async fn track(&self, request: Request<Streaming<pb::TrackRequest>>) -> Result<Response<EchoStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(32);
        tokio::spawn(async move {
            let (mut session, mut width, mut previous) = (String::new(), 1.0, Vec::new());
            while let Ok(Some(req)) = inbound.message().await {
                let reply = match req.kind {
                    Some(track_request::Kind::Open(o)) => {
                        session = o.session_id;
                        width = f64::from(o.width.max(1));
                        continue;
                    }
                    Some(track_request::Kind::Frame(f)) => echo(f, &session, width, &mut previous),
                    None => continue,
                };
                if tx.send(Ok(reply)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn track_frame(&self, r: Request<pb::TrackFrameRequest>) -> Result<Response<pb::TrackResponse>, Status> {
        let r = r.into_inner();
        // A unary call carries no geometry and no previous frame: a nominal
        // width, and velocities of zero.
        Ok(Response::new(echo(r.frame.unwrap_or_default(), &r.session_id, 2048.0, &mut Vec::new())))
    }

    async fn create_session(&self, _: Request<pb::CreateSessionRequest>) -> Result<Response<pb::Session>, Status> {
        Ok(Response::new(pb::Session::default()))
    }

    async fn get_session(&self, _: Request<pb::GetSessionRequest>) -> Result<Response<pb::Session>, Status> {
        Ok(Response::new(pb::Session::default()))
    }

    async fn list_sessions(
        &self,
        _: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        Ok(Response::new(pb::ListSessionsResponse::default()))
    }

    async fn close_session(
        &self,
        _: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        Ok(Response::new(pb::CloseSessionResponse { closed: true }))
    }

    async fn get_track_history(
        &self,
        _: Request<pb::TrackHistoryRequest>,
    ) -> Result<Response<pb::TrackHistoryResponse>, Status> {
        Ok(Response::new(pb::TrackHistoryResponse::default()))
    }

    type WatchFleetStream = Pin<Box<dyn Stream<Item = Result<pb::FleetUpdate, Status>> + Send>>;

    async fn watch_fleet(&self, _: Request<pb::WatchFleetRequest>) -> Result<Response<Self::WatchFleetStream>, Status> {
        Err(Status::failed_precondition("the echo server has no fleet"))
    }
}

/// Serves the echo on `addr` (port 0 picks one) until the task is dropped.
pub async fn spawn(addr: &str) -> Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| Error::Unavailable(format!("{addr}: {e}")))?;
    let local = listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
    let task = tokio::spawn(async move {
        let _ = tonic::transport::Server::builder()
            .add_service(TrackingServiceServer::new(EchoService))
            .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)))
            .await;
    });
    Ok((local, task))
}

/// The echo with TLS: `dir` holds `server.pem` and `server.key`.
pub async fn spawn_tls(addr: &str, dir: &std::path::Path) -> Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let read = |name: &str| {
        let path = dir.join(name);
        std::fs::read(&path).map_err(|e| Error::io(path, e))
    };
    let identity = tonic::transport::Identity::from_pem(read("server.pem")?, read("server.key")?);
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| Error::Unavailable(format!("{addr}: {e}")))?;
    let local = listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
    let server = tonic::transport::Server::builder()
        .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
        .map_err(|e| Error::Config(format!("echo TLS: {e}")))?;
    let task = tokio::spawn(async move {
        let mut server = server;
        let _ = server
            .add_service(TrackingServiceServer::new(EchoService))
            .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)))
            .await;
    });
    Ok((local, task))
}
