//! The connections behind both front doors: accepting without spinning at
//! the descriptor limit, and the timeouts and limits that keep a slow or
//! hostile client from holding sockets, memory or workers.
//!
//! - Accepting: an accept error (out of descriptors, most often) waits with
//!   a growing pause instead of retrying at once; tonic's own loop retries
//!   at once, which spins a worker at 100 % while health checks time out.
//! - Every connection: no byte read, or a write that cannot complete, for
//!   `limits.idle_timeout_secs` closes it (`tokio-io-timeout`). HTTP/2
//!   keepalive pings make a live but quiet client's connection busy, so only
//!   a dead or hostile one reaches it.
//! - HTTP/1: the request head must arrive within
//!   `limits.header_read_timeout_secs` (slowloris); a whole request, body
//!   included, within `limits.request_timeout_secs`.
//! - HTTP/2, both doors: keepalive pings, and at most
//!   `limits.max_concurrent_streams` streams per connection.
//! - Bodies (HTTP door): a declared length over `limits.max_message_bytes`
//!   is refused before a byte of the body is read, and at most
//!   `limits.max_large_bodies` bodies over [`LARGE_BODY_BYTES`] (or of
//!   undeclared length) are read at once, so that memory stays bounded by the
//!   limits rather than by how many clients send large bodies.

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

/// A body larger than this (declared, or of undeclared length) takes one of
/// `limits.max_large_bodies` permits while it is read and handled.
pub const LARGE_BODY_BYTES: u64 = 1 << 20;

/// An accepted TCP connection with its idle timeouts.
pub struct Conn {
    inner: Pin<Box<TimeoutStream<TcpStream>>>,
    local: Option<SocketAddr>,
    remote: Option<SocketAddr>,
}

impl AsyncRead for Conn {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        self.get_mut().inner.as_mut().poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        self.get_mut().inner.as_mut().poll_write(cx, buf)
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
        self.get_mut().inner.as_mut().poll_write_vectored(cx, bufs)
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
            if tx.send(Conn { inner: Box::pin(timed), local, remote: Some(remote) }).await.is_err() {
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
}

impl HttpIo for Conn {
    fn subjects(&self) -> PeerSubjects {
        PeerSubjects::default()
    }
}

impl HttpIo for TlsStream<Conn> {
    fn subjects(&self) -> PeerSubjects {
        let (_, session) = self.get_ref();
        let subjects =
            session.peer_certificates().and_then(|c| c.first()).map(certificate_subjects).unwrap_or_default();
        PeerSubjects(Arc::new(subjects))
    }
}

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
    builder.http1().timer(TokioTimer::new()).header_read_timeout(secs(limits.header_read_timeout_secs));
    builder
        .http2()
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
        let app = app.clone();
        let service = hyper::service::service_fn(move |mut request: hyper::Request<hyper::body::Incoming>| {
            request.extensions_mut().insert(subjects.clone());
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
/// over the message limit is refused at once, a large body waits for no
/// one (it is refused while `limits.max_large_bodies` are being read), and
/// every request, body included, has `limits.request_timeout_secs`.
#[derive(Clone)]
pub struct BodyLimits {
    max_message_bytes: u64,
    large_bodies: Arc<Semaphore>,
    max_large_bodies: usize,
    request_timeout: Duration,
}

impl BodyLimits {
    pub fn new(limits: &Limits) -> Self {
        Self {
            max_message_bytes: limits.max_message_bytes as u64,
            large_bodies: Arc::new(Semaphore::new(limits.max_large_bodies)),
            max_large_bodies: limits.max_large_bodies,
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
            return super::http::ApiError::from(Error::TooLarge(format!(
                "the body declares {} bytes; limits.max_message_bytes is {}",
                hint.lower(),
                limits.max_message_bytes
            )))
            .into_response();
        }
        let large = has_body && hint.upper().is_none_or(|n| n > LARGE_BODY_BYTES);
        let _permit = if large {
            match limits.large_bodies.clone().try_acquire_owned() {
                Ok(permit) => Some(permit),
                Err(_) => {
                    return super::http::ApiError::from(Error::ResourceExhausted(format!(
                        "limits.max_large_bodies ({}) bodies over {LARGE_BODY_BYTES} bytes are being read; retry",
                        limits.max_large_bodies
                    )))
                    .into_response();
                }
            }
        } else {
            None
        };
        match tokio::time::timeout(limits.request_timeout, next.run(request)).await {
            Ok(response) => response,
            Err(_) => super::http::ApiError::from(Error::DeadlineExceeded(format!(
                "the request took longer than limits.request_timeout_secs ({} s), body included",
                limits.request_timeout.as_secs_f64()
            )))
            .into_response(),
        }
    }
}
