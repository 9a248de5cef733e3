//! The connections behind both front doors: accepting without spinning at
//! the descriptor limit, and the timeouts and limits that keep a slow or
//! hostile client from holding sockets, memory or workers.
//!
//! - Accepting: an accept error (out of descriptors, most often) waits with
//!   a growing pause instead of retrying at once; tonic's own loop retries
//!   at once, which spins a worker at 100 % while health checks time out.
//! - Every connection: no byte read or written, or a write that cannot
//!   complete, for `limits.idle_timeout_secs` closes it
//!   (`tokio-io-timeout`). A completed write counts as life because an
//!   event-stream subscriber legitimately sends nothing while its stream's
//!   keep-alives reach it. HTTP/2 keepalive pings make a live but quiet
//!   client's connection busy, so only a dead or hostile one reaches it.
//! - HTTP/1: the request head must arrive within
//!   `limits.header_read_timeout_secs` (slowloris); a whole request, body
//!   included, within `limits.request_timeout_secs`.
//! - HTTP/2, both doors: keepalive pings, and at most
//!   `limits.max_concurrent_streams` streams per connection.
//! - Bodies: a declared length over `limits.max_message_bytes` is refused
//!   before a byte of the body is read (HTTP), and the bodies (HTTP, by
//!   declared length) and messages (gRPC, by length prefix) over
//!   [`SMALL_BODY_BYTES`] being received at once may hold at most
//!   `limits.max_body_bytes_in_flight` together; one that does not fit is
//!   refused at once (429 / RESOURCE_EXHAUSTED), so that memory is bounded by
//!   the limits rather than by how many clients send large bodies.

use super::config::Limits;
use super::tls::{PeerSubjects, Tls, certificate_subjects};
use crate::Error;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, mpsc};
use tokio_io_timeout::TimeoutStream;
use tokio_rustls::server::TlsStream;
use tokio_util::sync::CancellationToken;
use tracing::{debug, warn};

/// Bodies and messages up to this size (frames of detections) are not
/// counted against `limits.max_body_bytes_in_flight`; larger ones hold their
/// size of it, in units of this size, while they are received.
pub const SMALL_BODY_BYTES: u64 = 64 << 10;

/// The budget of bodies in flight, in units of [`SMALL_BODY_BYTES`].
#[derive(Clone)]
pub struct BodyBudget {
    units: Arc<Semaphore>,
    max_bytes: usize,
}

impl BodyBudget {
    fn new(max_bytes: usize) -> Self {
        let units = (max_bytes as u64 / SMALL_BODY_BYTES).min(u64::from(u32::MAX)) as usize;
        Self { units: Arc::new(Semaphore::new(units.max(1))), max_bytes }
    }

    /// Room for a body of `bytes`, held until the permit drops; `None` when
    /// the bodies in flight leave no room (or `bytes` is small: no permit).
    fn reserve(&self, bytes: u64) -> Result<Option<tokio::sync::OwnedSemaphorePermit>, Error> {
        if bytes <= SMALL_BODY_BYTES {
            return Ok(None);
        }
        let units = bytes.div_ceil(SMALL_BODY_BYTES).min(u64::from(u32::MAX)) as u32;
        self.units.clone().try_acquire_many_owned(units).map(Some).map_err(|_| {
            Error::ResourceExhausted(format!(
                "a body of {bytes} bytes does not fit limits.max_body_bytes_in_flight ({} bytes) beside the \
                 bodies being received; retry",
                self.max_bytes
            ))
        })
    }
}

/// An accepted TCP connection with its idle timeouts.
pub struct Conn {
    inner: Pin<Box<TimeoutStream<TcpStream>>>,
    local: Option<SocketAddr>,
    remote: Option<SocketAddr>,
    idle: Duration,
}

impl Conn {
    /// Bytes went out: the peer takes them, so the read side's idle clock
    /// starts again.
    fn wrote(&mut self, written: &Poll<io::Result<usize>>) {
        if matches!(written, Poll::Ready(Ok(n)) if *n > 0) {
            let idle = self.idle;
            self.inner.as_mut().set_read_timeout_pinned(Some(idle));
        }
    }
}

impl AsyncRead for Conn {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        self.get_mut().inner.as_mut().poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let written = this.inner.as_mut().poll_write(cx, buf);
        this.wrote(&written);
        written
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        self.get_mut().inner.as_mut().poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        self.get_mut().inner.as_mut().poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let written = this.inner.as_mut().poll_write_vectored(cx, bufs);
        this.wrote(&written);
        written
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        tonic::transport::server::TcpConnectInfo { local_addr: self.local, remote_addr: self.remote }
    }
}

fn secs(v: f64) -> Duration {
    Duration::from_secs_f64(v)
}

/// Accepts connections until `stop`, each with TCP_NODELAY (frames are small
/// messages answered one by one: Nagle and delayed ACKs would add
/// milliseconds to a round trip) and the idle timeouts.
pub fn accept(listener: TcpListener, limits: &Limits, stop: CancellationToken) -> mpsc::Receiver<Conn> {
    let (tx, rx) = mpsc::channel(64);
    let idle = secs(limits.idle_timeout_secs);
    tokio::spawn(async move {
        let mut pause = Duration::ZERO;
        loop {
            let accepted = tokio::select! {
                _ = stop.cancelled() => return,
                accepted = listener.accept() => accepted,
            };
            let (tcp, remote) = match accepted {
                Ok(accepted) => accepted,
                Err(e) => {
                    pause = (pause * 2).clamp(Duration::from_millis(10), Duration::from_secs(1));
                    if pause == Duration::from_secs(1) || pause == Duration::from_millis(10) {
                        warn!(error = %e, pause_ms = pause.as_millis() as u64, "accept failed; pausing");
                    }
                    tokio::select! {
                        _ = stop.cancelled() => return,
                        _ = tokio::time::sleep(pause) => continue,
                    }
                }
            };
            pause = Duration::ZERO;
            let _ = tcp.set_nodelay(true);
            let local = tcp.local_addr().ok();
            let mut timed = TimeoutStream::new(tcp);
            timed.set_read_timeout(Some(idle));
            timed.set_write_timeout(Some(idle));
            if tx.send(Conn { inner: Box::pin(timed), local, remote: Some(remote), idle }).await.is_err() {
                return;
            }
        }
    });
    rx
}

/// The TLS handshake of each accepted connection (within 10 s), off the
/// accept loop so that a slow handshake holds up nobody else.
pub fn handshake(tls: Arc<Tls>, mut accepted: mpsc::Receiver<Conn>) -> mpsc::Receiver<TlsStream<Conn>> {
    let (tx, rx) = mpsc::channel(64);
    tokio::spawn(async move {
        while let Some(conn) = accepted.recv().await {
            if tx.is_closed() {
                return;
            }
            let acceptor = tls.acceptor();
            let tx = tx.clone();
            let remote = conn.remote;
            tokio::spawn(async move {
                match tokio::time::timeout(Duration::from_secs(10), acceptor.accept(conn)).await {
                    Ok(Ok(stream)) => {
                        let _ = tx.send(stream).await;
                    }
                    // A plaintext client, a wrong CA, a missing client
                    // certificate: the client sees the handshake fail.
                    Ok(Err(e)) => debug!(?remote, error = %e, "TLS handshake refused"),
                    Err(_) => debug!(?remote, "TLS handshake timed out"),
                }
            });
        }
    });
    rx
}

/// What the HTTP door needs of a connection: its bytes and the client
/// certificate's subjects.
pub trait HttpIo: AsyncRead + AsyncWrite + Unpin + Send + 'static {
    fn subjects(&self) -> PeerSubjects;
    fn remote(&self) -> Option<SocketAddr>;
}

impl HttpIo for Conn {
    fn subjects(&self) -> PeerSubjects {
        PeerSubjects::default()
    }

    fn remote(&self) -> Option<SocketAddr> {
        self.remote
    }
}

impl HttpIo for TlsStream<Conn> {
    fn remote(&self) -> Option<SocketAddr> {
        self.get_ref().0.remote
    }

    fn subjects(&self) -> PeerSubjects {
        let (_, session) = self.get_ref();
        let subjects =
            session.peer_certificates().and_then(|c| c.first()).map(certificate_subjects).unwrap_or_default();
        PeerSubjects(Arc::new(subjects))
    }
}

/// The request line and headers of one request, at most, on both doors.
pub const MAX_REQUEST_HEAD_BYTES: usize = 64 * 1024;

/// Serves the HTTP door (HTTP/1.1 and h2c or h2) on the connections from
/// `incoming` until `stop`; then lets open requests finish for up to `drain`.
pub async fn serve_http<IO: HttpIo>(
    mut incoming: mpsc::Receiver<IO>,
    app: axum::Router,
    limits: &Limits,
    stop: CancellationToken,
    drain: Duration,
) -> io::Result<()> {
    let mut builder = auto::Builder::new(TokioExecutor::new());
    // The request line and headers are bounded (hyper answers 431 past
    // it): a method or a path of 60 000 bytes is no request this service
    // serves, and must not be read into memory for each connection.
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(secs(limits.header_read_timeout_secs))
        .max_buf_size(MAX_REQUEST_HEAD_BYTES);
    builder
        .http2()
        .max_header_list_size(MAX_REQUEST_HEAD_BYTES as u32)
        .timer(TokioTimer::new())
        .keep_alive_interval(Some(secs(limits.keepalive_interval_secs)))
        .keep_alive_timeout(secs(limits.keepalive_timeout_secs))
        .max_concurrent_streams(limits.max_concurrent_streams);
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    loop {
        let io = tokio::select! {
            _ = stop.cancelled() => break,
            io = incoming.recv() => match io {
                Some(io) => io,
                None => break,
            },
        };
        let subjects = ConnectInfo(io.subjects());
        let client = io.remote().map(super::layers::ClientAddr);
        let app = app.clone();
        let service = hyper::service::service_fn(move |mut request: hyper::Request<hyper::body::Incoming>| {
            request.extensions_mut().insert(subjects.clone());
            if let Some(client) = client {
                request.extensions_mut().insert(client);
            }
            let mut app = app.clone();
            async move { tower::Service::call(&mut app, request.map(axum::body::Body::new)).await }
        });
        let connection = builder.serve_connection_with_upgrades(TokioIo::new(io), service).into_owned();
        let connection = graceful.watch(connection);
        tokio::spawn(async move {
            if let Err(e) = connection.await {
                debug!(error = %e, "HTTP connection ended with an error");
            }
        });
    }
    drop(incoming);
    if tokio::time::timeout(drain, graceful.shutdown()).await.is_err() {
        debug!("HTTP connections still open after the drain; closing them");
    }
    Ok(())
}

/// The HTTP door's request limits, as an axum middleware: a declared length
/// over the message limit is refused at once, a large body must fit the
/// budget of bodies in flight (refused at once when it does not: nothing
/// waits holding a connection), and every request, body included, has
/// `limits.request_timeout_secs`.
#[derive(Clone)]
pub struct BodyLimits {
    max_message_bytes: u64,
    budget: BodyBudget,
    request_timeout: Duration,
}

impl BodyLimits {
    pub fn new(limits: &Limits) -> Self {
        Self {
            max_message_bytes: limits.max_message_bytes as u64,
            budget: BodyBudget::new(limits.max_body_bytes_in_flight),
            request_timeout: secs(limits.request_timeout_secs),
        }
    }

    pub async fn check(
        axum::extract::State(limits): axum::extract::State<BodyLimits>,
        request: axum::extract::Request,
        next: axum::middleware::Next,
    ) -> axum::response::Response {
        use axum::response::IntoResponse;
        // hyper knows a body's length from content-length, and that there
        // is none from an HTTP/1 request without one or an HTTP/2 HEADERS
        // frame that ends the stream.
        let body = request.body();
        let (has_body, hint) = (!http_body::Body::is_end_stream(body), http_body::Body::size_hint(body));
        if hint.lower() > limits.max_message_bytes {
            return super::wire::errors::ApiError::from(Error::TooLarge(format!(
                "the body declares {} bytes; limits.max_message_bytes is {}",
                hint.lower(),
                limits.max_message_bytes
            )))
            .into_response();
        }
        // A body of undeclared length may grow to the message limit.
        let size = if has_body { hint.upper().unwrap_or(limits.max_message_bytes) } else { 0 };
        let _room = match limits.budget.reserve(size) {
            Ok(room) => room,
            Err(e) => return super::wire::errors::ApiError::from(e).into_response(),
        };
        match tokio::time::timeout(limits.request_timeout, next.run(request)).await {
            Ok(response) => response,
            Err(_) => super::wire::errors::ApiError::from(Error::DeadlineExceeded(format!(
                "the request took longer than limits.request_timeout_secs ({} s), body included",
                limits.request_timeout.as_secs_f64()
            )))
            .into_response(),
        }
    }
}

/// The gRPC door's share of the budget of bodies in flight: a message whose
/// length prefix declares more than [`SMALL_BODY_BYTES`] holds its size of
/// the same budget as the HTTP bodies while its bytes arrive, or is refused
/// with RESOURCE_EXHAUSTED naming `limits.max_body_bytes_in_flight`. tonic
/// buffers each message whole before decoding it, so without this,
/// concurrent large messages on many streams add up without bound.
#[derive(Clone)]
pub struct MessageGateLayer {
    budget: BodyBudget,
}

impl MessageGateLayer {
    pub fn new(limits: &BodyLimits) -> Self {
        Self { budget: limits.budget.clone() }
    }
}

impl<S> tower::Layer<S> for MessageGateLayer {
    type Service = MessageGate<S>;

    fn layer(&self, inner: S) -> MessageGate<S> {
        MessageGate { inner, layer: self.clone() }
    }
}

#[derive(Clone)]
pub struct MessageGate<S> {
    inner: S,
    layer: MessageGateLayer,
}

impl<S> tower::Service<http::Request<tonic::body::Body>> for MessageGate<S>
where
    S: tower::Service<http::Request<tonic::body::Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<tonic::body::Body>) -> Self::Future {
        let layer = self.layer.clone();
        self.inner.call(request.map(|body| {
            tonic::body::Body::new(GatedBody { body, frames: MessageFrames::default(), permit: None, layer })
        }))
    }
}

/// Where the byte stream of gRPC messages stands: inside a message's
/// 5-byte prefix, or `remaining` bytes into its payload.
#[derive(Default)]
struct MessageFrames {
    prefix: [u8; 5],
    have: usize,
    remaining: u64,
}

pin_project_lite::pin_project! {
    struct GatedBody {
        #[pin]
        body: tonic::body::Body,
        frames: MessageFrames,
        permit: Option<tokio::sync::OwnedSemaphorePermit>,
        layer: MessageGateLayer,
    }
}

impl http_body::Body for GatedBody {
    type Data = bytes::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let polled = match this.body.poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => frame,
            Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e))),
            Poll::Ready(None) => return Poll::Ready(None),
            Poll::Pending => return Poll::Pending,
        };
        if let Some(data) = polled.data_ref() {
            let mut rest = &data[..];
            let frames = this.frames;
            while !rest.is_empty() {
                if frames.remaining > 0 {
                    let n = (frames.remaining as usize).min(rest.len());
                    frames.remaining -= n as u64;
                    rest = &rest[n..];
                    if frames.remaining == 0 {
                        *this.permit = None;
                    }
                    continue;
                }
                let n = (5 - frames.have).min(rest.len());
                frames.prefix[frames.have..frames.have + n].copy_from_slice(&rest[..n]);
                frames.have += n;
                rest = &rest[n..];
                if frames.have < 5 {
                    break;
                }
                frames.have = 0;
                let length =
                    u32::from_be_bytes([frames.prefix[1], frames.prefix[2], frames.prefix[3], frames.prefix[4]]);
                frames.remaining = u64::from(length);
                match this.layer.budget.reserve(frames.remaining) {
                    Ok(room) => *this.permit = room,
                    Err(e) => return Poll::Ready(Some(Err(tonic::Status::resource_exhausted(e.to_string())))),
                }
            }
        }
        Poll::Ready(Some(Ok(polled)))
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;

    fn message(len: usize) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend((len as u32).to_be_bytes());
        m.extend(std::iter::repeat_n(7u8, len));
        m
    }

    /// A gated body over `chunks`, and the budget's units it draws from.
    fn gated(chunks: Vec<Vec<u8>>, budget_bytes: usize) -> (GatedBody, Arc<Semaphore>) {
        let budget = BodyBudget::new(budget_bytes);
        let units = budget.units.clone();
        let stream = tokio_stream::iter(chunks.into_iter().map(|c| Ok::<_, std::io::Error>(bytes::Bytes::from(c))));
        let body = tonic::body::Body::new(axum::body::Body::from_stream(stream));
        (GatedBody { body, frames: MessageFrames::default(), permit: None, layer: MessageGateLayer { budget } }, units)
    }

    #[tokio::test]
    async fn a_large_message_holds_its_size_of_the_budget_while_its_bytes_arrive() {
        let big = message(1 << 20);
        // The prefix split across chunks, the payload in three.
        let mut chunks = vec![big[..3].to_vec(), big[3..1000].to_vec()];
        chunks.push(big[1000..500_000].to_vec());
        chunks.push(big[500_000..].to_vec());
        chunks.push(message(10));
        let (mut body, units) = gated(chunks, 4 << 20);
        let all = units.available_permits();
        assert_eq!(all, 64, "4 MiB in 64 KiB units");
        body.frame().await.unwrap().unwrap();
        assert_eq!(units.available_permits(), all, "only 3 prefix bytes seen");
        body.frame().await.unwrap().unwrap();
        assert_eq!(units.available_permits(), all - 16, "the prefix declares 1 MiB");
        body.frame().await.unwrap().unwrap();
        assert_eq!(units.available_permits(), all - 16);
        body.frame().await.unwrap().unwrap();
        assert_eq!(units.available_permits(), all, "released once the message is through");
        body.frame().await.unwrap().unwrap();
        assert_eq!(units.available_permits(), all, "a small message takes none");
        assert!(body.frame().await.is_none());
    }

    #[tokio::test]
    async fn a_message_that_does_not_fit_the_budget_is_refused_naming_it() {
        let (mut body, units) = gated(vec![message(3 << 20)], 4 << 20);
        let _held = units.clone().try_acquire_many_owned(32).unwrap();
        let e = body.frame().await.unwrap().unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("limits.max_body_bytes_in_flight"), "{e:?}");
    }
}
