//! Frames in, detections out: the ONNX detector (model contract in
//! docs/detector.md), its batched worker pool, and the settings that
//! configure both.

pub mod decode;
pub mod engine;
pub mod error;
pub mod image_input;
pub mod model;
pub mod pool;
pub mod preprocess;
pub mod runtime;
pub mod stream;

pub use engine::{Engine, EngineOptions};
pub use error::{Error, Result};
pub use image_input::{ImageFormat, ImageInput, decode_image};
pub use model::{ModelSpec, StreamSpec};
pub use pool::{Detected, DetectorPool, PoolMetrics, PoolSettings};
pub use preprocess::{InputGeometry, RgbFrame};
pub use runtime::{Provider, Runtime};
pub use stream::{SequenceStep, StreamState};

use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;

/// `[detector]` in the service configuration. No model, no detector:
/// image frames are then answered FAILED_PRECONDITION.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorSettings {
    /// The `.onnx` file; its contract is the `.toml` beside it.
    pub model: Option<PathBuf>,
    /// The contract, when it is not beside the model.
    pub model_config: Option<PathBuf>,
    /// `libonnxruntime.so`; default: `ORT_DYLIB_PATH`, then what
    /// `tools/setup_ort.sh` unpacks under `.ort/`.
    pub runtime: Option<PathBuf>,
    pub provider: Provider,
    pub device_id: i32,
    /// Run on CPU when the GPU provider asked for does not register,
    /// instead of refusing to start.
    pub allow_cpu_fallback: bool,
    /// ONNX Runtime threads per worker.
    pub threads: usize,
    /// Refuse to start when the model or runtime cannot be loaded. With
    /// `false` the service starts anyway, serves detections, and answers
    /// image frames FAILED_PRECONDITION with the reason.
    pub required: bool,
    /// Worker threads, each with its own ONNX Runtime session.
    pub workers: usize,
    /// Frames per inference call at most (Triton's `max_batch_size`); 0:
    /// the running provider's default (1 on CPU, 8 on CUDA and TensorRT).
    pub max_batch: usize,
    /// How long the oldest queued frame waits for a fuller batch
    /// (Triton's `max_queue_delay_microseconds`).
    pub max_queue_delay_us: u64,
    /// Frames admitted and not yet taken by a worker; beyond it,
    /// RESOURCE_EXHAUSTED.
    pub queue_capacity: usize,
    /// A stateful model: the jump in frame index beyond which a session's
    /// state restarts, instead of the contract's `stream.reset_gap`.
    pub state_reset_gap: Option<u64>,
}

impl Default for DetectorSettings {
    fn default() -> Self {
        Self {
            model: None,
            model_config: None,
            runtime: None,
            provider: Provider::Cpu,
            device_id: 0,
            allow_cpu_fallback: false,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            required: true,
            workers: PoolSettings::default().workers,
            max_batch: 0,
            max_queue_delay_us: PoolSettings::default().max_queue_delay_us,
            queue_capacity: PoolSettings::default().queue_capacity,
            state_reset_gap: None,
        }
    }
}

impl DetectorSettings {
    pub fn validate(&self) -> Result<()> {
        if self.threads == 0 {
            return Err(Error::Config("detector.threads must be at least 1".into()));
        }
        if self.state_reset_gap == Some(0) {
            return Err(Error::Config("detector.state_reset_gap must be at least 1 (frames)".into()));
        }
        // max_batch 0 is resolved against the provider when the pool starts.
        PoolSettings { max_batch: self.max_batch.max(1), ..self.pool() }.validate()
    }

    pub fn pool(&self) -> PoolSettings {
        PoolSettings {
            workers: self.workers,
            max_batch: self.max_batch,
            max_queue_delay_us: self.max_queue_delay_us,
            queue_capacity: self.queue_capacity,
        }
    }

    /// The configured model; an empty path means none.
    pub fn model_path(&self) -> Option<&std::path::Path> {
        self.model.as_deref().filter(|p| !p.as_os_str().is_empty())
    }

    pub fn engine_options(&self) -> EngineOptions {
        EngineOptions {
            provider: self.provider,
            device_id: self.device_id,
            allow_cpu_fallback: self.allow_cpu_fallback,
            threads: self.threads,
        }
    }

    /// Loads the runtime, the contract and the model into a running pool;
    /// `Ok(None)` when no model is configured.
    pub fn start(&self, metrics: impl FnOnce(Provider) -> PoolMetrics) -> Result<Option<DetectorPool>> {
        let Some(model) = self.model_path() else { return Ok(None) };
        if !model.is_file() {
            return Err(Error::Config(format!("detector.model {} does not exist", model.display())));
        }
        let mut spec = ModelSpec::load(model, self.model_config.as_deref())?;
        if let (Some(gap), Some(stream)) = (self.state_reset_gap, spec.stream.as_mut()) {
            stream.reset_gap = gap;
        }
        let spec = Arc::new(spec);
        let runtime = runtime::load(self.runtime.as_deref(), self.provider)?;
        DetectorPool::start(&runtime, model, spec, &self.engine_options(), &self.pool(), metrics).map(Some)
    }
}
