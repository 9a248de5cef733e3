//! Tracks in the fleet's map frame: where each tracked person is on the map
//! a fleet backend fuses many robots in, from the robot's pose, the camera's
//! mounting, the track's unwrapped longitude and its filtered depth.
//!
//! Conventions are ROS REP 103, which fleet software shares: the map frame
//! and the robot's body frame are right-handed with `x` forward (east on a
//! map), `y` to the left, yaw counter-clockwise from `+x`, metres and
//! radians. The camera's longitude `theta` grows to the right in the image
//! (clockwise seen from above), so the bearing of a track in the body frame
//! is `mounting.yaw - theta`.
//!
//! The ego yaw the tracker takes (the camera's turn since the last frame,
//! positive when objects move left in the image) follows from two
//! consecutive poses as `-(yaw_t - yaw_{t-1})`, wrapped to one half turn.

use crate::geometry::wrap;
use crate::tracker::{StepOutput, TrackOutput};
use crate::{Error, Result};

/// Largest map coordinate taken, metres: a planet's worth, and far inside
/// where f64 positions lose centimetres.
pub const MAX_MAP_COORDINATE: f64 = 1e7;
/// Largest mounting offset from the robot's origin, metres.
pub const MAX_MOUNTING_OFFSET: f64 = 1e3;
/// Largest yaw taken before wrapping, radians: clients that integrate yaw
/// without wrapping stay accepted for years of turning.
pub const MAX_YAW: f64 = 1e6;

/// The robot's pose in the map frame at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct Pose {
    /// Metres.
    pub x: f64,
    /// Metres, the map frame's `y` (to the left of `+x`).
    pub y: f64,
    /// Radians, counter-clockwise from the map's `+x`.
    pub yaw: f64,
}

/// Where the camera sits on the robot: the yaw of the image centre
/// (`theta = 0`) from the robot's forward axis, counter-clockwise, and its
/// position in the body frame (`x` forward, `y` left).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct Mounting {
    /// Yaw of the image centre (`theta = 0`) from the robot's forward axis,
    /// counter-clockwise, radians; 0 when left out.
    #[cfg_attr(feature = "serde", serde(default))]
    pub yaw: f64,
    /// Camera position forward of the robot's origin, metres; 0 when left out.
    #[cfg_attr(feature = "serde", serde(default))]
    pub x: f64,
    /// Camera position to the left of the robot's origin, metres; 0 when left out.
    #[cfg_attr(feature = "serde", serde(default))]
    pub y: f64,
}

/// A track's position and velocity in the map frame; defined beside
/// [`TrackOutput`], which carries it.
pub use crate::tracker::MapMotion;

pub(crate) fn finite_within(field: &str, value: f64, bound: f64) -> Result<()> {
    if !(value.is_finite() && value.abs() <= bound) {
        return Err(Error::invalid(field, format!("must be a finite number within ±{bound}, got {value}")));
    }
    Ok(())
}

impl Pose {
    /// Checks a pose a frame carries; `field` names it in the message.
    pub fn validate(&self, field: &str) -> Result<()> {
        finite_within(&format!("{field}.x"), self.x, MAX_MAP_COORDINATE)?;
        finite_within(&format!("{field}.y"), self.y, MAX_MAP_COORDINATE)?;
        finite_within(&format!("{field}.yaw"), self.yaw, MAX_YAW)
    }
}

/// `yaw 0.1 rad, x 0.2 m, y 0 m`, the words of messages about a mounting.
impl std::fmt::Display for Mounting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "yaw {} rad, x {} m, y {} m", self.yaw, self.x, self.y)
    }
}

impl Mounting {
    /// Checks a mounting a session carries (yaw within [`MAX_YAW`], offsets
    /// within [`MAX_MOUNTING_OFFSET`]); `field` names it in the message.
    pub fn validate(&self, field: &str) -> Result<()> {
        finite_within(&format!("{field}.yaw"), self.yaw, MAX_YAW)?;
        finite_within(&format!("{field}.x"), self.x, MAX_MOUNTING_OFFSET)?;
        finite_within(&format!("{field}.y"), self.y, MAX_MOUNTING_OFFSET)
    }
}

/// The camera in the map at one frame: its position, the map direction of
/// `theta = 0`, and its own velocity (from the previous pose).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct CameraInMap {
    /// Index of the frame this is the camera at.
    pub frame: u64,
    /// The robot's pose at that frame.
    pub pose: Pose,
    /// Camera position in the map frame, metres: the pose's position plus the
    /// mounting offset turned by the pose's yaw (docs/method.md §12).
    pub x: f64,
    /// Camera position's map `y`, metres.
    pub y: f64,
    /// Map yaw of the image centre, radians.
    pub heading: f64,
    /// Metres per second; zero on the first pose and after a frame without one.
    pub vx: f64,
    /// Map `y` component of the camera's velocity, metres per second.
    pub vy: f64,
}

impl CameraInMap {
    /// The camera at `frame` with the robot at `pose`; `previous` is the
    /// camera at the session's last frame, when that frame had a pose too.
    pub fn new(frame: u64, pose: Pose, mounting: &Mounting, previous: Option<&CameraInMap>, fps: f64) -> Self {
        let (s, c) = pose.yaw.sin_cos();
        let x = pose.x + c * mounting.x - s * mounting.y;
        let y = pose.y + s * mounting.x + c * mounting.y;
        let (vx, vy) = match previous {
            Some(p) if frame > p.frame => {
                let dt = (frame - p.frame) as f64 / fps;
                ((x - p.x) / dt, (y - p.y) / dt)
            }
            _ => (0.0, 0.0),
        };
        CameraInMap { frame, pose, x, y, heading: pose.yaw + mounting.yaw, vx, vy }
    }

    /// Checks a camera read back from a checkpoint: a valid pose and finite
    /// derived values (`field` names it in the error).
    pub fn check_restored(&self, field: &str) -> Result<()> {
        self.pose.validate(&format!("{field}.pose"))?;
        if ![self.x, self.y, self.heading, self.vx, self.vy].iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(field, "holds a value that is not finite"));
        }
        Ok(())
    }

    /// The ego yaw from the previous pose to this one, when there was one.
    pub fn ego_yaw_since(&self, previous: Option<&CameraInMap>) -> Option<f64> {
        previous.filter(|p| self.frame > p.frame).map(|p| -wrap(self.pose.yaw - p.pose.yaw))
    }

    /// A track's map position and velocity; `None` for a track without
    /// depth (a bearing alone does not place it).
    ///
    /// The track's own velocities are relative to the camera (longitude
    /// rate net of the turns the tracker was told of, depth rate), so its
    /// velocity on the map is the camera's plus the relative one turned into
    /// the map: with bearing `phi = heading - theta` and range `r`,
    /// `d/dt (r u(phi)) = r' u(phi) + r phi' u_perp(phi)`, `phi' = -theta'`.
    pub fn place(&self, t: &TrackOutput, fps: f64) -> Option<MapMotion> {
        let r = t.depth?;
        let r_rate = t.depth_velocity.unwrap_or(0.0) * fps;
        let phi = self.heading - t.theta;
        let phi_rate = -t.theta_velocity * fps;
        let (s, c) = phi.sin_cos();
        Some(MapMotion {
            x: self.x + r * c,
            y: self.y + r * s,
            vx: self.vx + r_rate * c - r * phi_rate * s,
            vy: self.vy + r_rate * s + r * phi_rate * c,
        })
    }

    /// Every track of a step, placed.
    pub fn place_all(&self, step: &mut StepOutput, fps: f64) {
        for t in &mut step.tracks {
            t.map = self.place(t, fps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::BBox;
    use crate::tracker::TrackState;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn track(theta: f64, depth: f64) -> TrackOutput {
        TrackOutput {
            id: 1,
            bbox: BBox::new(0.0, 0.0, 1.0, 1.0),
            theta,
            theta_velocity: 0.0,
            y_center: 0.0,
            aspect: 0.0,
            height: 0.0,
            y_center_velocity: 0.0,
            aspect_velocity: 0.0,
            height_velocity: 0.0,
            depth: Some(depth),
            depth_velocity: Some(0.0),
            observed_depth: None,
            score: 1.0,
            class: None,
            state: TrackState::Tracked,
            age: 0,
            hits: 1,
            detection: None,
            map: None,
            fleet_id: 0,
        }
    }

    #[test]
    fn a_person_straight_ahead_or_to_the_right_lands_where_rep_103_puts_them() {
        let robot = Pose { x: 10.0, y: 5.0, yaw: FRAC_PI_2 }; // facing map +y
        let camera = CameraInMap::new(1, robot, &Mounting::default(), None, 30.0);
        let ahead = camera.place(&track(0.0, 4.0), 30.0).unwrap();
        assert!((ahead.x - 10.0).abs() < 1e-12 && (ahead.y - 9.0).abs() < 1e-12, "{ahead:?}");
        // Image right (theta +pi/2) is the robot's right: map +x when facing +y.
        let right = camera.place(&track(FRAC_PI_2, 2.0), 30.0).unwrap();
        assert!((right.x - 12.0).abs() < 1e-12 && (right.y - 5.0).abs() < 1e-12, "{right:?}");
        // A camera mounted 0.5 m forward and looking backwards.
        let mounted = Mounting { yaw: PI, x: 0.5, y: 0.0 };
        let rear = CameraInMap::new(1, robot, &mounted, None, 30.0).place(&track(0.0, 3.0), 30.0).unwrap();
        assert!((rear.x - 10.0).abs() < 1e-12 && (rear.y - (5.0 + 0.5 - 3.0)).abs() < 1e-12, "{rear:?}");
        let mut no_depth = track(0.0, 1.0);
        no_depth.depth = None;
        assert_eq!(camera.place(&no_depth, 30.0), None);
    }

    #[test]
    fn ego_yaw_from_poses_is_the_negated_wrapped_turn() {
        let at = |frame, yaw| CameraInMap::new(frame, Pose { x: 0.0, y: 0.0, yaw }, &Mounting::default(), None, 30.0);
        let before = at(4, 3.1);
        // Turning left (counter-clockwise) across +-pi by 0.1 rad.
        let after = at(5, 3.1 + 0.1 - 2.0 * PI);
        let ego = after.ego_yaw_since(Some(&before)).unwrap();
        assert!((ego + 0.1).abs() < 1e-9, "{ego}");
        assert_eq!(after.ego_yaw_since(None), None);
        assert_eq!(before.ego_yaw_since(Some(&after)), None);
    }

    #[test]
    fn a_standing_person_seen_from_a_driving_robot_has_no_map_velocity() {
        let fps = 10.0;
        let mounting = Mounting { yaw: 0.3, x: 0.2, y: -0.1 };
        let person = (5.0, 2.0);
        let pose = |k: f64| Pose { x: 0.12 * k, y: 0.0, yaw: 0.02 * k };
        let camera_at = |k: u64, prev: Option<&CameraInMap>| CameraInMap::new(k, pose(k as f64), &mounting, prev, fps);
        let relative = |c: &CameraInMap| {
            let (dx, dy) = (person.0 - c.x, person.1 - c.y);
            (c.heading - dy.atan2(dx), dx.hypot(dy))
        };
        let c0 = camera_at(10, None);
        let c1 = camera_at(11, Some(&c0));
        let (theta0, r0) = relative(&c0);
        let (theta1, r1) = relative(&c1);
        let mut t = track(theta1, r1);
        // The tracker's rates with the turn taken out: the longitude change
        // net of the ego yaw the poses give.
        t.theta_velocity = wrap(theta1 - theta0) + c1.ego_yaw_since(Some(&c0)).unwrap();
        t.depth_velocity = Some(r1 - r0);
        let m = c1.place(&t, fps).unwrap();
        assert!((m.x - person.0).abs() < 1e-9 && (m.y - person.1).abs() < 1e-9, "{m:?}");
        // Finite differences of a rotating bearing: small, not zero.
        assert!(m.vx.hypot(m.vy) < 0.05, "{m:?}");
        // Without the camera's own velocity the person would seem to walk.
        let still = CameraInMap { vx: 0.0, vy: 0.0, ..c1 }.place(&t, fps).unwrap();
        assert!(still.vx.hypot(still.vy) > 1.0, "{still:?}");
    }

    #[test]
    fn poses_and_mountings_outside_the_bounds_are_named() {
        let e = Pose { x: f64::NAN, y: 0.0, yaw: 0.0 }.validate("frame.pose").unwrap_err();
        assert!(e.to_string().contains("frame.pose.x"), "{e}");
        let e = Pose { x: 0.0, y: 0.0, yaw: f64::INFINITY }.validate("pose").unwrap_err();
        assert!(e.to_string().contains("pose.yaw"), "{e}");
        let e = Mounting { yaw: 0.0, x: 2e3, y: 0.0 }.validate("mounting").unwrap_err();
        assert!(e.to_string().contains("mounting.x"), "{e}");
        assert!(Pose { x: -1e7, y: 1e7, yaw: -1e6 }.validate("pose").is_ok());
    }
}
