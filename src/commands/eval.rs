//! `cylindtrack eval`: score tracker output against MOTChallenge ground
//! truth with HOTA, CLEAR, Identity and BCIC.
//!
//! File mode: `--gt gt.txt --tracks tracks.txt --width W --height H`.
//! Directory mode: `--gt` is a MOTChallenge tree (`<seq>/gt/gt.txt`,
//! `<seq>/seqinfo.ini`) and `--tracks` a directory of `<seq>.txt`.
//!
//! Output: a table (one row per sequence and a `COMBINED` row), or with
//! `--json` one JSON object whose members are the sequences, then
//! `COMBINED`, each an object with the keys `HOTA DetA AssA LocA DetRe
//! DetPr AssRe AssPr MOTA MOTP IDF1 IDP IDR IDSW MT ML Frag BCIC`, followed
//! by the counts behind them (`PT CLR_TP CLR_FN CLR_FP IDTP IDFN IDFP
//! BCIC_events`) and, with `--bcic-sweep`, `BCIC_sweep` (`{"5": .., "10":
//! ..}`). Ratios are percentages (0-100, as TrackEval prints them; HOTA-family
//! values are means over alpha), counts are integers, and BCIC is `null`
//! where there is no crossing event.
//!
//! Fleet mode (`--fleet`): `--gt` is a multi-robot scene's `fleet_gt.txt`
//! (`time,id,x,y,robots`, as `simulate --scenario warehouse` writes it) and
//! `--tracks` the fleet tracks at the same times (`time,id,x,y`), both in
//! map metres; scored on the ground plane at each of `--distances`
//! (docs/method.md §13): CLEAR, Identity and HOTA with the similarity
//! max(0, 1 - d/2t), hand-offs kept and duplicates. A fleet track at a time
//! the ground truth does not hold is a false positive.
//!
//! Decisions: in file mode the sequence is named after the tracker file
//! (`<seq>.txt` in MOTChallenge layout) and `T_seq` is `--length` or the
//! last frame in either file; in directory mode size and length come from
//! each `seqinfo.ini`, and `--width/--height/--length` are refused rather
//! than silently ignored. A sequence literally named `COMBINED` is refused
//! in JSON output, where it would collide with the combined row.

use crate::eval::{self, EvalOptions, Metrics, Preproc, RawSequence, Similarity, bcic};
use crate::geometry::ErpFrame;
use crate::{Error, Result};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The combined row's name.
pub const COMBINED: &str = "COMBINED";

/// What `eval` was asked.
#[derive(clap::Args, Debug, Clone)]
#[command(after_help = "The table's columns: HOTA, DetA, AssA, MOTA, IDF1 and the counts as TrackEval \
    computes them; BCIC, the boundary-crossing identity consistency (docs/method.md §9), and M, the number of \
    boundary-crossing events it scores (0: BCIC is undefined, shown as -).")]
pub struct EvalArgs {
    /// A gt.txt, or a MOTChallenge tree of <seq>/gt/gt.txt with <seq>/seqinfo.ini.
    #[arg(long)]
    pub gt: PathBuf,
    /// A tracker file, or (directory mode) a directory of <seq>.txt.
    #[arg(long)]
    pub tracks: PathBuf,
    /// Frame width in pixels (file mode).
    #[arg(long)]
    pub width: Option<f64>,
    /// Frame height in pixels (file mode).
    #[arg(long)]
    pub height: Option<f64>,
    /// Last frame of the sequence (file mode; default: the last frame in either file).
    #[arg(long)]
    pub length: Option<u64>,
    /// BCIC window radius Delta in frames (15 QuadTrack-like, 45 JRDB-like).
    #[arg(long, default_value_t = 15)]
    pub bcic_delta: u64,
    /// Also report BCIC for Delta in 5, 10, 15, 30, 45, 60, 90.
    #[arg(long)]
    pub bcic_sweep: bool,
    /// Use the seam-aware HPV-IoU instead of planar IoU in every metric.
    #[arg(long)]
    pub wrap_aware: bool,
    /// TrackEval's MOTChallenge preprocessing (distractor classes): mot17 (default) or mot20.
    #[arg(long, value_name = "BENCHMARK", num_args = 0..=1, default_missing_value = "mot17")]
    pub preproc: Option<Preproc>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also print, on stderr, how long reading the files and computing the
    /// metrics took (JSON: read_seconds, metrics_seconds).
    #[arg(long)]
    pub timings: bool,
    /// Sequences scored at once in directory mode (default: the cores); the
    /// report is the same for any number.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Score fleet tracks in the map frame: --gt is a fleet_gt.txt, --tracks
    /// rows of time,id,x,y (metres).
    #[arg(long)]
    pub fleet: bool,
    /// Fleet mode: the match distances, metres.
    #[arg(long, value_delimiter = ',', default_value = "1.0,0.5")]
    pub distances: Vec<f64>,
}

impl EvalArgs {
    pub fn new(gt: impl Into<PathBuf>, tracks: impl Into<PathBuf>) -> Self {
        Self {
            gt: gt.into(),
            tracks: tracks.into(),
            width: None,
            height: None,
            length: None,
            bcic_delta: eval::BcicParams::default().delta,
            bcic_sweep: false,
            wrap_aware: false,
            preproc: None,
            json: false,
            timings: false,
            threads: None,
            fleet: false,
            distances: vec![1.0, 0.5],
        }
    }

    pub fn options(&self) -> EvalOptions {
        EvalOptions {
            similarity: if self.wrap_aware { Similarity::WrapAware } else { Similarity::Planar },
            preproc: self.preproc,
            bcic: eval::BcicParams::default().with_delta(self.bcic_delta),
            bcic_sweep: if self.bcic_sweep { bcic::SWEEP_DELTAS.to_vec() } else { Vec::new() },
        }
    }
}

/// Per-sequence metrics (sorted by name) and the combined row.
#[derive(Debug, Clone)]
pub struct Report {
    pub sequences: Vec<Metrics>,
    pub combined: Metrics,
}

/// Reads the inputs `args` name.
pub fn read_inputs(args: &EvalArgs) -> Result<Vec<RawSequence>> {
    if args.gt.is_dir() {
        for (flag, given) in [
            ("--width", args.width.is_some()),
            ("--height", args.height.is_some()),
            ("--length", args.length.is_some()),
        ] {
            if given {
                return Err(Error::invalid(flag, "directory mode reads it from each <seq>/seqinfo.ini"));
            }
        }
        return Ok(eval::mot::read_tree(&args.gt, &args.tracks)?);
    }
    let (Some(w), Some(h)) = (args.width, args.height) else {
        return Err(Error::invalid("--width/--height", "required when --gt is a file"));
    };
    let frame = ErpFrame::new(w, h)?;
    if args.tracks.is_dir() {
        return Err(Error::invalid("--tracks", "must be a file when --gt is a file"));
    }
    Ok(vec![RawSequence::from_files(sequence_name(&args.tracks), &args.gt, &args.tracks, frame, args.length)?])
}

fn sequence_name(tracks: &Path) -> String {
    tracks.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "sequence".into())
}

/// Evaluates everything `args` names.
pub fn evaluate(args: &EvalArgs) -> Result<Report> {
    let options = args.options();
    let started = std::time::Instant::now();
    let inputs = read_inputs(args)?;
    let read = started.elapsed();
    // Sequences are scored independently, one worker per core; the results
    // come back in sequence order, so the report never depends on the cores.
    let workers = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let sequences = super::parallel(inputs, workers, |raw| Ok(eval::evaluate_raw(raw, &options)?))?;
    if args.timings {
        let metrics = started.elapsed() - read;
        eprintln!(
            "{}",
            serde_json::json!({"read_seconds": read.as_secs_f64(), "metrics_seconds": metrics.as_secs_f64()})
        );
    }
    let combined = eval::combine(COMBINED, &sequences);
    Ok(Report { sequences, combined })
}

/// Runs `eval` and returns what it prints.
pub fn run(args: &EvalArgs) -> Result<String> {
    if args.fleet {
        return fleet(args);
    }
    if args.distances != [1.0, 0.5] {
        return Err(Error::invalid("--distances", "is for --fleet; image tracks match by overlap"));
    }
    let report = evaluate(args)?;
    if args.json {
        if report.sequences.iter().any(|m| m.name == COMBINED) {
            return Err(Error::invalid("--gt", format!("a sequence named {COMBINED} collides with the combined row")));
        }
        Ok(json(&report))
    } else {
        Ok(table(&report))
    }
}

/// One object per sequence, then `COMBINED`, one member per line
/// ([`eval::report_json`], which the Python bindings print too).
pub fn json(report: &Report) -> String {
    eval::report_json(&report.sequences, &report.combined)
}

fn cell(v: Option<f64>, is_count: bool) -> String {
    match v {
        None => "-".into(),
        Some(v) if is_count => format!("{}", v as u64),
        Some(v) => format!("{v:.3}"),
    }
}

/// The per-sequence table and the combined row; with a sweep, a second
/// table of BCIC per window radius.
pub fn table(report: &Report) -> String {
    let rows: Vec<&Metrics> = report.sequences.iter().chain(std::iter::once(&report.combined)).collect();
    let name_w = rows.iter().map(|m| m.name.len()).max().unwrap_or(0).max("Sequence".len());
    let mut out = String::new();
    let header = report.combined.summary();
    let _ = write!(out, "{:<name_w$}", "Sequence");
    for (key, _, _) in &header {
        let _ = write!(out, " {key:>8}");
    }
    let _ = writeln!(out, " {:>8}", "M");
    for m in &rows {
        let _ = write!(out, "{:<name_w$}", m.name);
        for (_, v, is_count) in m.summary() {
            let _ = write!(out, " {:>8}", cell(v, is_count));
        }
        let _ = writeln!(out, " {:>8}", m.bcic.num_events());
    }
    if !report.combined.bcic_sweep.is_empty() {
        let _ = write!(out, "\nBCIC by window radius Delta\n{:<name_w$}", "Sequence");
        for (d, _) in &report.combined.bcic_sweep {
            let _ = write!(out, " {:>8}", d);
        }
        out.push('\n');
        for m in &rows {
            let _ = write!(out, "{:<name_w$}", m.name);
            for (_, b) in &m.bcic_sweep {
                let _ = write!(out, " {:>8}", cell(b.value().map(|v| 100.0 * v), false));
            }
            out.push('\n');
        }
    }
    out
}

/// Fleet mode: the metrics at each distance, a row each (or a JSON object
/// whose members are the distances, each [`eval::fleet::FleetMetrics::to_json`]).
pub fn fleet(args: &EvalArgs) -> Result<String> {
    for (flag, given) in [
        ("--width", args.width.is_some()),
        ("--height", args.height.is_some()),
        ("--length", args.length.is_some()),
        ("--wrap-aware", args.wrap_aware),
        ("--preproc", args.preproc.is_some()),
        ("--bcic-sweep", args.bcic_sweep),
    ] {
        if given {
            return Err(Error::invalid(flag, "does not apply to --fleet (map points, not image boxes)"));
        }
    }
    if args.distances.is_empty() {
        return Err(Error::invalid("--distances", "name one distance at least"));
    }
    let read = |path: &Path| -> Result<_> {
        if path.is_dir() {
            return Err(Error::invalid(
                "--gt/--tracks",
                format!("{} is a folder; --fleet reads files", path.display()),
            ));
        }
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Ok(eval::fleet::parse_points(path, &text)?)
    };
    let steps = eval::fleet::steps_from(read(&args.gt)?, read(&args.tracks)?);
    let mut rows = Vec::new();
    for &d in &args.distances {
        rows.push(eval::fleet::evaluate_fleet(&steps, d).map_err(|e| Error::invalid("--distances", e.to_string()))?);
    }
    if args.json {
        let members: serde_json::Map<String, serde_json::Value> =
            rows.iter().map(|m| (format!("{}", m.threshold_m), m.to_json())).collect();
        return Ok(format!("{}\n", serde_json::to_string_pretty(&members).expect("metrics serialize")));
    }
    let mut out = format!(
        "{:>10} {:>8} {:>8} {:>8} {:>8} {:>8} {:>6} {:>9} {:>8} {:>8}\n",
        "distance", "IDF1", "IDP", "IDR", "MOTA", "HOTA", "IDSW", "handoffs", "kept%", "dup%"
    );
    let cell = |v: f64| if v.is_finite() { format!("{v:.3}") } else { "-".into() };
    for m in &rows {
        let _ = writeln!(
            out,
            "{:>10} {:>8} {:>8} {:>8} {:>8} {:>8} {:>6} {:>9} {:>8} {:>8}",
            format!("{} m", m.threshold_m),
            cell(m.idf1),
            cell(m.idp),
            cell(m.idr),
            cell(m.mota),
            cell(m.hota),
            m.idsw,
            m.handoffs,
            cell(m.handoffs_kept_percent),
            cell(m.duplicates_percent)
        );
    }
    Ok(out)
}
