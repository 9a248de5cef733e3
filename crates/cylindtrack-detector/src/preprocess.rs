//! Frame to model input (docs/detector.md steps 1-3): seam padding, resize,
//! normalisation, layout, fused into one pass over the output tensor.
//!
//! The resampling is written here rather than taken from `image` or
//! `fast_image_resize`: both antialias when downscaling, and the model was
//! trained on plain bilinear half-pixel sampling (PyTorch's
//! `interpolate(align_corners=False)`); serving has to feed it the same
//! pixels, and the Python reference checks that it does.

use super::model::{ColourOrder, Layout, ModelSpec, ResizePolicy};
use crate::{Error, Result};

/// A decoded RGB8 frame, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbFrame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

impl RgbFrame {
    pub fn new(width: usize, height: usize, pixels: Vec<u8>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::invalid("frame.image", format!("the image is {width}x{height}")));
        }
        if pixels.len() != width * height * 3 {
            return Err(Error::invalid(
                "frame.image.data",
                format!("{width}x{height} RGB8 needs {} bytes, got {}", width * height * 3, pixels.len()),
            ));
        }
        Ok(Self { width, height, pixels })
    }
}

/// Where the frame went in the model input, to map boxes back (step 7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputGeometry {
    pub frame_width: f64,
    pub frame_height: f64,
    /// Seam padding in frame columns, each side.
    pub pad: usize,
    pub sx: f64,
    pub sy: f64,
    pub ox: f64,
    pub oy: f64,
}

impl InputGeometry {
    pub fn new(spec: &ModelSpec, frame_width: usize, frame_height: usize) -> Self {
        let pad = (spec.seam.pad * frame_width as f64).round() as usize;
        let padded = (frame_width + 2 * pad) as f64;
        let (w, h) = (spec.width as f64, spec.height as f64);
        let fh = frame_height as f64;
        match spec.resize {
            ResizePolicy::Stretch => InputGeometry {
                frame_width: frame_width as f64,
                frame_height: fh,
                pad,
                sx: w / padded,
                sy: h / fh,
                ox: 0.0,
                oy: 0.0,
            },
            ResizePolicy::Letterbox => {
                let r = (w / padded).min(h / fh);
                let (nw, nh) = ((padded * r).round(), (fh * r).round());
                InputGeometry {
                    frame_width: frame_width as f64,
                    frame_height: fh,
                    pad,
                    sx: r,
                    sy: r,
                    ox: ((w - nw) / 2.0).floor(),
                    oy: ((h - nh) / 2.0).floor(),
                }
            }
        }
    }

    /// The resampled image's size and place in the input.
    fn target(&self, spec: &ModelSpec) -> (usize, usize, usize, usize) {
        match spec.resize {
            ResizePolicy::Stretch => (spec.width, spec.height, 0, 0),
            ResizePolicy::Letterbox => {
                let padded = self.frame_width + 2.0 * self.pad as f64;
                let nw = ((padded * self.sx).round() as usize).clamp(1, spec.width);
                let nh = ((self.frame_height * self.sy).round() as usize).clamp(1, spec.height);
                (nw, nh, self.ox as usize, self.oy as usize)
            }
        }
    }
}

/// One axis of the bilinear sampling: source indices and the weight of the
/// second.
fn axis_taps(source: usize, target: usize) -> Vec<(usize, usize, f64)> {
    let ratio = source as f64 / target as f64;
    let last = (source - 1) as f64;
    (0..target)
        .map(|t| {
            let u = ((t as f64 + 0.5) * ratio - 0.5).clamp(0.0, last);
            let i0 = u.floor() as usize;
            let i1 = (i0 + 1).min(source - 1);
            (i0, i1, u - i0 as f64)
        })
        .collect()
}

/// Writes one frame's model input into `out` (`spec.input_len()` values).
pub fn preprocess_into(spec: &ModelSpec, frame: &RgbFrame, out: &mut [f32]) -> InputGeometry {
    debug_assert_eq!(out.len(), spec.input_len());
    let geometry = InputGeometry::new(spec, frame.width, frame.height);
    let (w, h) = (spec.width, spec.height);
    let (tw, th, ox, oy) = geometry.target(spec);
    let pad = geometry.pad;
    let padded_width = frame.width + 2 * pad;
    // model channel k reads this RGB channel
    let source_channel = |k: usize| match spec.colour {
        ColourOrder::Rgb => k,
        ColourOrder::Bgr => 2 - k,
    };
    let normalise = |value: f64, k: usize| ((value * spec.scale - spec.mean[k]) / spec.std[k]) as f32;
    let index = |k: usize, row: usize, col: usize| match spec.layout {
        Layout::Nchw => (k * h + row) * w + col,
        Layout::Nhwc => (row * w + col) * 3 + k,
    };

    if tw != w || th != h {
        let fill = spec.letterbox_fill as f64;
        for k in 0..3 {
            let v = normalise(fill, k);
            for row in 0..h {
                for col in 0..w {
                    out[index(k, row, col)] = v;
                }
            }
        }
    }

    // Column taps address the padded image; map them to frame columns once.
    let to_frame_column = |j: usize| (j + frame.width - pad % frame.width) % frame.width;
    let columns: Vec<(usize, usize, f64)> =
        axis_taps(padded_width, tw).into_iter().map(|(a, b, t)| (to_frame_column(a), to_frame_column(b), t)).collect();
    let rows = axis_taps(frame.height, th);
    let stride = frame.width * 3;
    let px = &frame.pixels;
    for (r, &(y0, y1, b)) in rows.iter().enumerate() {
        let (row0, row1) = (&px[y0 * stride..(y0 + 1) * stride], &px[y1 * stride..(y1 + 1) * stride]);
        for (c, &(x0, x1, a)) in columns.iter().enumerate() {
            for k in 0..3 {
                let s = source_channel(k);
                let top = (1.0 - a) * row0[x0 * 3 + s] as f64 + a * row0[x1 * 3 + s] as f64;
                let bottom = (1.0 - a) * row1[x0 * 3 + s] as f64 + a * row1[x1 * 3 + s] as f64;
                out[index(k, oy + r, ox + c)] = normalise((1.0 - b) * top + b * bottom, k);
            }
        }
    }
    geometry
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::{DecoderKind, DecoderSpec, SeamSpec};

    pub(crate) fn spec(width: usize, height: usize, resize: ResizePolicy, pad: f64) -> ModelSpec {
        ModelSpec {
            input: "images".into(),
            layout: Layout::Nchw,
            width,
            height,
            colour: ColourOrder::Rgb,
            scale: 1.0,
            mean: [0.0; 3],
            std: [1.0; 3],
            resize,
            letterbox_fill: 7,
            classes: vec![],
            decoder: DecoderSpec {
                kind: DecoderKind::Boxes,
                output: "o".into(),
                boxes: "b".into(),
                logits: "l".into(),
                depth: None,
                activation: crate::model::Activation::Sigmoid,
                transposed: false,
                score_threshold: 0.1,
                nms_iou: None,
                max_detections: 10,
            },
            seam: SeamSpec { pad },
            stream: None,
        }
    }

    fn gradient(width: usize, height: usize) -> RgbFrame {
        let mut pixels = Vec::new();
        for y in 0..height {
            for x in 0..width {
                pixels.extend([(x * 7 % 256) as u8, (y * 11 % 256) as u8, ((x + y) % 256) as u8]);
            }
        }
        RgbFrame::new(width, height, pixels).unwrap()
    }

    #[test]
    fn equal_sizes_copy_pixels() {
        let frame = gradient(9, 5);
        let s = spec(9, 5, ResizePolicy::Stretch, 0.0);
        let mut out = vec![0.0; s.input_len()];
        preprocess_into(&s, &frame, &mut out);
        for y in 0..5 {
            for x in 0..9 {
                for k in 0..3 {
                    assert_eq!(out[(k * 5 + y) * 9 + x], frame.pixels[(y * 9 + x) * 3 + k] as f32);
                }
            }
        }
    }

    #[test]
    fn seam_padding_wraps_columns() {
        // pad 2 of 8 columns each side: padded column j is frame column (j - 2) mod 8
        let frame = gradient(8, 3);
        let s = spec(12, 3, ResizePolicy::Stretch, 0.25);
        let mut out = vec![0.0; s.input_len()];
        let g = preprocess_into(&s, &frame, &mut out);
        assert_eq!(g.pad, 2);
        for (j, &value) in out.iter().take(12).enumerate() {
            let source = (j + 8 - 2) % 8;
            assert_eq!(value, frame.pixels[source * 3] as f32, "column {j}");
        }
    }

    #[test]
    fn halving_averages_pixel_pairs() {
        // half-pixel centres: output t samples u = 2t + 0.5, the mean of 2t and 2t+1
        let frame = gradient(8, 2);
        let s = spec(4, 1, ResizePolicy::Stretch, 0.0);
        let mut out = vec![0.0; s.input_len()];
        preprocess_into(&s, &frame, &mut out);
        let p = |x: usize, y: usize| frame.pixels[(y * 8 + x) * 3] as f64;
        for (t, &value) in out.iter().take(4).enumerate() {
            let expected = 0.25 * (p(2 * t, 0) + p(2 * t + 1, 0) + p(2 * t, 1) + p(2 * t + 1, 1));
            assert!((value as f64 - expected).abs() < 1e-4, "{t}: {value} vs {expected}");
        }
    }

    #[test]
    fn letterbox_centres_and_fills() {
        let frame = gradient(20, 10);
        let s = spec(10, 10, ResizePolicy::Letterbox, 0.0);
        let mut out = vec![0.0; s.input_len()];
        let g = preprocess_into(&s, &frame, &mut out);
        assert_eq!((g.sx, g.ox, g.oy), (0.5, 0.0, 2.0));
        for col in 0..10 {
            assert_eq!(out[col], 7.0, "top band is fill");
            assert_eq!(out[9 * 10 + col], 7.0, "bottom band is fill");
        }
        assert_ne!(out[2 * 10 + 5], 7.0);
    }

    #[test]
    fn raw_frames_must_match_their_size() {
        let e = RgbFrame::new(4, 4, vec![0; 47]).unwrap_err().to_string();
        assert!(e.contains("frame.image.data") && e.contains("48"), "{e}");
    }
}
