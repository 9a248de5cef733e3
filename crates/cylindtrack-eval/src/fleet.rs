//! Fleet metrics on the ground plane: fleet tracks against the people by
//! map distance, at each evaluation step.
//!
//! - CLEAR and Identity at a distance threshold `d`: the similarity of a
//!   person and a track `m` metres apart is `max(0, 1 - m / (2 d))`, so
//!   TrackEval's 0.5 similarity threshold is exactly `m <= d` (the way
//!   MOTChallenge's 3-D and multi-camera ground-plane benchmarks turn
//!   distances into matches).
//! - HOTA over the same similarity, so its alphas 0.05..0.95 cover distances
//!   from 1.9 d down to 0.1 d.
//! - Hand-offs kept: at a step where the set of robots that see a person
//!   differs from the set at the person's previous step (one robot takes
//!   over from another, a second robot joins, the person comes back in
//!   another robot's view), with the person matched at both steps, the
//!   share of such changes across which the matched fleet id is the same.
//! - Duplicates: person-steps on which two fleet tracks or more lie within
//!   `d` of the person and nearer to them than to anyone else.
//!
//! Matches for the last two are the optimal assignment within `d` at each
//! step (the same solver every metric uses), independent of CLEAR's
//! preference for last step's matches.

use super::clear::{self, Clear};
use super::data::{SequenceData, Timestep};
use super::hota::{self, Hota};
use super::identity::{self, Identity};
use super::lsap::linear_sum_assignment;
use crate::{Error, Result};
use cylindtrack_core::geometry::ErpFrame;
use std::collections::BTreeMap;
use std::path::Path;

/// A person or a fleet track at one step, map metres.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundPoint {
    pub id: u64,
    pub x: f64,
    pub y: f64,
}

/// One evaluation step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FleetStep {
    pub time: f64,
    /// The people some robot sees, with the robots that do.
    pub people: Vec<(GroundPoint, Vec<u32>)>,
    pub tracks: Vec<GroundPoint>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FleetMetrics {
    pub threshold_m: f64,
    pub steps: usize,
    pub idf1: f64,
    pub idp: f64,
    pub idr: f64,
    pub mota: f64,
    pub hota: f64,
    pub deta: f64,
    pub assa: f64,
    pub idsw: u64,
    pub tp: u64,
    pub fn_: u64,
    pub fp: u64,
    /// Robot-set changes with the person matched on both sides.
    pub handoffs: u64,
    pub handoffs_kept: u64,
    /// Share of hand-offs kept, percent (`NaN` without any).
    pub handoffs_kept_percent: f64,
    pub person_steps: u64,
    pub duplicated_steps: u64,
    /// Share of person-steps with a duplicate, percent.
    pub duplicates_percent: f64,
}

impl FleetMetrics {
    /// Every figure by name (`NaN` as `null`).
    pub fn to_json(&self) -> serde_json::Value {
        let num = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        serde_json::json!({
            "threshold_m": self.threshold_m, "steps": self.steps,
            "idf1": num(self.idf1), "idp": num(self.idp), "idr": num(self.idr), "mota": num(self.mota),
            "hota": num(self.hota), "deta": num(self.deta), "assa": num(self.assa),
            "idsw": self.idsw, "tp": self.tp, "fn": self.fn_, "fp": self.fp,
            "handoffs": self.handoffs, "handoffs_kept": self.handoffs_kept,
            "handoffs_kept_percent": num(self.handoffs_kept_percent),
            "person_steps": self.person_steps, "duplicated_steps": self.duplicated_steps,
            "duplicates_percent": num(self.duplicates_percent),
        })
    }
}

fn relabel(labels: &mut Vec<u64>, index: &mut BTreeMap<u64, usize>, id: u64) -> usize {
    *index.entry(id).or_insert_with(|| {
        labels.push(id);
        labels.len() - 1
    })
}

fn distance(a: &GroundPoint, b: &GroundPoint) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

/// Evaluates fleet tracks against the people at `threshold_m` metres.
pub fn evaluate_fleet(steps: &[FleetStep], threshold_m: f64) -> Result<FleetMetrics> {
    if !(threshold_m.is_finite() && threshold_m > 0.0) {
        return Err(Error::invalid("threshold", format!("must be a positive distance, got {threshold_m}")));
    }
    let (mut gt_labels, mut tr_labels) = (Vec::new(), Vec::new());
    let (mut gt_index, mut tr_index) = (BTreeMap::new(), BTreeMap::new());
    let mut timesteps = Vec::with_capacity(steps.len());
    let (mut num_gt, mut num_tr) = (0, 0);
    let mut handoffs = 0u64;
    let mut kept = 0u64;
    let mut duplicated = 0u64;
    // Per person: the robots at its previous step and whom it matched then.
    let mut previous: BTreeMap<u64, (Vec<u32>, Option<u64>)> = BTreeMap::new();
    for step in steps {
        let similarity: Vec<f64> = step
            .people
            .iter()
            .flat_map(|(p, _)| step.tracks.iter().map(move |t| (1.0 - distance(p, t) / (2.0 * threshold_m)).max(0.0)))
            .collect();
        let ts = Timestep {
            gt_ids: step.people.iter().map(|(p, _)| relabel(&mut gt_labels, &mut gt_index, p.id)).collect(),
            tracker_ids: step.tracks.iter().map(|t| relabel(&mut tr_labels, &mut tr_index, t.id)).collect(),
            gt_boxes: Vec::new(),
            tracker_boxes: Vec::new(),
            similarity,
        };
        num_gt += step.people.len();
        num_tr += step.tracks.len();

        let (n, m) = (step.people.len(), step.tracks.len());
        let cost: Vec<f64> = ts.similarity.iter().map(|&s| if s >= 0.5 { -s } else { 0.0 }).collect();
        let mut matched: Vec<Option<u64>> = vec![None; n];
        for (i, j) in linear_sum_assignment(n, m, &cost) {
            if ts.sim(i, j) >= 0.5 {
                matched[i] = Some(step.tracks[j].id);
            }
        }
        for (i, (person, robots)) in step.people.iter().enumerate() {
            if let Some((before, was)) = previous.get(&person.id)
                && before != robots
                && let (Some(was), Some(now)) = (was, matched[i])
            {
                handoffs += 1;
                if *was == now {
                    kept += 1;
                }
            }
            previous.insert(person.id, (robots.clone(), matched[i]));
        }
        let mut claimed = vec![0u32; n];
        for t in &step.tracks {
            let nearest = step
                .people
                .iter()
                .enumerate()
                .map(|(i, (p, _))| (distance(p, t), i))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            if let Some((d, i)) = nearest
                && d <= threshold_m
            {
                claimed[i] += 1;
            }
        }
        duplicated += claimed.iter().filter(|&&c| c >= 2).count() as u64;
        timesteps.push(ts);
    }
    let data = SequenceData {
        name: "fleet".into(),
        frame: ErpFrame { width: 1.0, height: 1.0 },
        timesteps,
        gt_id_labels: gt_labels,
        tracker_id_labels: tr_labels,
        num_gt_dets: num_gt,
        num_tracker_dets: num_tr,
    };
    let c: Clear = clear::eval_sequence(&data);
    let id: Identity = identity::eval_sequence(&data);
    let h: Hota = hota::eval_sequence(&data);
    let percent = |a: u64, b: u64| if b == 0 { f64::NAN } else { 100.0 * a as f64 / b as f64 };
    Ok(FleetMetrics {
        threshold_m,
        steps: steps.len(),
        idf1: 100.0 * id.idf1,
        idp: 100.0 * id.idp,
        idr: 100.0 * id.idr,
        mota: 100.0 * c.mota,
        hota: 100.0 * Hota::mean_of(&h.hota),
        deta: 100.0 * Hota::mean_of(&h.det_a),
        assa: 100.0 * Hota::mean_of(&h.ass_a),
        idsw: c.idsw,
        tp: c.clr_tp,
        fn_: c.clr_fn,
        fp: c.clr_fp,
        handoffs,
        handoffs_kept: kept,
        handoffs_kept_percent: percent(kept, handoffs),
        person_steps: num_gt as u64,
        duplicated_steps: duplicated,
        duplicates_percent: percent(duplicated, num_gt as u64),
    })
}

/// Step times are matched to the millisecond.
fn time_key(t: f64) -> i64 {
    (t * 1000.0).round() as i64
}

fn parse_number(path: &Path, line: usize, field: &str, text: &str) -> Result<f64> {
    let v: f64 = text.trim().parse().map_err(|_| Error::Parse {
        path: path.to_owned(),
        line,
        reason: format!("{field} {text:?} is not a number"),
    })?;
    if !v.is_finite() {
        return Err(Error::Parse { path: path.to_owned(), line, reason: format!("{field} must be finite, got {v}") });
    }
    Ok(v)
}

fn parse_id(path: &Path, line: usize, text: &str) -> Result<u64> {
    text.trim().parse().map_err(|_| Error::Parse {
        path: path.to_owned(),
        line,
        reason: format!("id {text:?} is not a non-negative integer"),
    })
}

/// `time,id,x,y[,robots]` rows (robots `;`-separated, 1-based), blank
/// lines and `#` comments skipped; `path` names the file in errors.
pub fn parse_points(path: &Path, text: &str) -> Result<Vec<(f64, GroundPoint, Vec<u32>)>> {
    let mut out = Vec::new();
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let row = raw.trim();
        if row.is_empty() || row.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = row.split(',').collect();
        if !(4..=5).contains(&cols.len()) {
            return Err(Error::Parse {
                path: path.to_owned(),
                line,
                reason: format!("expected time,id,x,y[,robots], got {} columns", cols.len()),
            });
        }
        let time = parse_number(path, line, "time", cols[0])?;
        let id = parse_id(path, line, cols[1])?;
        let x = parse_number(path, line, "x", cols[2])?;
        let y = parse_number(path, line, "y", cols[3])?;
        let robots = match cols.get(4).map(|s| s.trim()) {
            None | Some("") => Vec::new(),
            Some(list) => list
                .split(';')
                .map(|r| {
                    r.trim().parse::<u32>().map_err(|_| Error::Parse {
                        path: path.to_owned(),
                        line,
                        reason: format!("robot {r:?} is not a robot number"),
                    })
                })
                .collect::<Result<Vec<u32>>>()?,
        };
        out.push((time, GroundPoint { id, x, y }, robots));
    }
    Ok(out)
}

/// Pairs ground truth and tracks by time: every time either holds is a
/// step (tracks at a time without people are all false positives).
pub fn steps_from(gt: Vec<(f64, GroundPoint, Vec<u32>)>, tracks: Vec<(f64, GroundPoint, Vec<u32>)>) -> Vec<FleetStep> {
    let mut by_time: BTreeMap<i64, FleetStep> = BTreeMap::new();
    for (t, p, robots) in gt {
        let step = by_time.entry(time_key(t)).or_insert_with(|| FleetStep { time: t, ..FleetStep::default() });
        step.people.push((p, robots));
    }
    for (t, p, _) in tracks {
        let step = by_time.entry(time_key(t)).or_insert_with(|| FleetStep { time: t, ..FleetStep::default() });
        step.tracks.push(p);
    }
    by_time.into_values().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(id: u64, x: f64, y: f64) -> GroundPoint {
        GroundPoint { id, x, y }
    }

    fn step(people: Vec<(GroundPoint, Vec<u32>)>, tracks: Vec<GroundPoint>) -> FleetStep {
        FleetStep { time: 0.0, people, tracks }
    }

    #[test]
    fn a_perfect_fleet_scores_full_marks_and_distance_decides_matches() {
        let steps: Vec<FleetStep> = (0..10)
            .map(|k| {
                let x = k as f64;
                step(vec![(p(1, x, 0.0), vec![1]), (p(2, x, 5.0), vec![2])], vec![p(10, x + 0.3, 0.0), p(20, x, 5.2)])
            })
            .collect();
        let m = evaluate_fleet(&steps, 1.0).unwrap();
        assert_eq!((m.idf1, m.mota, m.tp, m.fp, m.fn_), (100.0, 100.0, 20, 0, 0));
        // At 0.25 m person 1's track (0.3 m off) no longer matches.
        let tight = evaluate_fleet(&steps, 0.25).unwrap();
        assert_eq!((tight.tp, tight.fp, tight.fn_), (10, 10, 10));
        assert!((tight.idf1 - 50.0).abs() < 1e-9, "{}", tight.idf1);
        // HOTA falls with the distance: 0.3 m and 0.2 m errors in 2 m.
        assert!(m.hota < 100.0 && m.hota > 80.0, "{}", m.hota);
    }

    #[test]
    fn a_new_id_at_a_hand_off_is_a_lost_hand_off_and_two_ids_on_one_person_a_duplicate() {
        // Person 1 walks from robot 1 to robot 2; the fleet changes its id
        // when robot 2 takes over, and for two steps shows both ids.
        let mut steps = Vec::new();
        for k in 0..6 {
            let robots = if k < 3 { vec![1] } else { vec![2] };
            let tracks = match k {
                0..=2 => vec![p(7, 0.0, 0.0)],
                3 | 4 => vec![p(7, 0.2, 0.0), p(8, -0.1, 0.0)],
                _ => vec![p(8, 0.0, 0.0)],
            };
            steps.push(step(vec![(p(1, 0.0, 0.0), robots)], tracks));
        }
        let m = evaluate_fleet(&steps, 1.0).unwrap();
        assert_eq!(m.handoffs, 1);
        assert_eq!(m.duplicated_steps, 2);
        assert!((m.duplicates_percent - 100.0 * 2.0 / 6.0).abs() < 1e-9);
        // Track 8 is the nearer at step 3: the hand-off went to a new id.
        assert_eq!(m.handoffs_kept, 0);
        // A fleet that keeps id 7 throughout keeps the hand-off.
        let keep: Vec<FleetStep> =
            steps.iter().map(|s| FleetStep { tracks: vec![p(7, 0.0, 0.0)], ..s.clone() }).collect();
        let k = evaluate_fleet(&keep, 1.0).unwrap();
        assert_eq!((k.handoffs, k.handoffs_kept, k.duplicated_steps), (1, 1, 0));
        assert_eq!(k.idsw, 0);
    }

    #[test]
    fn files_are_read_with_named_errors() {
        let path = Path::new("fleet_gt.txt");
        let rows = parse_points(path, "# comment\n0.1,1,2.5,3.5,1;2\n0.1,2,0,0\n").unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].2, vec![1, 2]);
        let e = parse_points(path, "0.1,1,nan,3\n").unwrap_err();
        assert!(e.to_string().contains("fleet_gt.txt:1: x must be finite"), "{e}");
        let e = parse_points(path, "0.1,1,2\n").unwrap_err();
        assert!(e.to_string().contains("columns"), "{e}");
        let steps = steps_from(rows, parse_points(path, "0.1,5,2.5,3.5\n0.2,5,2.5,3.5\n").unwrap());
        assert_eq!(steps.len(), 2);
        assert_eq!(steps[1].people.len(), 0);
        assert!(evaluate_fleet(&steps, 0.0).is_err());
    }
}
