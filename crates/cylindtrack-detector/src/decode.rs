//! Model outputs to detections (docs/detector.md steps 5-9): the `yolo`,
//! `detr` and `boxes` decoders, NMS, mapping back to the frame, and the
//! seam merge.

use super::model::{Activation, DecoderKind, ModelSpec};
use super::preprocess::InputGeometry;
use crate::{Error, Result};
use cylindtrack_core::geometry::{BBox, ErpFrame, Overlap, OverlapMeasure};
use cylindtrack_core::tracker::Detection;

/// One output tensor of a whole batch.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl OutputTensor {
    /// Image `b`'s slice of a `[B, d1, d2]` tensor, with `(d1, d2)`.
    fn image(&self, b: usize) -> Result<(&[f32], usize, usize)> {
        let [batch, d1, d2] = self.shape[..] else {
            return Err(self.bad_shape("a rank-3 tensor [B, ., .]"));
        };
        if b >= batch {
            return Err(Error::Internal(format!(
                "model output `{}` has batch {batch}, image {b} was asked for",
                self.name
            )));
        }
        let n = d1 * d2;
        Ok((&self.data[b * n..(b + 1) * n], d1, d2))
    }

    fn bad_shape(&self, wanted: &str) -> Error {
        Error::Internal(format!("model output `{}` has shape {:?}; the decoder needs {wanted}", self.name, self.shape))
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    x1: f64,
    y1: f64,
    x2: f64,
    y2: f64,
    score: f64,
    class: i64,
    depth: Option<f64>,
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The kept class with the highest probability, lowest index on ties.
fn best_class(spec: &ModelSpec, probabilities: impl Iterator<Item = f64>) -> Option<(i64, f64)> {
    let mut best: Option<(i64, f64)> = None;
    for (c, p) in probabilities.enumerate() {
        let c = c as i64;
        if spec.keeps_class(c) && best.is_none_or(|(_, s)| p > s) {
            best = Some((c, p));
        }
    }
    best
}

fn centre_box(cx: f64, cy: f64, w: f64, h: f64, score: f64, class: i64, depth: Option<f64>) -> Candidate {
    Candidate { x1: cx - w / 2.0, y1: cy - h / 2.0, x2: cx + w / 2.0, y2: cy + h / 2.0, score, class, depth }
}

fn output<'a>(outputs: &'a [OutputTensor], name: &str) -> Result<&'a OutputTensor> {
    outputs
        .iter()
        .find(|o| o.name == name)
        .ok_or_else(|| Error::Internal(format!("the model produced no output named `{name}`")))
}

fn decode_yolo(spec: &ModelSpec, outputs: &[OutputTensor], b: usize) -> Result<Vec<Candidate>> {
    let t = output(outputs, &spec.decoder.output)?;
    let (data, d1, d2) = t.image(b)?;
    let transposed = spec.decoder.transposed;
    let (rows, anchors) = if transposed { (d2, d1) } else { (d1, d2) };
    if rows < 5 {
        return Err(t.bad_shape(if transposed { "[B, N, 4+C] with C >= 1" } else { "[B, 4+C, N] with C >= 1" }));
    }
    let at = |r: usize, n: usize| data[if transposed { n * rows + r } else { r * anchors + n }] as f64;
    let mut out = Vec::new();
    for n in 0..anchors {
        let Some((class, score)) = best_class(spec, (4..rows).map(|r| at(r, n))) else { continue };
        if score >= spec.decoder.score_threshold {
            out.push(centre_box(at(0, n), at(1, n), at(2, n), at(3, n), score, class, None));
        }
    }
    Ok(out)
}

fn decode_detr(spec: &ModelSpec, outputs: &[OutputTensor], b: usize) -> Result<Vec<Candidate>> {
    let d = &spec.decoder;
    let boxes = output(outputs, &d.boxes)?;
    let logits = output(outputs, &d.logits)?;
    let (box_data, queries, four) = boxes.image(b)?;
    let (logit_data, logit_queries, classes) = logits.image(b)?;
    if four != 4 {
        return Err(boxes.bad_shape("[B, Q, 4]"));
    }
    if logit_queries != queries || classes == 0 || (d.activation == Activation::Softmax && classes < 2) {
        return Err(logits.bad_shape(&format!("[B, {queries}, C] (C >= 2 for softmax)")));
    }
    let depth = match &d.depth {
        Some(name) => {
            let t = output(outputs, name)?;
            let (data, q, one) = t.image(b)?;
            if q != queries || one != 1 {
                return Err(t.bad_shape(&format!("[B, {queries}, 1]")));
            }
            Some(data)
        }
        None => None,
    };
    let (w, h) = (spec.width as f64, spec.height as f64);
    let mut probabilities = vec![0.0; classes];
    let mut out = Vec::new();
    for q in 0..queries {
        let row = &logit_data[q * classes..(q + 1) * classes];
        let kept = match d.activation {
            Activation::Sigmoid => {
                for (p, &l) in probabilities.iter_mut().zip(row) {
                    *p = sigmoid(l as f64);
                }
                classes
            }
            Activation::Softmax => {
                let max = row.iter().map(|&l| l as f64).fold(f64::NEG_INFINITY, f64::max);
                let mut sum = 0.0;
                for (p, &l) in probabilities.iter_mut().zip(row) {
                    *p = (l as f64 - max).exp();
                    sum += *p;
                }
                for p in &mut probabilities {
                    *p /= sum;
                }
                classes - 1
            }
        };
        let Some((class, score)) = best_class(spec, probabilities[..kept].iter().copied()) else { continue };
        if score >= d.score_threshold {
            let bx = &box_data[q * 4..q * 4 + 4];
            let depth = depth.map(|dd| dd[q] as f64);
            out.push(centre_box(
                bx[0] as f64 * w,
                bx[1] as f64 * h,
                bx[2] as f64 * w,
                bx[3] as f64 * h,
                score,
                class,
                depth,
            ));
        }
    }
    Ok(out)
}

fn decode_boxes(spec: &ModelSpec, outputs: &[OutputTensor], b: usize) -> Result<Vec<Candidate>> {
    let t = output(outputs, &spec.decoder.output)?;
    let (data, n, columns) = t.image(b)?;
    if columns != 6 && columns != 7 {
        return Err(t.bad_shape("[B, N, 6] or [B, N, 7]"));
    }
    let mut out = Vec::new();
    for row in data.chunks_exact(columns).take(n) {
        let v = |k: usize| row[k] as f64;
        let class = v(5).round() as i64;
        if spec.keeps_class(class) && v(4) >= spec.decoder.score_threshold {
            let depth = (columns == 7).then(|| v(6));
            out.push(Candidate { x1: v(0), y1: v(1), x2: v(2), y2: v(3), score: v(4), class, depth });
        }
    }
    Ok(out)
}

/// Greedy suppression in the given order (already by score), per class:
/// NMS on candidates (step 6) and the seam merge on detections (step 8).
fn suppress<T>(items: Vec<T>, threshold: f64, class: impl Fn(&T) -> i64, iou: impl Fn(&T, &T) -> f64) -> Vec<T> {
    let mut kept: Vec<T> = Vec::with_capacity(items.len());
    for c in items {
        if !kept.iter().any(|k| class(k) == class(&c) && iou(k, &c) > threshold) {
            kept.push(c);
        }
    }
    kept
}

fn planar_iou(a: &Candidate, b: &Candidate) -> f64 {
    let iw = a.x2.min(b.x2) - a.x1.max(b.x1);
    let ih = a.y2.min(b.y2) - a.y1.max(b.y1);
    if iw <= 0.0 || ih <= 0.0 {
        return 0.0;
    }
    let inter = iw * ih;
    let union = (a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter;
    if union <= 0.0 { 0.0 } else { inter / union }
}

/// Decodes image `b` of a batch into detections in frame pixels.
pub fn decode(
    spec: &ModelSpec,
    outputs: &[OutputTensor],
    b: usize,
    geometry: &InputGeometry,
) -> Result<Vec<Detection>> {
    let mut candidates = match spec.decoder.kind {
        DecoderKind::Yolo => decode_yolo(spec, outputs, b)?,
        DecoderKind::Detr => decode_detr(spec, outputs, b)?,
        DecoderKind::Boxes => decode_boxes(spec, outputs, b)?,
    };
    // finite scores only: a NaN from a broken model must not reorder the rest
    candidates.retain(|c| [c.x1, c.y1, c.x2, c.y2, c.score].iter().all(|v| v.is_finite()));
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
    if let Some(threshold) = spec.nms_iou() {
        candidates = suppress(candidates, threshold, |c| c.class, planar_iou);
    }

    let g = geometry;
    let pad = g.pad as f64;
    let mut detections: Vec<Detection> = Vec::with_capacity(candidates.len());
    for c in candidates {
        let x1 = (c.x1 - g.ox) / g.sx - pad;
        let x2 = (c.x2 - g.ox) / g.sx - pad;
        let y1 = ((c.y1 - g.oy) / g.sy).max(0.0);
        let y2 = ((c.y2 - g.oy) / g.sy).min(g.frame_height);
        let (w, h) = (x2 - x1, y2 - y1);
        if w <= 0.0 || h <= 0.0 {
            continue;
        }
        let turns = ((x1 + w / 2.0) / g.frame_width).floor();
        let mut d = Detection::new(BBox::new(x1 - turns * g.frame_width, y1, w, h), c.score);
        d.class = Some(c.class);
        d.depth = c.depth;
        detections.push(d);
    }

    if g.pad > 0 {
        let measure =
            OverlapMeasure::new(Overlap::Hpv, false, ErpFrame { width: g.frame_width, height: g.frame_height });
        let threshold = spec.nms_iou().unwrap_or(0.7);
        // every detection here carries its class (set above)
        let class = |d: &Detection| d.class.unwrap_or(-1);
        detections = suppress(detections, threshold, class, |a, b| measure.iou(&a.bbox, &b.bbox));
    }
    detections.truncate(spec.decoder.max_detections);
    Ok(detections)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ResizePolicy;
    use crate::preprocess::tests::spec;

    fn geometry(spec: &ModelSpec, w: usize, h: usize) -> InputGeometry {
        InputGeometry::new(spec, w, h)
    }

    fn boxes_output(rows: &[[f32; 6]]) -> Vec<OutputTensor> {
        vec![OutputTensor { name: "o".into(), shape: vec![1, rows.len(), 6], data: rows.concat() }]
    }

    #[test]
    fn boxes_threshold_class_filter_and_order() {
        let mut s = spec(100, 50, ResizePolicy::Stretch, 0.0);
        s.classes = vec![1];
        let out = boxes_output(&[
            [10.0, 10.0, 20.0, 30.0, 0.5, 1.0],
            [30.0, 10.0, 40.0, 30.0, 0.9, 1.0],
            [50.0, 10.0, 60.0, 30.0, 0.95, 0.0], // class not kept
            [70.0, 10.0, 80.0, 30.0, 0.05, 1.0], // under the threshold
        ]);
        let d = decode(&s, &out, 0, &geometry(&s, 200, 100)).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!(d[0].score, 0.9f32 as f64);
        // stretch 200x100 -> 100x50 halves; mapped back doubles
        assert_eq!((d[0].bbox.x, d[0].bbox.y, d[0].bbox.w, d[0].bbox.h), (60.0, 20.0, 20.0, 40.0));
    }

    #[test]
    fn nms_is_per_class_and_greedy() {
        let mut s = spec(100, 100, ResizePolicy::Stretch, 0.0);
        s.decoder.nms_iou = Some(0.5);
        let out = boxes_output(&[
            [0.0, 0.0, 10.0, 10.0, 0.8, 0.0],
            [1.0, 0.0, 11.0, 10.0, 0.9, 0.0], // IoU 9/11 with the first: suppresses it
            [1.0, 0.0, 11.0, 10.0, 0.7, 1.0], // other class: kept
        ]);
        let d = decode(&s, &out, 0, &geometry(&s, 100, 100)).unwrap();
        assert_eq!(d.iter().map(|d| (d.score as f32, d.class.unwrap())).collect::<Vec<_>>(), vec![(0.9, 0), (0.7, 1)]);
    }

    #[test]
    fn seam_duplicates_merge_and_centres_wrap() {
        // frame 80 wide, pad 10 each side: the padded image is 100 wide, fed as is.
        let s = spec(100, 20, ResizePolicy::Stretch, 0.125);
        let out = boxes_output(&[
            // the person at frame x 2..8, seen in the frame part (padded 12..18)
            [12.0, 0.0, 18.0, 20.0, 0.9, 0.0],
            // and again in the right margin (padded 92..98 = frame 82..88 = 2..8)
            [92.0, 0.0, 98.0, 20.0, 0.8, 0.0],
            // someone on the seam, seen only in the left margin (frame -4..2)
            [6.0, 0.0, 12.0, 20.0, 0.7, 0.0],
        ]);
        let g = geometry(&s, 80, 20);
        assert_eq!(g.pad, 10);
        let d = decode(&s, &out, 0, &g).unwrap();
        assert_eq!(d.len(), 2, "{d:?}");
        assert_eq!(d[0].bbox.x, 2.0);
        // centre -1 wraps to 79: x = 76, the box runs over the seam
        assert_eq!((d[1].bbox.x, d[1].bbox.w), (76.0, 6.0));
    }

    #[test]
    fn detr_softmax_drops_the_no_object_class() {
        let mut s = spec(10, 10, ResizePolicy::Stretch, 0.0);
        s.decoder.kind = DecoderKind::Detr;
        s.decoder.activation = Activation::Softmax;
        s.decoder.score_threshold = 0.3;
        let outputs = vec![
            OutputTensor { name: "b".into(), shape: vec![1, 2, 4], data: vec![0.5, 0.5, 0.2, 0.2, 0.5, 0.5, 0.4, 0.4] },
            // query 0: no-object wins (dropped under the threshold); query 1: class 1
            OutputTensor { name: "l".into(), shape: vec![1, 2, 3], data: vec![0.0, 0.0, 5.0, 0.0, 3.0, 0.0] },
        ];
        let d = decode(&s, &outputs, 0, &geometry(&s, 10, 10)).unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class, Some(1));
        let e3 = 3f64.exp();
        assert!((d[0].score - e3 / (e3 + 2.0)).abs() < 1e-12);
        assert!((d[0].bbox.w - 4.0).abs() < 1e-6 && (d[0].bbox.x - 3.0).abs() < 1e-6);
    }

    #[test]
    fn wrong_output_shapes_are_named() {
        let s = spec(10, 10, ResizePolicy::Stretch, 0.0);
        let outputs = vec![OutputTensor { name: "o".into(), shape: vec![1, 2, 5], data: vec![0.0; 10] }];
        let e = decode(&s, &outputs, 0, &geometry(&s, 10, 10)).unwrap_err().to_string();
        assert!(e.contains("`o`") && e.contains("[1, 2, 5]"), "{e}");
    }
}
