//! Whole-tracker behaviour: the seam, the equivalence with the planar filter
//! away from it, ByteTrack's lifecycle rules, snapshots and bad input.

use cylindtrack_core::Error;
use cylindtrack_core::geometry::{BBox, ErpFrame, Overlap};
use cylindtrack_core::tracker::{Detection, MotionModel, Preset, StepOutput, Tracker, TrackerConfig};
use proptest::prelude::*;

const W: f64 = 2048.0;
const H: f64 = 480.0;

fn frame() -> ErpFrame {
    ErpFrame::new(W, H).unwrap()
}

fn tracker(config: TrackerConfig) -> Tracker {
    Tracker::new(config, frame(), 30.0).unwrap()
}

fn det(x: f64, y: f64, w: f64, h: f64, score: f64) -> Detection {
    Detection::new(BBox::new(x, y, w, h), score)
}

/// A person walking right at `speed` px/frame, reported with its centre in
/// [0, W): across the seam its box jumps from the right edge to the left.
fn seam_walker(frames: u64, speed: f64) -> Vec<Vec<Detection>> {
    (0..frames)
        .map(|f| {
            let xc = (W - 150.0 + speed * f as f64).rem_euclid(W);
            vec![det(xc - 20.0, 200.0, 40.0, 100.0, 0.9).with_depth(4.0)]
        })
        .collect()
}

fn run(t: &mut Tracker, frames: &[Vec<Detection>]) -> Vec<StepOutput> {
    frames.iter().enumerate().map(|(i, d)| t.step(i as u64 + 1, d, None).unwrap()).collect()
}

fn ids(out: &[StepOutput]) -> std::collections::BTreeSet<u64> {
    out.iter().flat_map(|s| s.tracks.iter().map(|t| t.id)).collect()
}

#[test]
fn seam_crossing_keeps_one_id_and_a_continuous_theta_in_cylindtrack() {
    let input = seam_walker(60, 8.0);
    let mut t = tracker(Preset::Cylindtrack.config());
    let mut previous_theta: Option<f64> = None;
    for (i, dets) in input.iter().enumerate() {
        let out = t.step(i as u64 + 1, dets, None).unwrap();
        assert_eq!(out.tracks.len(), 1, "frame {}", i + 1);
        assert_eq!(out.tracks[0].id, 1);
        let theta = t.tracks().next().unwrap().motion.mean[0];
        if let Some(p) = previous_theta {
            let step = theta - p;
            assert!(step > 0.0 && step < 0.05, "unwrapped theta jumps by {step} at frame {}", i + 1);
        }
        previous_theta = Some(theta);
    }
    // it went all the way across: the unwrapped angle passed +pi
    assert!(previous_theta.unwrap() > std::f64::consts::PI);
}

#[test]
fn seam_crossing_breaks_the_planar_bytetrack_preset() {
    let out = run(&mut tracker(Preset::Bytetrack.config()), &seam_walker(60, 8.0));
    assert!(ids(&out).len() >= 2, "planar tracking must lose the identity at the seam: {:?}", ids(&out));
}

#[test]
fn split_seam_box_is_matched_to_its_track_under_hpv_only() {
    // A person standing on the seam, first seen whole (box hanging off the
    // left edge), then reported as its right-edge piece only.
    let whole = vec![det(-20.0, 200.0, 40.0, 100.0, 0.9)];
    let right_piece = vec![det(W - 20.0, 200.0, 20.0, 100.0, 0.9)];
    for (preset, same_id) in [(Preset::Cylindtrack, true), (Preset::Bytetrack, false)] {
        let mut t = tracker(preset.config());
        let first = t.step(1, &whole, None).unwrap();
        let second = t.step(2, &right_piece, None).unwrap();
        let continued = second.tracks.iter().any(|tr| tr.id == first.tracks[0].id);
        assert_eq!(continued, same_id, "{preset:?}");
    }
}

/// Objects that stay far from the seam, moving and overlapping.
fn inner_scene(frames: u64) -> Vec<Vec<Detection>> {
    (0..frames)
        .map(|f| {
            let f = f as f64;
            let mut dets = Vec::new();
            for k in 0..12 {
                let k = k as f64;
                if (f as u64 + k as u64) % 11 == 3 {
                    continue; // missed detections make tracks Lost and re-found
                }
                let x = 500.0 + 80.0 * k + (1.5 + 0.2 * k) * f * if k % 2.0 == 0.0 { 1.0 } else { -1.0 } * 0.5;
                let y = 100.0 + 10.0 * k + 0.3 * f;
                let jitter = ((f * 7.0 + k * 13.0).sin()) * 1.5;
                let score = 0.3 + 0.65 * ((f * 3.0 + k).cos() * 0.5 + 0.5);
                dets.push(det(x + jitter, y - jitter, 40.0 + 2.0 * k, 90.0 + jitter, score));
            }
            dets
        })
        .collect()
}

#[test]
fn cylindrical_equals_planar_away_from_the_seam() {
    let cylindrical = TrackerConfig { lambda_z: 0.0, lambda_theta: 0.0, ..Preset::Cylindtrack.config() };
    let planar = TrackerConfig { motion: MotionModel::Planar, overlap: Overlap::Img, ..cylindrical.clone() };
    let input = inner_scene(300);
    let a = run(&mut tracker(cylindrical), &input);
    let b = run(&mut tracker(planar), &input);
    let mut compared = 0;
    for (fa, fb) in a.iter().zip(&b) {
        assert_eq!(fa.tracks.len(), fb.tracks.len(), "frame {}", fa.frame);
        for (ta, tb) in fa.tracks.iter().zip(&fb.tracks) {
            assert_eq!(ta.id, tb.id, "frame {}", fa.frame);
            for (va, vb) in
                [(ta.bbox.x, tb.bbox.x), (ta.bbox.y, tb.bbox.y), (ta.bbox.w, tb.bbox.w), (ta.bbox.h, tb.bbox.h)]
            {
                assert!((va - vb).abs() <= 1e-6 * va.abs().max(1.0), "frame {}: {va} vs {vb}", fa.frame);
            }
            compared += 1;
        }
        assert_eq!(fa.removed, fb.removed);
    }
    assert!(compared > 2000, "the scene must exercise the tracker ({compared} boxes)");
}

#[test]
fn ids_start_at_one_per_stream_and_first_frame_tracks_are_confirmed_at_once() {
    let mut a = tracker(Preset::Cylindtrack.config());
    let mut b = tracker(Preset::Cylindtrack.config());
    let dets = vec![det(100.0, 100.0, 40.0, 80.0, 0.9), det(600.0, 100.0, 40.0, 80.0, 0.9)];
    let out_a = a.step(5, &dets, None).unwrap();
    let out_b = b.step(1, &dets, None).unwrap();
    assert_eq!(out_a.tracks.iter().map(|t| t.id).collect::<Vec<_>>(), vec![1, 2]);
    assert_eq!(out_b.tracks.iter().map(|t| t.id).collect::<Vec<_>>(), vec![1, 2]);
    // A track born later waits for one confirming match.
    let mut more = dets.clone();
    more.push(det(1200.0, 100.0, 40.0, 80.0, 0.9));
    let second = a.step(6, &more, None).unwrap();
    assert_eq!(second.tracks.len(), 2, "the new track is not output before it is confirmed");
    let third = a.step(7, &more, None).unwrap();
    assert_eq!(third.tracks.iter().map(|t| t.id).collect::<Vec<_>>(), vec![1, 2, 3]);
}

#[test]
fn unconfirmed_tracks_use_ids_up_and_output_ids_skip() {
    let mut t = tracker(Preset::Cylindtrack.config());
    t.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    // A one-frame flash gets ID 2 and is removed unconfirmed next frame.
    t.step(2, &[det(100.0, 100.0, 40.0, 80.0, 0.9), det(900.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    let out = t.step(3, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    assert!(out.removed.is_empty(), "never-output tracks are not reported removed");
    t.step(4, &[det(100.0, 100.0, 40.0, 80.0, 0.9), det(1500.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    let out = t.step(5, &[det(100.0, 100.0, 40.0, 80.0, 0.9), det(1500.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    assert_eq!(out.tracks.iter().map(|t| t.id).collect::<Vec<_>>(), vec![1, 3]);
}

#[test]
fn score_split_and_new_track_threshold() {
    let mut t = tracker(Preset::Cylindtrack.config());
    // 0.55 is high but below tau_new = 0.6: it starts no track.
    let out = t.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.55), det(700.0, 100.0, 40.0, 80.0, 0.6)], None).unwrap();
    assert_eq!(out.tracks.len(), 1);
    // A low detection (0.1 < s < 0.5) keeps the track alive in the second stage.
    let out = t.step(2, &[det(701.0, 100.0, 40.0, 80.0, 0.3)], None).unwrap();
    assert_eq!(out.tracks.len(), 1);
    assert_eq!(out.tracks[0].score, 0.3);
    // s == tau_h is high here (docs/method.md §6), but dropped under the original rule.
    let mut strict = tracker(TrackerConfig { strict_high_threshold: true, ..Preset::Bytetrack.config() });
    strict.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    let out = strict.step(2, &[det(300.0, 100.0, 40.0, 80.0, 0.5)], None).unwrap();
    assert!(out.tracks.is_empty(), "0.5 is neither high nor low under strict splitting");
    let mut inclusive = tracker(Preset::Bytetrack.config());
    inclusive.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    // Far from the track, so it is leftover high, but below tau_new: no track either.
    let out = inclusive.step(2, &[det(101.0, 100.0, 40.0, 80.0, 0.5)], None).unwrap();
    assert_eq!(out.tracks.len(), 1, "0.5 is high and matches in the first stage");
}

#[test]
fn lost_tracks_expire_after_the_buffer_and_are_reported_removed_once() {
    let config = Preset::Cylindtrack.config();
    let buffer = config.lost_buffer(30.0);
    let mut t = tracker(config);
    t.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    let mut removed_at = Vec::new();
    for f in 2..(buffer + 10) {
        let out = t.step(f, &[], None).unwrap();
        assert!(out.tracks.is_empty(), "a Lost track is not output");
        if !out.removed.is_empty() {
            assert_eq!(out.removed, vec![1]);
            removed_at.push(f);
        }
    }
    // Last matched at frame 1; marked removed when frame - 1 > buffer, and it
    // leaves the lost list one frame later (ByteTrack's list algebra).
    assert_eq!(removed_at, vec![buffer + 3]);
    assert_eq!(t.tracks().count(), 0);
}

#[test]
fn a_lost_track_is_refound_by_the_first_stage() {
    let mut t = tracker(Preset::Cylindtrack.config());
    t.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    for f in 2..10 {
        t.step(f, &[], None).unwrap();
    }
    let out = t.step(10, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    assert_eq!(out.tracks.iter().map(|t| t.id).collect::<Vec<_>>(), vec![1]);
}

#[test]
fn frame_gaps_are_predicted_across() {
    // A steady walker observed on frames 1..=10, then on 14: the gap is
    // predicted with dt = 4 and the identity is kept.
    let mut t = tracker(Preset::Cylindtrack.config());
    let at = |f: u64| vec![det(300.0 + 6.0 * f as f64, 100.0, 40.0, 80.0, 0.9)];
    for f in 1..=10 {
        t.step(f, &at(f), None).unwrap();
    }
    let out = t.step(14, &at(14), None).unwrap();
    assert_eq!(out.tracks.len(), 1);
    assert_eq!(out.tracks[0].id, 1);
    assert!((out.tracks[0].bbox.x - (300.0 + 6.0 * 14.0)).abs() < 3.0);
}

#[test]
fn ego_yaw_compensation_keeps_identities_when_the_robot_turns() {
    // Static people; the robot turns 0.05 rad per frame, so every person
    // moves -0.05 rad (-16 px) per frame in the image.
    let k = W / std::f64::consts::TAU;
    let yaw = 0.05;
    let frames: Vec<Vec<Detection>> = (0..40)
        .map(|f| {
            (0..6)
                .map(|p| {
                    let xc = (200.0 + 300.0 * p as f64 - yaw * k * f as f64).rem_euclid(W);
                    det(xc - 10.0, 150.0, 20.0, 60.0, 0.9)
                })
                .collect()
        })
        .collect();
    let run_with = |ego: bool| {
        let mut t = tracker(TrackerConfig { ego_compensation: ego, ..Preset::Cylindtrack.config() });
        let out: Vec<StepOutput> =
            frames.iter().enumerate().map(|(i, d)| t.step(i as u64 + 1, d, (i > 0).then_some(yaw)).unwrap()).collect();
        // (frame, id) outputs that carry one of the six original identities
        out.iter().flat_map(|s| &s.tracks).filter(|tr| tr.id <= 6).count()
    };
    assert_eq!(run_with(true), 6 * 40, "every person keeps its identity in every frame");
    assert!(run_with(false) < 6 * 40 / 2, "without compensation the turn costs identities");
}

#[test]
fn depth_separates_crossing_people_with_dtm() {
    // Two people cross at the same image position, one near (2 m), one far
    // (8 m). The fused cost with depth keeps them apart.
    let frames: Vec<Vec<Detection>> = (0..40)
        .map(|f| {
            let f = f as f64;
            vec![
                det(400.0 + 4.0 * f, 100.0, 40.0, 100.0, 0.9).with_depth(2.0),
                det(560.0 - 4.0 * f, 100.0, 40.0, 100.0, 0.9).with_depth(8.0),
            ]
        })
        .collect();
    let mut t = tracker(Preset::Cylindtrack.config());
    let out = run(&mut t, &frames);
    let last = out.last().unwrap();
    let near = last.tracks.iter().find(|tr| tr.observed_depth == Some(2.0)).unwrap();
    assert_eq!(near.id, 1, "the near person keeps its identity through the crossing");
    assert!(near.bbox.x > 500.0, "and it is the one that kept walking right");
    let (x, z) = near.ground_position().unwrap();
    assert!((x * x + z * z).sqrt() > 1.5 && (x * x + z * z).sqrt() < 2.5);
}

#[test]
fn snapshot_round_trip_continues_identically() {
    let input = inner_scene(200);
    let mut original = tracker(Preset::Cylindtrack.config());
    for (i, d) in input.iter().take(97).enumerate() {
        original.step(i as u64 + 1, d, None).unwrap();
    }
    let snapshot = serde_json::to_string(&original).unwrap();
    let mut restored: Tracker = serde_json::from_str(&snapshot).unwrap();
    assert_eq!(restored, original);
    for (i, d) in input.iter().enumerate().skip(97) {
        let a = original.step(i as u64 + 1, d, Some(0.001)).unwrap();
        let b = restored.step(i as u64 + 1, d, Some(0.001)).unwrap();
        assert_eq!(a, b, "frame {}", i + 1);
        assert_eq!(restored.last_output().as_ref(), Some(&b), "the last output is rebuilt exactly");
    }
}

#[test]
fn invalid_input_is_rejected_by_field_and_index_and_changes_nothing() {
    let mut t = tracker(Preset::Cylindtrack.config());
    t.step(1, &[det(100.0, 100.0, 40.0, 80.0, 0.9)], None).unwrap();
    let before = t.clone();
    let good = det(100.0, 100.0, 40.0, 80.0, 0.9);
    let cases: Vec<(Detection, &str)> = vec![
        (det(f64::NAN, 100.0, 40.0, 80.0, 0.9), "detections[1].x"),
        (det(100.0, 100.0, 0.0, 80.0, 0.9), "detections[1].w"),
        (det(100.0, 100.0, W + 1.0, 80.0, 0.9), "detections[1].w"),
        (det(100.0, 100.0, 40.0, -1.0, 0.9), "detections[1].h"),
        (det(100.0, 100.0, 40.0, 80.0, 1.01), "detections[1].score"),
        (det(100.0, 100.0, 40.0, 80.0, 0.5).with_depth(f64::INFINITY), "detections[1].depth"),
        (Detection { class: Some(i64::MIN), ..det(100.0, 100.0, 40.0, 80.0, 0.5) }, "detections[1].class"),
    ];
    for (bad, field) in cases {
        let err = t.step(2, &[good.clone(), bad], None).unwrap_err();
        assert!(matches!(err, Error::InvalidInput { .. }));
        assert!(err.to_string().contains(field), "{err} should name {field}");
        assert_eq!(t, before, "a rejected frame must not change the tracker");
    }
    let err = t.step(1, std::slice::from_ref(&good), None).unwrap_err();
    assert!(matches!(err, Error::FailedPrecondition(_)));
    assert!(err.to_string().contains("frame index 1") && err.to_string().contains("last frame 1"));
    assert!(t.step(2, std::slice::from_ref(&good), Some(f64::NAN)).unwrap_err().to_string().contains("ego_yaw"));
    // u64::MAX stands for "never" in a track's removal frame.
    let err = t.step(u64::MAX, &[good], None).unwrap_err();
    assert!(matches!(err, Error::InvalidInput { .. }) && err.to_string().contains("frame_index"), "{err}");
    assert_eq!(t, before);
}

fn arbitrary_detection() -> impl Strategy<Value = Detection> {
    (-100.0..W + 100.0, -50.0..H, 1.0..300.0, 1.0..200.0, 0.0..=1.0, proptest::option::of(0.1..50.0f64))
        .prop_map(|(x, y, w, h, s, d)| Detection { depth: d, ..det(x, y, w, h, s) })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn random_streams_never_panic_and_ids_are_never_reused(
        preset in prop_oneof![Just(Preset::Cylindtrack), Just(Preset::Bytetrack), Just(Preset::Deptr)],
        frames in proptest::collection::vec(
            (1u64..4, proptest::collection::vec(arbitrary_detection(), 0..25), proptest::option::of(-0.3..0.3f64)),
            1..40,
        ),
    ) {
        let mut t = tracker(preset.config());
        let mut frame = 0;
        let mut removed = std::collections::HashSet::new();
        for (gap, dets, yaw) in frames {
            frame += gap;
            let out = t.step(frame, &dets, yaw).unwrap();
            let mut seen = std::collections::HashSet::new();
            for tr in &out.tracks {
                prop_assert!(seen.insert(tr.id), "duplicate id {} in frame {}", tr.id, frame);
                prop_assert!(!removed.contains(&tr.id), "id {} output after removal", tr.id);
                prop_assert!(tr.id >= 1);
                let b = tr.bbox;
                prop_assert!(b.x.is_finite() && b.y.is_finite() && b.w.is_finite() && b.h.is_finite());
                prop_assert!(tr.theta.is_finite() && tr.theta >= -std::f64::consts::PI && tr.theta < std::f64::consts::PI);
            }
            for id in out.removed {
                prop_assert!(removed.insert(id), "id {id} reported removed twice");
            }
        }
        // IDs are drawn from one counter: all distinct tracks ever held got distinct IDs.
        let live: Vec<u64> = t.tracks().map(|tr| tr.id).collect();
        let unique: std::collections::HashSet<u64> = live.iter().copied().collect();
        prop_assert_eq!(unique.len(), live.len());
    }
}

/// Six static people while the camera turns `yaw` per frame from frame 10
/// on (every person moves by `-yaw` in longitude), none of it reported.
fn unreported_turn(yaw: f64) -> Vec<Vec<Detection>> {
    let k = W / std::f64::consts::TAU;
    (0..40)
        .map(|f| {
            let turned = yaw * (f as f64 - 9.0).max(0.0);
            (0..6)
                .map(|p| {
                    let xc = (200.0 + 300.0 * p as f64 - turned * k).rem_euclid(W);
                    det(xc - 10.0, 150.0 + 10.0 * p as f64, 20.0, 60.0, 0.9).with_depth(3.0 + p as f64)
                })
                .collect()
        })
        .collect()
}

fn outputs_with_original_ids(config: TrackerConfig, frames: &[Vec<Detection>]) -> usize {
    let mut t = tracker(config);
    run(&mut t, frames).iter().flat_map(|s| &s.tracks).filter(|tr| tr.id <= 6).count()
}

#[test]
fn the_gated_preset_estimates_an_unreported_turn_from_the_detections() {
    // 0.08 rad (26 px) per frame (2.4 rad/s) against 20 px wide boxes: from
    // the first frame of the turn the predictions miss their people.
    let frames = unreported_turn(0.08);
    assert_eq!(outputs_with_original_ids(Preset::Gated.config(), &frames), 6 * 40);
    let without = TrackerConfig { estimate_turn: false, recovery_gate: None, ..Preset::Gated.config() };
    let kept = outputs_with_original_ids(without, &frames);
    assert!(kept < 6 * 40 / 2, "without the estimate the turn costs ids: {kept} kept");
}

#[test]
fn the_turn_estimate_leaves_people_who_move_on_their_own_alone() {
    // Two of six walk fast one way, the rest stand: no shift is taken out
    // (a shift would move the four standing tracks off their people).
    let k = W / std::f64::consts::TAU;
    let frames: Vec<Vec<Detection>> = (0..40)
        .map(|f| {
            (0..6)
                .map(|p| {
                    let walked = if p < 2 { 0.01 * f as f64 * k } else { 0.0 };
                    let xc = 200.0 + 300.0 * p as f64 + walked;
                    det(xc - 10.0, 150.0, 20.0, 60.0, 0.9).with_depth(3.0 + p as f64)
                })
                .collect()
        })
        .collect();
    let mut t = tracker(Preset::Gated.config());
    let out = run(&mut t, &frames);
    assert_eq!(ids(&out).len(), 6, "every person keeps one id");
    let last = out.last().unwrap();
    for tr in last.tracks.iter().filter(|tr| tr.id > 2) {
        let standing = 200.0 + 300.0 * (tr.id - 1) as f64;
        assert!((tr.bbox.x_center() - standing).abs() < 1.0, "track {} at {}", tr.id, tr.bbox.x_center());
    }
}

#[test]
fn the_recovery_stage_takes_a_jump_within_the_prediction_gate_and_not_beyond_it() {
    // One person, seen every frame at 2 px/frame, jumps 30 px once (a box
    // 20 px wide: no overlap with the prediction); far off, another person
    // appears 200 px away in the same frame.
    let walk = |jump_at: u64, jump: f64| -> Vec<Vec<Detection>> {
        (0..30)
            .map(|f| {
                let x = 500.0 + 2.0 * f as f64 + if f >= jump_at { jump } else { 0.0 };
                vec![det(x, 150.0, 20.0, 60.0, 0.9).with_depth(4.0)]
            })
            .collect()
    };
    let gated = |gate: f64| TrackerConfig { recovery_gate: Some(gate), estimate_turn: false, ..Preset::Gated.config() };
    let frames = walk(15, 30.0);
    let mut t = tracker(gated(8.0));
    assert_eq!(ids(&run(&mut t, &frames)).len(), 1, "within 8 sigma: one identity");
    let mut t = tracker(TrackerConfig { recovery_gate: None, ..gated(8.0) });
    assert_eq!(ids(&run(&mut t, &frames)).len(), 2, "without recovery the jump starts a new track");
    let far = walk(15, 200.0);
    let mut t = tracker(gated(8.0));
    assert_eq!(ids(&run(&mut t, &far)).len(), 2, "beyond the gate: a new identity");
    // At a different depth the same jump is someone else.
    let mut other_depth = walk(15, 30.0);
    for dets in other_depth.iter_mut().skip(15) {
        dets[0] = dets[0].clone().with_depth(9.0);
    }
    let mut t = tracker(gated(8.0));
    assert_eq!(ids(&run(&mut t, &other_depth)).len(), 2, "the depth gate refuses the jump");
}

/// The seam walker as a detector without seam padding reports it: while
/// its box runs over the seam, two truncated boxes, one at each edge.
fn split_seam_walker(frames: u64, speed: f64) -> Vec<Vec<Detection>> {
    seam_walker(frames, speed)
        .into_iter()
        .map(|dets| {
            let d = &dets[0];
            let b = d.bbox;
            let (x, end) = if b.x < 0.0 { (b.x + W, b.x + b.w) } else { (b.x, b.x + b.w - W) };
            if b.x >= 0.0 && b.x + b.w <= W {
                return dets;
            }
            vec![
                det(x, b.y, W - x, b.h, d.score).with_depth(4.0),
                det(0.0, b.y, end, b.h, d.score * 0.95).with_depth(4.1),
            ]
        })
        .collect()
}

#[test]
fn the_gated_preset_joins_the_two_pieces_of_a_box_split_at_the_seam() {
    let input = split_seam_walker(60, 8.0);
    assert!(input.iter().any(|d| d.len() == 2), "the walker is split in some frames");
    let mut t = tracker(Preset::Gated.config());
    let out = run(&mut t, &input);
    assert_eq!(ids(&out), [1].into_iter().collect(), "one identity across the seam");
    assert!(out.iter().all(|s| s.tracks.len() == 1), "and never a second track for the other piece");
    let mut t = tracker(TrackerConfig { join_seam_splits: false, ..Preset::Gated.config() });
    assert!(ids(&run(&mut t, &input)).len() >= 2, "unjoined, the second piece starts a track");
}

/// A joined box is no detection of the input: its track names the piece
/// at the left edge, in the input's numbering.
#[test]
fn a_track_on_a_joined_seam_box_names_the_piece_at_the_left_edge() {
    let bystander = det(900.0, 150.0, 40.0, 100.0, 0.9).with_depth(3.0);
    let input: Vec<Vec<Detection>> =
        split_seam_walker(60, 8.0).into_iter().map(|d| std::iter::once(bystander.clone()).chain(d).collect()).collect();
    let mut t = tracker(Preset::Gated.config());
    let mut split_frames = 0;
    for (i, detections) in input.iter().enumerate() {
        let out = t.step(i as u64 + 1, detections, None).unwrap();
        let walker = out.tracks.iter().find(|t| (t.bbox.x - 900.0).abs() >= 50.0).expect("the walker is tracked");
        let by = out.tracks.iter().find(|t| (t.bbox.x - 900.0).abs() < 50.0).expect("the bystander is tracked");
        assert_eq!(by.detection, Some(0), "frame {}", i + 1);
        let expected = match detections.len() {
            3 => {
                split_frames += 1;
                detections.iter().position(|d| d.bbox.x == 0.0).expect("a piece at the left edge")
            }
            _ => 1,
        };
        assert_eq!(walker.detection, Some(expected), "frame {}", i + 1);
    }
    assert!(split_frames > 0, "some frames are split");
}

#[test]
fn two_people_each_touching_an_edge_are_not_joined() {
    let frames: Vec<Vec<Detection>> = (0..30)
        .map(|_| {
            vec![
                det(0.0, 150.0, 20.0, 60.0, 0.9).with_depth(4.0),
                det(W - 20.0, 150.0, 20.0, 60.0, 0.9).with_depth(4.0),
            ]
        })
        .collect();
    let mut t = tracker(Preset::Gated.config());
    let out = run(&mut t, &frames);
    assert_eq!(ids(&out).len(), 2);
    assert!(out.iter().all(|s| s.tracks.len() == 2 && s.tracks.iter().all(|tr| (tr.bbox.w - 20.0).abs() < 1.0)));
}

/// Five people apart, listed in another order every frame, with a
/// low-score false positive in between: every output track names the
/// detection it took, and that is always the same person's.
#[test]
fn each_track_names_the_detection_it_took_whatever_the_order() {
    for preset in Preset::ALL {
        let mut t = tracker(preset.config());
        let mut person_of_track = std::collections::HashMap::new();
        for f in 1..=60u64 {
            let mut order: Vec<usize> = (0..6).collect();
            order.rotate_left(f as usize % 6);
            if f % 2 == 1 {
                order.reverse();
            }
            // Person 5 is the false positive: too weak to start a track.
            let detections: Vec<Detection> = order
                .iter()
                .map(|&k| {
                    let score = if k == 5 { 0.3 } else { 0.9 };
                    det(100.0 + 350.0 * k as f64 + 2.0 * f as f64, 150.0, 40.0, 100.0, score).with_depth(3.0)
                })
                .collect();
            let out = t.step(f, &detections, None).unwrap();
            assert_eq!(out.tracks.len(), 5, "{preset:?} frame {f}");
            for track in &out.tracks {
                let j =
                    track.detection.unwrap_or_else(|| panic!("{preset:?} frame {f}: track {} names none", track.id));
                let person = order[j];
                assert_ne!(person, 5, "{preset:?} frame {f}: a track took the false positive");
                assert_eq!(*person_of_track.entry(track.id).or_insert(person), person, "{preset:?} frame {f}");
            }
        }
    }
}
