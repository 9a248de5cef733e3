//! What a session is, below both the service and the store: its key, the
//! spec a client opens it with, and the rules on a spec (validation and the
//! geometry an attach must agree with), each stated once.

use cylindtrack_core::geometry::ErpFrame;
use cylindtrack_core::tracker::{Tracker, TrackerConfig};
use cylindtrack_core::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Sessions are keyed by tenant and id: the tenant comes from the request
/// layer, never from a request field, so two tenants may use the same id.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SessionKey {
    pub tenant: String,
    pub id: String,
}

impl SessionKey {
    pub fn new(tenant: &str, id: &str) -> Result<Self> {
        if let Some(why) = id_problem(id, MAX_SESSION_ID_LEN) {
            return Err(Error::invalid("session_id", why));
        }
        Ok(Self { tenant: tenant.to_string(), id: id.to_string() })
    }
}

pub const MAX_SESSION_ID_LEN: usize = 256;

/// Why `id` cannot name a session or a tenant, if it cannot: empty, over
/// `max_bytes`, or holding a character that is invisible or reorders or
/// breaks text (controls, format characters such as U+202E, line and
/// paragraph separators), which would let an id hide or forge what a log
/// line or a listing shows.
pub fn id_problem(id: &str, max_bytes: usize) -> Option<String> {
    if id.is_empty() || id.len() > max_bytes {
        return Some(format!("must be 1-{max_bytes} bytes, got {}", id.len()));
    }
    let bad = id.chars().find(|c| hides_text(*c))?;
    Some(format!("must not hold control, format or separator characters (found U+{:04X})", bad as u32))
}

/// Whether `c` is invisible or reorders or breaks the text around it.
pub fn hides_text(c: char) -> bool {
    use unicode_properties::{GeneralCategory, UnicodeGeneralCategory};
    matches!(
        c.general_category(),
        GeneralCategory::Control
            | GeneralCategory::Format
            | GeneralCategory::LineSeparator
            | GeneralCategory::ParagraphSeparator
            | GeneralCategory::Unassigned
            | GeneralCategory::Surrogate
            | GeneralCategory::PrivateUse
    )
}

/// The kind of frames a session is fed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    #[default]
    Detections,
    Images,
}

impl InputKind {
    pub fn name(self) -> &'static str {
        match self {
            InputKind::Detections => "detections",
            InputKind::Images => "images",
        }
    }
}

/// What a client asks for when it opens a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionSpec {
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub preset: String,
    pub settings: BTreeMap<String, String>,
    pub input: InputKind,
    /// Where the camera sits on the robot, for map-frame positions; absent
    /// means at the robot's origin facing forward.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mounting: Option<cylindtrack_core::map::Mounting>,
}

impl SessionSpec {
    /// Nothing named: as an attach, "whatever the session has"
    /// ([`Self::check_attach`]); as a listing of a stored session whose spec
    /// does not parse, nothing known.
    pub fn unspecified() -> Self {
        SessionSpec {
            width: 0,
            height: 0,
            fps: 0.0,
            preset: String::new(),
            settings: BTreeMap::new(),
            input: InputKind::Detections,
            mounting: None,
        }
    }

    /// The defaults a client may leave out (fps 0 means 30, no preset means
    /// [`cylindtrack_core::tracker::Preset::DEFAULT`]), filled in once by the registry before a session
    /// is created, so every reader of a stored spec sees the values the
    /// tracker runs with (a session stored before the default changed keeps
    /// the preset it was created with).
    pub fn with_defaults(mut self) -> Self {
        if self.fps == 0.0 {
            self.fps = 30.0;
        }
        if self.preset.is_empty() {
            self.preset = cylindtrack_core::tracker::Preset::DEFAULT.name().into();
        }
        self
    }

    /// A new tracker for this spec; every field is checked here, so a spec
    /// that builds a tracker is one that may be stored.
    pub fn tracker(&self) -> Result<Tracker> {
        if self.width == 0 {
            return Err(Error::invalid("width", "must be > 0 to create a session"));
        }
        if self.height == 0 {
            return Err(Error::invalid("height", "must be > 0 to create a session"));
        }
        if let Some(m) = &self.mounting {
            m.validate("mounting")?;
        }
        let overrides: Vec<String> = self.settings.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let config = TrackerConfig::named(&self.preset)?.with_overrides(overrides.iter().map(String::as_str))?;
        Tracker::new(config, ErpFrame::new(self.width as f64, self.height as f64)?, self.fps)
    }

    /// The rule of an attach: a request for an existing session must name
    /// what the session has or leave it out (frame size and fps 0, no
    /// preset, no settings: "whatever it has"); `requested` is the request as
    /// sent, before [`Self::with_defaults`]. A different tracker is refused
    /// like a different geometry rather than silently not applied.
    pub fn check_attach(&self, id: &str, requested: &SessionSpec) -> Result<()> {
        let (w, h) = (self.width, self.height);
        if (requested.width != 0 && requested.width != w) || (requested.height != 0 && requested.height != h) {
            return Err(Error::FailedPrecondition(format!(
                "session {id:?} exists with a {w}x{h} frame; the request asks for {}x{}",
                requested.width, requested.height
            )));
        }
        if requested.fps != 0.0 && requested.fps != self.fps {
            return Err(Error::FailedPrecondition(format!(
                "session {id:?} exists at {} fps; the request asks for {}",
                self.fps, requested.fps
            )));
        }
        if !requested.preset.is_empty() && requested.preset != self.preset {
            return Err(Error::FailedPrecondition(format!(
                "session {id:?} exists with preset {:?}; the request asks for {}",
                self.preset,
                cylindtrack_core::text::echo(&requested.preset)
            )));
        }
        if requested.mounting.is_some() && requested.mounting != self.mounting {
            return Err(Error::FailedPrecondition(format!(
                "session {id:?} exists with {}; the request asks for mounting {}; leave mounting out to attach",
                self.mounting.map_or("no mounting (the robot's origin, facing forward)".to_string(), |m| format!(
                    "mounting {m}"
                )),
                requested.mounting.map_or(String::new(), |m| m.to_string()),
            )));
        }
        if !requested.settings.is_empty() && requested.settings != self.settings {
            let named =
                |m: &BTreeMap<String, String>| m.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(", ");
            return Err(Error::FailedPrecondition(format!(
                "session {id:?} exists with settings {{{}}}; the request asks for {}; leave settings out to attach",
                cylindtrack_core::text::echo(&named(&self.settings)),
                cylindtrack_core::text::echo(&named(&requested.settings)),
            )));
        }
        Ok(())
    }
}

/// Where a listed session is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SessionStatus {
    /// In memory on this replica.
    Active,
    /// Persisted and not in memory here: the next attach resumes it from its
    /// latest checkpoint (on this replica or the one whose lease holds it).
    Stored,
}

impl SessionStatus {
    pub fn name(self) -> &'static str {
        match self {
            SessionStatus::Active => "active",
            SessionStatus::Stored => "stored",
        }
    }
}

/// A snapshot of a session for listings, from memory or from the store.
#[derive(Debug, Clone, Serialize)]
pub struct SessionInfo {
    pub tenant: String,
    pub session_id: String,
    pub spec: SessionSpec,
    pub status: SessionStatus,
    /// The kind of frames the session was fed last (its declared kind before
    /// any frame).
    pub input: InputKind,
    pub last_frame: Option<u64>,
    pub frames: u64,
    pub live_tracks: usize,
    pub created_unix: f64,
    pub idle_seconds: f64,
    pub resumed_from_frame: Option<u64>,
    /// The robot's pose at the last frame, when it had one.
    pub pose: Option<cylindtrack_core::map::Pose>,
    /// Frames per second over the last few seconds (0 for a stored session).
    pub frame_rate: f64,
    /// Server time of the last frame, µs.
    pub latency_us: u64,
    /// What the fleet fuser refused of this session, by reason; empty when
    /// fleet fusion is off.
    pub fleet_rejected: std::collections::BTreeMap<String, u64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(width: u32, height: u32) -> SessionSpec {
        SessionSpec {
            width,
            height,
            fps: 0.0,
            preset: String::new(),
            settings: BTreeMap::new(),
            input: InputKind::Detections,
            mounting: None,
        }
    }

    #[test]
    fn an_attach_may_leave_the_geometry_out_but_not_change_it() {
        let live = spec(2048, 480).with_defaults();
        assert!(live.check_attach("a", &spec(0, 0)).is_ok());
        assert!(live.check_attach("a", &spec(2048, 0)).is_ok());
        let e = live.check_attach("a", &spec(1024, 480)).unwrap_err();
        assert!(matches!(e, Error::FailedPrecondition(_)), "{e:?}");
        assert!(e.to_string().contains("2048x480") && e.to_string().contains("1024x480"), "{e}");
    }

    #[test]
    fn an_attach_may_leave_the_tracker_out_but_not_change_it() {
        let mut live = spec(2048, 480).with_defaults();
        live.settings.insert("lambda_z".into(), "0.5".into());
        let asked = |preset: &str, settings: &[(&str, &str)], fps: f64| SessionSpec {
            fps,
            preset: preset.into(),
            settings: settings.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
            ..spec(0, 0)
        };
        assert!(live.check_attach("a", &asked("", &[], 0.0)).is_ok());
        // Naming the default preset is the same as leaving it out.
        assert!(live.check_attach("a", &asked("gated", &[("lambda_z", "0.5")], 30.0)).is_ok());
        for (request, what) in [
            (asked("bytetrack", &[], 0.0), "preset"),
            (asked("", &[("lambda_z", "0.4")], 0.0), "settings"),
            (asked("", &[], 10.0), "fps"),
            (
                SessionSpec {
                    mounting: Some(cylindtrack_core::map::Mounting { yaw: 0.1, x: 0.0, y: 0.0 }),
                    ..spec(0, 0)
                },
                "mounting",
            ),
        ] {
            let e = live.check_attach("a", &request).unwrap_err();
            assert!(matches!(e, Error::FailedPrecondition(_)), "{what}: {e:?}");
            assert!(e.to_string().contains(what), "{what}: {e}");
        }
    }

    #[test]
    fn every_invalid_field_is_named_before_anything_is_built() {
        let spec = |w, h| spec(w, h).with_defaults();
        assert!(spec(0, 480).tracker().unwrap_err().to_string().contains("width"));
        assert!(spec(70_000, 480).tracker().unwrap_err().to_string().contains("width"));
        for fps in [f64::NAN, f64::INFINITY, -1.0, 1e9] {
            let s = SessionSpec { fps, ..spec(2048, 480) };
            let e = s.tracker().unwrap_err();
            assert!(
                matches!(e, Error::InvalidInput { .. } | Error::Config(_)) && e.to_string().contains("fps"),
                "{fps}: {e}"
            );
        }
        assert!(spec(2048, 0).tracker().unwrap_err().to_string().contains("height"));
        let mut s = spec(2048, 480);
        s.preset = "nope".into();
        assert!(matches!(s.tracker().unwrap_err(), Error::InvalidInput { .. } | Error::Config(_)));
        let mut s = spec(2048, 480);
        s.settings.insert("not_a_key".into(), "1".into());
        assert!(matches!(s.tracker().unwrap_err(), Error::InvalidInput { .. } | Error::Config(_)));
        let mut s = spec(2048, 480);
        s.mounting = Some(cylindtrack_core::map::Mounting { yaw: f64::NAN, x: 0.0, y: 0.0 });
        assert!(s.tracker().unwrap_err().to_string().contains("mounting.yaw"));
        assert!(spec(2048, 480).tracker().is_ok());
    }
}
