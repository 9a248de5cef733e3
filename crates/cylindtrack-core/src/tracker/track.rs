//! Detections as the tracker accepts them, and the per-track state.

use crate::geometry::{BBox, ErpFrame};
use crate::motion::{DepthState, MotionState};
use crate::{Error, Result};
use thin_vec::ThinVec;

/// One detection `O = (box, s, d?, class?, e?)` (docs/method.md §2).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Detection {
    /// Box in pixels (docs/method.md §1); may straddle the seam.
    pub bbox: BBox,
    /// Detector confidence, in `[0, 1]`.
    pub score: f64,
    /// On the detector's own scale.
    #[cfg_attr(feature = "serde", serde(default))]
    pub depth: Option<f64>,
    /// Detector class id; `i64::MIN` is reserved.
    #[cfg_attr(feature = "serde", serde(default))]
    pub class: Option<i64>,
    /// Appearance embedding, used when `lambda_a > 0`; every embedding of a
    /// stream must have the same length, and unit length makes the cost a cosine
    /// (docs/method.md §5).
    #[cfg_attr(feature = "serde", serde(default))]
    pub embedding: Option<Vec<f32>>,
}

impl Detection {
    /// A detection with only a box and a score.
    pub fn new(bbox: BBox, score: f64) -> Self {
        Self { bbox, score, depth: None, class: None, embedding: None }
    }

    /// The same detection with a depth.
    pub fn with_depth(mut self, depth: f64) -> Self {
        self.depth = Some(depth);
        self
    }

    /// Checks docs/method.md §2's rules; the error names the field and the index.
    ///
    /// Every bound is what keeps the filters finite: a box within one frame
    /// size of the frame, a depth within [`MAX_DEPTH`], an embedding whose
    /// norm neither overflows nor vanishes in `f32`. Beyond them the Kalman
    /// covariances (quadratic in `h` and depth, cubic in a frame gap) could
    /// overflow to infinity, and a state with a NaN can be neither answered
    /// nor checkpointed.
    pub fn validate(&self, index: usize, frame: &ErpFrame) -> Result<()> {
        let field = |name: &str| format!("detections[{index}].{name}");
        let b = &self.bbox;
        let (width, height) = (frame.width, frame.height);
        for (name, v, low, high) in [("x", b.x, -width, 2.0 * width), ("y", b.y, -height, 2.0 * height)] {
            if !(v.is_finite() && (low..=high).contains(&v)) {
                return Err(Error::invalid(field(name), format!("must be in [{low}, {high}], got {v}")));
            }
        }
        if !(b.w.is_finite() && (MIN_BOX_SIDE..=width).contains(&b.w)) {
            return Err(Error::invalid(field("w"), format!("must be in [{MIN_BOX_SIDE}, {width}], got {}", b.w)));
        }
        if !(b.h.is_finite() && (MIN_BOX_SIDE..=2.0 * height).contains(&b.h)) {
            return Err(Error::invalid(
                field("h"),
                format!("must be in [{MIN_BOX_SIDE}, {}], got {}", 2.0 * height, b.h),
            ));
        }
        if !(self.score.is_finite() && (0.0..=1.0).contains(&self.score)) {
            return Err(Error::invalid(field("score"), format!("must be in [0, 1], got {}", self.score)));
        }
        if let Some(d) = self.depth
            && !(d.is_finite() && (0.0..=MAX_DEPTH).contains(&d))
        {
            return Err(Error::invalid(field("depth"), format!("must be in [0, {MAX_DEPTH}], got {d}")));
        }
        if self.class == Some(i64::MIN) {
            return Err(Error::invalid(field("class"), format!("{} is reserved", i64::MIN)));
        }
        if let Some(e) = &self.embedding {
            if e.is_empty() || e.len() > MAX_EMBEDDING_LEN {
                return Err(Error::invalid(
                    field("embedding"),
                    format!("must have 1 to {MAX_EMBEDDING_LEN} values, got {}", e.len()),
                ));
            }
            if e.iter().any(|v| !(v.is_finite() && v.abs() <= MAX_EMBEDDING_VALUE)) {
                return Err(Error::invalid(
                    field("embedding"),
                    format!("values must be finite numbers in [-{MAX_EMBEDDING_VALUE}, {MAX_EMBEDDING_VALUE}]"),
                ));
            }
            if norm(e) == 0.0 {
                return Err(Error::invalid(field("embedding"), "must not be all zeros (or too small to normalise)"));
            }
        }
        Ok(())
    }
}

/// The smallest box side, pixels: the aspect ratio `w / h` stays finite
/// (a subnormal height made it infinite).
pub const MIN_BOX_SIDE: f64 = 1e-3;

/// The largest depth a detection may carry, on the detector's scale (a
/// kilometre in millimetres, with room to spare).
pub const MAX_DEPTH: f64 = 1e7;

/// The longest embedding a detection may carry.
pub const MAX_EMBEDDING_LEN: usize = 8192;

/// The largest magnitude of an embedding value: squares summed over
/// [`MAX_EMBEDDING_LEN`] values stay far inside `f32`.
pub const MAX_EMBEDDING_VALUE: f32 = 1e6;

/// Where a track is in its life (docs/method.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum TrackState {
    /// Matched in its last step.
    Tracked,
    /// Unmatched, kept for re-identification within the lost buffer.
    Lost,
    /// Ended; never output again.
    Removed,
}

/// A track's full state. ByteTrack's bookkeeping fields keep their meaning.
///
/// Kept at 280 bytes: an idle session holds its tracks in one exact-size
/// list, and 50 tracks of 280 bytes fit mimalloc's 14 KiB size class where
/// 304-byte tracks took the 16 KiB one (the service's budget: 16 KiB per
/// idle session with 50 tracks, docs/benchmarks.md). Hence the 8-byte [`Compact`] options and the thin
/// embedding pointer; `track_stays_in_its_size_class` guards the size.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Track {
    /// Track id, drawn from the stream's counter when the track is created.
    pub id: u64,
    /// The box filter's state (docs/method.md §3).
    pub motion: MotionState,
    /// DTM state and the last observed depth, from the first depth
    /// observation on.
    pub depth: Option<TrackDepth>,
    /// Unit-norm EMA of the matched detections' embeddings.
    pub embedding: Option<ThinVec<f32>>,
    /// Tracked, Lost or Removed.
    pub state: TrackState,
    /// Once confirmed, for ever (ByteTrack's `is_activated`).
    pub is_activated: bool,
    /// Score of the last matched detection.
    pub score: f64,
    /// Class id of the last matched detection that carried one.
    pub class: Compact<i64>,
    /// Frame index the track was created in.
    pub start_frame: u64,
    /// Frame of the last matched detection (ByteTrack's `frame_id`).
    pub last_frame: u64,
    /// Detections matched, the first included.
    pub hits: u32,
    /// The first frame in which the track was marked Removed. ByteTrack keeps
    /// every removed track in a list that later frames subtract from the lost
    /// list, so a track removed once leaves the lost list the next time it
    /// is in it after that frame.
    pub first_removed_frame: Compact<u64>,
    /// The index of the detection it took in its last match, in that
    /// step's list: what its output names (every output track took one in
    /// its step), kept so that a rebuilt output is the step's exactly.
    /// Sixteen bits keep `Track` in its size class; an index past them
    /// (a frame of 65 535 detections or more) is kept as none.
    /// Checkpoints written before it existed read as none.
    #[cfg_attr(feature = "serde", serde(default = "no_detection"))]
    pub detection: Compact<u16>,
}

/// [`Track::detection`] of a checkpoint that has none.
#[cfg(feature = "serde")]
fn no_detection() -> Compact<u16> {
    Compact::NONE
}

/// A value with one reserved sentinel meaning "none".
pub trait Sentinel: Copy + PartialEq {
    /// The value that stands for `None`.
    const NONE: Self;
}

impl Sentinel for u64 {
    /// Frame indices are refused above `MAX_FRAME_INDEX` (`Tracker::step`).
    const NONE: Self = u64::MAX;
}

impl Sentinel for u16 {
    const NONE: Self = u16::MAX;
}

impl Sentinel for i64 {
    /// Class ids are refused at `i64::MIN` (`Detection::validate`).
    const NONE: Self = i64::MIN;
}

/// `Option<T>` in the size of `T`, the sentinel standing for `None`; it
/// serializes as the `Option`, so snapshots keep their form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Compact<T: Sentinel>(T);

impl<T: Sentinel> Compact<T> {
    /// The `None` value: holds the sentinel.
    pub const NONE: Self = Self(T::NONE);

    /// `value` must not be the sentinel; the edge refuses it.
    pub fn new(value: Option<T>) -> Self {
        Self(value.unwrap_or(T::NONE))
    }

    /// The value, or `None` when the sentinel is held.
    pub fn get(self) -> Option<T> {
        (self.0 != T::NONE).then_some(self.0)
    }
}

#[cfg(feature = "serde")]
impl<T: Sentinel + serde::Serialize> serde::Serialize for Compact<T> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        self.get().serialize(serializer)
    }
}

#[cfg(feature = "serde")]
impl<'de, T: Sentinel + serde::Deserialize<'de>> serde::Deserialize<'de> for Compact<T> {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        match Option::<T>::deserialize(deserializer)? {
            Some(v) if v == T::NONE => Err(serde::de::Error::custom("a reserved value stands for none here")),
            v => Ok(Self::new(v)),
        }
    }
}

/// A track's depth state, from its first detection with depth (docs/method.md §4).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TrackDepth {
    /// The DTM filter (used by the `dtm` depth mode).
    pub filter: DepthState,
    /// The last observed depth (used by the `raw` depth mode).
    pub observed: f64,
}

impl Track {
    /// Track age for duplicate suppression (ByteTrack: `frame_id - start_frame`).
    pub fn lived(&self) -> u64 {
        self.last_frame - self.start_frame
    }

    /// Marks the track Removed in `frame`, keeping the first frame it was marked in.
    pub fn mark_removed(&mut self, frame: u64) {
        self.state = TrackState::Removed;
        if self.first_removed_frame == Compact::NONE {
            self.first_removed_frame = Compact::new(Some(frame));
        }
    }
}

/// Normalises an embedding to unit length (validated non-zero at the edge).
fn norm(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// `v / |v|`; `None` when the norm vanishes (a mixture of opposite unit
/// vectors), which would divide by zero.
pub(crate) fn unit(v: &[f32]) -> Option<ThinVec<f32>> {
    let norm = norm(v);
    (norm > 0.0 && norm.is_finite()).then(|| v.iter().map(|x| x / norm).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn track_stays_in_its_size_class() {
        // 50 tracks must fit mimalloc's 14 KiB size class (see `Track`).
        assert!(std::mem::size_of::<Track>() * 50 <= 14 * 1024, "Track is {} bytes", std::mem::size_of::<Track>());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn compact_round_trips_as_an_option() {
        for v in [None, Some(0i64), Some(-3), Some(i64::MAX)] {
            let c = Compact::new(v);
            assert_eq!(c.get(), v);
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(json, serde_json::to_string(&v).unwrap());
            assert_eq!(serde_json::from_str::<Compact<i64>>(&json).unwrap(), c);
        }
        assert!(serde_json::from_str::<Compact<u64>>(&u64::MAX.to_string()).is_err());
    }

    #[test]
    fn the_reserved_class_is_refused_naming_the_field() {
        let frame = ErpFrame::new(100.0, 50.0).unwrap();
        let mut d = Detection::new(BBox::new(1.0, 1.0, 5.0, 5.0), 0.9);
        d.class = Some(i64::MIN);
        let e = d.validate(3, &frame).unwrap_err().to_string();
        assert!(e.contains("detections[3].class"), "{e}");
        d.class = Some(i64::MIN + 1);
        assert!(d.validate(3, &frame).is_ok());
    }
}
