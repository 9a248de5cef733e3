//! Hand-built scenes with known answers: robots at fixed places reporting
//! people where they are (plus a small, deterministic error).

use super::*;
use crate::map::MapMotion;

fn seen(track: u64, x: f64, y: f64) -> FleetInput {
    FleetInput { track, observed: true, map: Some(MapMotion { x, y, vx: 0.0, vy: 0.0 }), hits: 10, appearance: None }
}

fn walking(track: u64, x: f64, y: f64, vx: f64, vy: f64) -> FleetInput {
    FleetInput { track, observed: true, map: Some(MapMotion { x, y, vx, vy }), hits: 10, appearance: None }
}

/// A person's look: a unit vector along one axis of four, blurred towards
/// the others by `blur`.
fn look(axis: usize, blur: f32) -> Option<std::sync::Arc<[f32]>> {
    let mut v = [blur; 4];
    v[axis] = 1.0;
    Some(v.into())
}

fn looking(input: FleetInput, appearance: Option<std::sync::Arc<[f32]>>) -> FleetInput {
    FleetInput { appearance, ..input }
}

fn lost(track: u64) -> FleetInput {
    FleetInput { track, observed: false, map: None, hits: 10, appearance: None }
}

/// A deterministic wobble of a few centimetres, different per robot.
fn wobble(k: u64, robot: u64) -> f64 {
    0.04 * ((k * 7 + robot * 13) as f64).sin()
}

fn step(f: &mut FleetFuser, session: &str, time: f64, camera: (f64, f64), tracks: &[FleetInput]) -> Vec<u64> {
    let frame = FleetFrame { session, time, arrival: time, camera: Some(camera), tracks };
    f.ingest(&frame).expect("valid frame").fleet_ids
}

fn fuser() -> FleetFuser {
    FleetFuser::new(FleetConfig::default()).unwrap()
}

#[test]
fn two_robots_seeing_one_person_give_one_fleet_id_and_two_people_stay_two() {
    let mut f = fuser();
    let (a, b) = ((0.0, 0.0), (6.0, 0.0));
    let mut ids = BTreeSet::new();
    for k in 0..40u64 {
        let t = k as f64 * 0.1;
        // Person 1 at (3, 1) seen by both; person 2 at (3, -1.5) seen by both.
        let ia = step(&mut f, "a", t, a, &[seen(1, 3.0 + wobble(k, 1), 1.0), seen(2, 3.0, -1.5 + wobble(k, 1))]);
        let ib =
            step(&mut f, "b", t + 0.03, b, &[seen(7, 2.95, 1.0 + wobble(k, 2)), seen(8, 3.0 + wobble(k, 2), -1.5)]);
        assert!(ia.iter().chain(&ib).all(|&id| id != 0));
        if k > 0 {
            assert_eq!(ia[0], ib[0], "frame {k}: robot a's and b's view of person 1");
            assert_eq!(ia[1], ib[1], "frame {k}: person 2");
        }
        assert_ne!(ia[0], ia[1]);
        ids.extend(ia.iter().chain(&ib).copied());
    }
    assert_eq!(ids.len(), 2, "{ids:?}");
    assert_eq!(f.tracks().count(), 2);
    assert!(f.tracks().all(|t| t.feeds.len() == 2));
}

#[test]
fn a_person_walking_from_one_robot_to_another_keeps_the_fleet_id() {
    let mut f = fuser();
    let (a, b) = ((0.0, 0.0), (12.0, 0.0));
    let mut ids = Vec::new();
    for k in 0..100u64 {
        let t = k as f64 * 0.1;
        let x = 1.2 * t;
        let person = |track, robot| walking(track, x + wobble(k, robot), 1.0, 1.2, 0.0);
        if x < 7.0 {
            ids.extend(step(&mut f, "a", t, a, &[person(3, 1)]));
        } else {
            step(&mut f, "a", t, a, &[]);
        }
        if x > 5.0 {
            ids.extend(step(&mut f, "b", t + 0.05, b, &[person(5, 2)]));
        }
    }
    ids.dedup();
    assert_eq!(ids.len(), 1, "{ids:?}");
}

#[test]
fn a_person_away_from_every_robot_for_a_while_comes_back_with_the_same_id() {
    let mut f = fuser();
    let (a, b) = ((0.0, 0.0), (10.0, 0.0));
    let mut first = 0;
    for k in 0..30u64 {
        let t = k as f64 * 0.1;
        first = step(&mut f, "a", t, a, &[walking(1, 2.0 + 1.0 * t, 2.0, 1.0, 0.0)])[0];
    }
    // Nobody sees them for three seconds (a keeps streaming empty frames).
    for k in 30..60u64 {
        step(&mut f, "a", k as f64 * 0.1, a, &[]);
    }
    assert!(!f.track(first).unwrap().is_active(6.0, f.config()));
    // Robot b picks them up where they walked to: x = 2 + 6 = 8, slowing down.
    let again = step(&mut f, "b", 6.0, b, &[walking(4, 7.6, 2.1, 0.8, 0.0)])[0];
    assert_eq!(again, first);

    // Beyond lost_seconds the fleet forgets them: a new id.
    let mut g = fuser();
    let id = step(&mut g, "a", 0.0, a, &[seen(1, 3.0, 0.0)])[0];
    let lost = g.config().lost_seconds;
    for k in 1..=((lost + 1.0) * 10.0) as u64 {
        step(&mut g, "a", k as f64 * 0.1, a, &[]);
    }
    assert!(g.track(id).is_none());
    assert_ne!(step(&mut g, "b", lost + 1.1, b, &[seen(9, 3.0, 0.0)])[0], id);
}

#[test]
fn a_jumping_localiser_is_refused_and_merges_nobody() {
    let mut f = fuser();
    let b = (6.0, 0.0);
    let (mut p1, mut p2) = (0, 0);
    for k in 0..100u64 {
        let t = k as f64 * 0.1;
        // Robot a's localiser jumps 3 m along y at t = 3 s: its camera and
        // everything it places move onto person 2.
        let offset = if t >= 3.0 { 3.0 } else { 0.0 };
        let ia = step(&mut f, "a", t, (0.0, offset), &[seen(1, 3.0 + wobble(k, 1), offset)]);
        let ib = step(&mut f, "b", t + 0.02, b, &[seen(1, 3.0, wobble(k, 2)), seen(2, 3.0 + wobble(k, 3), 3.0)]);
        if k == 5 {
            (p1, p2) = (ib[0], ib[1]);
            assert_eq!(ia[0], p1);
        }
        if k > 5 {
            assert_eq!((ib[0], ib[1]), (p1, p2), "frame {k}: robot b's people keep their ids");
            assert_ne!(ia[0], p2, "frame {k}: robot a's person 1 merged into person 2");
            assert!(f.track(p2).unwrap().feeds.iter().all(|feed| feed.session == "b"));
        }
    }
    let rejected: BTreeMap<_, _> = f.rejections("a").into_iter().collect();
    assert!(rejected[&Rejection::PoseJump] >= 1, "{rejected:?}");
    assert!(rejected[&Rejection::Gate] >= 1, "{rejected:?}");
    assert_eq!(f.rejections("b").iter().map(|r| r.1).sum::<u64>(), 0);
}

#[test]
fn two_people_walking_together_then_apart_split_and_the_older_feed_keeps_the_id() {
    let mut f = fuser();
    let (a, b) = ((0.0, -4.0), (0.0, 4.0));
    let mut together = 0;
    let mut apart = (0, 0);
    for k in 0..80u64 {
        let t = k as f64 * 0.1;
        // Side by side (0.2 m apart, within every gate) for 3 s, then b's
        // person walks off along +y.
        let drift = if t > 3.0 { 1.0 * (t - 3.0) } else { 0.0 };
        let ia = step(&mut f, "a", t, a, &[seen(1, 2.0, 0.0)]);
        let ib = step(&mut f, "b", t + 0.01, b, &[walking(2, 2.0, 0.2 + drift, 0.0, 1.0)]);
        if k == 20 {
            assert_eq!(ia[0], ib[0], "one person as far as anyone can tell");
            together = ia[0];
        }
        apart = (ia[0], ib[0]);
    }
    assert_ne!(apart.0, apart.1);
    assert_eq!(apart.0, together, "robot a fed it first");
    assert!(f.merges_and_splits().1 >= 1);
}

#[test]
fn a_duplicate_started_off_the_gate_merges_into_the_older_fleet_track() {
    let mut f = fuser();
    let (a, b) = ((0.0, 0.0), (6.0, 0.0));
    let mut first = (0, 0);
    let mut last = (0, 0);
    for k in 0..40u64 {
        let t = k as f64 * 0.1;
        // Robot b's first depth estimates are 3 m off and converge.
        let error = (3.0 - 0.3 * k as f64).max(0.0);
        let ia = step(&mut f, "a", t, a, &[seen(1, 3.0, 0.0)]);
        let ib = step(&mut f, "b", t + 0.01, b, &[seen(4, 3.0 - error, 0.0)]);
        if k == 0 {
            first = (ia[0], ib[0]);
        }
        last = (ia[0], ib[0]);
    }
    assert_ne!(first.0, first.1, "b started off the gate");
    assert_eq!(last, (first.0, first.0), "b's track merged into a's older one");
    assert_eq!(f.tracks().count(), 1);
    assert_eq!(f.merges_and_splits().0, 1);
}

#[test]
fn late_and_skewed_frames_are_counted_and_still_answered() {
    let mut f = fuser();
    let a = (0.0, 0.0);
    let id = step(&mut f, "a", 5.0, a, &[seen(1, 2.0, 0.0)])[0];
    step(&mut f, "b", 5.3, (4.0, 0.0), &[]);
    // 0.25 s behind the newest frame: beyond max_lateness (0.2 s).
    let answer = f
        .ingest(&FleetFrame { session: "a", time: 5.05, arrival: 5.3, camera: Some(a), tracks: &[seen(1, 2.0, 0.0)] })
        .unwrap();
    assert_eq!(answer.refused, Some(Rejection::Late));
    assert_eq!(answer.fleet_ids, vec![id]);
    // Within the window: taken.
    let answer = f
        .ingest(&FleetFrame { session: "a", time: 5.15, arrival: 5.3, camera: Some(a), tracks: &[seen(1, 2.0, 0.0)] })
        .unwrap();
    assert_eq!(answer.refused, None, "{:?}", f.rejections("a"));
    // A clock a minute off.
    let answer = f
        .ingest(&FleetFrame { session: "a", time: 65.0, arrival: 5.4, camera: Some(a), tracks: &[seen(1, 2.0, 0.0)] })
        .unwrap();
    assert_eq!(answer.refused, Some(Rejection::Clock));
    assert_eq!(answer.fleet_ids, vec![id]);
    assert_eq!(f.watermark(), Some(5.3), "the skewed frame moved nobody's clock");
    let rejected: BTreeMap<_, _> = f.rejections("a").into_iter().collect();
    assert_eq!((rejected[&Rejection::Late], rejected[&Rejection::Clock]), (1, 1));
}

#[test]
fn one_robot_seeing_two_people_never_binds_them_to_one_fleet_track() {
    let mut f = fuser();
    // 0.3 m apart: within the gate of each other.
    for k in 0..20u64 {
        let ids = step(&mut f, "a", k as f64 * 0.1, (0.0, 0.0), &[seen(1, 3.0, 0.0), seen(2, 3.0, 0.3)]);
        assert_ne!(ids[0], ids[1]);
    }
    assert_eq!(f.merges_and_splits().0, 0);
}

#[test]
fn a_session_track_that_the_robot_re_identifies_keeps_the_fleet_id() {
    let mut f = fuser();
    let a = (0.0, 0.0);
    let id = step(&mut f, "a", 0.0, a, &[seen(1, 3.0, 0.0)])[0];
    step(&mut f, "a", 0.1, a, &[lost(1)]);
    // The camera's tracker lost track 1 and started track 2 on the same person.
    let ids = step(&mut f, "a", 0.2, a, &[lost(1), seen(2, 3.05, 0.0)]);
    assert_eq!(ids, vec![id, id]);
    // Track 1 gone from the session's answer: its binding goes with it.
    step(&mut f, "a", 0.3, a, &[seen(2, 3.05, 0.0)]);
    assert_eq!(f.track(id).unwrap().feeds.len(), 1);
}

#[test]
fn a_closed_session_feeds_nothing_and_bad_numbers_change_nothing() {
    let mut f = fuser();
    let id = step(&mut f, "a", 0.0, (0.0, 0.0), &[seen(1, 3.0, 0.0)])[0];
    let before = f.clone();
    let bad = [seen(1, f64::NAN, 0.0)];
    let e = f.ingest(&FleetFrame { session: "a", time: 0.1, arrival: 0.1, camera: None, tracks: &bad }).unwrap_err();
    assert!(e.to_string().contains("tracks[0].map.x"), "{e}");
    let e = f
        .ingest(&FleetFrame { session: "a", time: f64::INFINITY, arrival: 0.1, camera: None, tracks: &[] })
        .unwrap_err();
    assert!(e.to_string().contains("frame.timestamp"), "{e}");
    assert_eq!(f, before);
    assert_eq!(f.close_session("a"), vec![id]);
    assert!(f.track(id).unwrap().feeds.is_empty());
    assert_eq!(f.sessions().count(), 0);
}

#[test]
fn constants_outside_their_ranges_are_named() {
    let e = FleetFuser::new(FleetConfig { gate: -1.0, ..FleetConfig::default() }).unwrap_err();
    assert!(e.to_string().contains("fleet.gate"), "{e}");
    let e = FleetFuser::new(FleetConfig { keep_gate: 2.0, ..FleetConfig::default() }).unwrap_err();
    assert!(e.to_string().contains("fleet.keep_gate"), "{e}");
    let e = FleetFuser::new(FleetConfig { split_after: 0, ..FleetConfig::default() }).unwrap_err();
    assert!(e.to_string().contains("fleet.split_after"), "{e}");
}

#[test]
fn covariances_follow_range_and_bearing() {
    let c = FleetConfig::default();
    // Straight ahead along +x at 5 m: the range error is along x.
    let cov = c.feed_covariance((0.0, 0.0), 5.0, 0.0, 1_000_000);
    let along = c.range_sigma_base + c.range_sigma_relative * 5.0;
    assert!((cov.xx - (along * along + c.pose_sigma_m.powi(2))).abs() < 1e-9);
    assert!(cov.xy.abs() < 1e-12 && cov.yy < cov.xx);
    // One sigma along the range direction is a squared distance of ~1.
    let d2 = cov.mahalanobis(cov.xx.sqrt(), 0.0);
    assert!((d2 - 1.0).abs() < 1e-9, "{d2}");
    // Rotating the scene rotates the covariance.
    let turned = c.feed_covariance((0.0, 0.0), 0.0, 5.0, 1_000_000);
    assert!((turned.yy - cov.xx).abs() < 1e-12 && (turned.xx - cov.yy).abs() < 1e-12);
}

#[cfg(feature = "serde")]
#[test]
fn a_fuser_read_back_from_json_continues_exactly() {
    let run = |f: &mut FleetFuser, from: u64, to: u64| -> Vec<Vec<u64>> {
        (from..to)
            .map(|k| {
                let t = k as f64 * 0.1;
                let x = 1.0 * t;
                let mut ids = step(f, "a", t, (0.0, 0.0), &[walking(1, x + wobble(k, 1), 1.0, 1.0, 0.0)]);
                ids.extend(step(f, "b", t + 0.04, (8.0, 0.0), &[walking(3, x, 1.0 + wobble(k, 2), 1.0, 0.0)]));
                ids
            })
            .collect()
    };
    let mut straight = fuser();
    let whole = run(&mut straight, 0, 60);
    let mut first = fuser();
    let mut resumed = run(&mut first, 0, 25);
    let json = serde_json::to_string(&first).unwrap();
    let mut back: FleetFuser = serde_json::from_str(&json).unwrap();
    back.check_restored().unwrap();
    assert_eq!(back, first);
    resumed.extend(run(&mut back, 25, 60));
    assert_eq!(resumed, whole);
    assert_eq!(back, straight);
}

/// Two people stand 2 m apart and both go out of sight; one comes back
/// between their spots, nearer the other's. By position alone they take the
/// other's id; with the detector's appearance they get their own back, and
/// a look unlike anyone's starts a new id.
#[test]
fn appearance_gives_a_returning_person_their_own_id_where_position_cannot() {
    let a = (0.0, 0.0);
    let returning = |f: &mut FleetFuser, appearance| {
        for k in 0..20u64 {
            let t = k as f64 * 0.1;
            step(f, "a", t, a, &[looking(seen(1, 3.0, 0.0), look(0, 0.1)), looking(seen(2, 3.0, 2.0), look(1, 0.1))]);
        }
        for k in 20..40u64 {
            step(f, "a", k as f64 * 0.1, a, &[]);
        }
        // Person 1 is back, 1.2 m from their own spot and 0.8 m from the other's.
        step(f, "a", 4.0, a, &[looking(seen(9, 3.0, 1.2), appearance)])[0]
    };
    let mut plain = fuser();
    let got = returning(&mut plain, None);
    let mut with_looks = fuser();
    let got_looks = returning(&mut with_looks, look(0, 0.3));
    let mut stranger = fuser();
    let got_stranger = returning(&mut stranger, look(3, 0.0));
    // Fleet ids are given in order: person 1 got 1, person 2 got 2.
    assert_eq!(got, 2, "position alone: the nearer lost track");
    assert_eq!(got_looks, 1, "appearance: their own");
    assert!(got_stranger > 2, "nobody's look: a new id, got {got_stranger}");
}

/// A person seen again whose first frames look too rough to join on gets a
/// new id at first, and takes back the lost one once their look is clear
/// (`appearance_reid_*`); without appearance the new id stays.
#[test]
fn a_young_fleet_track_that_looks_like_a_lost_one_is_taken_back_into_it() {
    let (a, b) = ((0.0, 0.0), (20.0, 0.0));
    let run = |appearance: bool| {
        let mut f = fuser();
        let mut first = 0;
        for k in 0..20u64 {
            let t = k as f64 * 0.1;
            first =
                step(&mut f, "a", t, a, &[looking(seen(1, 5.0, 0.0), appearance.then(|| look(0, 0.0)).flatten())])[0];
        }
        for k in 20..100u64 {
            step(&mut f, "a", k as f64 * 0.1, a, &[]);
        }
        // Robot b sees them again 8 s and 10 m on: beyond reacquire_radius,
        // position alone's reach, within appearance_reach and the lost
        // track's grown gate; the first frame's look is rough (cosine 0.28
        // to their own), the later ones clear.
        let mut ids = Vec::new();
        for k in 100..130u64 {
            let t = k as f64 * 0.1;
            let blur = if k == 100 { 2.0 } else { 0.1 };
            let seen_again = looking(seen(4, 15.0, 0.0), appearance.then(|| look(0, blur)).flatten());
            step(&mut f, "a", t, a, &[]);
            ids.push(step(&mut f, "b", t + 0.01, b, &[seen_again])[0]);
        }
        (first, ids)
    };
    let (first, ids) = run(true);
    assert_ne!(ids[0], first, "the rough first look does not join");
    assert_eq!(*ids.last().unwrap(), first, "{ids:?}");
    let (first, ids) = run(false);
    assert!(ids.iter().all(|&id| id != first), "{ids:?}");
}

/// A session track that its tracker swapped to someone else (its look
/// turns to another person's) is cut off its fleet track after
/// `split_after` frames, even as its only feed: the fleet id stays with the
/// person it was, not with the track.
#[test]
fn a_session_track_swapped_to_someone_else_leaves_the_fleet_id_behind() {
    let mut f = fuser();
    let a = (0.0, 0.0);
    let mut first = 0;
    for k in 0..20u64 {
        first = step(&mut f, "a", k as f64 * 0.1, a, &[looking(seen(1, 3.0, 0.0), look(0, 0.1))])[0];
    }
    let mut ids = Vec::new();
    for k in 20..30u64 {
        ids.push(step(&mut f, "a", k as f64 * 0.1, a, &[looking(seen(1, 3.0, 0.0), look(2, 0.1))])[0]);
    }
    let split_after = f.config().split_after as usize;
    assert!(ids[..split_after - 1].iter().all(|&id| id == first), "{ids:?}");
    assert!(ids[split_after..].iter().all(|&id| id != first && id != 0), "{ids:?}");
    // A look that is only a little off (cosine above the swap threshold) stays.
    let mut g = fuser();
    let mut ids = Vec::new();
    for k in 0..30u64 {
        let blur = if k < 20 { 0.1 } else { 0.6 };
        ids.push(step(&mut g, "a", k as f64 * 0.1, a, &[looking(seen(1, 3.0, 0.0), look(0, blur))])[0]);
    }
    ids.dedup();
    assert_eq!(ids.len(), 1, "{ids:?}");
}
