//! MOTChallenge ground-truth and tracker files, read for evaluation.
//!
//! Ground truth: `frame,id,x,y,w,h,conf,class,visibility`, 7 to 10 columns
//! (MOT15-style files carry `-1` or world coordinates after `conf`; the
//! class column is only interpreted by `--preproc`). Tracker output:
//! `frame,id,x,y,w,h[,conf,...]`, 6 to 11 columns (MOTChallenge writes 10,
//! our own detection files add depth as an 11th); columns past the box are
//! kept only as far as preprocessing needs them.
//!
//! Decisions (TrackEval reads these files more loosely; every one of these
//! makes a file it would misread an error instead):
//! - frames count from 1 and must be integers: TrackEval truncates and then
//!   rejects frames outside `1..=seqLength`, we name the line;
//! - ids must be non-negative integers: TrackEval truncates and maps
//!   negative ids into its lookup table from the end;
//! - a `(frame, id)` pair may appear once per file, in GT as in tracker
//!   output: TrackEval refuses both, we name both lines;
//! - box values must be finite, width and height non-negative (a zero-area
//!   box is legal and simply never matches);
//! - one trailing comma is tolerated (TrackEval drops an empty last field).

use crate::io::{SeqInfo, read_seqinfo};
use crate::{Error, Result};
use cylindtrack_core::geometry::{BBox, ErpFrame};
use std::path::{Path, PathBuf};

/// One ground-truth row.
#[derive(Debug, Clone, PartialEq)]
pub struct GtRow {
    /// 1-based line number in its file, for messages.
    pub line: usize,
    pub frame: u64,
    pub id: u64,
    pub bbox: BBox,
    /// MOTChallenge's "consider" flag: a row whose value truncates to 0 is
    /// not evaluated (TrackEval's `zero_marked`).
    pub conf: f64,
    /// MOTChallenge class (1 pedestrian ... 13 crowd), as written.
    pub class: Option<f64>,
    pub visibility: Option<f64>,
}

/// One tracker-output row.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackRow {
    pub line: usize,
    pub frame: u64,
    pub id: u64,
    pub bbox: BBox,
    pub conf: Option<f64>,
    pub class: Option<f64>,
}

/// A sequence as read from disk: everything evaluation needs, nothing
/// interpreted yet.
#[derive(Debug, Clone)]
pub struct RawSequence {
    pub name: String,
    pub frame: ErpFrame,
    /// Final frame index `T_seq`.
    pub length: u64,
    pub gt_path: PathBuf,
    pub tracks_path: PathBuf,
    pub gt: Vec<GtRow>,
    pub tracks: Vec<TrackRow>,
}

use crate::io::records::{Fields, each_record, parse_error};

fn parse_rows<T>(
    text: &str,
    path: &Path,
    columns: std::ops::RangeInclusive<usize>,
    what: &str,
    mut row: impl FnMut(&Fields<'_>) -> Result<T>,
    key: impl Fn(&T) -> (u64, u64),
) -> Result<Vec<T>> {
    let mut rows = Vec::new();
    let mut keys: Vec<(u64, u64, usize)> = Vec::new();
    each_record(text, |line, cols| {
        if !columns.contains(&cols.len()) {
            return Err(parse_error(
                path,
                line,
                format!(
                    "{what} rows have {} to {} comma-separated columns, found {}",
                    columns.start(),
                    columns.end(),
                    cols.len()
                ),
            ));
        }
        let fields = Fields { path, line, cols };
        let r = row(&fields)?;
        let (frame, id) = key(&r);
        keys.push((frame, id, line));
        rows.push(r);
        Ok(())
    })?;
    // Sorting finds duplicates without hashing every row; the one reported
    // is the repeat that comes first in the file.
    keys.sort_unstable();
    let repeat = keys.windows(2).filter(|w| (w[0].0, w[0].1) == (w[1].0, w[1].1)).min_by_key(|w| w[1].2);
    if let Some(w) = repeat {
        let ((frame, id, first), line) = (w[0], w[1].2);
        return Err(parse_error(
            path,
            line,
            format!("frame {frame} has id {id} twice (first on line {first}); ids must be unique per frame"),
        ));
    }
    Ok(rows)
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Reads a ground-truth file (`gt.txt`).
pub fn read_gt(path: &Path) -> Result<Vec<GtRow>> {
    parse_gt(&read_text(path)?, path)
}

/// [`read_gt`] on text already read; `path` names it in errors.
pub fn parse_gt(text: &str, path: &Path) -> Result<Vec<GtRow>> {
    parse_rows(
        text,
        path,
        7..=10,
        "ground-truth",
        |f| {
            Ok(GtRow {
                line: f.line,
                frame: f.integer(0, "frame", 1.0)?,
                id: f.integer(1, "id", 0.0)?,
                bbox: f.bbox()?,
                conf: f.number(6, "conf")?,
                class: f.optional(7, "class")?,
                visibility: f.optional(8, "visibility")?,
            })
        },
        |r| (r.frame, r.id),
    )
}

/// Reads a tracker-output file (`<seq>.txt`).
pub fn read_tracks(path: &Path) -> Result<Vec<TrackRow>> {
    parse_tracks(&read_text(path)?, path)
}

/// [`read_tracks`] on text already read; `path` names it in errors.
pub fn parse_tracks(text: &str, path: &Path) -> Result<Vec<TrackRow>> {
    parse_rows(
        text,
        path,
        6..=11,
        "tracker",
        |f| {
            Ok(TrackRow {
                line: f.line,
                frame: f.integer(0, "frame", 1.0)?,
                id: f.integer(1, "id", 0.0)?,
                bbox: f.bbox()?,
                conf: f.optional(6, "conf")?,
                class: f.optional(7, "class")?,
            })
        },
        |r| (r.frame, r.id),
    )
}

impl RawSequence {
    /// Reads one GT file and one tracker file. `length` is `T_seq`; without
    /// it, the last frame either file mentions.
    pub fn from_files(
        name: impl Into<String>,
        gt_path: &Path,
        tracks_path: &Path,
        frame: ErpFrame,
        length: Option<u64>,
    ) -> Result<Self> {
        // The two files are read at once, each on its own core.
        let (gt, tracks) = crate::parallel::both(|| read_gt(gt_path), || read_tracks(tracks_path));
        Self::from_rows(name, (gt_path, gt?), (tracks_path, tracks?), frame, length)
    }

    /// A sequence from rows already read (`parse_gt`, `parse_tracks`), each
    /// with the path that names it in errors; `length` as in [`Self::from_files`].
    pub fn from_rows(
        name: impl Into<String>,
        (gt_path, gt): (&Path, Vec<GtRow>),
        (tracks_path, tracks): (&Path, Vec<TrackRow>),
        frame: ErpFrame,
        length: Option<u64>,
    ) -> Result<Self> {
        let last = gt.iter().map(|r| r.frame).chain(tracks.iter().map(|r| r.frame)).max().unwrap_or(0);
        let length = length.unwrap_or(last);
        let check = |path: &Path, line: usize, f: u64| {
            if f > length {
                Err(parse_error(path, line, format!("frame {f} is past the sequence length {length}")))
            } else {
                Ok(())
            }
        };
        for r in &gt {
            check(gt_path, r.line, r.frame)?;
        }
        for r in &tracks {
            check(tracks_path, r.line, r.frame)?;
        }
        Ok(Self {
            name: name.into(),
            frame,
            length,
            gt_path: gt_path.to_path_buf(),
            tracks_path: tracks_path.to_path_buf(),
            gt,
            tracks,
        })
    }
}

/// Reads every sequence of a MOTChallenge tree: `<gt_root>/<seq>/gt/gt.txt`
/// with `<gt_root>/<seq>/seqinfo.ini` (imWidth, imHeight, and seqLength
/// when present), tracker output `<tracks_dir>/<seq>.txt`. Sequences come
/// back sorted by name, the order TrackEval evaluates and combines them in.
/// A sequence without a tracker file is an error (TrackEval's rule: an
/// evaluation that silently skips a sequence reports numbers for a
/// different benchmark); tracker files without a GT sequence are ignored.
pub fn read_tree(gt_root: &Path, tracks_dir: &Path) -> Result<Vec<RawSequence>> {
    let mut names: Vec<String> = std::fs::read_dir(gt_root)
        .map_err(|e| Error::io(gt_root, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("gt").join("gt.txt").is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(Error::invalid("--gt", format!("{} holds no <seq>/gt/gt.txt", gt_root.display())));
    }
    if !tracks_dir.is_dir() {
        return Err(Error::invalid("--tracks", format!("{} is not a directory", tracks_dir.display())));
    }
    let missing: Vec<&str> =
        names.iter().filter(|n| !tracks_dir.join(format!("{n}.txt")).is_file()).map(String::as_str).collect();
    if !missing.is_empty() {
        return Err(Error::invalid(
            "--tracks",
            format!("{} has no tracker file for sequence(s) {}", tracks_dir.display(), missing.join(", ")),
        ));
    }
    names
        .into_iter()
        .map(|name| {
            let seq = gt_root.join(&name);
            let info: SeqInfo = read_seqinfo(&seq.join("seqinfo.ini"))?;
            let frame = ErpFrame::new(info.width, info.height)?;
            let tracks = tracks_dir.join(format!("{name}.txt"));
            RawSequence::from_files(name, &seq.join("gt").join("gt.txt"), &tracks, frame, info.length)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reads_gt_and_tracks() {
        let dir = tempfile::tempdir().unwrap();
        let gt =
            write(dir.path(), "gt.txt", "1,1,10,20,30,40,1,1,0.5\n\n2,1,11,20,30,40,0,7,1,\n3,2,1,2,3,4,1,-1,-1,-1\n");
        let rows = read_gt(&gt).unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[1].class, Some(7.0));
        assert_eq!(rows[1].conf, 0.0);
        assert_eq!(rows[1].line, 3);
        let tr = write(dir.path(), "t.txt", "1,5,1,2,3,4\n1,6,1,2,3,4,0.9,-1,-1,-1\n");
        let rows = read_tracks(&tr).unwrap();
        assert_eq!(rows[0].conf, None);
        assert_eq!(rows[1].conf, Some(0.9));
    }

    #[test]
    fn malformed_files_name_file_line_and_reason() {
        let dir = tempfile::tempdir().unwrap();
        for (text, needle) in [
            ("1,1,10,20,30,40\n", ":1: ground-truth rows have 7 to 10"),
            ("1,1,10,20,30,40,1\n0,2,1,1,1,1,1\n", ":2: frame \"0\" is not an integer >= 1"),
            ("1,1.5,10,20,30,40,1\n", ":1: id \"1.5\" is not a non-negative integer"),
            ("1,-1,10,20,30,40,1\n", ":1: id \"-1\""),
            ("1,1,10,x,30,40,1\n", ":1: y \"x\" is not a number"),
            ("1,1,10,20,inf,40,1\n", ":1: w \"inf\" is not finite"),
            ("1,1,10,20,-3,40,1\n", ":1: negative box size"),
            ("1,1,1,1,1,1,1\n2,1,1,1,1,1,1\n1,1,2,2,2,2,1\n", ":3: frame 1 has id 1 twice (first on line 1)"),
        ] {
            let p = write(dir.path(), "bad.txt", text);
            let err = read_gt(&p).unwrap_err().to_string();
            assert!(err.contains("bad.txt") && err.contains(needle), "{err} lacks {needle}");
        }
        let p = write(dir.path(), "bad.txt", "1,1,1,1,1\n");
        assert!(read_tracks(&p).unwrap_err().to_string().contains(":1: tracker rows have 6 to 11"));
        let err = read_gt(&dir.path().join("missing.txt")).unwrap_err().to_string();
        assert!(err.contains("missing.txt"), "{err}");
    }

    #[test]
    fn frames_past_the_sequence_length_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let gt = write(dir.path(), "gt.txt", "1,1,10,20,30,40,1\n");
        let tr = write(dir.path(), "t.txt", "1,1,10,20,30,40\n9,1,10,20,30,40\n");
        let f = ErpFrame::new(100.0, 100.0).unwrap();
        let err = RawSequence::from_files("s", &gt, &tr, f, Some(5)).unwrap_err().to_string();
        assert!(err.contains("t.txt:2: frame 9 is past the sequence length 5"), "{err}");
        assert_eq!(RawSequence::from_files("s", &gt, &tr, f, None).unwrap().length, 9);
    }
}
