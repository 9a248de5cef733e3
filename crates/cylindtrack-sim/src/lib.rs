//! Seeded synthetic scenes.
//!
//! - [`bench_scene`]: the fixed scene the speed benchmarks share with the
//!   Python comparison harness (boxes moving in pixels, no physics).
//! - The panoramic scene simulator: a robot with a 360-degree camera on a
//!   ground plane ([`camera`]), people walking around it at metric
//!   distances ([`world`]), a synthetic detector with a real one's failure
//!   modes ([`detector`]), named scenarios ([`scenario`]), and the
//!   frame-by-frame run that yields ground truth, detections with depth,
//!   ego yaw and (optionally) rendered frames ([`sequence`], [`raster`]).
//!
//! Same scenario, same seed: the same sequence, and the same files byte
//! for byte.

mod bench_scene;
pub mod camera;
pub mod degrade;
pub mod detector;
pub mod fleet;
pub mod raster;
pub mod scenario;
pub mod sequence;
pub mod world;

pub use bench_scene::{BenchScene, bench_scene};
pub use scenario::{SCENARIOS, ScenarioConfig};
pub use sequence::{GtObject, SimDetection, SimFrame, SimSequence, simulate};
