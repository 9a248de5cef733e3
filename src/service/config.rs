//! Service configuration: defaults, then a TOML file, then environment
//! variables `CYLINDTRACK__SECTION__KEY`, then command-line flags.

use crate::detector::DetectorSettings;
use crate::store::StoreSettings;
use crate::{Error, Result};
use figment::Figment;
use figment::providers::{Env, Format, Serialized, Toml};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The project's own detector, relative to the project root.
pub const REFERENCE_MODEL: &str = "models/reference/detector.onnx";

/// `store.history_max_bytes` of `serve` unless configured.
pub const SERVE_HISTORY_MAX_BYTES: u64 = 1 << 30;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// gRPC listen address.
    pub grpc_addr: String,
    /// HTTP listen address (health, metrics, REST).
    pub http_addr: String,
    pub limits: Limits,
    pub sessions: SessionSettings,
    /// Seconds streams may keep running after SIGTERM before they are closed
    /// with UNAVAILABLE.
    pub drain_timeout_secs: f64,
    pub log: LogSettings,
    /// Persistence. Off in `ServiceConfig::default()` (embedding and tests);
    /// `cylindtrack serve` starts from [`ServiceConfig::serve_defaults`],
    /// the SQLite file under `./data`.
    pub store: StoreSettings,
    /// The ONNX detector for image frames (off without `detector.model`).
    pub detector: DetectorSettings,
    /// Credentials, identities and roles.
    pub auth: super::auth::AuthSettings,
    /// TLS on both listeners.
    pub tls: super::tls::TlsSettings,
    /// The event streams (`/v1/sessions/{id}/events`, `/v1/events`).
    pub events: super::events::EventSettings,
    /// Publishing the same events to NATS JetStream (off without `nats.url`).
    pub nats: super::nats::NatsSettings,
    /// One identity per person across each tenant's robots (off by default).
    pub fleet: super::fleet::FleetSettings,
    /// `cylindtrack fuse`: the fleet fuser beyond one replica, on NATS.
    pub fuse: super::fuse::FuseSettings,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Sessions held at once, all tenants together.
    pub max_sessions: usize,
    /// Sessions one tenant holds at once, under `max_sessions`, so that one
    /// tenant cannot fill the replica; unset: only `max_sessions`.
    pub max_sessions_per_tenant: Option<usize>,
    /// Per-tenant overrides of `max_sessions_per_tenant`
    /// (`[limits.tenant_max_sessions]`, `fleet-a = 500`).
    pub tenant_max_sessions: std::collections::BTreeMap<String, usize>,
    /// Bytes of decoded images and their preprocessing held at once, all
    /// sessions together; an image frame that does not fit waits for room
    /// up to `decode_wait_secs`, then gets RESOURCE_EXHAUSTED.
    pub decode_memory_bytes: usize,
    /// How long an image frame waits for decode memory.
    pub decode_wait_secs: f64,
    /// Pixels (width x height) of a session fed images, at most; unset: 16
    /// times the model's input, at least 3840x1920.
    pub max_image_pixels: Option<u64>,
    /// Detections in one frame.
    pub max_detections_per_frame: usize,
    /// Largest gRPC message, either direction (images need more than 4 MiB).
    pub max_message_bytes: usize,
    /// Frames being processed at once across all sessions.
    pub max_inflight_frames: usize,
    /// Responses a stream buffers for a slow client before it stops reading.
    pub stream_buffer: usize,
    /// HTTP/1: the request head must arrive within this (slowloris), also
    /// the next request's on a kept-alive connection.
    pub header_read_timeout_secs: f64,
    /// A connection on either door with no byte read, or a write that cannot
    /// complete, for this long is closed.
    pub idle_timeout_secs: f64,
    /// HTTP/2 on both doors: a ping after this long without a frame ...
    pub keepalive_interval_secs: f64,
    /// ... and the connection closed when its answer takes longer.
    pub keepalive_timeout_secs: f64,
    /// HTTP/2 streams (gRPC calls) open at once on one connection.
    pub max_concurrent_streams: u32,
    /// An HTTP request, body included, must be answered within this.
    pub request_timeout_secs: f64,
    /// Bytes of request bodies (HTTP) and messages (gRPC) over 64 KiB being
    /// received at once, together; one that does not fit is refused with 429
    /// / RESOURCE_EXHAUSTED. At least `max_message_bytes`.
    pub max_body_bytes_in_flight: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SessionSettings {
    /// A session without frames for this long is evicted.
    pub idle_timeout_secs: f64,
    /// How often the eviction sweep runs.
    pub sweep_interval_secs: f64,
    /// The tenant of every request while credentials are off.
    pub default_tenant: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogSettings {
    /// JSON lines instead of human-readable text.
    pub json: bool,
    /// A tracing filter, e.g. `info` or `cylindtrack=debug`.
    pub level: String,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            grpc_addr: "127.0.0.1:50051".into(),
            http_addr: "127.0.0.1:8080".into(),
            limits: Limits::default(),
            sessions: SessionSettings::default(),
            drain_timeout_secs: 10.0,
            log: LogSettings::default(),
            store: StoreSettings::default(),
            detector: DetectorSettings::default(),
            auth: Default::default(),
            tls: Default::default(),
            events: Default::default(),
            nats: Default::default(),
            fleet: Default::default(),
            fuse: Default::default(),
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 20_000,
            max_sessions_per_tenant: None,
            tenant_max_sessions: Default::default(),
            decode_memory_bytes: 1024 * 1024 * 1024,
            decode_wait_secs: 2.0,
            max_image_pixels: None,
            max_detections_per_frame: 4096,
            max_message_bytes: 64 * 1024 * 1024,
            max_inflight_frames: 1024,
            stream_buffer: 32,
            header_read_timeout_secs: 10.0,
            idle_timeout_secs: 300.0,
            keepalive_interval_secs: 20.0,
            keepalive_timeout_secs: 20.0,
            max_concurrent_streams: 1024,
            request_timeout_secs: 60.0,
            max_body_bytes_in_flight: 256 * 1024 * 1024,
        }
    }
}

impl Default for SessionSettings {
    fn default() -> Self {
        Self { idle_timeout_secs: 600.0, sweep_interval_secs: 5.0, default_tenant: "default".into() }
    }
}

impl Default for LogSettings {
    fn default() -> Self {
        Self { json: false, level: "info".into() }
    }
}

impl ServiceConfig {
    /// What `cylindtrack serve` starts from: the defaults with the embedded
    /// SQLite store under `store.data_dir`.
    pub fn serve_defaults() -> Self {
        let mut c = Self::default();
        c.store.url = "sqlite".into();
        // A trial run keeps a bounded history (36 000 frames of a trial made
        // 73 MB, so 1 GiB holds about half a million); 0 lifts the bound.
        c.store.history_max_bytes = SERVE_HISTORY_MAX_BYTES;
        // Frames work out of the box from the project folder: the committed
        // reference detector (`detector.model = ""` turns it off).
        if Path::new(REFERENCE_MODEL).is_file() {
            c.detector.model = Some(REFERENCE_MODEL.into());
        }
        c
    }

    /// A configuration from TOML text, read as [`Self::load`] reads a file
    /// (without the environment).
    pub fn from_toml(text: &str) -> Result<Self> {
        Self::over_serve_defaults(Figment::from(Toml::string(text)))
    }

    /// Serve defaults (the embedded store, the reference detector when the
    /// working directory is the project), the TOML file (if given), then
    /// `CYLINDTRACK__*` variables.
    pub fn load(file: Option<&Path>) -> Result<Self> {
        let mut user = Figment::new();
        if let Some(path) = file {
            if !path.is_file() {
                return Err(Error::Config(format!("config file {} does not exist", path.display())));
            }
            user = user.merge(Toml::file(path));
        }
        Self::over_serve_defaults(user.merge(Env::prefixed("CYLINDTRACK__").split("__").lowercase(true)))
    }

    /// What the user gave over the serve defaults, checked.
    fn over_serve_defaults(user: Figment) -> Result<Self> {
        let mut config: ServiceConfig = Figment::from(Serialized::defaults(ServiceConfig::serve_defaults()))
            .merge(user.clone())
            .extract()
            .map_err(|e| Error::Config(crate::error::truncate(e.to_string(), 512)))?;
        // The reference detector loaded by default is a convenience: on a
        // machine without the runtime it must not stop a start nobody asked
        // it for. A model the user names is required unless they say not.
        if user.find_value("detector.model").is_err() && user.find_value("detector.required").is_err() {
            config.detector.required = false;
        }
        config.validate()?;
        Ok(config)
    }

    pub fn validate(&self) -> Result<()> {
        let l = &self.limits;
        for (name, v) in [
            ("limits.max_sessions", l.max_sessions),
            ("limits.max_detections_per_frame", l.max_detections_per_frame),
            ("limits.max_message_bytes", l.max_message_bytes),
            ("limits.max_inflight_frames", l.max_inflight_frames),
            ("limits.stream_buffer", l.stream_buffer),
            ("limits.max_concurrent_streams", l.max_concurrent_streams as usize),
            ("limits.max_body_bytes_in_flight", l.max_body_bytes_in_flight),
            ("limits.decode_memory_bytes", l.decode_memory_bytes),
            ("limits.max_sessions_per_tenant", l.max_sessions_per_tenant.unwrap_or(1)),
        ] {
            if v == 0 {
                return Err(Error::Config(format!("{name} must be at least 1")));
            }
        }
        if l.max_body_bytes_in_flight < l.max_message_bytes {
            return Err(Error::Config(format!(
                "limits.max_body_bytes_in_flight ({}) must be at least limits.max_message_bytes ({}), or no \
                 message of the largest size could ever be received",
                l.max_body_bytes_in_flight, l.max_message_bytes
            )));
        }
        for (name, v) in [
            ("sessions.idle_timeout_secs", self.sessions.idle_timeout_secs),
            ("sessions.sweep_interval_secs", self.sessions.sweep_interval_secs),
            ("drain_timeout_secs", self.drain_timeout_secs),
            ("limits.header_read_timeout_secs", l.header_read_timeout_secs),
            ("limits.idle_timeout_secs", l.idle_timeout_secs),
            ("limits.keepalive_interval_secs", l.keepalive_interval_secs),
            ("limits.keepalive_timeout_secs", l.keepalive_timeout_secs),
            ("limits.request_timeout_secs", l.request_timeout_secs),
            ("limits.decode_wait_secs", l.decode_wait_secs),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::Config(format!("{name} must be a positive number of seconds, got {v}")));
            }
        }
        for (tenant, n) in &l.tenant_max_sessions {
            if *n == 0 {
                return Err(Error::Config(format!("limits.tenant_max_sessions.{tenant} must be at least 1")));
            }
        }
        self.store.validate()?;
        self.tls.validate()?;
        self.events.validate()?;
        self.nats.validate()?;
        self.fleet.validate()?;
        self.fuse.validate()?;
        Ok(self.detector.validate()?)
    }

    /// The safe default: an open service (no credential configured and
    /// `auth.mode` not `none`) listens on loopback addresses only.
    pub fn check_exposure(&self, credentials_required: bool) -> Result<()> {
        if credentials_required || self.auth.mode == super::auth::AuthMode::None {
            return Ok(());
        }
        for (name, addr) in [("grpc_addr", &self.grpc_addr), ("http_addr", &self.http_addr)] {
            if !is_loopback(addr) {
                return Err(Error::Config(format!(
                    "refusing to serve {name} {addr} without credentials: configure auth.keys or auth.keys_file \
                     (or auth.certs with tls), or set auth.mode = \"none\" to serve it open on purpose"
                )));
            }
        }
        Ok(())
    }
}

/// Whether a listen address is on the loopback interface (`localhost`,
/// 127.0.0.0/8, ::1); anything else, a wildcard included, is not.
pub fn is_loopback(addr: &str) -> bool {
    let host = match addr.rsplit_once(':') {
        Some((host, _)) => host.trim_start_matches('[').trim_end_matches(']'),
        None => addr,
    };
    host.eq_ignore_ascii_case("localhost") || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_open_service_listens_on_loopback_only_unless_told_otherwise() {
        for (addr, loopback) in [
            ("127.0.0.1:80", true),
            ("127.3.2.1:1", true),
            ("[::1]:5", true),
            ("localhost:9", true),
            ("0.0.0.0:1", false),
            ("[::]:1", false),
            ("10.0.0.5:1", false),
        ] {
            assert_eq!(is_loopback(addr), loopback, "{addr}");
        }
        let mut c = ServiceConfig { grpc_addr: "0.0.0.0:50051".into(), ..Default::default() };
        let e = c.check_exposure(false).unwrap_err().to_string();
        assert!(e.contains("grpc_addr 0.0.0.0:50051") && e.contains("auth.mode = \"none\""), "{e}");
        assert!(c.check_exposure(true).is_ok(), "with credentials");
        c.auth.mode = super::super::auth::AuthMode::None;
        assert!(c.check_exposure(false).is_ok(), "open on purpose");
    }

    #[test]
    #[expect(clippy::result_large_err, reason = "figment's Jail API fixes the closure's error type")]
    fn file_then_environment_override_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "grpc_addr = \"127.0.0.1:7000\"\n[limits]\nmax_sessions = 5\n").unwrap();
        figment::Jail::expect_with(|jail| {
            jail.set_env("CYLINDTRACK__LIMITS__MAX_DETECTIONS_PER_FRAME", "77");
            let c = ServiceConfig::load(Some(&path)).unwrap();
            assert_eq!(c.grpc_addr, "127.0.0.1:7000");
            assert_eq!(c.limits.max_sessions, 5);
            assert_eq!(c.limits.max_detections_per_frame, 77);
            assert_eq!(c.http_addr, ServiceConfig::default().http_addr);
            Ok(())
        });
    }

    #[test]
    #[expect(clippy::result_large_err, reason = "figment's Jail API fixes the closure's error type")]
    fn only_a_detector_the_user_names_is_required() {
        figment::Jail::expect_with(|jail| {
            // the implicit default, whether or not the reference model is there
            assert!(!ServiceConfig::load(None).unwrap().detector.required);
            jail.set_env("CYLINDTRACK__DETECTOR__MODEL", "m.onnx");
            assert!(ServiceConfig::load(None).unwrap().detector.required);
            jail.set_env("CYLINDTRACK__DETECTOR__REQUIRED", "false");
            assert!(!ServiceConfig::load(None).unwrap().detector.required);
            Ok(())
        });
    }

    #[test]
    fn unknown_keys_and_bad_values_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "[limits]\nmax_sesions = 5\n").unwrap();
        assert!(ServiceConfig::load(Some(&path)).unwrap_err().to_string().contains("max_sesions"));
        std::fs::write(&path, "[limits]\nmax_sessions = 0\n").unwrap();
        assert!(ServiceConfig::load(Some(&path)).unwrap_err().to_string().contains("limits.max_sessions"));
        assert!(ServiceConfig::load(Some(Path::new("/nonexistent.toml"))).is_err());
    }
}
