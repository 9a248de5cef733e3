//! `cylindtrack bench accuracy`: the presets and the rows of the paper's
//! ablation tables on a fixed suite of simulated panoramic sequences, and
//! (`--sweep`, `--depth-diagnostic`) the paper's parameter sweeps and its
//! depth-only diagnostic on the same suite.
//!
//! The suite is every scenario of [`sim::SCENARIOS`] with seeds
//! [`SUITE_SEEDS`], 450 frames (15 s at 30 fps) each, 2048 x 480. Every
//! row sees the same detections. Metrics are the evaluator's defaults:
//! planar IoU as TrackEval and the paper compute them, BCIC with
//! Delta = 15 (QuadTrack's); combined rows merge sequences as TrackEval
//! does. Tracker output is rounded as `cylindtrack track` writes it, so
//! each number is what `simulate`, `track` and `eval` give on files.

pub mod diagnostic;
pub mod robustness;
pub mod sweep;

use crate::eval::mot::{RawSequence, TrackRow};
use crate::eval::{self, EvalOptions, Metrics};
use crate::sim::{self, SimSequence};
use crate::tracker::{Tracker, TrackerConfig, ablation_rows};
use crate::{Error, Result};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Seeds of the fixed suite.
pub const SUITE_SEEDS: [u64; 3] = [1, 2, 3];

/// The fixed suite: every scenario with every seed, in name order (the
/// order TrackEval combines sequences in).
pub fn suite(frames: Option<u64>) -> Result<Vec<SimSequence>> {
    suite_at(frames, None)
}

/// The suite at another frame rate; without `frames`, the sequences keep
/// their 15 seconds.
pub fn suite_at(frames: Option<u64>, fps: Option<f64>) -> Result<Vec<SimSequence>> {
    let mut out = Vec::new();
    for name in sim::SCENARIOS {
        let mut config = sim::ScenarioConfig::named(name)?;
        if let Some(fps) = fps {
            if !(fps.is_finite() && fps > 0.0) {
                return Err(Error::invalid("--fps", format!("must be a positive number, got {fps}")));
            }
            at_fps(&mut config, fps);
        }
        if let Some(n) = frames {
            config.frames = n;
        }
        for seed in SUITE_SEEDS {
            out.push(sim::simulate(&config, seed)?);
        }
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// The scenario at another frame rate over the same seconds.
pub(crate) fn at_fps(config: &mut sim::ScenarioConfig, fps: f64) {
    config.frames = (config.frames as f64 * fps / config.fps).round().max(1.0) as u64;
    config.fps = fps;
}

/// One configuration the benchmark runs.
#[derive(Debug, Clone)]
pub struct Row {
    /// `cylindtrack`, `ablation_5:3`, `ego:off`...
    pub name: String,
    /// The row's components in the paper's notation.
    pub label: String,
    /// The paper's table it reproduces (or `presets`, `ego`).
    pub group: &'static str,
    pub config: TrackerConfig,
}

/// Presets, the ablation tables' rows, and ego-yaw compensation on/off.
pub fn rows() -> Result<Vec<Row>> {
    let mut out = Vec::new();
    for (name, label) in [
        ("cylindtrack", "full TBD tracker (C T / HPV / A, DTM)"),
        ("bytetrack", "official ByteTrack"),
        ("deptr", "DepTR-MOT association"),
        ("gated", "not in the paper: gated recovery, turn estimate, seam splits joined (method §11)"),
    ] {
        out.push(Row { name: name.into(), label: label.into(), group: "presets", config: TrackerConfig::named(name)? });
    }
    for r in ablation_rows() {
        let group = match r.name.split(':').next() {
            Some("ablation_5") => "ablation_5",
            Some("ablation_depth") => "ablation_depth",
            _ => "ablation",
        };
        out.push(Row { name: r.name, label: r.label, group, config: r.config });
    }
    let full = TrackerConfig::named("cylindtrack")?;
    for (on, name) in [(false, "ego:off"), (true, "ego:on")] {
        out.push(Row {
            name: name.into(),
            label: format!("cylindtrack, ego-yaw compensation {}", if on { "on" } else { "off" }),
            group: "ego",
            config: TrackerConfig { ego_compensation: on, ..full.clone() },
        });
    }
    // Not in the paper: the depth rows again without the angle term, which
    // on this suite loosens the first-stage gate more than it helps (see
    // docs/accuracy.md); named as `track --set` flags reproduce them.
    for (overrides, label) in [
        (&["lambda_theta=0"][..], "cylindtrack without the angle term"),
        (&["lambda_theta=0", "depth=off"][..], "... and without depth"),
        (&["lambda_theta=0", "depth=raw"][..], "... with raw depth instead of DTM"),
    ] {
        out.push(Row {
            name: format!("cylindtrack --set {}", overrides.join(" --set ")),
            label: label.into(),
            group: "diagnosis",
            config: full.clone().with_overrides(overrides.iter().copied())?,
        });
    }
    Ok(out)
}

fn rounded(v: f64, decimals: usize) -> f64 {
    format!("{v:.decimals$}").parse().expect("formatted numbers parse")
}

/// Runs `config` over `sequence` (ego yaw given to every frame; the
/// config decides whether to use it) and returns the rows of the file
/// `cylindtrack track` would write.
pub fn track(config: &TrackerConfig, sequence: &SimSequence) -> Result<Vec<TrackRow>> {
    let mut tracker = Tracker::new(config.clone(), sequence.frame, sequence.fps)?;
    let mut rows = Vec::new();
    for f in &sequence.frames {
        let dets: Vec<_> = f.detections.iter().map(|d| d.detection.clone()).collect();
        let step = tracker.step(f.index, &dets, Some(f.ego_yaw))?;
        for t in &step.tracks {
            let b = &t.bbox;
            rows.push(TrackRow {
                line: rows.len() + 1,
                frame: f.index,
                id: t.id,
                bbox: crate::geometry::BBox::new(rounded(b.x, 2), rounded(b.y, 2), rounded(b.w, 2), rounded(b.h, 2)),
                conf: Some(rounded(t.score, 4)),
                class: Some(-1.0),
            });
        }
    }
    Ok(rows)
}

/// The evaluator's input for one sequence and one tracker's rows.
pub fn raw_sequence(sequence: &SimSequence, tracks: Vec<TrackRow>) -> RawSequence {
    RawSequence {
        name: sequence.name.clone(),
        frame: sequence.frame,
        length: sequence.length(),
        gt_path: PathBuf::from(format!("{}/gt/gt.txt", sequence.name)),
        tracks_path: PathBuf::from(format!("{}.txt", sequence.name)),
        gt: sequence.gt_rows(),
        tracks,
    }
}

/// Tracks and evaluates one sequence.
pub fn evaluate(config: &TrackerConfig, sequence: &SimSequence, options: &EvalOptions) -> Result<Metrics> {
    Ok(eval::evaluate_raw(&raw_sequence(sequence, track(config, sequence)?), options)?)
}

/// A row's metrics: per sequence, per scenario, and over the whole suite.
#[derive(Debug, Clone)]
pub struct RowResult {
    pub row: Row,
    pub sequences: Vec<Metrics>,
    pub scenarios: BTreeMap<String, Metrics>,
    pub all: Metrics,
}

pub use super::parallel;

/// Evaluates every row on every sequence.
pub fn run_rows(
    rows: &[Row],
    suite: &[SimSequence],
    options: &EvalOptions,
    threads: usize,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Vec<RowResult>> {
    let jobs: Vec<(usize, usize)> = (0..rows.len()).flat_map(|r| (0..suite.len()).map(move |s| (r, s))).collect();
    let metrics = parallel(jobs, threads, |&(r, s)| {
        let m = evaluate(&rows[r].config, &suite[s], options)?;
        if s + 1 == suite.len() {
            progress(&rows[r].name);
        }
        Ok(m)
    })?;
    let mut out = Vec::with_capacity(rows.len());
    for (r, row) in rows.iter().enumerate() {
        let sequences: Vec<Metrics> = metrics[r * suite.len()..(r + 1) * suite.len()].to_vec();
        let mut scenarios = BTreeMap::new();
        for name in sim::SCENARIOS {
            let of: Vec<Metrics> =
                sequences.iter().zip(suite).filter(|(_, q)| q.scenario == name).map(|(m, _)| m.clone()).collect();
            scenarios.insert(name.to_string(), eval::combine(name, &of));
        }
        let all = eval::combine("all", &sequences);
        out.push(RowResult { row: row.clone(), sequences, scenarios, all });
    }
    Ok(out)
}

/// The headline numbers of a metrics row.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Headline {
    #[serde(rename = "HOTA")]
    pub hota: f64,
    #[serde(rename = "IDF1")]
    pub idf1: f64,
    #[serde(rename = "AssA")]
    pub ass_a: f64,
    #[serde(rename = "DetA")]
    pub det_a: f64,
    #[serde(rename = "MOTA")]
    pub mota: f64,
    #[serde(rename = "IDSW")]
    pub idsw: u64,
    #[serde(rename = "BCIC")]
    pub bcic: Option<f64>,
    #[serde(rename = "BCIC_events")]
    pub events: usize,
}

impl Headline {
    pub fn of(m: &Metrics) -> Self {
        let pct = |f: &[f64; eval::hota::NUM_ALPHAS]| 100.0 * eval::Hota::mean_of(f);
        Headline {
            hota: pct(&m.hota.hota),
            idf1: 100.0 * m.identity.idf1,
            ass_a: pct(&m.hota.ass_a),
            det_a: pct(&m.hota.det_a),
            mota: 100.0 * m.clear.mota,
            idsw: m.clear.idsw,
            bcic: m.bcic.value().map(|v| 100.0 * v),
            events: m.bcic.num_events(),
        }
    }
}

fn bcic_cell(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

/// One Markdown table of `results` on `pick` (a scenario or the suite).
fn table(results: &[RowResult], pick: impl Fn(&RowResult) -> &Metrics) -> String {
    let mut out = String::from(
        "| row | components | HOTA | IDF1 | AssA | MOTA | IDSW | BCIC |\n|---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in results {
        let h = Headline::of(pick(r));
        let _ = writeln!(
            out,
            "| `{}` | {} | {:.2} | {:.2} | {:.2} | {:.2} | {} | {} |",
            r.row.name,
            r.row.label,
            h.hota,
            h.idf1,
            h.ass_a,
            h.mota,
            h.idsw,
            bcic_cell(h.bcic)
        );
    }
    out
}

fn find<'a>(results: &'a [RowResult], name: &str) -> Option<&'a RowResult> {
    results.iter().find(|r| r.row.name == name)
}

/// A claim the accuracy table makes about the simulator (docs/accuracy.md),
/// checked on a run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Criterion {
    pub claim: String,
    pub measured: String,
    pub holds: bool,
}

/// The accuracy table's claims, checked on these results (rows missing from a
/// partial run are skipped).
pub fn criteria(results: &[RowResult]) -> Vec<Criterion> {
    let mut out = Vec::new();
    let at = |name: &str, scenario: &str| find(results, name).map(|r| Headline::of(&r.scenarios[scenario]));
    if let (Some(c), Some(b)) = (at("cylindtrack", "seam"), at("bytetrack", "seam")) {
        let (cb, bb) = (c.bcic.unwrap_or(0.0), b.bcic.unwrap_or(0.0));
        out.push(Criterion {
            claim: "seam: BCIC of cylindtrack at least 20 points above bytetrack".into(),
            measured: format!("{cb:.2} vs {bb:.2} ({:+.2})", cb - bb),
            holds: cb - bb >= 20.0,
        });
        let rel = c.idf1 / b.idf1 - 1.0;
        out.push(Criterion {
            claim: "seam: IDF1 of cylindtrack at least 10 % (relative) above bytetrack".into(),
            measured: format!("{:.2} vs {:.2} ({:+.1} %)", c.idf1, b.idf1, 100.0 * rel),
            holds: rel >= 0.10,
        });
    }
    if let (Some(on), Some(off)) = (at("ego:on", "turning"), at("ego:off", "turning")) {
        out.push(Criterion {
            claim: "turning: ego-yaw compensation improves IDF1".into(),
            measured: format!("{:.2} on vs {:.2} off ({:+.2})", on.idf1, off.idf1, on.idf1 - off.idf1),
            holds: on.idf1 > off.idf1,
        });
    }
    if let (Some(g), Some(c)) = (find(results, "gated"), find(results, "cylindtrack")) {
        let picks = std::iter::once(("suite", &g.all, &c.all))
            .chain(sim::SCENARIOS.iter().map(|s| (*s, &g.scenarios[*s], &c.scenarios[*s])));
        for (what, gm, cm) in picks {
            let (a, b) = (Headline::of(gm), Headline::of(cm));
            let (ab, bb) = (a.bcic.unwrap_or(0.0), b.bcic.unwrap_or(0.0));
            out.push(Criterion {
                claim: format!("{what}: gated above cylindtrack on IDF1 and BCIC (tuning seeds)"),
                measured: format!("IDF1 {:.2} vs {:.2}, BCIC {ab:.2} vs {bb:.2}", a.idf1, b.idf1),
                holds: a.idf1 > b.idf1 && ab > bb,
            });
        }
    }
    let all = |name: &str| find(results, name).map(|r| Headline::of(&r.all));
    for (with, without, what) in [
        ("ablation_5:4", "ablation_5:1", "cylindrical motion + periodic overlap (ablation_5 4 vs 1)"),
        ("ablation_5:5", "ablation_5:1", "angle cost on the planar tracker (ablation_5 5 vs 1)"),
        ("ablation_5:9", "ablation_5:4", "HPV overlap + angle cost (ablation_5 9 vs 4)"),
        ("ablation_depth:2", "ablation_depth:1", "depth in the cost (ablation_depth 2 vs 1)"),
        ("ablation_depth:3", "ablation_depth:2", "DTM over raw depth (ablation_depth 3 vs 2)"),
        ("ablation:3", "ablation:1", "TCMM (ablation 3 vs 1)"),
        ("ablation:2", "ablation:1", "DTM on the planar tracker (ablation 2 vs 1)"),
        (
            "cylindtrack --set lambda_theta=0 --set depth=raw",
            "cylindtrack --set lambda_theta=0 --set depth=off",
            "depth in the cost, without the angle term",
        ),
        (
            "cylindtrack --set lambda_theta=0",
            "cylindtrack --set lambda_theta=0 --set depth=raw",
            "DTM over raw depth, without the angle term",
        ),
    ] {
        if let (Some(a), Some(b)) = (all(with), all(without)) {
            out.push(Criterion {
                claim: format!("suite: {what} raises IDF1"),
                measured: format!(
                    "IDF1 {:.2} vs {:.2} ({:+.2}), HOTA {:+.2}, BCIC {}",
                    a.idf1,
                    b.idf1,
                    a.idf1 - b.idf1,
                    a.hota - b.hota,
                    match (a.bcic, b.bcic) {
                        (Some(x), Some(y)) => format!("{:+.2}", x - y),
                        _ => "-".into(),
                    }
                ),
                holds: a.idf1 > b.idf1,
            });
        }
    }
    out
}

/// The Markdown report: the suite table, one table per scenario, and the
/// checks.
pub fn markdown(results: &[RowResult], wrap_aware: &[RowResult], suite: &[SimSequence]) -> String {
    let mut out = String::new();
    let events = |pick: &dyn Fn(&RowResult) -> &Metrics| results.first().map_or(0, |r| pick(r).bcic.num_events());
    let _ = writeln!(
        out,
        "## Accuracy on the simulated suite\n\n{} sequences ({} scenarios x seeds {:?}, {} frames each at {} fps, \
         {}x{}), same detections for every row; planar IoU, BCIC Delta = 15 ({} crossing events).\n",
        suite.len(),
        sim::SCENARIOS.len(),
        SUITE_SEEDS,
        suite.first().map_or(0, |s| s.length()),
        suite.first().map_or(0.0, |s| s.fps),
        suite.first().map_or(0.0, |s| s.frame.width),
        suite.first().map_or(0.0, |s| s.frame.height),
        events(&|r: &RowResult| &r.all),
    );
    out.push_str(&table(results, |r| &r.all));
    for name in sim::SCENARIOS {
        let _ = writeln!(out, "\n### `{name}` ({} crossing events)\n", events(&|r: &RowResult| &r.scenarios[name]));
        out.push_str(&table(results, |r| &r.scenarios[name]));
    }
    if !wrap_aware.is_empty() {
        out.push_str(
            "\n### Presets under the wrap-aware evaluation (`eval --wrap-aware`, HPV-IoU)\n\n\
             Whole suite:\n\n",
        );
        out.push_str(&table(wrap_aware, |r| &r.all));
        out.push_str("\n`seam` only:\n\n");
        out.push_str(&table(wrap_aware, |r| &r.scenarios["seam"]));
    }
    out.push_str("\n### Checks\n\n| claim | measured | holds |\n|---|---|---|\n");
    for c in criteria(results) {
        let _ = writeln!(out, "| {} | {} | {} |", c.claim, c.measured, if c.holds { "yes" } else { "**no**" });
    }
    out
}

/// Everything in machine-readable form.
pub fn json_report(results: &[RowResult], wrap_aware: &[RowResult], suite: &[SimSequence]) -> Value {
    let rows_of = |results: &[RowResult]| -> Vec<Value> {
        results
            .iter()
            .map(|r| {
                let scen: serde_json::Map<String, Value> =
                    r.scenarios.iter().map(|(k, m)| (k.clone(), json!(Headline::of(m)))).collect();
                let seqs: serde_json::Map<String, Value> =
                    r.sequences.iter().map(|m| (m.name.clone(), json!(Headline::of(m)))).collect();
                json!({
                    "name": r.row.name,
                    "label": r.row.label,
                    "group": r.row.group,
                    "all": Headline::of(&r.all),
                    "scenarios": scen,
                    "sequences": seqs,
                })
            })
            .collect()
    };
    json!({
        "suite": {
            "sequences": suite.iter().map(|s| s.name.clone()).collect::<Vec<_>>(),
            "frames": suite.first().map_or(0, |s| s.length()),
            "fps": suite.first().map_or(0.0, |s| s.fps),
            "width": suite.first().map_or(0.0, |s| s.frame.width),
            "height": suite.first().map_or(0.0, |s| s.frame.height),
            "similarity": "planar",
            "bcic_delta": eval::BcicParams::default().delta,
        },
        "rows": rows_of(results),
        "wrap_aware_rows": rows_of(wrap_aware),
        "criteria": criteria(results),
    })
}

/// What `bench accuracy` was asked.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct AccuracyArgs {
    /// Also write accuracy.md and accuracy.json (sweep.*, params.png, depth_diagnostic.*) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The one-factor parameter sweeps (cylindtrack against deptr) instead of the table.
    #[arg(long)]
    pub sweep: bool,
    /// The depth-only diagnostic (raw adjacent-frame Acc against recursive DTM IDF1_diag).
    #[arg(long)]
    pub depth_diagnostic: bool,
    /// Frames per sequence (default 450, 15 s; the published tables use the default).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Frame rate of the simulated suite (default 30; sequences keep 15 s).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// A candidate preset against a baseline on held-out seeds, every
    /// scenario under each deployment condition (robustness.md/.json).
    #[arg(long)]
    pub robustness: bool,
    /// `--robustness`: the candidate preset.
    #[arg(long, default_value = "gated")]
    pub candidate: String,
    /// `--robustness`: the baseline preset.
    #[arg(long, default_value = "cylindtrack")]
    pub baseline: String,
    /// `--robustness`: `key=value` settings over the candidate preset (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// `--robustness`: comma-separated seeds (default: the held-out seeds 201-206).
    #[arg(long)]
    pub seeds: Option<String>,
}

fn write(out: Option<&Path>, name: &str, text: &str, written: &mut Vec<PathBuf>) -> Result<()> {
    if let Some(dir) = out {
        let path = dir.join(name);
        crate::io::write_atomically(&path, text)?;
        written.push(path);
    }
    Ok(())
}

/// Runs the benchmark; returns what it prints, and the files it wrote.
pub fn run(args: &AccuracyArgs) -> Result<(String, Vec<PathBuf>)> {
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if threads == 0 {
        return Err(Error::invalid("--threads", "must be at least 1"));
    }
    let suite = suite_at(args.frames, args.fps)?;
    let options = EvalOptions::default();
    let progress = |name: &str| eprintln!("  done {name}");
    let mut written = Vec::new();
    let out = args.out.as_deref();
    let mut printed = String::new();
    if args.sweep {
        eprintln!("parameter sweeps on {} sequences", suite.len());
        let report = sweep::run(&suite, &options, threads, &progress)?;
        let md = sweep::markdown(&report);
        write(out, "sweep.md", &md, &mut written)?;
        write(out, "sweep.json", &sweep::json_report(&report).to_string(), &mut written)?;
        if let Some(dir) = out {
            let path = dir.join("params.png");
            sweep::plot(&report, &path)?;
            written.push(path);
        }
        printed.push_str(&md);
    }
    if args.depth_diagnostic {
        eprintln!("depth-only diagnostic on {} sequences", suite.len());
        let report = diagnostic::run(&suite)?;
        let md = diagnostic::markdown(&report);
        write(out, "depth_diagnostic.md", &md, &mut written)?;
        write(out, "depth_diagnostic.json", &diagnostic::json_report(&report).to_string(), &mut written)?;
        printed.push_str(&md);
    }
    if args.robustness {
        let seeds = match &args.seeds {
            Some(text) => robustness::parse_seeds(text)?,
            None => robustness::HELD_OUT_SEEDS.to_vec(),
        };
        let candidate =
            TrackerConfig::named(&args.candidate)?.with_overrides(args.overrides.iter().map(String::as_str))?;
        let baseline = TrackerConfig::named(&args.baseline)?;
        let mut name = args.candidate.clone();
        for o in &args.overrides {
            name.push_str(&format!(" --set {o}"));
        }
        eprintln!("{name} against {} on seeds {seeds:?}", args.baseline);
        let report = robustness::run((&name, &candidate), (&args.baseline, &baseline), &seeds, args.frames, threads)?;
        let md = robustness::markdown(&report);
        write(out, "robustness.md", &md, &mut written)?;
        let json = serde_json::to_string_pretty(&robustness::json_report(&report)).expect("report serializes");
        write(out, "robustness.json", &json, &mut written)?;
        printed.push_str(&md);
        return Ok((printed, written));
    }
    if !args.sweep && !args.depth_diagnostic {
        let rows = rows()?;
        eprintln!("{} rows on {} sequences", rows.len(), suite.len());
        let results = run_rows(&rows, &suite, &options, threads, &progress)?;
        let presets: Vec<Row> = rows.iter().filter(|r| r.group == "presets").cloned().collect();
        let wrap_options = EvalOptions { similarity: eval::Similarity::WrapAware, ..options.clone() };
        let wrap_aware = run_rows(&presets, &suite, &wrap_options, threads, &|_: &str| {})?;
        let md = markdown(&results, &wrap_aware, &suite);
        write(out, "accuracy.md", &md, &mut written)?;
        let report = json_report(&results, &wrap_aware, &suite);
        let json = serde_json::to_string_pretty(&report).expect("report serializes");
        write(out, "accuracy.json", &json, &mut written)?;
        printed.push_str(&md);
    }
    Ok((printed, written))
}
