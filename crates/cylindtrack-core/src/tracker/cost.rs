//! Association costs (docs/method.md §5) and the search for feasible pairs.
//!
//! The first stage's cost fuses overlap, depth, angle, appearance and score:
//!
//! ```text
//! C_hp     = 1 - IoU_G
//! C_dhp    = (1 - lambda_z) C_hp + lambda_z C_z          (both sides have depth)
//! C_assoc  = (1 - lambda_theta) C_dhp + lambda_theta |wrap(theta_i - theta_j)| / pi
//! C        = (1 - lambda_a) C_assoc + lambda_a (1 - cos) / 2   (both have embeddings)
//! C~       = 1 - (1 - C) s_j
//! ```
//!
//! Only pairs with `C~ <= tau` can be chosen. Instead of evaluating every
//! pair, columns are sorted by longitude and each row looks only at the
//! longitudes where a feasible pair can lie: where the boxes can overlap, or,
//! if the weights allow a pair with zero overlap to pass (depth and angle
//! agreeing), within the angle that the bound below permits. The bound is a
//! necessary condition, so the search is exact.

use super::assign::Edge;
use crate::geometry::{Footprint, OverlapMeasure, wrap};
use std::f64::consts::PI;

/// Guards the depth normaliser (the paper's epsilon).
const DEPTH_NORM_EPS: f64 = 1e-12;
/// Absorbs rounding in the window bounds; candidates are re-checked exactly.
const WINDOW_SLACK: f64 = 1e-9;

/// One side of a cost matrix, prepared once per frame.
#[derive(Debug, Clone)]
pub(crate) struct Party<'a> {
    pub footprint: Footprint,
    /// Longitude, wrapped to `[-pi, pi)`.
    pub theta: f64,
    pub depth: Option<f64>,
    /// A track's predicted depth innovation standard deviation,
    /// `sqrt(P_d + R_d)` of its DTM filter; the gated depth cost measures
    /// depth differences in it. `None` on detections.
    pub depth_sd: Option<f64>,
    pub score: f64,
    pub embedding: Option<&'a [f32]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum CostKind {
    /// Stage 1 and unconfirmed tracks: every term, with confidence fusion.
    Fused,
    /// Stage 2 and duplicate suppression: `1 - IoU_G` alone.
    OverlapOnly,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct CostModel {
    pub measure: OverlapMeasure,
    pub lambda_z: f64,
    pub lambda_theta: f64,
    pub lambda_a: f64,
    pub depth_cost_scale: Option<f64>,
    /// `depth_gate`: depth as a gate in innovation standard deviations and
    /// an additive tie-breaker, instead of the paper's normalised mixture.
    pub depth_gate: Option<f64>,
    pub fuse_score: bool,
}

/// Per-matrix constants: the depth normaliser and which terms are live.
struct Matrix {
    kind: CostKind,
    depth_norm: Option<f64>,
    /// The gate of the gated depth cost, when it is live in this matrix.
    depth_gate: Option<f64>,
}

impl CostModel {
    fn prepare(&self, kind: CostKind, rows: &[Party], cols: &[Party]) -> Matrix {
        if kind == CostKind::OverlapOnly {
            return Matrix { kind, depth_norm: None, depth_gate: None };
        }
        if self.depth_gate.is_some() {
            return Matrix { kind, depth_norm: None, depth_gate: self.depth_gate };
        }
        if self.lambda_z == 0.0 {
            return Matrix { kind, depth_norm: None, depth_gate: None };
        }
        let range = |side: &[Party]| {
            side.iter()
                .filter_map(|p| p.depth)
                .fold(None, |acc: Option<(f64, f64)>, d| Some(acc.map_or((d, d), |(lo, hi)| (lo.min(d), hi.max(d)))))
        };
        let depth_norm = match (range(rows), range(cols)) {
            (Some((rlo, rhi)), Some((clo, chi))) => Some(match self.depth_cost_scale {
                Some(scale) => scale,
                // max over pairs |d_p - d_q| is reached at the extremes.
                None => (rhi - clo).max(chi - rlo).max(DEPTH_NORM_EPS),
            }),
            _ => None,
        };
        Matrix { kind, depth_norm, depth_gate: None }
    }

    #[cfg(test)]
    fn pair(&self, m: &Matrix, r: &Party, c: &Party) -> f64 {
        let iou = self.measure.iou_of(&r.footprint, &c.footprint);
        self.pair_with_iou(m, r, c, iou, wrap(r.theta - c.theta).abs())
    }

    /// `angle_apart` is `|wrap(theta_r - theta_c)|`, which the caller has
    /// already computed for its window test.
    #[inline]
    fn pair_with_iou(&self, m: &Matrix, r: &Party, c: &Party, iou: f64, angle_apart: f64) -> f64 {
        let embeddings = r.embedding.zip(c.embedding);
        self.combine(m, 1.0 - iou, (r.depth, r.depth_sd), c.depth, angle_apart, embeddings, c.score)
    }

    /// The cost from its terms, in the order of the module's formulas (the
    /// windowed search and the dense reference must agree to the bit).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn combine(
        &self,
        m: &Matrix,
        c_hp: f64,
        (row_depth, row_depth_sd): (Option<f64>, Option<f64>),
        col_depth: Option<f64>,
        angle_apart: f64,
        embeddings: Option<(&[f32], &[f32])>,
        col_score: f64,
    ) -> f64 {
        if m.kind == CostKind::OverlapOnly {
            return c_hp;
        }
        let mut cost = c_hp;
        if let (Some(norm), Some(dr), Some(dc)) = (m.depth_norm, row_depth, col_depth) {
            cost = (1.0 - self.lambda_z) * cost + self.lambda_z * (dr - dc).abs() / norm;
        }
        if let (Some(gate), Some(dr), Some(sd), Some(dc)) = (m.depth_gate, row_depth, row_depth_sd, col_depth) {
            // Added, not mixed: a depth that agrees never lowers the overlap
            // cost, so the gate tau stays where overlap alone puts it.
            let z = (dr - dc).abs() / sd;
            if z > gate {
                return f64::INFINITY;
            }
            cost += self.lambda_z * (z / gate) * (z / gate);
        }
        if self.lambda_theta > 0.0 {
            cost = (1.0 - self.lambda_theta) * cost + self.lambda_theta * angle_apart / PI;
        }
        if self.lambda_a > 0.0
            && let Some((er, ec)) = embeddings
        {
            let cos: f32 = er.iter().zip(ec).map(|(a, b)| a * b).sum();
            cost = (1.0 - self.lambda_a) * cost + self.lambda_a * (1.0 - cos as f64) / 2.0;
        }
        if self.fuse_score { 1.0 - (1.0 - cost) * col_score } else { cost }
    }

    /// Largest |wrap(theta_i - theta_j)| at which a pair with zero overlap can
    /// still have cost <= tau; `None` when no zero-overlap pair can, `Some(pi)`
    /// or more when any angle can.
    fn zero_overlap_angle_reach(&self, m: &Matrix, cols: &[Party], any_embedding: bool, tau: f64) -> Option<f64> {
        if m.kind == CostKind::OverlapOnly {
            return (tau >= 1.0).then_some(PI);
        }
        let max_score = if self.fuse_score { cols.iter().map(|c| c.score).fold(0.0, f64::max) } else { 1.0 };
        if max_score <= 0.0 {
            return None;
        }
        // Largest pre-fusion cost that fuses to <= tau.
        let budget = 1.0 - (1.0 - tau) / max_score;
        let lambda_z = if m.depth_norm.is_some() { self.lambda_z } else { 0.0 };
        let lambda_a = if any_embedding { self.lambda_a } else { 0.0 };
        if lambda_a >= 1.0 {
            return Some(PI);
        }
        // With C_hp = 1, C_z >= 0 and C_app >= 0:
        // C >= (1 - lambda_a) [(1 - lambda_theta)(1 - lambda_z) + lambda_theta C_theta].
        let without_angle = (1.0 - self.lambda_theta) * (1.0 - lambda_z);
        let slack = budget / (1.0 - lambda_a) - without_angle;
        if slack < -WINDOW_SLACK {
            return None;
        }
        if self.lambda_theta == 0.0 {
            return Some(PI);
        }
        Some((slack / self.lambda_theta + WINDOW_SLACK) * PI)
    }

    /// All pairs with cost <= tau, found without evaluating pairs that cannot
    /// be feasible.
    pub fn feasible_edges(&self, kind: CostKind, rows: &[Party], cols: &[Party], tau: f64) -> Vec<Edge> {
        let mut edges = Vec::new();
        if rows.is_empty() || cols.is_empty() {
            return edges;
        }
        let m = self.prepare(kind, rows, cols);
        let any_embedding = rows.iter().any(|r| r.embedding.is_some()) && cols.iter().any(|c| c.embedding.is_some());
        let zero_overlap_reach = self.zero_overlap_angle_reach(&m, cols, any_embedding, tau);
        let zero_overlap_can_pass = zero_overlap_reach.is_some();
        let angle_reach = zero_overlap_reach.unwrap_or(0.0);
        let periodic = self.measure.kind.is_periodic();
        // Horizontal half extents in radians.
        let to_radians = if periodic { 1.0 } else { self.measure.frame.radians_per_pixel() };
        let plus_one = if self.measure.plus_one_pixel { to_radians } else { 0.0 };
        let half = |p: &Party| p.footprint.horizontal_half_extent(periodic) * to_radians;
        let max_col_half = cols.iter().map(half).fold(0.0, f64::max);

        // Columns sorted by longitude, with what the quick vertical test
        // needs stored beside the key so the scan stays in one cache line.
        let one = if self.measure.plus_one_pixel { 1.0 } else { 0.0 };
        let mut sorted: Vec<SortedColumn> = cols
            .iter()
            .enumerate()
            .map(|(index, c)| {
                let (v_lo, v_hi) = c.footprint.vertical_extent();
                SortedColumn { theta: c.theta, v_lo, v_hi, depth: c.depth, score: c.score, index }
            })
            .collect();
        sorted.sort_unstable_by(|a, b| a.theta.total_cmp(&b.theta));

        if zero_overlap_can_pass {
            // Most pairs will be feasible: one allocation instead of doublings.
            edges.reserve(rows.len() * cols.len());
        }
        for (r, row) in rows.iter().enumerate() {
            let (row_v_lo, row_v_hi) = row.footprint.vertical_extent();
            // `overlap_reach`: beyond this longitude distance the boxes cannot
            // overlap, so IoU is known to be 0 without computing it.
            let overlap_reach = half(row) + max_col_half + plus_one + WINDOW_SLACK;
            let reach = overlap_reach.max(angle_reach + WINDOW_SLACK);
            let mut spans: [&[SortedColumn]; 2] = [&[], &[]];
            if reach >= PI {
                spans[0] = &sorted;
            } else {
                for (span, (lo, hi)) in spans.iter_mut().zip(circular_window(row.theta, reach)) {
                    let start = sorted.partition_point(|c| c.theta < lo);
                    let end = sorted.partition_point(|c| c.theta <= hi);
                    *span = &sorted[start..end];
                }
            }
            // Loop bodies inlined: on frames with depth nearly every pair is
            // visited, and a call per pair cost more than the pair.
            if zero_overlap_can_pass && !any_embedding {
                // Every visited pair is a candidate: no early exits, and for
                // pairs that cannot overlap nothing to read beyond the sorted
                // column.
                for column in spans.iter().flat_map(|span| span.iter()) {
                    let angle_apart = wrap(row.theta - column.theta).abs();
                    let c_hp = if overlap_possible(row_v_lo, row_v_hi, column, one, angle_apart, overlap_reach) {
                        1.0 - self.measure.iou_of(&row.footprint, &cols[column.index].footprint)
                    } else {
                        1.0
                    };
                    let cost = self.combine(
                        &m,
                        c_hp,
                        (row.depth, row.depth_sd),
                        column.depth,
                        angle_apart,
                        None,
                        column.score,
                    );
                    if cost <= tau {
                        edges.push(Edge { row: r, col: column.index, cost });
                    }
                }
                continue;
            }
            for column in spans.iter().flat_map(|span| span.iter()) {
                let angle_apart = wrap(row.theta - column.theta).abs();
                let apart = !overlap_possible(row_v_lo, row_v_hi, column, one, angle_apart, overlap_reach);
                if apart && !zero_overlap_can_pass {
                    continue;
                }
                let c = column.index;
                let iou = if apart { 0.0 } else { self.measure.iou_of(&row.footprint, &cols[c].footprint) };
                if iou == 0.0 && !zero_overlap_can_pass {
                    continue;
                }
                let cost = self.pair_with_iou(&m, row, &cols[c], iou, angle_apart);
                if cost <= tau {
                    edges.push(Edge { row: r, col: c, cost });
                }
            }
        }
        edges
    }

    /// The full matrix, every pair evaluated (tests and small frames).
    #[cfg(test)]
    pub fn dense(&self, kind: CostKind, rows: &[Party], cols: &[Party]) -> Vec<f64> {
        let m = self.prepare(kind, rows, cols);
        rows.iter().flat_map(|r| cols.iter().map(|c| self.pair(&m, r, c)).collect::<Vec<_>>()).collect()
    }
}

/// Whether the boxes can overlap: their vertical extents meet and their
/// longitudes are within `overlap_reach`. Plain comparisons, not
/// `f64::min`/`max`: the extents are finite (validated boxes), and the NaN
/// handling of those was measurable in the pair loop.
#[inline(always)]
fn overlap_possible(
    row_v_lo: f64,
    row_v_hi: f64,
    column: &SortedColumn,
    one: f64,
    angle_apart: f64,
    overlap_reach: f64,
) -> bool {
    let top = if row_v_hi < column.v_hi { row_v_hi } else { column.v_hi };
    let bottom = if row_v_lo > column.v_lo { row_v_lo } else { column.v_lo };
    top - bottom + one > 0.0 && angle_apart <= overlap_reach
}

struct SortedColumn {
    theta: f64,
    v_lo: f64,
    v_hi: f64,
    depth: Option<f64>,
    score: f64,
    index: usize,
}

/// The one or two closed longitude ranges within `reach < pi` of `center`.
pub(crate) fn circular_window(center: f64, reach: f64) -> impl Iterator<Item = (f64, f64)> {
    let (lo, hi) = (center - reach, center + reach);
    let (first, second) = if lo < -PI {
        ((-PI, hi), Some((lo + 2.0 * PI, PI)))
    } else if hi >= PI {
        ((lo, PI), Some((-PI, hi - 2.0 * PI)))
    } else {
        ((lo, hi), None)
    };
    std::iter::once(first).chain(second)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{BBox, ErpFrame, Overlap};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn party(m: &OverlapMeasure, b: BBox, depth: Option<f64>, score: f64) -> Party<'static> {
        Party {
            footprint: m.footprint(&b),
            theta: wrap(m.frame.theta_of_x(b.x_center())),
            depth,
            depth_sd: None,
            score,
            embedding: None,
        }
    }

    fn model(kind: Overlap, lambda_z: f64, lambda_theta: f64) -> CostModel {
        let frame = ErpFrame::new(2000.0, 1000.0).unwrap();
        CostModel {
            measure: OverlapMeasure::new(kind, kind == Overlap::Img, frame),
            lambda_z,
            lambda_theta,
            lambda_a: 0.0,
            depth_cost_scale: None,
            depth_gate: None,
            fuse_score: true,
        }
    }

    #[test]
    fn fused_cost_by_hand() {
        let m = model(Overlap::Hpv, 0.2, 0.1);
        // identical boxes: C_hp = 0; depths 10 vs 12 with the matrix's
        // largest difference 4 (track 14 vs detection 10 below) -> C_z = 0.5
        let b = BBox::new(100.0, 100.0, 50.0, 100.0);
        let rows = [party(&m.measure, b, Some(12.0), 1.0), party(&m.measure, b, Some(14.0), 1.0)];
        let cols = [party(&m.measure, b, Some(10.0), 0.9)];
        let dense = m.dense(CostKind::Fused, &rows, &cols);
        let c_dhp = 0.8 * 0.0 + 0.2 * (2.0 / 4.0);
        let c_assoc = 0.9 * c_dhp + 0.1 * 0.0;
        assert!((dense[0] - (1.0 - (1.0 - c_assoc) * 0.9)).abs() < 1e-12);
        // without depth on the detection the pair uses C_hp alone
        let cols = [party(&m.measure, b, None, 0.9)];
        let dense = m.dense(CostKind::Fused, &rows, &cols);
        assert!((dense[0] - (1.0 - 0.9)).abs() < 1e-12);
    }

    #[test]
    fn zero_overlap_pair_can_match_when_depth_and_angle_agree() {
        let m = model(Overlap::Hpv, 0.2, 0.1);
        let rows = [
            party(&m.measure, BBox::new(100.0, 100.0, 20.0, 50.0), Some(5.0), 1.0),
            party(&m.measure, BBox::new(1000.0, 100.0, 20.0, 50.0), Some(50.0), 1.0),
        ];
        let cols = [party(&m.measure, BBox::new(125.0, 100.0, 20.0, 50.0), Some(5.0), 1.0)];
        let edges = m.feasible_edges(CostKind::Fused, &rows, &cols, 0.8);
        // C = 0.9 * 0.8 + 0.1 * (25 / 1000) = 0.7225 <= 0.8
        assert_eq!(edges.len(), 1);
        assert_eq!((edges[0].row, edges[0].col), (0, 0));
        assert!((edges[0].cost - 0.7225).abs() < 1e-9);
    }

    #[test]
    fn gated_depth_refuses_beyond_the_gate_and_only_adds_within_it() {
        let m = CostModel { lambda_z: 0.05, depth_gate: Some(3.0), ..model(Overlap::Hpv, 0.0, 0.0) };
        let b = BBox::new(100.0, 100.0, 50.0, 100.0);
        let shifted = BBox::new(110.0, 100.0, 50.0, 100.0);
        // Innovation sd 0.5 m: 1.0 m apart is z = 2 (inside), 2.0 m is z = 4.
        let track = |d: f64| Party { depth_sd: Some(0.5), ..party(&m.measure, b, Some(d), 1.0) };
        let rows = [track(5.0), track(6.0)];
        // A far-off detection does not change the other pairs' cost, as the
        // paper's normalisation by the largest difference would.
        let cols = [party(&m.measure, shifted, Some(4.0), 0.9), party(&m.measure, b, Some(40.0), 0.9)];
        let dense = m.dense(CostKind::Fused, &rows, &cols);
        let iou = m.measure.iou_of(&rows[0].footprint, &cols[0].footprint);
        let expected = 1.0 - (1.0 - ((1.0 - iou) + 0.05 * (2.0 / 3.0) * (2.0 / 3.0))) * 0.9;
        assert!((dense[0] - expected).abs() < 1e-12, "{} vs {expected}", dense[0]);
        assert_eq!(dense[2], f64::INFINITY, "z = 4 is beyond the gate of 3");
        assert_eq!(dense[1], f64::INFINITY);
        // Depth that agrees exactly costs what overlap alone costs: the
        // gate tau is not loosened.
        let same = [party(&m.measure, shifted, Some(5.0), 0.9)];
        let alone = CostModel { depth_gate: None, lambda_z: 0.0, ..m };
        assert_eq!(m.dense(CostKind::Fused, &rows[..1], &same), alone.dense(CostKind::Fused, &rows[..1], &same));
        // A track without a known depth spread is not gated.
        let unknown = [party(&m.measure, b, Some(5.0), 1.0)];
        assert!(m.dense(CostKind::Fused, &unknown, &cols[1..])[0].is_finite());
    }

    #[test]
    fn windowed_search_finds_exactly_the_dense_feasible_pairs() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for trial in 0..60 {
            let kind = [Overlap::Img, Overlap::Hpv, Overlap::Cyl, Overlap::Sph][trial % 4];
            let (lz, lt) = [(0.0, 0.0), (0.2, 0.1), (0.5, 0.05), (0.2, 0.0), (0.0, 0.3)][trial % 5];
            let gate = (trial % 7 < 3).then_some(2.5);
            let m = CostModel { depth_gate: gate, ..model(kind, lz, lt) };
            let with_depth = trial % 3 != 0;
            let mk = |rng: &mut ChaCha8Rng| {
                let w = rng.random_range(5.0..200.0);
                let b = BBox::new(
                    rng.random_range(-100.0..2000.0),
                    rng.random_range(0.0..900.0),
                    w,
                    rng.random_range(10.0..300.0),
                );
                let d = with_depth.then(|| rng.random_range(1.0..20.0));
                party(&m.measure, b, d, rng.random_range(0.3..1.0))
            };
            let rows: Vec<Party> = (0..rng.random_range(0..120))
                .map(|_| {
                    let sd = rng.random_range(0.2..3.0);
                    Party { depth_sd: Some(sd), ..mk(&mut rng) }
                })
                .collect();
            let cols: Vec<Party> = (0..rng.random_range(0..120)).map(|_| mk(&mut rng)).collect();
            for (kind, tau) in [(CostKind::Fused, 0.8), (CostKind::OverlapOnly, 0.5), (CostKind::Fused, 0.7)] {
                let dense = m.dense(kind, &rows, &cols);
                let mut expected: Vec<(usize, usize)> = Vec::new();
                for r in 0..rows.len() {
                    for c in 0..cols.len() {
                        if dense[r * cols.len() + c] <= tau {
                            expected.push((r, c));
                        }
                    }
                }
                let mut got: Vec<(usize, usize)> =
                    m.feasible_edges(kind, &rows, &cols, tau).iter().map(|e| (e.row, e.col)).collect();
                got.sort_unstable();
                assert_eq!(got, expected, "trial {trial} {kind:?}");
            }
        }
    }
}
