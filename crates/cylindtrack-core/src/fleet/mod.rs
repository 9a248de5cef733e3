//! One identity per person across a fleet: every robot's tracks, placed in
//! the map frame ([`crate::map`]), fused into fleet tracks
//! (docs/method.md §13).
//!
//! Each robot's session tracker already keeps a person's identity in its
//! own camera; what it cannot know is that robot B's track 4 is robot A's
//! track 9. The fuser therefore treats a session track as a *feed*: an
//! estimate of one person's map position and velocity, with a covariance
//! worked out from the range and bearing it was measured at and from the
//! localiser's uncertainty. A fleet track is the fusion of the feeds bound
//! to it (track-to-track fusion, weighting each by its information), and:
//!
//! - a feed stays bound while it agrees with the fleet track's other feeds;
//!   one that disagrees `split_after` times in a row is cut off (a split);
//! - an unbound feed (a new session track) joins the fleet track it is
//!   statistically closest to, within a chi-square gate, unless that fleet
//!   track is fed by another of the same robot's tracks right now (one
//!   robot seeing two people is two people): this is both the hand-over
//!   and the merge of two robots' views of one person;
//! - two fleet tracks fed by different robots that stay within the gate of
//!   each other `merge_after` times in a row become one (the older id);
//! - a fleet track without live feeds coasts, its uncertainty growing, and
//!   is kept for `lost_seconds`, so that a person seen again anywhere within
//!   that time gets the same id.
//!
//! Frames are taken in the order they arrive; one whose time is more than
//! `max_lateness` behind the newest accepted frame is refused (late), so
//! the fuser adds no buffering delay to any answer.

use crate::map::finite_within;
use crate::{Error, Result};
use std::collections::{BTreeMap, BTreeSet};

/// A 2x2 covariance on the map plane, metres squared.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Cov2 {
    /// Variance along map `x`.
    pub xx: f64,
    /// Covariance of `x` and `y`.
    pub xy: f64,
    /// Variance along map `y`.
    pub yy: f64,
}

impl Cov2 {
    /// `v` times the identity.
    pub fn isotropic(v: f64) -> Self {
        Cov2 { xx: v, xy: 0.0, yy: v }
    }

    /// Standard deviations `along` and `across` the direction `phi`.
    pub fn oriented(phi: f64, along: f64, across: f64) -> Self {
        let (s, c) = phi.sin_cos();
        let (a, b) = (along * along, across * across);
        Cov2 { xx: a * c * c + b * s * s, xy: (a - b) * s * c, yy: a * s * s + b * c * c }
    }

    fn plus(self, o: Cov2) -> Cov2 {
        Cov2 { xx: self.xx + o.xx, xy: self.xy + o.xy, yy: self.yy + o.yy }
    }

    fn determinant(self) -> f64 {
        self.xx * self.yy - self.xy * self.xy
    }

    fn inverse(self) -> Cov2 {
        // Every covariance the fuser builds has the localiser's isotropic
        // floor in it, so the determinant is bounded away from zero.
        let d = self.determinant().max(1e-18);
        Cov2 { xx: self.yy / d, xy: -self.xy / d, yy: self.xx / d }
    }

    fn apply(self, x: f64, y: f64) -> (f64, f64) {
        (self.xx * x + self.xy * y, self.xy * x + self.yy * y)
    }

    /// The squared Mahalanobis distance of `(dx, dy)` under this covariance.
    pub fn mahalanobis(self, dx: f64, dy: f64) -> f64 {
        let (a, b) = self.inverse().apply(dx, dy);
        dx * a + dy * b
    }
}

/// The fuser's constants (docs/method.md §13 says where each comes from).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
pub struct FleetConfig {
    /// How far behind the newest accepted frame a frame may be, seconds.
    pub max_lateness: f64,
    /// How far a frame's own time may be from its arrival, seconds.
    pub max_clock_skew: f64,
    /// A feed updated within this long is live, seconds.
    pub feed_live_seconds: f64,
    /// How long a fleet track without live feeds is kept, seconds.
    pub lost_seconds: f64,
    /// How long a lost fleet track's position follows its last velocity, seconds.
    pub coast_seconds: f64,
    /// Chi-square gate (2 degrees of freedom) for joining and merging.
    pub gate: f64,
    /// Chi-square gate a bound feed must stay within.
    pub keep_gate: f64,
    /// Consecutive disagreements before a feed is cut off.
    pub split_after: u32,
    /// Consecutive agreements before two fleet tracks merge.
    pub merge_after: u32,
    /// Range error `base + relative * range`, metres.
    pub range_sigma_base: f64,
    /// Range error per metre of range.
    pub range_sigma_relative: f64,
    /// Bearing error of a track, radians.
    pub bearing_sigma: f64,
    /// The localiser's position error, metres.
    pub pose_sigma_m: f64,
    /// The localiser's yaw error, radians.
    pub pose_sigma_yaw: f64,
    /// Error growth of a feed predicted away from its time, metres per second.
    pub velocity_sigma: f64,
    /// Growth of a lost fleet track's position error, metres per second of
    /// being lost: a walker's unknown turns, not a random walk.
    pub walk_sigma: f64,
    /// A lost fleet track is never joined beyond this, metres (an active
    /// one within [`ACTIVE_REACH`]).
    pub reacquire_radius: f64,
    /// Fastest a robot moves, metres per second: faster is a pose jump.
    pub max_robot_speed: f64,
    /// Displacement beyond the fastest motion that counts as a jump, metres.
    pub jump_tolerance: f64,
    /// How long a robot's tracks feed nothing after its pose jumped, seconds.
    pub jump_hold_seconds: f64,
    /// Fastest a person moves, metres per second (velocities are clamped to it).
    pub max_person_speed: f64,
    /// Where feeds carry appearance (the detector's embeddings): the cost,
    /// in units of the chi-square distance, of a join between appearances
    /// that are orthogonal rather than the same.
    pub appearance_weight: f64,
    /// A lost fleet track is not joined by a feed whose appearance is less
    /// similar than this (cosine).
    pub appearance_min_similarity: f64,
    /// How far a lost fleet track is looked for when both sides carry
    /// appearance, metres (instead of `reacquire_radius`).
    pub appearance_reach: f64,
    /// How much of a fleet track's appearance each agreeing feed's replaces.
    pub appearance_rate: f64,
    /// A fleet track younger than this, seconds, is
    /// taken back into a lost one whose appearance is at least
    /// `appearance_reid_similarity` alike (and within `gate` and
    /// `appearance_reach`) after `merge_after` checks: a person seen again
    /// keeps the id they had even when the first frames' appearance was too
    /// rough to join on.
    pub appearance_reid_seconds: f64,
    /// How alike (cosine) a young fleet track and a lost one must look to
    /// be taken for one person (`appearance_reid_seconds`).
    pub appearance_reid_similarity: f64,
    /// A bound session track whose settled look is less alike (cosine) than
    /// this to its fleet track's disagrees, and after `split_after` such
    /// frames is cut off: its tracker swapped it to someone else.
    pub appearance_swap_similarity: f64,
}

impl Default for FleetConfig {
    fn default() -> Self {
        FleetConfig {
            max_lateness: 0.2,
            max_clock_skew: 2.0,
            feed_live_seconds: 0.5,
            lost_seconds: 15.0,
            coast_seconds: 2.0,
            gate: 9.21,
            keep_gate: 13.82,
            split_after: 5,
            merge_after: 5,
            range_sigma_base: 0.1,
            range_sigma_relative: 0.08,
            bearing_sigma: 0.01,
            pose_sigma_m: 0.1,
            pose_sigma_yaw: 0.0175,
            velocity_sigma: 0.5,
            walk_sigma: 0.6,
            reacquire_radius: 8.0,
            max_robot_speed: 2.0,
            jump_tolerance: 0.3,
            jump_hold_seconds: 1.0,
            max_person_speed: 3.0,
            appearance_weight: 4.0,
            appearance_min_similarity: 0.5,
            appearance_reach: 16.0,
            appearance_rate: 0.1,
            appearance_reid_seconds: 6.0,
            appearance_reid_similarity: 0.7,
            appearance_swap_similarity: 0.3,
        }
    }
}

impl FleetConfig {
    /// Checks every constant; the message names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("max_lateness", self.max_lateness),
            ("max_clock_skew", self.max_clock_skew),
            ("feed_live_seconds", self.feed_live_seconds),
            ("lost_seconds", self.lost_seconds),
            ("gate", self.gate),
            ("keep_gate", self.keep_gate),
            ("range_sigma_base", self.range_sigma_base),
            ("pose_sigma_m", self.pose_sigma_m),
            ("velocity_sigma", self.velocity_sigma),
            ("walk_sigma", self.walk_sigma),
            ("reacquire_radius", self.reacquire_radius),
            ("max_robot_speed", self.max_robot_speed),
            ("max_person_speed", self.max_person_speed),
            ("appearance_reach", self.appearance_reach),
        ];
        let non_negative = [
            ("coast_seconds", self.coast_seconds),
            ("range_sigma_relative", self.range_sigma_relative),
            ("bearing_sigma", self.bearing_sigma),
            ("pose_sigma_yaw", self.pose_sigma_yaw),
            ("jump_tolerance", self.jump_tolerance),
            ("jump_hold_seconds", self.jump_hold_seconds),
            ("appearance_weight", self.appearance_weight),
            ("appearance_reid_seconds", self.appearance_reid_seconds),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0 && v < 1e6) {
                return Err(Error::invalid(format!("fleet.{field}"), format!("must be in (0, 1e6), got {v}")));
            }
        }
        for (field, v) in non_negative {
            if !(v.is_finite() && (0.0..1e6).contains(&v)) {
                return Err(Error::invalid(format!("fleet.{field}"), format!("must be in [0, 1e6), got {v}")));
            }
        }
        for (field, v, range) in [
            ("appearance_min_similarity", self.appearance_min_similarity, -1.0..=1.0),
            ("appearance_rate", self.appearance_rate, 0.0..=1.0),
            ("appearance_reid_similarity", self.appearance_reid_similarity, -1.0..=1.0),
            ("appearance_swap_similarity", self.appearance_swap_similarity, -1.0..=1.0),
        ] {
            if !(v.is_finite() && range.contains(&v)) {
                return Err(Error::invalid(
                    format!("fleet.{field}"),
                    format!("must be in [{}, {}], got {v}", range.start(), range.end()),
                ));
            }
        }
        if self.keep_gate < self.gate {
            return Err(Error::invalid("fleet.keep_gate", format!("must be at least fleet.gate ({})", self.gate)));
        }
        for (field, v) in [("split_after", self.split_after), ("merge_after", self.merge_after)] {
            if !(1..=10_000).contains(&v) {
                return Err(Error::invalid(format!("fleet.{field}"), format!("must be in [1, 10000], got {v}")));
            }
        }
        Ok(())
    }

    /// The covariance of a track at `(x, y)` seen from a camera at
    /// `camera`, matched in `hits` frames so far.
    pub fn feed_covariance(&self, camera: (f64, f64), x: f64, y: f64, hits: u64) -> Cov2 {
        let (dx, dy) = (x - camera.0, y - camera.1);
        let range = dx.hypot(dy);
        let young = 1.0 + 2.0 / (hits.max(1) as f64).powi(2);
        let along = (self.range_sigma_base + self.range_sigma_relative * range) * young;
        let across = range * self.bearing_sigma.hypot(self.pose_sigma_yaw);
        Cov2::oriented(dy.atan2(dx), along, across).plus(Cov2::isotropic(self.pose_sigma_m * self.pose_sigma_m))
    }
}

/// One track of a session's step, as the fuser takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetInput {
    /// The session's track id.
    pub track: u64,
    /// Matched to a detection in this frame (the tracker's `Tracked`): only
    /// these feed the fleet; the others keep their binding.
    pub observed: bool,
    /// Map position and velocity (`None` without depth or pose).
    pub map: Option<crate::map::MapMotion>,
    /// Frames the session track was matched in: a young track's depth is
    /// barely filtered yet, so its feed is trusted less along the ray.
    pub hits: u64,
    /// The session track's appearance (a unit vector), when its detections
    /// carry embeddings.
    pub appearance: Option<std::sync::Arc<[f32]>>,
}

impl FleetInput {
    /// A session tracker's output track, as the fuser takes it (with no look).
    pub fn of(t: &crate::tracker::TrackOutput) -> Self {
        FleetInput {
            track: t.id,
            observed: t.state == crate::tracker::TrackState::Tracked,
            map: t.map,
            hits: t.hits,
            appearance: None,
        }
    }

    /// Every track of `step`, with the look (the running mean of its
    /// detections' embeddings) that `tracker`, which made the step, keeps
    /// for each observed one. Looks are read here, for the fleet only, so
    /// that the tracker's step copies none.
    pub fn all_of(step: &crate::tracker::StepOutput, tracker: &crate::tracker::Tracker) -> Vec<Self> {
        let looks: BTreeMap<u64, &[f32]> =
            tracker.tracks().filter_map(|t| Some((t.id, t.embedding.as_deref()?))).collect();
        step.tracks
            .iter()
            .map(|t| {
                let input = Self::of(t);
                let appearance = looks.get(&t.id).filter(|_| input.observed).map(|look| std::sync::Arc::from(*look));
                FleetInput { appearance, ..input }
            })
            .collect()
    }
}

/// Cosine similarity of two appearances; `None` unless both are there,
/// of one length and not zero.
fn similarity(a: Option<&[f32]>, b: Option<&[f32]>) -> Option<f64> {
    let (a, b) = (a?, b?);
    if a.len() != b.len() || a.is_empty() {
        return None;
    }
    let (mut dot, mut na, mut nb) = (0.0f64, 0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (*x as f64, *y as f64);
        dot += x * y;
        na += x * x;
        nb += y * y;
    }
    (na > 0.0 && nb > 0.0).then(|| dot / (na * nb).sqrt())
}

/// `old` moved towards `new` by `rate`, kept a unit vector; `new` alone when
/// there is no `old` of its length.
fn blend(old: Option<Vec<f32>>, new: &[f32], rate: f64) -> Option<Vec<f32>> {
    let mixed: Vec<f32> = match old {
        Some(old) if old.len() == new.len() => {
            old.iter().zip(new).map(|(o, n)| ((1.0 - rate) * *o as f64 + rate * *n as f64) as f32).collect()
        }
        _ => new.to_vec(),
    };
    let norm = mixed.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
    (norm.is_finite() && norm > 0.0).then(|| mixed.iter().map(|v| (*v as f64 / norm) as f32).collect())
}

/// One session frame for the fuser.
#[derive(Debug, Clone, Copy)]
pub struct FleetFrame<'a> {
    /// The session (robot camera) it comes from.
    pub session: &'a str,
    /// The frame's time, seconds (the robot's clock, or the arrival time
    /// when the frame carries none).
    pub time: f64,
    /// When it arrived, seconds, on the fuser's clock.
    pub arrival: f64,
    /// The camera's map position at this frame (`None` without a pose).
    pub camera: Option<(f64, f64)>,
    /// Every track the session's step answered with.
    pub tracks: &'a [FleetInput],
}

/// Why the fuser did not take something (the `reason` label of
/// `cylindtrack_fleet_rejected_total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Rejection {
    /// A frame more than `max_lateness` behind the newest.
    Late,
    /// A frame whose time is more than `max_clock_skew` from its arrival.
    Clock,
    /// A frame within the hold after the robot's pose jumped.
    PoseJump,
    /// A bound track that disagreed with the fleet track's other feeds.
    Gate,
}

impl Rejection {
    /// Every reason, in label order.
    pub const ALL: [Rejection; 4] = [Rejection::Late, Rejection::Clock, Rejection::PoseJump, Rejection::Gate];

    /// The metric label.
    pub fn as_str(self) -> &'static str {
        match self {
            Rejection::Late => "late",
            Rejection::Clock => "clock",
            Rejection::PoseJump => "pose_jump",
            Rejection::Gate => "gate",
        }
    }
}

/// What the fuser answers for one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FleetAnswer {
    /// The fleet id of each input track, in order; 0 for none.
    pub fleet_ids: Vec<u64>,
    /// Set when the whole frame was refused (its tracks keep the ids they had).
    pub refused: Option<Rejection>,
    /// Bound tracks the gate refused in this frame.
    pub gated: u32,
    /// Fleet tracks this frame changed (created, updated, merged into).
    pub changed: Vec<u64>,
    /// Fleet tracks gone in this frame (merged into another, or kept past
    /// `lost_seconds`).
    pub removed: Vec<u64>,
}

/// A session track bound to a fleet track, with its latest estimate.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Feed {
    /// The session it comes from.
    pub session: String,
    /// The session's track id.
    pub track: u64,
    /// When it was bound, seconds.
    pub joined: f64,
    /// Its latest estimate (the session track's map position at its frame).
    pub estimate: Estimate,
    /// Consecutive disagreements with the other feeds.
    pub failures: u32,
    /// The session track's latest appearance, when it carries one.
    #[cfg_attr(feature = "serde", serde(default, skip_serializing_if = "Option::is_none"))]
    pub appearance: Option<Vec<f32>>,
}

/// A position estimate at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Estimate {
    /// Seconds.
    pub time: f64,
    /// Map position, metres.
    pub x: f64,
    /// Map `y`, metres.
    pub y: f64,
    /// Velocity, metres per second.
    pub vx: f64,
    /// Map `y` velocity, metres per second.
    pub vy: f64,
    /// Covariance of the position.
    pub cov: Cov2,
}

impl Feed {
    fn live_at(&self, time: f64, config: &FleetConfig) -> bool {
        time - self.estimate.time <= config.feed_live_seconds
    }

    fn at(&self, time: f64, config: &FleetConfig) -> Estimate {
        let e = &self.estimate;
        let dt = time - e.time;
        let grow = config.velocity_sigma * dt.abs();
        Estimate { time, x: e.x + e.vx * dt, y: e.y + e.vy * dt, cov: e.cov.plus(Cov2::isotropic(grow * grow)), ..*e }
    }
}

/// What updating a bound feed did.
struct Bound {
    agrees: bool,
    with_other_robot: bool,
    cut: Cut,
}

/// Which feeds a disagreement cut off its fleet track.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Cut {
    None,
    /// The feed updated.
    This,
    /// That many of the others (those that joined after it).
    Others(usize),
}

/// Information-weighted mean of independent estimates (an iterator: the
/// search fuses on every candidate, and a list each time would cost more
/// than the sums).
fn fuse(mut estimates: impl Iterator<Item = Estimate>) -> Option<Estimate> {
    let first = estimates.next()?;
    let Some(second) = estimates.next() else { return Some(first) };
    let mut info = Cov2::default();
    let (mut px, mut py, mut wsum) = (0.0, 0.0, 0.0);
    let (mut vx, mut vy) = (0.0, 0.0);
    for e in [first, second].into_iter().chain(estimates) {
        let inv = e.cov.inverse();
        info = info.plus(inv);
        let (a, b) = inv.apply(e.x, e.y);
        px += a;
        py += b;
        // Velocities weighted by each estimate's overall information.
        let w = 1.0 / (e.cov.xx + e.cov.yy);
        vx += w * e.vx;
        vy += w * e.vy;
        wsum += w;
    }
    let cov = info.inverse();
    let (x, y) = cov.apply(px, py);
    Some(Estimate { time: first.time, x, y, vx: vx / wsum, vy: vy / wsum, cov })
}

/// One person as the fleet knows them.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FleetTrack {
    /// The fleet id: stable, never reused within a tenant.
    pub id: u64,
    /// When it was created, seconds.
    pub created: f64,
    /// The latest time a feed updated it, seconds.
    pub last_seen: f64,
    /// The fused estimate at `last_seen`.
    pub estimate: Estimate,
    /// The session tracks bound to it.
    pub feeds: Vec<Feed>,
    /// A fleet track this one has agreed with, and how many times in a row.
    #[cfg_attr(feature = "serde", serde(default))]
    pub merge_streak: Option<(u64, u32)>,
    /// The person's appearance as the agreeing feeds showed it (a unit
    /// running mean), kept while they are lost.
    #[cfg_attr(feature = "serde", serde(default, skip_serializing_if = "Option::is_none"))]
    pub appearance: Option<Vec<f32>>,
    /// Looks averaged into `appearance` so far: the first ones are a plain
    /// mean (a new fleet track's first look is rough), later ones a running
    /// mean at `appearance_rate`.
    #[cfg_attr(feature = "serde", serde(default))]
    pub looks: u32,
}

impl FleetTrack {
    fn take_look(&mut self, look: &[f32], config: &FleetConfig) {
        let rate = config.appearance_rate.max(1.0 / (self.looks as f64 + 1.0));
        self.appearance = blend(self.appearance.take(), look, rate);
        self.looks = self.looks.saturating_add(1);
    }

    /// The position estimate at `time` from the live feeds, or coasting
    /// from the last fused one when none is live.
    pub fn at(&self, time: f64, config: &FleetConfig) -> Estimate {
        let live = || self.feeds.iter().filter(|f| f.live_at(time, config));
        // A feed that disagrees with the others is left out of the fusion
        // until it agrees again or is cut off, unless all of them do.
        let any_trusted = live().any(|f| f.failures == 0);
        if let Some(e) = fuse(live().filter(|f| !any_trusted || f.failures == 0).map(|f| f.at(time, config))) {
            return e;
        }
        let e = &self.estimate;
        let dt = (time - e.time).max(0.0);
        let coast = dt.min(config.coast_seconds);
        Estimate {
            time,
            x: e.x + e.vx * coast,
            y: e.y + e.vy * coast,
            vx: if dt > config.coast_seconds { 0.0 } else { e.vx },
            vy: if dt > config.coast_seconds { 0.0 } else { e.vy },
            cov: e.cov.plus(Cov2::isotropic((config.walk_sigma * dt).powi(2))),
        }
    }

    /// A cheap first test before the exact one: false only when the track
    /// cannot lie within `reach` of the box `(x0, y0, x1, y1)` at `time`.
    /// A lost track's coasted position is exact; an active one's fusion is
    /// taken to lie within [`FUSION_SLACK`] of one of its live feeds (they
    /// agree within the keep gate, metres apart at most). It keeps the
    /// search from fusing every fleet track of a tenant on every frame.
    fn may_reach(&self, time: f64, area: (f64, f64, f64, f64), reach: f64, config: &FleetConfig) -> bool {
        let (x0, y0, x1, y1) = area;
        let near = |x: f64, y: f64, r: f64| {
            let dx = (x0 - x).max(x - x1).max(0.0);
            let dy = (y0 - y).max(y - y1).max(0.0);
            dx * dx + dy * dy <= r * r
        };
        let mut active = false;
        for f in self.feeds.iter().filter(|f| f.live_at(time, config)) {
            active = true;
            let e = &f.estimate;
            let dt = time - e.time;
            if near(e.x + e.vx * dt, e.y + e.vy * dt, reach + FUSION_SLACK) {
                return true;
            }
        }
        if active {
            return false;
        }
        let e = self.at(time, config);
        near(e.x, e.y, reach)
    }

    /// Whether a feed is live at `time`.
    pub fn is_active(&self, time: f64, config: &FleetConfig) -> bool {
        self.feeds.iter().any(|f| f.live_at(time, config))
    }

    fn live_sessions(&self, time: f64, config: &FleetConfig) -> BTreeSet<&str> {
        self.feeds.iter().filter(|f| f.live_at(time, config)).map(|f| f.session.as_str()).collect()
    }

    fn refresh(&mut self, time: f64, config: &FleetConfig) {
        if self.is_active(time, config) {
            self.estimate = self.at(time, config);
        }
    }
}

/// Per session: its clock, its camera and what was refused from it.
#[derive(Debug, Clone, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SessionFeedState {
    /// The camera's map position and time at the session's newest frame.
    pub camera: Option<(f64, f64, f64)>,
    /// Until when its frames feed nothing after a pose jump, seconds.
    pub hold_until: Option<f64>,
    /// Refusals by reason, in [`Rejection::ALL`] order.
    pub rejected: [u64; 4],
    /// After a pose jump, until when (at the latest) its tracks may not join
    /// or merge with other robots' fleet tracks, seconds; cleared sooner
    /// once one of its tracks agrees with another robot's `split_after`
    /// times in a row.
    #[cfg_attr(feature = "serde", serde(default))]
    pub unverified_until: Option<f64>,
    /// Consecutive agreements with another robot since the jump.
    #[cfg_attr(feature = "serde", serde(default))]
    pub agreements: u32,
}

impl SessionFeedState {
    fn unverified_at(&self, time: f64) -> bool {
        self.unverified_until.is_some_and(|until| time < until)
    }
}

/// The fleet tracks of one tenant and the bindings that feed them.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FleetFuser {
    config: FleetConfig,
    next_id: u64,
    /// By fleet id.
    tracks: BTreeMap<u64, FleetTrack>,
    sessions: BTreeMap<String, SessionFeedState>,
    /// The newest accepted frame time, seconds.
    watermark: Option<f64>,
    merges: u64,
    splits: u64,
    /// Searches every fleet track, without the cheap first test (for the
    /// test that the first test never changes an answer).
    #[cfg_attr(feature = "serde", serde(skip))]
    exhaustive: bool,
}

/// An active fleet track is never joined or merged beyond this, metres:
/// its gate is tight, and the bound keeps the search short.
pub const ACTIVE_REACH: f64 = 4.0;

/// How far an active fleet track's fused position is taken to lie, at most,
/// from the nearest of its live feeds, metres: the bound of the cheap first
/// test of the search (`FleetTrack::may_reach`). Feeds that disagree by more
/// are cut off long before.
const FUSION_SLACK: f64 = ACTIVE_REACH;

/// Detections a session track's look must have averaged over before it can
/// disagree with its fleet track's: its first ones are rough (at the
/// tracker's momentum of 0.9 the first detection still weighs a third
/// after ten).
const LOOK_SETTLED_HITS: u64 = 10;

/// Largest magnitude of a time taken, seconds (Unix time is about 1.8e9).
pub const MAX_TIME: f64 = 1e11;
/// Most fleet tracks one tenant keeps: beyond it the oldest lost ones go first.
pub const MAX_FLEET_TRACKS: usize = 100_000;

/// Checks a frame's time (seconds, Unix time on the robot's clock) within
/// [`MAX_TIME`]; `field` names it in the message.
pub fn validate_time(field: &str, time: f64) -> Result<()> {
    finite_within(field, time, MAX_TIME)
}

impl FleetFuser {
    /// An empty fleet with `config` (checked).
    pub fn new(config: FleetConfig) -> Result<Self> {
        config.validate()?;
        Ok(FleetFuser {
            config,
            next_id: 1,
            tracks: BTreeMap::new(),
            sessions: BTreeMap::new(),
            watermark: None,
            merges: 0,
            splits: 0,
            exhaustive: false,
        })
    }

    /// Searches every fleet track on every frame, without the cheap first
    /// test: slower, and the same answers (what a test checks).
    #[doc(hidden)]
    pub fn search_exhaustively(&mut self) {
        self.exhaustive = true;
    }

    /// The constants it runs with.
    pub fn config(&self) -> &FleetConfig {
        &self.config
    }

    /// Runs on with other constants (a stored fleet under a changed
    /// configuration).
    pub fn set_config(&mut self, config: FleetConfig) -> Result<()> {
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// Every fleet track, by id.
    pub fn tracks(&self) -> impl Iterator<Item = &FleetTrack> {
        self.tracks.values()
    }

    /// One fleet track.
    pub fn track(&self, id: u64) -> Option<&FleetTrack> {
        self.tracks.get(&id)
    }

    /// The newest accepted frame time.
    pub fn watermark(&self) -> Option<f64> {
        self.watermark
    }

    /// Merges and splits so far.
    pub fn merges_and_splits(&self) -> (u64, u64) {
        (self.merges, self.splits)
    }

    /// A session's refusals by reason.
    pub fn rejections(&self, session: &str) -> Vec<(Rejection, u64)> {
        let counts = self.sessions.get(session).map(|s| s.rejected).unwrap_or_default();
        Rejection::ALL.iter().copied().zip(counts).collect()
    }

    /// The sessions the fuser holds state for.
    pub fn sessions(&self) -> impl Iterator<Item = &str> {
        self.sessions.keys().map(String::as_str)
    }

    /// A session's bound tracks: track id to fleet id.
    pub fn bindings_of(&self, session: &str) -> BTreeMap<u64, u64> {
        let mut out = BTreeMap::new();
        for t in self.tracks.values() {
            for f in t.feeds.iter().filter(|f| f.session == session) {
                out.insert(f.track, t.id);
            }
        }
        out
    }

    fn validate_frame(frame: &FleetFrame<'_>) -> Result<()> {
        validate_time("frame.timestamp", frame.time)?;
        validate_time("arrival", frame.arrival)?;
        if let Some((x, y)) = frame.camera {
            finite_within("camera.x", x, crate::map::MAX_MAP_COORDINATE)?;
            finite_within("camera.y", y, crate::map::MAX_MAP_COORDINATE)?;
        }
        for (k, t) in frame.tracks.iter().enumerate() {
            if let Some(m) = t.map {
                let bound = crate::map::MAX_MAP_COORDINATE * 2.0;
                finite_within(&format!("tracks[{k}].map.x"), m.x, bound)?;
                finite_within(&format!("tracks[{k}].map.y"), m.y, bound)?;
                finite_within(&format!("tracks[{k}].map.vx"), m.vx, 1e9)?;
                finite_within(&format!("tracks[{k}].map.vy"), m.vy, 1e9)?;
            }
        }
        Ok(())
    }

    /// Takes one session frame and answers each of its tracks' fleet ids.
    ///
    /// Bad numbers are refused before anything changes. A refused frame
    /// (late, clock, pose jump) changes nothing but the session's counters
    /// and answers the ids its tracks already had.
    pub fn ingest(&mut self, frame: &FleetFrame<'_>) -> Result<FleetAnswer> {
        Self::validate_frame(frame)?;
        let config = self.config.clone();
        let time = frame.time;
        self.sessions.entry(frame.session.to_owned()).or_default();
        // Tracks the session no longer reports are gone for good.
        let present: BTreeSet<u64> = frame.tracks.iter().map(|t| t.track).collect();
        let mut touched = Vec::new();
        for t in self.tracks.values_mut() {
            let before = t.feeds.len();
            t.feeds.retain(|f| f.session != frame.session || present.contains(&f.track));
            if t.feeds.len() != before {
                touched.push(t.id);
            }
        }

        let refusal = self.refusal(frame);
        let state = self.sessions.get_mut(frame.session).expect("inserted above");
        if let Some(reason) = refusal {
            state.rejected[reason as usize] += 1;
            let ids = self.bindings_of(frame.session);
            return Ok(FleetAnswer {
                fleet_ids: frame.tracks.iter().map(|t| ids.get(&t.track).copied().unwrap_or(0)).collect(),
                refused: Some(reason),
                gated: 0,
                changed: touched,
                removed: Vec::new(),
            });
        }
        self.watermark = Some(self.watermark.map_or(time, |w| w.max(time)));

        let camera = frame.camera;
        let mut gated = 0u32;
        let mut unbound = Vec::new();
        let bindings = self.bindings_of(frame.session);
        // Feeds of robots whose pose jumped are no evidence against anyone.
        let suspects: BTreeSet<String> =
            self.sessions.iter().filter(|(_, s)| s.unverified_at(time)).map(|(name, _)| name.clone()).collect();
        let blamed = suspects.contains(frame.session);
        for input in frame.tracks.iter().filter(|t| t.observed) {
            let (Some(m), Some(cam)) = (input.map, camera) else { continue };
            let speed = m.vx.hypot(m.vy);
            let clamp = if speed > config.max_person_speed { config.max_person_speed / speed } else { 1.0 };
            let feed = Feed {
                session: frame.session.to_owned(),
                track: input.track,
                joined: time,
                estimate: Estimate {
                    time,
                    x: m.x,
                    y: m.y,
                    vx: m.vx * clamp,
                    vy: m.vy * clamp,
                    cov: config.feed_covariance(cam, m.x, m.y, input.hits),
                },
                failures: 0,
                appearance: input.appearance.as_deref().map(<[f32]>::to_vec),
            };
            match bindings.get(&input.track) {
                Some(&id) => {
                    let settled = input.hits >= LOOK_SETTLED_HITS;
                    let bound = self.update_bound(id, feed.clone(), settled, blamed, &suspects);
                    if !bound.agrees {
                        gated += 1;
                    }
                    if bound.with_other_robot {
                        let state = self.sessions.get_mut(frame.session).expect("inserted above");
                        state.agreements = if bound.agrees { state.agreements + 1 } else { 0 };
                        if state.agreements >= config.split_after {
                            state.unverified_until = None;
                        }
                    }
                    touched.push(id);
                    match bound.cut {
                        Cut::This => {
                            self.splits += 1;
                            unbound.push((feed, Some(id)));
                        }
                        Cut::Others(n) => self.splits += n as u64,
                        Cut::None => {}
                    }
                }
                None => unbound.push((feed, None)),
            }
        }
        if gated > 0 {
            self.sessions.get_mut(frame.session).expect("inserted above").rejected[Rejection::Gate as usize] +=
                gated as u64;
        }
        touched.extend(self.associate(frame, unbound));
        touched.sort_unstable();
        touched.dedup();
        let mut removed = Vec::new();
        touched.extend(self.merge_pass(&touched, time, &mut removed));
        removed.extend(self.expire(time));
        touched.retain(|id| self.tracks.contains_key(id));
        touched.sort_unstable();
        touched.dedup();

        let ids = self.bindings_of(frame.session);
        Ok(FleetAnswer {
            fleet_ids: frame.tracks.iter().map(|t| ids.get(&t.track).copied().unwrap_or(0)).collect(),
            refused: None,
            gated,
            changed: touched,
            removed,
        })
    }

    /// Whether the whole frame is refused, updating the session's camera
    /// and its pose-jump hold.
    fn refusal(&mut self, frame: &FleetFrame<'_>) -> Option<Rejection> {
        let config = &self.config;
        let time = frame.time;
        if (time - frame.arrival).abs() > config.max_clock_skew {
            return Some(Rejection::Clock);
        }
        if self.watermark.is_some_and(|w| time < w - config.max_lateness) {
            return Some(Rejection::Late);
        }
        let state = self.sessions.get_mut(frame.session).expect("inserted by ingest");
        if let (Some((x, y)), Some((cx, cy, ct))) = (frame.camera, state.camera)
            && time > ct
        {
            let moved = (x - cx).hypot(y - cy);
            if moved > config.max_robot_speed * (time - ct) + config.jump_tolerance {
                state.hold_until = Some(time + config.jump_hold_seconds);
                state.unverified_until = Some(time + config.lost_seconds);
                state.agreements = 0;
            }
        }
        if let Some((x, y)) = frame.camera
            && state.camera.is_none_or(|(_, _, ct)| time >= ct)
        {
            state.camera = Some((x, y, time));
        }
        if frame.camera.is_none() {
            // Without a pose there is nothing to compare the next one with.
            state.camera = None;
        }
        match state.hold_until {
            Some(until) if time < until => Some(Rejection::PoseJump),
            Some(_) => {
                state.hold_until = None;
                None
            }
            None => None,
        }
    }

    /// Updates a bound feed; answers whether it agreed with the other feeds,
    /// whether those included another robot's, and which feeds were cut off.
    /// A robot whose pose jumped (`blamed`) is the one cut off, whatever
    /// the order its feed joined in.
    fn update_bound(
        &mut self,
        id: u64,
        mut feed: Feed,
        look_settled: bool,
        blamed: bool,
        suspects: &BTreeSet<String>,
    ) -> Bound {
        let config = self.config.clone();
        let time = feed.estimate.time;
        let none = Bound { agrees: true, with_other_robot: false, cut: Cut::None };
        let Some(track) = self.tracks.get_mut(&id) else { return none };
        let Some(k) = track.feeds.iter().position(|f| f.session == feed.session && f.track == feed.track) else {
            return none;
        };
        let witness = |j: usize, f: &Feed| j != k && f.live_at(time, &config) && !suspects.contains(&f.session);
        let others_live = track.feeds.iter().enumerate().any(|(j, f)| witness(j, f));
        let other_robot_live = track.feeds.iter().enumerate().any(|(j, f)| witness(j, f) && f.session != feed.session);
        let agrees = if others_live {
            let witnesses =
                track.feeds.iter().enumerate().filter(|(j, f)| witness(*j, f)).map(|(_, f)| f.at(time, &config));
            let others = fuse(witnesses).expect("one at least");
            let e = &feed.estimate;
            others.cov.plus(e.cov).mahalanobis(e.x - others.x, e.y - others.y) <= config.keep_gate
        } else {
            true
        };
        // A session track that has come to look unlike the person it was
        // bound to has most likely swapped to someone else (its tracker's
        // ids switched where people crossed): it disagrees, alone or not.
        let unlike = look_settled
            && similarity(track.appearance.as_deref(), feed.appearance.as_deref())
                .is_some_and(|a| a < config.appearance_swap_similarity);
        let agrees = agrees && !unlike;
        let old = &track.feeds[k];
        feed.joined = old.joined;
        feed.failures = if agrees { 0 } else { old.failures + 1 };
        // Out-of-step frames within the lateness window do not move a feed back.
        if feed.estimate.time < old.estimate.time {
            feed.estimate = old.estimate;
        }
        if feed.appearance.is_none() {
            feed.appearance = old.appearance.clone();
        }
        // Only feeds that agree with the others shape the person's look.
        if agrees && let Some(a) = &feed.appearance {
            track.take_look(a, &config);
        }
        track.feeds[k] = feed;
        let mut cut = Cut::None;
        if track.feeds[k].failures >= config.split_after {
            // The younger side of a disagreement leaves; the fleet id stays
            // with the feeds that fed it first. Those cut off come back
            // unbound on their sessions' next frames.
            let joined = track.feeds[k].joined;
            let older_live =
                track.feeds.iter().enumerate().any(|(j, f)| j != k && f.live_at(time, &config) && f.joined <= joined);
            if older_live || blamed || unlike {
                track.feeds.remove(k);
                cut = Cut::This;
            } else {
                let before = track.feeds.len();
                track.feeds.retain(|f| f.joined <= joined || !f.live_at(time, &config));
                cut = Cut::Others(before - track.feeds.len());
                for f in &mut track.feeds {
                    f.failures = 0;
                }
            }
        }
        track.last_seen = track.last_seen.max(time);
        track.refresh(track.last_seen, &config);
        Bound { agrees, with_other_robot: other_robot_live, cut }
    }

    /// Joins unbound feeds to fleet tracks (greedily by statistical
    /// distance) or starts new ones; answers the fleet tracks changed.
    fn associate(&mut self, frame: &FleetFrame<'_>, unbound: Vec<(Feed, Option<u64>)>) -> Vec<u64> {
        if unbound.is_empty() {
            return Vec::new();
        }
        let config = self.config.clone();
        let time = frame.time;
        let unverified = self.sessions.get(frame.session).is_some_and(|s| s.unverified_at(time));
        let observed: BTreeSet<u64> = frame.tracks.iter().filter(|t| t.observed).map(|t| t.track).collect();
        let radius2 = config.reacquire_radius * config.reacquire_radius;
        let near2 = ACTIVE_REACH * ACTIVE_REACH;
        let area =
            unbound.iter().fold((f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY), |a, (f, _)| {
                let (x, y) = (f.estimate.x, f.estimate.y);
                (a.0.min(x), a.1.min(y), a.2.max(x), a.3.max(y))
            });
        // Looked for farther only when some feed carries a look to check.
        let mut widest = config.reacquire_radius.max(ACTIVE_REACH);
        if unbound.iter().any(|(f, _)| f.appearance.is_some()) {
            widest = widest.max(config.appearance_reach);
        }
        let mut pairs = Vec::new();
        for track in self.tracks.values() {
            if !self.exhaustive && !track.may_reach(time, area, widest, &config) {
                continue;
            }
            // One robot seeing two people sees two people.
            if track.feeds.iter().any(|f| f.session == frame.session && observed.contains(&f.track)) {
                continue;
            }
            // A robot whose pose jumped joins none of the others' people
            // until it agrees with them again.
            let others = track.feeds.iter().any(|f| f.session != frame.session) || track.feeds.is_empty();
            if unverified && others {
                continue;
            }
            let e = track.at(time, &config);
            let active = track.is_active(time, &config);
            for (k, (feed, cut_from)) in unbound.iter().enumerate() {
                if *cut_from == Some(track.id) {
                    continue;
                }
                let alike = similarity(track.appearance.as_deref(), feed.appearance.as_deref());
                if !active && alike.is_some_and(|a| a < config.appearance_min_similarity) {
                    continue;
                }
                let reach2 = match (active, alike) {
                    (true, _) => near2,
                    (false, Some(_)) => config.appearance_reach * config.appearance_reach,
                    (false, None) => radius2,
                };
                let (dx, dy) = (feed.estimate.x - e.x, feed.estimate.y - e.y);
                if dx * dx + dy * dy > reach2 {
                    continue;
                }
                let s = e.cov.plus(feed.estimate.cov);
                let d2 = s.mahalanobis(dx, dy);
                if d2 <= config.gate {
                    // Ranked by the negative log-likelihood, not the
                    // distance alone: a long-lost track's wide covariance
                    // would otherwise make it the nearest to everyone.
                    let look = alike.map_or(0.0, |a| config.appearance_weight * (1.0 - a));
                    pairs.push((d2 + s.determinant().max(1e-12).ln() + look, track.id, k));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut taken_tracks = BTreeSet::new();
        let mut placed = vec![false; unbound.len()];
        let mut changed = Vec::new();
        for (_, id, k) in pairs {
            if placed[k] || taken_tracks.contains(&id) {
                continue;
            }
            placed[k] = true;
            taken_tracks.insert(id);
            let track = self.tracks.get_mut(&id).expect("listed above");
            track.feeds.push(unbound[k].0.clone());
            if let Some(a) = &unbound[k].0.appearance {
                track.take_look(a, &config);
            }
            track.last_seen = track.last_seen.max(time);
            track.merge_streak = None;
            track.refresh(track.last_seen, &config);
            changed.push(id);
        }
        for (k, (feed, _)) in unbound.into_iter().enumerate() {
            if placed[k] {
                continue;
            }
            let id = self.next_id;
            self.next_id += 1;
            let estimate = feed.estimate;
            self.tracks.insert(
                id,
                FleetTrack {
                    id,
                    created: time,
                    last_seen: time,
                    estimate,
                    looks: feed.appearance.is_some() as u32,
                    appearance: feed.appearance.clone(),
                    feeds: vec![feed],
                    merge_streak: None,
                },
            );
            changed.push(id);
        }
        changed
    }

    /// Merges fleet tracks that different robots have agreed on for
    /// `merge_after` checks in a row; answers the tracks that took others.
    fn merge_pass(&mut self, touched: &[u64], time: f64, removed: &mut Vec<u64>) -> Vec<u64> {
        let config = self.config.clone();
        let radius2 = ACTIVE_REACH * ACTIVE_REACH;
        let mut merged_into = Vec::new();
        for &id in touched {
            let Some(track) = self.tracks.get(&id) else { continue };
            if !track.is_active(time, &config) {
                continue;
            }
            let e = track.at(time, &config);
            let sessions = track.live_sessions(time, &config);
            let unverified = |name: &str| self.sessions.get(name).is_some_and(|st| st.unverified_at(time));
            if sessions.iter().any(|s| unverified(s)) {
                continue;
            }
            let mut best: Option<(f64, u64)> = None;
            for other in self.tracks.values() {
                if other.id == id
                    || !other.is_active(time, &config)
                    || !(self.exhaustive || other.may_reach(time, (e.x, e.y, e.x, e.y), ACTIVE_REACH, &config))
                    || other.feeds.iter().any(|f| sessions.contains(f.session.as_str()))
                    || other.feeds.iter().any(|f| f.live_at(time, &config) && unverified(&f.session))
                {
                    continue;
                }
                let o = other.at(time, &config);
                let (dx, dy) = (e.x - o.x, e.y - o.y);
                if dx * dx + dy * dy > radius2 {
                    continue;
                }
                let d2 = e.cov.plus(o.cov).mahalanobis(dx, dy);
                if d2 <= config.gate && best.is_none_or(|(b, _)| d2 < b) {
                    best = Some((d2, other.id));
                }
            }
            // The survivor is the id the person has carried longest now:
            // the one whose earliest live feed joined first (the older id
            // on a tie), so a merge changes as little identity as it can.
            let (younger, older) = match best {
                Some((_, other)) => {
                    let since = |id: u64| {
                        let t = &self.tracks[&id];
                        let earliest = t
                            .feeds
                            .iter()
                            .filter(|f| f.live_at(time, &config))
                            .map(|f| f.joined)
                            .fold(f64::INFINITY, f64::min);
                        (earliest, id)
                    };
                    let (a, b) = (since(id), since(other));
                    if a.0 < b.0 || (a.0 == b.0 && a.1 < b.1) { (other, id) } else { (id, other) }
                }
                None => match self.reidentified(id, time) {
                    // A young track that is a lost one seen again gives way to it.
                    Some(lost) => (id, lost),
                    None => {
                        if let Some(t) = self.tracks.get_mut(&id) {
                            t.merge_streak = None;
                        }
                        continue;
                    }
                },
            };
            let streak = {
                let t = self.tracks.get_mut(&younger).expect("both exist");
                let n = match t.merge_streak {
                    Some((o, n)) if o == older => n + 1,
                    _ => 1,
                };
                t.merge_streak = Some((older, n));
                n
            };
            if streak >= config.merge_after {
                let gone = self.tracks.remove(&younger).expect("both exist");
                let keeper = self.tracks.get_mut(&older).expect("both exist");
                keeper.feeds.extend(gone.feeds);
                keeper.created = keeper.created.min(gone.created);
                keeper.last_seen = keeper.last_seen.max(gone.last_seen);
                keeper.merge_streak = None;
                if keeper.appearance.is_none() {
                    // With its weight, or the next look would replace it whole.
                    keeper.appearance = gone.appearance;
                    keeper.looks = gone.looks;
                }
                keeper.refresh(keeper.last_seen, &config);
                self.merges += 1;
                merged_into.push(older);
                removed.push(younger);
            }
        }
        merged_into
    }

    /// The lost fleet track that young fleet track `id` is, by appearance:
    /// the most alike at `appearance_reid_similarity` or more, within
    /// `appearance_reach` and `gate`.
    fn reidentified(&self, id: u64, time: f64) -> Option<u64> {
        let config = &self.config;
        let young = self.tracks.get(&id)?;
        let look = young.appearance.as_deref()?;
        if time - young.created > config.appearance_reid_seconds {
            return None;
        }
        let e = young.at(time, config);
        let reach = config.appearance_reach;
        let mut best: Option<(f64, u64)> = None;
        for lost in self.tracks.values() {
            if lost.id == id || lost.created >= young.created || lost.is_active(time, config) {
                continue;
            }
            let Some(alike) = similarity(lost.appearance.as_deref(), Some(look)) else { continue };
            if alike < config.appearance_reid_similarity || best.is_some_and(|(b, _)| alike <= b) {
                continue;
            }
            if !(self.exhaustive || lost.may_reach(time, (e.x, e.y, e.x, e.y), reach, config)) {
                continue;
            }
            let o = lost.at(time, config);
            let (dx, dy) = (e.x - o.x, e.y - o.y);
            if dx * dx + dy * dy <= reach * reach && e.cov.plus(o.cov).mahalanobis(dx, dy) <= config.gate {
                best = Some((alike, lost.id));
            }
        }
        best.map(|(_, lost)| lost)
    }

    /// Forgets fleet tracks last seen more than `lost_seconds` ago (and the
    /// oldest beyond [`MAX_FLEET_TRACKS`]); answers their ids.
    fn expire(&mut self, time: f64) -> Vec<u64> {
        let horizon = time - self.config.lost_seconds;
        let mut gone: Vec<u64> = self.tracks.values().filter(|t| t.last_seen < horizon).map(|t| t.id).collect();
        for id in &gone {
            self.tracks.remove(id);
        }
        if self.tracks.len() > MAX_FLEET_TRACKS {
            let mut by_age: Vec<(f64, u64)> = self.tracks.values().map(|t| (t.last_seen, t.id)).collect();
            by_age.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for (_, id) in by_age.into_iter().take(self.tracks.len() - MAX_FLEET_TRACKS) {
                self.tracks.remove(&id);
                gone.push(id);
            }
        }
        gone
    }

    /// A session that closes stops feeding the fleet: its feeds and state go;
    /// answers the fleet tracks it fed.
    pub fn close_session(&mut self, session: &str) -> Vec<u64> {
        self.sessions.remove(session);
        let mut changed = Vec::new();
        for t in self.tracks.values_mut() {
            let before = t.feeds.len();
            t.feeds.retain(|f| f.session != session);
            if t.feeds.len() != before {
                changed.push(t.id);
            }
        }
        changed
    }

    /// The fleet tracks at `time` (at most `max_lateness` from the
    /// watermark for exact positions): active ones (a live feed) and lost
    /// ones still kept.
    pub fn snapshot(&self, time: f64) -> Vec<FleetView> {
        self.tracks.values().map(|t| self.view_of(t, time)).collect()
    }

    /// The fleet tracks `ids` at `time`, those that exist, in the order given.
    pub fn views(&self, ids: &[u64], time: f64) -> Vec<FleetView> {
        ids.iter().filter_map(|id| self.tracks.get(id)).map(|t| self.view_of(t, time)).collect()
    }

    fn view_of(&self, t: &FleetTrack, time: f64) -> FleetView {
        FleetView {
            id: t.id,
            active: t.is_active(time, &self.config),
            estimate: t.at(time, &self.config),
            last_seen: t.last_seen,
            feeds: t.feeds.iter().map(|f| (f.session.clone(), f.track)).collect(),
        }
    }

    /// Checks a fuser read back from storage: its constants, finite numbers,
    /// ids below the next one and one binding per session track.
    pub fn check_restored(&self) -> Result<()> {
        self.config.validate()?;
        let mut seen = BTreeSet::new();
        for t in self.tracks.values() {
            if t.id == 0 || t.id >= self.next_id {
                return Err(Error::invalid(
                    "fleet.tracks",
                    format!("id {} is not below next_id {}", t.id, self.next_id),
                ));
            }
            let e = &t.estimate;
            let numbers = [t.created, t.last_seen, e.time, e.x, e.y, e.vx, e.vy, e.cov.xx, e.cov.xy, e.cov.yy];
            let looks = t.appearance.iter().chain(t.feeds.iter().filter_map(|f| f.appearance.as_ref()));
            if !looks.flatten().all(|v| v.is_finite()) {
                return Err(Error::invalid("fleet.tracks", format!("track {} holds a look that is not finite", t.id)));
            }
            if !numbers.iter().all(|v| v.is_finite()) {
                return Err(Error::invalid("fleet.tracks", format!("track {} holds a value that is not finite", t.id)));
            }
            for f in &t.feeds {
                if !seen.insert((f.session.as_str(), f.track)) {
                    return Err(Error::invalid(
                        "fleet.tracks",
                        format!("{}:{} feeds two fleet tracks", f.session, f.track),
                    ));
                }
                let e = &f.estimate;
                let numbers = [f.joined, e.time, e.x, e.y, e.vx, e.vy, e.cov.xx, e.cov.xy, e.cov.yy];
                if !numbers.iter().all(|v| v.is_finite()) || e.cov.determinant() <= 0.0 {
                    return Err(Error::invalid("fleet.tracks", format!("a feed of track {} is not finite", t.id)));
                }
            }
        }
        Ok(())
    }
}

/// A fleet track as the fleet view shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetView {
    /// The fleet id.
    pub id: u64,
    /// Fed by a live session track now.
    pub active: bool,
    /// Position, velocity and covariance at the time asked for.
    pub estimate: Estimate,
    /// The latest time a feed updated it.
    pub last_seen: f64,
    /// The `(session, track id)` pairs bound to it.
    pub feeds: Vec<(String, u64)>,
}

#[cfg(test)]
mod tests;
