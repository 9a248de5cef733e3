//! The ground plane around the robot: people walking at metric distances,
//! and the robot's own yaw.
//!
//! World coordinates are metres with the robot at the origin (it turns but
//! does not translate), `z` along the robot's initial forward direction and
//! `x` to its right. Headings and longitudes are measured from `+z` towards
//! `+x`, so a heading `h` walks along `(sin h, cos h)` and a point `(x, z)`
//! lies at longitude `atan2(x, z)`.

use cylindtrack_core::geometry::wrap;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;

/// A hand-placed person walking at constant velocity for the whole
/// sequence (never leaves, never turns): for tests and demonstrations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PersonSpec {
    pub x: f64,
    pub z: f64,
    pub vx: f64,
    pub vz: f64,
    pub height: f64,
    pub radius: f64,
}

impl PersonSpec {
    /// A standing person of average build.
    pub fn standing(x: f64, z: f64) -> Self {
        Self { x, z, vx: 0.0, vz: 0.0, height: 1.72, radius: 0.25 }
    }
}

/// Who walks around the robot and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Population {
    /// Independent walkers (group leaders included), wandering anywhere.
    pub walkers: usize,
    /// People whose path crosses the robot's rear (the seam) side to side.
    pub seam_crossers: usize,
    /// Chance that a walker brings one or two companions.
    pub group_probability: f64,
    /// Mean and standard deviation of the cruising speed, m/s.
    pub speed: (f64, f64),
    /// Rates (events per second) of turning, stopping, and (crossers only)
    /// turning back.
    pub turn_rate: f64,
    pub stop_rate: f64,
    pub uturn_rate: f64,
    /// How far from the robot a crosser's path passes, metres.
    pub crossing_range: (f64, f64),
    /// People keep at least this far from the robot.
    pub r_min: f64,
    /// People leave (and others arrive) beyond this range.
    pub r_max: f64,
    /// Hand-placed people (constant velocity, never leave).
    pub manual: Vec<PersonSpec>,
}

impl Population {
    pub fn manual(people: Vec<PersonSpec>) -> Self {
        Self {
            walkers: 0,
            seam_crossers: 0,
            group_probability: 0.0,
            speed: (1.25, 0.2),
            turn_rate: 0.0,
            stop_rate: 0.0,
            uturn_rate: 0.0,
            crossing_range: (2.0, 6.0),
            r_min: 0.8,
            r_max: 1e9,
            manual: people,
        }
    }
}

/// RGB colours of a person's clothes and skin, for rendered frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Look {
    pub shirt: [u8; 3],
    pub trousers: [u8; 3],
    pub skin: [u8; 3],
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Role {
    Walker,
    SeamCrosser,
    /// Keeps a slot `(along, across)` in metres relative to its leader.
    Follower {
        leader: u64,
        along: f64,
        across: f64,
    },
    Manual {
        vx: f64,
        vz: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Behaviour {
    Walking,
    Turning { target: f64 },
    Stopped { until: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Person {
    pub id: u64,
    pub x: f64,
    pub z: f64,
    pub heading: f64,
    pub speed: f64,
    pub height: f64,
    pub radius: f64,
    pub look: Look,
    cruise: f64,
    /// Crossers pace: past this distance to either side of the robot's
    /// rear axis they turn back (metres).
    pace: f64,
    role: Role,
    behaviour: Behaviour,
}

impl Person {
    pub fn range(&self) -> f64 {
        self.x.hypot(self.z)
    }

    /// Past its pacing distance from the rear axis and still walking away
    /// from it.
    fn paced_out(&self, rear: f64) -> bool {
        let across = self.x * rear.cos() - self.z * rear.sin();
        let (vx, vz) = self.velocity();
        let moving = vx * rear.cos() - vz * rear.sin();
        across.abs() > self.pace && across * moving > 0.0
    }

    fn velocity(&self) -> (f64, f64) {
        match self.role {
            Role::Manual { vx, vz } => (vx, vz),
            _ => (self.speed * self.heading.sin(), self.speed * self.heading.cos()),
        }
    }
}

/// A point along direction `alpha` (`along`) and to its right (`across`).
fn rotate(alpha: f64, along: f64, across: f64) -> (f64, f64) {
    (along * alpha.sin() + across * alpha.cos(), along * alpha.cos() - across * alpha.sin())
}

/// Everyone on the ground plane.
#[derive(Debug, Clone)]
pub struct World {
    pub people: Vec<Person>,
    population: Population,
    next_id: u64,
    /// `(time, role)` of people due to arrive.
    arrivals: Vec<(f64, Role)>,
}

impl World {
    /// The population at time 0, already spread over the scene (people do
    /// not all walk in from the edge).
    pub fn new(population: Population, rear: f64, rng: &mut ChaCha8Rng) -> Self {
        let mut w = World { people: Vec::new(), population, next_id: 1, arrivals: Vec::new() };
        for spec in w.population.manual.clone() {
            let id = w.take_id();
            let look = random_look(rng);
            let speed = spec.vx.hypot(spec.vz);
            w.people.push(Person {
                id,
                x: spec.x,
                z: spec.z,
                heading: spec.vx.atan2(spec.vz),
                speed,
                height: spec.height,
                radius: spec.radius,
                look,
                cruise: speed,
                pace: f64::INFINITY,
                role: Role::Manual { vx: spec.vx, vz: spec.vz },
                behaviour: Behaviour::Walking,
            });
        }
        for _ in 0..w.population.walkers {
            w.spawn(Role::Walker, rear, true, rng);
        }
        for _ in 0..w.population.seam_crossers {
            w.spawn(Role::SeamCrosser, rear, true, rng);
        }
        w
    }

    fn take_id(&mut self) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    fn body(&self, rng: &mut ChaCha8Rng) -> (f64, f64, f64) {
        let (mean, sd) = self.population.speed;
        let normal = Normal::new(0.0f64, 1.0).expect("unit normal");
        let cruise = (mean + sd * normal.sample(rng)).clamp(0.5, 1.9);
        let height = (1.72 + 0.09 * normal.sample(rng)).clamp(1.5, 1.95);
        let radius = rng.random_range(0.22..0.28);
        (cruise, height, radius)
    }

    /// A new walker or crosser (with companions, sometimes). `initial`
    /// places it anywhere in the scene; otherwise it walks in from the edge.
    /// `rear` is the world direction of the camera's seam.
    fn spawn(&mut self, role: Role, rear: f64, initial: bool, rng: &mut ChaCha8Rng) {
        let p = &self.population;
        let (r_min, r_max) = (p.r_min, p.r_max);
        let (x, z, heading) = match role {
            Role::SeamCrosser => {
                let d = rng.random_range(p.crossing_range.0..p.crossing_range.1);
                let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let reach = ((0.9 * r_max).powi(2) - d * d).max(1.0).sqrt();
                let across = if initial { rng.random_range(-0.9 * reach..0.9 * reach) } else { side * reach };
                let (x, z) = rotate(rear, d, across);
                let heading =
                    rear - side * PI / 2.0 + 0.15 * Normal::new(0.0f64, 1.0).expect("unit normal").sample(rng);
                (x, z, heading)
            }
            _ => {
                if initial {
                    // uniform over the annulus's area
                    let (a, b) = ((r_min + 0.7).powi(2), (r_max - 1.0).powi(2));
                    let r = rng.random_range(a..b).sqrt();
                    let phi = rng.random_range(-PI..PI);
                    (r * phi.sin(), r * phi.cos(), rng.random_range(-PI..PI))
                } else {
                    let r = rng.random_range(0.85 * r_max..0.95 * r_max);
                    let phi = rng.random_range(-PI..PI);
                    // heading inwards, give or take
                    let heading = phi + PI + rng.random_range(-1.0..1.0);
                    (r * phi.sin(), r * phi.cos(), heading)
                }
            }
        };
        let (cruise, height, radius) = self.body(rng);
        let id = self.take_id();
        let look = random_look(rng);
        let pace = match role {
            Role::SeamCrosser => rng.random_range(1.5..4.5),
            _ => f64::INFINITY,
        };
        self.people.push(Person {
            id,
            x,
            z,
            heading: wrap(heading),
            speed: cruise,
            height,
            radius,
            look,
            cruise,
            pace,
            role,
            behaviour: Behaviour::Walking,
        });
        if role == Role::Walker && rng.random_bool(self.population.group_probability) {
            let leader_id = id;
            let companions = if rng.random_bool(0.35) { 2 } else { 1 };
            let slots = [(0.0, 0.75), (0.0, -0.75), (-1.0, 0.35)];
            for &(along, across) in slots.iter().take(companions) {
                let (dx, dz) = rotate(heading, along, across);
                let (_, height, radius) = self.body(rng);
                let id = self.take_id();
                let look = random_look(rng);
                self.people.push(Person {
                    id,
                    x: x + dx,
                    z: z + dz,
                    heading: wrap(heading),
                    speed: cruise,
                    height,
                    radius,
                    look,
                    cruise,
                    pace: f64::INFINITY,
                    role: Role::Follower { leader: leader_id, along, across },
                    behaviour: Behaviour::Walking,
                });
            }
        }
    }

    /// Advances everyone by `dt` seconds to time `t`.
    pub fn step(&mut self, dt: f64, t: f64, rear: f64, rng: &mut ChaCha8Rng) {
        let normal = Normal::new(0.0f64, 1.0).expect("unit normal");
        let p = self.population.clone();
        for person in &mut self.people {
            if !matches!(person.role, Role::Walker | Role::SeamCrosser) {
                continue;
            }
            let target_speed = match person.behaviour {
                Behaviour::Walking => {
                    if rng.random_bool((p.turn_rate * dt).min(1.0)) {
                        let turn = (0.9 * normal.sample(rng)).clamp(-2.5, 2.5);
                        person.behaviour = Behaviour::Turning { target: person.heading + turn };
                    } else if rng.random_bool((p.stop_rate * dt).min(1.0)) {
                        person.behaviour = Behaviour::Stopped { until: t + rng.random_range(1.0..4.0) };
                    } else if person.role == Role::SeamCrosser
                        && (rng.random_bool((p.uturn_rate * dt).min(1.0)) || person.paced_out(rear))
                    {
                        let target = person.heading + PI + 0.3 * normal.sample(rng);
                        person.behaviour = Behaviour::Turning { target };
                    }
                    person.cruise
                }
                Behaviour::Turning { target } => {
                    let rate = 1.5 * dt;
                    let left = wrap(target - person.heading);
                    if left.abs() <= rate {
                        person.heading = wrap(target);
                        person.behaviour = Behaviour::Walking;
                    } else {
                        person.heading = wrap(person.heading + rate * left.signum());
                    }
                    person.cruise
                }
                Behaviour::Stopped { until } => {
                    if t >= until {
                        person.behaviour = Behaviour::Walking;
                    }
                    0.0
                }
            };
            let accel = 1.5 * dt;
            person.speed += (target_speed - person.speed).clamp(-accel, accel);
            avoid_robot(person, p.r_min);
            let (vx, vz) = person.velocity();
            person.x += vx * dt;
            person.z += vz * dt;
        }
        // Companions steer to their slot beside the leader as it is now.
        let leaders: Vec<(u64, f64, f64, f64, f64)> =
            self.people.iter().map(|q| (q.id, q.x, q.z, q.heading, q.speed)).collect();
        for person in &mut self.people {
            match person.role {
                Role::Follower { leader, along, across } => {
                    let Some(&(_, lx, lz, lh, ls)) = leaders.iter().find(|l| l.0 == leader) else { continue };
                    let (dx, dz) = rotate(lh, along, across);
                    let (gx, gz) = (lx + dx - person.x, lz + dz - person.z);
                    let (mut vx, mut vz) = (ls * lh.sin() + 1.2 * gx, ls * lh.cos() + 1.2 * gz);
                    let speed = vx.hypot(vz);
                    if speed > 2.0 {
                        (vx, vz) = (vx * 2.0 / speed, vz * 2.0 / speed);
                    }
                    person.x += vx * dt;
                    person.z += vz * dt;
                    person.speed = vx.hypot(vz);
                    if person.speed > 0.05 {
                        person.heading = vx.atan2(vz);
                    }
                }
                Role::Manual { vx, vz } => {
                    person.x += vx * dt;
                    person.z += vz * dt;
                }
                _ => {}
            }
            if !matches!(person.role, Role::Manual { .. }) {
                let r = person.range();
                if r < p.r_min {
                    let k = p.r_min / r.max(1e-9);
                    person.x *= k;
                    person.z *= k;
                }
            }
        }
        self.leave_and_arrive(t, rear, rng);
    }

    /// People walking out past `r_max` leave with their companions; someone
    /// of the same kind arrives a moment later.
    fn leave_and_arrive(&mut self, t: f64, rear: f64, rng: &mut ChaCha8Rng) {
        let r_max = self.population.r_max;
        let leaving: Vec<(u64, Role)> = self
            .people
            .iter()
            .filter(|q| matches!(q.role, Role::Walker | Role::SeamCrosser))
            .filter(|q| {
                let (vx, vz) = q.velocity();
                q.range() > r_max && vx * q.x + vz * q.z > 0.0
            })
            .map(|q| (q.id, q.role))
            .collect();
        for (id, role) in leaving {
            self.people.retain(|q| q.id != id && !matches!(q.role, Role::Follower { leader, .. } if leader == id));
            self.arrivals.push((t + rng.random_range(0.3..2.5), role));
        }
        let (due, later): (Vec<_>, Vec<_>) = self.arrivals.iter().partition(|(when, _)| *when <= t);
        self.arrivals = later;
        for (_, role) in due {
            self.spawn(role, rear, false, rng);
        }
    }
}

/// People step around the robot rather than into it: inside a comfort
/// radius, the part of their velocity that points at the robot turns
/// sideways.
fn avoid_robot(person: &mut Person, r_min: f64) {
    let r = person.range();
    if r > r_min + 0.8 || person.speed < 1e-6 {
        return;
    }
    let (ux, uz) = (person.x / r, person.z / r);
    let (vx, vz) = (person.heading.sin(), person.heading.cos());
    let radial = vx * ux + vz * uz;
    if radial >= 0.0 {
        return;
    }
    let (mut tx, mut tz) = (vx - radial * ux, vz - radial * uz);
    if tx.hypot(tz) < 1e-3 {
        (tx, tz) = (uz, -ux);
    }
    let tangent = tx.atan2(tz);
    person.heading = wrap(person.heading + 0.25 * wrap(tangent - person.heading));
}

fn random_look(rng: &mut ChaCha8Rng) -> Look {
    const SHIRTS: [[u8; 3]; 10] = [
        [200, 40, 40],
        [40, 90, 190],
        [240, 200, 60],
        [60, 150, 70],
        [230, 230, 230],
        [40, 40, 45],
        [150, 60, 160],
        [240, 130, 40],
        [90, 170, 200],
        [170, 120, 80],
    ];
    const TROUSERS: [[u8; 3]; 5] = [[40, 50, 90], [30, 30, 35], [110, 100, 80], [70, 70, 75], [150, 140, 120]];
    const SKIN: [[u8; 3]; 4] = [[240, 200, 170], [200, 150, 110], [150, 100, 70], [100, 70, 50]];
    Look {
        shirt: SHIRTS[rng.random_range(0..SHIRTS.len())],
        trousers: TROUSERS[rng.random_range(0..TROUSERS.len())],
        skin: SKIN[rng.random_range(0..SKIN.len())],
    }
}

/// How the robot turns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobotMotion {
    Still,
    /// Bouts of turning in place at `rate` rad/s (either way) lasting
    /// `bout` seconds, separated by `pause` seconds, with the angular
    /// acceleration limited to `accel` rad/s^2.
    Turning {
        rate: (f64, f64),
        bout: (f64, f64),
        pause: (f64, f64),
        accel: f64,
    },
}

/// The robot's body yaw (without the gait's sway).
#[derive(Debug, Clone)]
pub struct Robot {
    motion: RobotMotion,
    pub yaw: f64,
    pub yaw_rate: f64,
    target_rate: f64,
    switch_at: f64,
    turning: bool,
}

impl Robot {
    pub fn new(motion: RobotMotion, rng: &mut ChaCha8Rng) -> Self {
        let switch_at = match motion {
            RobotMotion::Still => f64::INFINITY,
            RobotMotion::Turning { pause, .. } => rng.random_range(pause.0 * 0.5..pause.1 * 0.5),
        };
        Robot { motion, yaw: 0.0, yaw_rate: 0.0, target_rate: 0.0, switch_at, turning: false }
    }

    pub fn step(&mut self, dt: f64, t: f64, rng: &mut ChaCha8Rng) {
        let RobotMotion::Turning { rate, bout, pause, accel } = self.motion else { return };
        if t >= self.switch_at {
            self.turning = !self.turning;
            if self.turning {
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                self.target_rate = sign * rng.random_range(rate.0..rate.1);
                self.switch_at = t + rng.random_range(bout.0..bout.1);
            } else {
                self.target_rate = 0.0;
                self.switch_at = t + rng.random_range(pause.0..pause.1);
            }
        }
        let dv = accel * dt;
        self.yaw_rate += (self.target_rate - self.yaw_rate).clamp(-dv, dv);
        self.yaw += self.yaw_rate * dt;
    }
}
