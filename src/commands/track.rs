//! `cylindtrack track`: run the tracker offline over MOTChallenge detections.

use crate::geometry::ErpFrame;
use crate::io::{self, FrameDetections};
use crate::tracker::{Detection, Tracker, TrackerConfig};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::{Duration, Instant};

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
    /// Print where the run's time went on stderr ([`Timings`]).
    pub timings: bool,
}

/// Where a `track` run's time went, printed by `--timings` as JSON on
/// stderr. `tracking_seconds` is the time inside the tracker's steps (what
/// `bench speed` times, plus handing each output to the formatter); the
/// rest of `total_seconds` is reading, waiting for the first frames,
/// finishing the output and putting it in place.
#[derive(Debug, serde::Serialize)]
pub struct Timings {
    /// Single-file mode: from the command's start until the detections file
    /// is in memory (its rows are parsed while the tracker steps). Directory
    /// mode: reading and parsing, summed over the sequences.
    pub read_seconds: f64,
    /// Summed over the sequences in directory mode.
    pub tracking_seconds: f64,
    /// From the tracker's last step until the output is in place (directory
    /// mode: writing the outputs once every sequence is tracked).
    pub finishing_seconds: f64,
    /// From the command's start to the output in place.
    pub total_seconds: f64,
}

/// What a run of the steps wrote, the time spent in the steps, and when the
/// last step ended.
#[derive(Debug)]
pub struct Tracked<S> {
    pub sink: S,
    pub tracking: Duration,
    pub finished: Instant,
}

impl TrackOptions {
    pub fn config(&self) -> Result<TrackerConfig> {
        Ok(TrackerConfig::named(&self.preset)?.with_overrides(self.overrides.iter().map(String::as_str))?)
    }
}

/// Rows in one message between `track`'s threads (frames are sent in runs
/// of about this many detections or tracks): one message per frame woke a
/// sleeping thread per frame, and at 20 objects the wake-ups cost about a
/// tenth of the run (docs/benchmarks.md, offline tracking).
const ROWS_PER_MESSAGE: usize = 512;

/// Messages queued from one of `track`'s threads to the next. The parser
/// runs far ahead of the tracker, and a full queue lets the tracker ride
/// out the parser losing its core for a while (on two cores, three
/// threads): with 4 the tracker waited 2-3 ms longer for frames at 20
/// objects than with 16. The batches are reused, so the depth only bounds
/// how much memory the run touches.
const MESSAGES_IN_FLIGHT: usize = 16;

/// The rows of one message. A receiver sends each batch back once it has
/// used it, and the sender refills it: the rows are built in the same few
/// buffers all run long, as `bench speed`'s steps are, not in memory
/// allocated on one thread, freed on another and new to the cache each
/// time (docs/benchmarks.md, offline tracking, fifth pass).
trait Batch: Default + Send {
    fn rows(&self) -> usize;
    fn clear(&mut self);
}

impl Batch for Vec<io::TrackRow> {
    fn rows(&self) -> usize {
        self.len()
    }

    fn clear(&mut self) {
        Vec::clear(self)
    }
}

/// Consecutive frames' detections in one list: each frame with the end of
/// its rows.
#[derive(Default)]
struct FrameBatch {
    ends: Vec<(u64, usize)>,
    detections: Vec<Detection>,
}

impl FrameBatch {
    fn push(&mut self, frame: u64, rows: &mut Vec<Detection>) {
        self.detections.append(rows);
        self.ends.push((frame, self.detections.len()));
    }

    fn frames(&self) -> impl Iterator<Item = (u64, &[Detection])> {
        let mut start = 0;
        self.ends.iter().map(move |&(frame, end)| {
            let rows = &self.detections[start..end];
            start = end;
            (frame, rows)
        })
    }
}

impl Batch for FrameBatch {
    fn rows(&self) -> usize {
        self.detections.len()
    }

    fn clear(&mut self) {
        self.ends.clear();
        self.detections.clear();
    }
}

/// The sending end of a [`batch_channel`]: rows go into `pending`, which is
/// sent once it holds about [`ROWS_PER_MESSAGE`] rows. The first batches
/// are smaller, so that the receiver starts soon: the tracker waits for the
/// first frames, and the whole run waits for the formatter's last batch.
struct Outbox<B> {
    sender: SyncSender<B>,
    returned: Receiver<B>,
    pending: B,
    limit: usize,
}

/// The receiving end of a [`batch_channel`].
struct Inbox<B> {
    receiver: Receiver<B>,
    giveback: SyncSender<B>,
}

fn batch_channel<B: Batch>() -> (Outbox<B>, Inbox<B>) {
    let (sender, receiver) = sync_channel(MESSAGES_IN_FLIGHT);
    // Room for every buffer there is: those in flight, the one being
    // filled and the one being read.
    let (giveback, returned) = sync_channel(MESSAGES_IN_FLIGHT + 2);
    (Outbox { sender, returned, pending: B::default(), limit: 32 }, Inbox { receiver, giveback })
}

impl<B: Batch> Outbox<B> {
    /// Sends `pending` if it is full; false once the receiver has gone.
    fn send_if_full(&mut self) -> bool {
        self.pending.rows() < self.limit || self.flush()
    }

    fn flush(&mut self) -> bool {
        self.limit = (2 * self.limit).min(ROWS_PER_MESSAGE);
        if self.pending.rows() == 0 {
            return true;
        }
        let refill = self.returned.try_recv().unwrap_or_default();
        self.sender.send(std::mem::replace(&mut self.pending, refill)).is_ok()
    }
}

impl<B: Batch> Inbox<B> {
    /// The next batch, in the order sent; `None` once the sender is done.
    fn next(&self) -> Option<B> {
        self.receiver.recv().ok()
    }

    /// Sends a used batch back to be refilled (or drops it, if the sender
    /// is done or has enough).
    fn give_back(&self, mut batch: B) {
        batch.clear();
        let _ = self.giveback.try_send(batch);
    }
}

/// Where the formatter puts the rows: the output file as they come
/// (single-file mode), or memory (directory mode, where nothing is written
/// until every sequence has been tracked).
pub trait RowSink: Send {
    fn write_rows(&mut self, rows: &[u8]) -> Result<()>;
}

impl RowSink for Vec<u8> {
    fn write_rows(&mut self, rows: &[u8]) -> Result<()> {
        self.extend_from_slice(rows);
        Ok(())
    }
}

impl RowSink for io::AtomicFile {
    fn write_rows(&mut self, rows: &[u8]) -> Result<()> {
        Ok(self.write_all(rows)?)
    }
}

/// Runs every frame from 1 (or the first frame, if earlier) to the last
/// frame, empty frames included, as ByteTrack's evaluation does, and writes
/// the MOTChallenge rows to `sink`.
#[allow(clippy::too_many_arguments)]
pub fn track_sequence<S: RowSink>(
    config: TrackerConfig,
    frame: ErpFrame,
    fps: f64,
    detections: &FrameDetections,
    ego: &BTreeMap<u64, f64>,
    length: Option<u64>,
    progress: &ProgressBar,
    sink: S,
) -> Result<Tracked<S>> {
    let mut tracker = Tracker::new(config, frame, fps)?;
    let first = detections.keys().next().copied().unwrap_or(1).min(1);
    let last = detections.keys().next_back().copied().unwrap_or(0).max(length.unwrap_or(0));
    progress.set_length(last.saturating_sub(first) + 1);
    // The text is written on a thread of its own while the tracker steps:
    // formatting costs about half as much as the steps (docs/benchmarks.md,
    // offline tracking), and the frames' outputs are independent.
    std::thread::scope(|scope| {
        let (mut outputs, formatter) = spawn_formatter(scope, sink);
        let mut tracking = Duration::ZERO;
        let stepped = step_frames(
            &mut tracker,
            first..=last,
            |f| detections.get(&f).map_or(&[][..], Vec::as_slice),
            ego,
            progress,
            &mut outputs,
            &mut tracking,
        );
        let finished = Instant::now();
        outputs.flush();
        drop(outputs);
        let written = formatter.join().expect("formatting does not panic");
        stepped.and(written).map(|sink| Tracked { sink, tracking, finished })
    })
}

/// Steps `frames` in order and queues each output for the formatter, adding
/// the time it took to `tracking`; false when the formatter has stopped (its
/// sink failed, and its error is the one to report), which ends the steps.
fn step_frames<'d>(
    tracker: &mut Tracker,
    frames: std::ops::RangeInclusive<u64>,
    detections: impl Fn(u64) -> &'d [Detection],
    ego: &BTreeMap<u64, f64>,
    progress: &ProgressBar,
    outputs: &mut Outbox<Vec<io::TrackRow>>,
    tracking: &mut Duration,
) -> Result<bool> {
    let started = Instant::now();
    let stepped = (|| {
        for f in frames {
            let step = tracker.step(f, detections(f), ego.get(&f).copied())?;
            progress.inc(1);
            outputs.pending.extend(step.tracks.iter().map(|t| io::TrackRow::of(step.frame, t)));
            if !outputs.send_if_full() {
                return Ok(false);
            }
        }
        Ok(true)
    })();
    *tracking += started.elapsed();
    stepped
}

/// A thread that writes each step's rows to `sink` as they come; the sink
/// is the thread's result once the sender is dropped.
fn spawn_formatter<'scope, S: RowSink + 'scope>(
    scope: &'scope std::thread::Scope<'scope, '_>,
    mut sink: S,
) -> (Outbox<Vec<io::TrackRow>>, std::thread::ScopedJoinHandle<'scope, Result<S>>) {
    let (outputs, inbox) = batch_channel::<Vec<io::TrackRow>>();
    let formatter = scope.spawn(move || {
        let mut text = Vec::with_capacity(io::tracks_text_capacity(2 * ROWS_PER_MESSAGE));
        while let Some(rows) = inbox.next() {
            text.clear();
            io::write_track_rows(&mut text, &rows);
            inbox.give_back(rows);
            sink.write_rows(&text)?;
        }
        Ok(sink)
    });
    (outputs, formatter)
}

fn progress_bar(label: String) -> ProgressBar {
    crate::progress::bar(label, 0)
}

/// Single file: `detections` is a det.txt, `out` the tracks file.
/// Directory: `detections` is a MOTChallenge tree, `out` a directory.
pub fn run(detections: &Path, ego: Option<&Path>, out: &Path, options: &TrackOptions) -> Result<Vec<PathBuf>> {
    let started = Instant::now();
    let (written, mut timings) = if detections.is_dir() {
        run_tree(detections, out, &options.config()?, options.threads)?
    } else {
        let (path, timings) = run_file(detections, ego, out, options, started)?;
        (vec![path], timings)
    };
    timings.total_seconds = started.elapsed().as_secs_f64();
    if options.timings {
        eprintln!("{}", serde_json::to_string(&timings).expect("plain numbers serialise"));
    }
    Ok(written)
}

fn run_file(
    detections: &Path,
    ego: Option<&Path>,
    out: &Path,
    options: &TrackOptions,
    started: Instant,
) -> Result<(PathBuf, Timings)> {
    let config = options.config()?;
    let (Some(w), Some(h)) = (options.width, options.height) else {
        return Err(Error::invalid("--width/--height", "required when --detections is a file"));
    };
    let frame = ErpFrame::new(w, h)?;
    let input = io::read_text(detections)?;
    let read_seconds = started.elapsed().as_secs_f64();
    let ego = ego.map(io::read_ego).transpose()?.unwrap_or_default();
    let bar = progress_bar(detections.display().to_string());
    let tracked = match track_streamed(config.clone(), frame, options.fps, &input, detections, &ego, &bar, out)? {
        Some(tracked) => tracked,
        // Frames out of order: the whole file as a map, then the steps.
        None => {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let dets = io::parse_detections_parallel(&input, detections, &frame, cores)?;
            track_sequence(config, frame, options.fps, &dets, &ego, None, &bar, io::AtomicFile::create(out)?)?
        }
    };
    bar.finish_and_clear();
    tracked.sink.commit()?;
    let timings = Timings {
        read_seconds,
        tracking_seconds: tracked.tracking.as_secs_f64(),
        finishing_seconds: tracked.finished.elapsed().as_secs_f64(),
        total_seconds: 0.0,
    };
    Ok((out.to_path_buf(), timings))
}

/// [`track_sequence`] while the file is still being read: one thread parses
/// and hands the frames over in runs as it goes, the tracker steps, and a
/// third formats and writes to `out`'s temporary file (reading costs about
/// three quarters of the steps at 100 objects, docs/benchmarks.md, offline
/// tracking). `None` when the file's frames are not in increasing order,
/// which only a read of the whole file can group. A bad line is reported as
/// the sequential read reports it, ahead of any error the steps before it
/// met.
#[allow(clippy::too_many_arguments)]
fn track_streamed(
    config: TrackerConfig,
    frame: ErpFrame,
    fps: f64,
    text: &str,
    path: &Path,
    ego: &BTreeMap<u64, f64>,
    progress: &ProgressBar,
    out: &Path,
) -> Result<Option<Tracked<io::AtomicFile>>> {
    let mut tracker = Tracker::new(config, frame, fps)?;
    progress.set_length(io::last_frame_hint(text).unwrap_or(0));
    let file = io::AtomicFile::create(out)?;
    std::thread::scope(|scope| {
        let (mut runs, parsed) = batch_channel::<FrameBatch>();
        let parser = scope.spawn(move || {
            let read = io::stream_detections(text, path, &frame, |f, rows| {
                runs.pending.push(f, rows);
                runs.send_if_full()
            });
            if runs.flush() { read } else { Ok(io::Streamed::Unordered) }
        });
        let (mut outputs, formatter) = spawn_formatter(scope, file);
        let mut next: Option<u64> = None;
        let mut stepped: Result<bool> = Ok(true);
        let mut tracking = Duration::ZERO;
        while let Some(batch) = parsed.next() {
            for (f, dets) in batch.frames() {
                if !matches!(stepped, Ok(true)) {
                    // Keep reading: a bad line later in the file is the error.
                    continue;
                }
                let first = next.unwrap_or(f.min(1));
                stepped = step_frames(
                    &mut tracker,
                    first..=f,
                    |g| if g == f { dets } else { &[] },
                    ego,
                    progress,
                    &mut outputs,
                    &mut tracking,
                );
                next = Some(f + 1);
            }
            parsed.give_back(batch);
        }
        let finished = Instant::now();
        outputs.flush();
        drop(outputs);
        let written = formatter.join().expect("formatting does not panic");
        match parser.join().expect("the parser does not panic")? {
            io::Streamed::Unordered => Ok(None),
            io::Streamed::Whole => stepped.and(written).map(|sink| Some(Tracked { sink, tracking, finished })),
        }
    })
}

fn run_tree(
    root: &Path,
    out_dir: &Path,
    config: &TrackerConfig,
    threads: Option<usize>,
) -> Result<(Vec<PathBuf>, Timings)> {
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
    let track_one = |seq: &PathBuf| -> Result<(PathBuf, Tracked<Vec<u8>>, Duration)> {
        let reading = Instant::now();
        let info = io::read_seqinfo(&seq.join("seqinfo.ini"))?;
        let frame = ErpFrame::new(info.width, info.height)?;
        let dets = io::read_detections(&seq.join("det").join("det.txt"), &frame)?;
        let read = reading.elapsed();
        let ego_path = seq.join("ego.txt");
        let ego = if ego_path.is_file() { io::read_ego(&ego_path)? } else { BTreeMap::new() };
        let name = seq.file_name().expect("read_dir entries have names").to_string_lossy().into_owned();
        let bar = bars.add(progress_bar(name.clone()));
        let tracked = track_sequence(config.clone(), frame, info.fps, &dets, &ego, info.length, &bar, Vec::new())?;
        bar.finish_and_clear();
        Ok((out_dir.join(format!("{name}.txt")), tracked, read))
    };
    let workers = threads
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
        .min(sequences.len());
    let results = super::parallel(sequences, workers, track_one)?;
    let finishing = Instant::now();
    for (path, tracked, _) in &results {
        io::write_atomically(path, &tracked.sink)?;
    }
    let timings = Timings {
        read_seconds: results.iter().map(|(_, _, read)| read.as_secs_f64()).sum(),
        tracking_seconds: results.iter().map(|(_, tracked, _)| tracked.tracking.as_secs_f64()).sum(),
        finishing_seconds: finishing.elapsed().as_secs_f64(),
        total_seconds: 0.0,
    };
    Ok((results.into_iter().map(|(path, _, _)| path).collect(), timings))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows a plain loop over the frames writes: every frame from 1 to
    /// the last, stepped in order and formatted in order.
    fn plain_loop(config: TrackerConfig, frame: ErpFrame, detections: &FrameDetections, last: u64) -> Vec<u8> {
        let mut tracker = Tracker::new(config, frame, 30.0).unwrap();
        let empty = Vec::new();
        let mut rows = Vec::new();
        for f in 1..=last {
            io::write_tracks(&mut rows, &tracker.step(f, detections.get(&f).unwrap_or(&empty), None).unwrap());
        }
        rows
    }

    /// Several thousand rows, with empty frames and a long gap, so that the
    /// runs and outputs cross many growing batches: the threaded runs (the
    /// map, and the file read while it is tracked) write the plain loop's
    /// bytes, and a run that is refused leaves no file behind.
    #[test]
    fn the_threaded_runs_write_what_a_plain_loop_writes() {
        let scene = crate::sim::bench_scene(40, 400, 3);
        let mut text = String::new();
        for (k, line) in scene.to_mot().lines().enumerate() {
            let frame: u64 = line.split(',').next().unwrap().parse().unwrap();
            // Frames 100-179 are empty and every 7th frame keeps only a
            // row now and then.
            if !(100..180).contains(&frame) && (!frame.is_multiple_of(7) || k.is_multiple_of(97)) {
                text.push_str(line);
                text.push('\n');
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let det = dir.path().join("det.txt");
        std::fs::write(&det, &text).unwrap();
        let frame = scene.frame;
        let config = TrackerConfig::named("cylindtrack").unwrap();
        let detections = io::parse_detections(&text, &det, &frame).unwrap();
        let last = *detections.keys().next_back().unwrap();
        let want = plain_loop(config.clone(), frame, &detections, last);
        assert!(want.len() > 100_000);

        let bar = ProgressBar::hidden();
        let in_memory =
            track_sequence(config.clone(), frame, 30.0, &detections, &BTreeMap::new(), None, &bar, Vec::new());
        assert!(in_memory.unwrap().sink == want, "the map's run");

        let out = dir.path().join("tracks.txt");
        let file = track_streamed(config.clone(), frame, 30.0, &text, &det, &BTreeMap::new(), &bar, &out).unwrap();
        file.expect("frames in order").sink.commit().unwrap();
        assert!(std::fs::read(&out).unwrap() == want, "the streamed run");

        // A bad score on the last line: an error, and neither the file nor
        // its temporary is left.
        std::fs::remove_file(&out).unwrap();
        let bad = format!("{text}{last},-1,1,1,10,10,high\n");
        let refused = track_streamed(config, frame, 30.0, &bad, &det, &BTreeMap::new(), &bar, &out);
        assert!(refused.unwrap_err().to_string().contains("score"));
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, vec![std::ffi::OsString::from("det.txt")]);
    }
}
