//! The four overlap measures of the paper's `G` axis (docs/method.md §1).
//!
//! Each box is reduced once to a [`Footprint`]: a horizontal extent (a planar
//! interval in pixels, or a circular interval of longitude) and a vertical
//! extent in the measure's own unit (pixels, latitude, or sine of latitude, so
//! that the spherical area of a latitude band is a plain length). IoU of two
//! footprints is then the same formula for every measure.

use super::{BBox, ErpFrame};
use std::f64::consts::{FRAC_PI_2, TAU};

/// Guards the division in the periodic measures (the paper's epsilon).
/// Planar `img` IoU is computed without it, as ByteTrack and TrackEval do.
const IOU_EPS: f64 = 1e-12;

/// The overlap measure of the association cost: the `overlap` setting, the
/// paper's `G` axis (docs/method.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Overlap {
    /// Planar IoU on `(x, y, w, h)`.
    Img,
    /// Horizontal-periodic pixel-vertical IoU (HPV-IoU), the paper's default.
    Hpv,
    /// Periodic longitude times latitude. Latitude is linear in `y`, so this
    /// equals `hpv` up to the epsilon; it exists to select the paper's row.
    Cyl,
    /// Periodic longitude times spherical band area `sin phi+ - sin phi-`.
    Sph,
}

impl Overlap {
    /// True for the measures whose horizontal extent is an arc on the circle
    /// (every one but `img`).
    pub fn is_periodic(self) -> bool {
        !matches!(self, Overlap::Img)
    }
}

/// An overlap measure bound to a frame. `plus_one_pixel` reproduces the
/// ByteTrack/cython_bbox convention (`w + 1`, `h + 1`) for `img`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct OverlapMeasure {
    /// Which of the four measures.
    pub kind: Overlap,
    /// Adds one pixel to widths and heights; only ever set for `img`.
    pub plus_one_pixel: bool,
    /// The frame: its width closes the circle, its height sets the latitudes.
    pub frame: ErpFrame,
}

/// A box prepared for repeated IoU evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Planar: left edge. Periodic: centre longitude.
    h_a: f64,
    /// Planar: right edge. Periodic: half the angular width.
    h_b: f64,
    v_lo: f64,
    v_hi: f64,
    area: f64,
}

impl Footprint {
    /// Horizontal extent around the centre, in the horizontal unit
    /// (pixels or radians): used to find candidate pairs without touching all.
    #[inline]
    pub fn horizontal_center(&self, periodic: bool) -> f64 {
        if periodic { self.h_a } else { 0.5 * (self.h_a + self.h_b) }
    }

    /// Vertical interval in the measure's unit.
    #[inline]
    pub fn vertical_extent(&self) -> (f64, f64) {
        (self.v_lo, self.v_hi)
    }

    /// Half the horizontal extent, in the horizontal unit: half the width in
    /// pixels (planar) or half the angular width in radians (periodic).
    #[inline]
    pub fn horizontal_half_extent(&self, periodic: bool) -> f64 {
        if periodic { self.h_b } else { 0.5 * (self.h_b - self.h_a) }
    }
}

impl OverlapMeasure {
    /// Binds a measure to a frame; `plus_one_pixel` is dropped for every measure
    /// but `img`.
    pub fn new(kind: Overlap, plus_one_pixel: bool, frame: ErpFrame) -> Self {
        Self { kind, plus_one_pixel: plus_one_pixel && kind == Overlap::Img, frame }
    }

    /// Reduces a box to its footprint under this measure.
    pub fn footprint(&self, b: &BBox) -> Footprint {
        let one = if self.plus_one_pixel { 1.0 } else { 0.0 };
        match self.kind {
            Overlap::Img => {
                // ByteTrack's tlbr is (x, y, x + w, y + h); +1 is added to the
                // extents, not to the corners.
                let (x2, y2) = (b.x + b.w, b.y + b.h);
                let area = (b.w + one) * (b.h + one);
                Footprint { h_a: b.x, h_b: x2, v_lo: b.y, v_hi: y2, area }
            }
            Overlap::Hpv | Overlap::Cyl | Overlap::Sph => {
                let k = self.frame.radians_per_pixel();
                let theta = self.frame.theta_of_x(b.x_center());
                let half = 0.5 * k * b.w;
                let (v_lo, v_hi) = match self.kind {
                    Overlap::Hpv => (b.y, b.y + b.h),
                    Overlap::Cyl => {
                        // phi decreases with y: the bottom edge is the lower latitude.
                        (self.frame.phi_of_y(b.y + b.h), self.frame.phi_of_y(b.y))
                    }
                    _ => {
                        let lo = self.frame.phi_of_y(b.y + b.h).clamp(-FRAC_PI_2, FRAC_PI_2);
                        let hi = self.frame.phi_of_y(b.y).clamp(-FRAC_PI_2, FRAC_PI_2);
                        (lo.sin(), hi.sin())
                    }
                };
                Footprint { h_a: theta, h_b: half, v_lo, v_hi, area: 2.0 * half * (v_hi - v_lo) }
            }
        }
    }

    /// IoU of two prepared boxes.
    #[inline]
    pub fn iou_of(&self, a: &Footprint, b: &Footprint) -> f64 {
        let one = if self.plus_one_pixel { 1.0 } else { 0.0 };
        let lv = a.v_hi.min(b.v_hi) - a.v_lo.max(b.v_lo) + one;
        if lv <= 0.0 {
            return 0.0;
        }
        match self.kind {
            Overlap::Img => {
                let lh = a.h_b.min(b.h_b) - a.h_a.max(b.h_a) + one;
                if lh <= 0.0 {
                    return 0.0;
                }
                let inter = lh * lv;
                inter / (a.area + b.area - inter)
            }
            _ => {
                let lh = circular_overlap(a.h_a, a.h_b, b.h_a, b.h_b);
                if lh <= 0.0 {
                    return 0.0;
                }
                let inter = lh * lv;
                inter / (a.area + b.area - inter + IOU_EPS)
            }
        }
    }

    /// IoU of two boxes under this measure, in `[0, 1]`.
    pub fn iou(&self, a: &BBox, b: &BBox) -> f64 {
        self.iou_of(&self.footprint(a), &self.footprint(b))
    }
}

/// Length of the intersection of two arcs `[c - r, c + r]` on a circle of
/// length 2 pi. Wide arcs can meet on both sides of the circle; both pieces
/// count, capped at the shorter arc (docs/method.md §1).
#[inline]
fn circular_overlap(center_a: f64, half_a: f64, center_b: f64, half_b: f64) -> f64 {
    let delta = super::wrap(center_b - center_a);
    let piece = |shift: f64| {
        let lo = (-half_a).max(delta + shift - half_b);
        let hi = half_a.min(delta + shift + half_b);
        (hi - lo).max(0.0)
    };
    let mut total = piece(0.0);
    // The other side of the circle only matters when the arcs are long enough
    // to reach around it; skipping it otherwise keeps the common case cheap.
    if half_a + half_b > std::f64::consts::PI - delta.abs() {
        total += piece(TAU) + piece(-TAU);
    }
    total.min(2.0 * half_a.min(half_b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frame() -> ErpFrame {
        ErpFrame::new(1000.0, 500.0).unwrap()
    }

    /// Dense sampling reference on integer-aligned boxes: one sample per
    /// pixel column (exact for such boxes), four per pixel row (the spherical
    /// band density varies within a row), horizontally periodic where the
    /// measure is.
    fn brute_force_iou(kind: Overlap, a: &BBox, b: &BBox, f: &ErpFrame) -> f64 {
        const ROW_SAMPLES: usize = 4;
        let covers_x = |bx: &BBox, x: f64| match kind {
            Overlap::Img => x >= bx.x && x < bx.x + bx.w,
            _ => (x - bx.x).rem_euclid(f.width) < bx.w,
        };
        let (x_lo, x_hi) = match kind {
            Overlap::Img => (a.x.min(b.x), (a.x + a.w).max(b.x + b.w)),
            _ => (0.0, f.width),
        };
        let (y_lo, y_hi) = (a.y.min(b.y), (a.y + a.h).max(b.y + b.h));
        let rows = (y_hi - y_lo) as usize * ROW_SAMPLES;
        let (mut inter, mut area_a, mut area_b) = (0.0, 0.0, 0.0);
        for iy in 0..rows {
            let y = y_lo + (iy as f64 + 0.5) / ROW_SAMPLES as f64;
            // d(sin phi) = cos(phi) dphi: the spherical band density; rows
            // past a pole (a box hanging off the image) cover no area.
            let weight = if kind == Overlap::Sph { f.phi_of_y(y).clamp(-FRAC_PI_2, FRAC_PI_2).cos() } else { 1.0 };
            let in_a_y = y >= a.y && y < a.y + a.h;
            let in_b_y = y >= b.y && y < b.y + b.h;
            for ix in 0..(x_hi - x_lo) as usize {
                let x = x_lo + ix as f64 + 0.5;
                let ia = in_a_y && covers_x(a, x);
                let ib = in_b_y && covers_x(b, x);
                area_a += if ia { weight } else { 0.0 };
                area_b += if ib { weight } else { 0.0 };
                inter += if ia && ib { weight } else { 0.0 };
            }
        }
        inter / (area_a + area_b - inter)
    }

    #[test]
    fn seam_split_box_overlaps_under_hpv_not_img() {
        let f = frame();
        // One person on the seam, reported as a box hanging off the left edge,
        // against the same person seen from the right edge.
        let track = BBox::new(980.0, 100.0, 40.0, 100.0);
        let left_piece = BBox::new(-20.0, 100.0, 40.0, 100.0);
        let hpv = OverlapMeasure::new(Overlap::Hpv, false, f);
        let img = OverlapMeasure::new(Overlap::Img, false, f);
        assert!((hpv.iou(&track, &left_piece) - 1.0).abs() < 1e-9);
        assert_eq!(img.iou(&track, &left_piece), 0.0);
        // The truncated piece on the opposite edge still overlaps the track.
        let truncated_left = BBox::new(0.0, 100.0, 20.0, 100.0);
        let truncated_right = BBox::new(980.0, 100.0, 20.0, 100.0);
        let expected = 0.5;
        assert!((hpv.iou(&BBox::new(-20.0, 100.0, 40.0, 100.0), &truncated_left) - expected).abs() < 1e-9);
        assert!((hpv.iou(&track, &truncated_right) - expected).abs() < 1e-9);
        assert!(hpv.iou(&track, &truncated_left) > 0.49);
        assert_eq!(img.iou(&track, &truncated_left), 0.0);
    }

    #[test]
    fn wide_boxes_overlap_on_both_sides() {
        let f = frame();
        let m = OverlapMeasure::new(Overlap::Hpv, false, f);
        // 700 px wide boxes centred 500 px apart meet twice around the circle:
        // 200 px on one side and 200 px on the other.
        let a = BBox::new(0.0, 0.0, 700.0, 10.0);
        let b = BBox::new(500.0, 0.0, 700.0, 10.0);
        let inter = 400.0 * 10.0;
        let expected = inter / (2.0 * 7000.0 - inter);
        assert!((m.iou(&a, &b) - expected).abs() < 1e-9, "{} vs {expected}", m.iou(&a, &b));
        assert!((m.iou(&a, &b) - brute_force_iou(Overlap::Hpv, &a, &b, &f)).abs() < 1e-9);
        // a full-width box contains any other box of its rows
        let full = BBox::new(0.0, 0.0, 1000.0, 10.0);
        let small = BBox::new(990.0, 0.0, 50.0, 10.0);
        assert!((m.iou(&full, &small) - 0.05).abs() < 1e-9);
    }

    #[test]
    fn plus_one_pixel_matches_cython_bbox_convention() {
        let m = OverlapMeasure::new(Overlap::Img, true, frame());
        // tlbr (0,0,9,9) and (5,5,14,14): +1 gives 10x10 boxes, 5x5 overlap
        let a = BBox::new(0.0, 0.0, 9.0, 9.0);
        let b = BBox::new(5.0, 5.0, 9.0, 9.0);
        assert!((m.iou(&a, &b) - 25.0 / 175.0).abs() < 1e-12);
        // touching boxes overlap by one pixel under this convention
        let c = BBox::new(9.0, 0.0, 9.0, 9.0);
        assert!((m.iou(&a, &c) - 10.0 / 190.0).abs() < 1e-12);
    }

    #[test]
    fn cyl_equals_hpv_and_sph_weights_latitude() {
        let f = frame();
        let a = BBox::new(100.0, 10.0, 80.0, 200.0);
        let b = BBox::new(130.0, 60.0, 80.0, 200.0);
        let hpv = OverlapMeasure::new(Overlap::Hpv, false, f).iou(&a, &b);
        let cyl = OverlapMeasure::new(Overlap::Cyl, false, f).iou(&a, &b);
        let sph = OverlapMeasure::new(Overlap::Sph, false, f).iou(&a, &b);
        assert!((hpv - cyl).abs() < 1e-9);
        assert!((sph - brute_force_iou(Overlap::Sph, &a, &b, &f)).abs() < 1e-4);
        assert!((sph - hpv).abs() > 1e-3, "near the pole the measures must differ");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn measures_agree_with_dense_sampling(
            kind in prop_oneof![Just(Overlap::Img), Just(Overlap::Hpv), Just(Overlap::Cyl), Just(Overlap::Sph)],
            ax in -100i32..1000, ay in 0i32..400, aw in 1i32..900, ah in 1i32..100,
            dx in -400i32..400, dy in -50i32..50, bw in 1i32..900, bh in 1i32..100,
        ) {
            let f = frame();
            let a = BBox::new(ax as f64, ay as f64, aw as f64, ah as f64);
            let b = BBox::new((ax + dx) as f64, (ay + dy).max(0) as f64, bw as f64, bh as f64);
            let m = OverlapMeasure::new(kind, false, f);
            let exact = m.iou(&a, &b);
            let sampled = brute_force_iou(kind, &a, &b, &f);
            prop_assert!((exact - sampled).abs() < 1e-4, "{kind:?}: {exact} vs sampled {sampled}");
            prop_assert!((m.iou(&b, &a) - exact).abs() < 1e-12, "symmetric");
        }

        #[test]
        fn hpv_equals_planar_iou_away_from_the_seam(
            ax in 100.0f64..500.0, ay in 0.0f64..400.0, aw in 1.0f64..300.0, ah in 1.0f64..100.0,
            dx in -100.0f64..100.0, dy in -50.0f64..50.0, bw in 1.0f64..300.0, bh in 1.0f64..100.0,
        ) {
            let f = frame();
            let a = BBox::new(ax, ay, aw, ah);
            let b = BBox::new(ax + dx, ay + dy, bw, bh);
            let planar = OverlapMeasure::new(Overlap::Img, false, f).iou(&a, &b);
            let hpv = OverlapMeasure::new(Overlap::Hpv, false, f).iou(&a, &b);
            prop_assert!((planar - hpv).abs() <= 1e-9 * planar.max(1e-300) + 1e-12, "{planar} vs {hpv}");
        }
    }
}
