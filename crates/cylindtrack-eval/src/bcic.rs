//! Boundary Crossing Identity Consistency (BCIC), as the CylindTrack
//! paper's supplement defines it ("Boundary Crossing Identity Consistency",
//! docs/method.md §9). It has no public reference implementation; every rule below is
//! the supplement's, and `tests/eval_bcic.rs` has a hand-built case for
//! each.
//!
//! Events (from GT alone, so the same for every tracker): for target i, two
//! consecutive annotations `(t_{r-1}, c_{r-1})`, `(t_r, c_r)`, with `c` the
//! box centre reduced modulo W, give an event `E = (i, t_c = t_r)` when
//! - `0 < t_r - t_{r-1} <= g_max` (5 frames),
//! - one centre lies in the left band `[0, beta W)` and the other in the
//!   right band `((1 - beta) W, W)`, beta = 0.12, and
//! - `|c_r - c_{r-1}| > kappa W`, kappa = 0.45.
//!
//! Scoring: the window `W(E) = {max(1, t_c - Delta) ..= min(T_seq, t_c + Delta)}`.
//! In each of its frames, `p_t` is the id of the prediction with the highest
//! IoU with target i's box (per target: no global assignment; ties go to
//! the first prediction in file order), if that IoU is at least eta = 0.5;
//! otherwise, or when the frame has no predictions or no box of target i
//! (an annotation gap), `p_t` is empty and still counts in `|W(E)|`. The
//! dominant id `p*` is the most frequent non-empty `p_t` (ties: the one
//! matched first in the window); `IC(E) = #{t: p_t = p*} / |W(E)|`, 0 when
//! no frame matched. BCIC is the mean of IC over all events of all
//! sequences (a macro-average over events), reported x100.
//!
//! Decisions where the supplement is silent:
//! - BCIC reads the same matched data as the other metrics: GT rows marked
//!   `conf = 0` are not annotations (so they neither make events nor count
//!   as matched frames), and `--preproc` filters apply to it as well;
//! - the IoU is the evaluation's similarity: planar by default (the
//!   supplement's "standard planar axis-aligned IoU", computed as TrackEval
//!   does), HPV-IoU under the wrap-aware option; event extraction never
//!   depends on it;
//! - with no events at all, BCIC is undefined (`None`, JSON `null`), not 0:
//!   a sequence that never crosses the seam says nothing about crossings;
//! - `T_seq` is the sequence length (`seqLength`, or the last frame in
//!   either file when there is none); frames count from 1.

use super::data::SequenceData;

/// The window grid of the paper's scale-sensitivity sweep.
pub const SWEEP_DELTAS: [u64; 7] = [5, 10, 15, 30, 45, 60, 90];

/// BCIC's constants. The defaults are the paper's; `delta` is 15 for
/// QuadTrack-like data and 45 for JRDB-like data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BcicParams {
    /// Band width as a fraction of W.
    pub beta: f64,
    /// Longest annotation gap (frames) that can still form an event.
    pub g_max: u64,
    /// Minimum horizontal jump as a fraction of W.
    pub kappa: f64,
    /// IoU needed for a frame to count as matched.
    pub eta: f64,
    /// Temporal radius of the window.
    pub delta: u64,
}

impl Default for BcicParams {
    fn default() -> Self {
        Self { beta: 0.12, g_max: 5, kappa: 0.45, eta: 0.5, delta: 15 }
    }
}

impl BcicParams {
    pub fn with_delta(self, delta: u64) -> Self {
        Self { delta, ..self }
    }
}

/// A boundary-crossing event `E_i^k = (i, t_c)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct CrossingEvent {
    /// The target's id as written in the GT file.
    pub gt_id: u64,
    /// `t_c`: the frame of the annotation after the jump.
    pub frame: u64,
    /// The target's relabelled id in [`SequenceData`].
    pub target: usize,
}

/// The score of one event.
#[derive(Debug, Clone, PartialEq)]
pub struct EventScore {
    pub event: CrossingEvent,
    /// `|W(E)|`.
    pub window: u64,
    /// Frames where `p_t = p*`.
    pub consistent: u64,
    /// `p*` as written in the tracker file; `None` when no frame matched.
    pub dominant_id: Option<u64>,
    /// `IC(E)` on [0, 1].
    pub score: f64,
}

/// BCIC of one sequence, or of several combined: the scored events.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Bcic {
    pub events: Vec<EventScore>,
}

impl Bcic {
    /// `M`, the number of events.
    pub fn num_events(&self) -> usize {
        self.events.len()
    }

    /// BCIC on [0, 1]; `None` without events.
    pub fn value(&self) -> Option<f64> {
        if self.events.is_empty() {
            return None;
        }
        Some(self.events.iter().map(|e| e.score).sum::<f64>() / self.events.len() as f64)
    }
}

/// Each target's annotations as `(frame, row within that frame)`, by frame.
fn annotations(data: &SequenceData) -> Vec<Vec<(u64, usize)>> {
    let mut per_target = vec![Vec::new(); data.num_gt_ids()];
    for (t, step) in data.timesteps.iter().enumerate() {
        for (row, &g) in step.gt_ids.iter().enumerate() {
            per_target[g].push((t as u64 + 1, row));
        }
    }
    per_target
}

/// The sequence's crossing events, ordered by GT id then frame. GT ids are
/// unique per frame (the reader refuses duplicates), so no two events share
/// `(sequence, i, t_c)` and the supplement's deduplication has nothing left
/// to remove; repeated crossings of one target stay distinct events.
pub fn extract_events(data: &SequenceData, params: &BcicParams) -> Vec<CrossingEvent> {
    let w = data.frame.width;
    let centre = |t: u64, row: usize| {
        let b = &data.timesteps[t as usize - 1].gt_boxes[row];
        let c = (b.x + 0.5 * b.w).rem_euclid(w);
        // rem_euclid of a tiny negative number rounds up to W itself.
        if c >= w { c - w } else { c }
    };
    let (left, right) = (params.beta * w, (1.0 - params.beta) * w);
    let mut events = Vec::new();
    for (target, obs) in annotations(data).iter().enumerate() {
        for pair in obs.windows(2) {
            let ((t0, r0), (t1, r1)) = (pair[0], pair[1]);
            let gap = t1 - t0;
            if gap == 0 || gap > params.g_max {
                continue;
            }
            let (c0, c1) = (centre(t0, r0), centre(t1, r1));
            let opposite = (c0 < left && c1 > right) || (c1 < left && c0 > right);
            if opposite && (c1 - c0).abs() > params.kappa * w {
                events.push(CrossingEvent { gt_id: data.gt_id_labels[target], frame: t1, target });
            }
        }
    }
    events.sort_unstable();
    events.dedup();
    events
}

/// Scores given events with window radius `params.delta`.
pub fn score_events(data: &SequenceData, events: &[CrossingEvent], params: &BcicParams) -> Bcic {
    let per_target = annotations(data);
    let last = data.num_timesteps() as u64;
    let scored = events
        .iter()
        .map(|&event| {
            let lo = event.frame.saturating_sub(params.delta).max(1);
            let hi = (event.frame + params.delta).min(last);
            let obs = &per_target[event.target];
            // (tracker id, count) in order of first match in the window.
            let mut counts: Vec<(usize, u64)> = Vec::new();
            for t in lo..=hi {
                let Ok(k) = obs.binary_search_by_key(&t, |o| o.0) else { continue };
                let step = &data.timesteps[t as usize - 1];
                let row = obs[k].1;
                let mut best: Option<(usize, f64)> = None;
                for j in 0..step.tracker_ids.len() {
                    let iou = step.sim(row, j);
                    if best.is_none_or(|(_, b)| iou > b) {
                        best = Some((j, iou));
                    }
                }
                if let Some((j, _)) = best.filter(|&(_, iou)| iou >= params.eta) {
                    let id = step.tracker_ids[j];
                    match counts.iter_mut().find(|(c, _)| *c == id) {
                        Some(entry) => entry.1 += 1,
                        None => counts.push((id, 1)),
                    }
                }
            }
            let window = hi - lo + 1;
            // Strictly greater: on a tie the earlier first match stays.
            let dominant = counts.iter().fold(None, |best: Option<(usize, u64)>, &(id, n)| match best {
                Some((_, m)) if m >= n => best,
                _ => Some((id, n)),
            });
            let consistent = dominant.map_or(0, |d| d.1);
            EventScore {
                event,
                window,
                consistent,
                dominant_id: dominant.map(|d| data.tracker_id_labels[d.0]),
                score: consistent as f64 / window as f64,
            }
        })
        .collect();
    Bcic { events: scored }
}

/// BCIC of one sequence.
pub fn eval_sequence(data: &SequenceData, params: &BcicParams) -> Bcic {
    score_events(data, &extract_events(data, params), params)
}

/// BCIC for each window radius of `deltas` (the events are extracted once).
pub fn sweep(data: &SequenceData, params: &BcicParams, deltas: &[u64]) -> Vec<(u64, Bcic)> {
    let events = extract_events(data, params);
    deltas.iter().map(|&d| (d, score_events(data, &events, &params.with_delta(d)))).collect()
}

/// Several sequences as one: all events pooled, so every event weighs the
/// same whichever sequence it comes from.
pub fn combine(all: &[Bcic]) -> Bcic {
    Bcic { events: all.iter().flat_map(|b| b.events.iter().cloned()).collect() }
}
