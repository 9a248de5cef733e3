//! The tracker's state stays finite and storable after any accepted frame:
//! random streams of detections drawn up to every bound the edge allows
//! (boxes a frame size beyond the frame, depths from 0 to the maximum,
//! embeddings at their largest and smallest, gaps up to the top of the index
//! range, full camera turns), on every preset and with appearance on. A NaN
//! or an infinity anywhere in the state fails the round trip through JSON,
//! which writes them as `null` and refuses to read `null` back as a number.

use cylindtrack_core::geometry::{BBox, ErpFrame};
use cylindtrack_core::tracker::{
    Detection, MAX_DEPTH, MAX_EGO_YAW, MAX_EMBEDDING_VALUE, MAX_FRAME_INDEX, MIN_BOX_SIDE, Preset, Tracker,
    TrackerConfig,
};
use proptest::prelude::*;

const W: f64 = 4096.0;
const H: f64 = 2048.0;

/// A value in `[low, high]`, often exactly at an end or near zero.
fn edgy(low: f64, high: f64) -> impl Strategy<Value = f64> {
    prop_oneof![
        2 => low..=high,
        1 => Just(low),
        1 => Just(high),
        1 => (0.0f64..1e-6).prop_map(move |v| v.clamp(low, high)),
    ]
}

fn embedding() -> impl Strategy<Value = Option<Vec<f32>>> {
    let value = prop_oneof![
        -1.0f32..1.0,
        Just(MAX_EMBEDDING_VALUE),
        Just(-MAX_EMBEDDING_VALUE),
        Just(1e-30f32),
        Just(-1e-30f32),
    ];
    prop_oneof![1 => Just(None), 2 => prop::collection::vec(value, 4).prop_map(Some)]
}

fn detection() -> impl Strategy<Value = Detection> {
    (
        edgy(-W, 2.0 * W),
        edgy(-H, 2.0 * H),
        edgy(MIN_BOX_SIDE, W),
        edgy(MIN_BOX_SIDE, 2.0 * H),
        edgy(0.0, 1.0),
        prop::option::of(edgy(0.0, MAX_DEPTH)),
        embedding(),
    )
        .prop_map(|(x, y, w, h, score, depth, embedding)| Detection {
            bbox: BBox::new(x, y, w, h),
            score,
            depth,
            class: None,
            embedding,
        })
}

/// Frame gaps: mostly one frame, sometimes many, sometimes to the top.
fn gap() -> impl Strategy<Value = u64> {
    prop_oneof![6 => Just(1u64), 2 => 2u64..200, 1 => Just(1u64 << 40), 1 => Just(u64::MAX)]
}

fn frame_step() -> impl Strategy<Value = (u64, Vec<Detection>, Option<f64>)> {
    (gap(), prop::collection::vec(detection(), 0..8), prop::option::of(edgy(-MAX_EGO_YAW, MAX_EGO_YAW)))
}

fn config(which: usize) -> TrackerConfig {
    match which {
        0..=2 => Preset::ALL[which].config(),
        // Appearance and the angle term on, with the noise scales high.
        3 => Preset::Cylindtrack
            .config()
            .with_overrides(["lambda_a=0.5", "motion_q_scale=1000", "depth_q_scale=1000", "embedding_momentum=0.5"])
            .unwrap(),
        // The gated preset's stages (recovery, turn estimate, seam joins),
        // with the gated depth cost and gates at both extremes.
        5 => Preset::Gated.config(),
        6 => Preset::Gated
            .config()
            .with_overrides(["depth_gate=0.000001", "recovery_gate=1000000", "recovery_frames=1000000", "lambda_a=0.5"])
            .unwrap(),
        // Every setting the filters read at its largest accepted value.
        _ => Preset::Cylindtrack
            .config()
            .with_overrides([
                "lambda_a=0.5",
                "motion_q_scale=1000000",
                "depth_q_scale=1000000",
                "motion_r_scale=0",
                "depth_r_scale=0",
                "track_buffer=1000000",
            ])
            .unwrap(),
    }
}

fn assert_storable(tracker: &Tracker) {
    let text = serde_json::to_string(tracker).expect("a tracker serializes");
    let back: Tracker = serde_json::from_str(&text).unwrap_or_else(|e| panic!("the state does not read back ({e})"));
    assert_eq!(&back, tracker, "the state changed through JSON (a NaN compares unequal)");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn every_accepted_frame_leaves_a_finite_storable_state(
        which in 0usize..7,
        fps in prop_oneof![Just(0.01), Just(10_000.0), 1.0f64..120.0],
        frames in prop::collection::vec(frame_step(), 1..40),
    ) {
        let frame = ErpFrame::new(W, H).unwrap();
        let mut tracker = Tracker::new(config(which), frame, fps).unwrap();
        let mut index: Option<u64> = None;
        for (gap, detections, yaw) in frames {
            let next = match index {
                None => 0,
                Some(i) => i.saturating_add(gap).min(MAX_FRAME_INDEX),
            };
            if index == Some(next) {
                break; // the top of the range
            }
            // The edge refuses an embedding too small to normalise; every
            // stream here keeps one embedding length.
            let detections: Vec<Detection> = detections.into_iter().filter(|d| d.validate(0, &frame).is_ok()).collect();
            let out = tracker.step(next, &detections, yaw).unwrap_or_else(|e| panic!("refused: {e}"));
            index = Some(next);
            for t in &out.tracks {
                let numbers = [t.bbox.x, t.bbox.y, t.bbox.w, t.bbox.h, t.theta, t.theta_velocity, t.y_center, t.aspect, t.height];
                prop_assert!(numbers.iter().all(|v| v.is_finite()), "track {t:?}");
                prop_assert!(t.depth.is_none_or(f64::is_finite) && t.depth_velocity.is_none_or(f64::is_finite));
                prop_assert!(t.ground_position().is_none_or(|(x, z)| x.is_finite() && z.is_finite()));
            }
            assert_storable(&tracker);
        }
    }
}

/// The stream's embedding length is fixed by its first embedding, also when
/// that embedding comes on a detection that continues a track (it used to be
/// fixed only by one that started a track).
#[test]
fn the_first_embedding_fixes_the_length_whichever_stage_takes_it() {
    let frame = ErpFrame::new(W, H).unwrap();
    let mut tracker = Tracker::new(config(3), frame, 30.0).unwrap();
    let d = |x: f64, e: Option<Vec<f32>>| Detection {
        embedding: e,
        ..Detection::new(BBox::new(x, 100.0, 40.0, 100.0), 0.9)
    };
    tracker.step(1, &[d(100.0, None)], None).unwrap();
    tracker.step(2, &[d(101.0, Some(vec![1.0, 0.0, 0.0]))], None).unwrap();
    let e = tracker.step(3, &[d(102.0, Some(vec![1.0, 0.0]))], None).unwrap_err();
    assert!(e.to_string().contains("detections[0].embedding") && e.to_string().contains('3'), "{e}");
    // Opposite appearances with momentum 0.5 cancel out; the track keeps a
    // usable (finite) embedding.
    tracker.step(4, &[d(103.0, Some(vec![-1.0, 0.0, 0.0]))], None).unwrap();
    tracker.step(5, &[d(104.0, Some(vec![1.0, 0.0, 0.0]))], None).unwrap();
    assert_storable(&tracker);
}

/// Each bound refuses the first value past it, naming the field.
#[test]
fn each_bound_refuses_the_first_value_past_it() {
    let frame = ErpFrame::new(W, H).unwrap();
    let base = Detection::new(BBox::new(10.0, 10.0, 40.0, 100.0), 0.9);
    let past = |v: f64| v + v.abs().max(1.0) * 1e-9;
    let cases: Vec<(Detection, &str)> = vec![
        (Detection { bbox: BBox::new(past(2.0 * W), 10.0, 40.0, 100.0), ..base.clone() }, "x"),
        (Detection { bbox: BBox::new(-past(W), 10.0, 40.0, 100.0), ..base.clone() }, "x"),
        (Detection { bbox: BBox::new(10.0, past(2.0 * H), 40.0, 100.0), ..base.clone() }, "y"),
        (Detection { bbox: BBox::new(10.0, 10.0, past(W), 100.0), ..base.clone() }, "w"),
        (Detection { bbox: BBox::new(10.0, 10.0, 40.0, past(2.0 * H)), ..base.clone() }, "h"),
        (Detection { bbox: BBox::new(10.0, 10.0, 40.0, MIN_BOX_SIDE * 0.999), ..base.clone() }, "h"),
        (Detection { bbox: BBox::new(10.0, 10.0, 1.3654545572098e-312, 10.0), ..base.clone() }, "w"),
        (base.clone().with_depth(past(MAX_DEPTH)), "depth"),
        (base.clone().with_depth(-1e-9), "depth"),
        (Detection { embedding: Some(vec![MAX_EMBEDDING_VALUE * 1.01]), ..base.clone() }, "embedding"),
        (Detection { embedding: Some(vec![1e-30; 3]), ..base.clone() }, "embedding"),
        (Detection { embedding: Some(vec![0.5; 8193]), ..base.clone() }, "embedding"),
    ];
    for (d, field) in cases {
        let e = d.validate(0, &frame).unwrap_err();
        assert!(e.to_string().contains(&format!("detections[0].{field}")), "{field}: {e}");
    }
    let mut tracker = Tracker::new(config(0), frame, 30.0).unwrap();
    assert!(tracker.step(MAX_FRAME_INDEX + 1, &[], None).unwrap_err().to_string().contains("frame_index"));
    assert!(tracker.step(1, &[], Some(MAX_EGO_YAW * 1.001)).unwrap_err().to_string().contains("ego_yaw"));
    tracker.step(MAX_FRAME_INDEX, &[base], Some(-MAX_EGO_YAW)).unwrap();
    assert!(Tracker::new(config(0), frame, 10_000.1).is_err() && Tracker::new(config(0), frame, 0.009).is_err());
    assert!(ErpFrame::new(65_537.0, 100.0).is_err() && ErpFrame::new(65_536.0, 65_536.0).is_ok());
}

/// The counterexample a random seed found (every filter setting at its
/// largest, fps 0.01, a tiny box, then one 3300 px high, then a gap of 2^40
/// frames): predicting over the whole gap grew the covariance past what the
/// next updates could take back, and the state filled with infinities. The
/// prediction now stops at the lost buffer.
#[test]
fn a_gap_far_beyond_the_lost_buffer_keeps_the_state_finite() {
    let frame = ErpFrame::new(W, H).unwrap();
    let mut tracker = Tracker::new(config(4), frame, 0.01).unwrap();
    let m = MAX_EMBEDDING_VALUE;
    let d = |x: f64, w: f64, h: f64, score: f64, e: Option<[f32; 4]>| Detection {
        embedding: e.map(|e| e.to_vec()),
        ..Detection::new(BBox::new(x, 0.0, w, h), score)
    };
    let tiny = MIN_BOX_SIDE;
    let frames: [(u64, Vec<Detection>); 10] = [
        (0, vec![]),
        (1, vec![d(0.0, tiny, tiny, 1.0, Some([-m, -m, m, -m]))]),
        (1, vec![d(0.0, tiny, tiny, 1.0, None)]),
        (1, vec![d(0.0, tiny, 3319.479557278252, 0.7976835496814169, Some([0.0, -m, 0.0, 0.0]))]),
        (1 << 40, vec![d(0.0, tiny, tiny, 1.0, Some([-0.5178666, -m, 0.0, 0.0]))]),
        (1, vec![d(0.0, tiny, tiny, 1.0, Some([0.0, -m, 0.0, 0.0]))]),
        (36, vec![d(0.0, 2312.9213806401917, tiny, 1.0, Some([0.0, -m, 0.0, 0.0]))]),
        (1, vec![d(0.0, tiny, tiny, 1.0, Some([-m, -m, 0.0, 0.0]))]),
        (1, vec![d(1253.3930620293079, tiny, tiny, 1.0, Some([-m, -m, 0.0, 0.0]))]),
        (1, vec![d(0.0, tiny, tiny, 0.8840859853910231, Some([-m, 0.0, 0.0, 0.0]))]),
    ];
    let mut index = 0;
    for (gap, detections) in frames {
        index += gap;
        tracker.step(index, &detections, None).unwrap();
        assert_storable(&tracker);
    }
}
