//! The gRPC front door (tonic).

use super::auth::Caller;
use super::proto::tracking_service_server::TrackingService;
use super::proto::{self as pb, track_request};
use super::sessions::{Session, SessionManager};
use super::wire::errors::unreadable_request;
use super::wire::proto as wire;
use crate::Error;
use crate::session::SessionKey;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tonic::{Request, Response, Status, Streaming};
use tracing::{Instrument, debug, info_span};

#[derive(Clone)]
pub struct GrpcService {
    manager: Arc<SessionManager>,
    /// Cancelled when the drain timeout has passed: open streams close with
    /// UNAVAILABLE.
    drain_expired: CancellationToken,
    /// The tasks serving open streams, so that a drain can wait for them.
    streams: TaskTracker,
}

/// The caller the request layer resolved.
fn caller<T>(request: &Request<T>) -> Result<Caller, Status> {
    request.extensions().get::<Caller>().cloned().ok_or_else(|| Status::internal("the request layer did not run"))
}

/// The request's session key, under the caller's tenant.
fn key<T>(request: &Request<T>, session_id: &str) -> Result<(Caller, SessionKey), Status> {
    let caller = caller(request)?;
    let key = SessionKey::new(&caller.tenant, session_id).map_err(Error::from)?;
    Ok((caller, key))
}

impl GrpcService {
    pub fn new(manager: Arc<SessionManager>, drain_expired: CancellationToken, streams: TaskTracker) -> Self {
        Self { manager, drain_expired, streams }
    }

    /// One frame through the session rules.
    async fn frame(
        manager: &SessionManager,
        session: &Session,
        caller: &Caller,
        frame: pb::Frame,
    ) -> Result<pb::TrackResponse, Error> {
        let received = Instant::now();
        let r = manager.answer(session, caller, wire::frame_from_proto(frame), received).await?;
        Ok(wire::response_from_result(&session.key().id, &r))
    }
}

type TrackStream = Pin<Box<dyn Stream<Item = Result<pb::TrackResponse, Status>> + Send>>;
type FleetStream = Pin<Box<dyn Stream<Item = Result<pb::FleetUpdate, Status>> + Send>>;

fn fleet_to_proto(u: &super::fleet::FleetUpdateJson, skipped: u64) -> pb::FleetUpdate {
    pb::FleetUpdate {
        kind: u.kind.clone(),
        time: u.time,
        tracks: u
            .tracks
            .iter()
            .map(|t| pb::FleetTrack {
                fleet_id: t.fleet_id,
                map: Some(pb::MapMotion { x: t.x, y: t.y, vx: t.vx, vy: t.vy }),
                cov_xx: t.covariance[0],
                cov_xy: t.covariance[1],
                cov_yy: t.covariance[2],
                active: t.active,
                last_seen: t.last_seen,
                feeds: t
                    .feeds
                    .iter()
                    .map(|f| pb::FleetFeed { session_id: f.session_id.clone(), track_id: f.track_id })
                    .collect(),
            })
            .collect(),
        removed: u.removed.clone(),
        skipped,
    }
}

#[tonic::async_trait]
impl TrackingService for GrpcService {
    type TrackStream = TrackStream;
    type WatchFleetStream = FleetStream;

    async fn watch_fleet(&self, request: Request<pb::WatchFleetRequest>) -> Result<Response<FleetStream>, Status> {
        use tokio::sync::broadcast::error::RecvError;
        let caller = caller(&request)?;
        let fleet = self.manager.fleet_or_refuse()?.clone();
        let place = self.manager.events().subscribe_fleet(&caller)?;
        let tenant = caller.tenant.to_string();
        let (snapshot, mut rx) = fleet.subscribe(&tenant)?;
        let (tx, out) = mpsc::channel(16);
        let events = self.manager.events().clone();
        let drain_expired = self.drain_expired.clone();
        self.streams.spawn(async move {
            let _place = place;
            let shutdown = events.shutdown.clone();
            if tx.send(Ok(fleet_to_proto(&snapshot, 0))).await.is_err() {
                return;
            }
            loop {
                let message = tokio::select! {
                    _ = shutdown.cancelled() => return,
                    _ = drain_expired.cancelled() => return,
                    _ = caller.identity.revoked() => {
                        Err(Status::unauthenticated("the credential of this stream was revoked"))
                    }
                    _ = tx.closed() => return,
                    update = rx.recv() => match update {
                        Ok(u) => Ok(fleet_to_proto(&u.body, 0)),
                        Err(RecvError::Lagged(n)) => {
                            events.skipped(n);
                            fleet.snapshot(&tenant).map(|s| fleet_to_proto(&s, n)).map_err(Status::from)
                        }
                        Err(RecvError::Closed) => return,
                    },
                };
                let end = message.is_err();
                if tx.send(message).await.is_err() || end {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn track(&self, request: Request<Streaming<pb::TrackRequest>>) -> Result<Response<TrackStream>, Status> {
        let caller = caller(&request)?;
        let mut inbound = request.into_inner();
        let open = match inbound.message().await? {
            Some(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }) => open,
            Some(_) => return Err(Status::invalid_argument("the first message of a Track stream must be `open`")),
            None => return Err(Status::invalid_argument("the stream ended before its `open` message")),
        };
        let key = SessionKey::new(&caller.tenant, &open.session_id).map_err(Error::from)?;
        let (session, attached) = self.manager.attach_for(&caller, key, wire::spec_from_open(&open)).await?;
        let (tx, rx) = mpsc::channel(self.manager.config().limits.stream_buffer);
        let manager = self.manager.clone();
        let drain_expired = self.drain_expired.clone();
        let span = info_span!("stream", session = %session.key().id, attached);
        self.streams.spawn(
            async move {
                let _attachment = session.attach();
                manager.metrics().open_streams.inc();
                let mut resumed_from = session.resumed_from();
                let mut last_index: Option<u64> = None;
                // Made once for the stream, not once a message: each new
                // wait registers with its token and each dropped one leaves.
                let drained = drain_expired.cancelled();
                let identity = caller.identity.clone();
                let revoked = identity.revoked();
                tokio::pin!(drained, revoked);
                loop {
                    let next = tokio::select! {
                        biased;
                        _ = &mut drained => {
                            let _ = tx.send(Err(Status::unavailable("the server is shutting down"))).await;
                            break;
                        }
                        // A reload removed or changed this stream's
                        // credential: it ends, as a new call would be refused.
                        _ = &mut revoked => {
                            let _ = tx.send(Err(Status::unauthenticated("the credential of this stream was revoked"))).await;
                            break;
                        }
                        next = inbound.message() => next,
                    };
                    let reply = match next {
                        Ok(Some(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame)) })) => {
                            let frame_index = frame.frame_index;
                            last_index = Some(frame_index);
                            let mut response = match Self::frame(&manager, &session, &caller, frame).await {
                                Ok(response) => response,
                                // In-band: this frame was rejected, the stream goes on.
                                Err(e) => wire::response_from_error(&session.key().id, frame_index, &e),
                            };
                            response.resumed_from_frame = resumed_from.take();
                            Ok(response)
                        }
                        // Re-sending `open` for the same session is harmless
                        // (a client that reconnects its logic, or a load
                        // tool that cycles its messages); it gets no response.
                        Ok(Some(pb::TrackRequest { kind: Some(track_request::Kind::Open(o)) }))
                            if o.session_id == session.key().id =>
                        {
                            continue;
                        }
                        Ok(Some(pb::TrackRequest { kind: Some(track_request::Kind::Open(_)) })) => {
                            Err(Status::invalid_argument("a Track stream serves one session; `open` named another"))
                        }
                        Ok(Some(pb::TrackRequest { kind: None })) => {
                            Err(Status::invalid_argument("a TrackRequest must carry `open` or `frame`"))
                        }
                        // Half-close: every frame already has its response queued.
                        Ok(None) => break,
                        Err(status) => match unreadable_request(&status, manager.config().limits.max_message_bytes) {
                            // The stream ends with what could not be read,
                            // never with OK after the last good frame.
                            Some(refusal) => Err(match last_index {
                                Some(i) => Status::new(
                                    refusal.code(),
                                    format!("{} (after frame_index {i})", refusal.message()),
                                ),
                                None => refusal,
                            }),
                            None => {
                                debug!(%status, "client stream error");
                                break;
                            }
                        },
                    };
                    let end = reply.is_err();
                    if tx.send(reply).await.is_err() || end {
                        break;
                    }
                }
                manager.metrics().open_streams.dec();
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn track_frame(
        &self,
        request: Request<pb::TrackFrameRequest>,
    ) -> Result<Response<pb::TrackResponse>, Status> {
        let (caller, key) = key(&request, &request.get_ref().session_id)?;
        let frame = request.into_inner().frame.ok_or_else(|| Status::invalid_argument("frame is required"))?;
        let session = self.manager.live_or_stored(&caller, &key).await?;
        Ok(Response::new(Self::frame(&self.manager, &session, &caller, frame).await?))
    }

    async fn create_session(
        &self,
        request: Request<pb::CreateSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let open = request.get_ref().open.as_ref().ok_or_else(|| Status::invalid_argument("open is required"))?;
        let (caller, key) = key(&request, &open.session_id)?;
        let (session, _) = self.manager.attach_for(&caller, key, wire::spec_from_open(open)).await?;
        Ok(Response::new(wire::session_to_proto(&session.info())))
    }

    async fn get_session(&self, request: Request<pb::GetSessionRequest>) -> Result<Response<pb::Session>, Status> {
        let (_, key) = key(&request, &request.get_ref().session_id)?;
        Ok(Response::new(wire::session_to_proto(&self.manager.info(&key).await?)))
    }

    async fn list_sessions(
        &self,
        request: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        let caller = caller(&request)?;
        let sessions = self.manager.list(&caller.tenant).await?.iter().map(wire::session_to_proto).collect();
        Ok(Response::new(pb::ListSessionsResponse { sessions }))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let (caller, key) = key(&request, &request.get_ref().session_id)?;
        self.manager.close_for(&caller, &key, request.get_ref().purge).await?;
        Ok(Response::new(pb::CloseSessionResponse { closed: true }))
    }

    async fn get_track_history(
        &self,
        request: Request<pb::TrackHistoryRequest>,
    ) -> Result<Response<pb::TrackHistoryResponse>, Status> {
        let (_, key) = key(&request, &request.get_ref().session_id)?;
        let r = request.into_inner();
        let (frames, next) = self.manager.history(&key, r.from_frame, r.to_frame, r.limit).await?;
        Ok(Response::new(wire::history_to_proto(frames, next)))
    }
}
