//! Multi-robot scenes: 2-6 robots (or fifty, for load), each with its own
//! 360-degree camera, driving and turning through one hall, among people
//! walking between them. A detector range and the hall's shelves decide who
//! sees whom; each robot's camera then goes through the same projection and
//! synthetic detector as the single-robot simulator.
//!
//! Coordinates are the fleet's map frame (ROS REP 103: `x` east, `y` north,
//! yaw counter-clockwise), metres and seconds. Robots run at their own frame
//! rates, out of step with each other, and their frames arrive after a
//! network delay; the reported pose carries a localiser's correlated error
//! and, when asked, one jump.
//!
//! Written as one MOTChallenge tree per robot (with `pose.txt` and
//! `time.txt`) and a fleet ground truth, `fleet_gt.txt`: person ids shared by
//! every robot and their map positions per evaluation step.

use super::camera::{CameraPose, project};
use super::detector::{Detector, DetectorConfig, Target};
use super::sequence::{GtObject, SimFrame, SimSequence, annotated, quantize, rounded_detections, stream};
use cylindtrack_core::geometry::{ErpFrame, wrap};
use cylindtrack_core::map::Pose;
use cylindtrack_eval::{Error, Result};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::collections::BTreeSet;
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The world's clock tick, seconds: every robot's frame rate divides it.
pub const TICK: f64 = 1.0 / 60.0;

/// A box that hides whoever is behind it (a shelf, a pillar), map metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shelf {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Shelf {
    /// Whether the segment from `a` to `b` passes through it (slab test).
    pub fn blocks(&self, a: (f64, f64), b: (f64, f64)) -> bool {
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, d, lo, hi) in [(a.0, b.0 - a.0, self.x0, self.x1), (a.1, b.1 - a.1, self.y0, self.y1)] {
            if d.abs() < 1e-12 {
                if p < lo || p > hi {
                    return false;
                }
                continue;
            }
            let (u, v) = ((lo - p) / d, (hi - p) / d);
            t0 = t0.max(u.min(v));
            t1 = t1.min(u.max(v));
            if t0 > t1 {
                return false;
            }
        }
        true
    }

    fn contains(&self, x: f64, y: f64, margin: f64) -> bool {
        x > self.x0 - margin && x < self.x1 + margin && y > self.y0 - margin && y < self.y1 + margin
    }
}

/// A localiser jump: from `time` on, the robot's reported pose is off by
/// `(dx, dy)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseJump {
    pub robot: usize,
    pub time: f64,
    pub dx: f64,
    pub dy: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FleetScenario {
    pub name: String,
    pub robots: usize,
    pub people: usize,
    /// The hall, `(0, 0)` to `(width, height)`, metres.
    pub area: (f64, f64),
    pub shelves: Vec<Shelf>,
    pub seconds: f64,
    /// Frame rates, given to the robots in turn; each must divide 60.
    pub fps: Vec<f64>,
    /// Nobody farther than this is detected, metres.
    pub range_m: f64,
    /// Chance that a person's next destination lies outside the hall, out
    /// of every robot's sight, from where they come back.
    pub away_probability: f64,
    /// How far outside the hall such a destination is, metres.
    pub away_margin: f64,
    /// Network delay of a frame, uniform in this range, seconds.
    pub latency: (f64, f64),
    /// The localiser's error: position (metres) and yaw (radians)
    /// standard deviations, correlated over `pose_noise_seconds`.
    pub pose_noise: (f64, f64),
    pub pose_noise_seconds: f64,
    pub jump: Option<PoseJump>,
    pub robot_speed: f64,
    pub frame: ErpFrame,
    pub camera_height: f64,
    pub detector: DetectorConfig,
    /// How often the fleet ground truth is written, seconds.
    pub eval_step: f64,
    /// Detections carry an appearance embedding of [`APPEARANCE_DIM`]
    /// values, a re-identification network's stand-in: the person's own
    /// unit vector plus Gaussian noise of this length relative to it, drawn
    /// afresh for every detection (a false positive's is random). `None`:
    /// no embeddings.
    pub appearance_noise: Option<f64>,
}

/// Length of the simulated appearance embeddings.
pub const APPEARANCE_DIM: usize = 32;

/// A random unit vector of [`APPEARANCE_DIM`] values.
fn random_look(rng: &mut ChaCha8Rng, normal: &Normal<f64>) -> Vec<f64> {
    let v: Vec<f64> = (0..APPEARANCE_DIM).map(|_| normal.sample(rng)).collect();
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    v.into_iter().map(|x| x / norm).collect()
}

/// The fleet scenarios `simulate --fleet` and `bench fleet` know.
pub const FLEET_SCENARIOS: [&str; 3] = ["warehouse", "corridor", "load"];

impl FleetScenario {
    /// `warehouse`: four robots patrolling a 24 x 16 m hall with two rows
    /// of shelves, 16 people walking between them and now and then out of
    /// the hall (3 m beyond its walls, out of every robot's sight) and back. `corridor`: three robots along a 40 x 8 m
    /// corridor, people walking its length from one robot to the next.
    /// `load`: fifty robots and a thousand people in a 200 x 100 m hall (the
    /// serving cost, not accuracy).
    pub fn named(name: &str) -> Result<Self> {
        let base = FleetScenario {
            name: name.to_owned(),
            robots: 4,
            people: 16,
            area: (24.0, 16.0),
            shelves: vec![
                Shelf { x0: 5.0, y0: 5.0, x1: 19.0, y1: 5.8 },
                Shelf { x0: 5.0, y0: 10.2, x1: 19.0, y1: 11.0 },
            ],
            seconds: 60.0,
            fps: vec![10.0, 15.0, 30.0, 20.0],
            range_m: 8.0,
            away_probability: 0.15,
            away_margin: 3.0,
            latency: (0.01, 0.12),
            pose_noise: (0.1, 1f64.to_radians()),
            pose_noise_seconds: 1.0,
            jump: None,
            robot_speed: 0.8,
            frame: ErpFrame { width: 2048.0, height: 480.0 },
            camera_height: 1.0,
            detector: DetectorConfig::default(),
            eval_step: 0.1,
            appearance_noise: None,
        };
        match name {
            "warehouse" => Ok(base),
            "corridor" => Ok(FleetScenario {
                robots: 3,
                people: 10,
                area: (40.0, 8.0),
                shelves: vec![
                    Shelf { x0: 12.0, y0: 3.6, x1: 14.0, y1: 4.4 },
                    Shelf { x0: 26.0, y0: 3.6, x1: 28.0, y1: 4.4 },
                ],
                ..base
            }),
            "load" => Ok(FleetScenario {
                robots: 50,
                people: 1000,
                area: (200.0, 100.0),
                shelves: Vec::new(),
                seconds: 20.0,
                ..base
            }),
            other => Err(Error::invalid(
                "--scenario",
                format!("unknown fleet scenario {other:?} (one of {})", FLEET_SCENARIOS.join(", ")),
            )),
        }
    }

    fn validate(&self) -> Result<()> {
        if self.robots == 0 || self.robots > 1000 {
            return Err(Error::invalid("robots", format!("must be in [1, 1000], got {}", self.robots)));
        }
        if self.fps.is_empty() {
            return Err(Error::invalid("fps", "needs one rate at least"));
        }
        if let Some(noise) = self.appearance_noise
            && !(noise.is_finite() && (0.0..=100.0).contains(&noise))
        {
            return Err(Error::invalid("appearance_noise", format!("must be in [0, 100], got {noise}")));
        }
        for &fps in &self.fps {
            let per_tick = 1.0 / (fps * TICK);
            if !(fps > 0.0 && (per_tick - per_tick.round()).abs() < 1e-9) {
                return Err(Error::invalid("fps", format!("{fps} does not divide 60")));
            }
        }
        let eval_ticks = self.eval_step / TICK;
        if !(self.eval_step > 0.0 && (eval_ticks - eval_ticks.round()).abs() < 1e-9) {
            return Err(Error::invalid("eval_step", format!("{} is not a whole number of 1/60 s", self.eval_step)));
        }
        if !(self.seconds > 0.0 && self.seconds <= 3600.0) {
            return Err(Error::invalid("seconds", format!("must be in (0, 3600], got {}", self.seconds)));
        }
        if let Some(j) = self.jump
            && j.robot >= self.robots
        {
            return Err(Error::invalid("jump.robot", format!("there are {} robots", self.robots)));
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
struct Walker {
    id: u64,
    x: f64,
    y: f64,
    speed: f64,
    height: f64,
    radius: f64,
    goal: (f64, f64),
    pause_until: f64,
}

#[derive(Debug, Clone)]
struct Driver {
    x: f64,
    y: f64,
    yaw: f64,
    route: Vec<(f64, f64)>,
    next: usize,
}

/// One robot's run: its camera's sequence and what its frames carried.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotRun {
    /// `robot-<k>`, 1-based.
    pub name: String,
    pub sequence: SimSequence,
    /// Each frame's time on the robot's clock, seconds.
    pub times: Vec<f64>,
    /// When each frame reaches the service, seconds.
    pub arrivals: Vec<f64>,
    /// The pose each frame reports (localiser error and jump included).
    pub reported: Vec<Pose>,
    /// Where the robot truly was.
    pub truth: Vec<Pose>,
}

/// One person in the fleet ground truth at one evaluation step.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetPerson {
    pub id: u64,
    pub x: f64,
    pub y: f64,
    /// The robots (0-based) that annotate them within the step.
    pub robots: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FleetRun {
    /// `<scenario>-<seed>`.
    pub name: String,
    pub scenario: FleetScenario,
    pub seed: u64,
    pub robots: Vec<RobotRun>,
    /// `(time, people seen by some robot within (time - eval_step, time])`.
    pub truth: Vec<(f64, Vec<FleetPerson>)>,
}

fn random_point(area: (f64, f64), shelves: &[Shelf], rng: &mut ChaCha8Rng) -> (f64, f64) {
    loop {
        let p = (rng.random_range(0.5..area.0 - 0.5), rng.random_range(0.5..area.1 - 0.5));
        if !shelves.iter().any(|s| s.contains(p.0, p.1, 0.5)) {
            return p;
        }
    }
}

/// A destination just outside the hall, beyond where the robots patrol.
fn away_point(area: (f64, f64), margin: f64, rng: &mut ChaCha8Rng) -> (f64, f64) {
    match rng.random_range(0..4u8) {
        0 => (-margin, rng.random_range(0.0..area.1)),
        1 => (area.0 + margin, rng.random_range(0.0..area.1)),
        2 => (rng.random_range(0.0..area.0), -margin),
        _ => (rng.random_range(0.0..area.0), area.1 + margin),
    }
}

/// Runs a fleet scenario with `seed`; the same inputs give the same run.
pub fn simulate_fleet(scenario: &FleetScenario, seed: u64) -> Result<FleetRun> {
    scenario.validate()?;
    let s = scenario;
    let normal = Normal::new(0.0f64, 1.0).expect("unit normal");
    let mut world_rng = stream(seed, &s.name, 11);
    let mut walkers: Vec<Walker> = (0..s.people as u64)
        .map(|k| {
            let (x, y) = random_point(s.area, &s.shelves, &mut world_rng);
            let goal = random_point(s.area, &s.shelves, &mut world_rng);
            Walker {
                id: k + 1,
                x,
                y,
                speed: (1.2 + 0.2 * normal.sample(&mut world_rng)).clamp(0.6, 1.8),
                height: (1.72 + 0.09 * normal.sample(&mut world_rng)).clamp(1.5, 1.95),
                radius: world_rng.random_range(0.22..0.28),
                goal,
                pause_until: 0.0,
            }
        })
        .collect();
    let mut drivers: Vec<Driver> = (0..s.robots)
        .map(|_| {
            let route: Vec<(f64, f64)> = (0..4).map(|_| random_point(s.area, &s.shelves, &mut world_rng)).collect();
            let (x, y) = route[0];
            let yaw = world_rng.random_range(-PI..PI);
            Driver { x, y, yaw, route, next: 1 }
        })
        .collect();
    // Per robot: its rate, its phase, its detector and its random streams.
    let rates: Vec<f64> = (0..s.robots).map(|k| s.fps[k % s.fps.len()]).collect();
    let ticks_per_frame: Vec<u64> = rates.iter().map(|f| (1.0 / (f * TICK)).round() as u64).collect();
    let phases: Vec<u64> = (0..s.robots).map(|k| world_rng.random_range(0..ticks_per_frame[k])).collect();
    let mut detectors: Vec<Detector> = (0..s.robots).map(|_| Detector::new(s.detector.clone(), s.frame)).collect();
    let mut robot_rngs: Vec<ChaCha8Rng> = (0..s.robots).map(|k| stream(seed, &s.name, 100 + k as u64)).collect();
    let mut noise = vec![[0.0f64; 3]; s.robots];
    let mut runs: Vec<RobotRun> = (0..s.robots)
        .map(|k| RobotRun {
            name: format!("robot-{}", k + 1),
            sequence: SimSequence {
                name: format!("robot-{}", k + 1),
                scenario: s.name.clone(),
                seed,
                frame: s.frame,
                fps: rates[k],
                frames: Vec::new(),
            },
            times: Vec::new(),
            arrivals: Vec::new(),
            reported: Vec::new(),
            truth: Vec::new(),
        })
        .collect();
    // Their own streams, so that scenes without appearance stay as they were.
    let mut look_rngs: Vec<ChaCha8Rng> = (0..s.robots).map(|k| stream(seed, &s.name, 200 + k as u64)).collect();
    let looks: Vec<Vec<f64>> = {
        let mut rng = stream(seed, &s.name, 300);
        walkers.iter().map(|_| random_look(&mut rng, &normal)).collect()
    };
    let mut last_yaw: Vec<Option<f64>> = vec![None; s.robots];
    // Who each robot annotated, by tick, for the fleet ground truth.
    let mut seen_by_tick: Vec<Vec<(u64, usize)>> = Vec::new();
    let mut truth = Vec::new();
    let eval_ticks = (s.eval_step / TICK).round() as u64;
    let total_ticks = (s.seconds / TICK).round() as u64;
    for tick in 0..total_ticks {
        let t = tick as f64 * TICK;
        if tick > 0 {
            step_walkers(&mut walkers, s, t, &mut world_rng);
            step_drivers(&mut drivers, s);
        }
        let mut seen_now = Vec::new();
        for k in 0..s.robots {
            if tick < phases[k] || !(tick - phases[k]).is_multiple_of(ticks_per_frame[k]) {
                continue;
            }
            let d = &drivers[k];
            let rng = &mut robot_rngs[k];
            // AR(1) localiser error with the asked-for stationary deviation.
            let rho = (-1.0 / (rates[k] * s.pose_noise_seconds)).exp();
            let gain = (1.0 - rho * rho).sqrt();
            for (n, sd) in noise[k].iter_mut().zip([s.pose_noise.0, s.pose_noise.0, s.pose_noise.1]) {
                *n = rho * *n + gain * sd * normal.sample(rng);
            }
            let jump = s.jump.filter(|j| j.robot == k && t >= j.time).map_or((0.0, 0.0), |j| (j.dx, j.dy));
            let reported = Pose {
                x: quantize(d.x + noise[k][0] + jump.0, 1e6),
                y: quantize(d.y + noise[k][1] + jump.1, 1e6),
                yaw: quantize(wrap(d.yaw + noise[k][2]), 1e9),
            };
            // The simulator's camera yaw is clockwise; the map's is not.
            let pose = CameraPose { height: s.camera_height, yaw: -d.yaw, pitch: 0.0, roll: 0.0 };
            let ego_yaw = last_yaw[k].map_or(0.0, |last| quantize(wrap(pose.yaw - last), 1e12));
            last_yaw[k] = Some(pose.yaw);
            let (sy, cy) = d.yaw.sin_cos();
            let visible: Vec<&Walker> = walkers
                .iter()
                .filter(|w| {
                    let range = (w.x - d.x).hypot(w.y - d.y);
                    range <= s.range_m && !s.shelves.iter().any(|sh| sh.blocks((d.x, d.y), (w.x, w.y)))
                })
                .collect();
            let targets: Vec<Target> = visible
                .iter()
                .map(|w| {
                    let (dx, dy) = (w.x - d.x, w.y - d.y);
                    // Robot-local: forward and to the right.
                    let (forward, right) = (dx * cy + dy * sy, dx * sy - dy * cy);
                    let still = CameraPose { yaw: 0.0, ..pose };
                    Target::person(w.id, project(&s.frame, &still, right, forward, w.radius, w.height))
                })
                .collect();
            let (observations, raw) = detectors[k].observe(&targets, rng);
            let mut gt: Vec<GtObject> = visible
                .iter()
                .enumerate()
                .filter_map(|(j, w)| annotated(&s.frame, w.id, &targets[j].projection, &observations[j], (w.x, w.y)))
                .collect();
            seen_now.extend(gt.iter().map(|g| (g.id, k)));
            gt.sort_by_key(|g| g.id);
            let mut detections = rounded_detections(raw);
            if let Some(noise) = s.appearance_noise {
                let rng = &mut look_rngs[k];
                for d in &mut detections {
                    let own = match d.source {
                        Some(id) => looks[(id - 1) as usize].clone(),
                        None => random_look(rng, &normal),
                    };
                    let spread = noise / (APPEARANCE_DIM as f64).sqrt();
                    let seen: Vec<f64> = own.iter().map(|v| v + spread * normal.sample(rng)).collect();
                    let norm = seen.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
                    d.detection.embedding = Some(seen.iter().map(|v| (v / norm) as f32).collect());
                }
            }
            let run = &mut runs[k];
            let index = run.sequence.frames.len() as u64 + 1;
            run.sequence.frames.push(SimFrame { index, pose, ego_yaw, gt, detections, figures: Vec::new() });
            let time = quantize(t, 1e6);
            run.times.push(time);
            run.arrivals.push(quantize(time + rng.random_range(s.latency.0..=s.latency.1), 1e6));
            run.reported.push(reported);
            run.truth.push(Pose { x: d.x, y: d.y, yaw: d.yaw });
        }
        seen_by_tick.push(seen_now);
        if tick.is_multiple_of(eval_ticks) && tick >= eval_ticks {
            let window = &seen_by_tick[seen_by_tick.len() - eval_ticks as usize..];
            let mut people: Vec<FleetPerson> = Vec::new();
            let ids: BTreeSet<u64> = window.iter().flatten().map(|&(id, _)| id).collect();
            for id in ids {
                let w = walkers.iter().find(|w| w.id == id).expect("walkers stay");
                let robots: BTreeSet<usize> =
                    window.iter().flatten().filter(|(i, _)| *i == id).map(|&(_, k)| k).collect();
                people.push(FleetPerson {
                    id,
                    x: quantize(w.x, 1e4),
                    y: quantize(w.y, 1e4),
                    robots: robots.into_iter().collect(),
                });
            }
            truth.push((quantize(t, 1e6), people));
        }
    }
    Ok(FleetRun { name: format!("{}-{seed}", s.name), scenario: s.clone(), seed, robots: runs, truth })
}

/// People keep about this far apart, metres: a walker steps aside from
/// anyone nearer (people do not walk through each other).
const PERSONAL_SPACE: f64 = 0.7;

fn step_walkers(walkers: &mut [Walker], s: &FleetScenario, t: f64, rng: &mut ChaCha8Rng) {
    // Who is near whom, by 1 m cells, so that a thousand people cost little.
    let mut cells: std::collections::HashMap<(i64, i64), Vec<usize>> = std::collections::HashMap::new();
    for (k, w) in walkers.iter().enumerate() {
        cells.entry((w.x.floor() as i64, w.y.floor() as i64)).or_default().push(k);
    }
    let push: Vec<(f64, f64)> = walkers
        .iter()
        .enumerate()
        .map(|(k, w)| {
            let (cx, cy) = (w.x.floor() as i64, w.y.floor() as i64);
            let mut push = (0.0, 0.0);
            for gx in cx - 1..=cx + 1 {
                for gy in cy - 1..=cy + 1 {
                    for &j in cells.get(&(gx, gy)).map_or(&[][..], Vec::as_slice) {
                        let (dx, dy) = (w.x - walkers[j].x, w.y - walkers[j].y);
                        let d = dx.hypot(dy);
                        if j != k && d < PERSONAL_SPACE {
                            // Apart along the line between them (sideways by id when on top of each other).
                            let (ux, uy) = if d > 1e-6 {
                                (dx / d, dy / d)
                            } else if k < j {
                                (1.0, 0.0)
                            } else {
                                (-1.0, 0.0)
                            };
                            let strength = (PERSONAL_SPACE - d) / PERSONAL_SPACE;
                            push.0 += ux * strength;
                            push.1 += uy * strength;
                        }
                    }
                }
            }
            push
        })
        .collect();
    for (w, push) in walkers.iter_mut().zip(push) {
        w.x += push.0 * 1.0 * TICK;
        w.y += push.1 * 1.0 * TICK;
        if t < w.pause_until {
            continue;
        }
        let (dx, dy) = (w.goal.0 - w.x, w.goal.1 - w.y);
        let left = dx.hypot(dy);
        let stride = w.speed * TICK;
        if left <= stride {
            w.x = w.goal.0;
            w.y = w.goal.1;
            let outside = w.x < 0.0 || w.y < 0.0 || w.x > s.area.0 || w.y > s.area.1;
            w.goal = if !outside && rng.random_bool(s.away_probability) {
                away_point(s.area, s.away_margin, rng)
            } else {
                random_point(s.area, &s.shelves, rng)
            };
            w.pause_until = t + if outside { rng.random_range(0.5..3.0) } else { rng.random_range(0.0..2.0) };
        } else {
            w.x += dx / left * stride;
            w.y += dy / left * stride;
        }
    }
}

fn step_drivers(drivers: &mut [Driver], s: &FleetScenario) {
    let max_turn = 0.8 * TICK;
    for d in drivers {
        let goal = d.route[d.next];
        let (dx, dy) = (goal.0 - d.x, goal.1 - d.y);
        if dx.hypot(dy) < 0.5 {
            d.next = (d.next + 1) % d.route.len();
            continue;
        }
        let turn = wrap(dy.atan2(dx) - d.yaw);
        d.yaw = wrap(d.yaw + turn.clamp(-max_turn, max_turn));
        // Slow down while turning hard, as a robot base does.
        let speed = s.robot_speed * (1.0 - (turn.abs() / PI).min(0.8));
        d.x += speed * d.yaw.cos() * TICK;
        d.y += speed * d.yaw.sin() * TICK;
    }
}

impl RobotRun {
    /// `frame,timestamp,x,y,yaw`: the pose each frame reports.
    pub fn pose_text(&self) -> String {
        let mut out = String::new();
        for (k, p) in self.reported.iter().enumerate() {
            let _ = writeln!(out, "{},{:.6},{:.6},{:.6},{:.9}", k + 1, self.times[k], p.x, p.y, p.yaw);
        }
        out
    }

    /// `frame,timestamp,arrival`: each frame's time and when it arrives.
    pub fn time_text(&self) -> String {
        let mut out = String::new();
        for (k, (t, a)) in self.times.iter().zip(&self.arrivals).enumerate() {
            let _ = writeln!(out, "{},{t:.6},{a:.6}", k + 1);
        }
        out
    }
}

impl FleetRun {
    /// `time,id,x,y,robots` with robots 1-based and `;`-separated.
    pub fn truth_text(&self) -> String {
        let mut out = String::new();
        for (t, people) in &self.truth {
            for p in people {
                let robots: Vec<String> = p.robots.iter().map(|k| (k + 1).to_string()).collect();
                let _ = writeln!(out, "{t:.6},{},{:.4},{:.4},{}", p.id, p.x, p.y, robots.join(";"));
            }
        }
        out
    }

    /// Writes `<root>/<name>/<robot>/{seqinfo.ini, gt/gt.txt, det/det.txt,
    /// ego.txt, pose.txt, time.txt}` and `<root>/<name>/fleet_gt.txt`;
    /// answers `<root>/<name>`.
    pub fn write_tree(&self, root: &Path) -> Result<PathBuf> {
        let dir = root.join(&self.name);
        for run in &self.robots {
            let seq = run.sequence.write_tree(&dir)?;
            cylindtrack_eval::io::write_atomically(&seq.join("pose.txt"), run.pose_text())?;
            cylindtrack_eval::io::write_atomically(&seq.join("time.txt"), run.time_text())?;
        }
        cylindtrack_eval::io::write_atomically(&dir.join("fleet_gt.txt"), self.truth_text())?;
        Ok(dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> FleetScenario {
        FleetScenario { seconds: 20.0, ..FleetScenario::named("warehouse").unwrap() }
    }

    #[test]
    fn the_same_seed_gives_the_same_run_and_another_seed_another() {
        let a = simulate_fleet(&small(), 7).unwrap();
        assert_eq!(a, simulate_fleet(&small(), 7).unwrap());
        assert_ne!(a.truth_text(), simulate_fleet(&small(), 8).unwrap().truth_text());
    }

    #[test]
    fn robots_run_at_their_rates_and_see_only_within_range_and_line_of_sight() {
        let s = small();
        let run = simulate_fleet(&s, 3).unwrap();
        for (k, r) in run.robots.iter().enumerate() {
            let fps = s.fps[k % s.fps.len()];
            let expected = (s.seconds * fps) as usize;
            assert!(r.times.len().abs_diff(expected) <= 1, "{}: {} frames", r.name, r.times.len());
            assert!(r.times.windows(2).all(|w| (w[1] - w[0] - 1.0 / fps).abs() < 1e-5));
            assert!(r.arrivals.iter().zip(&r.times).all(|(a, t)| a - t >= s.latency.0 - 1e-9));
            for (f, truth) in r.sequence.frames.iter().zip(&r.truth) {
                for g in &f.gt {
                    let range = (g.world.0 - truth.x).hypot(g.world.1 - truth.y);
                    assert!(range <= s.range_m + 1e-9 && (range - g.range).abs() < 1e-9);
                    assert!(!s.shelves.iter().any(|sh| sh.blocks((truth.x, truth.y), g.world)));
                    // The longitude is the map bearing seen from the heading, clockwise.
                    let bearing = (g.world.1 - truth.y).atan2(g.world.0 - truth.x);
                    assert!(wrap(truth.yaw - bearing - g.theta).abs() < 1e-9);
                }
            }
        }
        // People seen by two robots at once, and people who hand over.
        let shared = run.truth.iter().flat_map(|(_, p)| p).filter(|p| p.robots.len() >= 2).count();
        assert!(shared > 50, "{shared}");
    }

    #[test]
    fn a_jump_moves_the_reported_pose_from_its_time_on() {
        let mut s = small();
        s.pose_noise = (0.0, 0.0);
        s.jump = Some(PoseJump { robot: 1, time: 5.0, dx: 0.5, dy: 0.0 });
        let run = simulate_fleet(&s, 1).unwrap();
        let r = &run.robots[1];
        for k in 0..r.times.len() {
            let off = r.reported[k].x - r.truth[k].x;
            let expected = if r.times[k] >= 5.0 { 0.5 } else { 0.0 };
            assert!((off - expected).abs() < 1e-5, "frame {k}: {off}");
        }
        assert!(
            simulate_fleet(&FleetScenario { jump: Some(PoseJump { robot: 9, ..s.jump.unwrap() }), ..s }, 1).is_err()
        );
    }

    #[test]
    fn shelves_block_sight_through_them_only() {
        let s = Shelf { x0: 0.0, y0: 0.0, x1: 1.0, y1: 1.0 };
        assert!(s.blocks((-1.0, 0.5), (2.0, 0.5)));
        assert!(!s.blocks((-1.0, 1.5), (2.0, 1.5)));
        assert!(!s.blocks((-1.0, 0.5), (-0.5, 0.5)));
        assert!(s.blocks((-1.0, -1.0), (2.0, 2.0)));
    }
}
