//! The online tracker: ByteTrack's two-stage procedure in the cylindrical
//! space (docs/method.md §6), one [`Tracker`] per camera stream.

pub mod assign;
pub mod config;
mod cost;
mod track;

pub use config::{
    AblationRow, DepthMode, MotionModel, Preset, Setting, SettingValues, TrackerConfig, ablation_rows, settings,
};
pub use track::{
    Compact, Detection, MAX_DEPTH, MAX_EMBEDDING_LEN, MAX_EMBEDDING_VALUE, MIN_BOX_SIDE, Sentinel, Track, TrackDepth,
    TrackState,
};

/// The highest frame index: every accepted index fits the stores' signed
/// 64-bit columns, so each answered frame can be stored and checkpointed.
pub const MAX_FRAME_INDEX: u64 = i64::MAX as u64;

/// The frame rates a tracker runs at: below, one frame's noise (`dt = 1/fps`
/// in the lost-track buffer) loses meaning; above, no camera streams.
pub const FPS_RANGE: std::ops::RangeInclusive<f64> = 0.01..=10_000.0;

/// A box within this many pixels of an edge touches it (`join_seam_splits`).
const SEAM_EDGE_PX: f64 = 1.0;
/// How far the width of two joined pieces may be from the width of the
/// track that runs over the seam there, as a fraction of the latter.
const SEAM_JOIN_WIDTH_TOLERANCE: f64 = 0.4;

/// One box from the piece at the left edge and the piece at the right edge:
/// it starts where the right piece starts and ends past the seam where the
/// left piece ends, centre kept in `[0, W)`.
fn seam_joined(left: &Detection, right: &Detection, width: f64) -> Detection {
    let (x, end) = (right.bbox.x, width + left.bbox.x + left.bbox.w);
    let (y, bottom) = (left.bbox.y.min(right.bbox.y), (left.bbox.y + left.bbox.h).max(right.bbox.y + right.bbox.h));
    let x = if x + (end - x) / 2.0 >= width { x - width } else { x };
    let larger = if left.bbox.w >= right.bbox.w { left } else { right };
    Detection {
        bbox: BBox::new(x, y, end - right.bbox.x, bottom - y),
        score: left.score.max(right.score),
        depth: larger.depth,
        class: larger.class,
        embedding: larger.embedding.clone(),
    }
}

/// Tracks `estimate_turn` looks at, at most.
const TURN_ESTIMATE_SAMPLE: usize = 64;

/// The fastest turn `estimate_turn` looks for, radians per second: a
/// wheeled or legged robot turning in place stays well under it.
const MAX_ESTIMATED_TURN_RATE: f64 = 4.0;

/// The largest camera turn between two frames, radians (one full turn).
pub const MAX_EGO_YAW: f64 = std::f64::consts::TAU;

use crate::geometry::{BBox, ErpFrame, OverlapMeasure, lift, wrap};
use crate::motion::{BoxKalman, DepthKalman};
use crate::{Error, Result};
use cost::{CostKind, CostModel, Party};
use nalgebra::Vector4;
use std::collections::HashSet;

/// One output track (docs/method.md §8): the posterior state, not the detection box.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TrackOutput {
    /// Track id, unique within the stream (docs/method.md §6).
    pub id: u64,
    /// ERP box; `x < 0` or `x + w > W` when it straddles the seam.
    pub bbox: BBox,
    /// Longitude, wrapped to `[-pi, pi)`.
    pub theta: f64,
    /// Radians per frame.
    pub theta_velocity: f64,
    /// Vertical box centre, pixels. The state's names are the wire's
    /// (`y_center`, `aspect`, `height`), so no door renames them.
    pub y_center: f64,
    /// Aspect ratio `w / h`.
    pub aspect: f64,
    /// Height, pixels.
    pub height: f64,
    /// Vertical centre velocity, pixels per frame.
    pub y_center_velocity: f64,
    /// Aspect-ratio velocity, per frame.
    pub aspect_velocity: f64,
    /// Height velocity, pixels per frame.
    pub height_velocity: f64,
    /// Filtered (DTM) depth and its velocity, once the track has seen depth.
    pub depth: Option<f64>,
    /// Filtered (DTM) depth change per frame.
    pub depth_velocity: Option<f64>,
    /// The last observed depth.
    pub observed_depth: Option<f64>,
    /// Score of the last matched detection.
    pub score: f64,
    /// Class id of the last matched detection that carried one.
    pub class: Option<i64>,
    /// Always [`TrackState::Tracked`]: only confirmed Tracked tracks are output.
    pub state: TrackState,
    /// Frames since the track started.
    pub age: u64,
    /// Detections matched, the first included.
    pub hits: u64,
    /// The index, in the detections given to this step, of the detection
    /// the track took in it (for a seam-joined pair, the left piece's):
    /// what boxmot's `det_ind` column reports. Not on the service's wire.
    #[cfg_attr(feature = "serde", serde(skip))]
    pub detection: Option<usize>,
    /// Position and velocity in the fleet's map frame: set by the session
    /// when its frames carry the robot's pose, never by the tracker.
    #[cfg_attr(feature = "serde", serde(default, skip_serializing_if = "Option::is_none"))]
    pub map: Option<MapMotion>,
    /// The person's identity across the fleet (docs/method.md §13): set by
    /// the service's fleet fuser, never by the tracker; 0 for none.
    #[cfg_attr(feature = "serde", serde(default, skip_serializing_if = "is_zero"))]
    pub fleet_id: u64,
}

#[cfg(feature = "serde")]
fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// A track's position and velocity in the fleet's map frame (metres, metres
/// per second: the map is shared by robots running at different frame
/// rates), worked out by the map module from the robot's pose.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct MapMotion {
    /// Map `x`, metres.
    pub x: f64,
    /// Map `y`, metres.
    pub y: f64,
    /// Velocity along map `x`, metres per second.
    pub vx: f64,
    /// Velocity along map `y`, metres per second.
    pub vy: f64,
}

impl TrackOutput {
    /// Ground-plane position `(X, Z) = (r sin theta, r cos theta)` in the
    /// camera frame, with the filtered depth as the range.
    pub fn ground_position(&self) -> Option<(f64, f64)> {
        self.depth.map(|r| (r * self.theta.sin(), r * self.theta.cos()))
    }
}

/// What one [`Tracker::step`] answers (docs/method.md §6, step 9).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct StepOutput {
    /// Index of the frame stepped.
    pub frame: u64,
    /// The confirmed Tracked tracks, with their posterior state.
    pub tracks: Vec<TrackOutput>,
    /// IDs of tracks that were output before and ended in this frame;
    /// reported once, never output again.
    pub removed: Vec<u64>,
}

/// One stream's tracker. The whole value is its state: it serializes and
/// restores (a restored tracker continues exactly as one that never stopped).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Tracker {
    config: TrackerConfig,
    frame: ErpFrame,
    fps: f64,
    /// ByteTrack's `tracked_stracks`, in its order (confirmed and unconfirmed).
    tracked: Vec<Track>,
    /// ByteTrack's `lost_stracks`, in its order.
    lost: Vec<Track>,
    next_id: u64,
    last_frame: Option<u64>,
    /// IDs reported removed by the last step, so that its output can be
    /// rebuilt for a retried frame without caching it.
    last_removed: Vec<u64>,
    embedding_dim: Option<usize>,
}

/// A detection's index as a track keeps it: none past sixteen bits.
fn detection_index(j: usize) -> Compact<u16> {
    Compact::new(u16::try_from(j).ok().filter(|&j| j != u16::MAX))
}

/// The frame-rate rule of [`Tracker::new`], also checked on a restored state.
fn check_fps(fps: f64) -> Result<()> {
    if !(fps.is_finite() && FPS_RANGE.contains(&fps)) {
        let (low, high) = FPS_RANGE.into_inner();
        return Err(Error::invalid("fps", format!("must be a number in [{low}, {high}], got {fps}")));
    }
    Ok(())
}

/// Collects into a vector of `capacity`: a filtered iterator gives no size
/// hint, so a plain collect grows from empty, reallocating and copying
/// several times per list in every step.
fn collect_within<T>(capacity: usize, items: impl Iterator<Item = T>) -> Vec<T> {
    let mut out = Vec::with_capacity(capacity);
    out.extend(items);
    out
}

/// An assignment between positions in `rows` and `cols`, as matched track
/// and detection indices and the unmatched ones, each in ascending order of
/// position.
#[allow(clippy::type_complexity)]
fn in_arena_terms(
    rows: &[usize],
    cols: &[usize],
    local: Vec<(usize, usize)>,
) -> (Vec<(usize, usize)>, Vec<usize>, Vec<usize>) {
    let mut row_used = vec![false; rows.len()];
    let mut col_used = vec![false; cols.len()];
    let local_len = local.len();
    let matches = local
        .into_iter()
        .map(|(r, c)| {
            row_used[r] = true;
            col_used[c] = true;
            (rows[r], cols[c])
        })
        .collect();
    let unmatched_rows =
        collect_within(rows.len() - local_len, (0..rows.len()).filter(|&r| !row_used[r]).map(|r| rows[r]));
    let unmatched_cols =
        collect_within(cols.len() - local_len, (0..cols.len()).filter(|&c| !col_used[c]).map(|c| cols[c]));
    (matches, unmatched_rows, unmatched_cols)
}

/// The tracks of one step, addressed by index while the stages run.
struct Arena {
    tracks: Vec<Track>,
    /// `tracks[..tracked_before]` was the tracked list,
    /// `tracks[tracked_before..existing]` the lost list; new tracks follow.
    tracked_before: usize,
    existing: usize,
}

impl Tracker {
    /// A tracker for one stream, with no tracks yet; refuses invalid settings
    /// and an `fps` outside [`FPS_RANGE`].
    pub fn new(config: TrackerConfig, frame: ErpFrame, fps: f64) -> Result<Self> {
        config.validate()?;
        check_fps(fps)?;
        Ok(Self {
            config,
            frame,
            fps,
            tracked: Vec::new(),
            lost: Vec::new(),
            next_id: 1,
            last_frame: None,
            last_removed: Vec::new(),
            embedding_dim: None,
        })
    }

    /// The settings it runs with.
    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// The frame geometry of its stream.
    pub fn frame(&self) -> ErpFrame {
        self.frame
    }

    /// The stream's frame rate.
    pub fn fps(&self) -> f64 {
        self.fps
    }

    /// Index of the last frame stepped; `None` before the first.
    pub fn last_frame(&self) -> Option<u64> {
        self.last_frame
    }

    /// The output of the last step, rebuilt from the state it left (equal to
    /// what that step returned: nothing has changed since).
    pub fn last_output(&self) -> Option<StepOutput> {
        let frame = self.last_frame?;
        let tracks = collect_within(
            self.tracked.len(),
            self.tracked.iter().filter(|t| t.is_activated).map(|t| self.output(t, frame)),
        );
        Some(StepOutput { frame, tracks, removed: self.last_removed.clone() })
    }

    /// Checks a state read back from storage against what `new` and `step`
    /// guarantee (the geometry, the frame rate, the settings, finite filter
    /// states, one embedding length), so that a damaged or foreign
    /// checkpoint is refused as unreadable instead of restored into a
    /// session that answers NaN or panics later.
    pub fn check_restored(&self) -> Result<()> {
        ErpFrame::new(self.frame.width, self.frame.height)?;
        self.config.validate()?;
        check_fps(self.fps)?;
        if self.last_frame.is_some_and(|f| f > MAX_FRAME_INDEX) {
            return Err(Error::invalid("last_frame", "is above the highest frame index"));
        }
        for t in self.tracks() {
            let finite = t.motion.mean.iter().chain(t.motion.covariance_blocks.iter()).all(|v| v.is_finite())
                && t.score.is_finite()
                && t.depth.as_ref().is_none_or(|d| {
                    d.observed.is_finite()
                        && d.filter.mean.iter().chain(d.filter.covariance_upper.iter()).all(|v| v.is_finite())
                });
            if !finite {
                return Err(Error::invalid(format!("track {}", t.id), "holds a number that is not finite"));
            }
            if let Some(e) = &t.embedding
                && (Some(e.len()) != self.embedding_dim || e.iter().any(|v| !v.is_finite()))
            {
                return Err(Error::invalid(
                    format!("track {}", t.id),
                    "has an embedding of another length than the stream's, or not finite",
                ));
            }
            let within = match self.last_frame {
                Some(f) => t.start_frame <= t.last_frame && t.last_frame <= f,
                None => false,
            };
            if t.id >= self.next_id || !within {
                return Err(Error::invalid(format!("track {}", t.id), "does not fit the tracker's counters"));
            }
        }
        Ok(())
    }

    /// Releases spare capacity (for sessions that sit idle).
    pub fn shrink_to_fit(&mut self) {
        self.tracked.shrink_to_fit();
        self.lost.shrink_to_fit();
        self.last_removed.shrink_to_fit();
    }

    /// Every track the tracker holds: tracked (confirmed or not), then lost.
    pub fn tracks(&self) -> impl Iterator<Item = &Track> {
        self.tracked.iter().chain(&self.lost)
    }

    /// One frame. Invalid input changes nothing and names what was wrong.
    pub fn step(&mut self, frame: u64, detections: &[Detection], ego_yaw: Option<f64>) -> Result<StepOutput> {
        self.embedding_dim = self.validate(frame, detections, ego_yaw)?;
        let frames_elapsed = self.last_frame.map_or(1, |last| frame - last);
        let first_frame = self.last_frame.is_none();
        self.last_frame = Some(frame);

        let mut arena = self.take_tracks();
        self.compensate_ego_motion(&mut arena, ego_yaw);
        let (unconfirmed, pool) = self.unconfirmed_and_pool(&arena);
        // A track unseen for longer than the lost buffer is removed this frame
        // unless it matches now, so extrapolating farther has no meaning; and
        // the covariance of a gap of 2^40 frames grows past what an update can
        // take back without cancelling to garbage (a state that is no longer
        // finite). Up to the buffer, every gap is predicted in full.
        let prediction_frames = frames_elapsed.min(self.config.lost_buffer(self.fps).saturating_add(1));
        self.predict(&mut arena, &pool, prediction_frames);
        let ego_applied = ego_yaw.is_some() && self.config.ego_compensation;
        if self.config.estimate_turn && !ego_applied {
            let (high, _) = self.split_by_score(detections);
            self.take_out_estimated_turn(&mut arena, &pool, detections, &high);
        }
        let joined = if self.config.join_seam_splits { self.join_seam_splits(&arena, &pool, detections) } else { None };
        let (detections, joined_origin) = match &joined {
            Some((joined, origin)) => (joined.as_slice(), Some(origin.as_slice())),
            None => (detections, None),
        };
        let (high, low) = self.split_by_score(detections);

        let mut activated = Vec::with_capacity(arena.tracks.len() + detections.len());
        let mut refound = Vec::with_capacity(arena.tracks.len() - arena.tracked_before);

        // Stage 1: the pool against high detections, full fused cost.
        let (matches, unmatched_pool, leftover_high) =
            self.associate(&arena, &pool, detections, &high, CostKind::Fused, self.config.tau_match);
        self.apply_matches(&mut arena, detections, frame, &matches, &mut activated, &mut refound);

        // Stage 2: still-unmatched Tracked tracks against low detections,
        // overlap alone; whoever stays unmatched is Lost.
        let remaining: Vec<usize> = collect_within(
            unmatched_pool.len(),
            unmatched_pool.iter().copied().filter(|&i| arena.tracks[i].state == TrackState::Tracked),
        );
        let (matches, still_unmatched, _) =
            self.associate(&arena, &remaining, detections, &low, CostKind::OverlapOnly, self.config.tau_second);
        self.apply_matches(&mut arena, detections, frame, &matches, &mut activated, &mut refound);

        // Recovery (gated preset): whoever is still unmatched, Tracked or
        // Lost, may take a leftover high detection that overlaps too little
        // for stage 1 but lies within the gate of its prediction.
        let (newly_lost, leftover_high) = match self.config.recovery_gate {
            Some(gate) => {
                let lost_unmatched =
                    unmatched_pool.iter().copied().filter(|&i| arena.tracks[i].state != TrackState::Tracked);
                let recent = |i: &usize| frame - arena.tracks[*i].last_frame <= u64::from(self.config.recovery_frames);
                let rows: Vec<usize> = still_unmatched.iter().copied().chain(lost_unmatched).filter(recent).collect();
                let (matches, _, leftover_high) = self.recover(&arena, &rows, detections, &leftover_high, gate);
                self.apply_matches(&mut arena, detections, frame, &matches, &mut activated, &mut refound);
                let recovered: HashSet<usize> = matches.iter().map(|&(i, _)| i).collect();
                (still_unmatched.into_iter().filter(|i| !recovered.contains(i)).collect(), leftover_high)
            }
            None => (still_unmatched, leftover_high),
        };
        for &i in &newly_lost {
            arena.tracks[i].state = TrackState::Lost;
        }

        // Unconfirmed tracks get one chance at the leftover high detections.
        let (matches, rejected, leftover_high) = self.associate(
            &arena,
            &unconfirmed,
            detections,
            &leftover_high,
            CostKind::Fused,
            self.config.tau_unconfirmed,
        );
        self.apply_matches(&mut arena, detections, frame, &matches, &mut activated, &mut refound);
        for &i in &rejected {
            arena.tracks[i].mark_removed(frame);
        }

        self.start_new_tracks(&mut arena, detections, &leftover_high, frame, first_frame, &mut activated);
        self.expire_lost(&mut arena, frame);
        let (tracked, lost) = self.rebuild_lists(&arena, &activated, &refound, &newly_lost, frame);
        let (tracked, lost) = self.suppress_duplicates(&arena, tracked, lost);
        Ok(self.finish(arena, tracked, lost, frame, joined_origin))
    }

    /// Returns the stream's embedding length after this frame: fixed by the
    /// first embedding, whichever frame and stage it comes in.
    fn validate(&self, frame: u64, detections: &[Detection], ego_yaw: Option<f64>) -> Result<Option<usize>> {
        if frame > MAX_FRAME_INDEX {
            return Err(Error::invalid("frame_index", format!("must be at most {MAX_FRAME_INDEX}, got {frame}")));
        }
        if let Some(last) = self.last_frame
            && frame <= last
        {
            return Err(Error::FailedPrecondition(format!(
                "frame index {frame} does not follow the last frame {last}; frame indices must increase"
            )));
        }
        if let Some(yaw) = ego_yaw
            && !(yaw.is_finite() && yaw.abs() <= MAX_EGO_YAW)
        {
            return Err(Error::invalid(
                "ego_yaw",
                format!("must be in [-{MAX_EGO_YAW}, {MAX_EGO_YAW}] radians, got {yaw}"),
            ));
        }
        let mut dim = self.embedding_dim;
        for (i, d) in detections.iter().enumerate() {
            d.validate(i, &self.frame)?;
            if let Some(e) = &d.embedding {
                match dim {
                    Some(expected) if expected != e.len() => {
                        return Err(Error::invalid(
                            format!("detections[{i}].embedding"),
                            format!("has {} values, the stream's embeddings have {expected}", e.len()),
                        ));
                    }
                    _ => dim = Some(e.len()),
                }
            }
        }
        Ok(dim)
    }

    fn take_tracks(&mut self) -> Arena {
        let tracked_before = self.tracked.len();
        let mut tracks = std::mem::take(&mut self.tracked);
        tracks.append(&mut self.lost);
        let existing = tracks.len();
        Arena { tracks, tracked_before, existing }
    }

    /// The camera turned by `yaw` since the last frame: every longitude moves
    /// by `-yaw`.
    fn compensate_ego_motion(&self, arena: &mut Arena, ego_yaw: Option<f64>) {
        let Some(yaw) = ego_yaw.filter(|_| self.config.ego_compensation) else { return };
        let shift = match self.config.motion {
            MotionModel::Cylindrical => yaw,
            MotionModel::Planar => yaw / self.frame.radians_per_pixel(),
        };
        for t in &mut arena.tracks {
            t.motion.mean[0] -= shift;
        }
    }

    /// The camera's turn since the last frame, as the shift of longitude
    /// between the Tracked tracks' predictions and the high detections that
    /// most tracks agree on, taken out of every track. A turn moves every
    /// object by the same angle on the cylinder, while people walk each their
    /// own way; so the mode of the offsets over tracks, not their mean,
    /// and only when more than half the tracks (at least three) support it.
    fn take_out_estimated_turn(&self, arena: &mut Arena, pool: &[usize], detections: &[Detection], high: &[usize]) {
        let to_theta = |x: f64| match self.config.motion {
            MotionModel::Cylindrical => x,
            MotionModel::Planar => self.frame.theta_of_x(x),
        };
        let tracked: Vec<usize> =
            collect_within(pool.len(), pool.iter().copied().filter(|&i| arena.tracks[i].state == TrackState::Tracked));
        // A turn moves everyone: an even sample of the tracks finds it as
        // well as all of them, at a cost that does not grow with the crowd.
        let stride = tracked.len().div_ceil(TURN_ESTIMATE_SAMPLE).max(1);
        let tracks: Vec<usize> = tracked.into_iter().step_by(stride).collect();
        if tracks.len() < 3 || high.is_empty() {
            return;
        }
        let reach = (MAX_ESTIMATED_TURN_RATE / self.fps).min(std::f64::consts::PI);
        let k = self.frame.radians_per_pixel();
        // High detections by longitude, so that each track looks only at
        // those within the reach of a turn (the scan stays linear in the
        // pairs that can agree, not in tracks x detections).
        let mut by_theta: Vec<(f64, usize)> =
            high.iter().map(|&j| (wrap(self.frame.theta_of_x(detections[j].bbox.x_center())), j)).collect();
        by_theta.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let mut offsets: Vec<(f64, usize)> = Vec::with_capacity(2 * tracks.len());
        let mut widths: Vec<f64> = Vec::with_capacity(tracks.len());
        for (n, &i) in tracks.iter().enumerate() {
            let m = &arena.tracks[i].motion.mean;
            let (theta, y, h) = (wrap(to_theta(m[0])), m[1], m[3]);
            widths.push(m[2] * h * k);
            let spans = if reach >= std::f64::consts::PI {
                [(-std::f64::consts::PI, std::f64::consts::PI), (1.0, 0.0)]
            } else {
                let mut spans = [(1.0, 0.0); 2];
                for (span, window) in spans.iter_mut().zip(cost::circular_window(theta, reach)) {
                    *span = window;
                }
                spans
            };
            for (lo, hi) in spans {
                let start = by_theta.partition_point(|c| c.0 < lo);
                for &(det_theta, j) in by_theta[start..].iter().take_while(|c| c.0 <= hi) {
                    let b = &detections[j].bbox;
                    let ratio = b.h / h;
                    if (0.75..=1.0 / 0.75).contains(&ratio) && (b.y_center() - y).abs() <= 0.5 * h {
                        offsets.push((wrap(det_theta - theta), n));
                    }
                }
            }
        }
        widths.sort_unstable_by(f64::total_cmp);
        // Offsets within a third of a typical box of each other agree.
        let tolerance = widths[widths.len() / 2] / 3.0;
        offsets.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        // The window of width 2 tolerance over the sorted offsets that holds
        // the most distinct tracks, kept as counts per track while it slides.
        let mut in_window = vec![0u32; tracks.len()];
        let (mut support, mut start) = (0usize, 0usize);
        let mut best: Option<(usize, usize, usize)> = None;
        for end in 0..offsets.len() {
            let n = offsets[end].1;
            in_window[n] += 1;
            if in_window[n] == 1 {
                support += 1;
            }
            while offsets[end].0 - offsets[start].0 > 2.0 * tolerance {
                let gone = offsets[start].1;
                in_window[gone] -= 1;
                if in_window[gone] == 0 {
                    support -= 1;
                }
                start += 1;
            }
            if best.is_none_or(|(s, _, _)| support > s) {
                best = Some((support, start, end));
            }
        }
        let Some((support, start, end)) = best else { return };
        let turn = offsets[start + (end - start) / 2].0;
        if support < 3 || 2 * support <= tracks.len() || turn.abs() <= tolerance {
            return;
        }
        let shift = match self.config.motion {
            MotionModel::Cylindrical => turn,
            MotionModel::Planar => turn / k,
        };
        for t in &mut arena.tracks {
            t.motion.mean[0] += shift;
        }
    }

    /// A detector without seam padding reports a person on the seam as two
    /// truncated boxes, one touching each edge. Such a pair becomes the one
    /// box a padded detector would give, running over the seam, with the
    /// higher score and the larger piece's depth, class and embedding, when
    /// a track's prediction runs over the seam, overlaps both pieces and is
    /// about as wide as the two together (two people who each touch an edge
    /// make a box twice as wide as either's track), their rows overlap by half or more, and their depths
    /// are within a quarter of each other where both have depth. `None`
    /// when there is nothing to join.
    /// The detections with each split pair joined, and for each the index
    /// of the detection it came from (the left piece, for a joined one).
    fn join_seam_splits(
        &self,
        arena: &Arena,
        pool: &[usize],
        detections: &[Detection],
    ) -> Option<(Vec<Detection>, Vec<usize>)> {
        let w = self.frame.width;
        // Each over-the-seam prediction as (its end past the left edge, its
        // start before the right edge, its rows, its width).
        let over_seam: Vec<(f64, f64, f64, f64, f64)> = pool
            .iter()
            .map(|&i| self.track_box(&arena.tracks[i]))
            .filter_map(|b| {
                let (left_end, right_start) = if b.x < 0.0 {
                    (b.x + b.w, w + b.x)
                } else if b.x + b.w > w {
                    (b.x + b.w - w, b.x)
                } else {
                    return None;
                };
                Some((left_end, right_start, b.y, b.y + b.h, b.w))
            })
            .collect();
        if over_seam.is_empty() {
            return None;
        }
        let rows_meet = |d: &Detection, top: f64, bottom: f64| d.bbox.y < bottom && d.bbox.y + d.bbox.h > top;
        let predicted_whole = |left: &Detection, right: &Detection| {
            let joined_width = w - right.bbox.x + left.bbox.x + left.bbox.w;
            over_seam.iter().any(|&(left_end, right_start, top, bottom, width)| {
                left.bbox.x < left_end
                    && right.bbox.x + right.bbox.w > right_start
                    && (joined_width - width).abs() <= SEAM_JOIN_WIDTH_TOLERANCE * width
                    && rows_meet(left, top, bottom)
                    && rows_meet(right, top, bottom)
            })
        };
        // Truncated at an edge, not running over it: a padded detector's
        // box on the seam is already whole.
        let at_left = |d: &Detection| d.bbox.x.abs() <= SEAM_EDGE_PX && d.bbox.x + d.bbox.w < w - SEAM_EDGE_PX;
        let at_right = |d: &Detection| (d.bbox.x + d.bbox.w - w).abs() <= SEAM_EDGE_PX && d.bbox.x > SEAM_EDGE_PX;
        let lefts: Vec<usize> = (0..detections.len()).filter(|&i| at_left(&detections[i])).collect();
        if lefts.is_empty() {
            return None;
        }
        let rights: Vec<usize> = (0..detections.len()).filter(|&i| at_right(&detections[i])).collect();
        let mut edges = Vec::new();
        for (r, &i) in lefts.iter().enumerate() {
            for (c, &j) in rights.iter().enumerate() {
                let (a, b) = (&detections[i], &detections[j]);
                let top = a.bbox.y.max(b.bbox.y);
                let bottom = (a.bbox.y + a.bbox.h).min(b.bbox.y + b.bbox.h);
                let union = (a.bbox.y + a.bbox.h).max(b.bbox.y + b.bbox.h) - a.bbox.y.min(b.bbox.y);
                let rows_overlap = (bottom - top).max(0.0) / union;
                let depths_agree = match (a.depth, b.depth) {
                    (Some(p), Some(q)) => (p - q).abs() <= 0.25 * p.abs().max(q.abs()),
                    _ => true,
                };
                if rows_overlap >= 0.5 && depths_agree && predicted_whole(a, b) {
                    edges.push(assign::Edge { row: r, col: c, cost: 1.0 - rows_overlap });
                }
            }
        }
        let pairs = assign::assign_sparse(lefts.len(), rights.len(), &edges, 0.5);
        if pairs.is_empty() {
            return None;
        }
        // The joined box takes the left piece's place; the right piece goes.
        let mut right_piece_of: Vec<Option<usize>> = vec![None; detections.len()];
        let mut joined_away = vec![false; detections.len()];
        for &(r, c) in &pairs {
            right_piece_of[lefts[r]] = Some(rights[c]);
            joined_away[rights[c]] = true;
        }
        let mut out = Vec::with_capacity(detections.len() - pairs.len());
        let mut origin = Vec::with_capacity(detections.len() - pairs.len());
        for (i, d) in detections.iter().enumerate() {
            match right_piece_of[i] {
                Some(j) => out.push(seam_joined(d, &detections[j], w)),
                None if !joined_away[i] => out.push(d.clone()),
                None => continue,
            }
            origin.push(i);
        }
        Some((out, origin))
    }

    /// High `s >= tau_h` and low `tau_l < s < tau_h`, in detection order.
    fn split_by_score(&self, detections: &[Detection]) -> (Vec<usize>, Vec<usize>) {
        let (tau_h, tau_l) = (self.config.tau_high, self.config.tau_low);
        let strict = self.config.strict_high_threshold;
        let is_high = |s: f64| if strict { s > tau_h } else { s >= tau_h };
        let high = collect_within(detections.len(), (0..detections.len()).filter(|&i| is_high(detections[i].score)));
        let low = collect_within(
            detections.len(),
            (0..detections.len()).filter(|&i| {
                let s = detections[i].score;
                s > tau_l && s < tau_h
            }),
        );
        (high, low)
    }

    /// Unconfirmed tracks, and the pool: activated Tracked tracks in list
    /// order, then the Lost tracks.
    fn unconfirmed_and_pool(&self, arena: &Arena) -> (Vec<usize>, Vec<usize>) {
        let (tracked, lost) = (0..arena.tracked_before, arena.tracked_before..arena.tracks.len());
        let unconfirmed = collect_within(tracked.len(), tracked.clone().filter(|&i| !arena.tracks[i].is_activated));
        let pool = collect_within(arena.tracks.len(), tracked.filter(|&i| arena.tracks[i].is_activated).chain(lost));
        (unconfirmed, pool)
    }

    fn predict(&self, arena: &mut Arena, pool: &[usize], frames: u64) {
        let kf = self.box_filter();
        let dkf = self.depth_filter();
        for &i in pool {
            let t = &mut arena.tracks[i];
            if t.state != TrackState::Tracked {
                t.motion.mean[7] = 0.0;
            }
            kf.predict(&mut t.motion, frames);
            if let Some(d) = &mut t.depth {
                dkf.predict(&mut d.filter, frames);
            }
        }
    }

    /// Matches `rows` (track indices) to `cols` (detection indices) with
    /// rejection. Returns the matches and the unmatched rows and columns, all
    /// in ascending order of their position in `rows` / `cols`.
    #[allow(clippy::type_complexity)]
    fn associate(
        &self,
        arena: &Arena,
        rows: &[usize],
        detections: &[Detection],
        cols: &[usize],
        kind: CostKind,
        tau: f64,
    ) -> (Vec<(usize, usize)>, Vec<usize>, Vec<usize>) {
        if rows.is_empty() || cols.is_empty() {
            return (Vec::new(), rows.to_vec(), cols.to_vec());
        }
        let model = self.cost_model();
        let row_parties: Vec<Party> = rows.iter().map(|&i| self.track_party(&arena.tracks[i])).collect();
        let col_parties: Vec<Party> = cols.iter().map(|&j| self.detection_party(&detections[j])).collect();
        let edges = model.feasible_edges(kind, &row_parties, &col_parties, tau);
        in_arena_terms(rows, cols, assign::assign_sparse(rows.len(), cols.len(), &edges, tau))
    }

    /// The recovery stage's matching: every component of the innovation
    /// (longitude, vertical centre, height, and depth where both sides have
    /// it) within `gate` standard deviations of the track's predicted
    /// innovation covariance; the cost is the squared Mahalanobis distance
    /// over `gate^2` per component, so a track unseen for longer (a wider
    /// covariance) may match farther.
    #[allow(clippy::type_complexity)]
    fn recover(
        &self,
        arena: &Arena,
        rows: &[usize],
        detections: &[Detection],
        cols: &[usize],
        gate: f64,
    ) -> (Vec<(usize, usize)>, Vec<usize>, Vec<usize>) {
        if rows.is_empty() || cols.is_empty() {
            return (Vec::new(), rows.to_vec(), cols.to_vec());
        }
        let kf = self.box_filter();
        let projected: Vec<_> = rows.iter().map(|&i| kf.project(&arena.tracks[i].motion)).collect();
        let measured: Vec<_> = cols.iter().map(|&j| self.measurement(&detections[j].bbox)).collect();
        let mut edges = Vec::new();
        for (r, &i) in rows.iter().enumerate() {
            let (mean, s) = &projected[r];
            let track_depth = self.track_depth_innovation(&arena.tracks[i]);
            'col: for (c, &j) in cols.iter().enumerate() {
                let z = &measured[c];
                let horizontal = match self.config.motion {
                    MotionModel::Cylindrical => wrap(z[0] - mean[0]),
                    MotionModel::Planar => z[0] - mean[0],
                };
                let mut distance = 0.0;
                let mut terms = 0.0;
                for (innovation, variance) in
                    [(horizontal, s[(0, 0)]), (z[1] - mean[1], s[(1, 1)]), (z[3] - mean[3], s[(3, 3)])]
                {
                    let k = innovation.abs() / variance.sqrt();
                    if k > gate {
                        continue 'col;
                    }
                    distance += k * k;
                    terms += 1.0;
                }
                if let (Some((predicted, sd)), Some(d)) = (track_depth, detections[j].depth) {
                    let k = (d - predicted).abs() / sd;
                    if k > gate {
                        continue;
                    }
                    distance += k * k;
                    terms += 1.0;
                }
                edges.push(assign::Edge { row: r, col: c, cost: distance / (terms * gate * gate) });
            }
        }
        in_arena_terms(rows, cols, assign::assign_sparse(rows.len(), cols.len(), &edges, 1.0))
    }

    /// A track's depth for association and the standard deviation of its
    /// depth innovation, `sqrt(P_d + R_d)` at the predicted depth.
    fn track_depth_innovation(&self, t: &Track) -> Option<(f64, f64)> {
        if self.config.depth == DepthMode::Off {
            return None;
        }
        let d = t.depth.as_ref()?;
        let depth = match self.config.depth {
            DepthMode::Raw => d.observed,
            _ => d.filter.depth(),
        };
        Some((depth, self.depth_filter().innovation_variance(&d.filter).sqrt()))
    }

    /// A Tracked track is updated (and confirmed); a Lost one is re-found.
    fn apply_matches(
        &self,
        arena: &mut Arena,
        detections: &[Detection],
        frame: u64,
        matches: &[(usize, usize)],
        activated: &mut Vec<usize>,
        refound: &mut Vec<usize>,
    ) {
        for &(i, j) in matches {
            arena.tracks[i].detection = detection_index(j);
            let was_tracked = arena.tracks[i].state == TrackState::Tracked;
            self.update_track(&mut arena.tracks[i], &detections[j], frame);
            if was_tracked { activated.push(i) } else { refound.push(i) }
        }
    }

    fn update_track(&self, t: &mut Track, d: &Detection, frame: u64) {
        let mut z = self.measurement(&d.bbox);
        if self.config.motion == MotionModel::Cylindrical {
            z[0] = lift(z[0], t.motion.mean[0]);
        }
        self.box_filter().update(&mut t.motion, &z);
        if let Some(depth) = d.depth {
            let dkf = self.depth_filter();
            match &mut t.depth {
                Some(known) => {
                    dkf.update(&mut known.filter, depth);
                    known.observed = depth;
                }
                None => t.depth = Some(TrackDepth { filter: dkf.initiate(depth), observed: depth }),
            }
        }
        if let Some(e) = d.embedding.as_deref().and_then(track::unit) {
            let alpha = self.config.embedding_momentum as f32;
            t.embedding = Some(match &t.embedding {
                // A mixture that cancels out keeps the new appearance.
                Some(old) => track::unit(
                    &old.iter().zip(e.iter()).map(|(o, n)| alpha * o + (1.0 - alpha) * n).collect::<Vec<_>>(),
                )
                .unwrap_or(e),
                None => e,
            });
        }
        t.state = TrackState::Tracked;
        t.is_activated = true;
        t.score = d.score;
        if d.class.is_some() {
            t.class = Compact::new(d.class);
        }
        t.last_frame = frame;
        t.hits = t.hits.saturating_add(1);
    }

    /// Leftover high detections with `s >= tau_new` start tracks. Each draws
    /// its ID now; only tracks of the stream's first frame are confirmed at once.
    fn start_new_tracks(
        &mut self,
        arena: &mut Arena,
        detections: &[Detection],
        leftover_high: &[usize],
        frame: u64,
        first_frame: bool,
        activated: &mut Vec<usize>,
    ) {
        let tau_new = self.config.tau_new();
        for &j in leftover_high {
            let d = &detections[j];
            if d.score < tau_new {
                continue;
            }
            let mut z = self.measurement(&d.bbox);
            z[0] = match self.config.motion {
                MotionModel::Cylindrical => wrap(z[0]),
                MotionModel::Planar => z[0],
            };
            let track = Track {
                id: self.next_id,
                motion: self.box_filter().initiate(&z),
                depth: d.depth.map(|q| TrackDepth { filter: self.depth_filter().initiate(q), observed: q }),
                embedding: d.embedding.as_deref().and_then(track::unit),
                state: TrackState::Tracked,
                is_activated: first_frame,
                score: d.score,
                class: Compact::new(d.class),
                start_frame: frame,
                last_frame: frame,
                hits: 1,
                first_removed_frame: Compact::NONE,
                detection: detection_index(j),
            };
            self.next_id += 1;
            activated.push(arena.tracks.len());
            arena.tracks.push(track);
        }
    }

    /// Lost tracks (as the list stood before this frame) past the buffer are
    /// marked removed.
    fn expire_lost(&self, arena: &mut Arena, frame: u64) {
        let buffer = self.config.lost_buffer(self.fps);
        for t in &mut arena.tracks[arena.tracked_before..arena.existing] {
            if t.state != TrackState::Tracked && frame - t.last_frame > buffer {
                t.mark_removed(frame);
            }
        }
    }

    /// ByteTrack's list algebra, by ID and in order:
    /// tracked = (old tracked still Tracked) + new + re-found;
    /// lost = (old lost not re-found) + newly lost, minus tracks removed in an
    /// earlier frame.
    fn rebuild_lists(
        &self,
        arena: &Arena,
        activated: &[usize],
        refound: &[usize],
        newly_lost: &[usize],
        frame: u64,
    ) -> (Vec<usize>, Vec<usize>) {
        let mut tracked: Vec<usize> = collect_within(
            arena.tracks.len(),
            (0..arena.tracked_before).filter(|&i| arena.tracks[i].state == TrackState::Tracked),
        );
        tracked.extend(activated.iter().copied().filter(|&i| i >= arena.existing));
        tracked.extend(refound.iter().copied());
        let removed_earlier = |i: usize| arena.tracks[i].first_removed_frame.get().is_some_and(|f| f < frame);
        let lost = collect_within(
            arena.existing - arena.tracked_before + newly_lost.len(),
            (arena.tracked_before..arena.existing)
                .filter(|&i| arena.tracks[i].state != TrackState::Tracked)
                .chain(newly_lost.iter().copied())
                .filter(|&i| !removed_earlier(i)),
        );
        (tracked, lost)
    }

    /// A Tracked and a Lost track that overlap almost completely: keep the
    /// one that lived longer; on a tie drop the Tracked one.
    fn suppress_duplicates(&self, arena: &Arena, tracked: Vec<usize>, lost: Vec<usize>) -> (Vec<usize>, Vec<usize>) {
        if tracked.is_empty() || lost.is_empty() {
            return (tracked, lost);
        }
        let model = self.cost_model();
        let rows: Vec<Party> = tracked.iter().map(|&i| self.track_party(&arena.tracks[i])).collect();
        let cols: Vec<Party> = lost.iter().map(|&i| self.track_party(&arena.tracks[i])).collect();
        let threshold = self.config.duplicate_threshold;
        let mut drop_tracked = HashSet::new();
        let mut drop_lost = HashSet::new();
        for e in model.feasible_edges(CostKind::OverlapOnly, &rows, &cols, threshold) {
            if e.cost >= threshold {
                continue;
            }
            let (p, q) = (&arena.tracks[tracked[e.row]], &arena.tracks[lost[e.col]]);
            if p.lived() > q.lived() {
                drop_lost.insert(e.col);
            } else {
                drop_tracked.insert(e.row);
            }
        }
        let keep = |list: Vec<usize>, dropped: &HashSet<usize>| {
            list.into_iter().enumerate().filter(|(k, _)| !dropped.contains(k)).map(|(_, i)| i).collect()
        };
        (keep(tracked, &drop_tracked), keep(lost, &drop_lost))
    }

    /// Puts the surviving tracks back, reports the confirmed tracks that left,
    /// and builds the output.
    fn finish(
        &mut self,
        arena: Arena,
        tracked: Vec<usize>,
        lost: Vec<usize>,
        frame: u64,
        joined_origin: Option<&[usize]>,
    ) -> StepOutput {
        let mut slots: Vec<Option<Track>> = arena.tracks.into_iter().map(Some).collect();
        self.tracked = tracked.iter().map(|&i| slots[i].take().expect("a track is in one list")).collect();
        // A joined seam box stands in for two of the caller's: name theirs.
        if let Some(origin) = joined_origin {
            for t in &mut self.tracked {
                if let Some(j) = t.detection.get() {
                    t.detection = detection_index(origin[usize::from(j)]);
                }
            }
        }
        self.lost = lost.iter().map(|&i| slots[i].take().expect("a track is in one list")).collect();
        let removed: Vec<u64> = slots.into_iter().flatten().filter(|t| t.is_activated).map(|t| t.id).collect();
        self.last_removed.clone_from(&removed);
        let tracks = collect_within(
            self.tracked.len(),
            self.tracked.iter().filter(|t| t.is_activated).map(|t| self.output(t, frame)),
        );
        StepOutput { frame, tracks, removed }
    }

    fn output(&self, t: &Track, frame: u64) -> TrackOutput {
        let m = &t.motion.mean;
        let k = self.frame.radians_per_pixel();
        let (theta, theta_velocity) = match self.config.motion {
            MotionModel::Cylindrical => (wrap(m[0]), m[4]),
            MotionModel::Planar => (wrap(self.frame.theta_of_x(m[0])), m[4] * k),
        };
        TrackOutput {
            id: t.id,
            bbox: self.track_box(t),
            theta,
            theta_velocity,
            y_center: m[1],
            aspect: m[2],
            height: m[3],
            y_center_velocity: m[5],
            aspect_velocity: m[6],
            height_velocity: m[7],
            depth: t.depth.as_ref().map(|d| d.filter.depth()),
            depth_velocity: t.depth.as_ref().map(|d| d.filter.velocity()),
            observed_depth: t.depth.as_ref().map(|d| d.observed),
            score: t.score,
            class: t.class.get(),
            state: t.state,
            age: frame - t.start_frame,
            hits: t.hits as u64,
            detection: t.detection.get().map(usize::from),
            map: None,
            fleet_id: 0,
        }
    }

    /// The box of a track's current mean (ByteTrack's `tlwh`).
    fn track_box(&self, t: &Track) -> BBox {
        let m = &t.motion.mean;
        let (h, w) = (m[3], m[2] * m[3]);
        let x_center = match self.config.motion {
            MotionModel::Cylindrical => self.frame.x_of_theta(m[0]),
            MotionModel::Planar => m[0],
        };
        BBox::new(x_center - w / 2.0, m[1] - h / 2.0, w, h)
    }

    /// `(x or theta, y_c, w / h, h)`.
    fn measurement(&self, b: &BBox) -> Vector4<f64> {
        let x = match self.config.motion {
            MotionModel::Cylindrical => self.frame.theta_of_x(b.x_center()),
            MotionModel::Planar => b.x_center(),
        };
        Vector4::new(x, b.y_center(), b.w / b.h, b.h)
    }

    fn track_party<'a>(&self, t: &'a Track) -> Party<'a> {
        let measure = self.measure();
        let b = self.track_box(t);
        let theta = match self.config.motion {
            MotionModel::Cylindrical => wrap(t.motion.mean[0]),
            MotionModel::Planar => wrap(self.frame.theta_of_x(t.motion.mean[0])),
        };
        let depth = match self.config.depth {
            DepthMode::Off => None,
            DepthMode::Raw => t.depth.as_ref().map(|d| d.observed),
            DepthMode::Dtm => t.depth.as_ref().map(|d| d.filter.depth()),
        };
        let depth_sd = match self.config.depth_gate {
            Some(_) => self.track_depth_innovation(t).map(|(_, sd)| sd),
            None => None,
        };
        Party {
            footprint: measure.footprint(&b),
            theta,
            depth,
            depth_sd,
            score: t.score,
            embedding: t.embedding.as_deref(),
        }
    }

    fn detection_party<'a>(&self, d: &'a Detection) -> Party<'a> {
        let measure = self.measure();
        Party {
            footprint: measure.footprint(&d.bbox),
            theta: wrap(self.frame.theta_of_x(d.bbox.x_center())),
            depth: if self.config.depth == DepthMode::Off { None } else { d.depth },
            depth_sd: None,
            score: d.score,
            embedding: d.embedding.as_deref(),
        }
    }

    fn measure(&self) -> OverlapMeasure {
        OverlapMeasure::new(self.config.overlap, self.config.iou_plus_one_pixel, self.frame)
    }

    fn cost_model(&self) -> CostModel {
        CostModel {
            measure: self.measure(),
            lambda_z: if self.config.depth == DepthMode::Off { 0.0 } else { self.config.lambda_z },
            lambda_theta: self.config.lambda_theta,
            lambda_a: self.config.lambda_a,
            depth_cost_scale: self.config.depth_cost_scale,
            depth_gate: self.config.depth_gate,
            fuse_score: self.config.fuse_score,
        }
    }

    fn box_filter(&self) -> BoxKalman {
        let k = match self.config.motion {
            MotionModel::Cylindrical => self.frame.radians_per_pixel(),
            MotionModel::Planar => 1.0,
        };
        BoxKalman::new(k, self.config.motion_q_scale, self.config.motion_r_scale)
    }

    fn depth_filter(&self) -> DepthKalman {
        DepthKalman::new(self.config.depth_q_scale, self.config.depth_r_scale)
    }
}
