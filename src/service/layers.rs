//! What touches every request on both front doors, in one tower layer:
//! who is calling (the identity behind the credential, resolved once per
//! request or stream and handed to handlers in request extensions), whether
//! they may (the access table below), and the request metrics (count by
//! code, latency) per gRPC method and HTTP route. A refusal is answered here,
//! in the door's own form, through the one error table.

use super::auth::{Authenticator, Caller, Exposure, Identity, Role};
use super::metrics::Metrics;
use crate::Error;
use bytes::Bytes;
use http::{HeaderMap, Request, Response};
use http_body::{Body, Frame, SizeHint};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;
use tower::{Layer, Service};
use tracing::warn;

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// The header an admin names another tenant with.
pub const TENANT_HEADER: &str = "x-cylindtrack-tenant";

/// What a method or route asks of its caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Health and readiness (load balancers), the API's description.
    Open,
    /// Metrics or reflection: `auth.metrics` / `auth.reflection` decide.
    Exposed(Exposure),
    /// Any identity (a route that does not exist is answered after this).
    Authenticated,
    /// Get, list, history: a reader.
    Read,
    /// Open, attach, stream, frames, close: a writer.
    Write,
}

/// The access table of the gRPC methods, by path.
pub fn grpc_access(path: &str, auth: &Authenticator) -> Access {
    if path.starts_with("/grpc.health.v1.Health/") {
        return Access::Open;
    }
    if path.starts_with("/grpc.reflection.") {
        return Access::Exposed(auth.settings().reflection);
    }
    match path.strip_prefix("/cylindtrack.v1.TrackingService/") {
        Some("Track" | "TrackFrame" | "CreateSession" | "CloseSession") => Access::Write,
        Some("GetSession" | "ListSessions" | "GetTrackHistory") => Access::Read,
        _ => Access::Authenticated,
    }
}

/// The access table of the HTTP routes, by method and matched route.
pub fn http_access(method: &http::Method, route: Option<&str>, auth: &Authenticator) -> Access {
    use http::Method;
    match (method, route) {
        // The page itself holds no data; what it shows comes through the
        // read routes with the viewer's credentials.
        (&Method::GET, Some("/healthz" | "/readyz" | "/openapi.json" | "/ui" | "/ui/{asset}")) => Access::Open,
        (&Method::GET, Some("/metrics")) => Access::Exposed(auth.settings().metrics),
        (
            &Method::GET,
            Some(
                "/v1/sessions"
                | "/v1/sessions/{id}"
                | "/v1/sessions/{id}/tracks"
                | "/v1/sessions/{id}/events"
                | "/v1/sessions/{id}/image"
                | "/v1/events",
            ),
        ) => Access::Read,
        (&Method::POST, Some("/v1/sessions" | "/v1/sessions/{id}/frames" | "/v1/sessions/{id}/images")) => {
            Access::Write
        }
        (&Method::DELETE, Some("/v1/sessions/{id}")) => Access::Write,
        _ => Access::Authenticated,
    }
}

/// Resolves the caller of a request and checks it against `access`:
/// `Error::Unauthenticated` or `Error::PermissionDenied` when it may not.
pub fn authorize(
    auth: &Authenticator,
    access: Access,
    headers: &HeaderMap,
    peer_subjects: Option<&[String]>,
) -> Result<Caller, Error> {
    let open = matches!(access, Access::Open | Access::Exposed(Exposure::Open));
    let identity = match auth.resolve(headers, peer_subjects) {
        Ok(identity) => identity,
        Err(_) if open => Arc::new(Identity::anonymous("")),
        Err(refused) => return Err(refused),
    };
    let needed = match access {
        Access::Read => Some(Role::Reader),
        Access::Write => Some(Role::Writer),
        // Without credentials there are no admins: everything is open.
        Access::Exposed(Exposure::Admin) if auth.required() => Some(Role::Admin),
        _ => None,
    };
    if let Some(needed) = needed
        && identity.role < needed
    {
        return Err(Error::PermissionDenied(if needed == Role::Admin {
            format!(
                "identity {:?} is a {}; /metrics needs an admin (auth.metrics = \"admin\"; set it to \"authenticated\" or \"open\" for a scraper without one)",
                identity.name,
                identity.role.name()
            )
        } else {
            format!(
                "identity {:?} is a {}; this needs a {} or an admin",
                identity.name,
                identity.role.name(),
                needed.name()
            )
        }));
    }
    let mut named = headers.get_all(TENANT_HEADER).iter();
    let (first, second) = (named.next(), named.next());
    if second.is_some() {
        return Err(Error::invalid(TENANT_HEADER, "is sent more than once: name one tenant"));
    }
    let tenant: Arc<str> = match first.map(|v| v.to_str()) {
        None => identity.tenant.as_str().into(),
        Some(Ok(t)) if t == identity.tenant => identity.tenant.as_str().into(),
        Some(Ok(t)) if identity.role == Role::Admin => {
            if let Some(why) = crate::session::id_problem(t, super::auth::MAX_TENANT_LEN) {
                return Err(Error::invalid(TENANT_HEADER, why));
            }
            t.into()
        }
        Some(Err(_)) => return Err(Error::invalid(TENANT_HEADER, "must be visible ASCII")),
        Some(_) => {
            return Err(Error::PermissionDenied(format!(
                "only an admin may name a tenant ({TENANT_HEADER}); identity {:?} is in tenant {:?}",
                identity.name, identity.tenant
            )));
        }
    };
    Ok(Caller { identity, tenant })
}

/// Which front door a layer serves; it decides how a response's outcome is
/// read and how a request is labelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Door {
    Grpc,
    Http,
}

impl Door {
    fn name(self) -> &'static str {
        match self {
            Door::Grpc => "grpc",
            Door::Http => "http",
        }
    }
}

#[derive(Clone)]
pub struct RequestLayer {
    door: Door,
    metrics: Arc<Metrics>,
    auth: Arc<Authenticator>,
    /// `limits.max_message_bytes`, named when tonic refuses a unary request.
    max_message_bytes: usize,
    refusals: Arc<RefusalLog>,
}

impl RequestLayer {
    pub fn new(door: Door, metrics: Arc<Metrics>, auth: Arc<Authenticator>, max_message_bytes: usize) -> Self {
        Self { door, metrics, auth, max_message_bytes, refusals: Arc::new(RefusalLog::new(REFUSALS_LOGGED_PER_SECOND)) }
    }
}

/// Refusals written to the audit log each second, at most: a caller without
/// a key must not be able to fill the disk with lines about itself. The
/// rest are counted, and the count is logged when the next second begins
/// (every refusal is still counted in `cylindtrack_requests_total`).
pub const REFUSALS_LOGGED_PER_SECOND: u32 = 20;

pub struct RefusalLog {
    per_second: u32,
    window: std::sync::Mutex<RefusalWindow>,
}

struct RefusalWindow {
    started: Instant,
    logged: u32,
    suppressed: u64,
}

impl RefusalLog {
    pub fn new(per_second: u32) -> Self {
        Self {
            per_second,
            window: std::sync::Mutex::new(RefusalWindow { started: Instant::now(), logged: 0, suppressed: 0 }),
        }
    }

    /// Whether this refusal may be logged, and how many were left out
    /// since the last line that was.
    pub fn admit(&self) -> Option<u64> {
        let mut w = self.window.lock().expect("refusal log window");
        if w.started.elapsed() >= std::time::Duration::from_secs(1) {
            w.started = Instant::now();
            w.logged = 0;
        }
        if w.logged >= self.per_second {
            w.suppressed += 1;
            return None;
        }
        w.logged += 1;
        Some(std::mem::take(&mut w.suppressed))
    }
}

/// The HTTP methods the service knows. Any other is answered 501 before
/// anything else is done with it, and labelled `other`.
const HTTP_METHODS: &[http::Method] = &[
    http::Method::GET,
    http::Method::HEAD,
    http::Method::POST,
    http::Method::PUT,
    http::Method::DELETE,
    http::Method::PATCH,
    http::Method::OPTIONS,
];

/// Where a request came from, for the audit log: the doors put it in the
/// request's extensions.
#[derive(Debug, Clone, Copy)]
pub struct ClientAddr(pub std::net::SocketAddr);

fn client_addr<B>(request: &Request<B>) -> Option<std::net::SocketAddr> {
    use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};
    if let Some(addr) = request.extensions().get::<ClientAddr>() {
        return Some(addr.0);
    }
    if let Some(info) = request.extensions().get::<TcpConnectInfo>() {
        return info.remote_addr();
    }
    request.extensions().get::<TlsConnectInfo<TcpConnectInfo>>().and_then(|i| i.get_ref().remote_addr())
}

/// A unary request tonic could not read is answered trailers-only, in
/// tonic's words; this puts it in the service's (as the Track stream does).
fn restate_unreadable(headers: &mut HeaderMap, max_message_bytes: usize) {
    let Some(status) = tonic::Status::from_header_map(headers) else { return };
    if let Some(restated) = super::wire::errors::unreadable_request(&status, max_message_bytes) {
        for name in ["grpc-status", "grpc-message", "grpc-status-details-bin"] {
            headers.remove(name);
        }
        let _ = restated.add_header(headers);
    }
}

/// The client certificate's subjects, wherever the door put them.
fn peer_subjects<B>(request: &Request<B>) -> Option<Vec<String>> {
    use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};
    if let Some(info) = request.extensions().get::<axum::extract::ConnectInfo<super::tls::PeerSubjects>>() {
        return Some(info.0.0.as_ref().clone());
    }
    let tls = request.extensions().get::<TlsConnectInfo<TcpConnectInfo>>()?;
    let certs = tls.peer_certs()?;
    Some(certs.first().map(super::tls::certificate_subjects).unwrap_or_default())
}

/// A refusal in the door's own form: a trailers-only gRPC status, or the
/// JSON error body with `WWW-Authenticate` on a 401.
fn refusal_response(door: Door, error: &Error) -> Response<Bytes> {
    let mut response = match door {
        Door::Grpc => {
            let status = tonic::Status::new(error.grpc_code(), error.wire_message());
            let mut r = Response::new(Bytes::new());
            r.headers_mut().insert(http::header::CONTENT_TYPE, http::HeaderValue::from_static("application/grpc"));
            let _ = status.add_header(r.headers_mut());
            r
        }
        Door::Http => {
            let body = serde_json::to_vec(&super::wire::errors::ErrorBody::from(error)).expect("error body serializes");
            let mut r = Response::new(Bytes::from(body));
            *r.status_mut() = http::StatusCode::from_u16(error.http_status()).unwrap_or(http::StatusCode::FORBIDDEN);
            r.headers_mut().insert(http::header::CONTENT_TYPE, http::HeaderValue::from_static("application/json"));
            r
        }
    };
    if matches!(error, Error::Unauthenticated(_)) {
        response
            .headers_mut()
            .insert(http::header::WWW_AUTHENTICATE, http::HeaderValue::from_static("Bearer realm=\"cylindtrack\""));
    }
    response
}

/// The gRPC methods the service serves: anything else is labelled `other`,
/// so that a scanner cannot grow the metrics without bound.
const GRPC_METHODS: &[&str] = &[
    "/cylindtrack.v1.TrackingService/Track",
    "/cylindtrack.v1.TrackingService/TrackFrame",
    "/cylindtrack.v1.TrackingService/CreateSession",
    "/cylindtrack.v1.TrackingService/GetSession",
    "/cylindtrack.v1.TrackingService/ListSessions",
    "/cylindtrack.v1.TrackingService/CloseSession",
    "/cylindtrack.v1.TrackingService/GetTrackHistory",
    "/grpc.health.v1.Health/Check",
    "/grpc.health.v1.Health/Watch",
    "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
];

impl<S> Layer<S> for RequestLayer {
    type Service = RequestService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RequestService { inner, layer: self.clone() }
    }
}

#[derive(Clone)]
pub struct RequestService<S> {
    inner: S,
    layer: RequestLayer,
}

/// Records one request's outcome once: when its code is known.
struct Outcome {
    metrics: Arc<Metrics>,
    door: &'static str,
    method: String,
    start: Instant,
}

impl Outcome {
    fn record(self, code: &str) {
        self.metrics.requests.with_label_values(&[self.door, &self.method, code]).inc();
        self.metrics
            .request_seconds
            .with_label_values(&[self.door, &self.method])
            .observe(self.start.elapsed().as_secs_f64());
    }
}

fn grpc_code(headers: &HeaderMap) -> Option<&'static str> {
    let value = headers.get("grpc-status")?.to_str().ok()?.parse::<i32>().ok()?;
    Some(crate::error::code_name(tonic::Code::from_i32(value)))
}

impl<S, B, RB> Service<Request<B>> for RequestService<S>
where
    S: Service<Request<B>, Response = Response<RB>>,
    S::Future: Send + 'static,
    RB: Body<Data = Bytes>,
    RB::Error: Into<BoxError>,
{
    type Response = Response<Recorded<RB>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<B>) -> Self::Future {
        let door = self.layer.door;
        let auth = &self.layer.auth;
        let (method, access) = match door {
            Door::Grpc => {
                let path = request.uri().path();
                let method = GRPC_METHODS.iter().find(|m| **m == path).map_or("other", |m| *m).to_string();
                (method, grpc_access(path, auth))
            }
            Door::Http => {
                let Some(known) = HTTP_METHODS.iter().find(|m| *m == request.method()) else {
                    let outcome = Outcome {
                        metrics: self.layer.metrics.clone(),
                        door: door.name(),
                        method: "other".into(),
                        start: Instant::now(),
                    };
                    let error = Error::Unimplemented("the HTTP method is not one this service serves".into());
                    let response = refusal_response(door, &error);
                    outcome.record(response.status().as_str());
                    return Box::pin(async move { Ok(response.map(|body| Recorded::refused(body))) });
                };
                let route = request.extensions().get::<axum::extract::MatchedPath>().map(|p| p.as_str());
                let access = http_access(request.method(), route, auth);
                (format!("{} {}", known.as_str(), route.unwrap_or("unmatched")), access)
            }
        };
        let outcome = Outcome { metrics: self.layer.metrics.clone(), door: door.name(), method, start: Instant::now() };
        // Without credentials there is no identity to find in a certificate.
        let subjects = if auth.required() { peer_subjects(&request) } else { None };
        match authorize(auth, access, request.headers(), subjects.as_deref()) {
            Ok(caller) => {
                request.extensions_mut().insert(caller);
            }
            Err(error) => {
                // The audit trail: who was refused where, never the key.
                let presented = if request.headers().contains_key(http::header::AUTHORIZATION) {
                    "authorization"
                } else if request.headers().contains_key("x-api-key") {
                    "x-api-key"
                } else if subjects.as_ref().is_some_and(|s| !s.is_empty()) {
                    "client certificate"
                } else {
                    "none"
                };
                if let Some(suppressed) = self.layer.refusals.admit() {
                    let client = client_addr(&request).map(|a| a.to_string()).unwrap_or_else(|| "unknown".into());
                    if suppressed > 0 {
                        warn!(target: "audit", event = "auth_failures_suppressed", door = door.name(), count = suppressed,
                            "refusals not logged (over {REFUSALS_LOGGED_PER_SECOND} a second)");
                    }
                    warn!(target: "audit", event = "auth_failure", door = door.name(), method = %outcome.method,
                        client = %client, credential = presented, code = error.code_name(), reason = %error,
                        "request refused");
                }
                let response = refusal_response(door, &error);
                match door {
                    Door::Http => outcome.record(response.status().as_str()),
                    Door::Grpc => outcome.record(error.code_name()),
                }
                return Box::pin(async move { Ok(response.map(|body| Recorded::refused(body))) });
            }
        }
        let response = self.inner.call(request);
        let max_message_bytes = self.layer.max_message_bytes;
        Box::pin(async move {
            let mut response = response.await?;
            if door == Door::Grpc && grpc_code(response.headers()).is_some() {
                restate_unreadable(response.headers_mut(), max_message_bytes);
            }
            let pending = match door {
                Door::Http => {
                    outcome.record(response.status().as_str());
                    None
                }
                // A call that fails before its body answers trailers-only:
                // the code is in the headers. Otherwise it comes in the
                // trailers, at the end of the (possibly streaming) body.
                Door::Grpc => match grpc_code(response.headers()) {
                    Some(code) => {
                        outcome.record(code);
                        None
                    }
                    None => Some(outcome),
                },
            };
            Ok(response.map(|body| Recorded { body: Some(body), refused: None, pending }))
        })
    }
}

pin_project_lite::pin_project! {
    /// A response body that records its request's outcome from the trailers
    /// (gRPC), or as cancelled when it is dropped before them; or the body
    /// of a refusal the layer answered itself.
    pub struct Recorded<B> {
        #[pin]
        body: Option<B>,
        refused: Option<Bytes>,
        pending: Option<Outcome>,
    }

    impl<B> PinnedDrop for Recorded<B> {
        fn drop(this: Pin<&mut Self>) {
            if let Some(outcome) = this.project().pending.take() {
                outcome.record("CANCELLED");
            }
        }
    }
}

impl<B> Recorded<B> {
    fn refused(body: Bytes) -> Self {
        Recorded { body: None, refused: Some(body), pending: None }
    }
}

impl<B> Body for Recorded<B>
where
    B: Body<Data = Bytes>,
    B::Error: Into<BoxError>,
{
    type Data = Bytes;
    type Error = BoxError;

    fn poll_frame(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let Some(body) = this.body.as_pin_mut() else {
            return Poll::Ready(this.refused.take().filter(|b| !b.is_empty()).map(|b| Ok(Frame::data(b))));
        };
        let polled = body.poll_frame(cx).map_err(Into::into);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_ref()
                    && let Some(outcome) = this.pending.take()
                {
                    outcome.record(grpc_code(trailers).unwrap_or("UNKNOWN"));
                }
            }
            Poll::Ready(Some(Err(_))) => {
                if let Some(outcome) = this.pending.take() {
                    outcome.record("UNKNOWN");
                }
            }
            Poll::Ready(None) => {
                if let Some(outcome) = this.pending.take() {
                    outcome.record("OK");
                }
            }
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        match &self.body {
            Some(body) => body.is_end_stream(),
            None => self.refused.as_ref().is_none_or(Bytes::is_empty),
        }
    }

    fn size_hint(&self) -> SizeHint {
        match &self.body {
            Some(body) => body.size_hint(),
            None => SizeHint::with_exact(self.refused.as_ref().map_or(0, |b| b.len() as u64)),
        }
    }
}
