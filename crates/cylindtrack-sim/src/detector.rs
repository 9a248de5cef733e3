//! A synthetic person detector with the failure modes of a real one on
//! panoramic video: who is hidden depends on depth order, occluded people
//! are missed or come back with low scores and loose boxes, some boxes are
//! not people at all, monocular depth drifts with a per-frame scale and
//! temporally correlated noise, and a detector that does not pad its input
//! across the seam sees a person standing on it as two truncated people.

use super::camera::Projection;
use cylindtrack_core::geometry::{BBox, ErpFrame, wrap};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use std::collections::BTreeMap;
use std::f64::consts::TAU;

/// Monocular depth noise (relative to the range).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthNoise {
    /// One scale factor for the whole frame, `exp(N(0, sd))`.
    pub frame_scale_sd: f64,
    /// Per person, AR(1) with this stationary standard deviation...
    pub correlated_sd: f64,
    /// ...and this frame-to-frame correlation.
    pub correlated_rho: f64,
    /// Independent per observation.
    pub white_sd: f64,
    /// An occluded person's depth is pulled towards its occluder's by this
    /// much times the hidden fraction (a mask median over mixed pixels).
    pub occluder_bleed: f64,
}

impl Default for DepthNoise {
    fn default() -> Self {
        Self { frame_scale_sd: 0.05, correlated_sd: 0.06, correlated_rho: 0.95, white_sd: 0.03, occluder_bleed: 0.6 }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    /// Circular padding at the seam (one box for a person on the seam);
    /// without it the person comes out as two truncated boxes.
    pub seam_padding: bool,
    /// Misses that have nothing to do with occlusion (blur, pose).
    pub miss_rate: f64,
    /// Visibility below which a person is never found, and above which
    /// occlusion no longer lowers the chance of finding them.
    pub visibility_floor: f64,
    pub visibility_full: f64,
    /// Mean score `floor + gain * visibility^1.5`, less up to 0.3 for boxes
    /// shorter than 90 px; plus a per-person AR(1) term and white noise.
    pub score_floor: f64,
    pub score_gain: f64,
    pub score_correlated_sd: f64,
    pub score_white_sd: f64,
    /// Box noise as a fraction of the box size (grows under occlusion).
    pub box_jitter: f64,
    /// Mean count of spurious boxes per frame.
    pub false_positives: f64,
    pub depth: DepthNoise,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            seam_padding: true,
            miss_rate: 0.03,
            visibility_floor: 0.08,
            visibility_full: 0.5,
            score_floor: 0.30,
            score_gain: 0.62,
            score_correlated_sd: 0.09,
            score_white_sd: 0.05,
            box_jitter: 0.03,
            false_positives: 0.5,
            depth: DepthNoise::default(),
        }
    }
}

/// One thing the camera sees this frame: a person or a static look-alike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Person id (ground truth); clutter has `None`.
    pub id: Option<u64>,
    pub projection: Projection,
    /// For clutter: the chance per frame that the detector takes it for a
    /// person.
    pub clutter_rate: Option<f64>,
}

impl Target {
    pub fn person(id: u64, projection: Projection) -> Self {
        Self { id: Some(id), projection, clutter_rate: None }
    }

    pub fn clutter(projection: Projection, rate: f64) -> Self {
        Self { id: None, projection, clutter_rate: Some(rate) }
    }
}

/// What the detector reports about one target, before the seam split.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Fraction of the target's box that is neither hidden by someone
    /// nearer nor outside the frame.
    pub visibility: f64,
    /// Monocular depth for the target's box, whether or not it is detected
    /// (what a depth model pooled over the target's mask would give).
    pub depth: f64,
}

/// A detection and where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct RawDetection {
    pub bbox: BBox,
    pub score: f64,
    pub depth: f64,
    /// The person it belongs to; `None` for false positives.
    pub source: Option<u64>,
}

#[derive(Debug, Clone, Default)]
struct Noise {
    score: f64,
    boxes: [f64; 4],
    depth: f64,
}

pub struct Detector {
    config: DetectorConfig,
    frame: ErpFrame,
    /// Per-target AR(1) states, by person id (clutter by a negative key).
    noise: BTreeMap<i64, Noise>,
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Samples per box side when measuring visibility.
const COLUMNS: usize = 12;
const ROWS: usize = 20;

/// Visibility of each target and the nearer target hiding most of it.
/// Nearer means smaller range: depth order decides who hides whom.
pub fn visibility(frame: &ErpFrame, targets: &[Target]) -> Vec<(f64, Option<usize>)> {
    targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let p = &t.projection;
            let occluders: Vec<usize> = (0..targets.len())
                .filter(|&j| {
                    let q = &targets[j].projection;
                    j != i
                        && q.range < p.range
                        && wrap(q.theta - p.theta).abs() <= q.half_width + p.half_width
                        && q.y_top <= p.y_bottom
                        && q.y_bottom >= p.y_top
                })
                .collect();
            let mut hidden_by = vec![0usize; occluders.len()];
            let mut visible = 0usize;
            for c in 0..COLUMNS {
                let theta = p.theta - p.half_width + (c as f64 + 0.5) / COLUMNS as f64 * 2.0 * p.half_width;
                for r in 0..ROWS {
                    let y = p.y_top + (r as f64 + 0.5) / ROWS as f64 * (p.y_bottom - p.y_top);
                    if !(0.0..frame.height).contains(&y) {
                        continue;
                    }
                    match occluders.iter().position(|&j| targets[j].projection.contains(theta, y)) {
                        Some(k) => hidden_by[k] += 1,
                        None => visible += 1,
                    }
                }
            }
            let main =
                (0..occluders.len()).filter(|&k| hidden_by[k] > 0).max_by_key(|&k| (hidden_by[k], usize::MAX - k));
            (visible as f64 / (COLUMNS * ROWS) as f64, main.map(|k| occluders[k]))
        })
        .collect()
}

impl Detector {
    pub fn new(config: DetectorConfig, frame: ErpFrame) -> Self {
        Self { config, frame, noise: BTreeMap::new() }
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    fn key(t: &Target, index: usize) -> i64 {
        t.id.map_or(-(index as i64) - 1, |id| id as i64)
    }

    /// One frame: every target's visibility and depth observation, and the
    /// detections sorted by score (highest first, as a DETR-style detector
    /// emits them).
    pub fn observe(&mut self, targets: &[Target], rng: &mut ChaCha8Rng) -> (Vec<Observation>, Vec<RawDetection>) {
        let normal = Normal::new(0.0, 1.0).expect("unit normal");
        let c = self.config.clone();
        let vis = visibility(&self.frame, targets);
        let scale = (c.depth.frame_scale_sd * normal.sample(rng)).exp();
        let mut observations = Vec::with_capacity(targets.len());
        let mut detections = Vec::new();
        let live: Vec<i64> = targets.iter().enumerate().map(|(i, t)| Self::key(t, i)).collect();
        self.noise.retain(|k, _| live.contains(k));
        for (i, t) in targets.iter().enumerate() {
            let p = &t.projection;
            let (visible, occluder) = vis[i];
            let n = self.noise.entry(live[i]).or_insert_with(|| Noise {
                score: normal.sample(rng),
                boxes: [normal.sample(rng), normal.sample(rng), normal.sample(rng), normal.sample(rng)],
                depth: normal.sample(rng),
            });
            let ar = |state: &mut f64, rho: f64, rng: &mut ChaCha8Rng| {
                *state = rho * *state + (1.0 - rho * rho).sqrt() * normal.sample(rng);
            };
            ar(&mut n.score, 0.9, rng);
            for b in &mut n.boxes {
                ar(b, 0.7, rng);
            }
            ar(&mut n.depth, c.depth.correlated_rho, rng);
            let seen_range = match occluder {
                Some(j) => {
                    let m = c.depth.occluder_bleed * (1.0 - visible);
                    p.range * (1.0 - m) + targets[j].projection.range * m
                }
                None => p.range,
            };
            let depth = (seen_range
                * scale
                * (1.0 + c.depth.correlated_sd * n.depth)
                * (1.0 + c.depth.white_sd * normal.sample(rng)))
            .max(0.1);
            observations.push(Observation { visibility: visible, depth });

            let Some(full) = p.clipped_bbox(&self.frame) else { continue };
            // far people (short boxes) are found less often and less surely
            let small = ((90.0 - full.h) / 60.0).clamp(0.0, 1.0);
            let p_detect = match t.clutter_rate {
                Some(rate) => rate * smoothstep(c.visibility_floor, c.visibility_full, visible),
                None => {
                    (1.0 - c.miss_rate)
                        * smoothstep(c.visibility_floor, c.visibility_full, visible)
                        * (1.0 - 0.3 * small * small)
                }
            };
            if !rng.random_bool(p_detect.clamp(0.0, 1.0)) {
                continue;
            }
            // Look-alikes score like half-seen people: mostly in the low band.
            let mean = match t.clutter_rate {
                Some(_) => 0.45,
                None => c.score_floor + c.score_gain * visible.powf(1.5) - 0.3 * small,
            };
            let score =
                (mean + c.score_correlated_sd * n.score + c.score_white_sd * normal.sample(rng)).clamp(0.02, 0.99);
            let sigma = c.box_jitter * (1.0 + 1.5 * (1.0 - visible));
            let jitter = |k: usize, rng: &mut ChaCha8Rng| sigma * (0.6 * n.boxes[k] + 0.8 * normal.sample(rng));
            let w = full.w * jitter(2, rng).exp();
            let h = full.h * jitter(3, rng).exp();
            let xc = (full.x_center() + jitter(0, rng) * full.w).rem_euclid(self.frame.width);
            let yc = full.y_center() + jitter(1, rng) * full.h;
            let top = (yc - h / 2.0).max(0.0);
            let bottom = (yc + h / 2.0).min(self.frame.height);
            if bottom - top < 2.0 {
                continue;
            }
            let bbox = BBox::new(xc - w / 2.0, top, w.min(self.frame.width), bottom - top);
            let det = RawDetection { bbox, score, depth, source: t.id };
            if !c.seam_padding && bbox.straddles_seam(&self.frame) {
                detections.extend(self.split_at_seam(&det, rng));
            } else {
                detections.push(det);
            }
        }
        detections.extend(self.false_positives(rng, scale));
        detections.sort_by(|a, b| b.score.total_cmp(&a.score));
        (observations, detections)
    }

    /// Without padding, a convolutional detector sees each side of the seam
    /// as an image edge: two truncated people, each scored by how much of a
    /// person it shows.
    fn split_at_seam(&self, det: &RawDetection, rng: &mut ChaCha8Rng) -> Vec<RawDetection> {
        let normal = Normal::new(0.0, 1.0).expect("unit normal");
        det.bbox
            .pieces_in_frame(&self.frame)
            .into_iter()
            .filter_map(|piece| {
                let fraction = piece.w / det.bbox.w;
                if !rng.random_bool(smoothstep(0.08, 0.35, fraction)) {
                    return None;
                }
                let score = (det.score * (0.55 + 0.45 * fraction) + 0.03 * normal.sample(rng)).clamp(0.02, 0.99);
                let depth = (det.depth * (1.0 + 0.02 * normal.sample(rng))).max(0.1);
                Some(RawDetection { bbox: piece, score, depth, source: det.source })
            })
            .collect()
    }

    /// Spurious boxes: person-sized, anywhere, mostly with low scores.
    fn false_positives(&self, rng: &mut ChaCha8Rng, scale: f64) -> Vec<RawDetection> {
        if self.config.false_positives <= 0.0 {
            return Vec::new();
        }
        let count = Poisson::new(self.config.false_positives).expect("positive rate").sample(rng) as usize;
        let ppr = self.frame.width / TAU;
        (0..count)
            .filter_map(|_| {
                let range: f64 = rng.random_range(1.5..9.0);
                let height: f64 = rng.random_range(0.8..1.9);
                let w = 2.0 * (0.25 / range).asin() * ppr * rng.random_range(0.6..1.4);
                let top = self.frame.height / 2.0 - (height - 0.55).atan2(range) * ppr;
                let bottom = (self.frame.height / 2.0 + 0.55f64.atan2(range) * ppr).min(self.frame.height);
                let xc = rng.random_range(0.0..self.frame.width);
                let u: f64 = rng.random();
                let score = 0.05 + 0.75 * u * u;
                let bbox = BBox::new(xc - w / 2.0, top.max(0.0), w, bottom - top.max(0.0));
                let depth = range * scale * rng.random_range(0.9..1.1);
                (bbox.h >= 2.0).then_some(RawDetection { bbox, score, depth, source: None })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{CameraPose, project};

    #[test]
    fn the_nearer_person_hides_the_farther_one_not_the_reverse() {
        let f = ErpFrame::new(2048.0, 480.0).unwrap();
        let pose = CameraPose { height: 0.6, yaw: 0.0, pitch: 0.0, roll: 0.0 };
        let near = Target::person(1, project(&f, &pose, 0.0, 2.0, 0.25, 1.7));
        let far = Target::person(2, project(&f, &pose, 0.05, 6.0, 0.25, 1.7));
        let v = visibility(&f, &[far, near]);
        assert!(v[0].0 < 0.2, "far person mostly hidden: {:?}", v[0]);
        assert_eq!(v[0].1, Some(1));
        assert_eq!(v[1], (1.0, None));
    }
}
