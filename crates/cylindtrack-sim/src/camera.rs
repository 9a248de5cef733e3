//! The robot's 360-degree camera: where a person standing on the ground
//! plane lands in the ERP frame.
//!
//! Horizontally the frame covers 360 degrees (docs/method.md §1). Vertically it is a
//! band about the horizon with the same angular resolution, `W / 2 pi` pixels
//! per radian, so a 2048 x 480 frame sees +-42 degrees of elevation (the
//! shape of QuadTrack's frames). docs/method.md §1's latitude `phi = pi (1/2 - y / H)`
//! assumes the full sphere instead; only the `sph` overlap reads latitude
//! non-linearly, so only it is affected by the difference.

use cylindtrack_core::geometry::{BBox, ErpFrame, wrap};
use std::f64::consts::{PI, TAU};

/// Vertical camera motion of a legged robot: the body bounces and pitches
/// at the gait frequency and rolls and sways in yaw at half of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shake {
    /// Camera height oscillation amplitude, metres.
    pub bounce_m: f64,
    /// Pitch amplitude, radians (positive tilts the camera up).
    pub pitch_rad: f64,
    /// Roll amplitude, radians.
    pub roll_rad: f64,
    /// Yaw sway amplitude, radians (part of the ego yaw the robot reports).
    pub yaw_rad: f64,
    /// Gait frequency, Hz.
    pub freq_hz: f64,
}

impl Shake {
    pub const NONE: Shake = Shake { bounce_m: 0.0, pitch_rad: 0.0, roll_rad: 0.0, yaw_rad: 0.0, freq_hz: 2.5 };

    /// A trotting quadruped scaled by `k` (1 = a typical gait).
    pub fn quadruped(k: f64) -> Shake {
        Shake {
            bounce_m: 0.015 * k,
            pitch_rad: 1.0f64.to_radians() * k,
            roll_rad: 0.6f64.to_radians() * k,
            yaw_rad: 0.3f64.to_radians() * k,
            freq_hz: 2.5,
        }
    }

    /// `(height offset, pitch, roll, yaw sway)` at time `t` seconds.
    pub fn at(&self, t: f64) -> (f64, f64, f64, f64) {
        let w = TAU * self.freq_hz * t;
        (
            self.bounce_m * w.sin(),
            self.pitch_rad * (w + 0.9).sin(),
            self.roll_rad * (0.5 * w + 0.3).sin(),
            self.yaw_rad * (0.5 * w + 1.7).sin(),
        )
    }
}

/// The camera's pose in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    /// Optical centre above the ground, metres.
    pub height: f64,
    /// World yaw of the image centre (theta = 0), radians.
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

/// A person's footprint in the image: the circular longitude interval and
/// the vertical pixel extent, before clipping to the frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Longitude of the person's axis in the camera frame, `[-pi, pi)`.
    pub theta: f64,
    /// Half the angular width, radians.
    pub half_width: f64,
    /// Top and bottom pixel rows, unclipped (`y_top < y_bottom`).
    pub y_top: f64,
    pub y_bottom: f64,
    /// Horizontal distance from the camera to the person's axis, metres.
    pub range: f64,
}

impl Projection {
    /// The box with its centre in `[0, W)`; `x < 0` or `x + w > W` when it
    /// straddles the seam (the convention of the tracker's own output).
    pub fn bbox(&self, frame: &ErpFrame) -> BBox {
        let ppr = frame.width / TAU;
        let w = 2.0 * self.half_width * ppr;
        BBox::new(frame.x_of_theta(self.theta) - w / 2.0, self.y_top, w, self.y_bottom - self.y_top)
    }

    /// The box clipped to the frame's rows, or `None` when nothing is left.
    pub fn clipped_bbox(&self, frame: &ErpFrame) -> Option<BBox> {
        let b = self.bbox(frame);
        let top = b.y.max(0.0);
        let bottom = (b.y + b.h).min(frame.height);
        (bottom - top >= 1.0).then(|| BBox::new(b.x, top, b.w, bottom - top))
    }

    /// Whether a sample at longitude `theta` and row `y` lies inside.
    pub fn contains(&self, theta: f64, y: f64) -> bool {
        wrap(theta - self.theta).abs() <= self.half_width && (self.y_top..=self.y_bottom).contains(&y)
    }
}

/// An upright cylinder of radius `radius` and height `height` standing at
/// world position `(x, z)` on the ground, seen from a camera at the origin.
///
/// The outline of a cylinder seen from outside is bounded by its two
/// tangent lines, `asin(radius / r)` either side of its axis; its highest
/// and lowest image points are on the rim nearest the camera, at horizontal
/// distance `r - radius`. Pitch and roll move a point at longitude theta by
/// `pitch cos(theta) + roll sin(theta)` in elevation (small angles).
pub fn project(frame: &ErpFrame, pose: &CameraPose, x: f64, z: f64, radius: f64, height: f64) -> Projection {
    let range = x.hypot(z);
    let theta = wrap(x.atan2(z) - pose.yaw);
    let half_width = if range > radius { (radius / range).asin() } else { PI / 2.0 };
    let near = (range - radius).max(0.05);
    let tilt = pose.pitch * theta.cos() + pose.roll * theta.sin();
    let top = (height - pose.height).atan2(near) - tilt;
    let bottom = (-pose.height).atan2(near) - tilt;
    let ppr = frame.width / TAU;
    let row = |elevation: f64| frame.height / 2.0 - elevation * ppr;
    Projection { theta, half_width, y_top: row(top), y_bottom: row(bottom), range }
}

/// The elevation of a pixel row, radians (inverse of the band mapping).
pub fn elevation_of_row(frame: &ErpFrame, y: f64) -> f64 {
    (frame.height / 2.0 - y) * TAU / frame.width
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_person_ahead_is_centred_and_one_behind_straddles_the_seam() {
        let f = ErpFrame::new(2048.0, 480.0).unwrap();
        let pose = CameraPose { height: 0.6, yaw: 0.0, pitch: 0.0, roll: 0.0 };
        let ahead = project(&f, &pose, 0.0, 4.0, 0.25, 1.7).bbox(&f);
        assert!((ahead.x_center() - 1024.0).abs() < 1e-9);
        let behind = project(&f, &pose, 0.0, -4.0, 0.25, 1.7).bbox(&f);
        assert!(behind.x < 0.0 && behind.x + behind.w > 0.0, "{behind:?}");
        // the horizon row sits between head and feet
        assert!(ahead.y < 240.0 && ahead.y + ahead.h > 240.0);
    }

    #[test]
    fn turning_the_camera_moves_everything_the_other_way() {
        let f = ErpFrame::new(2048.0, 480.0).unwrap();
        let still = CameraPose { height: 0.6, yaw: 0.0, pitch: 0.0, roll: 0.0 };
        let turned = CameraPose { yaw: 0.1, ..still };
        let a = project(&f, &still, 2.0, 3.0, 0.25, 1.7);
        let b = project(&f, &turned, 2.0, 3.0, 0.25, 1.7);
        assert!((wrap(b.theta - a.theta) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn pitching_up_lowers_what_is_ahead_and_raises_what_is_behind() {
        let f = ErpFrame::new(2048.0, 480.0).unwrap();
        let level = CameraPose { height: 0.6, yaw: 0.0, pitch: 0.0, roll: 0.0 };
        let up = CameraPose { pitch: 0.02, ..level };
        let front = |p: &CameraPose| project(&f, p, 0.0, 3.0, 0.25, 1.7).y_top;
        let back = |p: &CameraPose| project(&f, p, 0.0, -3.0, 0.25, 1.7).y_top;
        assert!(front(&up) > front(&level));
        assert!(back(&up) < back(&level));
    }
}
