//! MOTChallenge files: detections in, tracker output out, sequence info and
//! ego-yaw files. Every malformed line is an error naming the file and line.

use crate::{Error, Result};
use cylindtrack_core::geometry::{BBox, ErpFrame};
use cylindtrack_core::tracker::{Detection, StepOutput, TrackOutput};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Detections grouped by frame index.
pub type FrameDetections = BTreeMap<u64, Vec<Detection>>;

/// A whole text file, its path in the error.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

pub mod fixed;
pub(crate) mod records;

use records::{Fields, each_record, parse_error};

/// Reads `frame,id,x,y,w,h,score` with 7, 10 or 11 columns (11: depth last).
pub fn read_detections(path: &Path, frame: &ErpFrame) -> Result<FrameDetections> {
    parse_detections(&read_text(path)?, path, frame)
}

/// [`read_detections`] on text already read; `path` names it in errors.
pub fn parse_detections(text: &str, path: &Path, frame: &ErpFrame) -> Result<FrameDetections> {
    let mut frames = FrameDetections::new();
    // The rows of one frame come together in a MOTChallenge file: they are
    // gathered here and go into the map when the frame changes, sized like
    // the frame before (a frame that comes back later is continued).
    let mut current: Option<(u64, Vec<Detection>)> = None;
    each_detection(text, path, |line, f, det| {
        if current.as_ref().is_none_or(|(cf, _)| *cf != f) {
            let capacity = current.as_ref().map_or(0, |(_, list)| list.len());
            if let Some((cf, list)) = current.take() {
                frames.insert(cf, list);
            }
            let list = frames.remove(&f).unwrap_or_else(|| Vec::with_capacity(capacity));
            current = Some((f, list));
        }
        let (_, list) = current.as_mut().expect("set above");
        det.validate(list.len(), frame).map_err(|e| parse_error(path, line, e.to_string()))?;
        list.push(det);
        Ok(())
    })?;
    if let Some((f, list)) = current {
        frames.insert(f, list);
    }
    Ok(frames)
}

/// Calls `f` with each detection row of `text`: its line, frame and
/// detection, not yet validated. A row of plain numbers is read in one
/// pass by [`plain_detection_row`]; anything else, errors included, as
/// [`detection_row`] reads its columns.
fn each_detection(text: &str, path: &Path, mut f: impl FnMut(usize, u64, Detection) -> Result<()>) -> Result<()> {
    let mut cols = Vec::with_capacity(16);
    records::each_line(text, |line, row| {
        let (frame, det) = match plain_detection_row(row.as_bytes()) {
            Some(read) => read,
            None => {
                records::split_columns(row, &mut cols);
                detection_row(path, line, &cols)?
            }
        };
        f(line, frame, det)
    })
}

/// One detection row: its frame and the detection, not yet validated.
fn detection_row(path: &Path, line: usize, cols: &[&str]) -> Result<(u64, Detection)> {
    if !matches!(cols.len(), 7 | 10 | 11) {
        return Err(parse_error(
            path,
            line,
            format!("expected 7, 10 or 11 comma-separated columns, found {}", cols.len()),
        ));
    }
    let fields = Fields { path, line, cols };
    let f = fields.integer(0, "frame", 0.0)?;
    let mut v = [0.0; 5];
    for (k, name) in ["x", "y", "w", "h", "score"].iter().enumerate() {
        v[k] = fields.parsed(2 + k, name)?;
    }
    let depth = if fields.cols.len() == 11 { Some(fields.parsed(10, "depth")?) } else { None };
    Ok((f, detection(v, depth)))
}

/// [`detection_row`] of a row whose frame is digits and whose numbers are
/// plain decimals ([`records::plain_decimal`]), with no white space around
/// them, read without splitting it first (the split and a general number
/// reader were most of `track`'s reading, docs/benchmarks.md, offline
/// tracking). `None` for any other row, which [`detection_row`] reads: the
/// same values either way, and its errors.
fn plain_detection_row(row: &[u8]) -> Option<(u64, Detection)> {
    let (frame, rest) = records::plain_integer_field(row)?;
    if frame > u64::from(u32::MAX) {
        return None;
    }
    // The id column is not read.
    let id_end = rest?.iter().position(|&b| b == b',')?;
    let mut rest = &rest?[id_end + 1..];
    let mut v = [0.0; 5];
    for slot in &mut v[..4] {
        let (value, next) = records::plain_decimal_field(rest)?;
        *slot = value;
        rest = next?;
    }
    let (score, after) = records::plain_decimal_field(rest)?;
    v[4] = score;
    let depth = match after {
        None => None,
        // Three unread columns, then the depth or nothing; a trailing comma
        // (which adds no column) is left to the general reader.
        Some(tail) => {
            if tail.last().is_none_or(|&b| b == b',') {
                return None;
            }
            let mut columns = tail.split(|&b| b == b',');
            let unread = columns.by_ref().take(3).count();
            match (unread, columns.next(), columns.next()) {
                (3, None, _) => None,
                (3, Some(depth), None) => Some(records::plain_decimal(depth)?),
                _ => return None,
            }
        }
    };
    Some((frame, detection(v, depth)))
}

/// The detection of a row's `x, y, w, h, score` and depth.
fn detection(v: [f64; 5], depth: Option<f64>) -> Detection {
    let mut det = Detection::new(BBox::new(v[0], v[1], v[2], v[3]), v[4]);
    det.depth = depth;
    det
}

/// Below this size a file is read on one thread: starting threads would cost
/// more than they save.
const PARALLEL_READ_BYTES: usize = 1 << 18;

/// [`parse_detections`] with the text split at line boundaries into up to
/// `parts` pieces read at once. The result is the same map: each piece's rows
/// are appended in file order. On any error the text is read again on one
/// thread, so that the error is the one a sequential read reports (the first
/// bad line, and a detection's index within its whole frame).
pub fn parse_detections_parallel(text: &str, path: &Path, frame: &ErpFrame, parts: usize) -> Result<FrameDetections> {
    let pieces = split_at_lines(text, if text.len() < PARALLEL_READ_BYTES { 1 } else { parts });
    if pieces.len() < 2 {
        return parse_detections(text, path, frame);
    }
    let runs: Vec<Option<Vec<FrameRun>>> = std::thread::scope(|scope| {
        let readers: Vec<_> =
            pieces.iter().map(|piece| scope.spawn(move || frame_runs(piece, path, frame).ok())).collect();
        readers.into_iter().map(|r| r.join().expect("a reader does not panic")).collect()
    });
    if runs.iter().any(Option::is_none) {
        return parse_detections(text, path, frame);
    }
    let mut frames = FrameDetections::new();
    for (f, list) in runs.into_iter().flatten().flatten() {
        match frames.entry(f) {
            std::collections::btree_map::Entry::Vacant(e) => {
                e.insert(list);
            }
            std::collections::btree_map::Entry::Occupied(mut e) => e.get_mut().extend(list),
        }
    }
    Ok(frames)
}

/// About the bytes of one detection row of a MOTChallenge file, to size
/// an output buffer before the rows are counted.
pub const DETECTION_ROW_BYTES_HINT: usize = 48;

/// The frame of the text's last row, when it reads as one (a progress bar's
/// length; nothing depends on it being right).
pub fn last_frame_hint(text: &str) -> Option<u64> {
    let last = text.lines().rev().map(str::trim).find(|l| !l.is_empty() && !l.starts_with('#'))?;
    last.split(',').next()?.trim().parse().ok()
}

/// Consecutive rows of one frame.
pub type FrameRun = (u64, Vec<Detection>);

/// How [`stream_detections`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Streamed {
    /// Every row was delivered, each frame's rows together, frames in
    /// increasing order: the runs are exactly [`parse_detections`]' map.
    Whole,
    /// A frame came back after a later one (or the receiver stopped): the
    /// runs delivered are not the file's frames; read it as a map instead.
    Unordered,
}

/// The rows of `text` handed to `deliver` a frame at a time while they are
/// read, for a consumer that works on frame `f` while `f + 1` is parsed.
/// `deliver` takes the frame's rows out of the list it is given (what it
/// leaves is dropped); the list's room is kept for the next frame, so that
/// reading allocates nothing per frame. Errors are those of
/// [`parse_detections`] (the first bad line) as long as the frames come in
/// order; once they do not, reading stops with [`Streamed::Unordered`] and
/// the caller reads the whole text again.
pub fn stream_detections(
    text: &str,
    path: &Path,
    frame: &ErpFrame,
    mut deliver: impl FnMut(u64, &mut Vec<Detection>) -> bool,
) -> Result<Streamed> {
    let mut current: Option<u64> = None;
    let mut rows: Vec<Detection> = Vec::new();
    let mut last_delivered: Option<u64> = None;
    let mut unordered = false;
    let read = each_detection(text, path, |line, f, det| {
        if current != Some(f) {
            if let Some(done) = current.take() {
                last_delivered = Some(done);
                if !deliver(done, &mut rows) {
                    unordered = true;
                }
                rows.clear();
            }
            if unordered || last_delivered.is_some_and(|l| f <= l) {
                unordered = true;
                return Err(Error::Internal("unordered".into()));
            }
            current = Some(f);
        }
        det.validate(rows.len(), frame).map_err(|e| parse_error(path, line, e.to_string()))?;
        rows.push(det);
        Ok(())
    });
    if unordered {
        return Ok(Streamed::Unordered);
    }
    read?;
    if let Some(done) = current
        && !deliver(done, &mut rows)
    {
        return Ok(Streamed::Unordered);
    }
    Ok(Streamed::Whole)
}

/// The rows of `text` as runs of one frame each, in file order.
fn frame_runs(text: &str, path: &Path, frame: &ErpFrame) -> Result<Vec<FrameRun>> {
    let mut runs: Vec<FrameRun> = Vec::new();
    each_detection(text, path, |line, f, det| {
        if runs.last().is_none_or(|(rf, _)| *rf != f) {
            let capacity = runs.last().map_or(0, |(_, list)| list.len());
            runs.push((f, Vec::with_capacity(capacity)));
        }
        let (_, list) = runs.last_mut().expect("pushed above");
        det.validate(list.len(), frame).map_err(|e| parse_error(path, line, e.to_string()))?;
        list.push(det);
        Ok(())
    })?;
    Ok(runs)
}

/// `text` in up to `parts` pieces of about equal size, each ending after a
/// newline (the last at the end of the text).
fn split_at_lines(text: &str, parts: usize) -> Vec<&str> {
    let mut pieces = Vec::with_capacity(parts.max(1));
    let mut start = 0;
    for k in 1..parts.max(1) {
        let target = (text.len() * k / parts).max(start);
        let Some(newline) = text.as_bytes()[target..].iter().position(|&b| b == b'\n') else { break };
        let end = target + newline + 1;
        pieces.push(&text[start..end]);
        start = end;
    }
    pieces.push(&text[start..]);
    pieces.retain(|p| !p.is_empty());
    pieces
}

/// Reads `frame,yaw_change_radians` lines.
pub fn read_ego(path: &Path) -> Result<BTreeMap<u64, f64>> {
    parse_ego(&read_text(path)?, path)
}

/// [`read_ego`] on text already read; `path` names it in errors.
pub fn parse_ego(text: &str, path: &Path) -> Result<BTreeMap<u64, f64>> {
    let mut yaw = BTreeMap::new();
    each_record(text, |line, cols| {
        if cols.len() != 2 {
            return Err(parse_error(
                path,
                line,
                format!("expected frame,yaw_change_radians, found {} columns", cols.len()),
            ));
        }
        let fields = Fields { path, line, cols };
        let f = fields.integer(0, "frame", 0.0)?;
        let v = fields.number(1, "yaw")?;
        if yaw.insert(f, v).is_some() {
            return Err(parse_error(path, line, format!("frame {f} appears twice")));
        }
        Ok(())
    })?;
    Ok(yaw)
}

/// `seqinfo.ini` of a MOTChallenge sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SeqInfo {
    pub name: String,
    pub width: f64,
    pub height: f64,
    pub fps: f64,
    pub length: Option<u64>,
}

pub fn read_seqinfo(path: &Path) -> Result<SeqInfo> {
    let text = read_text(path)?;
    let ini = ini::Ini::load_from_str(&text).map_err(|e| parse_error(path, e.line, e.msg.to_string()))?;
    let section = ini.section(Some("Sequence")).ok_or_else(|| parse_error(path, 1, "no [Sequence] section"))?;
    let get = |key: &str| {
        section
            .get(key)
            .ok_or_else(|| parse_error(path, 1, format!("[Sequence] has no {key}")))?
            .trim()
            .parse::<f64>()
            .map_err(|_| parse_error(path, 1, format!("[Sequence] {key} is not a number")))
    };
    let fallback_name =
        path.parent().and_then(Path::file_name).map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(SeqInfo {
        name: section.get("name").map(str::to_string).unwrap_or(fallback_name),
        width: get("imWidth")?,
        height: get("imHeight")?,
        fps: get("frameRate").unwrap_or(30.0),
        length: get("seqLength").ok().map(|v| v as u64),
    })
}

/// Appends one frame's tracks as MOTChallenge 10-column rows, the bytes of
/// `"{},{},{:.2},{:.2},{:.2},{:.2},{:.4},-1,-1,-1"` ([`fixed`] says why not
/// through `format!`).
pub fn format_tracks(out: &mut String, step: &StepOutput) {
    let mut rows = Vec::with_capacity(tracks_text_capacity(step.tracks.len()));
    write_tracks(&mut rows, step);
    out.push_str(std::str::from_utf8(&rows).expect("track rows are ASCII"));
}

/// [`format_tracks`] as bytes, for a caller that writes them to a file: a
/// row is known to be ASCII, and checking each one as UTF-8 on its way into
/// a `String` was a twentieth of the formatting.
pub fn write_tracks(out: &mut Vec<u8>, step: &StepOutput) {
    let mut row = fixed::Row::new();
    for t in &step.tracks {
        write_row(out, &mut row, &TrackRow::of(step.frame, t));
    }
}

/// What a track's MOTChallenge row prints of it: the part of a
/// [`StepOutput`] that `track` hands from the tracker to the thread that
/// writes the text (56 bytes of a [`TrackOutput`]'s 240).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackRow {
    pub frame: u64,
    pub id: u64,
    pub bbox: BBox,
    pub score: f64,
}

impl TrackRow {
    pub fn of(frame: u64, track: &TrackOutput) -> Self {
        Self { frame, id: track.id, bbox: track.bbox, score: track.score }
    }
}

/// [`write_tracks`] for rows already taken out of their steps.
pub fn write_track_rows(out: &mut Vec<u8>, rows: &[TrackRow]) {
    let mut row = fixed::Row::new();
    for r in rows {
        write_row(out, &mut row, r);
    }
}

fn write_row(out: &mut Vec<u8>, row: &mut fixed::Row, r: &TrackRow) {
    use std::io::Write as _;
    let b = &r.bbox;
    row.clear();
    let fast = row.integer(r.frame)
        && row.text(",")
        && row.integer(r.id)
        && [b.x, b.y, b.w, b.h].iter().all(|&v| row.text(",") && row.fixed::<2>(v))
        && row.text(",")
        && row.fixed::<4>(r.score)
        && row.text(",-1,-1,-1\n");
    if fast {
        out.extend_from_slice(row.as_bytes());
    } else {
        writeln!(out, "{},{},{:.2},{:.2},{:.2},{:.2},{:.4},-1,-1,-1", r.frame, r.id, b.x, b.y, b.w, b.h, r.score)
            .expect("writing to a Vec does not fail");
    }
}

/// Room for the rows of `tracks` output tracks, so that the text is not
/// copied as it grows.
pub fn tracks_text_capacity(tracks: usize) -> usize {
    tracks * 56
}

/// Writes a file whole or not at all: a reader never sees a partial file
/// under the final name.
pub fn write_atomically(path: &Path, contents: impl AsRef<[u8]>) -> Result<()> {
    let mut file = AtomicFile::create(path)?;
    file.write_all(contents.as_ref())?;
    file.commit()
}

/// A file written piece by piece under a temporary name beside `path`, and
/// renamed to `path` by [`AtomicFile::commit`]; dropped uncommitted, the
/// temporary file is removed. `track` writes its rows while it tracks, so
/// that the text is neither held whole in memory nor written after the
/// last step.
#[derive(Debug)]
pub struct AtomicFile {
    path: PathBuf,
    tmp: PathBuf,
    file: Option<std::fs::File>,
    written: u64,
    /// Where the bytes the kernel has not yet been asked to write back begin.
    writeback_from: u64,
}

/// Dirty bytes after which [`AtomicFile`] asks the kernel to start writing
/// them back. ext4 (with its default `auto_da_alloc`) flushes a file's
/// unallocated dirty pages inside the `rename` that replaces an existing
/// file: for `track`'s 0.9 MB output at 20 objects that took 0.2-2.6 ms of a
/// 13 ms run, and 26 ms of 376 ms at 500 objects (docs/benchmarks.md,
/// offline tracking). Started as the rows come, on the formatter's thread,
/// the writeback overlaps the steps and the rename finds little to do.
const WRITEBACK_CHUNK: u64 = 256 << 10;

impl AtomicFile {
    pub fn create(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let mut tmp = PathBuf::from(path);
        tmp.set_extension(format!("tmp{}", std::process::id()));
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        Ok(Self { path: path.to_path_buf(), tmp, file: Some(file), written: 0, writeback_from: 0 })
    }

    pub fn write_all(&mut self, bytes: &[u8]) -> Result<()> {
        use std::io::Write as _;
        let file = self.file.as_mut().expect("open until committed");
        file.write_all(bytes).map_err(|e| Error::io(&self.tmp, e))?;
        self.written += bytes.len() as u64;
        if self.written - self.writeback_from >= WRITEBACK_CHUNK {
            start_writeback(file, self.writeback_from, self.written - self.writeback_from);
            self.writeback_from = self.written;
        }
        Ok(())
    }

    pub fn commit(mut self) -> Result<()> {
        drop(self.file.take());
        std::fs::rename(&self.tmp, &self.path).map_err(|e| {
            let _ = std::fs::remove_file(&self.tmp);
            Error::io(&self.path, e)
        })
    }
}

/// Asks the kernel to start writing `len` bytes at `offset` back, without
/// waiting for them: advice only, so a file system that cannot (or a
/// platform without the call) just writes them back later.
#[cfg(target_os = "linux")]
fn start_writeback(file: &std::fs::File, offset: u64, len: u64) {
    use std::os::fd::AsRawFd as _;
    // SAFETY: the descriptor is open for the call's duration (borrowed from
    // `file`), and sync_file_range reads no memory of ours.
    unsafe {
        libc::sync_file_range(file.as_raw_fd(), offset as i64, len as i64, libc::SYNC_FILE_RANGE_WRITE);
    }
}

#[cfg(not(target_os = "linux"))]
fn start_writeback(_: &std::fs::File, _: u64, _: u64) {}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// Split at every line boundary the pieces can take, the parallel read
    /// gives the sequential read's map (frames that straddle a piece, frames
    /// that come back later, comments and blank lines), and on a bad line
    /// the sequential read's error, word for word.
    #[test]
    fn a_parallel_read_is_the_sequential_read() {
        let dir = tempfile::tempdir().unwrap();
        let frame = ErpFrame::new(3840.0, 1920.0).unwrap();
        let mut text = String::from("# a comment\n\n");
        for f in 1..=4000u64 {
            // Frame 7 comes back at the end; some rows carry depth.
            let frame_index = if f == 4000 { 7 } else { f };
            for k in 0..(f % 5 + 1) {
                let x = (f * 37 + k * 101) % 3800;
                if k % 2 == 0 {
                    text.push_str(&format!("{frame_index},-1,{x}.25,{}.5,40.125,90,0.{k}9\n", 100 + k));
                } else {
                    text.push_str(&format!("{frame_index},-1,{x},{},40,90,0.8,-1,-1,-1,{}.5\r\n", 200 + k, k));
                }
            }
        }
        assert!(text.len() > PARALLEL_READ_BYTES, "the file must be large enough to be split");
        let good = write(dir.path(), "det.txt", &text);
        let parallel = |path: &Path, parts| parse_detections_parallel(&read_text(path).unwrap(), path, &frame, parts);
        let sequential = read_detections(&good, &frame).unwrap();
        for parts in [2, 3, 7, 64] {
            assert_eq!(parallel(&good, parts).unwrap(), sequential, "{parts} parts");
        }
        // A detection out of bounds in frame 7's second run, and a bad line
        // before it: the first in file order is reported.
        let bad_text = text.replacen("\n3000,-1,", "\n3000,-1,x", 1) + "7,-1,10,10,40,90,1.5\n";
        let bad_line = bad_text.lines().position(|l| l.starts_with("3000,-1,x")).unwrap() + 1;
        let bad = write(dir.path(), "bad.txt", &bad_text);
        let want = read_detections(&bad, &frame).unwrap_err().to_string();
        assert!(want.contains(&format!(":{bad_line}:")), "the first bad line ({bad_line}) is reported: {want}");
        for parts in [2, 5] {
            assert_eq!(parallel(&bad, parts).unwrap_err().to_string(), want);
        }
        let only_late = write(dir.path(), "late.txt", &(text + "7,-1,10,10,40,90,1.5\n"));
        let want = read_detections(&only_late, &frame).unwrap_err().to_string();
        assert!(want.contains("score"), "{want}");
        assert_eq!(parallel(&only_late, 4).unwrap_err().to_string(), want);
    }

    #[test]
    fn a_streamed_read_delivers_the_map_in_order_or_says_it_cannot() {
        let frame = ErpFrame::new(2048.0, 480.0).unwrap();
        let path = Path::new("det.txt");
        let mut text = String::from("# header\n");
        for f in [0u64, 1, 2, 5, 9] {
            for k in 0..(f % 3 + 1) {
                text.push_str(&format!("{f},-1,{}.5,100,40,90,0.9\n", 10 * k));
            }
        }
        let mut runs = Vec::new();
        let streamed = stream_detections(&text, path, &frame, |f, rows| {
            runs.push((f, std::mem::take(rows)));
            true
        })
        .unwrap();
        assert_eq!(streamed, Streamed::Whole);
        let map: FrameDetections = runs.into_iter().collect();
        assert_eq!(map, parse_detections(&text, path, &frame).unwrap());
        // Rows a receiver leaves in the list are dropped, not carried into
        // the next frame's.
        let mut counts = Vec::new();
        stream_detections(&text, path, &frame, |f, rows| {
            counts.push((f, rows.len()));
            true
        })
        .unwrap();
        assert_eq!(counts, map.iter().map(|(f, rows)| (*f, rows.len())).collect::<Vec<_>>());
        // Frame 2 again after 9: the stream stops and says so.
        let unordered = text.clone() + "2,-1,500,100,40,90,0.9\n";
        let streamed = stream_detections(&unordered, path, &frame, |_, _| true).unwrap();
        assert_eq!(streamed, Streamed::Unordered);
        // A bad line is the sequential read's error, word for word.
        let bad = text.replacen("5,-1,", "5,-1,x", 1);
        assert_eq!(
            stream_detections(&bad, path, &frame, |_, _| true).unwrap_err().to_string(),
            parse_detections(&bad, path, &frame).unwrap_err().to_string()
        );
        // A receiver that stops early leaves the read unordered, not whole.
        assert_eq!(stream_detections(&text, path, &frame, |_, _| false).unwrap(), Streamed::Unordered);
        assert_eq!(last_frame_hint(&text), Some(9));
    }

    #[test]
    fn track_rows_are_the_bytes_format_wrote() {
        use cylindtrack_core::tracker::{TrackOutput, TrackState};
        use rand::{RngExt, SeedableRng};
        use std::fmt::Write as _;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let track = |rng: &mut rand_chacha::ChaCha8Rng, id: u64| {
            // Coarse values hit the second decimal's halfway points often.
            let mut v = || {
                if rng.random_bool(0.5) {
                    rng.random_range(-8000..8000) as f64 / 8.0
                } else {
                    rng.random_range(-100.0..4000.0)
                }
            };
            TrackOutput {
                id,
                bbox: BBox::new(v(), v(), v().abs(), v().abs()),
                theta: 0.0,
                theta_velocity: 0.0,
                y_center: 0.0,
                aspect: 0.0,
                height: 0.0,
                y_center_velocity: 0.0,
                aspect_velocity: 0.0,
                height_velocity: 0.0,
                depth: None,
                depth_velocity: None,
                observed_depth: None,
                score: rng.random_range(0..=16) as f64 / 16.0,
                class: None,
                state: TrackState::Tracked,
                age: 1,
                hits: 1,
                detection: None,
                map: None,
                fleet_id: 0,
            }
        };
        for frame in 1..2000u64 {
            let step = StepOutput {
                frame,
                tracks: (0..5).map(|i| track(&mut rng, frame * 10 + i)).collect(),
                removed: vec![],
            };
            let mut fast = String::new();
            format_tracks(&mut fast, &step);
            let mut reference = String::new();
            for t in &step.tracks {
                let b = &t.bbox;
                let _ = writeln!(
                    reference,
                    "{},{},{:.2},{:.2},{:.2},{:.2},{:.4},-1,-1,-1",
                    step.frame, t.id, b.x, b.y, b.w, b.h, t.score
                );
            }
            assert_eq!(fast, reference);
        }
    }

    /// The one-pass reader gives the column reader's detection, bit for
    /// bit, on every row it takes, and leaves every other row to it: rows of
    /// 7, 10 and 11 columns with plain, signed, exponent, padded, empty and
    /// malformed fields and trailing commas.
    #[test]
    fn the_one_pass_row_reader_is_the_column_reader() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let fields = [
            "0",
            "7",
            "-3",
            "12.5",
            "-0.25",
            "1e3",
            "+4",
            " 8",
            "9 ",
            "",
            ".5",
            "5.",
            "-",
            ".",
            "1.2.3",
            "x",
            "nan",
            "inf",
            "00012",
            "4294967295",
            "4294967296",
            "123456789012345678901",
            "9007199254740993",
            "0.000001",
        ];
        let pick = |rng: &mut rand_chacha::ChaCha8Rng| -> String {
            if rng.random_bool(0.5) {
                format!("{:.3}", rng.random_range(-100.0..4000.0))
            } else {
                fields[rng.random_range(0..fields.len())].to_string()
            }
        };
        let (mut taken, mut left) = (0, 0);
        for _ in 0..50_000 {
            let columns = [7, 10, 11, 6, 12][rng.random_range(0..5)];
            let mut row: Vec<String> = (0..columns).map(|_| pick(&mut rng)).collect();
            if rng.random_bool(0.7) {
                row[0] = rng.random_range(0..2000u32).to_string();
            }
            let mut text = row.join(",");
            if rng.random_bool(0.05) {
                text.push(',');
            }
            let mut cols = Vec::new();
            records::split_columns(&text, &mut cols);
            let by_columns = detection_row(Path::new("d.txt"), 1, &cols);
            match plain_detection_row(text.as_bytes()) {
                Some((frame, det)) => {
                    taken += 1;
                    let (want_frame, want) = by_columns.unwrap_or_else(|e| panic!("{text:?}: {e}"));
                    assert_eq!(frame, want_frame, "{text:?}");
                    let bits = |d: &Detection| {
                        [d.bbox.x, d.bbox.y, d.bbox.w, d.bbox.h, d.score, d.depth.unwrap_or(f64::NAN)].map(f64::to_bits)
                    };
                    assert_eq!(bits(&det), bits(&want), "{text:?}");
                    assert_eq!(det.depth.is_some(), want.depth.is_some(), "{text:?}");
                }
                None => left += 1,
            }
        }
        assert!(taken > 1_000 && left > 1_000, "both readers are exercised: {taken} taken, {left} left");
    }

    #[test]
    fn reads_all_three_layouts() {
        let dir = tempfile::tempdir().unwrap();
        let f = ErpFrame::new(100.0, 50.0).unwrap();
        let p = write(
            dir.path(),
            "d.txt",
            "1,-1,10,5,20,30,0.9\n\n1,-1,-5,5,20,30,0.4,-1,-1,-1\n3,-1,1,2,3,4,0.5,-1,-1,-1,7.5\n",
        );
        let frames = read_detections(&p, &f).unwrap();
        assert_eq!(frames[&1].len(), 2);
        assert_eq!(frames[&1][1].bbox.x, -5.0);
        assert_eq!(frames[&3][0].depth, Some(7.5));
        assert!(!frames.contains_key(&2));
    }

    #[test]
    fn malformed_lines_name_file_line_and_reason() {
        let dir = tempfile::tempdir().unwrap();
        let f = ErpFrame::new(100.0, 50.0).unwrap();
        for (text, needle) in [
            ("1,-1,10,5,20,30,0.9\n1,-1,10,5,20\n", ":2: expected 7, 10 or 11"),
            ("1,-1,10,five,20,30,0.9\n", ":1: y \"five\" is not a number"),
            ("1,-1,10,5,20,30,1.5\n", ":1: invalid detections[0].score"),
            ("1,-1,10,5,200,30,0.5\n", ":1: invalid detections[0].w"),
            ("1.5,-1,10,5,20,30,0.5\n", ":1: frame \"1.5\""),
            ("1,-1,10,5,20,30,0.5,-1,-1,-1,nan\n", ":1: invalid detections[0].depth"),
        ] {
            let p = write(dir.path(), "bad.txt", text);
            let err = read_detections(&p, &f).unwrap_err().to_string();
            assert!(err.contains("bad.txt") && err.contains(needle), "{err} lacks {needle}");
        }
        let err = read_detections(&dir.path().join("missing.txt"), &f).unwrap_err().to_string();
        assert!(err.contains("missing.txt"), "{err}");
    }

    #[test]
    fn seqinfo_and_ego() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "seqinfo.ini",
            "[Sequence]\nname=seam-1\nimDir=img1\nframeRate=15\nseqLength=40\nimWidth=2048\nimHeight=480\nimExt=.jpg\n",
        );
        let info = read_seqinfo(&p).unwrap();
        assert_eq!(info, SeqInfo { name: "seam-1".into(), width: 2048.0, height: 480.0, fps: 15.0, length: Some(40) });
        let e = write(dir.path(), "ego.txt", "1,0.0\n2,-0.01\n");
        assert_eq!(read_ego(&e).unwrap()[&2], -0.01);
        let e = write(dir.path(), "ego.txt", "1,0.0\n1,0.1\n");
        assert!(read_ego(&e).unwrap_err().to_string().contains(":2: frame 1 appears twice"));
    }
}
