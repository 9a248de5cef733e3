//! Detections as the tracker accepts them, and the per-track state.

use crate::geometry::{BBox, ErpFrame};
use crate::motion::{DepthState, MotionState};
use crate::{Error, Result};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use thin_vec::ThinVec;

/// One detection `O = (box, s, d?, class?, e?)` (docs/method.md §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub bbox: BBox,
    pub score: f64,
    /// On the detector's own scale.
    #[serde(default)]
    pub depth: Option<f64>,
    #[serde(default)]
    pub class: Option<i64>,
    #[serde(default)]
    pub embedding: Option<Vec<f32>>,
}

impl Detection {
    pub fn new(bbox: BBox, score: f64) -> Self {
        Self { bbox, score, depth: None, class: None, embedding: None }
    }

    pub fn with_depth(mut self, depth: f64) -> Self {
        self.depth = Some(depth);
        self
    }

    /// Checks docs/method.md §2's rules; the error names the field and the index.
    pub fn validate(&self, index: usize, frame: &ErpFrame) -> Result<()> {
        let field = |name: &str| format!("detections[{index}].{name}");
        let b = &self.bbox;
        for (name, v) in [("x", b.x), ("y", b.y), ("w", b.w), ("h", b.h)] {
            if !v.is_finite() {
                return Err(Error::invalid(field(name), format!("must be finite, got {v}")));
            }
        }
        if b.w <= 0.0 || b.w > frame.width {
            return Err(Error::invalid(field("w"), format!("must be in (0, {}], got {}", frame.width, b.w)));
        }
        if b.h <= 0.0 {
            return Err(Error::invalid(field("h"), format!("must be > 0, got {}", b.h)));
        }
        if !(self.score.is_finite() && (0.0..=1.0).contains(&self.score)) {
            return Err(Error::invalid(field("score"), format!("must be in [0, 1], got {}", self.score)));
        }
        if let Some(d) = self.depth
            && !d.is_finite()
        {
            return Err(Error::invalid(field("depth"), format!("must be finite, got {d}")));
        }
        if self.class == Some(i64::MIN) {
            return Err(Error::invalid(field("class"), format!("{} is reserved", i64::MIN)));
        }
        if let Some(e) = &self.embedding {
            if e.is_empty() || e.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid(field("embedding"), "must be a non-empty vector of finite numbers"));
            }
            if e.iter().all(|v| *v == 0.0) {
                return Err(Error::invalid(field("embedding"), "must not be all zeros"));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrackState {
    Tracked,
    Lost,
    Removed,
}

/// A track's full state. ByteTrack's bookkeeping fields keep their meaning.
///
/// Kept at 280 bytes: an idle session holds its tracks in one exact-size
/// list, and 50 tracks of 280 bytes fit mimalloc's 14 KiB size class where
/// 304-byte tracks took the 16 KiB one (the 16 KiB per idle session
/// with 50 tracks). Hence the 8-byte [`Compact`] options and the thin
/// embedding pointer; `track_stays_in_its_size_class` guards the size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Track {
    pub id: u64,
    pub motion: MotionState,
    /// DTM state and the last observed depth, from the first depth
    /// observation on.
    pub depth: Option<TrackDepth>,
    /// Unit-norm EMA of the matched detections' embeddings.
    pub embedding: Option<ThinVec<f32>>,
    pub state: TrackState,
    /// Once confirmed, for ever (ByteTrack's `is_activated`).
    pub is_activated: bool,
    pub score: f64,
    pub class: Compact<i64>,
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
}

/// A value with one reserved sentinel meaning "none".
pub trait Sentinel: Copy + PartialEq {
    const NONE: Self;
}

impl Sentinel for u64 {
    /// Frame indices are refused at `u64::MAX` (`Tracker::step`).
    const NONE: Self = u64::MAX;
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
    pub const NONE: Self = Self(T::NONE);

    /// `value` must not be the sentinel; the edge refuses it.
    pub fn new(value: Option<T>) -> Self {
        Self(value.unwrap_or(T::NONE))
    }

    pub fn get(self) -> Option<T> {
        (self.0 != T::NONE).then_some(self.0)
    }
}

impl<T: Sentinel + Serialize> Serialize for Compact<T> {
    fn serialize<S: Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        self.get().serialize(serializer)
    }
}

impl<'de, T: Sentinel + Deserialize<'de>> Deserialize<'de> for Compact<T> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        match Option::<T>::deserialize(deserializer)? {
            Some(v) if v == T::NONE => Err(serde::de::Error::custom("a reserved value stands for none here")),
            v => Ok(Self::new(v)),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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

    pub fn mark_removed(&mut self, frame: u64) {
        self.state = TrackState::Removed;
        if self.first_removed_frame == Compact::NONE {
            self.first_removed_frame = Compact::new(Some(frame));
        }
    }
}

/// Normalises an embedding to unit length (validated non-zero at the edge).
pub(crate) fn unit(v: &[f32]) -> ThinVec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter().map(|x| x / norm).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn track_stays_in_its_size_class() {
        // 50 tracks must fit mimalloc's 14 KiB size class (see `Track`).
        assert!(std::mem::size_of::<Track>() * 50 <= 14 * 1024, "Track is {} bytes", std::mem::size_of::<Track>());
    }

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
