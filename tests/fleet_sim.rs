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
