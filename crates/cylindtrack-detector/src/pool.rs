//! The batched detector worker pool.
//!
//! Frames from every session share one bounded queue. Each worker owns an
//! [`Engine`] (ort's `run` takes `&mut self`) and forms batches the way
//! Triton's dynamic batcher does: it takes up to `max_batch` queued frames,
//! and when fewer are waiting it holds the oldest for at most
//! `max_queue_delay_us` for more to arrive. Decoding and preprocessing run
//! on tokio's blocking threads before a frame is queued, so the async
//! runtime threads never touch pixels and workers only stack tensors.
//!
//! Ordering per session is the caller's: the service hands a session's
//! frames to the pool one at a time (`SessionManager` holds a per-session
//! gate across detect and track), while different sessions overlap here.
//!
//! A stateful model's frames carry their sequence and the state they
//! continue from ([`SequenceStep`]); the worker stacks the states along the
//! batch dimension as it stacks the images, and returns each frame's new
//! state with its detections. Like Triton's sequence batcher, a batch never
//! holds two frames of one sequence: a later frame of a sequence already in
//! the batch waits for the next one.

use super::engine::{Engine, EngineOptions};
use super::image_input::{ImageInput, decode_image};
use super::model::ModelSpec;
use super::preprocess::{InputGeometry, RgbFrame, preprocess_into};
use super::runtime::{Provider, Runtime};
use super::stream::{SequenceStep, StreamState};
use crate::{Error, Result};
use cylindtrack_core::tracker::Detection;
use prometheus::{Histogram, HistogramOpts, IntGauge};
use std::collections::VecDeque;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// The pool's knobs; configured as `[detector]` keys (`DetectorSettings`).
#[derive(Debug, Clone, PartialEq)]
pub struct PoolSettings {
    /// Worker threads, each with its own ONNX Runtime session.
    pub workers: usize,
    /// Frames per inference call at most (1 for a model with a fixed batch of
    /// 1; 0: the provider's default, [`Provider::default_max_batch`]).
    pub max_batch: usize,
    /// How long the oldest queued frame may wait for a fuller batch.
    pub max_queue_delay_us: u64,
    /// Frames admitted and not yet taken by a worker (being decoded or
    /// queued); beyond it frames are refused with RESOURCE_EXHAUSTED.
    pub queue_capacity: usize,
}

impl Default for PoolSettings {
    fn default() -> Self {
        Self { workers: 1, max_batch: 8, max_queue_delay_us: 2000, queue_capacity: 64 }
    }
}

impl PoolSettings {
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("detector.workers", self.workers),
            ("detector.max_batch", self.max_batch),
            ("detector.queue_capacity", self.queue_capacity),
        ] {
            if v == 0 {
                return Err(Error::Config(format!("{name} must be at least 1")));
            }
        }
        Ok(())
    }
}

/// Prometheus handles the pool reports into (unregistered by default).
#[derive(Clone)]
pub struct PoolMetrics {
    pub batch_size: Histogram,
    pub queue_seconds: Histogram,
    pub inference_seconds: Histogram,
    pub queue_depth: IntGauge,
}

impl Default for PoolMetrics {
    fn default() -> Self {
        let h = |name: &str| Histogram::with_opts(HistogramOpts::new(name, name)).expect("valid metric");
        Self {
            batch_size: h("batch_size"),
            queue_seconds: h("queue_seconds"),
            inference_seconds: h("inference_seconds"),
            queue_depth: IntGauge::new("queue_depth", "queue_depth").expect("valid metric"),
        }
    }
}

/// What one frame got from the pool.
#[derive(Debug, Clone, PartialEq)]
pub struct Detected {
    pub detections: Vec<Detection>,
    /// Decode and preprocess, on a blocking thread.
    pub preprocess_us: u64,
    /// Queued until its batch started.
    pub queue_us: u64,
    /// The whole batch's inference and decoding.
    pub inference_us: u64,
    pub batch_size: usize,
    /// A stateful model's state after this frame (`None` when stateless).
    pub state: Option<Arc<StreamState>>,
}

struct Job {
    input: Vec<f32>,
    geometry: InputGeometry,
    step: Option<SequenceStep>,
    enqueued: Instant,
    preprocess_us: u64,
    reply: oneshot::Sender<Result<Detected>>,
}

struct Queue {
    jobs: VecDeque<Job>,
    shutdown: bool,
}

struct Shared {
    queue: Mutex<Queue>,
    ready: Condvar,
    /// Admitted frames not yet taken by a worker.
    pending: AtomicUsize,
    capacity: usize,
    max_batch: usize,
    delay: Duration,
    metrics: PoolMetrics,
}

impl Shared {
    fn admit(&self) -> Result<Admission<'_>> {
        self.pending
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < self.capacity).then_some(n + 1))
            .map_err(|_| {
                Error::ResourceExhausted(format!(
                    "the detector queue is full (detector.queue_capacity = {} frames)",
                    self.capacity
                ))
            })?;
        self.metrics.queue_depth.inc();
        Ok(Admission { shared: self, armed: true })
    }

    fn release(&self, n: usize) {
        self.pending.fetch_sub(n, Ordering::AcqRel);
        self.metrics.queue_depth.sub(n as i64);
    }
}

/// A place in the queue, given back if the frame never reaches a worker.
struct Admission<'a> {
    shared: &'a Shared,
    armed: bool,
}

impl Drop for Admission<'_> {
    fn drop(&mut self) {
        if self.armed {
            self.shared.release(1);
        }
    }
}

pub struct DetectorPool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    spec: Arc<ModelSpec>,
    provider: Provider,
    settings: PoolSettings,
}

impl std::fmt::Debug for DetectorPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DetectorPool").field("provider", &self.provider).field("settings", &self.settings).finish()
    }
}

impl DetectorPool {
    /// Loads one engine per worker (all errors surface here, before the
    /// service says it is ready) and starts the workers.
    pub fn start(
        runtime: &Runtime,
        model: &Path,
        spec: Arc<ModelSpec>,
        engine: &EngineOptions,
        settings: &PoolSettings,
        metrics: impl FnOnce(Provider) -> PoolMetrics,
    ) -> Result<Self> {
        // max_batch 0 (the provider's default) is resolved below.
        PoolSettings { max_batch: settings.max_batch.max(1), ..settings.clone() }.validate()?;
        let engines: Vec<Engine> =
            (0..settings.workers).map(|_| Engine::load(runtime, model, spec.clone(), engine)).collect::<Result<_>>()?;
        let provider = engines[0].provider();
        let mut settings = settings.clone();
        if settings.max_batch == 0 {
            settings.max_batch = provider.default_max_batch();
        }
        if let Some(fixed) = engines[0].fixed_batch() {
            // A fixed batch of 1 is served one frame per call; Engine::run
            // refuses other fixed sizes, so say so now rather than per frame.
            if fixed != 1 {
                return Err(Error::Config(format!(
                    "{} has a fixed batch of {fixed}; export it with a dynamic batch or a batch of 1",
                    model.display()
                )));
            }
            settings.max_batch = 1;
        }
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue { jobs: VecDeque::new(), shutdown: false }),
            ready: Condvar::new(),
            pending: AtomicUsize::new(0),
            capacity: settings.queue_capacity,
            max_batch: settings.max_batch,
            delay: Duration::from_micros(settings.max_queue_delay_us),
            metrics: metrics(provider),
        });
        let workers = engines
            .into_iter()
            .enumerate()
            .map(|(k, engine)| {
                let shared = shared.clone();
                std::thread::Builder::new()
                    .name(format!("detector-{k}"))
                    .spawn(move || worker(&shared, engine))
                    .map_err(|e| Error::Internal(format!("cannot start a detector worker: {e}")))
            })
            .collect::<Result<_>>()?;
        Ok(Self { shared, workers, spec, provider, settings })
    }

    pub fn spec(&self) -> &Arc<ModelSpec> {
        &self.spec
    }

    pub fn provider(&self) -> Provider {
        self.provider
    }

    /// The settings in effect (`max_batch` is 1 for a fixed-batch model).
    pub fn settings(&self) -> &PoolSettings {
        &self.settings
    }

    /// Decodes, preprocesses (off the async threads) and detects one frame
    /// of `frame_size` pixels; `step` places it in its sequence for a
    /// stateful model (`None` there: a sequence of its own, from the start).
    pub async fn detect(
        &self,
        image: ImageInput,
        frame_size: (u32, u32),
        step: Option<SequenceStep>,
    ) -> Result<Detected> {
        let admission = self.shared.admit()?;
        let spec = self.spec.clone();
        let started = Instant::now();
        let (input, geometry) = tokio::task::spawn_blocking(move || -> Result<(Vec<f32>, InputGeometry)> {
            let frame = decode_image(&image, frame_size)?;
            Ok(preprocess(&spec, &frame))
        })
        .await
        .map_err(|e| Error::Internal(format!("image decoding task failed: {e}")))??;
        let preprocess_us = started.elapsed().as_micros() as u64;
        self.enqueue(admission, input, geometry, step, preprocess_us)?.await.map_err(|_| worker_gone())?
    }

    /// Queues an already preprocessed frame (benchmarks, and callers that
    /// preprocess themselves); the receiver yields its detections.
    pub fn submit(
        &self,
        input: Vec<f32>,
        geometry: InputGeometry,
        step: Option<SequenceStep>,
    ) -> Result<oneshot::Receiver<Result<Detected>>> {
        if input.len() != self.spec.input_len() {
            return Err(Error::invalid(
                "input",
                format!("the model takes {} values per frame, got {}", self.spec.input_len(), input.len()),
            ));
        }
        let admission = self.shared.admit()?;
        self.enqueue(admission, input, geometry, step, 0)
    }

    fn enqueue(
        &self,
        mut admission: Admission<'_>,
        input: Vec<f32>,
        geometry: InputGeometry,
        step: Option<SequenceStep>,
        preprocess_us: u64,
    ) -> Result<oneshot::Receiver<Result<Detected>>> {
        if let (Some(stream), Some(previous)) = (&self.spec.stream, step.as_ref().and_then(|s| s.previous.as_ref()))
            && !stream.fits(previous)
        {
            return Err(Error::Internal("a detector state of another model's shape was handed to the pool".into()));
        }
        let (reply, receiver) = oneshot::channel();
        let mut queue = self.shared.queue.lock().unwrap_or_else(|p| p.into_inner());
        if queue.shutdown {
            return Err(Error::Unavailable("the detector pool is shutting down".into()));
        }
        queue.jobs.push_back(Job { input, geometry, step, enqueued: Instant::now(), preprocess_us, reply });
        // the worker now owns this place in the queue
        admission.armed = false;
        drop(queue);
        self.shared.ready.notify_all();
        Ok(receiver)
    }
}

/// Stacks preprocessed frames: one frame's input tensor and its geometry.
pub fn preprocess(spec: &ModelSpec, frame: &RgbFrame) -> (Vec<f32>, InputGeometry) {
    let mut input = vec![0.0f32; spec.input_len()];
    let geometry = preprocess_into(spec, frame, &mut input);
    (input, geometry)
}

fn worker_gone() -> Error {
    Error::Internal("the detector worker stopped before answering".into())
}

/// Takes the next batch, waiting as Triton's dynamic batcher does; `None`
/// once shut down and drained.
fn next_batch(shared: &Shared) -> Option<Vec<Job>> {
    let mut queue = shared.queue.lock().unwrap_or_else(|p| p.into_inner());
    loop {
        let Some(oldest) = queue.jobs.front().map(|j| j.enqueued) else {
            if queue.shutdown {
                return None;
            }
            queue = shared.ready.wait(queue).unwrap_or_else(|p| p.into_inner());
            continue;
        };
        let now = Instant::now();
        let deadline = oldest + shared.delay;
        if queue.jobs.len() >= shared.max_batch || now >= deadline || queue.shutdown {
            let batch = take_batch(&mut queue.jobs, shared.max_batch);
            if !queue.jobs.is_empty() {
                // more than one batch is waiting: another worker can start now
                shared.ready.notify_one();
            }
            return Some(batch);
        }
        queue = shared.ready.wait_timeout(queue, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
    }
}

/// Up to `max` jobs in queue order, the oldest always among them, skipping
/// (and leaving queued) any job whose sequence already has a frame in the
/// batch: one batch never holds two frames of one sequence.
fn take_batch(jobs: &mut VecDeque<Job>, max: usize) -> Vec<Job> {
    let mut batch: Vec<Job> = Vec::with_capacity(max.min(jobs.len()));
    let mut i = 0;
    while i < jobs.len() && batch.len() < max {
        let sequence = jobs[i].step.as_ref().map(|s| s.sequence);
        if sequence.is_some() && batch.iter().any(|j| j.step.as_ref().map(|s| s.sequence) == sequence) {
            i += 1;
            continue;
        }
        batch.extend(jobs.remove(i));
    }
    batch
}

fn worker(shared: &Shared, mut engine: Engine) {
    let per_image = engine.spec().input_len();
    let mut input: Vec<f32> = Vec::new();
    while let Some(batch) = next_batch(shared) {
        shared.release(batch.len());
        let started = Instant::now();
        input.clear();
        input.reserve(per_image * batch.len());
        for job in &batch {
            input.extend_from_slice(&job.input);
        }
        let m = &shared.metrics;
        m.batch_size.observe(batch.len() as f64);
        for job in &batch {
            m.queue_seconds.observe(started.duration_since(job.enqueued).as_secs_f64());
        }
        let states = engine.stack_states(batch.iter().map(|j| j.step.as_ref().and_then(|s| s.previous.as_deref())));
        let outputs = engine.run(&input, &states, batch.len());
        let decoded: Vec<Result<(Vec<Detection>, Option<StreamState>)>> = match &outputs {
            Ok(outputs) => batch
                .iter()
                .enumerate()
                .map(|(b, job)| {
                    let detections = super::decode::decode(engine.spec(), outputs, b, &job.geometry)?;
                    let frame = job.step.as_ref().map_or(0, |s| s.frame);
                    Ok((detections, engine.state_of(outputs, b, frame)?))
                })
                .collect(),
            Err(e) => batch.iter().map(|_| Err(Error::Internal(e.to_string()))).collect(),
        };
        let inference = started.elapsed();
        m.inference_seconds.observe(inference.as_secs_f64());
        let size = batch.len();
        for (job, result) in batch.into_iter().zip(decoded) {
            let queue_us = started.duration_since(job.enqueued).as_micros() as u64;
            let answer = result.map(|(detections, state)| Detected {
                detections,
                preprocess_us: job.preprocess_us,
                queue_us,
                inference_us: inference.as_micros() as u64,
                batch_size: size,
                state: state.map(Arc::new),
            });
            // the caller may have gone (stream closed); nothing to do then
            let _ = job.reply.send(answer);
        }
    }
}

impl Drop for DetectorPool {
    /// Queued frames are still answered; then the workers stop.
    fn drop(&mut self) {
        self.shared.queue.lock().unwrap_or_else(|p| p.into_inner()).shutdown = true;
        self.shared.ready.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}
