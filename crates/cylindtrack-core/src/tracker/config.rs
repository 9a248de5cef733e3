//! Tracker settings: every axis of the paper's ablations is its own setting,
//! and the presets are named bundles of them (docs/method.md §7). Serde defaults are the
//! paper's full CylindTrack configuration.

use crate::geometry::Overlap;
use crate::{Error, Result};

/// The largest value of a numeric threshold or noise-scale setting.
const MAX_SETTING: f64 = 1e6;

/// The motion state's horizontal coordinate (the paper's `C` axis).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum MotionModel {
    /// TCMM: unwrapped longitude in radians, observations lifted.
    Cylindrical,
    /// ByteTrack's filter on the box centre in pixels.
    Planar,
}

/// What the tracker does with detector depth (the `Depth` / `DTM` axes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum DepthMode {
    /// Depth is ignored in association.
    Off,
    /// The track's last observed depth (DepTR-MOT).
    Raw,
    /// The DTM filter's prediction.
    Dtm,
}

/// Every tracker setting (docs/method.md §5-§7, §11). The default is the
/// `cylindtrack` preset, the paper's full configuration.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
pub struct TrackerConfig {
    /// Horizontal coordinate of the motion state (docs/method.md §3).
    pub motion: MotionModel,
    /// Overlap measure `G` of the cost (docs/method.md §1).
    pub overlap: Overlap,
    /// ByteTrack's cython_bbox IoU adds one pixel to widths and heights.
    /// Applies to `overlap = "img"` only.
    pub iou_plus_one_pixel: bool,
    /// Which track depth the cost compares with a detection's (docs/method.md §4).
    pub depth: DepthMode,
    /// Weight of the depth term, `lambda_z`.
    pub lambda_z: f64,
    /// Divisor of `|d_hat - d|`. Unset: the paper's normalisation by the
    /// largest depth difference of the cost matrix. DepTR-MOT uses 250.
    pub depth_cost_scale: Option<f64>,
    /// Weight of the periodic angle term, `lambda_theta`.
    pub lambda_theta: f64,
    /// Weight of the appearance term, `lambda_a` (used when detections carry
    /// embeddings).
    pub lambda_a: f64,
    /// EMA momentum of a track's embedding.
    pub embedding_momentum: f64,
    /// Confidence fusion `C~ = 1 - (1 - C) s` in the first stage and for
    /// unconfirmed tracks (ByteTrack's `mot20 = False`).
    pub fuse_score: bool,
    /// `tau_h`: detections with `s >= tau_h` are high.
    pub tau_high: f64,
    /// `tau_l`: detections with `tau_l < s < tau_h` are low.
    pub tau_low: f64,
    /// Score to start a track; unset means `tau_h + 0.1`.
    pub tau_new: Option<f64>,
    /// `tau_m`, the first stage's cost limit.
    pub tau_match: f64,
    /// Cost limit of the second stage (overlap only).
    pub tau_second: f64,
    /// Cost limit for unconfirmed tracks.
    pub tau_unconfirmed: f64,
    /// Tracked and Lost tracks with `1 - IoU < duplicate_threshold` are duplicates.
    pub duplicate_threshold: f64,
    /// Lost buffer in frames at 30 fps; scaled by the stream's fps.
    pub track_buffer: u32,
    /// ByteTrack drops `s == tau_h` from both score sets (a known bug, off by
    /// default as docs/method.md §6 decides). Turn on to replay the original bit for bit
    /// on detections whose scores sit exactly on the threshold.
    pub strict_high_threshold: bool,
    /// Scale of the motion filter's process covariance Q.
    pub motion_q_scale: f64,
    /// Scale of the motion filter's measurement covariance R.
    pub motion_r_scale: f64,
    /// Scale of the DTM process covariance Q_d.
    pub depth_q_scale: f64,
    /// Scale of the DTM measurement covariance R_d.
    pub depth_r_scale: f64,
    /// Subtract a frame's ego yaw change from every track before predicting.
    pub ego_compensation: bool,
    /// Gated depth (not in the paper; docs/method.md §11): in the first stage
    /// a pair whose depth differs from the track's DTM prediction by more
    /// than this many innovation standard deviations cannot match, and the
    /// pairs that pass add `lambda_z (z / depth_gate)^2` to their overlap
    /// cost, where the paper mixes in a depth term normalised by the frame's
    /// largest difference. Unset: the paper's cost.
    pub depth_gate: Option<f64>,
    /// Recovery stage (not in the paper; docs/method.md §11): after the
    /// second stage, tracks still unmatched may take a leftover high
    /// detection without overlap when its longitude, vertical centre,
    /// height and depth each lie within this many standard deviations of
    /// the track's prediction (the Kalman and DTM innovation covariances).
    /// Unset: no such stage.
    pub recovery_gate: Option<f64>,
    /// Recovery stage: only tracks matched within this many frames take
    /// part (a long-lost track's covariance is wide enough to take anyone).
    pub recovery_frames: u32,
    /// Estimate the camera's turn from the detections when a frame comes
    /// without an applied yaw change (not in the paper; docs/method.md §11):
    /// the shift of longitude that most Tracked tracks agree on is taken
    /// out before association, as ego-yaw compensation would.
    pub estimate_turn: bool,
    /// Join the two truncated boxes a detector without seam padding gives
    /// for a person on the seam into one box over the seam (not in the
    /// paper; docs/method.md §11).
    pub join_seam_splits: bool,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            motion: MotionModel::Cylindrical,
            overlap: Overlap::Hpv,
            iou_plus_one_pixel: false,
            depth: DepthMode::Dtm,
            lambda_z: 0.2,
            depth_cost_scale: None,
            lambda_theta: 0.1,
            lambda_a: 0.0,
            embedding_momentum: 0.9,
            fuse_score: true,
            tau_high: 0.5,
            tau_low: 0.1,
            tau_new: None,
            tau_match: 0.8,
            tau_second: 0.5,
            tau_unconfirmed: 0.7,
            duplicate_threshold: 0.15,
            track_buffer: 30,
            strict_high_threshold: false,
            motion_q_scale: 1.0,
            motion_r_scale: 1.0,
            depth_q_scale: 1.0,
            depth_r_scale: 1.0,
            ego_compensation: true,
            depth_gate: None,
            recovery_gate: None,
            recovery_frames: 1,
            estimate_turn: false,
            join_seam_splits: false,
        }
    }
}

/// Named configurations (docs/method.md §7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Preset {
    /// The paper's full tracking-by-detection tracker.
    Cylindtrack,
    /// Official ByteTrack (track_thresh 0.5, match 0.8, buffer 30).
    Bytetrack,
    /// DepTR-MOT's association: planar, raw depth, `0.8 IoU-dist + 0.2 |dd|/250`.
    Deptr,
    /// CylindTrack's state and overlap with gates instead of diluting
    /// terms: depth gated in the filter's own uncertainty, a small angle term (a tie-breaker) in
    /// the first stage, a DTM that smooths, and a gated recovery stage for
    /// matches without overlap (docs/method.md §11).
    Gated,
}

impl Preset {
    /// What new sessions, `track` and `stream` run when no preset is named:
    /// `gated` beat the paper's on held-out seeds in every scenario
    /// (docs/accuracy.md, "Beyond the paper"); `cylindtrack` is one word away.
    pub const DEFAULT: Preset = Preset::Gated;

    /// Every preset, in the order [`Preset::names`] lists them.
    pub const ALL: [Preset; 4] = [Preset::Cylindtrack, Preset::Bytetrack, Preset::Deptr, Preset::Gated];

    /// The preset's name, as [`TrackerConfig::named`] and `FromStr` take it.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Cylindtrack => "cylindtrack",
            Preset::Bytetrack => "bytetrack",
            Preset::Deptr => "deptr",
            Preset::Gated => "gated",
        }
    }

    /// The preset's settings.
    pub fn config(self) -> TrackerConfig {
        match self {
            Preset::Cylindtrack => TrackerConfig::default(),
            Preset::Bytetrack => TrackerConfig {
                motion: MotionModel::Planar,
                overlap: Overlap::Img,
                iou_plus_one_pixel: true,
                depth: DepthMode::Off,
                lambda_z: 0.0,
                lambda_theta: 0.0,
                ego_compensation: false,
                ..TrackerConfig::default()
            },
            Preset::Deptr => TrackerConfig {
                motion: MotionModel::Planar,
                overlap: Overlap::Img,
                depth: DepthMode::Raw,
                lambda_z: 0.2,
                depth_cost_scale: Some(250.0),
                lambda_theta: 0.0,
                ego_compensation: false,
                ..TrackerConfig::default()
            },
            Preset::Gated => TrackerConfig {
                lambda_theta: GATED_LAMBDA_THETA,
                depth_q_scale: GATED_DEPTH_Q_SCALE,
                depth_r_scale: GATED_DEPTH_R_SCALE,
                recovery_gate: Some(GATED_RECOVERY_GATE),
                recovery_frames: 1,
                estimate_turn: true,
                join_seam_splits: true,
                track_buffer: GATED_TRACK_BUFFER,
                ..TrackerConfig::default()
            },
        }
    }

    /// Every preset's name, for help texts and error messages.
    pub fn names() -> String {
        Preset::ALL.map(Preset::name).join(", ")
    }
}

// The `gated` preset's settings, chosen on the suite's seeds 1-3 only and
// checked on 101-106 and reported on 201-206 (docs/accuracy.md, "Beyond the
// paper").
// The angle term stays as a tie-breaker: at 0.02 it scales the overlap
// cost by 0.98, where the paper's 0.1 opened the gate to pairs without
// overlap; at 0 the seam at 10 fps lost IDF1.
const GATED_LAMBDA_THETA: f64 = 0.02;
// A DTM that smooths: process noise 0.5 d sqrt(0.003) = 2.7 % of the depth
// per frame against a measurement noise of 0.5 d sqrt(0.04) = 10 %.
const GATED_DEPTH_Q_SCALE: f64 = 0.003;
const GATED_DEPTH_R_SCALE: f64 = 0.04;
const GATED_RECOVERY_GATE: f64 = 2.0;
// Two seconds: the recovery stage and the turn estimate re-find tracks
// that ByteTrack's one second would have dropped.
const GATED_TRACK_BUFFER: u32 = 60;

impl std::str::FromStr for Preset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| Error::Config(format!("unknown preset {s:?}; known: {}", Preset::names())))
    }
}

/// One row of the paper's ablation tables, as far as the tracker decides it
/// (the SSTC/SGA/T-Mixer columns are detector components and are not
/// tracker settings; rows that differ only there share a configuration).
#[derive(Debug, Clone)]
pub struct AblationRow {
    /// `table:row`, e.g. `ablation_5:6`.
    pub name: String,
    /// The row's components in the paper's notation.
    pub label: String,
    /// The row's tracker settings.
    pub config: TrackerConfig,
}

/// The rows of the paper's ablation tables (docs/method.md §10): the
/// five-component one (C, T/G, A; all with DTM), depth and DTM, and A = DTM
/// against C = TCMM.
pub fn ablation_rows() -> Vec<AblationRow> {
    let full = TrackerConfig::default();
    let geometry = |cyl_motion: bool, overlap: Overlap, angle: bool| TrackerConfig {
        motion: if cyl_motion { MotionModel::Cylindrical } else { MotionModel::Planar },
        overlap,
        lambda_theta: if angle { full.lambda_theta } else { 0.0 },
        ..full.clone()
    };
    let mut rows = Vec::new();
    let five = [
        (false, Overlap::Img, false, "- / Img / -"),
        (true, Overlap::Img, false, "C / Img / -"),
        (false, Overlap::Cyl, false, "T / Cyl / -"),
        (true, Overlap::Cyl, false, "C T / Cyl / -"),
        (false, Overlap::Img, true, "- / Img / A"),
        (true, Overlap::Cyl, true, "C T / Cyl / A"),
        (true, Overlap::Sph, false, "C T / Sph / -"),
        (true, Overlap::Sph, true, "C T / Sph / A"),
        (true, Overlap::Hpv, true, "C T / HPV / A"),
    ];
    for (i, (c, g, a, label)) in five.into_iter().enumerate() {
        rows.push(AblationRow {
            name: format!("ablation_5:{}", i + 1),
            label: label.into(),
            config: geometry(c, g, a),
        });
    }
    let depth = |mode: DepthMode| TrackerConfig {
        depth: mode,
        lambda_z: if mode == DepthMode::Off { 0.0 } else { full.lambda_z },
        ..full.clone()
    };
    for (i, (mode, label)) in [(DepthMode::Off, "no depth"), (DepthMode::Raw, "Depth"), (DepthMode::Dtm, "Depth + DTM")]
        .into_iter()
        .enumerate()
    {
        rows.push(AblationRow { name: format!("ablation_depth:{}", i + 1), label: label.into(), config: depth(mode) });
    }
    let planar = geometry(false, Overlap::Img, false);
    for (i, (dtm, tcmm, label)) in
        [(false, false, "-"), (true, false, "A (DTM)"), (false, true, "C (TCMM)"), (true, true, "A + C")]
            .into_iter()
            .enumerate()
    {
        let base = if tcmm { full.clone() } else { planar.clone() };
        let config = TrackerConfig { depth: if dtm { DepthMode::Dtm } else { DepthMode::Raw }, ..base };
        rows.push(AblationRow { name: format!("ablation:{}", i + 1), label: label.into(), config });
    }
    rows
}

impl TrackerConfig {
    /// A preset by name, or an ablation row by its `table:row` name.
    pub fn named(name: &str) -> Result<Self> {
        if let Ok(p) = name.parse::<Preset>() {
            return Ok(p.config());
        }
        ablation_rows().into_iter().find(|r| r.name == name).map(|r| r.config).ok_or_else(|| {
            Error::Config(format!(
                "unknown preset {}; known: {}, or an ablation row such as ablation_5:1",
                crate::text::echo(name),
                Preset::names()
            ))
        })
    }

    /// Score a leftover high detection needs to start a track: `tau_new`, or
    /// `tau_high + 0.1` when unset (docs/method.md §6).
    pub fn tau_new(&self) -> f64 {
        self.tau_new.unwrap_or(self.tau_high + 0.1)
    }

    /// Frames a Lost track is kept, `int(fps / 30 * buffer)` as ByteTrack.
    pub fn lost_buffer(&self, fps: f64) -> u64 {
        (fps / 30.0 * self.track_buffer as f64) as u64
    }

    /// Applies `key=value` overrides. Values are JSON (numbers, booleans,
    /// `null`) or bare words for the enum settings.
    #[cfg(feature = "serde")]
    pub fn with_overrides<'a>(self, overrides: impl IntoIterator<Item = &'a str>) -> Result<Self> {
        use crate::text::{echo, in_api_terms, serde_reason};
        let defaults = serde_json::to_value(&self).expect("config serializes");
        let mut value = defaults.clone();
        let fields = value.as_object_mut().expect("config is an object");
        let mut parsed_overrides = Vec::new();
        for item in overrides {
            let (key, raw) = item
                .split_once('=')
                .ok_or_else(|| Error::Config(format!("override {} is not key=value", echo(item))))?;
            let (key, raw) = (key.trim(), raw.trim());
            if !fields.contains_key(key) {
                let mut known: Vec<&str> = fields.keys().map(String::as_str).collect();
                known.sort_unstable();
                return Err(Error::Config(format!("unknown setting {}; known: {}", echo(key), known.join(", "))));
            }
            let parsed = serde_json::from_str(raw).unwrap_or_else(|_| serde_json::Value::String(raw.to_string()));
            fields.insert(key.to_string(), parsed.clone());
            parsed_overrides.push((key, raw, parsed));
        }
        let config: TrackerConfig = match serde_json::from_value(value) {
            Ok(config) => config,
            // Which value it was: each on its own over the defaults, so that
            // the error names the setting it is about.
            Err(e) => {
                for (key, raw, parsed) in parsed_overrides {
                    let mut alone = defaults.clone();
                    alone.as_object_mut().expect("config is an object").insert(key.to_string(), parsed);
                    if let Err(e) = serde_json::from_value::<TrackerConfig>(alone) {
                        return Err(Error::Config(format!(
                            "setting {key} = {}: {}",
                            echo(raw),
                            serde_reason(&e.to_string())
                        )));
                    }
                }
                return Err(Error::Config(format!("bad setting value: {}", in_api_terms(&e.to_string()))));
            }
        };
        config.validate()?;
        Ok(config)
    }

    /// Thresholds and noise scales are bounded as well as non-negative: a
    /// noise scale of 1e300 overflows the covariances within a frame.
    pub fn validate(&self) -> Result<()> {
        let unit = [
            ("lambda_z", self.lambda_z),
            ("lambda_theta", self.lambda_theta),
            ("lambda_a", self.lambda_a),
            ("embedding_momentum", self.embedding_momentum),
            ("tau_high", self.tau_high),
            ("tau_low", self.tau_low),
        ];
        for (name, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::Config(format!("{name} must be in [0, 1], got {v}")));
            }
        }
        let non_negative = [
            ("tau_match", self.tau_match),
            ("tau_second", self.tau_second),
            ("tau_unconfirmed", self.tau_unconfirmed),
            ("duplicate_threshold", self.duplicate_threshold),
            ("motion_q_scale", self.motion_q_scale),
            ("motion_r_scale", self.motion_r_scale),
            ("depth_q_scale", self.depth_q_scale),
            ("depth_r_scale", self.depth_r_scale),
            ("tau_new", self.tau_new()),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && (0.0..=MAX_SETTING).contains(&v)) {
                return Err(Error::Config(format!("{name} must be a number in [0, {MAX_SETTING}], got {v}")));
            }
        }
        if let Some(s) = self.depth_cost_scale
            && !(s.is_finite() && s > 0.0 && s <= MAX_SETTING)
        {
            return Err(Error::Config(format!("depth_cost_scale must be in (0, {MAX_SETTING}], got {s}")));
        }
        for (name, gate) in [("depth_gate", self.depth_gate), ("recovery_gate", self.recovery_gate)] {
            if let Some(g) = gate
                && !(g.is_finite() && g > 0.0 && g <= MAX_SETTING)
            {
                return Err(Error::Config(format!("{name} must be in (0, {MAX_SETTING}] or null, got {g}")));
            }
        }
        if self.tau_low > self.tau_high {
            return Err(Error::Config(format!("tau_low {} is above tau_high {}", self.tau_low, self.tau_high)));
        }
        Ok(())
    }
}

/// The values a setting takes: what [`TrackerConfig::validate`] and the
/// settings' types accept, for a caller that lists settings or checks them
/// before building a config (the Python bindings' `settings()`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SettingValues {
    /// A number in `[low, high]`, `low` itself excluded when `low_open`;
    /// `nullable`: may also be unset (`null`, Python's `None`).
    Number {
        /// Smallest value (or bound, when `low_open`).
        low: f64,
        /// Largest value.
        high: f64,
        /// `low` is not a value.
        low_open: bool,
        /// `null` is a value.
        nullable: bool,
    },
    /// A whole number in `[low, high]`.
    Integer {
        /// Smallest value.
        low: u64,
        /// Largest value.
        high: u64,
    },
    /// `true` or `false`.
    Flag,
    /// One of these words.
    Choice(&'static [&'static str]),
}

/// One setting of [`TrackerConfig`]: its key and its values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setting {
    /// The key, as `key=value` overrides and the serde form spell it.
    pub name: &'static str,
    /// What it takes.
    pub values: SettingValues,
}

/// Every setting of [`TrackerConfig`], in the order of its fields. Beside
/// the cross rule `tau_low <= tau_high`, these are all the rules there are.
pub fn settings() -> Vec<Setting> {
    use SettingValues::*;
    let unit = Number { low: 0.0, high: 1.0, low_open: false, nullable: false };
    let bounded = Number { low: 0.0, high: MAX_SETTING, low_open: false, nullable: false };
    let positive_or_unset = Number { low: 0.0, high: MAX_SETTING, low_open: true, nullable: true };
    let whole = Integer { low: 0, high: u32::MAX as u64 };
    let table = [
        ("motion", Choice(&["cylindrical", "planar"])),
        ("overlap", Choice(&["img", "hpv", "cyl", "sph"])),
        ("iou_plus_one_pixel", Flag),
        ("depth", Choice(&["off", "raw", "dtm"])),
        ("lambda_z", unit),
        ("depth_cost_scale", positive_or_unset),
        ("lambda_theta", unit),
        ("lambda_a", unit),
        ("embedding_momentum", unit),
        ("fuse_score", Flag),
        ("tau_high", unit),
        ("tau_low", unit),
        ("tau_new", Number { low: 0.0, high: MAX_SETTING, low_open: false, nullable: true }),
        ("tau_match", bounded),
        ("tau_second", bounded),
        ("tau_unconfirmed", bounded),
        ("duplicate_threshold", bounded),
        ("track_buffer", whole),
        ("strict_high_threshold", Flag),
        ("motion_q_scale", bounded),
        ("motion_r_scale", bounded),
        ("depth_q_scale", bounded),
        ("depth_r_scale", bounded),
        ("ego_compensation", Flag),
        ("depth_gate", positive_or_unset),
        ("recovery_gate", positive_or_unset),
        ("recovery_frames", whole),
        ("estimate_turn", Flag),
        ("join_seam_splits", Flag),
    ];
    table.into_iter().map(|(name, values)| Setting { name, values }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The catalogue against the rules themselves: every key is a field,
    /// every field is listed, and each bound is exactly where
    /// `with_overrides` and `validate` start refusing.
    #[cfg(feature = "serde")]
    #[test]
    fn the_settings_catalogue_is_what_the_config_accepts() {
        let fields = serde_json::to_value(TrackerConfig::default()).unwrap();
        let keys: Vec<&String> = fields.as_object().unwrap().keys().collect();
        let listed: Vec<&str> = settings().iter().map(|s| s.name).collect();
        assert_eq!(keys.len(), listed.len(), "{keys:?} vs {listed:?}");
        for key in &keys {
            assert!(listed.contains(&key.as_str()), "{key} is not in the catalogue");
        }
        // The cross rule held apart: tau_low is probed under tau_high = 1,
        // tau_high over tau_low = 0.
        let accepts = |name: &str, raw: String| {
            let base = match name {
                "tau_low" => vec!["tau_high=1".to_string()],
                "tau_high" => vec!["tau_low=0".to_string()],
                _ => Vec::new(),
            };
            let all: Vec<String> = base.into_iter().chain([format!("{name}={raw}")]).collect();
            TrackerConfig::default().with_overrides(all.iter().map(String::as_str)).is_ok()
        };
        for setting in settings() {
            let name = setting.name;
            match setting.values {
                SettingValues::Number { low, high, low_open, nullable } => {
                    let step = high.max(1.0) * 1e-9;
                    assert_eq!(accepts(name, format!("{low:?}")), !low_open, "{name} at {low}");
                    assert!(accepts(name, format!("{:?}", low + step)), "{name} just above {low}");
                    assert!(accepts(name, format!("{high:?}")), "{name} at {high}");
                    assert!(!accepts(name, format!("{:?}", high + step.max(high * 1e-9))), "{name} above {high}");
                    assert!(!accepts(name, format!("{:?}", low - step)), "{name} below {low}");
                    assert_eq!(accepts(name, "null".into()), nullable, "{name} = null");
                }
                SettingValues::Integer { low, high } => {
                    assert!(accepts(name, low.to_string()) && accepts(name, high.to_string()), "{name}");
                    assert!(!accepts(name, (high + 1).to_string()) && !accepts(name, "-1".into()), "{name}");
                    assert!(!accepts(name, "1.5".into()), "{name} takes a fraction");
                }
                SettingValues::Flag => {
                    assert!(accepts(name, "true".into()) && accepts(name, "false".into()), "{name}");
                    assert!(!accepts(name, "1".into()), "{name} takes a number");
                }
                SettingValues::Choice(words) => {
                    for word in words {
                        assert!(accepts(name, word.to_string()), "{name} = {word}");
                    }
                    assert!(!accepts(name, "no_such_word".into()), "{name} takes any word");
                }
            }
        }
    }

    #[test]
    fn defaults_are_the_papers() {
        let c = TrackerConfig::default();
        assert_eq!((c.lambda_z, c.lambda_theta, c.tau_match, c.tau_high, c.tau_low), (0.2, 0.1, 0.8, 0.5, 0.1));
        assert_eq!(c.tau_new(), 0.6);
        assert_eq!(c.lost_buffer(30.0), 30);
        assert_eq!(c.lost_buffer(15.0), 15);
        #[cfg(feature = "serde")]
        assert_eq!(serde_json::from_str::<TrackerConfig>("{}").unwrap(), c);
    }

    #[cfg(feature = "serde")]
    #[test]
    fn overrides_parse_numbers_words_and_reject_unknowns() {
        let c = TrackerConfig::default().with_overrides(["lambda_z=0.5", "overlap=sph", "depth=raw"]).unwrap();
        assert_eq!((c.lambda_z, c.overlap, c.depth), (0.5, Overlap::Sph, DepthMode::Raw));
        let err = TrackerConfig::default().with_overrides(["lamda_z=0.5"]).unwrap_err().to_string();
        assert!(err.contains("unknown setting \"lamda_z\"") && err.contains("lambda_z"), "{err}");
        let err = TrackerConfig::default().with_overrides(["overlap=round"]).unwrap_err().to_string();
        assert!(err.contains("round"), "{err}");
        assert!(TrackerConfig::default().with_overrides(["lambda_z=2"]).is_err());
    }

    #[test]
    fn every_ablation_row_is_selectable_by_name() {
        let rows = ablation_rows();
        assert_eq!(rows.len(), 9 + 3 + 4);
        for r in &rows {
            assert_eq!(TrackerConfig::named(&r.name).unwrap(), r.config);
        }
        assert_eq!(TrackerConfig::named("ablation_5:9").unwrap(), TrackerConfig::default());
        let err = TrackerConfig::named("nope").unwrap_err().to_string();
        for p in Preset::ALL {
            assert!(err.contains(p.name()), "{err} lists {}", p.name());
        }
    }

    #[test]
    fn the_papers_preset_has_none_of_the_gated_additions() {
        let paper = Preset::Cylindtrack.config();
        assert_eq!((paper.depth_gate, paper.recovery_gate), (None, None));
        assert!(!paper.estimate_turn && !paper.join_seam_splits);
        assert_eq!(paper.track_buffer, 30);
        let gated = Preset::Gated.config();
        assert_eq!(gated.motion, paper.motion);
        assert_eq!(gated.overlap, paper.overlap);
        assert!(gated.recovery_gate.is_some() && gated.estimate_turn && gated.join_seam_splits);
        assert_eq!(Preset::DEFAULT, Preset::Gated);
        #[cfg(feature = "serde")]
        {
            assert!(TrackerConfig::default().with_overrides(["recovery_gate=0"]).is_err());
            assert!(TrackerConfig::default().with_overrides(["depth_gate=-1"]).is_err());
            let c = TrackerConfig::default().with_overrides(["recovery_gate=2.5", "depth_gate=null"]).unwrap();
            assert_eq!((c.recovery_gate, c.depth_gate), (Some(2.5), None));
        }
    }
}
