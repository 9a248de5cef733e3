//! `cylindtrack simulate` as a user runs it: the MOTChallenge tree it
//! writes, read back with the project's own readers, and the same bytes
//! for the same seed.

use cylindtrack::commands::simulate::SimulateArgs;
use cylindtrack::geometry::ErpFrame;
use std::path::Path;
use std::process::Command;

fn cylindtrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
}

fn simulate(out: &Path, scenario: &str, seed: u64, extra: &[&str]) {
    let status = cylindtrack()
        .args(["simulate", "--scenario", scenario, "--seed", &seed.to_string(), "--out", out.to_str().unwrap()])
        .args(extra)
        .status()
        .unwrap();
    assert!(status.success());
}

/// Every file under `dir`, relative path and bytes, sorted.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(dir).unwrap().display().to_string(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes_frames_included_and_another_seed_differs() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    simulate(&a, "mixed", 4, &["--frames", "3", "--render"]);
    simulate(&b, "mixed", 4, &["--frames", "3", "--render"]);
    simulate(&c, "mixed", 5, &["--frames", "3", "--render"]);
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    let names: Vec<&str> = fa.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "mixed-4/det/det.txt",
            "mixed-4/ego.txt",
            "mixed-4/gt/gt.txt",
            "mixed-4/gt/range.txt",
            "mixed-4/img1/000001.jpg",
            "mixed-4/img1/000002.jpg",
            "mixed-4/img1/000003.jpg",
            "mixed-4/seqinfo.ini"
        ]
    );
    assert!(fa == fb, "same seed, same files");
    let detections = |f: &[(String, Vec<u8>)]| f.iter().find(|(n, _)| n.ends_with("det.txt")).unwrap().1.clone();
    assert_ne!(detections(&fa), detections(&fc), "another seed, other detections");
}

#[test]
fn the_tree_reads_back_with_the_projects_readers_as_it_was_simulated() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), "turning", 2, &["--frames", "60"]);
    let seq_dir = dir.path().join("turning-2");
    let info = cylindtrack::io::read_seqinfo(&seq_dir.join("seqinfo.ini")).unwrap();
    assert_eq!((info.width, info.height, info.fps, info.length), (2048.0, 480.0, 30.0, Some(60)));
    assert_eq!(info.name, "turning-2");

    let mut args = SimulateArgs::new("turning", 2);
    args.frames = Some(60);
    let sequence = args.sequence().unwrap();
    let frame = ErpFrame::new(2048.0, 480.0).unwrap();

    let det_text = std::fs::read_to_string(seq_dir.join("det").join("det.txt")).unwrap();
    assert!(det_text.lines().all(|l| l.split(',').count() == 11), "11 columns, depth last");
    let dets = cylindtrack::io::read_detections(&seq_dir.join("det").join("det.txt"), &frame).unwrap();
    for (k, f) in sequence.frames.iter().enumerate() {
        let read = dets.get(&(k as u64 + 1)).cloned().unwrap_or_default();
        let simulated: Vec<_> = f.detections.iter().map(|d| d.detection.clone()).collect();
        assert_eq!(read, simulated, "frame {}", k + 1);
    }

    let gt = cylindtrack::eval::mot::read_gt(&seq_dir.join("gt").join("gt.txt")).unwrap();
    let expected = sequence.gt_rows();
    assert_eq!(gt.len(), expected.len());
    for (r, e) in gt.iter().zip(&expected) {
        assert_eq!(
            (r.frame, r.id, r.bbox, r.conf, r.class, r.visibility),
            (e.frame, e.id, e.bbox, 1.0, Some(1.0), e.visibility)
        );
        assert!(r.visibility.is_some_and(|v| (0.0..=1.0).contains(&v)));
    }
    assert!(gt.iter().any(|r| r.bbox.x < 0.0 || r.bbox.x + r.bbox.w > 2048.0), "someone on the seam");

    // the true depth of every GT row, in the same order, to 1 mm
    let ranges = std::fs::read_to_string(seq_dir.join("gt").join("range.txt")).unwrap();
    let simulated: Vec<(u64, u64, f64)> =
        sequence.frames.iter().flat_map(|f| f.gt.iter().map(move |g| (f.index, g.id, g.range))).collect();
    assert_eq!(ranges.lines().count(), simulated.len());
    for (line, (frame, id, range)) in ranges.lines().zip(simulated) {
        let v: Vec<&str> = line.split(',').collect();
        assert_eq!((v[0].parse::<u64>().unwrap(), v[1].parse::<u64>().unwrap()), (frame, id), "{line}");
        assert!((v[2].parse::<f64>().unwrap() - range).abs() <= 5e-4, "{line} vs {range}");
    }

    let ego = cylindtrack::io::read_ego(&seq_dir.join("ego.txt")).unwrap();
    assert_eq!(ego.len(), 60);
    for f in &sequence.frames {
        assert_eq!(ego[&f.index], f.ego_yaw);
    }
    assert!(ego.values().any(|&y| y.abs() > 0.01), "the robot turns in this scenario");
}

#[test]
fn unknown_scenarios_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = cylindtrack()
        .args(["simulate", "--scenario", "beach", "--out", dir.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("beach") && err.contains("seam, crowd, turning, mixed"), "{err}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "nothing written");
}

/// Directory mode on several cores writes what one core writes: `track`'s
/// files byte for byte, `eval`'s report line for line.
#[test]
fn directory_mode_answers_the_same_on_any_number_of_cores() {
    let dir = tempfile::tempdir().unwrap();
    let tree = dir.path().join("tree");
    for (scenario, seed) in [("seam", 1), ("crowd", 2), ("turning", 3)] {
        simulate(&tree, scenario, seed, &["--frames", "60"]);
    }
    let mut written = Vec::new();
    for threads in ["1", "3"] {
        let out = dir.path().join(format!("tracks-{threads}"));
        let status = cylindtrack()
            .args(["track", "--threads", threads, "--detections"])
            .arg(&tree)
            .arg("--out")
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success());
        let report = cylindtrack()
            .args(["eval", "--json", "--threads", threads, "--gt"])
            .arg(&tree)
            .arg("--tracks")
            .arg(&out)
            .output()
            .unwrap();
        assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
        written.push((files(&out), report.stdout));
    }
    assert_eq!(written[0].0.len(), 3, "one file per sequence");
    assert_eq!(written[0], written[1]);
}

/// The degraded-sensor suite as a user asks for it: `simulate --render
/// --degrade` writes the faulty camera's frames (a dropped one has no file)
/// and what was done to each, the same for the same seed; `--degrade` is
/// refused without `--render`, for a fleet scene and with a wrong name;
/// `render --degradations` draws a frame of each condition.
#[test]
fn simulate_writes_degraded_frames_and_render_shows_each_condition() {
    let dir = tempfile::tempdir().unwrap();
    // A quarter-size frame keeps the debug build's renders quick.
    let small = ["--frames", "20", "--width", "512", "--height", "120", "--render"];
    let args = [&small[..], &["--degrade", "all", "--degrade-seed", "3"]].concat();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    simulate(&a, "turning", 2, &args);
    simulate(&b, "turning", 2, &args);
    assert_eq!(files(&a), files(&b), "same seeds, same bytes");
    let listed = std::fs::read_to_string(a.join("turning-2/degradations.txt")).unwrap();
    assert_eq!(listed.lines().count(), 21, "a header and one line a frame");
    for line in listed.lines().skip(1) {
        let cells: Vec<&str> = line.split(',').collect();
        let image = a.join(format!("turning-2/img1/{:06}.jpg", cells[0].parse::<u64>().unwrap()));
        assert_eq!(image.exists(), cells[1] == "0", "{line}");
        let quality: u8 = cells[5].parse().unwrap();
        assert!((30..=60).contains(&quality), "{line}");
    }
    let clean = dir.path().join("clean");
    simulate(&clean, "turning", 2, &small);
    let first = |root: &Path| std::fs::read(root.join("turning-2/img1/000001.jpg")).unwrap();
    assert_ne!(first(&a), first(&clean), "the faults changed the frames");
    assert!(!clean.join("turning-2/degradations.txt").exists());

    for (extra, named) in [(&["--degrade", "blur"][..], "--render"), (&["--render", "--degrade", "fog"][..], "\"fog\"")]
    {
        let out = cylindtrack()
            .args([
                "simulate",
                "--scenario",
                "turning",
                "--frames",
                "5",
                "--out",
                dir.path().join("x").to_str().unwrap(),
            ])
            .args(extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("--degrade") && err.contains(named), "{err}");
    }
    let out = cylindtrack()
        .args([
            "simulate",
            "--scenario",
            "corridor",
            "--degrade",
            "blur",
            "--out",
            dir.path().join("y").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--degrade") && err.contains("corridor"), "{err}");

    let pictures = dir.path().join("pictures");
    let status = cylindtrack()
        .args(["render", "--scenario", "turning", "--seed", "2", "--presets", "gated", "--degradations"])
        .args(["--frame", "40", "--out", pictures.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    let clean_frame = image::open(pictures.join("frame-40.png")).unwrap();
    for name in ["blur", "noise", "flicker", "jpeg", "occlusion", "drop", "all"] {
        let img = image::open(pictures.join(format!("degraded-{name}.png"))).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (2048, 480), "{name}");
        if name == "drop" {
            assert!(img.pixels().all(|p| p.0 == [0, 0, 0]), "a dropped frame is drawn black");
        }
    }
    assert!(clean_frame.width() == 2048);
    let err = cylindtrack()
        .args(["render", "--sequence", a.join("turning-2").to_str().unwrap(), "--degradations"])
        .args(["--out", pictures.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!err.status.success() && String::from_utf8_lossy(&err.stderr).contains("--scenario"));
}
