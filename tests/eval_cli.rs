//! `cylindtrack eval` as a user runs it: file and directory modes, the
//! table and the JSON, the options, and every error a user can cause
//! (missing file, malformed line, duplicate (frame, id), sequence without a
//! tracker file), each with a clear message and a non-zero exit.

use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;
use std::process::{Command, Output};

const KEYS: [&str; 18] = [
    "HOTA", "DetA", "AssA", "LocA", "DetRe", "DetPr", "AssRe", "AssPr", "MOTA", "MOTP", "IDF1", "IDP", "IDR", "IDSW",
    "MT", "ML", "Frag", "BCIC",
];
const COUNTS: [&str; 4] = ["IDSW", "MT", "ML", "Frag"];

fn eval(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack")).arg("eval").args(args).output().unwrap()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn fails_with(out: &Output, needles: &[&str]) {
    assert!(!out.status.success(), "expected a failure, got {}", String::from_utf8_lossy(&out.stdout));
    let err = String::from_utf8_lossy(&out.stderr);
    for n in needles {
        assert!(err.contains(n), "stderr {err:?} lacks {n:?}");
    }
}

/// Top-level member names in the order printed (serde_json's map sorts).
fn member_order(json: &str) -> Vec<String> {
    json.lines().filter_map(|l| l.strip_prefix("  \"")).map(|l| l[..l.find('"').unwrap()].to_string()).collect()
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// One target walking right across the seam of a 1000 px panorama (centre
/// 900 + 10 f, reduced mod W), and a tracker that follows it with id 3 but
/// reports the box unwrapped (centre past W) after the crossing.
fn seam_files(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let (mut gt, mut tr) = (String::new(), String::new());
    for f in 1..=20u64 {
        let c = 900.0 + 10.0 * f as f64;
        let _ = writeln!(gt, "{f},1,{},50,40,80,1,1,1", c.rem_euclid(1000.0) - 20.0);
        let _ = writeln!(tr, "{f},3,{},50,40,80,0.9,-1,-1,-1", c - 20.0);
    }
    let (g, t) = (dir.join("gt.txt"), dir.join("tracks.txt"));
    write(&g, &gt);
    write(&t, &tr);
    (g, t)
}

#[test]
fn file_mode_prints_a_table_with_the_combined_row() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, tr) = seam_files(dir.path());
    let out = ok(&eval(&["--gt", p(&gt), "--tracks", p(&tr), "--width", "1000", "--height", "200"]));
    let lines: Vec<&str> = out.lines().collect();
    assert!(lines[0].starts_with("Sequence") && KEYS.iter().all(|k| lines[0].contains(k)), "{out}");
    assert!(lines[1].starts_with("tracks "), "named after the tracker file: {out}");
    assert!(lines[2].starts_with("COMBINED "), "{out}");
}

#[test]
fn json_has_every_key_with_percentages_and_integer_counts() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, tr) = seam_files(dir.path());
    let out = ok(&eval(&["--gt", p(&gt), "--tracks", p(&tr), "--width", "1000", "--height", "200", "--json"]));
    let v: Value = serde_json::from_str(&out).unwrap();
    let obj = v.as_object().unwrap();
    assert_eq!(obj.len(), 2);
    assert_eq!(member_order(&out), vec!["tracks", "COMBINED"]);
    for row in obj.values() {
        for k in KEYS {
            assert!(row.get(k).is_some(), "{k} missing in {row}");
        }
        for k in COUNTS {
            assert!(row[k].is_u64(), "{k} = {} is not an integer", row[k]);
        }
        for k in ["HOTA", "DetA", "MOTA", "IDF1", "BCIC"] {
            let x = row[k].as_f64().unwrap();
            assert!((-100.0..=100.0).contains(&x), "{k} = {x}");
        }
    }
    // Planar IoU: after the crossing the unwrapped predictions miss.
    let planar = &v["COMBINED"];
    assert_eq!(planar["BCIC_events"], 1);
    assert_eq!(planar["CLR_TP"], 9);
    assert_eq!(planar["BCIC"].as_f64().unwrap(), 100.0 * 9.0 / 20.0, "window 1..=20, frames 1..=9 matched");

    // Wrap-aware: the same predictions match everywhere.
    let out = ok(&eval(&[
        "--gt",
        p(&gt),
        "--tracks",
        p(&tr),
        "--width",
        "1000",
        "--height",
        "200",
        "--json",
        "--wrap-aware",
    ]));
    let wrap: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(wrap["COMBINED"]["CLR_TP"], 20);
    assert!((wrap["COMBINED"]["HOTA"].as_f64().unwrap() - 100.0).abs() < 1e-6);
    assert!((wrap["COMBINED"]["BCIC"].as_f64().unwrap() - 100.0).abs() < 1e-9);

    // A shorter window, and the sweep.
    let out = ok(&eval(&[
        "--gt",
        p(&gt),
        "--tracks",
        p(&tr),
        "--width",
        "1000",
        "--height",
        "200",
        "--json",
        "--bcic-delta",
        "2",
        "--bcic-sweep",
    ]));
    let v: Value = serde_json::from_str(&out).unwrap();
    // The crossing is at frame 10: window 8..=12, frames 8 and 9 matched.
    assert_eq!(v["COMBINED"]["BCIC"].as_f64().unwrap(), 40.0);
    let sweep = v["COMBINED"]["BCIC_sweep"].as_object().unwrap();
    assert_eq!(sweep.len(), 7);
    assert!(out.contains(r#""BCIC_sweep": {"5": "#), "{out}");
    assert_eq!(sweep["5"].as_f64().unwrap(), 100.0 * 5.0 / 11.0);
}

#[test]
fn bcic_is_null_without_crossings() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    write(&gt, "1,1,10,10,20,20,1,1,1\n2,1,12,10,20,20,1,1,1\n");
    let out = ok(&eval(&["--gt", p(&gt), "--tracks", p(&gt), "--width", "100", "--height", "100", "--json"]));
    let v: Value = serde_json::from_str(&out).unwrap();
    assert!(v["COMBINED"]["BCIC"].is_null());
    assert_eq!(v["COMBINED"]["BCIC_events"], 0);
    assert_eq!(v["COMBINED"]["HOTA"].as_f64().unwrap(), 100.0);
    let table = ok(&eval(&["--gt", p(&gt), "--tracks", p(&gt), "--width", "100", "--height", "100"]));
    assert!(table.lines().nth(1).unwrap().contains(" - "), "{table}");
}

fn tree(dir: &Path, seqs: &[&str]) -> (std::path::PathBuf, std::path::PathBuf) {
    let (gt, tracks) = (dir.join("gt"), dir.join("tracks"));
    for s in seqs {
        write(&gt.join(s).join("gt").join("gt.txt"), "1,1,10,10,20,20,1,1,1\n2,1,12,10,20,20,1,1,1\n");
        write(
            &gt.join(s).join("seqinfo.ini"),
            "[Sequence]\nname=x\nframeRate=30\nseqLength=3\nimWidth=100\nimHeight=100\n",
        );
        write(&tracks.join(format!("{s}.txt")), "1,7,10,10,20,20,1,-1,-1,-1\n3,7,12,10,20,20,1,-1,-1,-1\n");
    }
    (gt, tracks)
}

#[test]
fn directory_mode_reports_each_sequence_then_combined() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, tracks) = tree(dir.path(), &["b-seq", "a-seq"]);
    // A stray tracker file without GT is ignored.
    write(&tracks.join("other.txt"), "1,1,1,1,1,1\n");
    let out = ok(&eval(&["--gt", p(&gt), "--tracks", p(&tracks), "--json"]));
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v.as_object().unwrap().len(), 3);
    assert_eq!(member_order(&out), vec!["a-seq", "b-seq", "COMBINED"]);
    // Frame 2 missed, frame 3 a false positive (seqLength 3).
    assert_eq!(v["a-seq"]["CLR_TP"], 1);
    assert_eq!(v["COMBINED"]["CLR_FN"], 2);
    assert_eq!(v["COMBINED"]["CLR_FP"], 2);
    let table = ok(&eval(&["--gt", p(&gt), "--tracks", p(&tracks)]));
    let names: Vec<&str> = table.lines().skip(1).map(|l| l.split_whitespace().next().unwrap()).collect();
    assert_eq!(names, vec!["a-seq", "b-seq", "COMBINED"]);
}

#[test]
fn errors_name_what_is_wrong_and_exit_non_zero() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = d.join("good.txt");
    write(&good, "1,1,10,10,20,20,1,1,1\n");
    let size = ["--width", "100", "--height", "100"];
    let run = |gt: &Path, tr: &Path, extra: &[&str]| {
        let mut args = vec!["--gt", p(gt), "--tracks", p(tr)];
        args.extend_from_slice(extra);
        eval(&args)
    };

    // A missing file.
    fails_with(&run(&d.join("nope.txt"), &good, &size), &["nope.txt"]);
    fails_with(&run(&good, &d.join("gone.txt"), &size), &["gone.txt"]);
    // A malformed line, file and line named.
    let bad = d.join("bad.txt");
    write(&bad, "1,1,10,10,20,20,1,-1,-1,-1\n2,1,10,ten,20,20,1,-1,-1,-1\n");
    fails_with(&run(&good, &bad, &size), &["bad.txt:2:", "y \"ten\" is not a number"]);
    write(&bad, "1,1,10,10\n");
    fails_with(&run(&bad, &good, &size), &["bad.txt:1:", "7 to 10"]);
    // Duplicate (frame, id) in the tracker file.
    let dup = d.join("dup.txt");
    write(&dup, "1,4,10,10,20,20,1,-1,-1,-1\n2,4,10,10,20,20,1,-1,-1,-1\n1,4,30,10,20,20,1,-1,-1,-1\n");
    fails_with(&run(&good, &dup, &size), &["dup.txt:3:", "frame 1 has id 4 twice (first on line 1)"]);
    // File mode needs the frame size.
    fails_with(&run(&good, &good, &[]), &["--width/--height"]);
    // --preproc takes a benchmark name.
    fails_with(&run(&good, &good, &["--width", "100", "--height", "100", "--preproc", "mot99"]), &["mot99"]);

    // A sequence in the GT tree without a tracker file.
    let (gt, tracks) = tree(&d.join("t"), &["s1", "s2", "s3"]);
    std::fs::remove_file(tracks.join("s2.txt")).unwrap();
    fails_with(&run(&gt, &tracks, &[]), &["no tracker file for sequence(s) s2"]);
    // Directory mode reads the size from seqinfo.ini.
    write(&tracks.join("s2.txt"), "");
    fails_with(&run(&gt, &tracks, &size), &["--width", "seqinfo.ini"]);
    assert!(run(&gt, &tracks, &[]).status.success());
    // Frames beyond seqLength.
    write(&tracks.join("s2.txt"), "9,1,1,1,1,1\n");
    fails_with(&run(&gt, &tracks, &[]), &["s2.txt:1:", "past the sequence length 3"]);
}

#[test]
fn preproc_flag_accepts_a_benchmark_or_none() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    // A static person (class 7) with a prediction on it: removed, not an FP.
    write(&gt, "1,1,10,10,20,20,1,1,1\n1,2,60,10,20,20,1,7,1\n");
    let tr = dir.path().join("tr.txt");
    write(&tr, "1,1,10,10,20,20,1,-1,-1,-1\n1,2,60,10,20,20,1,-1,-1,-1\n");
    let base = ["--gt", p(&gt), "--tracks", p(&tr), "--width", "100", "--height", "100", "--json"];
    let fp = |extra: &[&str]| {
        let mut args = base.to_vec();
        args.extend_from_slice(extra);
        let v: Value = serde_json::from_str(&ok(&eval(&args))).unwrap();
        (v["COMBINED"]["CLR_TP"].as_u64().unwrap(), v["COMBINED"]["CLR_FP"].as_u64().unwrap())
    };
    assert_eq!(fp(&[]), (2, 0), "without preprocessing every GT row is a target");
    assert_eq!(fp(&["--preproc"]), (1, 0));
    assert_eq!(fp(&["--preproc", "mot20"]), (1, 0));
}

#[test]
fn wrap_aware_equals_planar_away_from_the_seam() {
    let dir = tempfile::tempdir().unwrap();
    let (mut gt, mut tr) = (String::new(), String::new());
    for f in 1..=40u64 {
        for id in 1..=6u64 {
            let x = 200.0 + 90.0 * id as f64 + 2.5 * f as f64;
            let _ = writeln!(gt, "{f},{id},{x},{},30,60,1,1,1", 20.0 + 7.0 * id as f64);
            let wobble = ((f * id) % 7) as f64 - 3.0;
            let tid = if f > 25 && id == 2 { 9 } else { id };
            let _ = writeln!(tr, "{f},{tid},{},{},31,59,1,-1,-1,-1", x + wobble, 20.0 + 7.0 * id as f64 + wobble);
        }
    }
    let (g, t) = (dir.path().join("gt.txt"), dir.path().join("tr.txt"));
    write(&g, &gt);
    write(&t, &tr);
    let run = |extra: &[&str]| {
        let mut args = vec!["--gt", p(&g), "--tracks", p(&t), "--width", "1200", "--height", "200", "--json"];
        args.extend_from_slice(extra);
        serde_json::from_str::<Value>(&ok(&eval(&args))).unwrap()
    };
    let (planar, wrap) = (run(&[]), run(&["--wrap-aware"]));
    for k in KEYS.iter().filter(|k| **k != "BCIC") {
        let (a, b) = (planar["COMBINED"][k].as_f64().unwrap(), wrap["COMBINED"][k].as_f64().unwrap());
        assert!((a - b).abs() <= 1e-9 * a.abs().max(1.0), "{k}: planar {a}, wrap-aware {b}");
    }
    assert_eq!(planar["COMBINED"]["IDSW"], 1);
}
