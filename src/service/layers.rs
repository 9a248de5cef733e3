//! What touches every request on both front doors, in one tower layer:
//! who is calling (the tenant, handed to handlers in request extensions)
//! and the request metrics (count by code, latency) per gRPC method and
//! HTTP route. Access control resolves its identity here too.

use super::metrics::Metrics;
use http::{HeaderMap, Request, Response};
use http_body::{Body, Frame, SizeHint};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;
use tower::{Layer, Service};

/// Who a request runs as. Handlers read it from the request's extensions
/// and never from a request field or header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub tenant: Arc<str>,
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
    caller: Caller,
    /// The gRPC methods the service serves: anything else is labelled
    /// `other`, so that a scanner cannot grow the metrics without bound.
    grpc_methods: Arc<[&'static str]>,
}

impl RequestLayer {
    pub fn new(door: Door, metrics: Arc<Metrics>, default_tenant: &str) -> Self {
        Self { door, metrics, caller: Caller { tenant: default_tenant.into() }, grpc_methods: Arc::from(GRPC_METHODS) }
    }
}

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
    RB: Body,
{
    type Response = Response<Recorded<RB>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<B>) -> Self::Future {
        let door = self.layer.door;
        let method = match door {
            Door::Grpc => {
                let path = request.uri().path();
                self.layer.grpc_methods.iter().find(|m| **m == path).map_or("other", |m| *m).to_string()
            }
            Door::Http => {
                let route = request.extensions().get::<axum::extract::MatchedPath>();
                let route = route.map_or("unmatched", |p| p.as_str());
                format!("{} {route}", request.method())
            }
        };
        request.extensions_mut().insert(self.layer.caller.clone());
        let outcome = Outcome { metrics: self.layer.metrics.clone(), door: door.name(), method, start: Instant::now() };
        let response = self.inner.call(request);
        Box::pin(async move {
            let response = response.await?;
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
            Ok(response.map(|body| Recorded { body, pending }))
        })
    }
}

pin_project_lite::pin_project! {
    /// A response body that records its request's outcome from the trailers
    /// (gRPC), or as cancelled when it is dropped before them.
    pub struct Recorded<B> {
        #[pin]
        body: B,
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

impl<B: Body> Body for Recorded<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let polled = this.body.poll_frame(cx);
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
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}
