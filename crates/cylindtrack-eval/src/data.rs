//! From rows to the matched data every metric reads: per frame, the GT and
//! tracker ids (relabelled to `0..n`), their boxes, and the similarity
//! matrix between them. This is TrackEval's `get_raw_seq_data` followed by
//! `get_preprocessed_seq_data` for MOTChallenge 2-D boxes.

use super::lsap::linear_sum_assignment;
use super::mot::RawSequence;
use crate::{Error, Result};
use cylindtrack_core::geometry::{BBox, ErpFrame, Footprint, Overlap, OverlapMeasure};
use std::collections::BTreeMap;

/// Similarity between a GT box and a predicted box, for every metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Similarity {
    /// Planar IoU on `(x, y, w, h)`, continuous boxes, no +1 px: what
    /// TrackEval computes and the published numbers use.
    #[default]
    Planar,
    /// The wrap-aware option: HPV-IoU (docs/method.md §1), whose horizontal overlap is
    /// measured on the circle, so a person split by the seam (reported at
    /// `x < 0`, at `x + w > W`, or on either edge) still matches. Equal to
    /// planar IoU for boxes away from the seam (up to the 1e-12 guard in
    /// its denominator).
    WrapAware,
}

/// TrackEval's MOTChallenge preprocessing (`DO_PREPROC`), for files that
/// carry MOTChallenge classes. Off by default: panoramic data has no such
/// classes, and MOT15-style files carry `-1` or world coordinates there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preproc {
    /// MOT16/MOT17 rules: predictions matched (IoU >= 0.5, optimal
    /// assignment) to a GT box of class person_on_vehicle (2),
    /// static_person (7), distractor (8) or reflection (12) are removed; only
    /// pedestrian (1) GT is evaluated.
    Mot17,
    /// MOT20 adds non_mot_vehicle (6) to the distractors.
    Mot20,
}

impl Preproc {
    fn distractors(self) -> &'static [i64] {
        match self {
            Preproc::Mot17 => &[2, 7, 8, 12],
            Preproc::Mot20 => &[2, 7, 8, 12, 6],
        }
    }
}

impl std::str::FromStr for Preproc {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "mot16" | "mot17" => Ok(Preproc::Mot17),
            "mot20" => Ok(Preproc::Mot20),
            other => Err(Error::invalid("--preproc", format!("unknown benchmark {other:?} (mot17, mot20)"))),
        }
    }
}

/// One frame of matched data. Boxes and ids keep file order within the
/// frame (the order BCIC breaks its argmax ties by).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timestep {
    pub gt_ids: Vec<usize>,
    pub tracker_ids: Vec<usize>,
    pub gt_boxes: Vec<BBox>,
    pub tracker_boxes: Vec<BBox>,
    /// Row-major `gt x tracker`.
    pub similarity: Vec<f64>,
}

impl Timestep {
    #[inline]
    pub fn sim(&self, gt: usize, tracker: usize) -> f64 {
        self.similarity[gt * self.tracker_ids.len() + tracker]
    }
}

/// A sequence ready for the metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceData {
    pub name: String,
    pub frame: ErpFrame,
    /// `timesteps[t]` is frame `t + 1`; there are `T_seq` of them.
    pub timesteps: Vec<Timestep>,
    /// Original ids, indexed by the relabelled id.
    pub gt_id_labels: Vec<u64>,
    pub tracker_id_labels: Vec<u64>,
    pub num_gt_dets: usize,
    pub num_tracker_dets: usize,
}

impl SequenceData {
    pub fn num_gt_ids(&self) -> usize {
        self.gt_id_labels.len()
    }

    pub fn num_tracker_ids(&self) -> usize {
        self.tracker_id_labels.len()
    }

    pub fn num_timesteps(&self) -> usize {
        self.timesteps.len()
    }

    /// Matches and filters a raw sequence.
    ///
    /// Decisions:
    /// - GT rows whose `conf` truncates to 0 are dropped *always*, with or
    ///   without `--preproc`: TrackEval does so in every mode (it is part of
    ///   its MOT15 path too), and keeping them would make the default differ
    ///   from every TrackEval configuration. `-1` (MOT15) and `1` are kept.
    /// - Without `--preproc` the class columns are not read at all (TrackEval
    ///   rejects tracker classes above 1 even then; a multi-class tracker's
    ///   file is not malformed, so we don't).
    /// - With `--preproc`, GT classes outside 1..=13 and tracker classes
    ///   above 1 are errors that name the line, as in TrackEval.
    pub fn prepare(raw: &RawSequence, similarity: Similarity, preproc: Option<Preproc>) -> Result<Self> {
        let length = raw.length as usize;
        let out_of_range = |path: &std::path::Path, line: usize, frame: u64| Error::Parse {
            path: path.to_path_buf(),
            line,
            reason: format!("frame {frame} is outside the sequence's frames 1..={length}"),
        };
        let mut gt_by_frame: Vec<Vec<usize>> = vec![Vec::new(); length];
        for (k, r) in raw.gt.iter().enumerate() {
            let slot = (r.frame as usize).checked_sub(1).and_then(|t| gt_by_frame.get_mut(t));
            slot.ok_or_else(|| out_of_range(&raw.gt_path, r.line, r.frame))?.push(k);
        }
        let mut tr_by_frame: Vec<Vec<usize>> = vec![Vec::new(); length];
        for (k, r) in raw.tracks.iter().enumerate() {
            let slot = (r.frame as usize).checked_sub(1).and_then(|t| tr_by_frame.get_mut(t));
            slot.ok_or_else(|| out_of_range(&raw.tracks_path, r.line, r.frame))?.push(k);
        }
        let gt_class = |k: usize| raw.gt[k].class.map(|c| c.trunc() as i64);
        if preproc.is_some() {
            for r in &raw.gt {
                match r.class.map(|c| c.trunc() as i64) {
                    Some(1..=13) => {}
                    other => {
                        return Err(Error::Parse {
                            path: raw.gt_path.clone(),
                            line: r.line,
                            reason: format!(
                                "--preproc needs a MOTChallenge class 1..=13 in column 8, found {}",
                                other.map_or("none".to_string(), |c| c.to_string())
                            ),
                        });
                    }
                }
            }
            for r in &raw.tracks {
                if r.class.is_some_and(|c| c.trunc() > 1.0) {
                    return Err(Error::Parse {
                        path: raw.tracks_path.clone(),
                        line: r.line,
                        reason: "--preproc evaluates pedestrians only; tracker class column above 1".into(),
                    });
                }
            }
        }

        let scorer = Scorer::new(similarity, raw.frame);
        // Each frame's matching is its own: the frames are split over the
        // cores and come back in order, the same data on any number.
        let steps = crate::parallel::map_in_order(length, |t| {
            let gt_rows = &gt_by_frame[t];
            let mut tr_rows = tr_by_frame[t].clone();
            let gt_boxes: Vec<BBox> = gt_rows.iter().map(|&k| raw.gt[k].bbox).collect();
            let mut tr_boxes: Vec<BBox> = tr_rows.iter().map(|&k| raw.tracks[k].bbox).collect();
            let mut sim = scorer.matrix(&gt_boxes, &tr_boxes);

            // Predictions that match a distractor are neither TP nor FP.
            if let Some(p) = preproc.filter(|_| !gt_rows.is_empty() && !tr_rows.is_empty()) {
                let (n, m) = (gt_rows.len(), tr_rows.len());
                let eps = f64::EPSILON;
                let scores: Vec<f64> = sim.iter().map(|&s| if s < 0.5 - eps { 0.0 } else { -s }).collect();
                let mut removed = vec![false; m];
                for (r, c) in linear_sum_assignment(n, m, &scores) {
                    let matched = -scores[r * m + c] > eps;
                    if matched && gt_class(gt_rows[r]).is_some_and(|cls| p.distractors().contains(&cls)) {
                        removed[c] = true;
                    }
                }
                if removed.iter().any(|&x| x) {
                    let keep: Vec<usize> = (0..m).filter(|&c| !removed[c]).collect();
                    sim = (0..n).flat_map(|r| keep.iter().map(move |&c| (r, c))).map(|(r, c)| sim[r * m + c]).collect();
                    tr_rows = keep.iter().map(|&c| tr_rows[c]).collect();
                    tr_boxes = keep.iter().map(|&c| tr_boxes[c]).collect();
                }
            }

            let keep_gt: Vec<usize> = (0..gt_rows.len())
                .filter(|&r| {
                    let row = &raw.gt[gt_rows[r]];
                    row.conf.trunc() != 0.0 && (preproc.is_none() || gt_class(gt_rows[r]) == Some(1))
                })
                .collect();
            let m = tr_rows.len();
            let similarity = keep_gt.iter().flat_map(|&r| sim[r * m..(r + 1) * m].iter().copied()).collect();
            (
                keep_gt.iter().map(|&r| raw.gt[gt_rows[r]].id).collect::<Vec<u64>>(),
                tr_rows.iter().map(|&k| raw.tracks[k].id).collect::<Vec<u64>>(),
                keep_gt.iter().map(|&r| gt_boxes[r]).collect::<Vec<BBox>>(),
                tr_boxes,
                similarity,
            )
        });

        // Contiguous ids in ascending order of the original id.
        let relabel = |ids: &mut dyn Iterator<Item = u64>| -> BTreeMap<u64, usize> {
            let mut map: BTreeMap<u64, usize> = ids.map(|id| (id, 0)).collect();
            for (k, v) in map.values_mut().enumerate() {
                *v = k;
            }
            map
        };
        let gt_map = relabel(&mut steps.iter().flat_map(|s| s.0.iter().copied()));
        let tr_map = relabel(&mut steps.iter().flat_map(|s| s.1.iter().copied()));
        let mut num_gt_dets = 0;
        let mut num_tracker_dets = 0;
        let timesteps = steps
            .into_iter()
            .map(|(g, tr, gb, tb, similarity)| {
                num_gt_dets += g.len();
                num_tracker_dets += tr.len();
                Timestep {
                    gt_ids: g.iter().map(|id| gt_map[id]).collect(),
                    tracker_ids: tr.iter().map(|id| tr_map[id]).collect(),
                    gt_boxes: gb,
                    tracker_boxes: tb,
                    similarity,
                }
            })
            .collect();
        Ok(Self {
            name: raw.name.clone(),
            frame: raw.frame,
            timesteps,
            gt_id_labels: gt_map.into_keys().collect(),
            tracker_id_labels: tr_map.into_keys().collect(),
            num_gt_dets,
            num_tracker_dets,
        })
    }
}

/// Computes similarity matrices with one measure.
struct Scorer {
    kind: Similarity,
    hpv: OverlapMeasure,
}

impl Scorer {
    fn new(kind: Similarity, frame: ErpFrame) -> Self {
        Self { kind, hpv: OverlapMeasure::new(Overlap::Hpv, false, frame) }
    }

    fn matrix(&self, gt: &[BBox], tr: &[BBox]) -> Vec<f64> {
        let mut out = Vec::with_capacity(gt.len() * tr.len());
        match self.kind {
            Similarity::Planar => {
                let tc: Vec<Corners> = tr.iter().map(Corners::of).collect();
                for g in gt {
                    let gc = Corners::of(g);
                    out.extend(tc.iter().map(|t| gc.iou(t)));
                }
            }
            Similarity::WrapAware => {
                let tf: Vec<Footprint> = tr.iter().map(|b| self.hpv.footprint(b)).collect();
                for g in gt {
                    let gf = self.hpv.footprint(g);
                    out.extend(tf.iter().map(|t| self.hpv.iou_of(&gf, t)));
                }
            }
        }
        out
    }
}

/// A box as TrackEval holds it for IoU: corners first, areas from corners
/// (`(x + w) - x` is not always `w` in floating point, and an IoU at exactly
/// 0.5 decides a match).
#[derive(Debug, Clone, Copy)]
struct Corners {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
    area: f64,
}

impl Corners {
    fn of(b: &BBox) -> Self {
        let (x1, y1) = (b.x + b.w, b.y + b.h);
        Self { x0: b.x, y0: b.y, x1, y1, area: (x1 - b.x) * (y1 - b.y) }
    }

    /// TrackEval's `_calculate_box_ious`: degenerate areas and unions give 0.
    fn iou(&self, o: &Corners) -> f64 {
        let eps = f64::EPSILON;
        let iw = (self.x1.min(o.x1) - self.x0.max(o.x0)).max(0.0);
        let ih = (self.y1.min(o.y1) - self.y0.max(o.y0)).max(0.0);
        let inter = iw * ih;
        let union = self.area + o.area - inter;
        if self.area <= eps || o.area <= eps || union <= eps {
            return 0.0;
        }
        inter / union
    }
}

/// Planar IoU exactly as TrackEval computes it, for callers outside this
/// module (tests, tools).
pub fn trackeval_iou(a: &BBox, b: &BBox) -> f64 {
    Corners::of(a).iou(&Corners::of(b))
}

/// A sequence written as frames of (gt ids, tracker ids, row-major
/// similarity), for the metric modules' unit tests.
#[cfg(test)]
pub(crate) fn sequence_of_frames(frames: &[(&[usize], &[usize], &[f64])]) -> SequenceData {
    let n_gt = frames.iter().flat_map(|f| f.0.iter()).max().map_or(0, |m| m + 1);
    let n_tr = frames.iter().flat_map(|f| f.1.iter()).max().map_or(0, |m| m + 1);
    SequenceData {
        name: "t".into(),
        frame: cylindtrack_core::geometry::ErpFrame::new(100.0, 100.0).unwrap(),
        num_gt_dets: frames.iter().map(|f| f.0.len()).sum(),
        num_tracker_dets: frames.iter().map(|f| f.1.len()).sum(),
        timesteps: frames
            .iter()
            .map(|(g, t, s)| Timestep {
                gt_ids: g.to_vec(),
                tracker_ids: t.to_vec(),
                gt_boxes: vec![],
                tracker_boxes: vec![],
                similarity: s.to_vec(),
            })
            .collect(),
        gt_id_labels: (0..n_gt as u64).collect(),
        tracker_id_labels: (0..n_tr as u64).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mot::{GtRow, TrackRow};

    fn gt(frame: u64, id: u64, x: f64, conf: f64, class: f64) -> GtRow {
        GtRow {
            line: 0,
            frame,
            id,
            bbox: BBox::new(x, 0.0, 10.0, 10.0),
            conf,
            class: Some(class),
            visibility: Some(1.0),
        }
    }

    fn tr(frame: u64, id: u64, x: f64) -> TrackRow {
        TrackRow { line: 0, frame, id, bbox: BBox::new(x, 0.0, 10.0, 10.0), conf: Some(1.0), class: Some(-1.0) }
    }

    fn raw(gt: Vec<GtRow>, tracks: Vec<TrackRow>, length: u64) -> RawSequence {
        RawSequence {
            name: "s".into(),
            frame: ErpFrame::new(100.0, 50.0).unwrap(),
            length,
            gt_path: "gt.txt".into(),
            tracks_path: "t.txt".into(),
            gt,
            tracks,
        }
    }

    #[test]
    fn iou_follows_trackeval() {
        let a = BBox::new(0.0, 0.0, 10.0, 10.0);
        assert_eq!(trackeval_iou(&a, &BBox::new(5.0, 0.0, 10.0, 10.0)), 50.0 / 150.0);
        assert_eq!(trackeval_iou(&a, &BBox::new(10.0, 0.0, 10.0, 10.0)), 0.0);
        assert_eq!(trackeval_iou(&a, &BBox::new(1.0, 1.0, 0.0, 5.0)), 0.0, "zero-area box");
    }

    #[test]
    fn relabels_ids_and_drops_zero_marked_gt() {
        let r = raw(
            vec![gt(1, 7, 0.0, 1.0, 1.0), gt(1, 3, 20.0, 0.0, 1.0), gt(2, 3, 20.0, 0.4, 1.0), gt(3, 9, 0.0, -1.0, 1.0)],
            vec![tr(1, 40, 0.0), tr(3, 2, 0.0)],
            4,
        );
        let d = SequenceData::prepare(&r, Similarity::Planar, None).unwrap();
        assert_eq!(d.num_timesteps(), 4);
        assert_eq!(d.gt_id_labels, vec![7, 9], "id 3 is zero-marked (0 and 0.4 truncate to 0)");
        assert_eq!(d.tracker_id_labels, vec![2, 40]);
        assert_eq!(d.timesteps[0].gt_ids, vec![0]);
        assert_eq!(d.timesteps[0].tracker_ids, vec![1]);
        assert_eq!(d.timesteps[0].similarity, vec![1.0]);
        assert!(d.timesteps[1].gt_ids.is_empty());
        assert_eq!((d.num_gt_dets, d.num_tracker_dets), (2, 2));
    }

    #[test]
    fn preproc_removes_predictions_on_distractors() {
        let r = raw(
            vec![gt(1, 1, 0.0, 1.0, 1.0), gt(1, 2, 30.0, 1.0, 7.0), gt(1, 3, 60.0, 1.0, 3.0)],
            vec![tr(1, 1, 1.0), tr(1, 2, 31.0), tr(1, 3, 61.0), tr(1, 4, 90.0)],
            1,
        );
        let d = SequenceData::prepare(&r, Similarity::Planar, Some(Preproc::Mot17)).unwrap();
        let t = &d.timesteps[0];
        // id 2 sat on a static person: gone. The car (class 3) is no
        // distractor: its prediction stays, as a false positive.
        assert_eq!(d.tracker_id_labels, vec![1, 3, 4]);
        assert_eq!(t.gt_ids.len(), 1, "only pedestrians are evaluated");
        assert_eq!(t.similarity.len(), 3);
        let plain = SequenceData::prepare(&r, Similarity::Planar, None).unwrap();
        assert_eq!(plain.num_gt_dets, 3);
        assert_eq!(plain.num_tracker_dets, 4);
    }

    #[test]
    fn preproc_rejects_non_mot_classes() {
        let mut r = raw(vec![gt(1, 1, 0.0, 1.0, 4.48)], vec![], 1);
        assert!(SequenceData::prepare(&r, Similarity::Planar, Some(Preproc::Mot17)).is_ok());
        r.gt[0].class = Some(-1.0);
        let err = SequenceData::prepare(&r, Similarity::Planar, Some(Preproc::Mot17)).unwrap_err();
        assert!(err.to_string().contains("class 1..=13"), "{err}");
    }

    #[test]
    fn wrap_aware_matches_across_the_seam() {
        let mut r = raw(vec![gt(1, 1, 95.0, 1.0, 1.0)], vec![tr(1, 1, -5.0)], 1);
        r.gt[0].bbox = BBox::new(95.0, 0.0, 10.0, 10.0);
        let planar = SequenceData::prepare(&r, Similarity::Planar, None).unwrap();
        let wrap = SequenceData::prepare(&r, Similarity::WrapAware, None).unwrap();
        assert_eq!(planar.timesteps[0].similarity, vec![0.0]);
        assert!((wrap.timesteps[0].similarity[0] - 1.0).abs() < 1e-9);
    }
}
