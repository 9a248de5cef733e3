//! `cylindtrack render`: pictures of what the tracker does on one
//! sequence.
//!
//! - `spacetime.png`: longitude (-180..180 degrees, the seam at both
//!   edges) against frame, one colour per track ID, ground truth faint
//!   underneath, ID switches marked; one panel per preset, side by side.
//! - `topdown.png`: the first preset's tracks lifted to the ground plane
//!   (docs/method.md §8: `X = r sin theta`, `Z = r cos theta`, r the filtered depth)
//!   around the robot, rotated by the accumulated ego yaw into the frame
//!   the robot started in; ground-truth positions faint underneath when
//!   the sequence is simulated in-process (`--scenario`).
//! - `frame-<N>.png`: a frame with the first preset's boxes and IDs; a box
//!   on the seam is drawn on both edges. Needs frames: `--scenario`
//!   renders them, `--sequence` reads `<seq>/img1/<N:06>.jpg`.
//!
//! The sequence is either a MOTChallenge folder (`--sequence`, as
//! `simulate` writes it) or a scenario simulated on the spot (`--scenario`
//! with `--seed`, the same sequence `simulate` would write).

pub mod plots;

use crate::eval::mot::{GtRow, read_gt};
use crate::eval::{self, EvalOptions, Metrics};
use crate::geometry::ErpFrame;
use crate::io::{self, FrameDetections};
use crate::sim::SimSequence;
use crate::tracker::{StepOutput, Tracker, TrackerConfig};
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What the pictures are drawn from.
pub struct SequenceView {
    pub name: String,
    pub frame: ErpFrame,
    pub fps: f64,
    pub length: u64,
    pub gt: Vec<GtRow>,
    /// `(frame, id, x, z)` world ground positions, when simulated here.
    pub gt_world: Option<Vec<(u64, u64, f64, f64)>>,
    pub detections: FrameDetections,
    pub ego: BTreeMap<u64, f64>,
    /// Where frames come from.
    pub images: Images,
}

pub enum Images {
    None,
    Folder(PathBuf),
    Simulated(Box<SimSequence>),
}

impl SequenceView {
    pub fn from_simulation(sequence: SimSequence) -> Self {
        let mut detections = FrameDetections::new();
        for f in &sequence.frames {
            detections.insert(f.index, f.detections.iter().map(|d| d.detection.clone()).collect());
        }
        let gt_world = sequence
            .frames
            .iter()
            .flat_map(|f| f.gt.iter().map(move |g| (f.index, g.id, g.world.0, g.world.1)))
            .collect();
        Self {
            name: sequence.name.clone(),
            frame: sequence.frame,
            fps: sequence.fps,
            length: sequence.length(),
            gt: sequence.gt_rows(),
            gt_world: Some(gt_world),
            detections,
            ego: sequence.frames.iter().map(|f| (f.index, f.ego_yaw)).collect(),
            images: Images::Simulated(Box::new(sequence)),
        }
    }

    /// Reads `<dir>/seqinfo.ini`, `gt/gt.txt`, `det/det.txt`, and
    /// `ego.txt` and `img1/` where present.
    pub fn from_folder(dir: &Path) -> Result<Self> {
        let info = io::read_seqinfo(&dir.join("seqinfo.ini"))?;
        let frame = ErpFrame::new(info.width, info.height)?;
        let gt = read_gt(&dir.join("gt").join("gt.txt"))?;
        let detections = io::read_detections(&dir.join("det").join("det.txt"), &frame)?;
        let ego_path = dir.join("ego.txt");
        let ego = if ego_path.is_file() { io::read_ego(&ego_path)? } else { BTreeMap::new() };
        let last = gt.iter().map(|r| r.frame).chain(detections.keys().copied()).max().unwrap_or(0);
        let img = dir.join("img1");
        Ok(Self {
            name: info.name,
            frame,
            fps: info.fps,
            length: info.length.unwrap_or(last).max(last),
            gt,
            gt_world: None,
            detections,
            ego,
            images: if img.is_dir() { Images::Folder(img) } else { Images::None },
        })
    }

    /// The picture of frame `index`, if there is one.
    fn image(&self, index: u64) -> Result<Option<image::RgbImage>> {
        match &self.images {
            Images::None => Ok(None),
            Images::Simulated(seq) => {
                Ok(seq.frames.get(index as usize - 1).map(|f| crate::sim::raster::render_frame(&seq.frame, f)))
            }
            Images::Folder(dir) => {
                let path = dir.join(format!("{index:06}.jpg"));
                if !path.is_file() {
                    return Ok(None);
                }
                let img =
                    image::open(&path).map_err(|e| Error::Internal(format!("cannot read {}: {e}", path.display())))?;
                Ok(Some(img.to_rgb8()))
            }
        }
    }
}

/// One preset's run over the sequence.
pub struct TrackerRun {
    pub preset: String,
    pub steps: Vec<StepOutput>,
    pub metrics: Metrics,
}

/// Runs a preset over every frame and scores it (planar IoU, as `eval`).
pub fn run_preset(view: &SequenceView, preset: &str) -> Result<TrackerRun> {
    let config = TrackerConfig::named(preset)?;
    let mut tracker = Tracker::new(config, view.frame, view.fps)?;
    let empty = Vec::new();
    let mut steps = Vec::with_capacity(view.length as usize);
    let mut text = String::new();
    for f in 1..=view.length {
        let step = tracker.step(f, view.detections.get(&f).unwrap_or(&empty), view.ego.get(&f).copied())?;
        io::format_tracks(&mut text, &step);
        steps.push(step);
    }
    let tracks = text
        .lines()
        .enumerate()
        .map(|(k, l)| {
            let c: Vec<f64> = l.split(',').map(|v| v.parse().expect("our own output parses")).collect();
            crate::eval::mot::TrackRow {
                line: k + 1,
                frame: c[0] as u64,
                id: c[1] as u64,
                bbox: crate::geometry::BBox::new(c[2], c[3], c[4], c[5]),
                conf: Some(c[6]),
                class: Some(c[7]),
            }
        })
        .collect();
    let raw = eval::mot::RawSequence {
        name: view.name.clone(),
        frame: view.frame,
        length: view.length,
        gt_path: PathBuf::from("gt.txt"),
        tracks_path: PathBuf::from(format!("{preset}.txt")),
        gt: view.gt.clone(),
        tracks,
    };
    let metrics = eval::evaluate_raw(&raw, &EvalOptions::default())?;
    Ok(TrackerRun { preset: preset.to_string(), steps, metrics })
}

/// What `render` was asked.
#[derive(clap::Args, Debug, Clone)]
pub struct RenderArgs {
    /// A MOTChallenge sequence folder (as `simulate` writes it)...
    #[arg(long, conflicts_with = "scenario")]
    pub sequence: Option<PathBuf>,
    /// ...or a scenario to simulate on the spot (seam, crowd, turning, mixed).
    #[arg(long)]
    pub scenario: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Presets side by side in the space-time plot; the first also draws the other pictures.
    #[arg(long, value_delimiter = ',', default_value = "gated,cylindtrack,bytetrack")]
    pub presets: Vec<String>,
    /// Frame for the boxes picture (default: the first with a box on the seam).
    #[arg(long)]
    pub frame: Option<u64>,
    /// Also draw the boxes frame as each faulty camera of the degraded-sensor
    /// suite delivers it (`degraded-<condition>.png`, and
    /// `degraded-all.png` with every condition at once); needs --scenario.
    #[arg(long)]
    pub degradations: bool,
    #[arg(long)]
    pub out: PathBuf,
}

/// Draws every picture the inputs allow; returns the files written.
pub fn run(args: &RenderArgs) -> Result<Vec<PathBuf>> {
    let view = match (&args.sequence, &args.scenario) {
        (Some(dir), None) => SequenceView::from_folder(dir)?,
        (None, Some(name)) => {
            let sequence = crate::commands::simulate::SimulateArgs::new(name, args.seed).sequence()?;
            SequenceView::from_simulation(sequence)
        }
        _ => return Err(Error::invalid("--sequence/--scenario", "give exactly one of them")),
    };
    if args.presets.is_empty() {
        return Err(Error::invalid("--presets", "name at least one preset"));
    }
    let runs = args.presets.iter().map(|p| run_preset(&view, p)).collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
    let mut written = Vec::new();
    let path = args.out.join("spacetime.png");
    plots::spacetime(&view, &runs, &path)?;
    written.push(path);
    let path = args.out.join("topdown.png");
    plots::topdown(&view, &runs[0], &path)?;
    written.push(path);
    if let Some(index) = args.frame {
        if !(1..=view.length).contains(&index) {
            return Err(Error::invalid("--frame", format!("{index} is not a frame of 1..={}", view.length)));
        }
        let img = view.image(index)?.ok_or_else(|| {
            Error::invalid("--frame", "the sequence has no frames to draw on (simulate it with --render)")
        })?;
        let path = args.out.join(format!("frame-{index}.png"));
        plots::frame_with_boxes(&view, &runs[0], index, img, &path)?;
        written.push(path);
    } else {
        // the first box on the seam after the first second, else the middle
        let on_seam = |s: &&StepOutput| s.tracks.iter().any(|t| t.bbox.straddles_seam(&view.frame));
        let skip = view.fps.round() as usize;
        let index = runs[0].steps.iter().skip(skip).find(on_seam).map_or(view.length.div_ceil(2), |s| s.frame);
        if let Some(img) = view.image(index)? {
            let path = args.out.join(format!("frame-{index}.png"));
            plots::frame_with_boxes(&view, &runs[0], index, img, &path)?;
            written.push(path);
        }
    }
    if args.degradations {
        let Images::Simulated(sequence) = &view.images else {
            return Err(Error::invalid("--degradations", "needs --scenario: the suite renders the scene anew"));
        };
        let index = args.frame.unwrap_or(view.length.div_ceil(2));
        written.extend(degraded_pictures(sequence, index, args.seed, &args.out)?);
    }
    Ok(written)
}

/// One picture per condition of the degraded-sensor suite, and one with all
/// of them: frame `index`, or the first frame from there on that shows the
/// condition (someone covered; for `drop`, a frame dropped, drawn black:
/// nothing arrived).
fn degraded_pictures(sequence: &SimSequence, index: u64, seed: u64, out: &Path) -> Result<Vec<PathBuf>> {
    use crate::sim::degrade::{Condition, Degradations, plan, render_degraded};
    let suite_of = |conditions: &[Condition]| Degradations { conditions: conditions.iter().copied().collect(), seed };
    let mut suites: Vec<(&str, Degradations)> = Condition::ALL.iter().map(|c| (c.name(), suite_of(&[*c]))).collect();
    suites.push(("all", suite_of(&Condition::ALL)));
    let mut written = Vec::new();
    for (name, suite) in suites {
        let effects = plan(sequence, &suite);
        // `drop` alone shows a dropped frame; every other picture a delivered one.
        let only_drop = suite.conditions.len() == 1 && suite.has(Condition::Drop);
        let wanted = |e: &&crate::sim::degrade::FrameEffects| {
            e.index >= index && (!suite.has(Condition::Occlusion) || !e.occluders.is_empty()) && e.dropped == only_drop
        };
        let Some(e) = effects.iter().find(wanted).or_else(|| effects.get(index as usize - 1)) else { continue };
        let f = &sequence.frames[e.index as usize - 1];
        let img = match render_degraded(&sequence.frame, f, e, &sequence.name, &suite)? {
            Some(img) => img,
            None => image::RgbImage::new(sequence.frame.width as u32, sequence.frame.height as u32),
        };
        let path = out.join(format!("degraded-{name}.png"));
        img.save(&path).map_err(|err| Error::Internal(format!("cannot write {}: {err}", path.display())))?;
        written.push(path);
    }
    Ok(written)
}
