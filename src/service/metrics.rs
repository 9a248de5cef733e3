//! Prometheus metrics, all named `cylindtrack_*`, in a registry of the
//! service's own (so that tests with several servers do not share counters).

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
    TextEncoder,
};

pub struct Metrics {
    registry: Registry,
    /// Requests by front door (`grpc`, `http`), method or route, and code.
    pub requests: IntCounterVec,
    /// Request latency by door and method: unary calls and HTTP routes to
    /// their response, streams to their end.
    pub request_seconds: HistogramVec,
    pub frames: IntCounter,
    pub frame_errors: IntCounterVec,
    pub active_sessions: IntGauge,
    pub sessions_evicted: IntCounter,
    pub inflight_frames: IntGauge,
    pub open_streams: IntGauge,
    pub tracker_step_seconds: Histogram,
    pub frame_seconds: Histogram,
    pub detections: Histogram,
    pub sessions_restored: IntCounter,
    /// Sessions claimed from another replica whose lease had expired.
    pub sessions_taken_over: IntCounter,
    pub store_queue_depth: IntGauge,
    pub store_history_rows: IntCounter,
    pub store_history_tracks: IntCounter,
    pub store_checkpoints: IntCounter,
    pub store_dropped: IntCounter,
    pub store_fenced: IntCounter,
    pub store_write_errors: IntCounter,
    pub store_degraded: IntGauge,
    pub store_batch_seconds: Histogram,
    pub store_retention_deleted: IntCounter,
    pub detector_batch_size: HistogramVec,
    pub detector_queue_seconds: HistogramVec,
    pub detector_inference_seconds: HistogramVec,
    pub detector_queue_depth: IntGauge,
    /// 1 for the provider and model that run.
    pub detector_info: IntGaugeVec,
    /// Event-stream subscribers connected now (session and tenant streams).
    pub event_subscribers: IntGauge,
    /// Frames a slow subscriber skipped (its buffer was full): the robot's
    /// stream never waits for a subscriber.
    pub event_frames_skipped: IntCounter,
    /// NATS JetStream: messages acknowledged, re-sent after a failure, and
    /// dropped because the bounded queue was full (the bus was down longer
    /// than it holds).
    pub nats_published: IntCounter,
    pub nats_retries: IntCounter,
    /// Events not published, by reason (`queue_full`, `too_large`,
    /// `subject_too_long`, `refused`).
    pub nats_dropped: IntCounterVec,
    pub nats_queue_depth: IntGauge,
    /// Reloads of the keys file that failed (the keys in force stayed).
    pub auth_reload_failures: IntCounter,
    /// 1 while the keys in force are not the keys file's (its last reload
    /// failed, or it is gone).
    pub auth_keys_stale: IntGauge,
    /// Requests refused by a quota, by resource (`sessions`,
    /// `subscribers`, `decode_memory`) and scope (`identity`, `tenant`,
    /// `service`).
    pub quota_refusals: IntCounterVec,
    /// Frames and tracks the fleet fuser refused, by reason.
    pub fleet_rejected: IntCounterVec,
    /// Fleet tracks held, all tenants together.
    pub fleet_tracks: IntGauge,
    /// `cylindtrack fuse`: how far behind the bus its slowest tenant is.
    pub fleet_lag_seconds: prometheus::Gauge,
    /// `cylindtrack fuse`: shards and tenants this process fuses now.
    pub fuse_shards: IntGauge,
    pub fuse_tenants: IntGauge,
    /// `cylindtrack fuse`: frames read off the bus, by outcome.
    pub fuse_frames: IntCounterVec,
    /// `cylindtrack fuse`: fleet updates acknowledged by JetStream, and
    /// checkpoints written.
    pub fuse_published: IntCounter,
    pub fuse_checkpoints: IntCounter,
    /// Bytes of decoded images and their preprocessing held now, under
    /// `limits.decode_memory_bytes`.
    pub decode_memory_bytes: IntGauge,
}

/// Microseconds to seconds: the tracker step sits at 10 us - 2 ms.
const LATENCY_BUCKETS: &[f64] =
    &[5e-6, 1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 1.0];

impl Metrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let counter = |name: &str, help: &str| {
            let c = IntCounter::new(name, help).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let gauge = |name: &str, help: &str| {
            let g = IntGauge::new(name, help).expect("valid metric");
            registry.register(Box::new(g.clone())).expect("unique metric");
            g
        };
        let histogram = |name: &str, help: &str, buckets: Vec<f64>| {
            let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets)).expect("valid metric");
            registry.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        let frame_errors = IntCounterVec::new(
            Opts::new("cylindtrack_frame_errors_total", "Rejected frames (both doors, streams included) by gRPC code"),
            &["code"],
        )
        .expect("valid metric");
        registry.register(Box::new(frame_errors.clone())).expect("unique metric");
        let per_provider = |name: &str, help: &str, buckets: Vec<f64>| {
            let h = HistogramVec::new(HistogramOpts::new(name, help).buckets(buckets), &["provider"])
                .expect("valid metric");
            registry.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        let detector_info = IntGaugeVec::new(
            Opts::new("cylindtrack_detector_info", "The detector that runs: provider and model"),
            &["provider", "model"],
        )
        .expect("valid metric");
        registry.register(Box::new(detector_info.clone())).expect("unique metric");
        let requests = IntCounterVec::new(
            Opts::new(
                "cylindtrack_requests_total",
                "Requests by front door, method or route, and gRPC code or HTTP status",
            ),
            &["door", "method", "code"],
        )
        .expect("valid metric");
        registry.register(Box::new(requests.clone())).expect("unique metric");
        let nats_dropped = IntCounterVec::new(
            Opts::new(
                "cylindtrack_nats_dropped_total",
                "Events not published, by reason: queue_full (the bus unreachable for longer than the queue holds), \
                 too_large (over the server's max_payload with tracks capped), subject_too_long, refused (by the server)",
            ),
            &["reason"],
        )
        .expect("valid metric");
        for reason in DropReason::ALL {
            nats_dropped.with_label_values(&[reason.name()]);
        }
        registry.register(Box::new(nats_dropped.clone())).expect("unique metric");
        let quota_refusals = IntCounterVec::new(
            Opts::new("cylindtrack_quota_refusals_total", "Requests refused by a quota, by resource and scope"),
            &["resource", "scope"],
        )
        .expect("valid metric");
        for resource in ["sessions", "subscribers", "decode_memory"] {
            for scope in ["identity", "tenant", "service"] {
                quota_refusals.with_label_values(&[resource, scope]);
            }
        }
        registry.register(Box::new(quota_refusals.clone())).expect("unique metric");
        let fleet_rejected = IntCounterVec::new(
            Opts::new(
                "cylindtrack_fleet_rejected_total",
                "What the fleet fuser refused, by reason: late (a frame beyond fleet.fuser.max_lateness), clock \
                 (a timestamp beyond max_clock_skew from its arrival), pose_jump (frames held after a localiser \
                 jump), gate (a bound track that disagreed with the other robots'); per session in its info",
            ),
            &["reason"],
        )
        .expect("valid metric");
        for reason in crate::fleet::Rejection::ALL {
            fleet_rejected.with_label_values(&[reason.as_str()]);
        }
        registry.register(Box::new(fleet_rejected.clone())).expect("unique metric");
        let fuse_frames = IntCounterVec::new(
            Opts::new(
                "cylindtrack_fuse_frames_total",
                "Frames a fleet fuser process read off the bus, by outcome: applied, duplicate (a frame index it \
                 had, sent again by a replica that took the session over), unreadable, without_input (published \
                 by a service that does not carry fleet_input)",
            ),
            &["outcome"],
        )
        .expect("valid metric");
        for outcome in ["applied", "duplicate", "unreadable", "without_input"] {
            fuse_frames.with_label_values(&[outcome]);
        }
        registry.register(Box::new(fuse_frames.clone())).expect("unique metric");
        let fleet_lag_seconds = prometheus::Gauge::new(
            "cylindtrack_fleet_lag_seconds",
            "Fleet fuser: seconds since the bus took the oldest frame not yet fused, its slowest tenant's (0 when \
             caught up)",
        )
        .expect("valid metric");
        registry.register(Box::new(fleet_lag_seconds.clone())).expect("unique metric");
        let request_seconds = HistogramVec::new(
            HistogramOpts::new(
                "cylindtrack_request_seconds",
                "Request latency by front door and method or route (streams: until they end)",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["door", "method"],
        )
        .expect("valid metric");
        registry.register(Box::new(request_seconds.clone())).expect("unique metric");
        let build_info = IntGaugeVec::new(
            Opts::new("cylindtrack_build_info", "The running build: 1, labelled with its version"),
            &["version"],
        )
        .expect("valid metric");
        build_info.with_label_values(&[env!("CARGO_PKG_VERSION")]).set(1);
        registry.register(Box::new(build_info)).expect("unique metric");
        // process_* (resident memory, CPU seconds, open and max fds, start
        // time), read from /proc at each scrape.
        #[cfg(target_os = "linux")]
        registry
            .register(Box::new(prometheus::process_collector::ProcessCollector::for_self()))
            .expect("unique metric");
        Self {
            requests,
            request_seconds,
            detector_batch_size: per_provider(
                "cylindtrack_detector_batch_size",
                "Frames per detector inference call",
                vec![1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0],
            ),
            detector_queue_seconds: per_provider(
                "cylindtrack_detector_queue_seconds",
                "Time a frame waited in the detector queue for its batch",
                LATENCY_BUCKETS.to_vec(),
            ),
            detector_inference_seconds: per_provider(
                "cylindtrack_detector_inference_seconds",
                "One batch's inference and decoding",
                LATENCY_BUCKETS.to_vec(),
            ),
            detector_queue_depth: gauge(
                "cylindtrack_detector_queue_depth",
                "Image frames admitted to the detector and not yet taken by a worker",
            ),
            detector_info,
            event_subscribers: gauge("cylindtrack_event_subscribers", "Event-stream subscribers connected now"),
            event_frames_skipped: counter(
                "cylindtrack_event_frames_skipped_total",
                "Frames skipped by event subscribers that fell behind their buffer",
            ),
            nats_published: counter("cylindtrack_nats_published_total", "Events acknowledged by NATS JetStream"),
            nats_retries: counter("cylindtrack_nats_retries_total", "NATS publishes sent again after a failure"),
            nats_dropped,
            nats_queue_depth: gauge("cylindtrack_nats_queue_depth", "Events waiting for NATS"),
            auth_reload_failures: counter(
                "cylindtrack_auth_reload_failures_total",
                "Reloads of auth.keys_file that failed; the keys in force stayed",
            ),
            auth_keys_stale: gauge(
                "cylindtrack_auth_keys_stale",
                "1 while the keys in force are not auth.keys_file's (its last reload failed)",
            ),
            quota_refusals,
            fleet_rejected,
            fleet_tracks: gauge("cylindtrack_fleet_tracks", "Fleet tracks held, all tenants together"),
            fleet_lag_seconds,
            fuse_shards: gauge("cylindtrack_fuse_shards", "Fleet fuser: shards this process holds the lease of"),
            fuse_tenants: gauge("cylindtrack_fuse_tenants", "Fleet fuser: tenants this process fuses now"),
            fuse_frames,
            fuse_published: counter(
                "cylindtrack_fuse_published_total",
                "Fleet fuser: fleet updates acknowledged by JetStream",
            ),
            fuse_checkpoints: counter("cylindtrack_fuse_checkpoints_total", "Fleet fuser: checkpoints written"),
            decode_memory_bytes: gauge(
                "cylindtrack_decode_memory_bytes",
                "Bytes of decoded images and their preprocessing held now (limits.decode_memory_bytes)",
            ),
            frames: counter("cylindtrack_frames_total", "Frames tracked"),
            frame_errors,
            active_sessions: gauge("cylindtrack_active_sessions", "Sessions held in memory"),
            sessions_evicted: counter("cylindtrack_sessions_evicted_total", "Sessions evicted for idleness"),
            sessions_taken_over: counter(
                "cylindtrack_sessions_taken_over_total",
                "Sessions claimed from another replica whose lease had expired",
            ),
            inflight_frames: gauge("cylindtrack_inflight_frames", "Frames being processed now (queue depth)"),
            open_streams: gauge("cylindtrack_open_streams", "Track streams open now"),
            tracker_step_seconds: histogram(
                "cylindtrack_tracker_step_seconds",
                "Tracker::step duration",
                LATENCY_BUCKETS.to_vec(),
            ),
            frame_seconds: histogram(
                "cylindtrack_frame_seconds",
                "Server-side end-to-end frame latency, request decoded to response built",
                LATENCY_BUCKETS.to_vec(),
            ),
            detections: histogram(
                "cylindtrack_frame_detections",
                "Detections per frame",
                vec![0.0, 1.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 5000.0],
            ),
            sessions_restored: counter(
                "cylindtrack_sessions_restored_total",
                "Sessions attached from a stored checkpoint",
            ),
            store_queue_depth: gauge(
                "cylindtrack_store_queue_depth",
                "History frames waiting for the database (queued and in the batch being written)",
            ),
            store_history_rows: counter(
                "cylindtrack_store_history_rows_total",
                "Track-history rows (frames) committed",
            ),
            store_history_tracks: counter(
                "cylindtrack_store_history_tracks_total",
                "Track records committed inside history rows",
            ),
            store_checkpoints: counter("cylindtrack_store_checkpoints_total", "Tracker checkpoints committed"),
            store_dropped: counter(
                "cylindtrack_store_dropped_total",
                "History frames dropped because the store queue was full",
            ),
            store_fenced: counter(
                "cylindtrack_store_fenced_total",
                "Writes refused because another replica holds the session's lease",
            ),
            store_write_errors: counter("cylindtrack_store_write_errors_total", "Failed database batches (retried)"),
            store_degraded: gauge("cylindtrack_store_degraded", "1 while database writes are failing"),
            store_batch_seconds: histogram(
                "cylindtrack_store_batch_seconds",
                "Duration of one committed database batch",
                LATENCY_BUCKETS.to_vec(),
            ),
            store_retention_deleted: counter(
                "cylindtrack_store_retention_deleted_total",
                "History rows deleted by store.history_max_age_secs and store.history_max_bytes",
            ),
            registry,
        }
    }

    /// The store's handles.
    pub fn store(&self) -> crate::store::StoreMetrics {
        crate::store::StoreMetrics {
            queue_depth: self.store_queue_depth.clone(),
            history_rows: self.store_history_rows.clone(),
            history_tracks: self.store_history_tracks.clone(),
            checkpoints: self.store_checkpoints.clone(),
            dropped: self.store_dropped.clone(),
            fenced: self.store_fenced.clone(),
            write_errors: self.store_write_errors.clone(),
            degraded: self.store_degraded.clone(),
            batch_seconds: self.store_batch_seconds.clone(),
            sessions_restored: self.sessions_restored.clone(),
            retention_deleted: self.store_retention_deleted.clone(),
        }
    }

    /// The pool's handles, labelled with the provider that runs.
    pub fn detector(&self, provider: crate::detector::Provider) -> crate::detector::PoolMetrics {
        let label = [provider.name()];
        crate::detector::PoolMetrics {
            batch_size: self.detector_batch_size.with_label_values(&label),
            queue_seconds: self.detector_queue_seconds.with_label_values(&label),
            inference_seconds: self.detector_inference_seconds.with_label_values(&label),
            queue_depth: self.detector_queue_depth.clone(),
        }
    }

    pub fn count_error(&self, code: &str) {
        self.frame_errors.with_label_values(&[code]).inc();
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut out).expect("text encoding cannot fail");
        String::from_utf8(out).expect("prometheus text is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Why an event was not published to the bus: the label values of
/// `cylindtrack_nats_dropped_total`, all present from the start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// The queue to the publisher was full (the bus down for too long).
    QueueFull,
    /// Over the server's `max_payload`, even with its tracks capped.
    TooLarge,
    /// A subject or message id over `MAX_SUBJECT_BYTES`.
    SubjectTooLong,
    /// The server or client refused the message itself (not the link).
    Refused,
}

impl DropReason {
    pub const ALL: [DropReason; 4] =
        [DropReason::QueueFull, DropReason::TooLarge, DropReason::SubjectTooLong, DropReason::Refused];

    pub fn name(self) -> &'static str {
        match self {
            DropReason::QueueFull => "queue_full",
            DropReason::TooLarge => "too_large",
            DropReason::SubjectTooLong => "subject_too_long",
            DropReason::Refused => "refused",
        }
    }
}
