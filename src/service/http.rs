//! The HTTP front door (axum): health, readiness, metrics, sessions and a
//! JSON frame endpoint with the same semantics as gRPC. Session ids that
//! contain `/` are percent-encoded in paths (`robot-17%2Fcam-0`).

use super::sessions::{
    DetectorState, FrameInput, FramePayload, FrameResult, InputKind, SessionInfo, SessionKey, SessionManager,
    SessionSpec,
};
use crate::Error;
use crate::detector::{ImageFormat, ImageInput};
use crate::geometry::BBox;
use crate::tracker::{Detection, TrackOutput};
use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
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
    /// True once both listeners are bound and serving.
    pub ready: Arc<AtomicBool>,
}

/// An error body: the gRPC code name and a message naming the field.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub code: String,
    pub message: String,
}

pub struct ApiError(Error);

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        ApiError(e)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.0.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        (status, Json(ErrorBody { code: self.0.code_name().to_string(), message: self.0.to_string() })).into_response()
    }
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionJson {
    pub session_id: String,
    pub tenant: String,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub preset: String,
    pub settings: BTreeMap<String, String>,
    pub input: String,
    pub last_frame: Option<u64>,
    pub frames: u64,
    pub live_tracks: usize,
    pub created_unix: f64,
    pub idle_seconds: f64,
    pub resumed_from_frame: Option<u64>,
}

impl From<SessionInfo> for SessionJson {
    fn from(s: SessionInfo) -> Self {
        Self {
            session_id: s.session_id,
            tenant: s.tenant,
            width: s.spec.width,
            height: s.spec.height,
            fps: s.spec.fps,
            preset: s.spec.preset,
            settings: s.spec.settings,
            input: match s.spec.input {
                InputKind::Detections => "detections".into(),
                InputKind::Images => "images".into(),
            },
            last_frame: s.last_frame,
            frames: s.frames,
            live_tracks: s.live_tracks,
            created_unix: s.created_unix,
            idle_seconds: s.idle_seconds,
            resumed_from_frame: s.resumed_from_frame,
        }
    }
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct CreateSessionJson {
    pub session_id: String,
    pub width: u32,
    pub height: u32,
    #[serde(default)]
    pub fps: f64,
    #[serde(default)]
    pub preset: String,
    #[serde(default)]
    pub settings: BTreeMap<String, String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct DetectionJson {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub score: f64,
    #[serde(default)]
    pub depth: Option<f64>,
    #[serde(default)]
    pub class_id: Option<i64>,
    #[serde(default)]
    pub embedding: Option<Vec<f32>>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct FrameJson {
    pub frame_index: u64,
    #[serde(default)]
    pub ego_yaw: Option<f64>,
    #[serde(default)]
    pub detections: Vec<DetectionJson>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackJson {
    pub id: u64,
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub theta: f64,
    pub theta_velocity: f64,
    pub y_center: f64,
    pub aspect: f64,
    pub height: f64,
    pub y_velocity: f64,
    pub aspect_velocity: f64,
    pub height_velocity: f64,
    pub depth: Option<f64>,
    pub depth_velocity: Option<f64>,
    pub observed_depth: Option<f64>,
    pub ground_x: Option<f64>,
    pub ground_z: Option<f64>,
    pub score: f64,
    pub class_id: Option<i64>,
    pub age: u64,
    pub hits: u64,
}

impl From<&TrackOutput> for TrackJson {
    fn from(t: &TrackOutput) -> Self {
        let ground = t.ground_position();
        Self {
            id: t.id,
            x: t.bbox.x,
            y: t.bbox.y,
            w: t.bbox.w,
            h: t.bbox.h,
            theta: t.theta,
            theta_velocity: t.theta_velocity,
            y_center: t.y,
            aspect: t.a,
            height: t.h,
            y_velocity: t.y_velocity,
            aspect_velocity: t.a_velocity,
            height_velocity: t.h_velocity,
            depth: t.depth,
            depth_velocity: t.depth_velocity,
            observed_depth: t.observed_depth,
            ground_x: ground.map(|g| g.0),
            ground_z: ground.map(|g| g.1),
            score: t.score,
            class_id: t.class,
            age: t.age,
            hits: t.hits,
        }
    }
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackResponseJson {
    pub session_id: String,
    pub frame_index: u64,
    pub tracks: Vec<TrackJson>,
    pub removed: Vec<u64>,
    pub tracker_us: u64,
    pub server_us: u64,
    pub replayed: bool,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ReadyJson {
    pub ready: bool,
    pub draining: bool,
    /// Serving, but the database is not taking writes: tracking goes on and
    /// history is buffered (then dropped and counted).
    pub degraded: bool,
    pub components: BTreeMap<String, String>,
}

#[derive(OpenApi)]
#[openapi(info(title = "cylindtrack", description = "Depth-aware cylindrical multi-object tracking service"))]
struct ApiDoc;

pub fn router(state: HttpState) -> axum::Router {
    // axum's 2 MB default would refuse raw RGB8 panoramas
    let body_limit = axum::extract::DefaultBodyLimit::max(state.manager.config().limits.max_message_bytes);
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(list_sessions, create_session))
        .routes(routes!(get_session, delete_session))
        .routes(routes!(post_frame))
        .routes(routes!(post_image))
        .routes(routes!(get_tracks))
        .with_state(state)
        .split_for_parts();
    let spec = api.to_pretty_json().expect("openapi serializes");
    router
        .route(
            "/openapi.json",
            axum::routing::get(move || async move { ([("content-type", "application/json")], spec) }),
        )
        .layer(body_limit)
}

fn key(state: &HttpState, id: &str) -> Result<SessionKey, ApiError> {
    Ok(SessionKey::new(&state.manager.config().sessions.default_tenant, id)?)
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "alive")))]
async fn healthz() -> &'static str {
    "ok"
}

/// Readiness with the state of each component; 503 until ready and while draining.
#[utoipa::path(get, path = "/readyz", responses((status = 200, body = ReadyJson), (status = 503, body = ReadyJson)))]
async fn readyz(State(state): State<HttpState>) -> (StatusCode, Json<ReadyJson>) {
    let ready = state.ready.load(Ordering::SeqCst);
    let draining = state.manager.is_draining();
    let mut components = BTreeMap::new();
    components.insert("grpc".into(), if ready { "serving" } else { "starting" }.into());
    components.insert("sessions".into(), format!("{} held", state.manager.len()));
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
    // A database outage does not take the replica out of rotation: tracking
    // goes on without it.
    let ok = ready && !draining;
    let status = if ok { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(ReadyJson { ready: ok, draining, degraded, components }))
}

/// Prometheus text format.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus metrics", content_type = "text/plain")))]
async fn metrics(State(state): State<HttpState>) -> impl IntoResponse {
    ([("content-type", "text/plain; version=0.0.4")], state.manager.metrics().render())
}

/// All sessions of the tenant.
#[utoipa::path(get, path = "/v1/sessions", responses((status = 200, body = Vec<SessionJson>)))]
async fn list_sessions(State(state): State<HttpState>) -> Json<Vec<SessionJson>> {
    let tenant = &state.manager.config().sessions.default_tenant;
    Json(state.manager.list(tenant).into_iter().map(SessionJson::from).collect())
}

/// Creates a session (or returns the live one with that id).
#[utoipa::path(post, path = "/v1/sessions", request_body = CreateSessionJson,
    responses((status = 200, body = SessionJson), (status = 400, body = ErrorBody), (status = 429, body = ErrorBody)))]
async fn create_session(
    State(state): State<HttpState>,
    Json(body): Json<CreateSessionJson>,
) -> Result<Json<SessionJson>, ApiError> {
    let spec = SessionSpec {
        width: body.width,
        height: body.height,
        fps: body.fps,
        preset: body.preset,
        settings: body.settings,
        input: InputKind::Detections,
    }
    .with_defaults();
    let (session, _) = state.manager.attach(key(&state, &body.session_id)?, spec).await?;
    Ok(Json(session.info().into()))
}

#[utoipa::path(get, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 200, body = SessionJson), (status = 404, body = ErrorBody)))]
async fn get_session(State(state): State<HttpState>, Path(id): Path<String>) -> Result<Json<SessionJson>, ApiError> {
    Ok(Json(state.manager.get(&key(&state, &id)?)?.info().into()))
}

#[utoipa::path(delete, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 204), (status = 404, body = ErrorBody)))]
async fn delete_session(State(state): State<HttpState>, Path(id): Path<String>) -> Result<StatusCode, ApiError> {
    state.manager.close(&key(&state, &id)?)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Waits for durability where asked, then the JSON answer to a tracked frame.
async fn respond(
    state: &HttpState,
    session_id: String,
    r: &FrameResult,
    start: Instant,
) -> Result<Json<TrackResponseJson>, ApiError> {
    state.manager.wait_durable(r).await?;
    state.manager.metrics().frame_seconds.observe(start.elapsed().as_secs_f64());
    Ok(Json(TrackResponseJson {
        session_id,
        frame_index: r.step.frame,
        tracks: r.step.tracks.iter().map(TrackJson::from).collect(),
        removed: r.step.removed.clone(),
        tracker_us: r.tracker_us,
        server_us: start.elapsed().as_micros() as u64,
        replayed: r.replayed,
    }))
}

/// One frame of detections in, the tracks out (the gRPC `TrackFrame`).
#[utoipa::path(post, path = "/v1/sessions/{id}/frames", request_body = FrameJson,
    params(("id" = String, Path, description = "session id, percent-encoded")),
    responses((status = 200, body = TrackResponseJson), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody), (status = 429, body = ErrorBody)))]
async fn post_frame(
    State(state): State<HttpState>,
    Path(id): Path<String>,
    Json(body): Json<FrameJson>,
) -> Result<Json<TrackResponseJson>, ApiError> {
    let start = Instant::now();
    let session =
        state.manager.get(&key(&state, &id)?).inspect_err(|e| state.manager.metrics().count_error(e.code_name()))?;
    let detections = body
        .detections
        .into_iter()
        .map(|d| Detection {
            bbox: BBox::new(d.x, d.y, d.w, d.h),
            score: d.score,
            depth: d.depth,
            class: d.class_id,
            embedding: d.embedding,
        })
        .collect();
    let frame = FrameInput {
        frame_index: body.frame_index,
        ego_yaw: body.ego_yaw,
        payload: FramePayload::Detections(detections),
    };
    let r = state.manager.track(&session, frame)?;
    respond(&state, id, &r, start).await
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
pub struct ImageQuery {
    pub frame_index: u64,
    /// Camera yaw change since the last frame, radians.
    pub ego_yaw: Option<f64>,
    /// Raw RGB8 (`content-type: application/octet-stream`) only.
    pub width: Option<u32>,
    pub height: Option<u32>,
}

/// One image frame in (the body is the JPEG, PNG or raw RGB8 bytes, by
/// `content-type`), detected by the service's detector, the tracks out.
#[utoipa::path(post, path = "/v1/sessions/{id}/images",
    params(("id" = String, Path, description = "session id, percent-encoded"), ImageQuery),
    request_body(content = Vec<u8>, content_type = "image/jpeg"),
    responses((status = 200, body = TrackResponseJson), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody), (status = 429, body = ErrorBody)))]
async fn post_image(
    State(state): State<HttpState>,
    Path(id): Path<String>,
    axum::extract::Query(query): axum::extract::Query<ImageQuery>,
    headers: axum::http::HeaderMap,
    body: axum::body::Bytes,
) -> Result<Json<TrackResponseJson>, ApiError> {
    let start = Instant::now();
    let content_type = headers.get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("");
    let format = match content_type.split(';').next().unwrap_or("").trim() {
        "image/jpeg" => ImageFormat::Jpeg,
        "image/png" => ImageFormat::Png,
        "application/octet-stream" => ImageFormat::Rgb8,
        other => {
            return Err(Error::invalid(
                "content-type",
                format!(
                    "{other:?}: send image/jpeg, image/png or application/octet-stream (raw RGB8 with width and height)"
                ),
            )
            .into());
        }
    };
    let session =
        state.manager.get(&key(&state, &id)?).inspect_err(|e| state.manager.metrics().count_error(e.code_name()))?;
    let image = ImageInput { format, data: body.to_vec(), width: query.width, height: query.height };
    let frame =
        FrameInput { frame_index: query.frame_index, ego_yaw: query.ego_yaw, payload: FramePayload::Image(image) };
    let r = state.manager.track_frame(&session, frame).await?;
    respond(&state, id, &r, start).await
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
pub struct TracksQuery {
    /// First frame (inclusive); default 0.
    #[serde(default)]
    pub from: u64,
    /// Last frame (inclusive); default: no bound.
    pub to: Option<u64>,
    /// Frames per page; default 1000, at most 10000.
    #[serde(default)]
    pub limit: u32,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct TracksJson {
    pub session_id: String,
    pub frames: Vec<crate::store::history::HistoryFrame>,
    /// Set when the page is full: ask again with `from` = this.
    pub next_from: Option<u64>,
}

/// Stored track history of a session (persistence on, `history = "all"`).
#[utoipa::path(get, path = "/v1/sessions/{id}/tracks",
    params(("id" = String, Path, description = "session id, percent-encoded"), TracksQuery),
    responses((status = 200, body = TracksJson), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody)))]
async fn get_tracks(
    State(state): State<HttpState>,
    Path(id): Path<String>,
    axum::extract::Query(q): axum::extract::Query<TracksQuery>,
) -> Result<Json<TracksJson>, ApiError> {
    let (frames, next_from) = state.manager.history(&key(&state, &id)?, q.from, q.to, q.limit).await?;
    Ok(Json(TracksJson { session_id: id, frames, next_from }))
}
