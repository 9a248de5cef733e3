//! CylindTrack: depth-aware cylindrical multi-object tracking for 360-degree
//! (equirectangular) video.
//!
//! The tracking core (`geometry`, `motion`, `tracker`) is plain synchronous
//! Rust with no runtime, I/O or network: a researcher can use it as a
//! library, and a benchmark can call [`tracker::Tracker::step`] directly.

pub mod client;
pub mod commands;
pub mod detector;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod io;
pub mod map;
pub mod motion;
pub mod progress;
pub mod service;
pub mod session;
pub mod sim;
pub mod store;
pub mod tracker;

pub use error::{Error, Result};
