//! CLEAR MOT (Bernardin & Stiefelhagen, 2008) as TrackEval's
//! `metrics/clear.py` computes it.
//!
//! Per frame, GT and predictions are matched optimally on
//! `1000 * [p continues g's match of the previous frame] + sim`, with pairs
//! below the 0.5 threshold excluded: keeping last frame's match outweighs
//! any similarity gain, and MOTP decides among the rest. An identity switch
//! is a match whose tracker id differs from the one that GT id was last
//! matched to, however many frames ago.
//! `MOTA = 1 - (|FN| + |FP| + |IDSW|) / |GT|`, `MOTP = sum sim(TP) / |TP|`;
//! a GT track is mostly tracked (MT) when matched in more than 80 % of its
//! frames, mostly lost (ML) below 20 %; Frag counts how often a track's
//! coverage resumes after an interruption.

use super::data::SequenceData;
use super::lsap::linear_sum_assignment;

/// TrackEval's default similarity threshold for a CLEAR match.
pub const THRESHOLD: f64 = 0.5;

/// Every field TrackEval's CLEAR reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Clear {
    pub clr_tp: u64,
    pub clr_fn: u64,
    pub clr_fp: u64,
    pub idsw: u64,
    pub mt: u64,
    pub pt: u64,
    pub ml: u64,
    pub frag: u64,
    /// Frames of the sequence (0 when a side is empty: TrackEval returns
    /// before counting them).
    pub clr_frames: u64,
    pub motp_sum: f64,
    pub mota: f64,
    pub motp: f64,
    pub moda: f64,
    pub clr_re: f64,
    pub clr_pr: f64,
    pub mtr: f64,
    pub ptr: f64,
    pub mlr: f64,
    pub smota: f64,
    pub clr_f1: f64,
    pub fp_per_frame: f64,
    pub motal: f64,
}

impl Clear {
    fn finish(&mut self) {
        let f = |v: u64| v as f64;
        let num_gt_ids = f(self.mt + self.ml + self.pt);
        self.mtr = f(self.mt) / num_gt_ids.max(1.0);
        self.mlr = f(self.ml) / num_gt_ids.max(1.0);
        self.ptr = f(self.pt) / num_gt_ids.max(1.0);
        let gt = (f(self.clr_tp) + f(self.clr_fn)).max(1.0);
        self.clr_re = f(self.clr_tp) / gt;
        self.clr_pr = f(self.clr_tp) / (f(self.clr_tp) + f(self.clr_fp)).max(1.0);
        self.moda = (f(self.clr_tp) - f(self.clr_fp)) / gt;
        self.mota = (f(self.clr_tp) - f(self.clr_fp) - f(self.idsw)) / gt;
        self.motp = self.motp_sum / f(self.clr_tp).max(1.0);
        self.smota = (self.motp_sum - f(self.clr_fp) - f(self.idsw)) / gt;
        self.clr_f1 = f(self.clr_tp) / (f(self.clr_tp) + 0.5 * f(self.clr_fn) + 0.5 * f(self.clr_fp)).max(1.0);
        self.fp_per_frame = f(self.clr_fp) / f(self.clr_frames).max(1.0);
        let safe_log_idsw = if self.idsw > 0 { f(self.idsw).log10() } else { 0.0 };
        self.motal = (f(self.clr_tp) - f(self.clr_fp) - safe_log_idsw) / gt;
    }
}

/// CLEAR of one sequence.
pub fn eval_sequence(data: &SequenceData) -> Clear {
    let mut res = Clear::default();
    // An empty side: TrackEval returns with the counts and MLR = 1 only, so
    // the other ratios stay 0 for this sequence (the combined row recomputes
    // them from the sums).
    if data.num_tracker_dets == 0 {
        res.clr_fn = data.num_gt_dets as u64;
        res.ml = data.num_gt_ids() as u64;
        res.mlr = 1.0;
        return res;
    }
    if data.num_gt_dets == 0 {
        res.clr_fp = data.num_tracker_dets as u64;
        res.mlr = 1.0;
        return res;
    }

    let n_gt = data.num_gt_ids();
    let eps = f64::EPSILON;
    let mut gt_frames = vec![0u64; n_gt];
    let mut gt_matched = vec![0u64; n_gt];
    let mut gt_coverage_starts = vec![0u64; n_gt];
    // For IDSW: the tracker id each GT id was last matched to, at any time.
    let mut last_tracker: Vec<Option<usize>> = vec![None; n_gt];
    // For the continuation bonus: matches of the last frame that had both GT
    // and predictions (frames with either side empty leave it unchanged).
    let mut prev_step_tracker: Vec<Option<usize>> = vec![None; n_gt];
    let mut score = Vec::new();
    for step in &data.timesteps {
        let (n, m) = (step.gt_ids.len(), step.tracker_ids.len());
        if n == 0 {
            res.clr_fp += m as u64;
            continue;
        }
        if m == 0 {
            res.clr_fn += n as u64;
            for &g in &step.gt_ids {
                gt_frames[g] += 1;
            }
            continue;
        }
        score.clear();
        for (i, &g) in step.gt_ids.iter().enumerate() {
            for (j, &p) in step.tracker_ids.iter().enumerate() {
                let s = step.similarity[i * m + j];
                let bonus = if prev_step_tracker[g] == Some(p) { 1000.0 } else { 0.0 };
                score.push(if s < THRESHOLD - eps { 0.0 } else { -(bonus + s) });
            }
        }
        let pairs: Vec<(usize, usize)> =
            linear_sum_assignment(n, m, &score).into_iter().filter(|&(i, j)| -score[i * m + j] > 0.0 + eps).collect();

        for &(i, j) in &pairs {
            let (g, p) = (step.gt_ids[i], step.tracker_ids[j]);
            if last_tracker[g].is_some_and(|q| q != p) {
                res.idsw += 1;
            }
        }
        for &g in &step.gt_ids {
            gt_frames[g] += 1;
        }
        let was_tracked: Vec<bool> = prev_step_tracker.iter().map(Option::is_some).collect();
        prev_step_tracker.fill(None);
        for &(i, j) in &pairs {
            let (g, p) = (step.gt_ids[i], step.tracker_ids[j]);
            gt_matched[g] += 1;
            last_tracker[g] = Some(p);
            prev_step_tracker[g] = Some(p);
            if !was_tracked[g] {
                gt_coverage_starts[g] += 1;
            }
        }
        let matched = pairs.len() as u64;
        res.clr_tp += matched;
        res.clr_fn += n as u64 - matched;
        res.clr_fp += m as u64 - matched;
        // Python's sum() over the frame's matched similarities, then +=.
        res.motp_sum += pairs.iter().fold(0.0, |s, &(i, j)| s + step.similarity[i * m + j]);
    }

    for g in 0..n_gt {
        if gt_frames[g] == 0 {
            continue;
        }
        let ratio = gt_matched[g] as f64 / gt_frames[g] as f64;
        if ratio > 0.8 {
            res.mt += 1;
        } else if ratio >= 0.2 {
            res.pt += 1;
        }
    }
    res.ml = n_gt as u64 - res.mt - res.pt;
    res.frag = gt_coverage_starts.iter().filter(|&&c| c > 0).map(|c| c - 1).sum();
    res.clr_frames = data.num_timesteps() as u64;
    res.finish();
    res
}

/// Several sequences as one: counts and `MOTP_sum` summed, ratios recomputed.
pub fn combine(all: &[Clear]) -> Clear {
    let sum = |f: fn(&Clear) -> u64| all.iter().map(f).sum();
    let mut res = Clear {
        clr_tp: sum(|r| r.clr_tp),
        clr_fn: sum(|r| r.clr_fn),
        clr_fp: sum(|r| r.clr_fp),
        idsw: sum(|r| r.idsw),
        mt: sum(|r| r.mt),
        pt: sum(|r| r.pt),
        ml: sum(|r| r.ml),
        frag: sum(|r| r.frag),
        clr_frames: sum(|r| r.clr_frames),
        motp_sum: all.iter().fold(0.0, |s, r| s + r.motp_sum),
        ..Clear::default()
    };
    res.finish();
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::data::sequence_of_frames as data;

    #[test]
    fn continuation_bonus_keeps_the_previous_match() {
        // Frame 2: tracker 1 fits better (0.9) but tracker 0 continues.
        let d = data(&[(&[0], &[0], &[0.8]), (&[0], &[0, 1], &[0.6, 0.9])]);
        let c = eval_sequence(&d);
        assert_eq!((c.clr_tp, c.clr_fp, c.idsw), (2, 1, 0));
        assert!((c.motp - 0.7).abs() < 1e-12);
    }

    #[test]
    fn idsw_counts_against_the_last_match_across_gaps() {
        // Matched to 0, missed for a frame, then matched to 1: one switch and
        // one fragmentation.
        let d = data(&[(&[0], &[0], &[0.9]), (&[0], &[0], &[0.1]), (&[0], &[1], &[0.9])]);
        let c = eval_sequence(&d);
        assert_eq!((c.clr_tp, c.clr_fn, c.clr_fp, c.idsw, c.frag), (2, 1, 1, 1, 1));
        assert_eq!((c.mt, c.pt, c.ml), (0, 1, 0));
        assert_eq!(c.mota, 0.0);
    }

    #[test]
    fn frames_without_predictions_do_not_break_continuation() {
        // TrackEval skips such a frame entirely for matching purposes: no Frag.
        let d = data(&[(&[0], &[0], &[0.9]), (&[0], &[], &[]), (&[0], &[0], &[0.9])]);
        let c = eval_sequence(&d);
        assert_eq!((c.clr_tp, c.clr_fn, c.frag, c.idsw), (2, 1, 0, 0));
    }

    #[test]
    fn empty_gt_leaves_ratios_at_zero() {
        let c = eval_sequence(&data(&[(&[], &[0], &[])]));
        assert_eq!((c.clr_fp, c.mota, c.mlr), (1, 0.0, 1.0));
        let combined = combine(&[c]);
        assert_eq!(combined.mota, -1.0);
    }
}
