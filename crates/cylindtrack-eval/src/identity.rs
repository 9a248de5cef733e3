//! Identity metrics (Ristani et al., ECCV-W 2016) as TrackEval's
//! `metrics/identity.py` computes them.
//!
//! Every GT trajectory is assigned to at most one predicted trajectory for
//! the whole sequence, so as to maximise the number of frames where the two
//! overlap with IoU >= 0.5 (IDTP). `IDFN = |GT dets| - IDTP`,
//! `IDFP = |tracker dets| - IDTP`, `IDF1 = 2 IDTP / (2 IDTP + IDFP + IDFN)`.
//!
//! TrackEval solves a `(G + P) x (G + P)` min-cost assignment with fn/fp
//! blocks and 1e10 barriers. Its total cost is `|GT| + |tracker| - 2 IDTP`,
//! so its optimum is exactly the maximum-weight matching on the potential
//! match counts, which is what is solved here on the `G x P` matrix: the
//! counts are integers (exact in f64), so both give the same IDTP whatever
//! ties either solver breaks, at a fraction of the cost for trackers with
//! many short tracks.

use super::data::SequenceData;
use super::lsap::linear_sum_assignment;

/// TrackEval's default similarity threshold for an identity match.
pub const THRESHOLD: f64 = 0.5;

/// Every field TrackEval's Identity reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Identity {
    pub idtp: u64,
    pub idfn: u64,
    pub idfp: u64,
    pub idf1: f64,
    pub idr: f64,
    pub idp: f64,
}

impl Identity {
    fn finish(&mut self) {
        let (tp, fne, fp) = (self.idtp as f64, self.idfn as f64, self.idfp as f64);
        self.idr = tp / (tp + fne).max(1.0);
        self.idp = tp / (tp + fp).max(1.0);
        self.idf1 = tp / (tp + 0.5 * fp + 0.5 * fne).max(1.0);
    }
}

/// Identity metrics of one sequence.
pub fn eval_sequence(data: &SequenceData) -> Identity {
    // TrackEval returns the counts alone when a side is empty.
    if data.num_tracker_dets == 0 {
        return Identity { idfn: data.num_gt_dets as u64, ..Identity::default() };
    }
    if data.num_gt_dets == 0 {
        return Identity { idfp: data.num_tracker_dets as u64, ..Identity::default() };
    }
    let (n_gt, n_tr) = (data.num_gt_ids(), data.num_tracker_ids());
    // Frames in which g and p overlap enough (no epsilon here, unlike CLEAR).
    let mut potential = vec![0.0f64; n_gt * n_tr];
    for step in &data.timesteps {
        let m = step.tracker_ids.len();
        for (i, &g) in step.gt_ids.iter().enumerate() {
            for (j, &p) in step.tracker_ids.iter().enumerate() {
                if step.similarity[i * m + j] >= THRESHOLD {
                    potential[g * n_tr + p] += 1.0;
                }
            }
        }
    }
    let cost: Vec<f64> = potential.iter().map(|&c| -c).collect();
    let idtp = linear_sum_assignment(n_gt, n_tr, &cost).iter().map(|&(g, p)| potential[g * n_tr + p]).sum::<f64>();
    let idtp = idtp as u64;
    let mut res = Identity {
        idtp,
        idfn: data.num_gt_dets as u64 - idtp,
        idfp: data.num_tracker_dets as u64 - idtp,
        ..Identity::default()
    };
    res.finish();
    res
}

/// Several sequences as one: counts summed, ratios recomputed.
pub fn combine(all: &[Identity]) -> Identity {
    let mut res = Identity {
        idtp: all.iter().map(|r| r.idtp).sum(),
        idfn: all.iter().map(|r| r.idfn).sum(),
        idfp: all.iter().map(|r| r.idfp).sum(),
        ..Identity::default()
    };
    res.finish();
    res
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// TrackEval's construction, solved with the same assignment routine.
    fn block_idtp(n_gt: usize, n_tr: usize, potential: &[f64], gt_count: &[f64], tr_count: &[f64]) -> u64 {
        let n = n_gt + n_tr;
        let mut fn_mat = vec![0.0; n * n];
        let mut fp_mat = vec![0.0; n * n];
        for r in n_gt..n {
            for c in 0..n_tr {
                fp_mat[r * n + c] = 1e10;
            }
        }
        for r in 0..n_gt {
            for c in n_tr..n {
                fn_mat[r * n + c] = 1e10;
            }
        }
        for g in 0..n_gt {
            for c in 0..n_tr {
                fn_mat[g * n + c] = gt_count[g];
            }
            fn_mat[g * n + n_tr + g] = gt_count[g];
        }
        for p in 0..n_tr {
            for r in 0..n_gt {
                fp_mat[r * n + p] = tr_count[p];
            }
            fp_mat[(p + n_gt) * n + p] = tr_count[p];
        }
        for g in 0..n_gt {
            for p in 0..n_tr {
                fn_mat[g * n + p] -= potential[g * n_tr + p];
                fp_mat[g * n + p] -= potential[g * n_tr + p];
            }
        }
        let cost: Vec<f64> = fn_mat.iter().zip(&fp_mat).map(|(a, b)| a + b).collect();
        let idfn: f64 = linear_sum_assignment(n, n, &cost).iter().map(|&(r, c)| fn_mat[r * n + c]).sum();
        (gt_count.iter().sum::<f64>() - idfn) as u64
    }

    #[test]
    fn reduced_problem_equals_trackeval_blocks() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..200 {
            let (n_gt, n_tr) = (rng.random_range(1..6), rng.random_range(1..8));
            let gt_count: Vec<f64> = (0..n_gt).map(|_| rng.random_range(1..10) as f64).collect();
            let tr_count: Vec<f64> = (0..n_tr).map(|_| rng.random_range(1..10) as f64).collect();
            let potential: Vec<f64> = (0..n_gt * n_tr)
                .map(|k| {
                    let cap = gt_count[k / n_tr].min(tr_count[k % n_tr]) as u32;
                    rng.random_range(0..=cap) as f64
                })
                .collect();
            let cost: Vec<f64> = potential.iter().map(|c| -c).collect();
            let reduced: f64 =
                linear_sum_assignment(n_gt, n_tr, &cost).iter().map(|&(g, p)| potential[g * n_tr + p]).sum();
            assert_eq!(reduced as u64, block_idtp(n_gt, n_tr, &potential, &gt_count, &tr_count));
        }
    }
}
