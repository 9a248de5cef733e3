//! One ONNX Runtime session with its model contract: batches of frames in,
//! detections out. `ort`'s `run` takes `&mut self`, so each pool worker owns
//! one engine.

use super::decode::{OutputTensor, decode};
use super::model::{Layout, ModelSpec};
use super::preprocess::{InputGeometry, RgbFrame, preprocess_into};
use super::runtime::{Provider, Runtime};
use super::stream::StreamState;
use crate::{Error, Result};
use cylindtrack_core::tracker::Detection;
use ort::session::Session;
use ort::value::TensorRef;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq)]
pub struct EngineOptions {
    pub provider: Provider,
    pub device_id: i32,
    /// Run on CPU when the GPU provider asked for does not register.
    pub allow_cpu_fallback: bool,
    /// ONNX Runtime intra-op threads of this session.
    pub threads: usize,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self { provider: Provider::Cpu, device_id: 0, allow_cpu_fallback: false, threads: 1 }
    }
}

pub struct Engine {
    session: Session,
    spec: Arc<ModelSpec>,
    model: PathBuf,
    /// The provider that actually runs (after any allowed fallback).
    provider: Provider,
    /// `Some(n)` when the model's batch dimension is fixed.
    fixed_batch: Option<usize>,
    output_names: Vec<String>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine").field("model", &self.model).field("provider", &self.provider).finish()
    }
}

fn session_error(model: &Path, what: &str, e: impl std::fmt::Display) -> Error {
    Error::Unavailable(format!("{}: {what}: {e}", model.display()))
}

impl Engine {
    pub fn load(runtime: &Runtime, model: &Path, spec: Arc<ModelSpec>, options: &EngineOptions) -> Result<Self> {
        if !model.is_file() {
            return Err(Error::Config(format!("the detector model {} does not exist", model.display())));
        }
        let (session, provider) = match Self::build(runtime, model, options, options.provider) {
            Ok(s) => (s, options.provider),
            Err(e) if options.provider != Provider::Cpu && options.allow_cpu_fallback => {
                tracing::warn!(error = %e, provider = options.provider.name(), "execution provider did not register; running on CPU (allow_cpu_fallback)");
                (Self::build(runtime, model, options, Provider::Cpu)?, Provider::Cpu)
            }
            Err(e) => return Err(e),
        };
        let fixed_batch = Self::check_io(&session, model, &spec)?;
        let output_names = spec.read_outputs().into_iter().map(String::from).collect();
        Ok(Self { session, spec, model: model.to_path_buf(), provider, fixed_batch, output_names })
    }

    fn build(runtime: &Runtime, model: &Path, options: &EngineOptions, provider: Provider) -> Result<Session> {
        let builder = Session::builder(&runtime.environment).map_err(|e| session_error(model, "session options", e))?;
        let builder =
            builder.with_intra_threads(options.threads.max(1)).map_err(|e| session_error(model, "threads", e))?;
        let builder = match provider {
            Provider::Cpu => builder,
            Provider::Cuda => builder
                .with_execution_providers([ort::ep::CUDA::default()
                    .with_device_id(options.device_id)
                    .build()
                    .error_on_failure()])
                .map_err(|e| session_error(model, "the CUDA execution provider did not register", e))?,
            Provider::Tensorrt => builder
                .with_execution_providers([ort::ep::TensorRT::default()
                    .with_device_id(options.device_id)
                    .build()
                    .error_on_failure()])
                .map_err(|e| session_error(model, "the TensorRT execution provider did not register", e))?,
        };
        let mut builder = builder;
        builder.commit_from_file(model).map_err(|e| session_error(model, "cannot load the model", e))
    }

    /// The model's inputs and outputs must be what its contract says.
    fn check_io(session: &Session, model: &Path, spec: &ModelSpec) -> Result<Option<usize>> {
        let bad = |m: String| Err(Error::Config(format!("{}: {m}", model.display())));
        let Some(input) = session.inputs().iter().find(|i| i.name() == spec.input) else {
            let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
            return bad(format!("the contract names input `{}`, the model has {names:?}", spec.input));
        };
        let Some(shape) = input.dtype().tensor_shape() else {
            return bad(format!("input `{}` is not a tensor", spec.input));
        };
        let expected: [i64; 3] = match spec.layout {
            Layout::Nchw => [3, spec.height as i64, spec.width as i64],
            Layout::Nhwc => [spec.height as i64, spec.width as i64, 3],
        };
        if shape.len() != 4 || shape[1..].iter().zip(expected).any(|(&d, e)| d >= 0 && d != e) {
            return bad(format!(
                "input `{}` has shape {:?}; the contract says [B, {}, {}, {}]",
                spec.input,
                &shape[..],
                expected[0],
                expected[1],
                expected[2]
            ));
        }
        for name in spec.read_outputs() {
            if !session.outputs().iter().any(|o| o.name() == name) {
                let names: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
                return bad(format!("the contract names output `{name}`, the model has {names:?}"));
            }
        }
        let declared: Vec<&str> =
            std::iter::once(spec.input.as_str()).chain(spec.state_tensors().map(|t| t.input.as_str())).collect();
        if let Some(extra) = session.inputs().iter().find(|i| !declared.contains(&i.name())) {
            return bad(format!(
                "the model takes input `{}`, which the contract does not declare (a stateful model lists it in [[stream.state]])",
                extra.name()
            ));
        }
        for (k, t) in spec.state_tensors().enumerate() {
            let Some(input) = session.inputs().iter().find(|i| i.name() == t.input) else {
                let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
                return bad(format!("stream.state[{k}] names input `{}`, the model has {names:?}", t.input));
            };
            let Some(dims) = input.dtype().tensor_shape() else {
                return bad(format!("state input `{}` is not a tensor", t.input));
            };
            let fits = dims.len() == t.shape.len() + 1
                && dims[1..].iter().zip(&t.shape).all(|(&d, &want)| d < 0 || d as usize == want);
            if !fits {
                return bad(format!(
                    "state input `{}` has shape {:?}; the contract says [B, {}]",
                    t.input,
                    &dims[..],
                    t.shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
                ));
            }
        }
        Ok((shape[0] > 0).then_some(shape[0] as usize))
    }

    pub fn spec(&self) -> &Arc<ModelSpec> {
        &self.spec
    }

    pub fn provider(&self) -> Provider {
        self.provider
    }

    /// The largest batch this model takes (`None`: any).
    pub fn fixed_batch(&self) -> Option<usize> {
        self.fixed_batch
    }

    /// Runs `batch` preprocessed images stacked in `input`, with a stateful
    /// model's state tensors stacked in `states` (one buffer per
    /// `[[stream.state]]`, `batch` states each; empty for a stateless model).
    /// A model with a fixed batch size is run in pieces of that size.
    pub fn run(&mut self, input: &[f32], states: &[Vec<f32>], batch: usize) -> Result<Vec<OutputTensor>> {
        let per_image = self.spec.input_len();
        assert_eq!(input.len(), per_image * batch, "the batch buffer must hold `batch` images");
        let state_lens: Vec<usize> = self.spec.state_tensors().map(|t| t.values()).collect();
        assert_eq!(states.len(), state_lens.len(), "one buffer per state tensor");
        for (buffer, len) in states.iter().zip(&state_lens) {
            assert_eq!(buffer.len(), len * batch, "each state buffer must hold `batch` states");
        }
        match self.fixed_batch {
            Some(fixed) if fixed != batch => {
                if fixed != 1 {
                    return Err(Error::Config(format!(
                        "{} has a fixed batch of {fixed}; only fixed batch 1 or a dynamic batch are served",
                        self.model.display()
                    )));
                }
                let mut merged: Option<Vec<OutputTensor>> = None;
                for (b, image) in input.chunks_exact(per_image).enumerate() {
                    let one: Vec<&[f32]> =
                        states.iter().zip(&state_lens).map(|(s, &len)| &s[b * len..(b + 1) * len]).collect();
                    let outputs = self.run_exact(image, &one, 1)?;
                    match &mut merged {
                        None => merged = Some(outputs),
                        Some(m) => {
                            for (all, one) in m.iter_mut().zip(outputs) {
                                all.shape[0] += 1;
                                all.data.extend_from_slice(&one.data);
                            }
                        }
                    }
                }
                Ok(merged.unwrap_or_default())
            }
            _ => {
                let states: Vec<&[f32]> = states.iter().map(Vec::as_slice).collect();
                self.run_exact(input, &states, batch)
            }
        }
    }

    fn run_exact(&mut self, input: &[f32], states: &[&[f32]], batch: usize) -> Result<Vec<OutputTensor>> {
        let spec = &self.spec;
        let shape = match spec.layout {
            Layout::Nchw => vec![batch, 3, spec.height, spec.width],
            Layout::Nhwc => vec![batch, spec.height, spec.width, 3],
        };
        let tensor =
            TensorRef::from_array_view((shape, input)).map_err(|e| Error::Internal(format!("input tensor: {e}")))?;
        let mut feeds: Vec<(&str, ort::session::SessionInputValue<'_>)> = vec![(spec.input.as_str(), tensor.into())];
        for (t, &buffer) in spec.state_tensors().zip(states) {
            let shape: Vec<usize> = std::iter::once(batch).chain(t.shape.iter().copied()).collect();
            let tensor = TensorRef::from_array_view((shape, buffer))
                .map_err(|e| Error::Internal(format!("state tensor `{}`: {e}", t.input)))?;
            feeds.push((t.input.as_str(), tensor.into()));
        }
        let model = &self.model;
        let outputs = self
            .session
            .run(feeds)
            .map_err(|e| Error::Internal(format!("{}: inference failed: {e}", model.display())))?;
        self.output_names
            .iter()
            .map(|name| {
                let value = outputs
                    .get(name)
                    .ok_or_else(|| Error::Internal(format!("{}: no output `{name}`", model.display())))?;
                let (shape, data) = value
                    .try_extract_tensor::<f32>()
                    .map_err(|e| Error::Internal(format!("{}: output `{name}` is not f32: {e}", model.display())))?;
                Ok(OutputTensor {
                    name: name.clone(),
                    shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                    data: data.to_vec(),
                })
            })
            .collect()
    }

    /// One buffer per state tensor holding the batch's states in order: a
    /// frame's previous state, or the contract's initial values.
    pub fn stack_states<'a>(&self, previous: impl ExactSizeIterator<Item = Option<&'a StreamState>>) -> Vec<Vec<f32>> {
        let Some(stream) = &self.spec.stream else { return Vec::new() };
        let batch = previous.len();
        let mut buffers: Vec<Vec<f32>> = stream.state.iter().map(|t| Vec::with_capacity(t.values() * batch)).collect();
        for state in previous {
            for (k, (t, buffer)) in stream.state.iter().zip(&mut buffers).enumerate() {
                match state {
                    Some(s) => buffer.extend_from_slice(&s.tensors[k]),
                    None => buffer.resize(buffer.len() + t.values(), t.initial),
                }
            }
        }
        buffers
    }

    /// Image `b`'s new state from a batch's outputs.
    pub fn state_of(&self, outputs: &[OutputTensor], b: usize, frame: u64) -> Result<Option<StreamState>> {
        let Some(stream) = &self.spec.stream else { return Ok(None) };
        let tensors = stream
            .state
            .iter()
            .map(|t| {
                let out = outputs
                    .iter()
                    .find(|o| o.name == t.output)
                    .ok_or_else(|| Error::Internal(format!("no state output `{}`", t.output)))?;
                let len = t.values();
                if out.data.len() < (b + 1) * len || out.shape.iter().skip(1).product::<usize>() != len {
                    return Err(Error::Internal(format!(
                        "state output `{}` has shape {:?}; the contract says [B, {:?}]",
                        t.output, out.shape, t.shape
                    )));
                }
                let values = out.data[b * len..(b + 1) * len].to_vec();
                // a state that is not finite would poison every later frame
                // of the session and could not be checkpointed
                if values.iter().any(|v| !v.is_finite()) {
                    return Err(Error::Internal(format!(
                        "state output `{}` holds a value that is not finite",
                        t.output
                    )));
                }
                Ok(values)
            })
            .collect::<Result<_>>()?;
        Ok(Some(StreamState { frame, tensors }))
    }

    /// Preprocess, run and decode frames in one batch: the pool's work
    /// without the queue, and the reference the pool is measured against.
    /// A stateful model starts every frame from its initial state here; see
    /// [`Self::detect_sequences`].
    pub fn detect(&mut self, frames: &[RgbFrame]) -> Result<Vec<Vec<Detection>>> {
        let starts = vec![(0, None); frames.len()];
        Ok(self.detect_sequences(frames, &starts)?.into_iter().map(|(d, _)| d).collect())
    }

    /// [`Self::detect`] for frames of different sequences: `steps[b]` is
    /// frame `b`'s index and the state it continues from (`None`: the
    /// start). Returns each frame's detections and new state (`None` for a
    /// stateless model).
    pub fn detect_sequences(
        &mut self,
        frames: &[RgbFrame],
        steps: &[(u64, Option<&StreamState>)],
    ) -> Result<Vec<(Vec<Detection>, Option<StreamState>)>> {
        assert_eq!(frames.len(), steps.len(), "one step per frame");
        let per_image = self.spec.input_len();
        let mut input = vec![0.0f32; per_image * frames.len()];
        let geometries: Vec<InputGeometry> = frames
            .iter()
            .zip(input.chunks_exact_mut(per_image))
            .map(|(frame, out)| preprocess_into(&self.spec, frame, out))
            .collect();
        let states = self.stack_states(steps.iter().map(|&(_, s)| s));
        let outputs = self.run(&input, &states, frames.len())?;
        geometries
            .iter()
            .zip(steps)
            .enumerate()
            .map(|(b, (g, &(frame, _)))| Ok((decode(&self.spec, &outputs, b, g)?, self.state_of(&outputs, b, frame)?)))
            .collect()
    }
}
