//! The HTTP front door (axum): health, readiness, metrics, sessions and the
//! frame endpoints with the same semantics as gRPC. Session ids that contain
//! `/` are percent-encoded in paths (`robot-17%2Fcam-0`). Every error, the
//! router's own (unknown route, wrong method, a body that does not parse)
//! included, answers an [`ErrorBody`] through the one error table.

use super::auth::Caller;
use super::fleet::{FleetUpdateJson, FuseLink};
use super::layers::{Door, RequestLayer};
use super::sessions::{DetectorState, SessionManager};
use super::wire::errors::{ApiError, ErrorBody};
use super::wire::json::{self, CreateSessionJson, FrameJson, ReadyJson, SessionJson, TrackResponseJson, TracksJson};
use crate::Error;
use crate::detector::{ImageFormat, ImageInput};
use crate::service::wire::frame::{FrameInput, FramePayload};
use crate::session::SessionKey;
use axum::extract::{Extension, FromRequest, FromRequestParts, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;
use utoipa::{OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

#[derive(Clone)]
pub struct HttpState {
    pub manager: Arc<SessionManager>,
    /// The body limits, whose large-body permits the gRPC door shares.
    pub body_limits: super::doors::BodyLimits,
    /// True once both listeners are bound and serving.
    pub ready: Arc<AtomicBool>,
    pub auth: Arc<super::auth::Authenticator>,
}

/// `axum::Json` answering its rejections as [`ErrorBody`].
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
struct Json<T>(T);

impl<T: serde::Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
struct Query<T>(T);

#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
struct Path<T>(T);

/// The raw body, its rejections (over the size limit) as [`ErrorBody`].
///
/// Read into one buffer sized by the declared length: axum's `Bytes`
/// extractor gathers the chunks and then copies them into one buffer, twice
/// the body at its peak, which the body budget (`doors::BodyLimits`) counts
/// once (16 clients sending 60 MiB at once peaked at 408 MiB with it).
struct Body(Vec<u8>);

impl FromRequest<HttpState> for Body {
    type Rejection = ApiError;

    async fn from_request(request: axum::extract::Request, state: &HttpState) -> Result<Self, ApiError> {
        use tokio_stream::StreamExt;
        // A declared length over the limit never gets here
        // (`doors::BodyLimits`); a body of undeclared length is counted.
        let limit = state.manager.config().limits.max_message_bytes;
        let body = request.into_body();
        let declared = http_body::Body::size_hint(&body).upper().unwrap_or(0) as usize;
        let mut data = Vec::with_capacity(declared.min(limit));
        let mut chunks = body.into_data_stream();
        while let Some(chunk) = chunks.next().await {
            let chunk = chunk.map_err(|e| ApiError::from(Error::invalid("body", format!("could not be read: {e}"))))?;
            if data.len() + chunk.len() > limit {
                return Err(ApiError::from(Error::TooLarge(format!(
                    "the body is larger than limits.max_message_bytes ({limit})"
                ))));
            }
            data.extend_from_slice(&chunk);
        }
        Ok(Body(data))
    }
}

/// An image body: JPEG, PNG or raw RGB8 bytes, by `content-type`.
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
struct ImageBody(Vec<u8>);

#[derive(OpenApi)]
#[openapi(info(title = "cylindtrack", description = "Depth-aware cylindrical multi-object tracking service"))]
struct ApiDoc;

/// The router with its request layer (the caller and the request metrics)
/// and, inside it, the body limits (`doors::BodyLimits`).
pub fn router(state: HttpState) -> axum::Router {
    let manager = state.manager.clone();
    let auth = state.auth.clone();
    let body_limits = state.body_limits.clone();
    // axum's 2 MB default would refuse raw RGB8 panoramas
    let body_limit = axum::extract::DefaultBodyLimit::max(manager.config().limits.max_message_bytes);
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(list_sessions, create_session))
        .routes(routes!(get_session, delete_session))
        .routes(routes!(post_frame))
        .routes(routes!(post_image))
        .routes(routes!(get_tracks))
        .routes(routes!(session_events))
        .routes(routes!(tenant_events))
        .routes(routes!(fleet_tracks))
        .routes(routes!(fleet_events))
        .routes(routes!(get_image))
        .with_state(state)
        .split_for_parts();
    let spec = with_security(api).to_pretty_json().expect("openapi serializes");
    router
        .route(
            "/openapi.json",
            axum::routing::get(move || async move { ([("content-type", "application/json")], spec) }),
        )
        .merge(super::ui::router())
        .fallback(|uri: axum::http::Uri| async move {
            ApiError::from(Error::NotFound(format!("no route {}; the API is described at /openapi.json", uri.path())))
        })
        .method_not_allowed_fallback(|method: axum::http::Method, uri: axum::http::Uri| async move {
            ApiError::from(Error::MethodNotAllowed(format!("{} does not take {method}", uri.path())))
        })
        .layer(body_limit)
        .layer(axum::middleware::from_fn_with_state(body_limits, super::doors::BodyLimits::check))
        .layer(RequestLayer::new(
            Door::Http,
            manager.metrics().clone(),
            auth,
            manager.config().limits.max_message_bytes,
        ))
        .layer(axum::middleware::map_response(security_headers))
}

/// The content security policy of every response: the page loads only
/// its own script, style and the API's images, and no one may frame it.
const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; \
     connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// Headers that keep a browser from framing the page, sniffing a JSON body
/// into a script, or sending the page's address (which may hold a key in
/// its fragment until the page removes it) elsewhere; on every response,
/// refusals included.
async fn security_headers(mut response: Response) -> Response {
    use axum::http::HeaderValue;
    let headers = response.headers_mut();
    for (name, value) in [
        ("content-security-policy", CONTENT_SECURITY_POLICY),
        ("x-frame-options", "DENY"),
        ("x-content-type-options", "nosniff"),
        ("referrer-policy", "no-referrer"),
    ] {
        headers.entry(name).or_insert(HeaderValue::from_static(value));
    }
    response
}

/// The credentials the API takes (`authorization: Bearer`, `x-api-key`),
/// required everywhere but the routes that stay open.
fn with_security(mut api: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    use utoipa::openapi::security::{
        ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme,
    };
    let components = api.components.get_or_insert_with(Default::default);
    components.add_security_scheme(
        "bearer",
        SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).description(Some("An API key")).build()),
    );
    components.add_security_scheme("api_key", SecurityScheme::ApiKey(ApiKey::Header(ApiKeyValue::new("x-api-key"))));
    let required = vec![
        SecurityRequirement::new("bearer", Vec::<String>::new()),
        SecurityRequirement::new("api_key", Vec::<String>::new()),
    ];
    api.security = Some(required);
    for open in ["/healthz", "/readyz"] {
        if let Some(item) = api.paths.paths.get_mut(open)
            && let Some(get) = item.get.as_mut()
        {
            // An empty list: no credential needed.
            get.security = Some(Vec::new());
        }
    }
    api
}

fn key(caller: &Caller, id: &str) -> Result<SessionKey, ApiError> {
    Ok(SessionKey::new(&caller.tenant, id)?)
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "alive", body = String)))]
async fn healthz() -> &'static str {
    "ok"
}

/// How long a dropped bus event keeps `/readyz` degraded.
const BUS_DROP_WINDOW: std::time::Duration = std::time::Duration::from_secs(60);

/// Readiness with the state of each component; 503 until ready, while
/// draining, and for a fuser process while it is cut off from NATS.
#[utoipa::path(get, path = "/readyz", responses(
    (status = 200, description = "ready to take sessions (a fuser: fusing)", body = ReadyJson),
    (status = 503, description = "starting, draining, or a fuser without NATS", body = ReadyJson)))]
async fn readyz(State(state): State<HttpState>) -> (StatusCode, Json<ReadyJson>) {
    let ready = state.ready.load(Ordering::SeqCst);
    let draining = state.manager.is_draining();
    let mut components = BTreeMap::new();
    components.insert("grpc".into(), if ready { "serving" } else { "starting" }.into());
    // Open to load balancers: with credentials on it says nothing of sessions.
    if !state.auth.required() {
        components.insert("sessions".into(), format!("{} held", state.manager.len()));
    }
    let detector = match state.manager.detector() {
        DetectorState::Off => "not configured (detections only)".to_string(),
        DetectorState::Running(pool) => {
            let p = pool.settings();
            format!(
                "ready: provider {}, max_batch {}, max_queue_delay_us {}, workers {}",
                pool.provider().name(),
                p.max_batch,
                p.max_queue_delay_us,
                p.workers
            )
        }
        DetectorState::Failed(reason) => format!("failed: {reason}"),
    };
    components.insert("detector".into(), detector);
    components.insert("drain".into(), if draining { "draining" } else { "no" }.into());
    let mut degraded = false;
    match state.manager.store() {
        None => {
            components.insert("store".into(), "off (store.url = none)".into());
        }
        Some(store) => {
            let h = store.health();
            degraded = h.degraded;
            let text = if h.degraded {
                format!("degraded: {} ({} queued)", h.last_error.unwrap_or_default(), h.queue_depth)
            } else {
                format!("{} ok ({} queued)", h.backend, h.queue_depth)
            };
            components.insert("store".into(), text);
        }
    }
    if let Some(bus) = &state.manager.events().bus {
        let health = bus.health();
        let text = match (health.connected(), health.recent_drop(BUS_DROP_WINDOW)) {
            (false, _) => {
                "degraded: not connected to NATS; events queue up to nats.queue, then are dropped".to_string()
            }
            (true, Some(reason)) => {
                format!(
                    "degraded: events dropped ({}) in the last minute; see cylindtrack_nats_dropped_total",
                    reason.name()
                )
            }
            (true, None) => "connected".to_string(),
        };
        degraded |= text.starts_with("degraded");
        components.insert("bus".into(), text);
    }
    // A fuser without the bus has nothing to fuse, and its fleet views go
    // stale: it leaves rotation until the bus is back.
    let mut fuser_cut_off = false;
    if let Some(fleet) = state.manager.fleet().filter(|f| f.is_fuser()) {
        let link = fleet.fuse_health.link();
        let shards = state.manager.metrics().fuse_shards.get();
        let text = match link {
            FuseLink::Waiting => "waiting for NATS".to_string(),
            FuseLink::Connected => format!("connected to NATS, holding {shards} shards"),
            FuseLink::Lost => {
                format!("not connected to NATS; its {shards} shards pass to other fusers when their leases end")
            }
        };
        fuser_cut_off = link != FuseLink::Connected;
        components.insert("fuse".into(), text);
    }
    // A database or bus outage does not take a replica out of rotation:
    // tracking goes on without them.
    let ok = ready && !draining && !fuser_cut_off;
    let status = if ok { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(ReadyJson { ready: ok, draining, degraded, components }))
}

/// Prometheus text format.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus metrics", content_type = "text/plain", body = String)))]
async fn metrics(State(state): State<HttpState>) -> impl IntoResponse {
    ([("content-type", "text/plain; version=0.0.4")], state.manager.metrics().render())
}

/// The caller's sessions: in memory here and in the store.
#[utoipa::path(get, path = "/v1/sessions", responses(
    (status = 200, description = "the tenant's sessions, by id", body = Vec<SessionJson>),
    (status = 503, description = "the store cannot be read", body = ErrorBody)))]
async fn list_sessions(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
) -> Result<Json<Vec<SessionJson>>, ApiError> {
    Ok(Json(state.manager.list(&caller.tenant).await?.into_iter().map(SessionJson::from).collect()))
}

/// Creates a session (or attaches to the one with that id: the gRPC `CreateSession`).
#[utoipa::path(post, path = "/v1/sessions", request_body = CreateSessionJson, responses(
    (status = 200, description = "the session", body = SessionJson),
    (status = 400, description = "a field is invalid (named in the message)", body = ErrorBody),
    (status = 409, description = "the session exists with another geometry", body = ErrorBody),
    (status = 415, description = "the body is not application/json", body = ErrorBody),
    (status = 429, description = "limits.max_sessions reached", body = ErrorBody),
    (status = 503, description = "draining, or the session is held by another replica", body = ErrorBody)))]
async fn create_session(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Json(body): Json<CreateSessionJson>,
) -> Result<Json<SessionJson>, ApiError> {
    let key = key(&caller, &body.session_id)?;
    let (session, _) = state.manager.attach_for(&caller, key, body.into()).await?;
    Ok(Json(session.info().into()))
}

#[utoipa::path(get, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 200, description = "the session", body = SessionJson),
        (status = 404, description = "no such session", body = ErrorBody)))]
async fn get_session(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
) -> Result<Json<SessionJson>, ApiError> {
    Ok(Json(state.manager.info(&key(&caller, &id)?).await?.into()))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
struct CloseQuery {
    /// Also delete the session's stored rows, checkpoints and history.
    #[serde(default)]
    purge: bool,
}

/// Closes a session, in memory or only stored (the gRPC `CloseSession`).
#[utoipa::path(delete, path = "/v1/sessions/{id}",
    params(("id" = String, Path, description = "session id, percent-encoded"), CloseQuery),
    responses((status = 204, description = "closed"), (status = 404, description = "no such session", body = ErrorBody),
        (status = 503, description = "held by another replica's lease", body = ErrorBody)))]
async fn delete_session(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    Query(q): Query<CloseQuery>,
) -> Result<StatusCode, ApiError> {
    state.manager.close_for(&caller, &key(&caller, &id)?, q.purge).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// A frame through the session rules, answered as the gRPC `TrackResponse`.
async fn track(
    state: &HttpState,
    caller: &Caller,
    id: String,
    frame: Result<FrameInput, Error>,
    received: Instant,
) -> Result<Json<TrackResponseJson>, ApiError> {
    let session = state.manager.live_or_stored(caller, &key(caller, &id)?).await?;
    let r = state.manager.answer(&session, caller, frame, received).await?;
    Ok(Json(json::response_from_result(id, &r, session.report_resume_once())))
}

/// One frame of detections in, the tracks out (the gRPC `TrackFrame`).
#[utoipa::path(post, path = "/v1/sessions/{id}/frames", request_body = FrameJson,
    params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 200, description = "the tracks after this frame", body = TrackResponseJson),
        (status = 400, description = "a field is invalid (named in the message)", body = ErrorBody),
        (status = 404, description = "no such session", body = ErrorBody),
        (status = 409, description = "frame_index below the last frame", body = ErrorBody),
        (status = 413, description = "larger than limits.max_message_bytes", body = ErrorBody),
        (status = 415, description = "the body is not application/json", body = ErrorBody),
        (status = 429, description = "a limit was reached (named in the message)", body = ErrorBody)))]
async fn post_frame(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    Json(body): Json<FrameJson>,
) -> Result<Json<TrackResponseJson>, ApiError> {
    let received = Instant::now();
    track(&state, &caller, id, Ok(body.into()), received).await
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
struct ImageQuery {
    frame_index: u64,
    /// Camera yaw change since the last frame, radians.
    ego_yaw: Option<f64>,
    /// Raw RGB8 (`content-type: application/octet-stream`) only: pixels.
    width: Option<u32>,
    height: Option<u32>,
    /// The robot's pose in the map frame (all three or none): metres, radians.
    pose_x: Option<f64>,
    pose_y: Option<f64>,
    pose_yaw: Option<f64>,
    /// Seconds, Unix time on the robot's clock (the fleet fuser's time).
    timestamp: Option<f64>,
}

impl ImageQuery {
    /// A pose needs all three; a part of one counts as none sent, which
    /// `frame.pose` validation then reports.
    fn pose(&self) -> Option<crate::map::Pose> {
        match (self.pose_x, self.pose_y, self.pose_yaw) {
            (None, None, None) => None,
            (x, y, yaw) => Some(crate::map::Pose {
                x: x.unwrap_or(f64::NAN),
                y: y.unwrap_or(f64::NAN),
                yaw: yaw.unwrap_or(f64::NAN),
            }),
        }
    }
}

fn image_format(headers: &axum::http::HeaderMap) -> Result<ImageFormat, Error> {
    let content_type = headers.get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("");
    match content_type.split(';').next().unwrap_or("").trim() {
        "image/jpeg" => Ok(ImageFormat::Jpeg),
        "image/png" => Ok(ImageFormat::Png),
        "application/octet-stream" => Ok(ImageFormat::Rgb8),
        other => Err(Error::UnsupportedMediaType(format!(
            "content-type {}: send image/jpeg, image/png or application/octet-stream (raw RGB8 with width and height)",
            crate::error::echo(other)
        ))),
    }
}

/// One image frame in, detected by the service's detector, the tracks out.
#[utoipa::path(post, path = "/v1/sessions/{id}/images",
    params(("id" = String, Path, description = "session id, percent-encoded"), ImageQuery),
    request_body(description = "the frame: JPEG, PNG or raw RGB8 (row-major, 3 bytes a pixel) by content-type",
        content((ImageBody = "image/jpeg"), (ImageBody = "image/png"), (ImageBody = "application/octet-stream"))),
    responses((status = 200, description = "the tracks after this frame, with the detector's timings", body = TrackResponseJson),
        (status = 400, description = "a field or the image is invalid", body = ErrorBody),
        (status = 404, description = "no such session", body = ErrorBody),
        (status = 409, description = "frame_index below the last frame, or no detector", body = ErrorBody),
        (status = 413, description = "larger than limits.max_message_bytes", body = ErrorBody),
        (status = 415, description = "not one of the three content types", body = ErrorBody),
        (status = 429, description = "a limit was reached (named in the message)", body = ErrorBody)))]
async fn post_image(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    Query(query): Query<ImageQuery>,
    headers: axum::http::HeaderMap,
    Body(body): Body,
) -> Result<Json<TrackResponseJson>, ApiError> {
    let received = Instant::now();
    let frame = image_format(&headers).map(|format| FrameInput {
        frame_index: query.frame_index,
        ego_yaw: query.ego_yaw,
        pose: query.pose(),
        timestamp: query.timestamp,
        payload: FramePayload::Image(ImageInput { format, data: body, width: query.width, height: query.height }),
    });
    track(&state, &caller, id, frame, received).await
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
struct TracksQuery {
    /// First frame (inclusive); default 0.
    #[serde(default, alias = "from")]
    from_frame: u64,
    /// Last frame (inclusive); default: no bound.
    #[serde(alias = "to")]
    to_frame: Option<u64>,
    /// Frames per page; default 1000, at most 10000.
    #[serde(default)]
    limit: u32,
}

/// Stored track history of a session (persistence on, `history = "all"`).
#[utoipa::path(get, path = "/v1/sessions/{id}/tracks",
    params(("id" = String, Path, description = "session id, percent-encoded"), TracksQuery),
    responses((status = 200, description = "a page of stored frames", body = TracksJson),
        (status = 400, description = "a query parameter is invalid", body = ErrorBody),
        (status = 404, description = "no such session", body = ErrorBody),
        (status = 409, description = "persistence is off", body = ErrorBody)))]
async fn get_tracks(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    Query(q): Query<TracksQuery>,
) -> Result<Json<TracksJson>, ApiError> {
    let (frames, next_from_frame) =
        state.manager.history(&key(&caller, &id)?, q.from_frame, q.to_frame, q.limit).await?;
    Ok(Json(TracksJson { session_id: id, frames, next_from_frame }))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
struct TenantEventsQuery {
    /// Also every frame of every session of the tenant (a fleet map).
    #[serde(default)]
    frames: bool,
}

fn sse_response<S>(stream: S) -> Response
where
    S: futures_util::Stream<Item = Result<bytes::Bytes, std::convert::Infallible>> + Send + 'static,
{
    use axum::http::HeaderValue;
    let mut response = axum::body::Body::from_stream(stream).into_response();
    let headers = response.headers_mut();
    headers.insert("content-type", HeaderValue::from_static("text/event-stream"));
    headers.insert("cache-control", HeaderValue::from_static("no-cache"));
    // Proxies that buffer (nginx) would hold the frames back.
    headers.insert("x-accel-buffering", HeaderValue::from_static("no"));
    response
}

/// One session's answered frames as server-sent events, whoever feeds it:
/// `frame` (id: the frame index; the latest frame first), `skipped` (this
/// subscriber fell `events.buffer` frames behind and lost some), `closed`.
#[utoipa::path(get, path = "/v1/sessions/{id}/events",
    params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 200, description = "an event stream (text/event-stream) of frame events", content_type = "text/event-stream", body = String),
        (status = 404, description = "no such session in memory here", body = ErrorBody),
        (status = 429, description = "events.max_subscribers reached", body = ErrorBody)))]
async fn session_events(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let session = state.manager.live_or_hint(&key(&caller, &id)?).await?;
    let (place, rx) = session.subscribe(state.manager.events(), &caller)?;
    let first = session.latest_event();
    Ok(sse_response(super::events::sse::session_stream(place, rx, id, first)))
}

/// The tenant's session changes as server-sent events (`session`: opened,
/// closed, evicted, lost), and with `frames=true` every frame of every
/// session of the tenant (`frame`).
#[utoipa::path(get, path = "/v1/events", params(TenantEventsQuery),
    responses((status = 200, description = "an event stream (text/event-stream)", content_type = "text/event-stream", body = String),
        (status = 429, description = "events.max_subscribers reached", body = ErrorBody)))]
async fn tenant_events(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Query(q): Query<TenantEventsQuery>,
) -> Result<Response, ApiError> {
    let (place, receivers) = state.manager.events().subscribe_tenant(&caller, q.frames)?;
    Ok(sse_response(super::events::sse::tenant_stream(place, receivers)))
}

/// The caller's tenant's fleet tracks now: every robot's tracks of one
/// person as one `fleet_id` (docs/method.md §13), active and lost.
#[utoipa::path(get, path = "/v1/fleet/tracks",
    responses((status = 200, description = "the tenant's fleet tracks", body = FleetUpdateJson),
        (status = 409, description = "fleet fusion is off ([fleet] enabled = false)", body = ErrorBody)))]
async fn fleet_tracks(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
) -> Result<Json<FleetUpdateJson>, ApiError> {
    let fleet = state.manager.fleet_or_refuse()?;
    Ok(Json(fleet.snapshot(&caller.tenant)?))
}

/// The caller's tenant's fleet as server-sent events: `snapshot` (every
/// fleet track) first, then `update` (the fleet tracks a frame changed, and
/// the ids gone); `skipped` and a new `snapshot` for a subscriber that fell
/// `events.buffer` updates behind.
#[utoipa::path(get, path = "/v1/fleet/events",
    responses((status = 200, description = "an event stream (text/event-stream) of fleet updates", content_type = "text/event-stream", body = String),
        (status = 409, description = "fleet fusion is off ([fleet] enabled = false)", body = ErrorBody),
        (status = 429, description = "events.max_subscribers reached", body = ErrorBody)))]
async fn fleet_events(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
) -> Result<Response, ApiError> {
    let fleet = state.manager.fleet_or_refuse()?.clone();
    let place = state.manager.events().subscribe_fleet(&caller)?;
    let (snapshot, rx) = fleet.subscribe(&caller.tenant)?;
    let tenant = caller.tenant.to_string();
    Ok(sse_response(super::events::sse::fleet_stream(place, fleet, tenant, snapshot, rx)))
}

/// The latest image of a session fed images while someone watches it (an
/// event subscriber): JPEG or PNG as sent; raw RGB8 frames as PNG.
#[utoipa::path(get, path = "/v1/sessions/{id}/image",
    params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 200, description = "the image, with its frame index in x-frame-index", content_type = "image/jpeg", body = ImageBody),
        (status = 404, description = "no such session, or no image kept", body = ErrorBody)))]
async fn get_image(
    State(state): State<HttpState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let session = state.manager.get(&key(&caller, &id)?)?;
    let Some((frame, image)) = session.last_image() else {
        return Err(ApiError::from(Error::NotFound(format!(
            "session {id:?} has no image kept: images are kept for sessions fed images while an event stream watches them"
        ))));
    };
    let (content_type, bytes) = match image.format {
        ImageFormat::Jpeg => ("image/jpeg", image.data),
        ImageFormat::Png => ("image/png", image.data),
        ImageFormat::Rgb8 => {
            let data = tokio::task::spawn_blocking(move || rgb8_as_png(&image))
                .await
                .map_err(|e| ApiError::from(Error::Internal(e.to_string())))??;
            ("image/png", data)
        }
    };
    Ok(([("content-type", content_type.to_string()), ("x-frame-index", frame.to_string())], bytes).into_response())
}

fn rgb8_as_png(image: &ImageInput) -> Result<Vec<u8>, ApiError> {
    let (Some(w), Some(h)) = (image.width, image.height) else {
        return Err(ApiError::from(Error::Internal("a kept RGB8 image without its size".into())));
    };
    let buffer = image::RgbImage::from_raw(w, h, image.data.clone())
        .ok_or_else(|| ApiError::from(Error::Internal("a kept RGB8 image of the wrong length".into())))?;
    let mut out = std::io::Cursor::new(Vec::new());
    buffer
        .write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| ApiError::from(Error::Internal(format!("PNG encoding: {e}"))))?;
    Ok(out.into_inner())
}
