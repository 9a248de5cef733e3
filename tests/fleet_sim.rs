//! The fleet fuser on the multi-robot simulator, against the baselines in
//! the same run and against the simulator's own ground truth: fusion must
//! beat no fusion by a wide margin and nearest-neighbour merging, keep
//! hand-offs and leave almost no duplicates; the files `simulate` would
//! write read back as the same ground truth.

use cylindtrack::commands::bench::fleet::{Baseline, Fusion, run_method, tracked_frames};
use cylindtrack::eval::fleet::{evaluate_fleet, parse_points, steps_from};
use cylindtrack::fleet::{FleetConfig, FleetFuser};
use cylindtrack::sim::fleet::{FleetScenario, simulate_fleet};

fn scene(name: &str, seed: u64) -> cylindtrack::sim::fleet::FleetRun {
    let scenario = FleetScenario { seconds: 30.0, ..FleetScenario::named(name).unwrap() };
    simulate_fleet(&scenario, seed).unwrap()
}

#[test]
fn fusion_beats_both_baselines_on_the_same_frames() {
    for (name, seed) in [("warehouse", 7), ("corridor", 8)] {
        let run = scene(name, seed);
        let frames = tracked_frames(&run, "gated").unwrap();
        let config = FleetConfig::default();
        let fused = run_method(&run, &frames, &mut Fusion(FleetFuser::new(config.clone()).unwrap())).unwrap();
        let none = run_method(&run, &frames, &mut Baseline::no_fusion(config.feed_live_seconds)).unwrap();
        let nearest = run_method(&run, &frames, &mut Baseline::nearest(1.0, config.feed_live_seconds)).unwrap();
        let (f, n, m) = (
            evaluate_fleet(&fused, 1.0).unwrap(),
            evaluate_fleet(&none, 1.0).unwrap(),
            evaluate_fleet(&nearest, 1.0).unwrap(),
        );
        assert!(f.idf1 > n.idf1 + 10.0 && f.idf1 > m.idf1, "{name}: {} vs {} and {}", f.idf1, n.idf1, m.idf1);
        assert!(f.duplicates_percent < m.duplicates_percent, "{name}: {f:?} {m:?}");
        assert!(f.mota > n.mota + 25.0, "{name}: MOTA {} vs {}", f.mota, n.mota);
        assert!(f.duplicates_percent < 3.0 && n.duplicates_percent > 15.0, "{name}: {f:?} {n:?}");
        assert!(f.handoffs > 20 && f.handoffs_kept_percent > 90.0, "{name}: {f:?}");
        // The same inputs, the same fleet.
        let again = run_method(&run, &frames, &mut Fusion(FleetFuser::new(config).unwrap())).unwrap();
        assert_eq!(again, fused);
    }
}

/// The ideal references read the simulator's truth: labelling every
/// observation with its person scores near the top, linking session tracks
/// perfectly (their switches kept) above the fuser and below that, and a
/// track that covers nobody never takes a person's id.
#[test]
fn the_ideal_references_bound_the_fuser_from_above() {
    let run = scene("corridor", 8);
    let frames = tracked_frames(&run, "gated").unwrap();
    let live = FleetConfig::default().feed_live_seconds;
    let score = |m: &mut dyn cylindtrack::commands::bench::fleet::FleetMethod| {
        evaluate_fleet(&run_method(&run, &frames, m).unwrap(), 1.0).unwrap()
    };
    let fused = score(&mut Fusion(FleetFuser::new(FleetConfig::default()).unwrap()));
    let linking = score(&mut Baseline::ideal_linking(live));
    let identity = score(&mut Baseline::ideal_identity(live));
    assert!(identity.idf1 > 85.0 && identity.idf1 > linking.idf1, "{identity:?} {linking:?}");
    assert!(linking.idf1 > fused.idf1, "{linking:?} {fused:?}");
    let people: std::collections::BTreeSet<u64> = run.truth.iter().flat_map(|(_, p)| p.iter().map(|p| p.id)).collect();
    let labelled = frames.iter().flat_map(|f| f.truth.iter().flatten()).collect::<std::collections::BTreeSet<_>>();
    assert!(labelled.iter().all(|id| people.contains(id)), "{labelled:?} {people:?}");
    assert!(labelled.len() * 10 >= people.len() * 9, "most people's tracks are labelled: {labelled:?}");
}

/// The search's cheap first test (`FleetTrack::may_reach`) only skips work:
/// on a crowded hall (fifty robots, a thousand people), with and without
/// the detector's looks, every frame's answer is the one a search of every
/// fleet track gives.
#[test]
fn the_search_bound_changes_no_answer_on_a_crowded_hall() {
    use cylindtrack::commands::bench::fleet::APPEARANCE_NOISE;
    for appearance_noise in [None, Some(APPEARANCE_NOISE)] {
        let scenario = FleetScenario { seconds: 3.0, appearance_noise, ..FleetScenario::named("load").unwrap() };
        let run = simulate_fleet(&scenario, 11).unwrap();
        let frames = tracked_frames(&run, "gated").unwrap();
        let mut bounded = FleetFuser::new(FleetConfig::default()).unwrap();
        let mut exhaustive = bounded.clone();
        exhaustive.search_exhaustively();
        let mut joined = 0;
        for f in &frames {
            let (a, b) = (bounded.ingest(&f.fleet_frame()).unwrap(), exhaustive.ingest(&f.fleet_frame()).unwrap());
            assert_eq!(a, b, "{} at {} ({appearance_noise:?})", f.session, f.time);
            joined += a.fleet_ids.iter().filter(|&&id| id != 0).count();
        }
        assert!(joined > 1000, "the hall was busy: {joined} fleet ids answered");
        let end = frames.last().unwrap().time;
        assert_eq!(bounded.snapshot(end), exhaustive.snapshot(end));
        let (merges, _) = bounded.merges_and_splits();
        assert!(merges > 0, "robots saw people together and merged them");
    }
}

#[test]
fn the_fleet_ground_truth_reads_back_from_its_files() {
    let run = scene("corridor", 3);
    let dir = tempfile::tempdir().unwrap();
    let root = run.write_tree(dir.path()).unwrap();
    for robot in &run.robots {
        let seq = root.join(&robot.name);
        for file in ["seqinfo.ini", "gt/gt.txt", "det/det.txt", "ego.txt", "pose.txt", "time.txt"] {
            assert!(seq.join(file).is_file(), "{}", seq.join(file).display());
        }
        let poses = std::fs::read_to_string(seq.join("pose.txt")).unwrap();
        assert_eq!(poses.lines().count(), robot.times.len());
    }
    let path = root.join("fleet_gt.txt");
    let text = std::fs::read_to_string(&path).unwrap();
    let rows = parse_points(&path, &text).unwrap();
    let steps = steps_from(rows, Vec::new());
    assert_eq!(steps.len(), run.truth.iter().filter(|(_, p)| !p.is_empty()).count());
    for (step, (time, people)) in steps.iter().zip(run.truth.iter().filter(|(_, p)| !p.is_empty())) {
        assert!((step.time - time).abs() < 1e-6);
        assert_eq!(step.people.len(), people.len());
        for ((p, robots), q) in step.people.iter().zip(people) {
            assert_eq!(p.id, q.id);
            assert!((p.x - q.x).abs() < 1e-4 && (p.y - q.y).abs() < 1e-4);
            assert_eq!(robots, &q.robots.iter().map(|&r| r as u32 + 1).collect::<Vec<_>>());
        }
    }
    // Scored against itself, the truth is perfect.
    let perfect: Vec<_> = steps
        .iter()
        .map(|s| cylindtrack::eval::fleet::FleetStep {
            tracks: s.people.iter().map(|(p, _)| p.clone()).collect(),
            ..s.clone()
        })
        .collect();
    let m = evaluate_fleet(&perfect, 0.5).unwrap();
    assert_eq!((m.idf1, m.mota, m.duplicated_steps), (100.0, 100.0, 0));
}

/// `bench fleet --tracks-dir` writes what it scored, and `eval --fleet` on
/// those files gives the bench's own figures, for every method: the file
/// format carries every position and time the metrics use.
#[test]
fn eval_fleet_scores_the_written_tracks_as_the_bench_did() {
    use cylindtrack::commands::bench::fleet::{CONDITIONS, FleetBenchArgs, METHODS, method_file, run};
    use cylindtrack::commands::eval::{EvalArgs, run as eval};
    let dir = tempfile::tempdir().unwrap();
    let args = FleetBenchArgs {
        scenarios: vec!["corridor".into()],
        seeds: vec![5],
        preset: "gated".into(),
        seconds: Some(12.0),
        figure: None,
        tracks_dir: Some(dir.path().to_owned()),
    };
    let rows = run(&args).unwrap();
    assert_eq!(rows.len(), CONDITIONS.len() * METHODS.len());
    for row in &rows {
        let scene = dir.path().join(format!("corridor-5-{}", row.condition));
        let mut e = EvalArgs::new(scene.join("fleet_gt.txt"), scene.join(method_file(&row.method)));
        e.fleet = true;
        e.json = true;
        let v: serde_json::Value = serde_json::from_str(&eval(&e).unwrap()).unwrap();
        let (at1, at05) = (&v["1"], &v["0.5"]);
        let close = |a: &serde_json::Value, b: f64| {
            (a.as_f64().unwrap_or(f64::NAN) - b).abs() < 1e-9 || (a.is_null() && b.is_nan())
        };
        assert!(close(&at1["idf1"], row.idf1_1m) && close(&at05["idf1"], row.idf1_05m), "{row:?} {v}");
        assert!(close(&at1["mota"], row.mota_1m) && close(&at1["hota"], row.hota), "{row:?} {v}");
        assert_eq!(at1["idsw"].as_u64().unwrap(), row.idsw, "{row:?}");
        assert_eq!(at1["handoffs"].as_u64().unwrap(), row.handoffs, "{row:?}");
        assert!(close(&at1["duplicates_percent"], row.duplicates_percent), "{row:?} {v}");
    }
    // Image-box options are refused in fleet mode, and fleet files are not image tracks.
    let scene = dir.path().join("corridor-5-noise");
    let mut e = EvalArgs::new(scene.join("fleet_gt.txt"), scene.join("fusion.txt"));
    e.fleet = true;
    e.width = Some(2048.0);
    assert!(eval(&e).unwrap_err().to_string().contains("--width"));
    e.width = None;
    e.distances = vec![-1.0];
    assert!(eval(&e).unwrap_err().to_string().contains("--distances"));
    std::fs::write(scene.join("bad.txt"), "0.1,1,2.0\n").unwrap();
    let mut e = EvalArgs::new(scene.join("fleet_gt.txt"), scene.join("bad.txt"));
    e.fleet = true;
    let message = eval(&e).unwrap_err().to_string();
    assert!(message.contains("bad.txt") && message.contains("columns"), "{message}");
}

/// `simulate --scenario warehouse` writes the multi-robot tree (a robot
/// folder each and the fleet ground truth); single-robot options are refused.
#[test]
fn simulate_writes_a_fleet_scene() {
    use cylindtrack::commands::simulate::{SimulateArgs, run};
    let dir = tempfile::tempdir().unwrap();
    let mut args = SimulateArgs::new("warehouse", 4);
    args.seconds = Some(3.0);
    let root = run(&args, dir.path()).unwrap();
    assert_eq!(root, dir.path().join("warehouse-4"));
    for robot in 1..=4 {
        assert!(root.join(format!("robot-{robot}/pose.txt")).is_file());
    }
    let text = std::fs::read_to_string(root.join("fleet_gt.txt")).unwrap();
    let rows = parse_points(&root.join("fleet_gt.txt"), &text).unwrap();
    assert!(rows.iter().all(|(t, _, _)| *t <= 3.0 + 1e-9) && rows.len() > 100, "{}", rows.len());
    args.frames = Some(10);
    assert!(run(&args, dir.path()).unwrap_err().to_string().contains("--frames"));
    let mut single = SimulateArgs::new("seam", 1);
    single.seconds = Some(3.0);
    assert!(run(&single, dir.path()).unwrap_err().to_string().contains("--seconds"));
}

/// With the detector's appearance embeddings (the simulator's stand-in for
/// a re-identification network) the fuser keeps people's ids over gaps in
/// sight that position alone loses, on the same walks; the baselines,
/// which ignore appearance, are unchanged by it.
#[test]
fn appearance_lifts_fleet_identity_on_the_same_walks() {
    use cylindtrack::commands::bench::fleet::APPEARANCE_NOISE;
    let base = FleetScenario { seconds: 30.0, ..FleetScenario::named("warehouse").unwrap() };
    let looks = FleetScenario { appearance_noise: Some(APPEARANCE_NOISE), ..base.clone() };
    let config = FleetConfig::default();
    let score = |scenario: &FleetScenario| {
        let run = simulate_fleet(scenario, 7).unwrap();
        let frames = tracked_frames(&run, "gated").unwrap();
        let fused = run_method(&run, &frames, &mut Fusion(FleetFuser::new(config.clone()).unwrap())).unwrap();
        let none = run_method(&run, &frames, &mut Baseline::no_fusion(config.feed_live_seconds)).unwrap();
        (evaluate_fleet(&fused, 1.0).unwrap(), evaluate_fleet(&none, 1.0).unwrap())
    };
    let ((plain, plain_none), (seen, seen_none)) = (score(&base), score(&looks));
    assert_eq!(plain_none, seen_none, "the walks and the session tracks are the same");
    assert!(seen.idf1 > plain.idf1 + 5.0, "IDF1 {} with appearance, {} without", seen.idf1, plain.idf1);
    assert!(seen.duplicates_percent < 3.0 && seen.handoffs_kept_percent > 90.0, "{seen:?}");
}
