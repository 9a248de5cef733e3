//! CylindTrack's tracker: depth-aware cylindrical multi-object tracking for
//! 360-degree (equirectangular, ERP) video.
//!
//! A [`Tracker`] follows the objects of one camera stream. Horizontal
//! position is a longitude kept unwrapped in the Kalman state, so a person
//! who walks across the image's left/right seam keeps one identity; overlap
//! is periodic in the horizontal direction; depth, when the detector gives
//! it, is a filtered per-track state; association is ByteTrack's two stages
//! over a cost that fuses overlap, depth, angle and score (docs/method.md in
//! the repository holds the method, section by section).
//!
//! The crate is plain synchronous Rust: no runtime, no I/O, no network. The
//! `serde` feature adds `Serialize`/`Deserialize` to the tracker's state
//! (a serialized [`Tracker`] is a checkpoint that continues exactly) and
//! `TrackerConfig::with_overrides` for settings given as `key=value`.
//!
//! # Example: one person crossing the seam
//!
//! ```
//! use cylindtrack_core::{BBox, Detection, ErpFrame, Preset, Tracker};
//!
//! let frame = ErpFrame::new(3840.0, 1920.0)?;
//! let mut tracker = Tracker::new(Preset::Gated.config(), frame, 30.0)?;
//! let mut ids = Vec::new();
//! for t in 0..60u64 {
//!     // 20 px a frame to the right: the box reaches the right edge at
//!     // frame 30 and comes back in at the left (x wraps modulo the width).
//!     let x = (3000.0 + 20.0 * t as f64) % 3840.0;
//!     let person = Detection::new(BBox::new(x, 800.0, 120.0, 300.0), 0.9).with_depth(4.0);
//!     let out = tracker.step(t, &[person], None)?;
//!     ids.extend(out.tracks.iter().map(|track| track.id));
//! }
//! // One identity from the first confirmed frame to the last, seam or not.
//! ids.dedup();
//! assert_eq!(ids.len(), 1);
//! # Ok::<(), cylindtrack_core::Error>(())
//! ```
#![warn(missing_docs)]

pub mod error;
pub mod fleet;
pub mod geometry;
pub mod map;
pub mod motion;
pub mod text;
pub mod tracker;

pub use error::{Error, Result};
pub use geometry::{BBox, ErpFrame, Overlap};
pub use map::{CameraInMap, Mounting, Pose};
pub use tracker::{Detection, Preset, StepOutput, TrackOutput, TrackState, Tracker, TrackerConfig};
