//! `bench accuracy --robustness`: one tracker configuration against another
//! on held-out seeds, in every scenario under the conditions a deployment
//! varies (frame rate, detector noise and misses, crowd density, walking
//! speed, robot turning, ego input, seam padding, depth noise).
//!
//! The point is evidence that a new association is better and not merely
//! tuned to the published suite: settings are chosen on the suite's seeds
//! ([`TUNING_SEEDS`]) and reported on seeds never used for a choice
//! ([`HELD_OUT_SEEDS`]). Each cell is one variant of one scenario; its
//! margins are candidate minus baseline per seed, given as the mean and
//! the sample standard deviation over seeds, and its values are the seeds
//! combined as TrackEval combines sequences.

use super::{Headline, SUITE_SEEDS, evaluate};
use crate::eval::{self, EvalOptions, Metrics};
use crate::sim::{self, ScenarioConfig, SimSequence};
use crate::tracker::TrackerConfig;
use crate::{Error, Result};
use serde_json::{Value, json};
use std::fmt::Write as _;

/// Seeds the `gated` preset's settings were chosen on (the published suite's).
pub const TUNING_SEEDS: [u64; 3] = SUITE_SEEDS;
/// Seeds looked at once, after the first round of choices: what they
/// showed (two people who each touch an edge joined into one box) led to
/// one more rule of `join_seam_splits`, so they are no longer held out.
pub const VALIDATION_SEEDS: [u64; 6] = [101, 102, 103, 104, 105, 106];
/// Seeds never used for a choice; the default of `--robustness`.
pub const HELD_OUT_SEEDS: [u64; 6] = [201, 202, 203, 204, 205, 206];

/// A deployment condition: a change to every scenario and whether the
/// tracker gets the camera's yaw change.
pub struct Variant {
    pub name: &'static str,
    pub what: &'static str,
    pub apply: fn(&mut ScenarioConfig),
    pub ego_input: bool,
}

/// Bouts of turning in place at 1.2-2.0 rad/s.
fn fast_turns(config: &mut ScenarioConfig) {
    config.robot =
        sim::world::RobotMotion::Turning { rate: (1.2, 2.0), bout: (1.0, 2.5), pause: (1.0, 3.0), accel: 4.0 };
}

/// The conditions, each on its own against the scenario as published.
pub fn variants() -> Vec<Variant> {
    fn same(_: &mut ScenarioConfig) {}
    vec![
        Variant { name: "as published", what: "the scenario as in the suite, 30 fps", apply: same, ego_input: true },
        Variant { name: "10 fps", what: "the same 15 s at 10 fps", apply: |c| super::at_fps(c, 10.0), ego_input: true },
        Variant {
            name: "noisy boxes",
            what: "box jitter 3 % -> 6 % of the box size",
            apply: |c| c.detector.box_jitter *= 2.0,
            ego_input: true,
        },
        Variant {
            name: "misses",
            what: "misses unrelated to occlusion 3 % -> 15 %, 3x the false positives",
            apply: |c| {
                c.detector.miss_rate = 0.15;
                c.detector.false_positives *= 3.0;
            },
            ego_input: true,
        },
        Variant {
            name: "dense",
            what: "twice the walkers and seam crossers",
            apply: |c| {
                c.population.walkers *= 2;
                c.population.seam_crossers *= 2;
            },
            ego_input: true,
        },
        Variant {
            name: "fast walkers",
            what: "walking speed 1.2 -> 1.9 m/s",
            apply: |c| c.population.speed.0 = 1.9,
            ego_input: true,
        },
        Variant {
            name: "fast turns",
            what: "the robot turns in bouts at 1.2-2.0 rad/s in every scenario",
            apply: fast_turns,
            ego_input: true,
        },
        Variant {
            name: "no ego input",
            what: "the tracker is not given the yaw change",
            apply: same,
            ego_input: false,
        },
        Variant {
            name: "fast turns, no ego",
            what: "fast turns and no yaw change given",
            apply: fast_turns,
            ego_input: false,
        },
        Variant {
            name: "seam padding flipped",
            what: "a detector with seam padding where the scenario has none, and none where it has",
            apply: |c| c.detector.seam_padding = !c.detector.seam_padding,
            ego_input: true,
        },
        Variant {
            name: "depth noise x2",
            what: "every part of the monocular depth error doubled",
            apply: |c| {
                let d = &mut c.detector.depth;
                d.frame_scale_sd *= 2.0;
                d.correlated_sd *= 2.0;
                d.white_sd *= 2.0;
            },
            ego_input: true,
        },
    ]
}

/// Candidate minus baseline over seeds.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Margin {
    pub mean: f64,
    pub sd: f64,
    pub min: f64,
    /// Seeds in which the candidate is ahead (strictly).
    pub ahead: usize,
    pub seeds: usize,
}

impl Margin {
    fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let sd = if values.len() > 1 {
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        Margin {
            mean,
            sd,
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            ahead: values.iter().filter(|&&v| v > 0.0).count(),
            seeds: values.len(),
        }
    }
}

/// One variant of one scenario (or `all` of them).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Cell {
    pub variant: String,
    pub scenario: String,
    pub candidate: Headline,
    pub baseline: Headline,
    /// The combined values' differences.
    pub idf1: f64,
    pub bcic: Option<f64>,
    pub hota: f64,
    pub mota: f64,
    /// Per-seed differences (BCIC over the seeds that have crossings).
    pub idf1_seeds: Margin,
    pub bcic_seeds: Option<Margin>,
    pub hota_seeds: Margin,
    pub mota_seeds: Margin,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    pub candidate: String,
    pub baseline: String,
    pub seeds: Vec<u64>,
    pub held_out: bool,
    pub cells: Vec<Cell>,
    pub rules: Vec<super::Criterion>,
}

fn cell(variant: &str, scenario: &str, candidate: &[Metrics], baseline: &[Metrics]) -> Cell {
    let (c, b) = (Headline::of(&eval::combine(scenario, candidate)), Headline::of(&eval::combine(scenario, baseline)));
    let per_seed = |pick: fn(&Headline) -> f64| -> Margin {
        let d: Vec<f64> =
            candidate.iter().zip(baseline).map(|(x, y)| pick(&Headline::of(x)) - pick(&Headline::of(y))).collect();
        Margin::of(&d)
    };
    let bcic_diffs: Vec<f64> = candidate
        .iter()
        .zip(baseline)
        .filter_map(|(x, y)| Some(Headline::of(x).bcic? - Headline::of(y).bcic?))
        .collect();
    Cell {
        variant: variant.to_string(),
        scenario: scenario.to_string(),
        candidate: c,
        baseline: b,
        idf1: c.idf1 - b.idf1,
        bcic: c.bcic.zip(b.bcic).map(|(x, y)| x - y),
        hota: c.hota - b.hota,
        mota: c.mota - b.mota,
        idf1_seeds: per_seed(|h| h.idf1),
        bcic_seeds: (!bcic_diffs.is_empty()).then(|| Margin::of(&bcic_diffs)),
        hota_seeds: per_seed(|h| h.hota),
        mota_seeds: per_seed(|h| h.mota),
    }
}

/// Runs both configurations on every variant x scenario x seed.
pub fn run(
    candidate: (&str, &TrackerConfig),
    baseline: (&str, &TrackerConfig),
    seeds: &[u64],
    frames: Option<u64>,
    threads: usize,
) -> Result<Report> {
    if seeds.is_empty() {
        return Err(Error::invalid("--seeds", "needs at least one seed"));
    }
    let options = EvalOptions::default();
    let variants = variants();
    let mut scenes: Vec<(usize, ScenarioConfig, u64)> = Vec::new();
    for (v, variant) in variants.iter().enumerate() {
        for name in sim::SCENARIOS {
            let mut config = ScenarioConfig::named(name)?;
            (variant.apply)(&mut config);
            if let Some(n) = frames {
                config.frames = n;
            }
            for &seed in seeds {
                scenes.push((v, config.clone(), seed));
            }
        }
    }
    let sequences: Vec<(usize, SimSequence)> =
        super::parallel(scenes, threads, |(v, config, seed)| Ok((*v, sim::simulate(config, *seed)?)))?;
    let configs = |v: usize, config: &TrackerConfig| TrackerConfig {
        ego_compensation: config.ego_compensation && variants[v].ego_input,
        ..config.clone()
    };
    let jobs: Vec<(usize, bool)> = (0..sequences.len()).flat_map(|s| [(s, true), (s, false)]).collect();
    let metrics = super::parallel(jobs, threads, |&(s, is_candidate)| {
        let (v, sequence) = &sequences[s];
        let config = if is_candidate { candidate.1 } else { baseline.1 };
        evaluate(&configs(*v, config), sequence, &options)
    })?;
    let (mut cand, mut base): (Vec<Metrics>, Vec<Metrics>) = (Vec::new(), Vec::new());
    for (k, m) in metrics.into_iter().enumerate() {
        if k % 2 == 0 { cand.push(m) } else { base.push(m) }
    }
    let mut cells = Vec::new();
    let per_scenario = seeds.len();
    let per_variant = per_scenario * sim::SCENARIOS.len();
    for (v, variant) in variants.iter().enumerate() {
        for (k, name) in sim::SCENARIOS.iter().enumerate() {
            let range = v * per_variant + k * per_scenario..v * per_variant + (k + 1) * per_scenario;
            cells.push(cell(variant.name, name, &cand[range.clone()], &base[range]));
        }
        let range = v * per_variant..(v + 1) * per_variant;
        cells.push(cell(variant.name, "all", &cand[range.clone()], &base[range]));
    }
    let held_out = seeds.iter().all(|s| !TUNING_SEEDS.contains(s) && !VALIDATION_SEEDS.contains(s));
    let rules = rules(&cells);
    Ok(Report {
        candidate: candidate.0.to_string(),
        baseline: baseline.0.to_string(),
        seeds: seeds.to_vec(),
        held_out,
        cells,
        rules,
    })
}

/// Issue 16's rules: ahead on IDF1 and BCIC in aggregate and in every
/// scenario as published; never more than 0.5 behind on HOTA or MOTA in
/// any cell; and, reported beside them, ahead on IDF1 in every cell.
pub fn rules(cells: &[Cell]) -> Vec<super::Criterion> {
    let published: Vec<&Cell> = cells.iter().filter(|c| c.variant == "as published").collect();
    let mut out = Vec::new();
    let list = |cells: &[&Cell], pick: &dyn Fn(&Cell) -> String| {
        cells.iter().map(|c| format!("{} {}", c.scenario, pick(c))).collect::<Vec<_>>().join(", ")
    };
    out.push(super::Criterion {
        claim: "IDF1 ahead in aggregate and in every scenario (as published)".into(),
        measured: list(&published, &|c| format!("{:+.2}", c.idf1)),
        holds: published.iter().all(|c| c.idf1 > 0.0),
    });
    out.push(super::Criterion {
        claim: "BCIC ahead in aggregate and in every scenario (as published)".into(),
        measured: list(&published, &|c| c.bcic.map_or("-".into(), |b| format!("{b:+.2}"))),
        holds: published.iter().all(|c| c.bcic.is_some_and(|b| b > 0.0)),
    });
    let worst = |pick: fn(&Cell) -> f64| {
        cells.iter().min_by(|a, b| pick(a).total_cmp(&pick(b))).expect("cells are never empty")
    };
    for (what, pick) in [("HOTA", (|c: &Cell| c.hota) as fn(&Cell) -> f64), ("MOTA", |c: &Cell| c.mota)] {
        let w = worst(pick);
        out.push(super::Criterion {
            claim: format!("{what} never more than 0.5 behind, in any variant and scenario"),
            measured: format!("worst {:+.2} ({}, {})", pick(w), w.variant, w.scenario),
            holds: cells.iter().all(|c| pick(c) >= -0.5),
        });
    }
    for (what, pick) in [("IDF1", (|c: &Cell| Some(c.idf1)) as fn(&Cell) -> Option<f64>), ("BCIC", |c: &Cell| c.bcic)] {
        let behind: Vec<String> = cells
            .iter()
            .filter(|c| pick(c).is_some_and(|v| v <= 0.0))
            .map(|c| format!("{} / {} {:+.2}", c.variant, c.scenario, pick(c).unwrap_or(0.0)))
            .collect();
        out.push(super::Criterion {
            claim: format!("{what} ahead in every variant and scenario"),
            measured: if behind.is_empty() { "every cell".into() } else { format!("behind in: {}", behind.join("; ")) },
            holds: behind.is_empty(),
        });
    }
    out
}

fn margin_cell(m: &Margin) -> String {
    format!("{:+.2} ± {:.2} ({}/{})", m.mean, m.sd, m.ahead, m.seeds)
}

pub fn markdown(report: &Report) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "## `{}` against `{}` under deployment conditions\n\nSeeds {:?} ({}), every scenario, 15 s each. \
         A cell's first number is the difference of the seeds combined (candidate minus baseline); \
         the second is the per-seed difference as mean ± sample sd (seeds ahead / seeds).\n",
        report.candidate,
        report.baseline,
        report.seeds,
        if report.held_out {
            "held out: never used to choose a setting"
        } else {
            "includes seeds that settings were chosen on"
        },
    );
    out.push_str("| condition | scenario | IDF1 | BCIC | HOTA | MOTA | IDF1 cand / base | BCIC cand / base |\n");
    out.push_str("|---|---|---:|---:|---:|---:|---:|---:|\n");
    for c in &report.cells {
        let bcic = match (c.bcic, &c.bcic_seeds) {
            (Some(b), Some(m)) => format!("{b:+.2}; {}", margin_cell(m)),
            _ => "-".into(),
        };
        let bcic_values = match (c.candidate.bcic, c.baseline.bcic) {
            (Some(x), Some(y)) => format!("{x:.2} / {y:.2}"),
            _ => "-".into(),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {:+.2}; {} | {} | {:+.2}; {} | {:+.2}; {} | {:.2} / {:.2} | {} |",
            c.variant,
            c.scenario,
            c.idf1,
            margin_cell(&c.idf1_seeds),
            bcic,
            c.hota,
            margin_cell(&c.hota_seeds),
            c.mota,
            margin_cell(&c.mota_seeds),
            c.candidate.idf1,
            c.baseline.idf1,
            bcic_values,
        );
    }
    out.push_str("\n### Conditions\n\n");
    for v in variants() {
        let _ = writeln!(out, "- **{}**: {}.", v.name, v.what);
    }
    out.push_str("\n### Rules\n\n| rule | measured | holds |\n|---|---|---|\n");
    for r in &report.rules {
        let _ = writeln!(out, "| {} | {} | {} |", r.claim, r.measured, if r.holds { "yes" } else { "**no**" });
    }
    out
}

pub fn json_report(report: &Report) -> Value {
    json!(report)
}

/// `--seeds 1,2,3`.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    text.split(',')
        .map(|s| s.trim().parse::<u64>().map_err(|_| Error::invalid("--seeds", format!("{s:?} is not a whole number"))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn margins_are_the_mean_and_sample_spread_of_the_differences() {
        let m = Margin::of(&[1.0, 3.0, -1.0, 5.0]);
        // mean 2; squared deviations 1 + 1 + 9 + 9 = 20 over n - 1 = 3
        assert_eq!((m.mean, m.min, m.ahead, m.seeds), (2.0, -1.0, 3, 4));
        assert!((m.sd - (20.0f64 / 3.0).sqrt()).abs() < 1e-12);
        let one = Margin::of(&[-0.5]);
        assert_eq!((one.mean, one.sd, one.ahead), (-0.5, 0.0, 0));
    }

    #[test]
    fn held_out_seeds_were_never_tuning_or_validation_seeds() {
        for s in HELD_OUT_SEEDS {
            assert!(!TUNING_SEEDS.contains(&s) && !VALIDATION_SEEDS.contains(&s));
        }
        assert_eq!(parse_seeds("201, 202").unwrap(), vec![201, 202]);
        assert!(parse_seeds("1,,2").unwrap_err().to_string().contains("--seeds"));
    }
}
