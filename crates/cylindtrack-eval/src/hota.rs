//! HOTA (Luiten et al., IJCV 2021) as TrackEval's `metrics/hota.py`
//! computes it.
//!
//! For each localisation threshold alpha in {0.05, 0.10, ..., 0.95}:
//! - a global alignment score between every GT id g and tracker id p,
//!   `A(g, p) = sum_t S_t(g, p) / (|g| + |p| - sum_t S_t(g, p))`, where
//!   `S_t` is the frame's similarity normalised as a soft IoU of the
//!   frame's similarity row and column, is accumulated over the sequence;
//! - each frame is matched optimally on `A(g, p) * sim(g, p)`, and a pair
//!   counts as a true positive at alpha when `sim >= alpha`;
//! - `DetA = |TP| / (|TP| + |FN| + |FP|)`,
//!   `AssA = 1/|TP| sum_{c in TP} A(c)` with `A(c) = |TPA| / (|TPA| + |FNA| + |FPA|)`,
//!   `HOTA = sqrt(DetA * AssA)`, and the reported value is the mean over
//!   alpha.

use super::data::SequenceData;
use super::lsap::linear_sum_assignment;
use super::numeric::{mean, pairwise_sum, row_and_column_sums};

/// Number of alpha thresholds.
pub const NUM_ALPHAS: usize = 19;

/// `numpy.arange(0.05, 0.99, 0.05)`: numpy fills `start + i * step`.
pub fn alphas() -> [f64; NUM_ALPHAS] {
    std::array::from_fn(|i| 0.05 + i as f64 * 0.05)
}

type PerAlpha = [f64; NUM_ALPHAS];

/// Every field TrackEval's HOTA reports, per alpha where it is an array.
#[derive(Debug, Clone, PartialEq)]
pub struct Hota {
    pub hota_tp: [u64; NUM_ALPHAS],
    pub hota_fn: [u64; NUM_ALPHAS],
    pub hota_fp: [u64; NUM_ALPHAS],
    pub hota: PerAlpha,
    pub det_a: PerAlpha,
    pub ass_a: PerAlpha,
    pub det_re: PerAlpha,
    pub det_pr: PerAlpha,
    pub ass_re: PerAlpha,
    pub ass_pr: PerAlpha,
    pub loc_a: PerAlpha,
    pub owta: PerAlpha,
    /// HOTA and LocA at alpha = 0.05, and their product.
    pub hota0: f64,
    pub loc_a0: f64,
    pub hota_loc_a0: f64,
}

impl Hota {
    fn zero() -> Self {
        let z = [0.0; NUM_ALPHAS];
        Self {
            hota_tp: [0; NUM_ALPHAS],
            hota_fn: [0; NUM_ALPHAS],
            hota_fp: [0; NUM_ALPHAS],
            hota: z,
            det_a: z,
            ass_a: z,
            det_re: z,
            det_pr: z,
            ass_re: z,
            ass_pr: z,
            loc_a: z,
            owta: z,
            hota0: 0.0,
            loc_a0: 0.0,
            hota_loc_a0: 0.0,
        }
    }

    /// The summary value of an array field: its mean over alpha.
    pub fn mean_of(field: &PerAlpha) -> f64 {
        mean(field)
    }

    /// Fields that only depend on the counts and on AssA/LocA, shared by the
    /// per-sequence and the combined computation.
    fn finish(&mut self) {
        for a in 0..NUM_ALPHAS {
            let (tp, fne, fp) = (self.hota_tp[a] as f64, self.hota_fn[a] as f64, self.hota_fp[a] as f64);
            self.det_re[a] = tp / (tp + fne).max(1.0);
            self.det_pr[a] = tp / (tp + fp).max(1.0);
            self.det_a[a] = tp / (tp + fne + fp).max(1.0);
            self.hota[a] = (self.det_a[a] * self.ass_a[a]).sqrt();
            self.owta[a] = (self.det_re[a] * self.ass_a[a]).sqrt();
        }
        self.hota0 = self.hota[0];
        self.loc_a0 = self.loc_a[0];
        self.hota_loc_a0 = self.hota0 * self.loc_a0;
    }
}

/// HOTA of one sequence.
pub fn eval_sequence(data: &SequenceData) -> Hota {
    let mut res = Hota::zero();
    // An empty side: everything is a miss (or a false positive) and LocA is
    // defined as 1; TrackEval returns before computing the other fields.
    if data.num_tracker_dets == 0 || data.num_gt_dets == 0 {
        let n = if data.num_tracker_dets == 0 { data.num_gt_dets } else { data.num_tracker_dets } as u64;
        if data.num_tracker_dets == 0 {
            res.hota_fn = [n; NUM_ALPHAS];
        } else {
            res.hota_fp = [n; NUM_ALPHAS];
        }
        res.loc_a = [1.0; NUM_ALPHAS];
        res.loc_a0 = 1.0;
        return res;
    }

    let (n_gt, n_tr) = (data.num_gt_ids(), data.num_tracker_ids());
    let eps = f64::EPSILON;

    // Global alignment: potential matches weighted by the soft per-frame
    // IoU S_t(g, p) = sim / (row sum + column sum - sim).
    let mut potential = vec![0.0f64; n_gt * n_tr];
    let mut gt_count = vec![0.0f64; n_gt];
    let mut tr_count = vec![0.0f64; n_tr];
    for step in &data.timesteps {
        let (n, m) = (step.gt_ids.len(), step.tracker_ids.len());
        if n > 0 && m > 0 {
            let (row_sums, col_sums) = row_and_column_sums(n, m, &step.similarity);
            for (i, &g) in step.gt_ids.iter().enumerate() {
                for (j, &p) in step.tracker_ids.iter().enumerate() {
                    let s = step.similarity[i * m + j];
                    let denom = col_sums[j] + row_sums[i] - s;
                    let soft = if denom > 0.0 + eps { s / denom } else { 0.0 };
                    potential[g * n_tr + p] += soft;
                }
            }
        }
        for &g in &step.gt_ids {
            gt_count[g] += 1.0;
        }
        for &p in &step.tracker_ids {
            tr_count[p] += 1.0;
        }
    }
    let alignment: Vec<f64> = (0..n_gt * n_tr)
        .map(|k| {
            let (g, p) = (k / n_tr, k % n_tr);
            potential[k] / (gt_count[g] + tr_count[p] - potential[k])
        })
        .collect();

    let alphas = alphas();
    // Matched pairs per alpha, kept sparse: TrackEval's dense gt x tracker
    // matrix per alpha is 19 times the alignment matrix and almost all zero.
    // Summing only the non-zero terms regroups numpy's pairwise sum, which
    // moves AssA by at most a few ulps; nothing is decided on it.
    let mut slot_of_pair = vec![u32::MAX; n_gt * n_tr];
    let mut matches: Vec<((usize, usize), [u32; NUM_ALPHAS])> = Vec::new();
    let mut loc_sum = [0.0f64; NUM_ALPHAS];
    let mut score = Vec::new();
    for step in &data.timesteps {
        let (n, m) = (step.gt_ids.len(), step.tracker_ids.len());
        if n == 0 || m == 0 {
            for a in 0..NUM_ALPHAS {
                res.hota_fp[a] += m as u64;
                res.hota_fn[a] += n as u64;
            }
            continue;
        }
        score.clear();
        for (i, &g) in step.gt_ids.iter().enumerate() {
            for (j, &p) in step.tracker_ids.iter().enumerate() {
                score.push(-(alignment[g * n_tr + p] * step.similarity[i * m + j]));
            }
        }
        let pairs = linear_sum_assignment(n, m, &score);
        // A pair that is a TP at alpha is one at every smaller alpha, so each
        // pair is looked up once and counted for the alphas it passes. Per
        // alpha, the frame's similarities are summed in pair order and then
        // added to the running total, as TrackEval's sum() does.
        let mut matched = [0u64; NUM_ALPHAS];
        let mut frame_loc = [0.0f64; NUM_ALPHAS];
        for &(i, j) in &pairs {
            let s = step.similarity[i * m + j];
            let passed = alphas.iter().take_while(|&&alpha| s >= alpha - eps).count();
            if passed == 0 {
                continue;
            }
            let (g, p) = (step.gt_ids[i], step.tracker_ids[j]);
            let slot = &mut slot_of_pair[g * n_tr + p];
            if *slot == u32::MAX {
                *slot = matches.len() as u32;
                matches.push(((g, p), [0; NUM_ALPHAS]));
            }
            let counts = &mut matches[*slot as usize].1;
            for a in 0..passed {
                matched[a] += 1;
                frame_loc[a] += s;
                counts[a] += 1;
            }
        }
        for a in 0..NUM_ALPHAS {
            if matched[a] > 0 {
                loc_sum[a] += frame_loc[a];
            }
            res.hota_tp[a] += matched[a];
            res.hota_fn[a] += n as u64 - matched[a];
            res.hota_fp[a] += m as u64 - matched[a];
        }
    }

    // AssA, AssRe, AssPr per alpha: each matched pair c = (g, p) weighs its
    // association score by its own number of matches, over all TPs.
    // Row-major order, as numpy walks the dense matrix.
    matches.sort_unstable_by_key(|m| m.0);
    let mut terms_a = Vec::with_capacity(matches.len());
    let mut terms_re = Vec::with_capacity(matches.len());
    let mut terms_pr = Vec::with_capacity(matches.len());
    for a in 0..NUM_ALPHAS {
        terms_a.clear();
        terms_re.clear();
        terms_pr.clear();
        for (key, counts) in &matches {
            let c = counts[a] as f64;
            if c == 0.0 {
                continue;
            }
            let (g, p) = (gt_count[key.0], tr_count[key.1]);
            terms_a.push(c * (c / (g + p - c).max(1.0)));
            terms_re.push(c * (c / g.max(1.0)));
            terms_pr.push(c * (c / p.max(1.0)));
        }
        let tp = (res.hota_tp[a] as f64).max(1.0);
        res.ass_a[a] = pairwise_sum(&terms_a) / tp;
        res.ass_re[a] = pairwise_sum(&terms_re) / tp;
        res.ass_pr[a] = pairwise_sum(&terms_pr) / tp;
        res.loc_a[a] = loc_sum[a].max(1e-10) / (res.hota_tp[a] as f64).max(1e-10);
    }
    res.finish();
    res
}

/// Several sequences as one: counts summed, AssA/AssRe/AssPr and LocA
/// averaged with the sequences' TP counts as weights, HOTA recomputed.
pub fn combine(all: &[Hota]) -> Hota {
    let mut res = Hota::zero();
    for a in 0..NUM_ALPHAS {
        res.hota_tp[a] = all.iter().map(|r| r.hota_tp[a]).sum();
        res.hota_fn[a] = all.iter().map(|r| r.hota_fn[a]).sum();
        res.hota_fp[a] = all.iter().map(|r| r.hota_fp[a]).sum();
        let weighted = |f: fn(&Hota) -> &PerAlpha| {
            all.iter().fold(0.0, |s, r| s + f(r)[a] * r.hota_tp[a] as f64) / (res.hota_tp[a] as f64).max(1.0)
        };
        res.ass_re[a] = weighted(|r| &r.ass_re);
        res.ass_pr[a] = weighted(|r| &r.ass_pr);
        res.ass_a[a] = weighted(|r| &r.ass_a);
        let loc = all.iter().fold(0.0, |s, r| s + r.loc_a[a] * r.hota_tp[a] as f64);
        res.loc_a[a] = loc.max(1e-10) / (res.hota_tp[a] as f64).max(1e-10);
    }
    res.finish();
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::data::sequence_of_frames as data;

    #[test]
    fn alpha_grid() {
        let a = alphas();
        assert_eq!(a[0], 0.05);
        assert_eq!(a[18], 0.9500000000000001, "numpy's arange value");
    }

    #[test]
    fn perfect_tracking_scores_one() {
        let d = data(&[(&[0, 1], &[0, 1], &[1.0, 0.0, 0.0, 1.0]), (&[0, 1], &[0, 1], &[1.0, 0.0, 0.0, 1.0])]);
        let h = eval_sequence(&d);
        assert_eq!(h.hota, [1.0; NUM_ALPHAS]);
        assert_eq!(h.hota_tp, [4; NUM_ALPHAS]);
        assert_eq!(h.loc_a, [1.0; NUM_ALPHAS]);
    }

    #[test]
    fn an_id_switch_halves_association() {
        // One object, tracked as id 0 then id 1, two frames each.
        let d = data(&[(&[0], &[0], &[1.0]), (&[0], &[0], &[1.0]), (&[0], &[1], &[1.0]), (&[0], &[1], &[1.0])]);
        let h = eval_sequence(&d);
        assert_eq!(h.det_a, [1.0; NUM_ALPHAS]);
        // Each pair: 2 matches of |g| = 4, |p| = 2: A = 2 / (4 + 2 - 2) = 0.5.
        assert_eq!(h.ass_a, [0.5; NUM_ALPHAS]);
        assert_eq!(h.ass_pr, [1.0; NUM_ALPHAS]);
        assert_eq!(h.ass_re, [0.5; NUM_ALPHAS]);
        assert!((Hota::mean_of(&h.hota) - 0.5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn localisation_threshold_splits_tp_and_fp() {
        let d = data(&[(&[0], &[0], &[0.5])]);
        let h = eval_sequence(&d);
        // sim 0.5 passes alpha 0.05 ... 0.50 (10 thresholds, eps included).
        assert_eq!(h.hota_tp.iter().filter(|&&t| t == 1).count(), 10);
        assert_eq!(h.hota_fn[18], 1);
        assert_eq!(h.hota_fp[18], 1);
    }

    #[test]
    fn empty_sides_follow_trackeval() {
        let h = eval_sequence(&data(&[(&[0], &[], &[])]));
        assert_eq!(h.hota_fn, [1; NUM_ALPHAS]);
        assert_eq!(h.loc_a, [1.0; NUM_ALPHAS]);
        assert_eq!(h.hota, [0.0; NUM_ALPHAS]);
        let h = eval_sequence(&data(&[(&[], &[0, 1], &[])]));
        assert_eq!(h.hota_fp, [2; NUM_ALPHAS]);
    }

    #[test]
    fn combining_weights_association_by_tp() {
        let a = eval_sequence(&data(&[(&[0], &[0], &[1.0]), (&[0], &[1], &[1.0])]));
        let b = eval_sequence(&data(&[(&[0], &[0], &[1.0]), (&[0], &[0], &[1.0])]));
        let c = combine(&[a.clone(), b.clone()]);
        assert_eq!(c.hota_tp, [4; NUM_ALPHAS]);
        assert_eq!(c.ass_a[0], (a.ass_a[0] * 2.0 + b.ass_a[0] * 2.0) / 4.0);
        assert_eq!(c.hota[0], (c.det_a[0] * c.ass_a[0]).sqrt());
    }
}
