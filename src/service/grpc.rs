//! The gRPC front door (tonic).

use super::convert;
use super::proto::tracking_service_server::TrackingService;
use super::proto::{self as pb, track_request};
use super::sessions::{Session, SessionKey, SessionManager};
use crate::Error;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::{Instrument, debug, info_span};

#[derive(Clone)]
pub struct GrpcService {
    manager: Arc<SessionManager>,
    /// Flips to true when the drain timeout has passed: open streams close
    /// with UNAVAILABLE.
    drain_expired: watch::Receiver<bool>,
}

impl GrpcService {
    pub fn new(manager: Arc<SessionManager>, drain_expired: watch::Receiver<bool>) -> Self {
        Self { manager, drain_expired }
    }

    fn key(&self, session_id: &str) -> Result<SessionKey, Error> {
        SessionKey::new(&self.manager.config().sessions.default_tenant, session_id)
    }

    /// One frame, errors in-band.
    async fn frame_response(manager: &SessionManager, session: &Session, frame: pb::Frame) -> pb::TrackResponse {
        let start = Instant::now();
        let frame_index = frame.frame_index;
        let result = match convert::frame_from_proto(frame) {
            Ok(f) => manager.track_frame(session, f).await,
            Err(e) => {
                // the manager counts what it rejects; this never reached it
                manager.metrics().count_error(e.code_name());
                Err(e)
            }
        };
        let result = match result {
            Ok(r) => manager.wait_durable(&r).await.map(|()| r),
            Err(e) => Err(e),
        };
        match result {
            Ok(r) => {
                let server_us = start.elapsed().as_micros() as u64;
                manager.metrics().frame_seconds.observe(start.elapsed().as_secs_f64());
                convert::response_from_result(&session.key.id, &r, server_us)
            }
            Err(e) => convert::response_from_error(&session.key.id, frame_index, &e),
        }
    }
}

type TrackStream = Pin<Box<dyn Stream<Item = Result<pb::TrackResponse, Status>> + Send>>;

#[tonic::async_trait]
impl TrackingService for GrpcService {
    type TrackStream = TrackStream;

    async fn track(&self, request: Request<Streaming<pb::TrackRequest>>) -> Result<Response<TrackStream>, Status> {
        let mut inbound = request.into_inner();
        let open = match inbound.message().await? {
            Some(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }) => open,
            Some(_) => return Err(Status::invalid_argument("the first message of a Track stream must be `open`")),
            None => return Err(Status::invalid_argument("the stream ended before its `open` message")),
        };
        let key = self.key(&open.session_id)?;
        let (session, attached) = self.manager.attach(key, convert::spec_from_open(&open)).await.inspect_err(|e| {
            self.manager.metrics().count_error(e.code_name());
        })?;
        let (tx, rx) = mpsc::channel(self.manager.config().limits.stream_buffer);
        let manager = self.manager.clone();
        let mut drain_expired = self.drain_expired.clone();
        let span = info_span!("stream", session = %session.key.id, attached);
        tokio::spawn(
            async move {
                let _attachment = session.attach();
                manager.metrics().open_streams.inc();
                let mut resumed_from = session.resumed_from;
                // One future for the whole stream: registering a fresh waiter
                // on the watch channel for every frame costs more than the
                // frame's own bookkeeping.
                let drain = async move {
                    let _ = drain_expired.wait_for(|expired| *expired).await;
                };
                tokio::pin!(drain);
                loop {
                    let next = tokio::select! {
                        biased;
                        _ = &mut drain => {
                            let _ = tx.send(Err(Status::unavailable("the server is shutting down"))).await;
                            break;
                        }
                        next = inbound.message() => next,
                    };
                    let reply = match next {
                        Ok(Some(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame)) })) => {
                            let mut response = Self::frame_response(&manager, &session, frame).await;
                            response.resumed_from_frame = resumed_from.take();
                            Ok(response)
                        }
                        // Re-sending `open` for the same session is harmless
                        // (a client that reconnects its logic, or a load
                        // tool that cycles its messages); it gets no response.
                        Ok(Some(pb::TrackRequest { kind: Some(track_request::Kind::Open(o)) }))
                            if o.session_id == session.key.id =>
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
                        // tonic's own answer to an oversized message is
                        // OUT_OF_RANGE; the service's contract is
                        // RESOURCE_EXHAUSTED naming the limit.
                        Err(status) if status.code() == tonic::Code::OutOfRange => {
                            Err(Status::resource_exhausted(format!(
                                "a request is larger than limits.max_message_bytes ({} bytes): {}",
                                manager.config().limits.max_message_bytes,
                                status.message()
                            )))
                        }
                        Err(status) => {
                            debug!(%status, "client stream error");
                            break;
                        }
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
        let request = request.into_inner();
        let frame = request.frame.ok_or_else(|| Status::invalid_argument("frame is required"))?;
        let session = self.manager.get(&self.key(&request.session_id)?).inspect_err(|e| {
            self.manager.metrics().count_error(e.code_name());
        })?;
        let response = Self::frame_response(&self.manager, &session, frame).await;
        match &response.error {
            Some(e) => Err(Status::new(code_from_name(&e.code), e.message.clone())),
            None => Ok(Response::new(response)),
        }
    }

    async fn create_session(
        &self,
        request: Request<pb::CreateSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let open = request.into_inner().open.ok_or_else(|| Status::invalid_argument("open is required"))?;
        let (session, _) = self.manager.attach(self.key(&open.session_id)?, convert::spec_from_open(&open)).await?;
        Ok(Response::new(convert::session_to_proto(&session.info())))
    }

    async fn get_session(&self, request: Request<pb::GetSessionRequest>) -> Result<Response<pb::Session>, Status> {
        let session = self.manager.get(&self.key(&request.into_inner().session_id)?)?;
        Ok(Response::new(convert::session_to_proto(&session.info())))
    }

    async fn list_sessions(
        &self,
        _request: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        let tenant = &self.manager.config().sessions.default_tenant;
        let sessions = self.manager.list(tenant).iter().map(convert::session_to_proto).collect();
        Ok(Response::new(pb::ListSessionsResponse { sessions }))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        self.manager.close(&self.key(&request.into_inner().session_id)?)?;
        Ok(Response::new(pb::CloseSessionResponse { closed: true }))
    }

    async fn get_track_history(
        &self,
        request: Request<pb::TrackHistoryRequest>,
    ) -> Result<Response<pb::TrackHistoryResponse>, Status> {
        let r = request.into_inner();
        let (frames, next) = self.manager.history(&self.key(&r.session_id)?, r.from_frame, r.to_frame, r.limit).await?;
        Ok(Response::new(convert::history_to_proto(frames, next)))
    }
}

fn code_from_name(name: &str) -> tonic::Code {
    use tonic::Code::*;
    [InvalidArgument, FailedPrecondition, NotFound, ResourceExhausted, Unavailable, Aborted, Internal]
        .into_iter()
        .find(|c| crate::error::code_name(*c) == name)
        .unwrap_or(Unknown)
}
