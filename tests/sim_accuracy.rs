//! The tracker on simulated panoramic sequences: the seam and the turning
//! robot cost the planar tracker what the paper says, the benchmark's
//! in-memory numbers are the files' numbers, and the accuracy and render
//! commands produce what they promise.

use cylindtrack::commands::accuracy::{self, Headline};
use cylindtrack::commands::simulate::SimulateArgs;
use cylindtrack::eval::EvalOptions;
use cylindtrack::tracker::{Preset, TrackerConfig};
use std::process::Command;

fn cylindtrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
}

fn headline(preset: &str, overrides: &[&str], sequence: &cylindtrack::sim::SimSequence) -> Headline {
    let config = TrackerConfig::named(preset).unwrap().with_overrides(overrides.iter().copied()).unwrap();
    Headline::of(&accuracy::evaluate(&config, sequence, &EvalOptions::default()).unwrap())
}

#[test]
fn cylindtrack_keeps_identities_across_the_seam_where_bytetrack_does_not() {
    let mut args = SimulateArgs::new("seam", 1);
    args.frames = Some(300);
    let seq = args.sequence().unwrap();
    let cyl = headline("cylindtrack", &[], &seq);
    let byte = headline("bytetrack", &[], &seq);
    assert!(cyl.events >= 5, "the sequence crosses the seam: {} events", cyl.events);
    assert!(cyl.idf1 > byte.idf1 + 5.0, "IDF1 {} vs {}", cyl.idf1, byte.idf1);
    assert!(cyl.bcic.unwrap() > byte.bcic.unwrap() + 20.0, "BCIC {:?} vs {:?}", cyl.bcic, byte.bcic);
}

#[test]
fn ego_yaw_compensation_pays_when_the_robot_turns() {
    let mut args = SimulateArgs::new("turning", 1);
    args.frames = Some(300);
    let seq = args.sequence().unwrap();
    let on = headline("cylindtrack", &[], &seq);
    let off = headline("cylindtrack", &["ego_compensation=false"], &seq);
    assert!(on.idf1 > off.idf1 + 2.0, "IDF1 with {} vs without {}", on.idf1, off.idf1);
    assert!(on.idsw < off.idsw);
}

#[test]
fn the_benchmark_scores_what_simulate_track_and_eval_give_on_files() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, tracks) = (dir.path().join("gt"), dir.path().join("tracks"));
    let run = |args: &[&str]| assert!(cylindtrack().args(args).status().unwrap().success(), "{args:?}");
    run(&["simulate", "--scenario", "seam", "--seed", "2", "--frames", "120", "--out", gt.to_str().unwrap()]);
    run(&["track", "--detections", gt.to_str().unwrap(), "--out", tracks.to_str().unwrap()]);
    let out = cylindtrack()
        .args(["eval", "--gt", gt.to_str().unwrap(), "--tracks", tracks.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let from_files = &json["seam-2"];

    let mut args = SimulateArgs::new("seam", 2);
    args.frames = Some(120);
    // `track` without --preset runs the default preset.
    let h = headline(Preset::DEFAULT.name(), &[], &args.sequence().unwrap());
    assert_eq!(from_files["IDF1"].as_f64().unwrap(), h.idf1);
    assert_eq!(from_files["HOTA"].as_f64().unwrap(), h.hota);
    assert_eq!(from_files["IDSW"].as_u64().unwrap(), h.idsw);
    assert_eq!(from_files["BCIC"].as_f64(), h.bcic);
}

#[test]
fn bench_accuracy_writes_every_row_as_markdown_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let out = cylindtrack()
        .args(["bench", "accuracy", "--frames", "40", "--threads", "2", "--out", dir.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8(out.stdout).unwrap();
    let md = std::fs::read_to_string(dir.path().join("accuracy.md")).unwrap();
    assert_eq!(printed, md);
    for row in accuracy::rows().unwrap() {
        assert!(md.contains(&format!("| `{}` | {} |", row.name, row.label)), "{} missing", row.name);
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("accuracy.json")).unwrap()).unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), accuracy::rows().unwrap().len());
    assert_eq!(json["suite"]["sequences"].as_array().unwrap().len(), 12);
    let idf1 = json["rows"][0]["all"]["IDF1"].as_f64().unwrap();
    assert!(idf1 > 0.0 && idf1 <= 100.0);
}

#[test]
fn render_draws_the_space_time_plot_the_top_down_view_and_a_frame_with_boxes() {
    let dir = tempfile::tempdir().unwrap();
    let (trees, pictures) = (dir.path().join("sim"), dir.path().join("img"));
    let status = cylindtrack()
        .args(["simulate", "--scenario", "seam", "--seed", "1", "--frames", "40", "--render"])
        .args(["--out", trees.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    let status = cylindtrack()
        .args(["render", "--sequence", trees.join("seam-1").to_str().unwrap(), "--frame", "35"])
        .args(["--out", pictures.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    let size = |name: &str| image::image_dimensions(pictures.join(name)).unwrap();
    let (w, h) = size("spacetime.png");
    assert!(w > 2 * h, "one panel per default preset (three) side by side: {w} x {h}");
    assert!(size("topdown.png").0 > 500);
    let (fw, fh) = size("frame-35.png");
    assert_eq!(fw, 2048, "the whole panorama");
    assert!(fh > 480, "the frame and a title bar");
}

#[test]
fn the_gated_preset_beats_the_papers_on_a_seed_never_used_to_choose_it() {
    // Seed 201 is one of the held-out seeds of `bench accuracy --robustness`.
    let mut gated = Vec::new();
    let mut paper = Vec::new();
    for scenario in cylindtrack::sim::SCENARIOS {
        let sequence = SimulateArgs::new(scenario, 201).sequence().unwrap();
        let options = EvalOptions::default();
        gated.push(accuracy::evaluate(&Preset::Gated.config(), &sequence, &options).unwrap());
        paper.push(accuracy::evaluate(&Preset::Cylindtrack.config(), &sequence, &options).unwrap());
    }
    let (g, p) = (
        Headline::of(&cylindtrack::eval::combine("all", &gated)),
        Headline::of(&cylindtrack::eval::combine("all", &paper)),
    );
    assert!(g.idf1 > p.idf1 + 1.0, "IDF1 gated {} vs cylindtrack {}", g.idf1, p.idf1);
    assert!(g.bcic.unwrap() > p.bcic.unwrap(), "BCIC gated {:?} vs cylindtrack {:?}", g.bcic, p.bcic);
    assert!(
        g.hota >= p.hota - 0.5 && g.mota >= p.mota - 0.5,
        "HOTA {} vs {}, MOTA {} vs {}",
        g.hota,
        p.hota,
        g.mota,
        p.mota
    );
}

#[test]
fn bench_accuracy_robustness_compares_two_presets_in_every_condition() {
    let dir = tempfile::tempdir().unwrap();
    let out = cylindtrack()
        .args(["bench", "accuracy", "--robustness", "--frames", "30", "--seeds", "1,7", "--threads", "2"])
        .args(["--candidate", "cylindtrack", "--baseline", "bytetrack", "--out", dir.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("robustness.json")).unwrap()).unwrap();
    let variants = accuracy::robustness::variants();
    let cells = json["cells"].as_array().unwrap();
    assert_eq!(
        cells.len(),
        variants.len() * (cylindtrack::sim::SCENARIOS.len() + 1),
        "a cell per condition and scenario, and all"
    );
    assert_eq!(json["held_out"], false, "seed 1 is a tuning seed");
    for cell in cells {
        let (c, b) = (&cell["candidate"]["IDF1"], &cell["baseline"]["IDF1"]);
        let diff = c.as_f64().unwrap() - b.as_f64().unwrap();
        assert!((cell["idf1"].as_f64().unwrap() - diff).abs() < 1e-9, "the margin is candidate minus baseline");
        let per_cell = if cell["scenario"] == "all" { 2 * cylindtrack::sim::SCENARIOS.len() } else { 2 };
        assert_eq!(cell["idf1_seeds"]["seeds"], per_cell, "one difference per sequence");
    }
    let md = std::fs::read_to_string(dir.path().join("robustness.md")).unwrap();
    assert_eq!(String::from_utf8(out.stdout).unwrap(), md);
    for v in &variants {
        assert!(md.contains(&format!("- **{}**", v.name)), "{} described", v.name);
    }
    let bad = cylindtrack().args(["bench", "accuracy", "--robustness", "--seeds", "7,x"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--seeds"), "{}", String::from_utf8_lossy(&bad.stderr));
}
