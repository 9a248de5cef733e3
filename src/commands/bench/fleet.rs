//! `cylindtrack bench fleet`: fleet identity on multi-robot scenes, the
//! fuser against no fusion and nearest-neighbour merging in the same run.
//!
//! Each robot's camera is tracked by its own session tracker (the preset
//! asked for, the odometry's ego yaw, the localiser's noisy pose for the
//! map), exactly as the service would; the robots' frames are then taken in
//! the order they arrive. At every evaluation step `t` each method shows
//! what a fleet view asked at `t` would: its tracks that a robot saw within
//! the last `feed_live_seconds`, at their positions predicted to `t`.

use crate::eval::fleet::{FleetMetrics, FleetStep, GroundPoint, evaluate_fleet};
use crate::fleet::{FleetConfig, FleetFrame, FleetFuser, FleetInput};
use crate::geometry::{Overlap, OverlapMeasure};
use crate::map::{CameraInMap, Mounting};
use crate::sim::fleet::{FleetRun, FleetScenario, PoseJump, simulate_fleet};
use crate::tracker::{Tracker, TrackerConfig};
use crate::{Error, Result};
use serde::Serialize;
use std::collections::BTreeMap;

/// One robot frame after its session's tracker.
#[derive(Debug, Clone)]
pub struct TrackedFrame {
    pub robot: usize,
    pub session: String,
    pub time: f64,
    pub arrival: f64,
    pub camera: (f64, f64),
    pub tracks: Vec<FleetInput>,
    /// For each track, the person whose true box it overlaps most (IoU of
    /// 0.3 at least), from the simulator's ground truth: only the ideal
    /// references read it.
    pub truth: Vec<Option<u64>>,
}

impl TrackedFrame {
    /// The frame as the fuser takes it.
    pub fn fleet_frame(&self) -> FleetFrame<'_> {
        FleetFrame {
            session: &self.session,
            time: self.time,
            arrival: self.arrival,
            camera: Some(self.camera),
            tracks: &self.tracks,
        }
    }
}

/// Every robot's frames through its own tracker, in arrival order.
pub fn tracked_frames(run: &FleetRun, preset: &str) -> Result<Vec<TrackedFrame>> {
    let mut frames = Vec::new();
    for (k, robot) in run.robots.iter().enumerate() {
        let seq = &robot.sequence;
        let mut tracker = Tracker::new(TrackerConfig::named(preset)?, seq.frame, seq.fps)?;
        let mut previous: Option<CameraInMap> = None;
        let overlap = OverlapMeasure::new(Overlap::Hpv, false, seq.frame);
        for (j, frame) in seq.frames.iter().enumerate() {
            let camera =
                CameraInMap::new(frame.index, robot.reported[j], &Mounting::default(), previous.as_ref(), seq.fps);
            let detections: Vec<_> = frame.detections.iter().map(|d| d.detection.clone()).collect();
            let mut step = tracker.step(frame.index, &detections, Some(frame.ego_yaw))?;
            camera.place_all(&mut step, seq.fps);
            let truth = step
                .tracks
                .iter()
                .map(|t| {
                    frame
                        .gt
                        .iter()
                        .map(|g| (overlap.iou(&t.bbox, &g.bbox), g.id))
                        .filter(|(iou, _)| *iou >= TRUTH_IOU)
                        .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
                        .map(|(_, person)| person)
                })
                .collect();
            frames.push(TrackedFrame {
                robot: k,
                session: robot.name.clone(),
                time: robot.times[j],
                arrival: robot.arrivals[j],
                camera: (camera.x, camera.y),
                tracks: FleetInput::all_of(&step, &tracker),
                truth,
            });
            previous = Some(camera);
        }
    }
    frames.sort_by(|a, b| a.arrival.total_cmp(&b.arrival).then(a.robot.cmp(&b.robot)));
    Ok(frames)
}

/// How much a track's box must overlap a person's true box to be taken
/// for them by the ideal references (the usual MOT matching threshold is
/// 0.5; boxes of far people are a few pixels, so it is looser).
const TRUTH_IOU: f64 = 0.3;

/// A way of giving fleet ids.
pub trait FleetMethod {
    fn ingest(&mut self, frame: &TrackedFrame) -> Result<()>;
    /// What a fleet view asked at `time` shows.
    fn snapshot(&self, time: f64) -> Vec<GroundPoint>;
}

/// The fuser, as the service runs it.
pub struct Fusion(pub FleetFuser);

impl FleetMethod for Fusion {
    fn ingest(&mut self, f: &TrackedFrame) -> Result<()> {
        self.0.ingest(&f.fleet_frame())?;
        Ok(())
    }

    fn snapshot(&self, time: f64) -> Vec<GroundPoint> {
        self.0
            .snapshot(time)
            .into_iter()
            .filter(|v| v.active)
            .map(|v| GroundPoint { id: v.id, x: v.estimate.x, y: v.estimate.y })
            .collect()
    }
}

/// A session track's latest observation.
#[derive(Debug, Clone, Copy)]
struct Sighting {
    fleet_id: u64,
    time: f64,
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
}

impl Sighting {
    fn at(&self, time: f64) -> (f64, f64) {
        let dt = time - self.time;
        (self.x + self.vx * dt, self.y + self.vy * dt)
    }
}

/// How a baseline gives a session track its fleet id.
#[derive(Debug, Clone, Copy)]
enum Rule {
    /// Every session track its own.
    Own,
    /// A new session track takes the id of the nearest other robot's live
    /// track within this many metres, for good.
    Nearest(f64),
    /// Ideal linking: a session track takes, for good, the id of the person
    /// it covers in its first frame, so every hand-over, merge and return is
    /// right but the session trackers' own switches stay.
    TruthAtStart,
    /// Ideal identity: every observation is the person it covers now.
    TruthEveryFrame,
}

/// Ids of the ideal references' tracks that cover nobody start here, clear
/// of the people's.
const UNLABELLED_IDS: u64 = 1 << 32;

/// The baselines (no fusion, nearest-neighbour merging) and the ideal
/// references, which read the simulator's ground truth and show what
/// perfect linking of these session tracks would score.
pub struct Baseline {
    rule: Rule,
    live_seconds: f64,
    sightings: BTreeMap<(String, u64), Sighting>,
    next_id: u64,
}

impl Baseline {
    pub fn no_fusion(live_seconds: f64) -> Self {
        Baseline { rule: Rule::Own, live_seconds, sightings: BTreeMap::new(), next_id: 1 }
    }

    pub fn nearest(radius: f64, live_seconds: f64) -> Self {
        Baseline { rule: Rule::Nearest(radius), ..Self::no_fusion(live_seconds) }
    }

    pub fn ideal_linking(live_seconds: f64) -> Self {
        Baseline { rule: Rule::TruthAtStart, next_id: UNLABELLED_IDS, ..Self::no_fusion(live_seconds) }
    }

    pub fn ideal_identity(live_seconds: f64) -> Self {
        Baseline { rule: Rule::TruthEveryFrame, next_id: UNLABELLED_IDS, ..Self::no_fusion(live_seconds) }
    }

    fn fresh_id(&mut self) -> u64 {
        self.next_id += 1;
        self.next_id - 1
    }
}

impl FleetMethod for Baseline {
    fn ingest(&mut self, f: &TrackedFrame) -> Result<()> {
        for (t, truth) in f.tracks.iter().zip(&f.truth).filter(|(t, _)| t.observed) {
            let Some(m) = t.map else { continue };
            let key = (f.session.clone(), t.track);
            let known = self.sightings.get(&key).map(|s| s.fleet_id);
            let fleet_id = match (self.rule, known, *truth) {
                (Rule::TruthEveryFrame, _, Some(person)) => person,
                (_, Some(id), _) => id,
                (Rule::TruthAtStart, None, Some(person)) => person,
                (Rule::Nearest(radius), None, _) => {
                    let nearest = self
                        .sightings
                        .iter()
                        .filter(|((session, _), s)| *session != f.session && f.time - s.time <= self.live_seconds)
                        .map(|(_, s)| {
                            let (x, y) = s.at(f.time);
                            ((x - m.x).hypot(y - m.y), s.fleet_id)
                        })
                        .filter(|(d, _)| *d <= radius)
                        .min_by(|a, b| a.0.total_cmp(&b.0))
                        .map(|(_, id)| id);
                    nearest.unwrap_or_else(|| self.fresh_id())
                }
                (_, None, _) => self.fresh_id(),
            };
            let s = Sighting { fleet_id, time: f.time, x: m.x, y: m.y, vx: m.vx, vy: m.vy };
            self.sightings.insert(key, s);
        }
        Ok(())
    }

    fn snapshot(&self, time: f64) -> Vec<GroundPoint> {
        // One point per fleet id: the mean of its live sightings.
        let mut by_id: BTreeMap<u64, (f64, f64, f64)> = BTreeMap::new();
        for s in self.sightings.values().filter(|s| time - s.time <= self.live_seconds) {
            let (x, y) = s.at(time);
            let e = by_id.entry(s.fleet_id).or_default();
            *e = (e.0 + x, e.1 + y, e.2 + 1.0);
        }
        by_id.into_iter().map(|(id, (x, y, n))| GroundPoint { id, x: x / n, y: y / n }).collect()
    }
}

/// The steps each method is scored on.
pub fn run_method(run: &FleetRun, frames: &[TrackedFrame], method: &mut dyn FleetMethod) -> Result<Vec<FleetStep>> {
    let mut next = 0;
    let mut steps = Vec::with_capacity(run.truth.len());
    for (time, people) in &run.truth {
        while next < frames.len() && frames[next].arrival <= *time {
            method.ingest(&frames[next])?;
            next += 1;
        }
        steps.push(FleetStep {
            time: *time,
            people: people
                .iter()
                .map(|p| (GroundPoint { id: p.id, x: p.x, y: p.y }, p.robots.iter().map(|&r| r as u32 + 1).collect()))
                .collect(),
            tracks: method.snapshot(*time),
        });
    }
    Ok(steps)
}

#[derive(Debug, Clone, Serialize)]
pub struct FleetBenchRow {
    pub scenario: String,
    pub seed: u64,
    /// `noise` (σ 0.1 m, 1°), `noise+jump` (one robot's localiser jumps
    /// 0.5 m once), and either `+appearance` (detections carry embeddings).
    pub condition: String,
    pub method: String,
    pub idf1_1m: f64,
    pub idf1_05m: f64,
    pub mota_1m: f64,
    pub hota: f64,
    pub idsw: u64,
    pub handoffs: u64,
    pub handoffs_kept_percent: f64,
    pub duplicates_percent: f64,
}

pub struct FleetBenchArgs {
    pub scenarios: Vec<String>,
    pub seeds: Vec<u64>,
    pub preset: String,
    pub seconds: Option<f64>,
    /// A top-down picture of the first scene (fusion beside no fusion).
    pub figure: Option<std::path::PathBuf>,
    /// Also write each scene's `fleet_gt.txt` and every method's fleet
    /// tracks (`<method>.txt`, `time,id,x,y`) under
    /// `<dir>/<scenario>-<seed>-<condition>/`, for `eval --fleet`.
    pub tracks_dir: Option<std::path::PathBuf>,
}

/// The file name a method's fleet tracks go to: `fusion.txt`,
/// `no-fusion.txt`, `nearest-1.0m.txt`.
pub fn method_file(method: &str) -> String {
    format!("{}.txt", method.replace(" m", "m").replace(' ', "-"))
}

/// The fleet tracks of every step as `eval --fleet` reads them (positions
/// in full precision, so the file scores exactly as the steps do).
pub fn tracks_text(steps: &[FleetStep]) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    for step in steps {
        for t in &step.tracks {
            let _ = writeln!(out, "{:.6},{},{},{}", step.time, t.id, t.x, t.y);
        }
    }
    out
}

/// The methods compared, then the two ideal references (ground truth).
pub const METHODS: [&str; 5] = ["fusion", "no fusion", "nearest 1.0 m", "ideal linking", "ideal identity"];

/// The scenes' conditions: localiser noise, one localiser jump, and each
/// with the detector's appearance embeddings.
pub const CONDITIONS: [&str; 4] = ["noise", "noise+jump", "noise+appearance", "noise+jump+appearance"];

/// How rough a single detection's simulated embedding is (the noise's
/// length relative to the person's own unit vector; docs/method.md §13):
/// one detection's embedding is about 0.55 alike (cosine) to the person's
/// own, two people's about 0 ± 0.18.
pub const APPEARANCE_NOISE: f64 = 1.5;

fn row(
    scenario: &str,
    seed: u64,
    condition: &str,
    method: &str,
    at1: &FleetMetrics,
    at05: &FleetMetrics,
) -> FleetBenchRow {
    FleetBenchRow {
        scenario: scenario.into(),
        seed,
        condition: condition.into(),
        method: method.into(),
        idf1_1m: at1.idf1,
        idf1_05m: at05.idf1,
        mota_1m: at1.mota,
        hota: at1.hota,
        idsw: at1.idsw,
        handoffs: at1.handoffs,
        handoffs_kept_percent: at1.handoffs_kept_percent,
        duplicates_percent: at1.duplicates_percent,
    }
}

/// The scene `bench fleet` runs: `name` at the length asked for, with the
/// detector's looks when `condition` says `appearance` and one robot's
/// localiser jumping 0.5 m halfway when it says `jump`.
fn scene(name: &str, seconds: Option<f64>, condition: &str) -> Result<FleetScenario> {
    let mut scenario = FleetScenario::named(name)?;
    if let Some(s) = seconds {
        scenario.seconds = s;
    }
    if condition.contains("appearance") {
        scenario.appearance_noise = Some(APPEARANCE_NOISE);
    }
    if condition.contains("jump") {
        scenario.jump = Some(PoseJump { robot: 1, time: scenario.seconds / 2.0, dx: 0.5, dy: 0.0 });
    }
    Ok(scenario)
}

/// Every scenario x seed x condition x method.
pub fn run(args: &FleetBenchArgs) -> Result<Vec<FleetBenchRow>> {
    if args.scenarios.is_empty() || args.seeds.is_empty() {
        return Err(Error::invalid("--scenarios", "name a scenario and a seed at least"));
    }
    let config = FleetConfig::default();
    let mut rows = Vec::new();
    for name in &args.scenarios {
        for &seed in &args.seeds {
            for condition in CONDITIONS {
                let run = simulate_fleet(&scene(name, args.seconds, condition)?, seed)?;
                let frames = tracked_frames(&run, &args.preset)?;
                let written = match &args.tracks_dir {
                    Some(dir) => {
                        let scene = dir.join(format!("{name}-{seed}-{condition}"));
                        crate::io::write_atomically(&scene.join("fleet_gt.txt"), run.truth_text())?;
                        Some(scene)
                    }
                    None => None,
                };
                let mut methods: Vec<(&str, Box<dyn FleetMethod>)> = vec![
                    (METHODS[0], Box::new(Fusion(FleetFuser::new(config.clone())?))),
                    (METHODS[1], Box::new(Baseline::no_fusion(config.feed_live_seconds))),
                    (METHODS[2], Box::new(Baseline::nearest(1.0, config.feed_live_seconds))),
                    (METHODS[3], Box::new(Baseline::ideal_linking(config.feed_live_seconds))),
                    (METHODS[4], Box::new(Baseline::ideal_identity(config.feed_live_seconds))),
                ];
                let mut drawn = Vec::new();
                for (method, m) in &mut methods {
                    let steps = run_method(&run, &frames, m.as_mut())?;
                    if let Some(scene) = &written {
                        crate::io::write_atomically(&scene.join(method_file(method)), tracks_text(&steps))?;
                    }
                    if rows.len() < METHODS.len() && METHODS[..2].contains(method) {
                        drawn.push((*method, steps.clone()));
                    }
                    let at1 = evaluate_fleet(&steps, 1.0)?;
                    let at05 = evaluate_fleet(&steps, 0.5)?;
                    rows.push(row(name, seed, condition, method, &at1, &at05));
                }
                if let (Some(path), [fused, none]) = (&args.figure, drawn.as_slice()) {
                    figure(&run, &fused.1, &none.1, path)?;
                }
            }
        }
    }
    Ok(rows)
}

fn mean(rows: &[&FleetBenchRow], f: impl Fn(&FleetBenchRow) -> f64) -> f64 {
    let v: Vec<f64> = rows.iter().map(|r| f(r)).filter(|v| v.is_finite()).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

pub fn markdown(args: &FleetBenchArgs, rows: &[FleetBenchRow]) -> String {
    let seeds: Vec<String> = args.seeds.iter().map(u64::to_string).collect();
    let mut out = format!(
        "# Fleet identity on multi-robot scenes\n\n`cylindtrack bench fleet --scenarios {} --seeds {} --preset {}{}`\n\n\
         Means over the seeds. IDF1 and MOTA on the ground plane at 1.0 m (IDF1 also at 0.5 m), HOTA over \
         distances up to 2 m, hand-offs kept and duplicates (docs/method.md §13). The two ideal references \
         read the simulator's truth: `ideal linking` gives each session track, for good, the person it covers \
         in its first frame (every hand-over and return right, the session trackers' own switches kept); \
         `ideal identity` labels every observation with the person it covers.\n\n\
         | scenario | condition | method | IDF1 1.0 m | IDF1 0.5 m | MOTA 1.0 m | HOTA | ID switches | hand-offs | kept % | duplicates % |\n\
         |---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        args.scenarios.join(","),
        seeds.join(","),
        args.preset,
        args.seconds.map(|s| format!(" --seconds {s}")).unwrap_or_default()
    );
    for scenario in &args.scenarios {
        for condition in CONDITIONS {
            for method in METHODS {
                let group: Vec<&FleetBenchRow> = rows
                    .iter()
                    .filter(|r| &r.scenario == scenario && r.condition == condition && r.method == method)
                    .collect();
                if group.is_empty() {
                    continue;
                }
                out.push_str(&format!(
                    "| {scenario} | {condition} | {method} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} | {:.1} | {:.2} |\n",
                    mean(&group, |r| r.idf1_1m),
                    mean(&group, |r| r.idf1_05m),
                    mean(&group, |r| r.mota_1m),
                    mean(&group, |r| r.hota),
                    mean(&group, |r| r.idsw as f64),
                    mean(&group, |r| r.handoffs as f64),
                    mean(&group, |r| r.handoffs_kept_percent),
                    mean(&group, |r| r.duplicates_percent),
                ));
            }
        }
    }
    out
}

/// Top-down: the robots' paths (grey) and each method's fleet tracks,
/// a colour per fleet id, fusion beside no fusion.
pub fn figure(run: &FleetRun, fused: &[FleetStep], none: &[FleetStep], path: &std::path::Path) -> Result<()> {
    use crate::commands::figure::{err, save_png};
    use crate::commands::render::plots::id_colour;
    use plotters::prelude::*;
    let (w, h) = run.scenario.area;
    save_png(path, (1600, (800.0 * h / w).round() as u32 + 120), |root| {
        let panels = root.split_evenly((1, 2));
        for (panel, (steps, title)) in panels.iter().zip([(fused, "fusion"), (none, "no fusion")]) {
            let ids: std::collections::BTreeSet<u64> =
                steps.iter().flat_map(|s| s.tracks.iter().map(|t| t.id)).collect();
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("{}: {title}, {} fleet ids", run.name, ids.len()), ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(35)
                .y_label_area_size(40)
                .build_cartesian_2d(-3.0..w + 3.0, -3.0..h + 3.0)
                .map_err(err)?;
            chart.configure_mesh().x_desc("map x (m)").y_desc("map y (m)").draw().map_err(err)?;
            for shelf in &run.scenario.shelves {
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(shelf.x0, shelf.y0), (shelf.x1, shelf.y1)],
                        RGBColor(120, 90, 60).filled(),
                    )))
                    .map_err(err)?;
            }
            for robot in &run.robots {
                let path: Vec<(f64, f64)> = robot.truth.iter().map(|p| (p.x, p.y)).collect();
                chart.draw_series(LineSeries::new(path, RGBColor(170, 170, 170).stroke_width(2))).map_err(err)?;
            }
            for s in steps {
                chart
                    .draw_series(s.tracks.iter().map(|t| Circle::new((t.x, t.y), 2, id_colour(t.id).filled())))
                    .map_err(err)?;
            }
        }
        Ok(())
    })
}

/// What one method's ingest cost on one scene.
#[derive(Debug, Clone, Serialize)]
pub struct FleetCostRow {
    pub scenario: String,
    pub seed: u64,
    pub robots: usize,
    pub people: usize,
    pub frames: usize,
    pub method: String,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
    /// Fleet ids the method held at the end.
    pub fleet_tracks: usize,
}

/// Times every frame's ingest, the fuser's and the no-fusion baseline's,
/// frame by frame in turn so that a machine whose speed drifts affects both
/// alike. The fuser's figure includes what the service does with its
/// answer on the frame path: the views of the fleet tracks it changed.
///
/// With `appearance`, the scenes' detections carry the simulator's
/// embeddings ([`APPEARANCE_NOISE`]).
pub fn cost(args: &FleetBenchArgs, appearance: bool) -> Result<Vec<FleetCostRow>> {
    let config = FleetConfig::default();
    let mut rows = Vec::new();
    for name in &args.scenarios {
        let seed = *args.seeds.first().ok_or_else(|| Error::invalid("--seeds", "name a seed"))?;
        let scenario = scene(name, args.seconds, if appearance { "noise+appearance" } else { "noise" })?;
        let run = simulate_fleet(&scenario, seed)?;
        let frames = tracked_frames(&run, &args.preset)?;
        let mut fuser = FleetFuser::new(config.clone())?;
        let mut baseline = Baseline::no_fusion(config.feed_live_seconds);
        let (mut fused_ns, mut baseline_ns) = (Vec::new(), Vec::new());
        for f in &frames {
            let start = std::time::Instant::now();
            let answer = fuser.ingest(&f.fleet_frame())?;
            std::hint::black_box(fuser.views(&answer.changed, f.time));
            fused_ns.push(start.elapsed().as_nanos() as f64);
            let start = std::time::Instant::now();
            baseline.ingest(f)?;
            baseline_ns.push(start.elapsed().as_nanos() as f64);
        }
        let held = [fuser.tracks().count(), baseline.next_id as usize - 1];
        for ((method, mut ns), fleet_tracks) in [("fusion", fused_ns), ("no fusion", baseline_ns)].into_iter().zip(held)
        {
            ns.sort_by(f64::total_cmp);
            let at = |q: f64| ns[((ns.len() - 1) as f64 * q).round() as usize] / 1e3;
            rows.push(FleetCostRow {
                scenario: name.clone(),
                seed,
                robots: scenario.robots,
                people: scenario.people,
                frames: ns.len(),
                method: method.into(),
                p50_us: at(0.5),
                p99_us: at(0.99),
                max_us: at(1.0),
                mean_us: ns.iter().sum::<f64>() / ns.len().max(1) as f64 / 1e3,
                fleet_tracks,
            });
        }
    }
    Ok(rows)
}

/// loadgen's sessions as robots of one fleet, for [`service_cost`].
#[derive(Debug, Clone, Serialize)]
pub struct ServiceCostArgs {
    pub robots: usize,
    pub people: usize,
    /// Frames per second per robot; 0: closed loop, as fast as answers come.
    pub rate: f64,
    pub frames: u64,
    pub rounds: usize,
    /// Appearance embeddings of this many values on every detection (0: none).
    pub embeddings: usize,
}

/// One round: the same load against the service with fusion on and off.
#[derive(Debug, Clone, Serialize)]
pub struct ServiceCostRound {
    pub fusion_on: crate::client::loadgen::LoadReport,
    pub fusion_off: crate::client::loadgen::LoadReport,
}

#[derive(Debug, Clone, Serialize)]
pub struct ServiceCost {
    pub rounds: Vec<ServiceCostRound>,
    /// Medians over rounds of on minus off, microseconds: the round trip's
    /// p50 and p99, and the server's own time per frame (p99).
    pub p50_added_us: i64,
    pub p99_added_us: i64,
    pub server_p99_added_us: i64,
    /// Median over rounds of frames/s with fusion over frames/s without.
    pub throughput_ratio: f64,
    /// Fleet tracks the fused service held at the end.
    pub fleet_tracks: usize,
}

/// Starts the service twice in this process, with `[fleet] enabled` and
/// without, and runs loadgen's robots (poses and timestamps on every frame)
/// against each, back to back in alternating order, `rounds` times; both
/// services compute the tracks' map positions, so the difference is the
/// fuser's (and its publishing and storing) alone.
pub async fn service_cost(args: &ServiceCostArgs) -> Result<ServiceCost> {
    use crate::client::loadgen::{LoadOptions, SessionEnd, run};
    use crate::service::config::ServiceConfig;
    if args.robots == 0 || args.frames == 0 || args.rounds == 0 {
        return Err(Error::invalid("--robots/--frames/--rounds", "must be at least 1"));
    }
    let off = ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    let mut on = off.clone();
    on.fleet.enabled = true;
    let (on, off) = (crate::service::start(on).await?, crate::service::start(off).await?);
    let options = |target: std::net::SocketAddr, prefix: String| LoadOptions {
        target: target.to_string(),
        sessions: args.robots,
        frames: args.frames,
        detections: args.people,
        rate: args.rate,
        width: 2048,
        height: 480,
        preset: "gated".into(),
        prefix,
        images: None,
        client: Default::default(),
        // Closed after the round, so each round's robots are the fleet's
        // only live ones (the earlier rounds' people stay as lost tracks).
        end: SessionEnd::Close,
        fleet: true,
        embeddings: args.embeddings,
    };
    let mut rounds = Vec::new();
    for round in 0..args.rounds {
        let prefix = format!("robot-r{round}");
        let (fusion_on, fusion_off) = if round % 2 == 0 {
            let a = run(options(on.grpc_addr, prefix.clone())).await?;
            (a, run(options(off.grpc_addr, prefix)).await?)
        } else {
            let b = run(options(off.grpc_addr, prefix.clone())).await?;
            (run(options(on.grpc_addr, prefix)).await?, b)
        };
        rounds.push(ServiceCostRound { fusion_on, fusion_off });
    }
    let fleet_tracks = on.manager.fleet().map_or(0, |f| f.snapshot("default").map_or(0, |s| s.tracks.len()));
    on.shutdown().await?;
    off.shutdown().await?;
    let median = |f: &dyn Fn(&ServiceCostRound) -> f64| {
        let mut v: Vec<f64> = rounds.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Ok(ServiceCost {
        p50_added_us: median(&|r| r.fusion_on.latency_us.p50 as f64 - r.fusion_off.latency_us.p50 as f64) as i64,
        p99_added_us: median(&|r| r.fusion_on.latency_us.p99 as f64 - r.fusion_off.latency_us.p99 as f64) as i64,
        server_p99_added_us: median(&|r| {
            r.fusion_on.server_us.server_p99 as f64 - r.fusion_off.server_us.server_p99 as f64
        }) as i64,
        throughput_ratio: median(&|r| r.fusion_on.frames_per_second / r.fusion_off.frames_per_second),
        fleet_tracks,
        rounds,
    })
}

pub fn cost_markdown(
    args: &FleetBenchArgs,
    rows: &[FleetCostRow],
    load: &ServiceCostArgs,
    service: &ServiceCost,
) -> String {
    let mut out = format!(
        "# The fleet fuser's cost per frame\n\n`cylindtrack bench fleet --cost --scenarios {} --seeds {}{}{}`\n\n\
         Time of one robot frame's ingest (and, for the fuser, the views of the fleet tracks it changed, \
         as the service's frame path builds them), the two methods timed frame by frame in turn{}.\n\n\
         | scenario | robots | people | frames | method | p50 us | p99 us | max us | mean us | fleet ids held |\n\
         |---|---:|---:|---:|---|---:|---:|---:|---:|---:|\n",
        args.scenarios.join(","),
        args.seeds.first().map(u64::to_string).unwrap_or_default(),
        args.seconds.map(|s| format!(" --seconds {s}")).unwrap_or_default(),
        if load.embeddings > 0 { format!(" --embeddings {}", load.embeddings) } else { String::new() },
        if load.embeddings > 0 { "; the scene's detections carry the simulator's embeddings" } else { "" },
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
            r.scenario, r.robots, r.people, r.frames, r.method, r.p50_us, r.p99_us, r.max_us, r.mean_us, r.fleet_tracks
        ));
    }
    out.push_str(&format!(
        "\n## Through the service\n\n`--robots {} --people {} --rate {} --frames {} --rounds {} --embeddings {}`: loadgen's sessions \
         as robots 10 m apart, every frame with a pose and a timestamp, against the service with `[fleet] enabled` \
         and without, in one process, back to back in alternating order. Round trips (client to answer) and the \
         server's own time per frame, microseconds.\n\n\
         | round | fusion | frames/s | p50 | p99 | max | server p50 | server p99 |\n\
         |---:|---|---:|---:|---:|---:|---:|---:|\n",
        load.robots, load.people, load.rate, load.frames, load.rounds, load.embeddings
    ));
    for (k, r) in service.rounds.iter().enumerate() {
        for (name, l) in [("on", &r.fusion_on), ("off", &r.fusion_off)] {
            out.push_str(&format!(
                "| {} | {name} | {:.0} | {} | {} | {} | {} | {} |\n",
                k + 1,
                l.frames_per_second,
                l.latency_us.p50,
                l.latency_us.p99,
                l.latency_us.max,
                l.server_us.server_p50,
                l.server_us.server_p99
            ));
        }
    }
    out.push_str(&format!(
        "\nMedians over rounds, on minus off: p50 {:+} us, p99 {:+} us, server p99 {:+} us; throughput ratio {:.3}; \
         {} fleet tracks held at the end.\n",
        service.p50_added_us,
        service.p99_added_us,
        service.server_p99_added_us,
        service.throughput_ratio,
        service.fleet_tracks
    ));
    out
}
