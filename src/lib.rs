//! CylindTrack: depth-aware cylindrical multi-object tracking for 360-degree
//! (equirectangular) video.
//!
//! This package is the service and the command line. The tracker itself
//! (`geometry`, `motion`, `tracker`, `map`) is the `cylindtrack-core` crate,
//! plain synchronous Rust with no runtime, I/O or network, which a robot or
//! a Python extension links without any of this; the evaluator and the
//! MOTChallenge files (`eval`, `io`) are `cylindtrack-eval`
//! (docs/architecture.md).

pub mod client;
pub mod commands;
pub mod error;
pub mod progress;
pub mod service;

pub use error::{Error, Result};

// The tracker lives in its own crate (crates/cylindtrack-core) so that it can
// be used without the service; these keep its modules at their old paths.
pub use cylindtrack_core::{fleet, geometry, map, motion, tracker};
// The evaluator and the MOTChallenge files are crates/cylindtrack-eval.
pub use cylindtrack_eval as eval;
pub use cylindtrack_eval::io;
// What a session is (its key, spec and rules) is the api crate's, below
// both the service and the store.
pub use cylindtrack_api::session;
// The simulator and the detector are crates/cylindtrack-sim and
// crates/cylindtrack-detector.
pub use cylindtrack_detector as detector;
// Persistence is crates/cylindtrack-store.
pub use cylindtrack_sim as sim;
pub use cylindtrack_store as store;
