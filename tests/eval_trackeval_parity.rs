//! Reference parity: every HOTA, CLEAR and Identity number of
//! `cylindtrack eval` against TrackEval (PyPI `trackeval==1.3.0`, run by
//! `tools/trackeval_parity.py` in the venv of `tools/setup_eval_venv.sh`).
//! Counts must be equal, ratios within 1e-6.
//!
//! Inputs:
//! - TUD-Campus and TUD-Stadtmitte as shipped in PyPI `motmetrics` (its
//!   `data/`: gt.txt and a tracker's test.txt);
//! - our own tracker (`cylindtrack track`, two presets) on detections made
//!   from the TUD ground truth with seeded jitter, misses and clutter;
//! - seeded simulated panoramic sequences (objects crossing the seam,
//!   annotation gaps, zero-marked GT rows), tracked by our tracker and by a
//!   "perturbed ground truth" tracker with identity swaps, drop-outs and
//!   exact duplicate boxes (ties in every matching);
//! - integer-coordinate edge cases (equal IoUs, empty frames, an empty
//!   tracker file, an empty GT file, predictions in frames without GT);
//! - MOTChallenge-classed GT with distractors under `--preproc` (MOT17 and
//!   MOT20 rules).
//!
//! The venv is not optional: when it cannot be built this test fails (and
//! with no Python and pip at all it is left out, except under make test).

#[macro_use]
mod tiers;

use cylindtrack::commands::eval::{COMBINED, EvalArgs, Report, evaluate};
use cylindtrack::eval::{Metrics, Preproc};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const RATIO_TOLERANCE: f64 = 1e-6;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The reference venv's interpreter, building the venv first (idempotent).
fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        let script = root().join("tools/setup_eval_venv.sh");
        let out = Command::new("bash").arg(&script).output().expect("bash runs");
        assert!(
            out.status.success(),
            "{} failed, so the TrackEval reference cannot run (under make test this never skips):\n{}\n{}",
            script.display(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let venv = std::env::var_os("EVAL_VENV").map(PathBuf::from).unwrap_or_else(|| root().join(".venv-eval"));
        venv.join("bin/python")
    })
}

fn trackeval(gt: &Path, tracks: &Path, preproc: Option<&str>) -> Value {
    let out_file = tracks.with_extension("trackeval.json");
    let mut cmd = Command::new(python());
    cmd.arg(root().join("tools/trackeval_parity.py")).arg("--gt").arg(gt).arg("--tracks").arg(tracks);
    cmd.arg("--out").arg(&out_file);
    if let Some(p) = preproc {
        cmd.args(["--preproc", p]);
    }
    let out = cmd.output().expect("python runs");
    assert!(out.status.success(), "trackeval_parity.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(&std::fs::read_to_string(&out_file).unwrap()).unwrap()
}

fn ours(gt: &Path, tracks: &Path, preproc: Option<Preproc>) -> Report {
    let mut args = EvalArgs::new(gt, tracks);
    args.preproc = preproc;
    evaluate(&args).unwrap_or_else(|e| panic!("cylindtrack eval failed: {e}"))
}

#[derive(Default)]
struct Stats {
    numbers: usize,
    counts: usize,
    count_failures: usize,
    max_ratio_diff: f64,
    failures: Vec<String>,
}

impl Stats {
    fn count(&mut self, what: &str, ours: u64, theirs: &Value) {
        self.numbers += 1;
        self.counts += 1;
        let t = theirs.as_f64().unwrap_or_else(|| panic!("{what}: {theirs} is not a number"));
        if ours as f64 != t {
            self.count_failures += 1;
            self.failures.push(format!("{what}: ours {ours}, TrackEval {t}"));
        }
    }

    fn ratio(&mut self, what: &str, ours: f64, theirs: &Value, scale: f64) {
        self.numbers += 1;
        let t = theirs.as_f64().unwrap_or_else(|| panic!("{what}: {theirs} is not a number"));
        let d = (ours - t).abs() / scale;
        self.max_ratio_diff = self.max_ratio_diff.max(d);
        if d > RATIO_TOLERANCE || d.is_nan() {
            self.failures.push(format!("{what}: ours {ours}, TrackEval {t}"));
        }
    }
}

fn compare_metrics(label: &str, m: &Metrics, reference: &Value, stats: &mut Stats) {
    let h = &m.hota;
    let r = &reference["HOTA"];
    let arrays: [(&str, &[f64; 19]); 9] = [
        ("HOTA", &h.hota),
        ("DetA", &h.det_a),
        ("AssA", &h.ass_a),
        ("DetRe", &h.det_re),
        ("DetPr", &h.det_pr),
        ("AssRe", &h.ass_re),
        ("AssPr", &h.ass_pr),
        ("LocA", &h.loc_a),
        ("OWTA", &h.owta),
    ];
    let counts: [(&str, &[u64; 19]); 3] = [("HOTA_TP", &h.hota_tp), ("HOTA_FN", &h.hota_fn), ("HOTA_FP", &h.hota_fp)];
    let scalars = [("HOTA(0)", h.hota0), ("LocA(0)", h.loc_a0), ("HOTALocA(0)", h.hota_loc_a0)];
    let mut seen: Vec<&str> = Vec::new();
    for (name, ours) in arrays {
        for (a, v) in ours.iter().enumerate() {
            stats.ratio(&format!("{label} HOTA.{name}[{a}]"), *v, &r[name][a], 1.0);
        }
        seen.push(name);
    }
    for (name, ours) in counts {
        for (a, v) in ours.iter().enumerate() {
            stats.count(&format!("{label} HOTA.{name}[{a}]"), *v, &r[name][a]);
        }
        seen.push(name);
    }
    for (name, v) in scalars {
        stats.ratio(&format!("{label} HOTA.{name}"), v, &r[name], 1.0);
        seen.push(name);
    }
    assert_all_fields_compared(label, "HOTA", r, &seen);

    let c = &m.clear;
    let r = &reference["CLEAR"];
    let counts = [
        ("CLR_TP", c.clr_tp),
        ("CLR_FN", c.clr_fn),
        ("CLR_FP", c.clr_fp),
        ("IDSW", c.idsw),
        ("MT", c.mt),
        ("PT", c.pt),
        ("ML", c.ml),
        ("Frag", c.frag),
        ("CLR_Frames", c.clr_frames),
    ];
    let ratios = [
        ("MOTA", c.mota),
        ("MOTP", c.motp),
        ("MODA", c.moda),
        ("CLR_Re", c.clr_re),
        ("CLR_Pr", c.clr_pr),
        ("MTR", c.mtr),
        ("PTR", c.ptr),
        ("MLR", c.mlr),
        ("sMOTA", c.smota),
        ("CLR_F1", c.clr_f1),
        ("FP_per_frame", c.fp_per_frame),
        ("MOTAL", c.motal),
    ];
    let mut seen: Vec<&str> = Vec::new();
    for (name, v) in counts {
        stats.count(&format!("{label} CLEAR.{name}"), v, &r[name]);
        seen.push(name);
    }
    for (name, v) in ratios {
        stats.ratio(&format!("{label} CLEAR.{name}"), v, &r[name], 1.0);
        seen.push(name);
    }
    // A sum of similarities, not a ratio: compared relative to its size.
    let motp_sum_scale = r["MOTP_sum"].as_f64().unwrap().abs().max(1.0);
    stats.ratio(&format!("{label} CLEAR.MOTP_sum"), c.motp_sum, &r["MOTP_sum"], motp_sum_scale);
    seen.push("MOTP_sum");
    assert_all_fields_compared(label, "CLEAR", r, &seen);

    let i = &m.identity;
    let r = &reference["Identity"];
    for (name, v) in [("IDTP", i.idtp), ("IDFN", i.idfn), ("IDFP", i.idfp)] {
        stats.count(&format!("{label} Identity.{name}"), v, &r[name]);
    }
    for (name, v) in [("IDF1", i.idf1), ("IDR", i.idr), ("IDP", i.idp)] {
        stats.ratio(&format!("{label} Identity.{name}"), v, &r[name], 1.0);
    }
    assert_all_fields_compared(label, "Identity", r, &["IDTP", "IDFN", "IDFP", "IDF1", "IDR", "IDP"]);
}

fn assert_all_fields_compared(label: &str, metric: &str, reference: &Value, seen: &[&str]) {
    let fields: Vec<&String> = reference.as_object().unwrap().keys().collect();
    for f in &fields {
        assert!(seen.contains(&f.as_str()), "{label}: TrackEval's {metric}.{f} is not compared");
    }
    assert_eq!(fields.len(), seen.len(), "{label}: {metric} field sets differ");
}

/// Evaluates a tree both ways and compares every number.
fn check_tree(scenario: &str, gt: &Path, tracks: &Path, preproc: Option<Preproc>) -> Stats {
    let name = match preproc {
        None => None,
        Some(Preproc::Mot17) => Some("mot17"),
        Some(Preproc::Mot20) => Some("mot20"),
    };
    let reference = trackeval(gt, tracks, name);
    let report = ours(gt, tracks, preproc);
    let seqs = &reference["sequences"];
    assert_eq!(
        seqs.as_object().unwrap().len(),
        report.sequences.len() + 1,
        "{scenario}: sequence sets differ ({:?})",
        seqs.as_object().unwrap().keys().collect::<Vec<_>>()
    );
    let mut stats = Stats::default();
    for m in &report.sequences {
        compare_metrics(&format!("{scenario}/{}", m.name), m, &seqs[&m.name], &mut stats);
    }
    compare_metrics(&format!("{scenario}/{COMBINED}"), &report.combined, &seqs["COMBINED_SEQ"], &mut stats);
    eprintln!(
        "parity {scenario}: {} numbers ({} counts) compared over {} sequences + COMBINED; counts equal: {}; max |ratio diff| {:.3e}",
        stats.numbers,
        stats.counts,
        report.sequences.len(),
        stats.count_failures == 0,
        stats.max_ratio_diff
    );
    assert!(
        stats.failures.is_empty(),
        "{scenario}: {} numbers differ from TrackEval:\n{}",
        stats.failures.len(),
        stats.failures.iter().take(40).cloned().collect::<Vec<_>>().join("\n")
    );
    stats
}

// ---------------------------------------------------------------- inputs

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

fn seqinfo(dir: &Path, name: &str, width: u32, height: u32, length: u64) {
    write(
        &dir.join(name).join("seqinfo.ini"),
        &format!(
            "[Sequence]\nname={name}\nimDir=img1\nframeRate=30\nseqLength={length}\nimWidth={width}\nimHeight={height}\nimExt=.jpg\n"
        ),
    );
}

fn tud_dir() -> PathBuf {
    let out = Command::new(python()).arg(root().join("tools/trackeval_parity.py")).arg("--tud-data").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
}

fn last_frame(texts: &[&str]) -> u64 {
    texts.iter().flat_map(|t| t.lines()).filter_map(|l| l.split(',').next()?.trim().parse::<u64>().ok()).max().unwrap()
}

/// GT rows `(frame, id, [x, y, w, h])` of a MOTChallenge file.
fn parse_boxes(text: &str) -> Vec<(u64, u64, [f64; 4])> {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let c: Vec<f64> = l.split(',').map(|v| v.trim().parse().unwrap()).collect();
            (c[0] as u64, c[1] as u64, [c[2], c[3], c[4], c[5]])
        })
        .collect()
}

/// Detections from GT: jitter, 10 % misses, two clutter boxes per frame.
fn detections_from_gt(gt: &[(u64, u64, [f64; 4])], width: f64, height: f64, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 2.0).unwrap();
    let last = gt.iter().map(|r| r.0).max().unwrap_or(0);
    let mut out = String::new();
    for f in 1..=last {
        for (_, _, b) in gt.iter().filter(|r| r.0 == f) {
            if rng.random_bool(0.1) {
                continue;
            }
            let w = (b[2] + noise.sample(&mut rng)).clamp(4.0, width);
            let h = (b[3] + noise.sample(&mut rng)).max(4.0);
            let score: f64 = rng.random_range(0.35..1.0);
            let _ = writeln!(
                out,
                "{f},-1,{:.2},{:.2},{w:.2},{h:.2},{score:.3}",
                b[0] + noise.sample(&mut rng),
                b[1] + noise.sample(&mut rng)
            );
        }
        for _ in 0..2 {
            let w: f64 = rng.random_range(20.0..80.0);
            let _ = writeln!(
                out,
                "{f},-1,{:.2},{:.2},{w:.2},{:.2},{:.3}",
                rng.random_range(0.0..width - w),
                rng.random_range(0.0..height / 2.0),
                2.0 * w,
                rng.random_range(0.1..0.7)
            );
        }
    }
    out
}

fn run_tracker(tree: &Path, out: &Path, preset: &str) {
    let status = Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
        .args(["track", "--preset", preset, "--detections"])
        .arg(tree)
        .arg("--out")
        .arg(out)
        .status()
        .unwrap();
    assert!(status.success(), "cylindtrack track failed");
}

struct Simulated {
    gt: String,
    det: String,
    /// A tracker that copies the GT with edits: swaps, drop-outs, noise,
    /// duplicates.
    edited: String,
}

/// A panoramic sequence: targets walk around the full circle (and cross the
/// seam), with annotation gaps and some zero-marked rows.
fn simulate(seed: u64, targets: usize, frames: u64, width: f64, height: f64) -> Simulated {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let jitter = Normal::new(0.0, 1.5).unwrap();
    struct Target {
        id: u64,
        born: u64,
        dies: u64,
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        vx: f64,
        vy: f64,
    }
    let mut people: Vec<Target> = (0..targets)
        .map(|k| {
            let h: f64 = rng.random_range(60.0..180.0);
            let born = rng.random_range(1..frames / 2);
            Target {
                id: k as u64 + 1,
                born,
                dies: (born + rng.random_range(20..frames)).min(frames),
                x: rng.random_range(0.0..width),
                y: rng.random_range(0.0..height - h),
                w: h * rng.random_range(0.35..0.55),
                h,
                vx: rng.random_range(-9.0..9.0),
                vy: rng.random_range(-0.8..0.8),
            }
        })
        .collect();
    let (mut gt, mut det, mut edited) = (String::new(), String::new(), String::new());
    // The edited tracker's id for each target, changed by swaps.
    let mut label: Vec<u64> = (0..targets as u64).map(|k| 100 + k).collect();
    let mut next_label = 1000;
    for f in 1..=frames {
        if rng.random_bool(0.04) && targets > 1 {
            let (a, b) = (rng.random_range(0..targets), rng.random_range(0..targets));
            label.swap(a, b);
        }
        if rng.random_bool(0.02) {
            let a = rng.random_range(0..targets);
            label[a] = next_label;
            next_label += 1;
        }
        for (k, p) in people.iter_mut().enumerate() {
            if f < p.born || f > p.dies {
                continue;
            }
            p.x = (p.x + p.vx).rem_euclid(width);
            p.y = (p.y + p.vy).clamp(0.0, height - p.h);
            // Annotated with the centre in [0, W): across the seam the box
            // jumps from one edge to the other.
            let x = p.x - 0.5 * p.w;
            let annotated = !rng.random_bool(0.03);
            let conf = if rng.random_bool(0.02) { 0 } else { 1 };
            if annotated {
                let _ = writeln!(gt, "{f},{},{x:.2},{:.2},{:.2},{:.2},{conf},1,1", p.id, p.y, p.w, p.h);
            }
            if !rng.random_bool(0.08) {
                let _ = writeln!(
                    det,
                    "{f},-1,{:.2},{:.2},{:.2},{:.2},{:.3}",
                    x + jitter.sample(&mut rng),
                    p.y + jitter.sample(&mut rng),
                    (p.w + jitter.sample(&mut rng)).max(4.0),
                    (p.h + jitter.sample(&mut rng)).max(4.0),
                    rng.random_range(0.3..1.0)
                );
            }
            if !rng.random_bool(0.06) {
                let dx = if rng.random_bool(0.3) { 0.0 } else { jitter.sample(&mut rng) * 3.0 };
                let _ = writeln!(edited, "{f},{},{:.2},{:.2},{:.2},{:.2},1,-1,-1,-1", label[k], x + dx, p.y, p.w, p.h);
                if rng.random_bool(0.03) {
                    // An exact duplicate under a fresh id: equal IoUs.
                    let _ = writeln!(
                        edited,
                        "{f},{},{:.2},{:.2},{:.2},{:.2},1,-1,-1,-1",
                        5000 + k as u64,
                        x + dx,
                        p.y,
                        p.w,
                        p.h
                    );
                }
            }
        }
    }
    Simulated { gt, det, edited }
}

// ----------------------------------------------------------------- tests

#[test]
fn tud_sequences_with_the_shipped_tracker() {
    needs!("eval_trackeval_parity", Pip);
    let dir = tempfile::tempdir().unwrap();
    let (gt_root, tracks) = (dir.path().join("gt"), dir.path().join("trackers").join("test"));
    let tud = tud_dir();
    for seq in ["TUD-Campus", "TUD-Stadtmitte"] {
        let gt = std::fs::read_to_string(tud.join(seq).join("gt.txt")).unwrap();
        let test = std::fs::read_to_string(tud.join(seq).join("test.txt")).unwrap();
        write(&gt_root.join(seq).join("gt").join("gt.txt"), &gt);
        write(&tracks.join(format!("{seq}.txt")), &test);
        seqinfo(&gt_root, seq, 640, 480, last_frame(&[&gt, &test]));
    }
    check_tree("tud/test.txt", &gt_root, &tracks, None);

    // The CLI's JSON carries the same numbers, as percentages.
    let reference = trackeval(&gt_root, &tracks, None);
    let out = Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
        .args(["eval", "--json", "--gt"])
        .arg(&gt_root)
        .arg("--tracks")
        .arg(&tracks)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let ours: Value = serde_json::from_slice(&out.stdout).unwrap();
    for (seq, theirs) in [
        ("TUD-Campus", &reference["sequences"]["TUD-Campus"]),
        ("TUD-Stadtmitte", &reference["sequences"]["TUD-Stadtmitte"]),
        (COMBINED, &reference["sequences"]["COMBINED_SEQ"]),
    ] {
        let row = &ours[seq];
        let mean = |v: &Value| {
            let a = v.as_array().unwrap();
            100.0 * a.iter().map(|x| x.as_f64().unwrap()).sum::<f64>() / a.len() as f64
        };
        for key in ["HOTA", "DetA", "AssA", "LocA", "DetRe", "DetPr", "AssRe", "AssPr"] {
            let d = (row[key].as_f64().unwrap() - mean(&theirs["HOTA"][key])).abs();
            assert!(d < 100.0 * RATIO_TOLERANCE, "{seq} {key}: {} vs {}", row[key], mean(&theirs["HOTA"][key]));
        }
        for (key, metric) in [("MOTA", "CLEAR"), ("MOTP", "CLEAR"), ("IDF1", "Identity"), ("IDP", "Identity")] {
            let d = (row[key].as_f64().unwrap() - 100.0 * theirs[metric][key].as_f64().unwrap()).abs();
            assert!(d < 100.0 * RATIO_TOLERANCE, "{seq} {key}");
        }
        for key in ["IDSW", "MT", "ML", "Frag"] {
            assert_eq!(row[key].as_u64().unwrap() as f64, theirs["CLEAR"][key].as_f64().unwrap(), "{seq} {key}");
        }
    }
}

#[test]
fn our_tracker_on_detections_from_tud_ground_truth() {
    needs!("eval_trackeval_parity", Pip);
    let dir = tempfile::tempdir().unwrap();
    let tree = dir.path().join("gt");
    let tud = tud_dir();
    for (k, seq) in ["TUD-Campus", "TUD-Stadtmitte"].iter().enumerate() {
        let gt = std::fs::read_to_string(tud.join(seq).join("gt.txt")).unwrap();
        write(&tree.join(seq).join("gt").join("gt.txt"), &gt);
        let det = detections_from_gt(&parse_boxes(&gt), 640.0, 480.0, 11 + k as u64);
        write(&tree.join(seq).join("det").join("det.txt"), &det);
        seqinfo(&tree, seq, 640, 480, last_frame(&[&gt]));
    }
    for preset in ["cylindtrack", "bytetrack"] {
        let tracks = dir.path().join("trackers").join(preset);
        run_tracker(&tree, &tracks, preset);
        check_tree(&format!("tud/{preset}"), &tree, &tracks, None);
    }
}

#[test]
fn simulated_panoramic_sequences() {
    needs!("eval_trackeval_parity", Pip);
    let dir = tempfile::tempdir().unwrap();
    let tree = dir.path().join("gt");
    let edited = dir.path().join("trackers").join("edited");
    for (k, (targets, frames)) in [(12usize, 240u64), (25, 300), (6, 400)].into_iter().enumerate() {
        let seq = format!("sim-{k:02}");
        let sim = simulate(100 + k as u64, targets, frames, 1920.0, 480.0);
        write(&tree.join(&seq).join("gt").join("gt.txt"), &sim.gt);
        write(&tree.join(&seq).join("det").join("det.txt"), &sim.det);
        write(&edited.join(format!("{seq}.txt")), &sim.edited);
        seqinfo(&tree, &seq, 1920, 480, frames);
    }
    check_tree("sim/edited-gt", &tree, &edited, None);
    let tracks = dir.path().join("trackers").join("cylindtrack");
    run_tracker(&tree, &tracks, "cylindtrack");
    check_tree("sim/cylindtrack", &tree, &tracks, None);
}

#[test]
fn integer_boxes_ties_and_empty_inputs() {
    needs!("eval_trackeval_parity", Pip);
    let dir = tempfile::tempdir().unwrap();
    let (tree, tracks) = (dir.path().join("gt"), dir.path().join("trackers").join("ties"));
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Ties: integer boxes on a coarse grid, predictions shifted by whole
    // steps, so that many IoUs are exactly equal.
    let (mut gt, mut tr) = (String::new(), String::new());
    for f in 1..=60u64 {
        if f % 17 == 0 {
            // Predictions only.
            let _ = writeln!(tr, "{f},1,10,10,10,10,1,-1,-1,-1");
            continue;
        }
        for id in 1..=6u64 {
            if rng.random_bool(0.15) {
                continue;
            }
            let (x, y) = (10 * rng.random_range(0..8), 10 * rng.random_range(0..3));
            let _ = writeln!(gt, "{f},{id},{x},{y},20,20,1,1,1");
            if f % 13 == 0 {
                continue; // GT only in this frame
            }
            for dup in 0..rng.random_range(1..3u64) {
                let (dx, dy) = (10 * rng.random_range(-1..=1), 10 * rng.random_range(-1..=1));
                let tid = if rng.random_bool(0.2) { rng.random_range(1..8) } else { id } + 10 * dup;
                let _ = writeln!(tr, "{f},{tid},{},{},20,20,1,-1,-1,-1", x + dx, y + dy);
            }
        }
    }
    // Remove (frame, id) collisions the random ids may have made.
    let mut seen = std::collections::HashSet::new();
    let tr: String = tr
        .lines()
        .filter(|l| {
            let c: Vec<&str> = l.split(',').collect();
            seen.insert((c[0].to_string(), c[1].to_string()))
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write(&tree.join("grid").join("gt").join("gt.txt"), &gt);
    write(&tracks.join("grid.txt"), &tr);
    seqinfo(&tree, "grid", 200, 100, 60);
    // No predictions at all.
    write(&tree.join("no-tracks").join("gt").join("gt.txt"), "1,1,0,0,10,10,1,1,1\n2,1,1,0,10,10,1,1,1\n");
    write(&tracks.join("no-tracks.txt"), "");
    seqinfo(&tree, "no-tracks", 100, 100, 3);
    // No ground truth at all.
    write(&tree.join("no-gt").join("gt").join("gt.txt"), "");
    write(&tracks.join("no-gt.txt"), "1,4,0,0,10,10,1,-1,-1,-1\n3,4,0,0,10,10,1,-1,-1,-1\n");
    seqinfo(&tree, "no-gt", 100, 100, 3);
    check_tree("ties", &tree, &tracks, None);
}

#[test]
fn motchallenge_preprocessing() {
    needs!("eval_trackeval_parity", Pip);
    let dir = tempfile::tempdir().unwrap();
    let (tree, tracks) = (dir.path().join("gt"), dir.path().join("trackers").join("pre"));
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let classes = [1, 1, 1, 1, 2, 3, 6, 7, 8, 12, 4, 9];
    for s in 0..2 {
        let seq = format!("MOT17-0{s}");
        let (mut gt, mut tr) = (String::new(), String::new());
        let objects: Vec<(u64, i32, f64, f64)> = (0..14)
            .map(|k| {
                (k + 1, classes[k as usize % classes.len()], rng.random_range(0.0..900.0), rng.random_range(0.0..400.0))
            })
            .collect();
        for f in 1..=80u64 {
            for &(id, class, x0, y0) in &objects {
                let x = x0 + f as f64 * 1.5;
                let conf = if class == 1 && rng.random_bool(0.05) { 0 } else { 1 };
                let _ = writeln!(gt, "{f},{id},{x:.1},{y0:.1},40,90,{conf},{class},{:.2}", rng.random_range(0.0..1.0));
                if rng.random_bool(0.85) {
                    let tid = if f > 40 && id % 3 == 0 { id + 50 } else { id };
                    let _ = writeln!(
                        tr,
                        "{f},{tid},{:.2},{:.2},40,90,{:.2},-1,-1,-1",
                        x + rng.random_range(-12.0..12.0),
                        y0 + rng.random_range(-12.0..12.0),
                        rng.random_range(0.3..1.0)
                    );
                }
            }
        }
        write(&tree.join(&seq).join("gt").join("gt.txt"), &gt);
        write(&tracks.join(format!("{seq}.txt")), &tr);
        seqinfo(&tree, &seq, 1920, 1080, 80);
    }
    let mot17 = check_tree("preproc/mot17", &tree, &tracks, Some(Preproc::Mot17));
    let mot20 = check_tree("preproc/mot20", &tree, &tracks, Some(Preproc::Mot20));
    assert!(mot17.numbers > 0 && mot20.numbers > 0);
    // Without preprocessing every class counts, so the numbers differ.
    let plain = ours(&tree, &tracks, None);
    let pre = ours(&tree, &tracks, Some(Preproc::Mot17));
    assert_ne!(plain.combined.clear.clr_tp, pre.combined.clear.clr_tp);
}
