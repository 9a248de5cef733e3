//! Running a scenario frame by frame, and writing it as a MOTChallenge tree.
//!
//! Every number that goes into a file is rounded when it is made (boxes to
//! 0.01 px, scores to 1e-4, depths to 1 mm, visibility to 1e-4, yaw to
//! 1e-12 rad), so a sequence held in memory and the same sequence read back
//! from its files are equal, value for value.

use super::camera::{CameraPose, Projection, project};
use super::detector::{Detector, Observation, RawDetection, Target};
use super::scenario::ScenarioConfig;
use super::world::{Look, Robot, World};
use cylindtrack_core::geometry::{BBox, ErpFrame};
use cylindtrack_core::tracker::Detection;
use cylindtrack_eval::{Error, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// People hidden behind others beyond this are not annotated: as in
/// panoramic datasets labelled frame by frame, a person nobody can see has
/// no box (MOT17 would keep an amodal one).
pub const MIN_ANNOTATED_VISIBILITY: f64 = 0.1;

/// One annotated person in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GtObject {
    pub id: u64,
    /// Clipped to the frame's rows; centre in `[0, W)`, so `x < 0` or
    /// `x + w > W` when the person stands on the seam.
    pub bbox: BBox,
    /// Fraction neither hidden by nearer people nor outside the frame.
    pub visibility: f64,
    /// Horizontal distance from the camera, metres (the true depth).
    pub range: f64,
    /// Longitude in the camera frame, `[-pi, pi)`.
    pub theta: f64,
    /// Ground-plane position in world coordinates (the robot's initial
    /// frame), metres.
    pub world: (f64, f64),
    /// What the monocular depth model says about this person's box this
    /// frame (detected or not): the depth-only diagnostic's observation.
    pub depth_observation: f64,
}

/// One detection and, for analysis only, whom it belongs to.
#[derive(Debug, Clone, PartialEq)]
pub struct SimDetection {
    pub detection: Detection,
    /// The person's GT id; `None` for a false positive.
    pub source: Option<u64>,
}

/// Something drawn in a rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub projection: Projection,
    /// `None` for clutter (drawn as a grey post).
    pub look: Option<Look>,
    /// The person's GT id (`None` for clutter): what follows a figure from
    /// frame to frame, for its motion blur.
    pub person: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SimFrame {
    /// 1-based.
    pub index: u64,
    pub pose: CameraPose,
    /// Camera yaw change since the previous frame, radians (0 in frame 1):
    /// what the robot's odometry reports, and what `ego.txt` holds.
    pub ego_yaw: f64,
    pub gt: Vec<GtObject>,
    pub detections: Vec<SimDetection>,
    pub figures: Vec<Figure>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SimSequence {
    /// `<scenario>-<seed>`.
    pub name: String,
    pub scenario: String,
    pub seed: u64,
    pub frame: ErpFrame,
    pub fps: f64,
    pub frames: Vec<SimFrame>,
}

/// Rounds to `1 / inverse` exactly as the decimal text would read back.
pub(crate) fn quantize(v: f64, inverse: f64) -> f64 {
    let q = (v * inverse).round() / inverse;
    if q == 0.0 { 0.0 } else { q }
}

pub(crate) fn quantize_box(b: &BBox) -> BBox {
    BBox::new(quantize(b.x, 100.0), quantize(b.y, 100.0), quantize(b.w, 100.0), quantize(b.h, 100.0))
}

/// A seed per purpose, so that changing one part of a scenario (the
/// detector, say) leaves the others' random draws untouched.
pub(crate) fn stream(seed: u64, scenario: &str, purpose: u64) -> ChaCha8Rng {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in scenario.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    let mut z = h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ purpose.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    ChaCha8Rng::seed_from_u64(z ^ (z >> 31))
}

/// A person's annotation in one frame, as the files round it; `None` when
/// nothing of them is in the frame's rows or they are hidden beyond
/// [`MIN_ANNOTATED_VISIBILITY`].
pub(crate) fn annotated(
    frame: &ErpFrame,
    id: u64,
    projection: &Projection,
    observation: &Observation,
    world: (f64, f64),
) -> Option<GtObject> {
    let bbox = projection.clipped_bbox(frame)?;
    (observation.visibility >= MIN_ANNOTATED_VISIBILITY).then(|| GtObject {
        id,
        bbox: quantize_box(&bbox),
        visibility: quantize(observation.visibility, 1e4),
        range: projection.range,
        theta: projection.theta,
        world,
        depth_observation: quantize(observation.depth, 1e3),
    })
}

/// The detector's boxes as the tracker takes them, rounded as the files are.
pub(crate) fn rounded_detections(raw: Vec<RawDetection>) -> Vec<SimDetection> {
    raw.into_iter()
        .map(|d| SimDetection {
            detection: Detection::new(quantize_box(&d.bbox), quantize(d.score, 1e4).clamp(1e-4, 1.0))
                .with_depth(quantize(d.depth, 1e3)),
            source: d.source,
        })
        .collect()
}

/// Runs `config` with `seed`. The same inputs give the same sequence.
pub fn simulate(config: &ScenarioConfig, seed: u64) -> Result<SimSequence> {
    if !(config.fps.is_finite() && config.fps > 0.0) {
        return Err(Error::invalid("fps", format!("must be a positive number, got {}", config.fps)));
    }
    let frame = ErpFrame::new(config.frame.width, config.frame.height)?;
    if config.frames == 0 {
        return Err(Error::invalid("frames", "must be at least 1"));
    }
    let mut world_rng = stream(seed, &config.name, 1);
    let mut robot_rng = stream(seed, &config.name, 2);
    let mut detector_rng = stream(seed, &config.name, 3);
    let mut robot = Robot::new(config.robot, &mut robot_rng);
    let mut world = World::new(config.population.clone(), PI, &mut world_rng);
    let mut detector = Detector::new(config.detector.clone(), frame);
    let dt = 1.0 / config.fps;
    let mut frames = Vec::with_capacity(config.frames as usize);
    let mut last_yaw = None;
    for index in 1..=config.frames {
        let t = (index - 1) as f64 * dt;
        if index > 1 {
            robot.step(dt, t, &mut robot_rng);
            world.step(dt, t, robot.yaw + PI, &mut world_rng);
        }
        let (bounce, pitch, roll, sway) = config.shake.at(t);
        let pose = CameraPose { height: config.camera_height + bounce, yaw: robot.yaw + sway, pitch, roll };
        let ego_yaw = last_yaw.map_or(0.0, |last| quantize(pose.yaw - last, 1e12));
        last_yaw = Some(pose.yaw);

        let mut targets: Vec<Target> = world
            .people
            .iter()
            .map(|p| Target::person(p.id, project(&frame, &pose, p.x, p.z, p.radius, p.height)))
            .collect();
        let people = targets.len();
        targets.extend(
            config.clutter.iter().map(|c| Target::clutter(project(&frame, &pose, c.x, c.z, 0.25, c.height), c.rate)),
        );
        let (observations, raw) = detector.observe(&targets, &mut detector_rng);
        let mut gt: Vec<GtObject> = world
            .people
            .iter()
            .enumerate()
            .filter_map(|(k, p)| annotated(&frame, p.id, &targets[k].projection, &observations[k], (p.x, p.z)))
            .collect();
        gt.sort_by_key(|g| g.id);
        let detections = rounded_detections(raw);
        let figures = world
            .people
            .iter()
            .enumerate()
            .map(|(k, p)| Figure { projection: targets[k].projection, look: Some(p.look), person: Some(p.id) })
            .chain(targets[people..].iter().map(|t| Figure { projection: t.projection, look: None, person: None }))
            .collect();
        frames.push(SimFrame { index, pose, ego_yaw, gt, detections, figures });
    }
    Ok(SimSequence {
        name: format!("{}-{seed}", config.name),
        scenario: config.name.clone(),
        seed,
        frame,
        fps: config.fps,
        frames,
    })
}

impl SimSequence {
    pub fn length(&self) -> u64 {
        self.frames.len() as u64
    }

    /// The detections of every frame, as the tracker takes them.
    pub fn detections(&self) -> Vec<Vec<Detection>> {
        self.frames.iter().map(|f| f.detections.iter().map(|d| d.detection.clone()).collect()).collect()
    }

    pub fn seqinfo(&self) -> String {
        format!(
            "[Sequence]\nname={}\nimDir=img1\nframeRate={}\nseqLength={}\nimWidth={}\nimHeight={}\nimExt=.jpg\n",
            self.name,
            self.fps,
            self.length(),
            self.frame.width,
            self.frame.height
        )
    }

    /// `frame,id,x,y,w,h,conf,class,visibility` with conf 1 and class 1
    /// (pedestrian), every annotated person, sorted by frame then id.
    pub fn gt_text(&self) -> String {
        let mut out = String::new();
        for f in &self.frames {
            for g in &f.gt {
                let b = &g.bbox;
                let _ = writeln!(
                    out,
                    "{},{},{:.2},{:.2},{:.2},{:.2},1,1,{:.4}",
                    f.index, g.id, b.x, b.y, b.w, b.h, g.visibility
                );
            }
        }
        out
    }

    /// 11 columns, depth last: `frame,-1,x,y,w,h,score,-1,-1,-1,depth`.
    pub fn det_text(&self) -> String {
        let mut out = String::new();
        for f in &self.frames {
            for d in &f.detections {
                let (b, det) = (&d.detection.bbox, &d.detection);
                let depth = det.depth.expect("simulated detections carry depth");
                let _ = writeln!(
                    out,
                    "{},-1,{:.2},{:.2},{:.2},{:.2},{:.4},-1,-1,-1,{:.3}",
                    f.index, b.x, b.y, b.w, b.h, det.score, depth
                );
            }
        }
        out
    }

    /// `frame,id,range_metres` for every GT row: the true depth, which the
    /// MOT format has no column for (the reference detector learns it).
    pub fn gt_range_text(&self) -> String {
        let mut out = String::new();
        for f in &self.frames {
            for g in &f.gt {
                let _ = writeln!(out, "{},{},{:.3}", f.index, g.id, g.range);
            }
        }
        out
    }

    /// `frame,yaw_change_radians` for every frame.
    pub fn ego_text(&self) -> String {
        let mut out = String::new();
        for f in &self.frames {
            let _ = writeln!(out, "{},{:.12}", f.index, f.ego_yaw);
        }
        out
    }

    /// Writes `<root>/<name>/{seqinfo.ini, gt/gt.txt, gt/range.txt, det/det.txt, ego.txt}`
    /// and returns the sequence directory.
    pub fn write_tree(&self, root: &Path) -> Result<PathBuf> {
        let dir = root.join(&self.name);
        cylindtrack_eval::io::write_atomically(&dir.join("seqinfo.ini"), self.seqinfo())?;
        cylindtrack_eval::io::write_atomically(&dir.join("gt").join("gt.txt"), self.gt_text())?;
        cylindtrack_eval::io::write_atomically(&dir.join("gt").join("range.txt"), self.gt_range_text())?;
        cylindtrack_eval::io::write_atomically(&dir.join("det").join("det.txt"), self.det_text())?;
        cylindtrack_eval::io::write_atomically(&dir.join("ego.txt"), self.ego_text())?;
        Ok(dir)
    }

    /// The ground truth as the evaluator reads it from `gt.txt`.
    pub fn gt_rows(&self) -> Vec<cylindtrack_eval::mot::GtRow> {
        let mut line = 0;
        self.frames
            .iter()
            .flat_map(|f| f.gt.iter().map(move |g| (f.index, g)))
            .map(|(frame, g)| {
                line += 1;
                cylindtrack_eval::mot::GtRow {
                    line,
                    frame,
                    id: g.id,
                    bbox: g.bbox,
                    conf: 1.0,
                    class: Some(1.0),
                    visibility: Some(g.visibility),
                }
            })
            .collect()
    }
}
