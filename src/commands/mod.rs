//! The command-line tools' work, kept out of `main.rs` so it can be tested
//! and reused.

pub mod accuracy;
pub mod bench;
pub mod bench_detector;
pub mod eval;
pub mod figure;

pub mod render;
pub mod simulate;
pub mod track;
