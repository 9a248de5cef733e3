//! Named scenes. Each is a [`ScenarioConfig`]; every field can be changed
//! before simulating, so tests and studies can build their own.

use super::camera::Shake;
use super::detector::DetectorConfig;
use super::world::{Population, RobotMotion};
use cylindtrack_core::geometry::ErpFrame;
use cylindtrack_eval::{Error, Result};

/// A static look-alike (a poster, a coat stand, a mannequin) at a world
/// position, which the detector now and then takes for a person.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clutter {
    pub x: f64,
    pub z: f64,
    pub height: f64,
    /// Chance per frame of a (false) detection.
    pub rate: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioConfig {
    pub name: String,
    pub frame: ErpFrame,
    pub fps: f64,
    pub frames: u64,
    /// Camera height above the ground at rest, metres.
    pub camera_height: f64,
    pub shake: Shake,
    pub robot: RobotMotion,
    pub population: Population,
    pub clutter: Vec<Clutter>,
    pub detector: DetectorConfig,
}

/// The scenarios `simulate --scenario` knows.
pub const SCENARIOS: [&str; 4] = ["seam", "crowd", "turning", "mixed"];

impl ScenarioConfig {
    /// A quiet scene to build on: a standing quadruped-height camera, nobody
    /// around, the default detector.
    pub fn empty(name: &str) -> Self {
        Self {
            name: name.to_string(),
            frame: ErpFrame { width: 2048.0, height: 480.0 },
            fps: 30.0,
            frames: 450,
            camera_height: 0.55,
            shake: Shake::NONE,
            robot: RobotMotion::Still,
            population: Population::manual(Vec::new()),
            clutter: Vec::new(),
            detector: DetectorConfig::default(),
        }
    }

    /// `seam`: people keep walking across the robot's rear, where the ERP
    /// seam is, at 1.5-7 m, and often turn back; the robot stands (a little
    /// sway).
    /// `crowd`: two dozen people, many in groups, stopping and turning at
    /// 1-9 m, so people hide one another; more spurious boxes.
    /// `turning`: a dozen walkers while the robot turns in place in bouts
    /// of 0.5-1.2 rad/s, sweeping everyone across the seam.
    /// `mixed`: all of it at once, a trotting robot with stronger shake,
    /// and a detector without seam padding.
    pub fn named(name: &str) -> Result<Self> {
        let base = Self::empty(name);
        let crowd_like = |walkers: usize, crossers: usize| Population {
            walkers,
            seam_crossers: crossers,
            group_probability: 0.3,
            speed: (1.2, 0.25),
            turn_rate: 0.12,
            stop_rate: 0.05,
            uturn_rate: 0.06,
            crossing_range: (1.5, 7.0),
            r_min: 1.0,
            r_max: 10.0,
            manual: Vec::new(),
        };
        let config = match name {
            "seam" => Self {
                shake: Shake::quadruped(0.4),
                population: Population {
                    group_probability: 0.15,
                    turn_rate: 0.05,
                    uturn_rate: 0.12,
                    r_max: 9.0,
                    ..crowd_like(2, 9)
                },
                detector: DetectorConfig { false_positives: 0.4, ..DetectorConfig::default() },
                ..base
            },
            "crowd" => Self {
                shake: Shake::quadruped(0.5),
                population: Population {
                    group_probability: 0.5,
                    stop_rate: 0.08,
                    turn_rate: 0.15,
                    r_min: 1.0,
                    r_max: 9.0,
                    ..crowd_like(12, 3)
                },
                clutter: vec![
                    Clutter { x: 3.5, z: 4.0, height: 1.6, rate: 0.3 },
                    Clutter { x: -5.0, z: -2.0, height: 1.8, rate: 0.2 },
                ],
                detector: DetectorConfig { false_positives: 1.2, ..DetectorConfig::default() },
                ..base
            },
            "turning" => Self {
                shake: Shake::quadruped(1.0),
                robot: RobotMotion::Turning { rate: (0.5, 1.2), bout: (1.0, 3.0), pause: (1.0, 3.0), accel: 3.0 },
                population: crowd_like(8, 2),
                clutter: vec![Clutter { x: 4.0, z: -3.0, height: 1.7, rate: 0.2 }],
                ..base
            },
            "mixed" => Self {
                shake: Shake::quadruped(1.5),
                robot: RobotMotion::Turning { rate: (0.3, 0.9), bout: (1.0, 2.5), pause: (2.0, 5.0), accel: 2.0 },
                population: crowd_like(8, 4),
                clutter: vec![Clutter { x: -3.0, z: 5.0, height: 1.7, rate: 0.25 }],
                detector: DetectorConfig { seam_padding: false, false_positives: 0.8, ..DetectorConfig::default() },
                ..base
            },
            other => {
                return Err(Error::invalid(
                    "--scenario",
                    format!("unknown scenario {other:?}; known: {}", SCENARIOS.join(", ")),
                ));
            }
        };
        Ok(config)
    }
}
