//! The `track` command as a user runs it.

use std::path::Path;
use std::process::Command;

fn cylindtrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
}

/// Three people for 30 frames, one of them crossing the seam, with depth.
fn write_detections(path: &Path) {
    let mut text = String::new();
    for f in 1..=30 {
        for (p, (x0, v)) in [(100.0, 3.0), (900.0, -2.0), (1990.0, 5.0)].iter().enumerate() {
            let xc: f64 = (x0 + v * f as f64).rem_euclid(2048.0);
            text.push_str(&format!("{f},-1,{:.2},{},40,100,0.9,-1,-1,-1,{}\n", xc - 20.0, 150 + 40 * p, 3 + p));
        }
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn track_writes_mot_rows_and_keeps_the_seam_crosser() {
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("det.txt");
    let out = dir.path().join("tracks.txt");
    write_detections(&det);
    let status = cylindtrack()
        .args(["track", "--detections", det.to_str().unwrap(), "--width", "2048", "--height", "480"])
        .args(["--out", out.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 90, "3 tracks in each of 30 frames");
    assert!(rows.iter().all(|r| r.len() == 10 && r[7..] == ["-1", "-1", "-1"]));
    let ids: std::collections::BTreeSet<&str> = rows.iter().map(|r| r[1]).collect();
    assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec!["1", "2", "3"]);
    // the seam crosser's box goes past the right edge as one box at some point
    assert!(
        rows.iter().any(|r| r[2].parse::<f64>().unwrap() + r[4].parse::<f64>().unwrap() > 2048.0
            || r[2].parse::<f64>().unwrap() < 0.0)
    );

    // bytetrack on the same input loses the seam crosser's identity
    let status = cylindtrack()
        .args(["track", "--detections", det.to_str().unwrap(), "--width", "2048", "--height", "480"])
        .args(["--preset", "bytetrack", "--out", out.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&out).unwrap();
    let ids: std::collections::BTreeSet<&str> = text.lines().map(|l| l.split(',').nth(1).unwrap()).collect();
    assert!(ids.len() > 3);
}

#[test]
fn malformed_input_fails_with_file_and_line_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("det.txt");
    let out = dir.path().join("tracks.txt");
    std::fs::write(&det, "1,-1,10,10,20,40,0.9\n2,-1,10,10,-20,40,0.9\n").unwrap();
    let result = cylindtrack()
        .args(["track", "--detections", det.to_str().unwrap(), "--width", "2048", "--height", "480"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!result.status.success());
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(stderr.contains("det.txt:2") && stderr.contains("detections[0].w"), "{stderr}");
    assert_eq!(files_in(dir.path()), ["det.txt"], "no partial output, no temporary file");

    for args in [vec!["--preset", "nope"], vec!["--set", "lambda_q=1"], vec!["--set", "tau_low=0.9"]] {
        let result = cylindtrack()
            .args(["track", "--detections", det.to_str().unwrap(), "--width", "2048", "--height", "480"])
            .args(["--out", out.to_str().unwrap()])
            .args(&args)
            .output()
            .unwrap();
        assert_eq!(result.status.code(), Some(2), "{args:?}");
        assert!(String::from_utf8_lossy(&result.stderr).contains("configuration"), "{args:?}");
    }
}

#[test]
fn directory_mode_tracks_every_sequence_with_its_seqinfo_and_ego() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("mot");
    for seq in ["seq-a", "seq-b"] {
        std::fs::create_dir_all(root.join(seq).join("det")).unwrap();
        write_detections(&root.join(seq).join("det").join("det.txt"));
        std::fs::write(
            root.join(seq).join("seqinfo.ini"),
            "[Sequence]\nname=x\nimWidth=2048\nimHeight=480\nframeRate=30\nseqLength=35\n",
        )
        .unwrap();
    }
    std::fs::write(root.join("seq-b").join("ego.txt"), "1,0\n2,0.0\n").unwrap();
    let out = dir.path().join("out");
    let status = cylindtrack()
        .args(["track", "--detections", root.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success());
    for seq in ["seq-a", "seq-b"] {
        let text = std::fs::read_to_string(out.join(format!("{seq}.txt"))).unwrap();
        assert_eq!(text.lines().count(), 90);
    }
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

fn track(det: &Path, out: &Path) -> std::process::Output {
    cylindtrack()
        .args(["track", "--detections", det.to_str().unwrap(), "--width", "2048", "--height", "480"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap()
}

#[test]
fn a_file_with_frames_out_of_order_tracks_as_the_same_rows_in_order() {
    // `track` steps while it reads when frames come in order; a file whose
    // frames come back (here: every frame's rows split in two blocks, the
    // second half of the file repeating the frames) is grouped whole first.
    let dir = tempfile::tempdir().unwrap();
    let (ordered, shuffled) = (dir.path().join("ordered.txt"), dir.path().join("shuffled.txt"));
    write_detections(&ordered);
    let text = std::fs::read_to_string(&ordered).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let (mut first, mut second) = (String::new(), String::new());
    for frame in lines.chunks(3) {
        first.push_str(&format!("{}\n{}\n", frame[0], frame[1]));
        second.push_str(&format!("{}\n", frame[2]));
    }
    std::fs::write(&shuffled, first + &second).unwrap();
    let (a, b) = (dir.path().join("a.txt"), dir.path().join("b.txt"));
    assert!(track(&ordered, &a).status.success());
    assert!(track(&shuffled, &b).status.success());
    assert_eq!(std::fs::read_to_string(a).unwrap(), std::fs::read_to_string(b).unwrap());
}

#[test]
fn a_bad_line_late_in_a_file_is_the_error_even_after_frames_were_tracked() {
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("det.txt");
    write_detections(&det);
    let mut text = std::fs::read_to_string(&det).unwrap();
    text.push_str("31,-1,10,10,40,oops,0.9\n");
    std::fs::write(&det, text).unwrap();
    let out = dir.path().join("tracks.txt");
    let run = track(&det, &out);
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("det.txt:91") && err.contains("h"), "{err}");
    assert_eq!(files_in(dir.path()), ["det.txt"], "nothing is written, no temporary file is left");
}

/// The `--timings` line on stderr: the four parts, each a duration, the
/// parts inside the whole, and the same rows as a run without it (file and
/// directory mode).
#[test]
fn timings_say_where_the_time_went_and_change_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("det.txt");
    write_detections(&det);
    let plain = dir.path().join("plain.txt");
    assert!(track(&det, &plain).status.success());

    let timed = dir.path().join("timed.txt");
    let run = cylindtrack()
        .args(["track", "--detections", det.to_str().unwrap(), "--width", "2048", "--height", "480"])
        .args(["--timings", "--out", timed.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(run.status.success());
    assert_eq!(std::fs::read(&timed).unwrap(), std::fs::read(&plain).unwrap());
    let parts = timings_line(&run.stderr);
    let [read, tracking, finishing, total] =
        ["read_seconds", "tracking_seconds", "finishing_seconds", "total_seconds"].map(|k| parts[k].as_f64().unwrap());
    for part in [read, tracking, finishing, total] {
        assert!(part.is_finite() && part >= 0.0, "{parts}");
    }
    assert!(tracking > 0.0, "30 frames were stepped: {parts}");
    assert!(read + tracking + finishing <= total, "the parts are disjoint pieces of the whole: {parts}");

    // Directory mode: the sequences' steps summed.
    let root = dir.path().join("mot");
    std::fs::create_dir_all(root.join("seq").join("det")).unwrap();
    std::fs::copy(&det, root.join("seq").join("det").join("det.txt")).unwrap();
    std::fs::write(root.join("seq").join("seqinfo.ini"), "[Sequence]\nimWidth=2048\nimHeight=480\nframeRate=30\n")
        .unwrap();
    let out = dir.path().join("out");
    let run = cylindtrack()
        .args(["track", "--timings", "--detections", root.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(run.status.success());
    assert_eq!(std::fs::read(out.join("seq.txt")).unwrap(), std::fs::read(&plain).unwrap());
    let parts = timings_line(&run.stderr);
    assert!(parts["tracking_seconds"].as_f64().unwrap() > 0.0);
    assert!(parts["tracking_seconds"].as_f64().unwrap() <= parts["total_seconds"].as_f64().unwrap());
}

fn timings_line(stderr: &[u8]) -> serde_json::Value {
    let stderr = String::from_utf8_lossy(stderr);
    let line = stderr.lines().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no JSON line in {stderr:?}"));
    serde_json::from_str(line).unwrap()
}
