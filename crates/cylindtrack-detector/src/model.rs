//! The model contract: the TOML file beside an `.onnx` (docs/detector.md).

use crate::{Error, Result};
use figment::Figment;
use figment::providers::{Format, Toml};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    Nchw,
    Nhwc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ColourOrder {
    Rgb,
    Bgr,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResizePolicy {
    Stretch,
    Letterbox,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecoderKind {
    Yolo,
    Detr,
    Boxes,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Sigmoid,
    Softmax,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderSpec {
    pub kind: DecoderKind,
    #[serde(default = "default_output")]
    pub output: String,
    #[serde(default = "default_boxes")]
    pub boxes: String,
    #[serde(default = "default_logits")]
    pub logits: String,
    #[serde(default)]
    pub depth: Option<String>,
    #[serde(default = "default_activation")]
    pub activation: Activation,
    #[serde(default)]
    pub transposed: bool,
    #[serde(default = "default_score_threshold")]
    pub score_threshold: f64,
    /// `None` in the file means the kind's default: 0.7 for `yolo`, no NMS
    /// for the end-to-end kinds.
    #[serde(default)]
    pub nms_iou: Option<f64>,
    #[serde(default = "default_max_detections")]
    pub max_detections: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct SeamSpec {
    /// Fraction of the width wrap-padded on each side; 0 turns it off.
    #[serde(default)]
    pub pad: f64,
}

/// `[stream]`: a model that carries state from one frame of a session to
/// the next (a temporal mixer's past tokens, a recurrent cell). The pool
/// keeps each session's state and feeds it back (docs/detector.md,
/// "Stateful models").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamSpec {
    /// A jump of more than this many frame indices since the session's last
    /// detected frame restarts it from the initial state: the model's window
    /// no longer holds the frames it was trained to see.
    pub reset_gap: u64,
    #[serde(default)]
    pub state: Vec<StateTensor>,
}

/// One state tensor: fed as `input`, returned as `output`, `[B, shape..]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateTensor {
    pub input: String,
    pub output: String,
    /// Every dimension after the batch, fixed.
    pub shape: Vec<usize>,
    /// The value every element starts a sequence with.
    #[serde(default)]
    pub initial: f32,
}

/// The largest state one session may carry (values, all tensors together):
/// a bound on what a session's memory and checkpoint can grow to.
pub const MAX_STATE_VALUES: usize = 16 << 20;

/// The widest and tallest model input served. An 8K equirectangular frame
/// is 7680 wide, so no real detector is near it; the bound keeps one
/// image's input tensor (3 x width x height f32, about 3 GiB at the bound)
/// countable in `usize` and its sides in the `u32` the image decoder takes.
pub const MAX_INPUT_SIDE: usize = 16_384;

impl StateTensor {
    /// Values per session.
    pub fn values(&self) -> usize {
        self.shape.iter().product()
    }
}

impl StreamSpec {
    fn validate(&self, spec: &ModelSpec) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.reset_gap == 0 {
            return bad("stream.reset_gap must be at least 1 (frames)".into());
        }
        if self.state.is_empty() {
            return bad("[stream] needs at least one [[stream.state]] tensor".into());
        }
        let mut names: Vec<&str> = vec![spec.input.as_str()];
        names.extend(spec.output_names());
        let mut total = 0usize;
        for (k, t) in self.state.iter().enumerate() {
            if t.shape.is_empty() || t.shape.contains(&0) {
                return bad(format!("stream.state[{k}].shape must list dimensions of at least 1, got {:?}", t.shape));
            }
            if !t.initial.is_finite() {
                return bad(format!("stream.state[{k}].initial must be finite"));
            }
            for name in [t.input.as_str(), t.output.as_str()] {
                if name.is_empty() || names.contains(&name) {
                    return bad(format!("stream.state[{k}] names `{name}`, which is empty or already in use"));
                }
                names.push(name);
            }
            let values = t.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
            total = values.and_then(|v| total.checked_add(v)).unwrap_or(usize::MAX);
        }
        if total > MAX_STATE_VALUES {
            return bad(format!(
                "the [[stream.state]] tensors hold {total} values per session; at most {MAX_STATE_VALUES} are served"
            ));
        }
        Ok(())
    }

    /// Values per session, all state tensors together.
    pub fn values(&self) -> usize {
        self.state.iter().map(StateTensor::values).sum()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    pub input: String,
    #[serde(default = "default_layout")]
    pub layout: Layout,
    pub width: usize,
    pub height: usize,
    #[serde(default = "default_colour")]
    pub colour: ColourOrder,
    #[serde(default = "default_scale")]
    pub scale: f64,
    #[serde(default = "default_mean")]
    pub mean: [f64; 3],
    #[serde(default = "default_std")]
    pub std: [f64; 3],
    #[serde(default = "default_resize")]
    pub resize: ResizePolicy,
    #[serde(default = "default_fill")]
    pub letterbox_fill: u8,
    /// Class indices kept; empty keeps every class.
    #[serde(default)]
    pub classes: Vec<i64>,
    pub decoder: DecoderSpec,
    #[serde(default)]
    pub seam: SeamSpec,
    /// Present for a stateful (streaming) model.
    #[serde(default)]
    pub stream: Option<StreamSpec>,
}

fn default_output() -> String {
    "output0".into()
}
fn default_boxes() -> String {
    "boxes".into()
}
fn default_logits() -> String {
    "logits".into()
}
fn default_activation() -> Activation {
    Activation::Sigmoid
}
fn default_score_threshold() -> f64 {
    0.1
}
fn default_max_detections() -> usize {
    300
}
fn default_layout() -> Layout {
    Layout::Nchw
}
fn default_colour() -> ColourOrder {
    ColourOrder::Rgb
}
fn default_scale() -> f64 {
    1.0 / 255.0
}
fn default_mean() -> [f64; 3] {
    [0.0; 3]
}
fn default_std() -> [f64; 3] {
    [1.0; 3]
}
fn default_resize() -> ResizePolicy {
    ResizePolicy::Stretch
}
fn default_fill() -> u8 {
    114
}

impl ModelSpec {
    /// Reads and checks the TOML beside `model` (`x.onnx` -> `x.toml`), or
    /// the file given.
    pub fn load(model: &Path, spec: Option<&Path>) -> Result<Self> {
        let path: PathBuf = spec.map(Path::to_path_buf).unwrap_or_else(|| model.with_extension("toml"));
        if !path.is_file() {
            return Err(Error::Config(format!(
                "the model contract {} does not exist (every .onnx needs its .toml beside it: docs/detector.md)",
                path.display()
            )));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        Self::from_toml(&text, &path)
    }

    /// A contract from its TOML text, checked; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self> {
        let spec: ModelSpec = Figment::from(Toml::string(text)).extract().map_err(|e| {
            Error::Config(format!("{}: {}", origin.display(), cylindtrack_core::text::truncate(e.to_string(), 512)))
        })?;
        spec.validate().map_err(|e| match e {
            Error::Config(m) => Error::Config(format!("{}: {m}", origin.display())),
            other => other,
        })?;
        Ok(spec)
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.width == 0 || self.height == 0 {
            return bad(format!("width and height must be at least 1, got {}x{}", self.width, self.height));
        }
        if self.width > MAX_INPUT_SIDE || self.height > MAX_INPUT_SIDE {
            return bad(format!(
                "width and height must be at most {MAX_INPUT_SIDE}, got {}x{}",
                self.width, self.height
            ));
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return bad(format!("scale must be a positive number, got {}", self.scale));
        }
        if self.std.iter().any(|s| !(s.is_finite() && *s != 0.0)) || self.mean.iter().any(|m| !m.is_finite()) {
            return bad("mean must be finite and std finite and non-zero".into());
        }
        let d = &self.decoder;
        if !(0.0..=1.0).contains(&d.score_threshold) {
            return bad(format!("decoder.score_threshold must lie in [0, 1], got {}", d.score_threshold));
        }
        if let Some(iou) = d.nms_iou
            && !(0.0..=1.0).contains(&iou)
        {
            return bad(format!("decoder.nms_iou must lie in [0, 1], got {iou}"));
        }
        if d.max_detections == 0 {
            return bad("decoder.max_detections must be at least 1".into());
        }
        if !(0.0..0.5).contains(&self.seam.pad) {
            return bad(format!("seam.pad must lie in [0, 0.5), got {}", self.seam.pad));
        }
        if d.kind != DecoderKind::Detr && d.depth.is_some() {
            return bad("decoder.depth names an output, which only the detr decoder reads (boxes carries depth as its 7th column)".into());
        }
        if let Some(stream) = &self.stream {
            stream.validate(self)?;
        }
        Ok(())
    }

    /// The NMS threshold in effect (the kind's default when unset).
    pub fn nms_iou(&self) -> Option<f64> {
        match (self.decoder.nms_iou, self.decoder.kind) {
            (Some(iou), _) => Some(iou),
            (None, DecoderKind::Yolo) => Some(0.7),
            (None, _) => None,
        }
    }

    pub fn keeps_class(&self, class: i64) -> bool {
        self.classes.is_empty() || self.classes.contains(&class)
    }

    /// Output tensors the decoder reads, in the order it reads them.
    pub fn output_names(&self) -> Vec<&str> {
        let d = &self.decoder;
        match d.kind {
            DecoderKind::Yolo | DecoderKind::Boxes => vec![d.output.as_str()],
            DecoderKind::Detr => {
                let mut names = vec![d.boxes.as_str(), d.logits.as_str()];
                names.extend(d.depth.as_deref());
                names
            }
        }
    }

    /// A stateful model's state tensors, in the contract's order (none for
    /// a stateless model).
    pub fn state_tensors(&self) -> impl Iterator<Item = &StateTensor> {
        self.stream.iter().flat_map(|s| s.state.iter())
    }

    /// Every output the engine reads: the decoder's, then the new states.
    pub fn read_outputs(&self) -> Vec<&str> {
        let mut names = self.output_names();
        names.extend(self.state_tensors().map(|t| t.output.as_str()));
        names
    }

    /// Values in one image's input tensor.
    pub fn input_len(&self) -> usize {
        3 * self.width * self.height
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, body: &str) -> PathBuf {
        let model = dir.join("m.onnx");
        std::fs::write(dir.join("m.toml"), body).unwrap();
        model
    }

    #[test]
    fn defaults_fill_what_the_file_leaves_out() {
        let dir = tempfile::tempdir().unwrap();
        let model = write(dir.path(), "input = \"x\"\nwidth = 64\nheight = 32\n[decoder]\nkind = \"yolo\"\n");
        let spec = ModelSpec::load(&model, None).unwrap();
        assert_eq!(spec.layout, Layout::Nchw);
        assert_eq!(spec.decoder.output, "output0");
        assert_eq!(spec.nms_iou(), Some(0.7));
        assert_eq!(spec.decoder.score_threshold, 0.1);
        assert!(spec.keeps_class(5));
        assert_eq!(spec.seam.pad, 0.0);
    }

    #[test]
    fn end_to_end_kinds_have_no_nms_by_default() {
        let dir = tempfile::tempdir().unwrap();
        let model = write(dir.path(), "input = \"x\"\nwidth = 64\nheight = 32\n[decoder]\nkind = \"boxes\"\n");
        assert_eq!(ModelSpec::load(&model, None).unwrap().nms_iou(), None);
    }

    #[test]
    fn bad_contracts_name_the_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let model = write(dir.path(), "input = \"x\"\nwidth = 64\nheight = 32\n[decoder]\nkind = \"ssd\"\n");
        let e = ModelSpec::load(&model, None).unwrap_err().to_string();
        assert!(e.contains("m.toml") && e.contains("ssd"), "{e}");
        let model = write(
            dir.path(),
            "input = \"x\"\nwidth = 64\nheight = 32\n[seam]\npad = 0.7\n[decoder]\nkind = \"detr\"\n",
        );
        let e = ModelSpec::load(&model, None).unwrap_err().to_string();
        assert!(e.contains("seam.pad"), "{e}");
        // Sides whose product overflows were once accepted and panicked
        // when the input was sized.
        let model =
            write(dir.path(), "input = \"x\"\nwidth = 4294967296\nheight = 4294967296\n[decoder]\nkind = \"detr\"\n");
        let e = ModelSpec::load(&model, None).unwrap_err().to_string();
        assert!(e.contains("width and height must be at most 16384"), "{e}");
        let model = write(dir.path(), "input = \"x\"\nwidth = 16384\nheight = 16385\n[decoder]\nkind = \"detr\"\n");
        assert!(ModelSpec::load(&model, None).is_err());
        let model = write(dir.path(), "input = \"x\"\nwidth = 16384\nheight = 16384\n[decoder]\nkind = \"detr\"\n");
        assert_eq!(ModelSpec::load(&model, None).unwrap().input_len(), 3 * 16384 * 16384);
        let e = ModelSpec::load(&dir.path().join("absent.onnx"), None).unwrap_err().to_string();
        assert!(e.contains("absent.toml") && e.contains("does not exist"), "{e}");
    }

    #[test]
    fn a_stream_contract_is_checked_key_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let base = "input = \"x\"\nwidth = 64\nheight = 32\n[decoder]\nkind = \"detr\"\ndepth = \"depth\"\n";
        let stream = |gap: &str, state: &str| format!("{base}[stream]\nreset_gap = {gap}\n{state}");
        let tensor = |input: &str, output: &str, shape: &str| {
            format!("[[stream.state]]\ninput = \"{input}\"\noutput = \"{output}\"\nshape = {shape}\n")
        };
        let ok = stream("3", &tensor("s", "s_out", "[2, 8]"));
        let spec = ModelSpec::load(&write(dir.path(), &ok), None).unwrap();
        let s = spec.stream.as_ref().unwrap();
        assert_eq!((s.reset_gap, s.values(), s.state[0].initial), (3, 16, 0.0));
        for (text, wanted) in [
            (stream("0", &tensor("s", "s_out", "[2]")), "stream.reset_gap"),
            (stream("3", ""), "at least one [[stream.state]]"),
            (stream("3", &tensor("s", "s_out", "[2, 0]")), "stream.state[0].shape"),
            (stream("3", &tensor("s", "s_out", "[]")), "stream.state[0].shape"),
            (stream("3", &tensor("x", "s_out", "[2]")), "`x`, which is empty or already in use"),
            (stream("3", &tensor("s", "depth", "[2]")), "`depth`"),
            (
                stream("3", &format!("{}{}", tensor("s", "a", "[2]"), tensor("t", "a", "[2]"))),
                "stream.state[1] names `a`",
            ),
            (stream("3", &tensor("s", "s_out", "[65536, 65536]")), "at most"),
            (stream("3", &tensor("s", "s_out", "[4294967296, 4294967296, 4294967296]")), "at most"),
        ] {
            let e = ModelSpec::load(&write(dir.path(), &text), None).unwrap_err().to_string();
            assert!(e.contains(wanted), "{text}\n-> {e}");
        }
    }
}
