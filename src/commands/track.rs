//! `cylindtrack track`: run the tracker offline over MOTChallenge detections.

use crate::geometry::ErpFrame;
use crate::io::{self, FrameDetections};
use crate::tracker::{StepOutput, Tracker, TrackerConfig};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What `track` needs beyond the file paths.
#[derive(Debug, Clone)]
pub struct TrackOptions {
    pub preset: String,
    pub overrides: Vec<String>,
    /// Single-file mode: frame size and rate. Directory mode reads seqinfo.ini.
    pub width: Option<f64>,
    pub height: Option<f64>,
    pub fps: f64,
    /// Directory mode: sequences tracked at once (default: the cores).
    pub threads: Option<usize>,
}

impl TrackOptions {
    pub fn config(&self) -> Result<TrackerConfig> {
        TrackerConfig::named(&self.preset)?.with_overrides(self.overrides.iter().map(String::as_str))
    }
}

/// Runs every frame from 1 (or the first frame, if earlier) to the last
/// frame, empty frames included, as ByteTrack's evaluation does, and returns
/// the MOTChallenge text.
pub fn track_sequence(
    config: TrackerConfig,
    frame: ErpFrame,
    fps: f64,
    detections: &FrameDetections,
    ego: &BTreeMap<u64, f64>,
    length: Option<u64>,
    progress: &ProgressBar,
) -> Result<String> {
    let mut tracker = Tracker::new(config, frame, fps)?;
    let first = detections.keys().next().copied().unwrap_or(1).min(1);
    let last = detections.keys().next_back().copied().unwrap_or(0).max(length.unwrap_or(0));
    progress.set_length(last.saturating_sub(first) + 1);
    let capacity = io::tracks_text_capacity(detections.values().map(Vec::len).sum());
    // The text is written on a thread of its own while the tracker steps:
    // formatting costs about half as much as the steps (docs/benchmarks.md,
    // offline tracking), and the frames' outputs are independent.
    std::thread::scope(|scope| {
        let (outputs, formatter) = spawn_formatter(scope, capacity);
        let empty = Vec::new();
        let stepped = (first..=last).try_for_each(|f| {
            let dets = detections.get(&f).unwrap_or(&empty);
            let step = tracker.step(f, dets, ego.get(&f).copied())?;
            progress.inc(1);
            outputs.send(step).expect("the formatter runs until the last output");
            Ok::<(), Error>(())
        });
        drop(outputs);
        let text = formatter.join().expect("formatting does not panic");
        stepped.map(|()| text)
    })
}

/// A thread that writes each step's rows as they come; the text is the
/// thread's result once the sender is dropped.
fn spawn_formatter<'scope>(
    scope: &'scope std::thread::Scope<'scope, '_>,
    capacity: usize,
) -> (std::sync::mpsc::SyncSender<StepOutput>, std::thread::ScopedJoinHandle<'scope, String>) {
    let (outputs, inbox) = std::sync::mpsc::sync_channel::<StepOutput>(256);
    let formatter = scope.spawn(move || {
        let mut out = String::with_capacity(capacity);
        for step in inbox {
            io::format_tracks(&mut out, &step);
        }
        out
    });
    (outputs, formatter)
}

fn progress_bar(label: String) -> ProgressBar {
    crate::progress::bar(label, 0)
}

/// Single file: `detections` is a det.txt, `out` the tracks file.
/// Directory: `detections` is a MOTChallenge tree, `out` a directory.
pub fn run(detections: &Path, ego: Option<&Path>, out: &Path, options: &TrackOptions) -> Result<Vec<PathBuf>> {
    let config = options.config()?;
    if detections.is_dir() {
        return run_tree(detections, out, &config, options.threads);
    }
    let (Some(w), Some(h)) = (options.width, options.height) else {
        return Err(Error::invalid("--width/--height", "required when --detections is a file"));
    };
    let frame = ErpFrame::new(w, h)?;
    let input = io::read_text(detections)?;
    let ego = ego.map(io::read_ego).transpose()?.unwrap_or_default();
    let bar = progress_bar(detections.display().to_string());
    let text = match track_streamed(config.clone(), frame, options.fps, &input, detections, &ego, &bar)? {
        Some(text) => text,
        // Frames out of order: the whole file as a map, then the steps.
        None => {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let dets = io::parse_detections_parallel(&input, detections, &frame, cores)?;
            track_sequence(config, frame, options.fps, &dets, &ego, None, &bar)?
        }
    };
    bar.finish_and_clear();
    io::write_atomically(out, &text)?;
    Ok(vec![out.to_path_buf()])
}

/// [`track_sequence`] while the file is still being read: one thread parses
/// and hands each frame over as soon as the next one starts, the tracker
/// steps, and a third formats (reading costs about three quarters of the
/// steps at 100 objects, docs/benchmarks.md, offline tracking). `None` when
/// the file's frames are not in increasing order, which only a read of the
/// whole file can group. A bad line is reported as the sequential read
/// reports it, ahead of any error the steps before it met.
fn track_streamed(
    config: TrackerConfig,
    frame: ErpFrame,
    fps: f64,
    text: &str,
    path: &Path,
    ego: &BTreeMap<u64, f64>,
    progress: &ProgressBar,
) -> Result<Option<String>> {
    let mut tracker = Tracker::new(config, frame, fps)?;
    progress.set_length(io::last_frame_hint(text).unwrap_or(0));
    let capacity = io::tracks_text_capacity(text.len() / io::DETECTION_ROW_BYTES_HINT);
    std::thread::scope(|scope| {
        let (runs, parsed) = std::sync::mpsc::sync_channel::<io::FrameRun>(64);
        let parser = scope.spawn(move || io::stream_detections(text, path, &frame, |run| runs.send(run).is_ok()));
        let (outputs, formatter) = spawn_formatter(scope, capacity);
        let mut next: Option<u64> = None;
        let mut stepped: Result<()> = Ok(());
        let empty = Vec::new();
        for (f, dets) in parsed {
            if stepped.is_err() {
                // Keep reading: a bad line later in the file is the error.
                continue;
            }
            let first = next.unwrap_or(f.min(1));
            stepped = (first..=f).try_for_each(|g| {
                let frame_dets = if g == f { &dets } else { &empty };
                let step = tracker.step(g, frame_dets, ego.get(&g).copied())?;
                progress.inc(1);
                outputs.send(step).expect("the formatter runs until the last output");
                Ok(())
            });
            next = Some(f + 1);
        }
        drop(outputs);
        let text = formatter.join().expect("formatting does not panic");
        match parser.join().expect("the parser does not panic")? {
            io::Streamed::Unordered => Ok(None),
            io::Streamed::Whole => stepped.map(|()| Some(text)),
        }
    })
}

fn run_tree(root: &Path, out_dir: &Path, config: &TrackerConfig, threads: Option<usize>) -> Result<Vec<PathBuf>> {
    let mut sequences: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| Error::io(root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("det").join("det.txt").is_file())
        .collect();
    sequences.sort();
    if sequences.is_empty() {
        return Err(Error::invalid("--detections", format!("{} holds no <seq>/det/det.txt", root.display())));
    }
    // Sequences are independent: one worker per core takes the next one.
    // Everything is tracked first so that a bad sequence leaves no output at
    // all, and the first error in sequence order is the one reported, as a
    // run on one core would.
    let bars = indicatif::MultiProgress::new();
    let track_one = |seq: &PathBuf| -> Result<(PathBuf, String)> {
        let info = io::read_seqinfo(&seq.join("seqinfo.ini"))?;
        let frame = ErpFrame::new(info.width, info.height)?;
        let dets = io::read_detections(&seq.join("det").join("det.txt"), &frame)?;
        let ego_path = seq.join("ego.txt");
        let ego = if ego_path.is_file() { io::read_ego(&ego_path)? } else { BTreeMap::new() };
        let name = seq.file_name().expect("read_dir entries have names").to_string_lossy().into_owned();
        let bar = bars.add(progress_bar(name.clone()));
        let text = track_sequence(config.clone(), frame, info.fps, &dets, &ego, info.length, &bar)?;
        bar.finish_and_clear();
        Ok((out_dir.join(format!("{name}.txt")), text))
    };
    let workers = threads
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
        .min(sequences.len());
    let results = super::parallel(sequences, workers, track_one)?;
    for (path, text) in &results {
        io::write_atomically(path, text)?;
    }
    Ok(results.into_iter().map(|(p, _)| p).collect())
}
