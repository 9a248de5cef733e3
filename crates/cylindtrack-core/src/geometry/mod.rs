//! Geometry of an equirectangular (ERP) frame: longitudes, the seam, boxes
//! (docs/method.md §1).
//!
//! A frame covers 360 degrees horizontally, so the left and right edges touch.
//! Horizontal positions are carried as longitudes `theta` in radians; the
//! tracker keeps them unwrapped and wraps only to lift observations and to
//! project back to pixels.

mod overlap;

pub use overlap::{Footprint, Overlap, OverlapMeasure};

use std::f64::consts::{PI, TAU};

/// Maps any angle difference into `[-pi, pi)`.
#[inline]
pub fn wrap(delta: f64) -> f64 {
    // In range already: returned untouched, which is both faster and exact
    // (`(d + pi) - pi` loses the low bits of a small d).
    if (-PI..PI).contains(&delta) {
        return delta;
    }
    // The difference of two wrapped angles is one turn off at most: one
    // subtraction, exact (Sterbenz: |delta| is within a factor 2 of TAU),
    // where `rem_euclid` cost a tenth of a tracker step on frames with
    // depth, whose every pair's angle is compared.
    let shifted = if delta > 0.0 { delta - TAU } else { delta + TAU };
    if (-PI..PI).contains(&shifted) { shifted } else { (delta + PI).rem_euclid(TAU) - PI }
}

/// The observed angle's equivalent nearest to the prediction:
/// `theta* = theta_hat + wrap(theta - theta_hat)`.
#[inline]
pub fn lift(observed: f64, predicted: f64) -> f64 {
    predicted + wrap(observed - predicted)
}

/// Size of one ERP frame in pixels. Validated at construction.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ErpFrame {
    /// Frame width `W`, pixels: one full turn of longitude, in `(0, MAX_FRAME_SIDE]`.
    pub width: f64,
    /// Frame height `H`, pixels, in `(0, MAX_FRAME_SIDE]`.
    pub height: f64,
}

/// The largest frame side, pixels: far beyond any panoramic camera, and it
/// keeps every box-derived filter quantity (quadratic in pixels) finite.
pub const MAX_FRAME_SIDE: f64 = 65_536.0;

impl ErpFrame {
    /// A frame of `width x height` pixels; each side must be finite and in
    /// `(0, MAX_FRAME_SIDE]`, the error names the side that is not.
    pub fn new(width: f64, height: f64) -> Result<Self, crate::Error> {
        for (name, v) in [("width", width), ("height", height)] {
            if !(v.is_finite() && v > 0.0 && v <= MAX_FRAME_SIDE) {
                return Err(crate::Error::invalid(name, format!("must be in (0, {MAX_FRAME_SIDE}] pixels, got {v}")));
            }
        }
        Ok(Self { width, height })
    }

    /// Radians per horizontal pixel, `k = 2 pi / W`.
    #[inline]
    pub fn radians_per_pixel(&self) -> f64 {
        TAU / self.width
    }

    /// `theta = 2 pi (x_c / W - 1/2)`. Not wrapped: a centre past the right
    /// edge gives an angle past pi, which every consumer either lifts or wraps.
    #[inline]
    pub fn theta_of_x(&self, x_center: f64) -> f64 {
        TAU * (x_center / self.width - 0.5)
    }

    /// `x_c = W (wrap(theta) / 2 pi + 1/2)`, always in `[0, W)`.
    #[inline]
    pub fn x_of_theta(&self, theta: f64) -> f64 {
        self.width * (wrap(theta) / TAU + 0.5)
    }

    /// Latitude of a vertical pixel position, `phi = pi (1/2 - y / H)`.
    #[inline]
    pub fn phi_of_y(&self, y: f64) -> f64 {
        PI * (0.5 - y / self.height)
    }
}

/// An axis-aligned box `(x, y, w, h)` in pixels, `x, y` the top-left corner.
/// `x < 0` or `x + w > W` mean the box straddles the seam.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BBox {
    /// Left edge, pixels; negative when the box straddles the seam.
    pub x: f64,
    /// Top edge, pixels.
    pub y: f64,
    /// Width, pixels (`0 < w <= W` for a detection).
    pub w: f64,
    /// Height, pixels.
    pub h: f64,
}

impl BBox {
    /// A box from its top-left corner and size, in pixels; not validated.
    pub const fn new(x: f64, y: f64, w: f64, h: f64) -> Self {
        Self { x, y, w, h }
    }

    /// Horizontal centre `x + w / 2`, pixels; not reduced to `[0, W)`.
    #[inline]
    pub fn x_center(&self) -> f64 {
        self.x + 0.5 * self.w
    }

    /// Vertical centre `y_c = y + h / 2`, pixels.
    #[inline]
    pub fn y_center(&self) -> f64 {
        self.y + 0.5 * self.h
    }

    /// The box as an angular record `R(b) = (theta, y_c, dtheta, h)`.
    #[inline]
    pub fn angular(&self, frame: &ErpFrame) -> AngularBox {
        AngularBox {
            theta: frame.theta_of_x(self.x_center()),
            y_center: self.y_center(),
            dtheta: frame.radians_per_pixel() * self.w,
            h: self.h,
        }
    }

    /// True when the box crosses the left or right image edge.
    pub fn straddles_seam(&self, frame: &ErpFrame) -> bool {
        self.x < 0.0 || self.x + self.w > frame.width
    }

    /// The one or two pixel rectangles of `[0, W)` the box covers, for drawing
    /// and for evaluation tools that need in-image pieces.
    pub fn pieces_in_frame(&self, frame: &ErpFrame) -> Vec<BBox> {
        let w = frame.width;
        let left = self.x.rem_euclid(w);
        let right = left + self.w;
        if right <= w {
            vec![BBox::new(left, self.y, self.w, self.h)]
        } else {
            vec![BBox::new(left, self.y, w - left, self.h), BBox::new(0.0, self.y, right - w, self.h)]
        }
    }
}

/// A box as a longitude interval and a pixel-vertical interval (docs/method.md §1).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct AngularBox {
    /// Longitude of the box centre, radians; not wrapped (see [`ErpFrame::theta_of_x`]).
    pub theta: f64,
    /// Vertical centre `y_c`, pixels.
    pub y_center: f64,
    /// Angular width `dtheta = 2 pi w / W`, radians.
    pub dtheta: f64,
    /// Height, pixels.
    pub h: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_maps_into_half_open_interval() {
        for k in -5..=5 {
            let base = 0.3 + k as f64 * TAU;
            assert!((wrap(base) - 0.3).abs() < 1e-12);
        }
        assert_eq!(wrap(PI), -PI);
        assert_eq!(wrap(-PI), -PI);
        assert!(wrap(PI - 1e-9) > 0.0);
    }

    #[test]
    fn one_turn_off_is_wrapped_like_the_general_formula() {
        // Differences of wrapped angles, the one-subtraction path, against
        // the general formula; the edges of the interval included.
        let general = |d: f64| (d + PI).rem_euclid(TAU) - PI;
        let mut edges = vec![PI, 3.0 * PI - 1e-12, -PI - 1e-12, -3.0 * PI + 1e-12, 2.0 * PI, -2.0 * PI];
        edges.extend((0..2000).map(|i| -2.0 * PI + 4.0 * PI * i as f64 / 1999.0));
        for d in edges {
            let w = wrap(d);
            assert!((-PI..PI).contains(&w), "wrap({d}) = {w}");
            let diff = wrap(w - general(d)).abs();
            assert!(diff < 1e-15, "wrap({d}) = {w}, general {}", general(d));
        }
    }

    #[test]
    fn lift_picks_nearest_equivalent() {
        let predicted = 3.0 * TAU + PI - 0.05;
        let observed = -PI + 0.05;
        let lifted = lift(observed, predicted);
        assert!((lifted - (predicted + 0.1)).abs() < 1e-12);
    }

    #[test]
    fn theta_and_x_round_trip() {
        let f = ErpFrame::new(2048.0, 480.0).unwrap();
        assert_eq!(f.theta_of_x(1024.0), 0.0);
        assert!((f.theta_of_x(0.0) + PI).abs() < 1e-12);
        for x in [0.0, 1.0, 100.5, 1023.0, 2047.9] {
            assert!((f.x_of_theta(f.theta_of_x(x)) - x).abs() < 1e-9);
        }
        // a centre beyond the right edge comes back on the left
        assert!((f.x_of_theta(f.theta_of_x(2058.0)) - 10.0).abs() < 1e-9);
    }

    #[test]
    fn seam_pieces() {
        let f = ErpFrame::new(100.0, 50.0).unwrap();
        let b = BBox::new(-5.0, 1.0, 20.0, 10.0);
        assert!(b.straddles_seam(&f));
        let p = b.pieces_in_frame(&f);
        assert_eq!(p.len(), 2);
        assert_eq!(p[0], BBox::new(95.0, 1.0, 5.0, 10.0));
        assert_eq!(p[1], BBox::new(0.0, 1.0, 15.0, 10.0));
        assert_eq!(BBox::new(10.0, 0.0, 5.0, 5.0).pieces_in_frame(&f).len(), 1);
    }

    #[test]
    fn frame_rejects_bad_sizes() {
        assert!(ErpFrame::new(0.0, 10.0).is_err());
        assert!(ErpFrame::new(10.0, f64::NAN).is_err());
    }
}
