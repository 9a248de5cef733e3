//! `cylindtrack bench map`: how far the map-frame positions of tracks are
//! from where the simulator put the people, with simulated detections and
//! with the reference detector on rendered frames.
//!
//! The simulator's world is the robot's initial frame (`x` right, `z`
//! forward, yaw clockwise; `sim::world`). It is placed in a map at an
//! arbitrary origin and heading, so that the check covers the rotation and
//! translation of the map transform too: the robot's map pose each frame is
//! the placement composed with the simulator's camera yaw, and each
//! person's reference map position is the placement of their world
//! position. Tracks are matched to people by overlap (HPV-IoU at least 0.5
//! with the person's box of that frame), independently of the tracker's ids.

use crate::detector::{self, Engine, EngineOptions, ModelSpec};
use crate::geometry::{Overlap, OverlapMeasure};
use crate::map::{CameraInMap, Mounting, Pose};
use crate::sim::SimSequence;
use crate::tracker::{Detection, TrackState, Tracker, TrackerConfig};
use crate::{Error, Result};
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;

/// Where the simulator's world sits in the map: its origin and the map
/// direction of its `+z` axis.
pub const PLACEMENT: (f64, f64, f64) = (12.0, -4.0, 0.6);

/// A simulator world point `(x, z)` in the map.
pub fn world_to_map(x: f64, z: f64) -> (f64, f64) {
    let (ox, oy, alpha) = PLACEMENT;
    let (s, c) = alpha.sin_cos();
    (ox + z * c + x * s, oy + z * s - x * c)
}

/// The robot's map pose for a simulator camera yaw (clockwise from `+z`).
pub fn pose_of(camera_yaw: f64) -> Pose {
    let (ox, oy, alpha) = PLACEMENT;
    Pose { x: ox, y: oy, yaw: alpha - camera_yaw }
}

#[derive(Debug, Clone, Serialize)]
pub struct MapErrorRow {
    pub source: String,
    pub scenario: String,
    pub frames: u64,
    /// Track-frames matched to a person.
    pub matched: usize,
    pub median_m: f64,
    pub p90_m: f64,
    pub mean_m: f64,
    /// The same people's median range: the error as a share of it.
    pub median_range_m: f64,
    pub median_relative: f64,
}

/// Every matched track-frame's map error (metres) and the person's range.
pub fn map_errors(seq: &SimSequence, detections: &[Vec<Detection>], preset: &str) -> Result<Vec<(f64, f64)>> {
    let mut tracker = Tracker::new(TrackerConfig::named(preset)?, seq.frame, seq.fps)?;
    let measure = OverlapMeasure::new(Overlap::Hpv, false, seq.frame);
    let mounting = Mounting::default();
    let mut previous: Option<CameraInMap> = None;
    let mut out = Vec::new();
    for (frame, dets) in seq.frames.iter().zip(detections) {
        let camera = CameraInMap::new(frame.index, pose_of(frame.pose.yaw), &mounting, previous.as_ref(), seq.fps);
        let ego = camera.ego_yaw_since(previous.as_ref());
        let mut step = tracker.step(frame.index, dets, ego)?;
        camera.place_all(&mut step, seq.fps);
        previous = Some(camera);
        for t in step.tracks.iter().filter(|t| t.state == TrackState::Tracked) {
            let Some(m) = t.map else { continue };
            let best = frame
                .gt
                .iter()
                .map(|g| (measure.iou(&t.bbox, &g.bbox), g))
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .filter(|(iou, _)| *iou >= 0.5);
            if let Some((_, g)) = best {
                let (x, y) = world_to_map(g.world.0, g.world.1);
                out.push(((m.x - x).hypot(m.y - y), g.range));
            }
        }
    }
    Ok(out)
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

pub fn summarize(source: &str, seq: &SimSequence, errors: &[(f64, f64)]) -> MapErrorRow {
    let mut e: Vec<f64> = errors.iter().map(|p| p.0).collect();
    let mut r: Vec<f64> = errors.iter().map(|p| p.1).collect();
    let mut rel: Vec<f64> = errors.iter().map(|p| p.0 / p.1).collect();
    for v in [&mut e, &mut r, &mut rel] {
        v.sort_by(f64::total_cmp);
    }
    MapErrorRow {
        source: source.into(),
        scenario: seq.scenario.clone(),
        frames: seq.length(),
        matched: e.len(),
        median_m: quantile(&e, 0.5),
        p90_m: quantile(&e, 0.9),
        mean_m: e.iter().sum::<f64>() / e.len().max(1) as f64,
        median_range_m: quantile(&r, 0.5),
        median_relative: quantile(&rel, 0.5),
    }
}

/// The reference detector's detections on the rendered frames.
pub fn detected(model: &Path, seq: &SimSequence) -> Result<Vec<Vec<Detection>>> {
    let spec = Arc::new(ModelSpec::load(model, None)?);
    let options = EngineOptions::default();
    let runtime = detector::runtime::load(None, options.provider)?;
    let mut engine = Engine::load(&runtime, model, spec, &options)?;
    let mut out = Vec::with_capacity(seq.frames.len());
    for chunk in seq.frames.chunks(8) {
        let frames = chunk
            .iter()
            .map(|f| {
                let p = crate::sim::raster::render_frame(&seq.frame, f);
                detector::RgbFrame::new(p.width() as usize, p.height() as usize, p.into_raw())
            })
            .collect::<detector::Result<Vec<_>>>()?;
        out.extend(engine.detect(&frames)?);
    }
    Ok(out)
}

pub struct MapBenchArgs {
    pub scenarios: Vec<String>,
    pub seed: u64,
    pub frames: u64,
    pub preset: String,
    /// The reference detector; `None` skips the rendered rows.
    pub model: Option<std::path::PathBuf>,
}

pub fn run(args: &MapBenchArgs) -> Result<Vec<MapErrorRow>> {
    if args.scenarios.is_empty() {
        return Err(Error::invalid("--scenarios", "name at least one scenario"));
    }
    let mut rows = Vec::new();
    for scenario in &args.scenarios {
        let mut sim = crate::commands::simulate::SimulateArgs::new(scenario, args.seed);
        sim.frames = Some(args.frames);
        let seq = sim.sequence()?;
        let errors = map_errors(&seq, &seq.detections(), &args.preset)?;
        rows.push(summarize("simulated detections", &seq, &errors));
        if let Some(model) = &args.model {
            let errors = map_errors(&seq, &detected(model, &seq)?, &args.preset)?;
            rows.push(summarize("reference detector", &seq, &errors));
        }
    }
    Ok(rows)
}

pub fn markdown(args: &MapBenchArgs, rows: &[MapErrorRow]) -> String {
    let mut out = format!(
        "# Map-frame positions against the simulator's\n\n`cylindtrack bench map --scenarios {} --seed {} --frames {} --preset {}`\n\n\
         | source | scenario | matched track-frames | median error (m) | p90 (m) | mean (m) | median range (m) | median error / range |\n\
         |---|---|---:|---:|---:|---:|---:|---:|\n",
        args.scenarios.join(","),
        args.seed,
        args.frames,
        args.preset
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.2} | {:.3} |\n",
            r.source, r.scenario, r.matched, r.median_m, r.p90_m, r.mean_m, r.median_range_m, r.median_relative
        ));
    }
    out
}
