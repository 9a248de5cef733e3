//! `bench accuracy --sweep`: the one-factor parameter sweeps of the
//! paper's parameter analysis (docs/method.md §10: lambda_z, the depth filter's
//! noise scales, tau_m, [tau_l, tau_h], lambda_theta), `cylindtrack`
//! against `deptr` at each value, over the whole suite, with the `gated`
//! preset (not in the paper) beside them; and the BCIC window sweep of its
//! `fig:params` (f).
//!
//! Each value is applied to every tracker as a setting override, as the
//! paper's table reports both of its trackers at every value (for `gated`
//! the value replaces its own setting, e.g. its smoother depth filter). `deptr` associates on raw
//! depth, so the depth filter's noise scales cannot change it: its column
//! is constant there by construction.

use super::{Headline, parallel};
use crate::commands::figure::{err, save_png};
use crate::eval::{self, EvalOptions, Metrics, bcic};
use crate::sim::SimSequence;
use crate::tracker::TrackerConfig;
use crate::{Error, Result};
use plotters::prelude::*;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::Path;

/// One swept parameter: its values as labels and setting overrides.
#[derive(Debug, Clone)]
pub struct Param {
    pub key: &'static str,
    pub title: &'static str,
    pub values: Vec<(String, Vec<String>)>,
}

/// The paper's grid (docs/method.md §10).
pub fn params() -> Vec<Param> {
    let one = |key: &'static str, title: &'static str, values: &[f64]| Param {
        key,
        title,
        values: values.iter().map(|v| (format!("{v:.2}"), vec![format!("{key}={v}")])).collect(),
    };
    let mut noise: Vec<(String, Vec<String>)> =
        [0.0, 0.2, 0.5, 0.8].iter().map(|v| (format!("Qd x{v}"), vec![format!("depth_q_scale={v}")])).collect();
    noise.push(("default".into(), Vec::new()));
    noise.extend([0.0, 0.2, 0.5, 0.8].iter().map(|v| (format!("Rd x{v}"), vec![format!("depth_r_scale={v}")])));
    vec![
        one("lambda_z", "(a) lambda_z", &[0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0]),
        Param { key: "depth_noise", title: "(e) depth filter noise", values: noise },
        one("tau_match", "(b) tau_m", &[0.5, 0.6, 0.7, 0.8, 0.9, 1.0]),
        Param {
            key: "thresholds",
            title: "(c) [tau_l, tau_h]",
            values: [(0.0, 0.1), (0.1, 0.2), (0.2, 0.3), (0.1, 0.4), (0.1, 0.5), (0.3, 0.5), (0.2, 0.6)]
                .iter()
                .map(|(l, h)| (format!("[{l:.2}, {h:.2}]"), vec![format!("tau_low={l}"), format!("tau_high={h}")]))
                .collect(),
        },
        one("lambda_theta", "(d) lambda_theta", &[0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0]),
    ]
}

/// Every tracker at one value.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Point {
    pub value: String,
    pub cylindtrack: Headline,
    pub deptr: Headline,
    pub gated: Headline,
}

#[derive(Debug, Clone)]
pub struct SweepReport {
    pub params: Vec<(Param, Vec<Point>)>,
    /// `(Delta, BCIC of each of TRACKERS)` at their own settings.
    pub bcic_window: Vec<(u64, [Option<f64>; 3])>,
}

const TRACKERS: [&str; 3] = ["cylindtrack", "deptr", "gated"];

pub fn run(
    suite: &[SimSequence],
    options: &EvalOptions,
    threads: usize,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<SweepReport> {
    let params = params();
    let mut configs: Vec<(String, TrackerConfig)> = Vec::new();
    for p in &params {
        for (label, overrides) in &p.values {
            for t in TRACKERS {
                let config = TrackerConfig::named(t)?.with_overrides(overrides.iter().map(String::as_str))?;
                configs.push((format!("{} {} {t}", p.key, label), config));
            }
        }
    }
    let jobs: Vec<(usize, usize)> = (0..configs.len()).flat_map(|c| (0..suite.len()).map(move |s| (c, s))).collect();
    let per_seq = parallel(jobs, threads, |&(c, s)| {
        let m = super::evaluate(&configs[c].1, &suite[s], options)?;
        if s + 1 == suite.len() {
            progress(&configs[c].0);
        }
        Ok(m)
    })?;
    let combined: Vec<Metrics> =
        (0..configs.len()).map(|c| eval::combine("all", &per_seq[c * suite.len()..(c + 1) * suite.len()])).collect();
    let mut k = 0;
    let mut out = Vec::new();
    for p in params {
        let mut points = Vec::new();
        for (label, _) in &p.values {
            points.push(Point {
                value: label.clone(),
                cylindtrack: Headline::of(&combined[k]),
                deptr: Headline::of(&combined[k + 1]),
                gated: Headline::of(&combined[k + 2]),
            });
            k += TRACKERS.len();
        }
        out.push((p, points));
    }
    let window_options = EvalOptions { bcic_sweep: bcic::SWEEP_DELTAS.to_vec(), ..options.clone() };
    let mut window = Vec::new();
    for t in TRACKERS {
        let config = TrackerConfig::named(t)?;
        let all = parallel(suite.iter().collect(), threads, |s| super::evaluate(&config, s, &window_options))?;
        window.push(eval::combine("all", &all).bcic_sweep);
    }
    let pct = |b: &bcic::Bcic| b.value().map(|v| 100.0 * v);
    let bcic_window = (0..window[0].len())
        .map(|k| (window[0][k].0, [pct(&window[0][k].1), pct(&window[1][k].1), pct(&window[2][k].1)]))
        .collect();
    Ok(SweepReport { params: out, bcic_window })
}

/// The paper's table layout: each cell `cylindtrack / deptr`, then `gated`.
pub fn markdown(report: &SweepReport) -> String {
    let mut out = String::from(
        "## One-factor parameter sweeps (cylindtrack / deptr, and gated, whole suite)\n\n\
         | param | value | HOTA | IDF1 | AssA | BCIC | gated HOTA | gated IDF1 | gated BCIC |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    let b = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    for (p, points) in &report.params {
        for pt in points {
            let (c, d, g) = (&pt.cylindtrack, &pt.deptr, &pt.gated);
            let _ = writeln!(
                out,
                "| {} | {} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} / {:.2} | {} / {} | {:.2} | {:.2} | {} |",
                p.key,
                pt.value,
                c.hota,
                d.hota,
                c.idf1,
                d.idf1,
                c.ass_a,
                d.ass_a,
                b(c.bcic),
                b(d.bcic),
                g.hota,
                g.idf1,
                b(g.bcic),
            );
        }
    }
    out.push_str(
        "\n### BCIC by window (L = 2 Delta + 1)\n\n\
         | Delta | L | cylindtrack | deptr | gain | gated |\n|---|---|---|---|---|---|\n",
    );
    for (d, [c, p, g]) in &report.bcic_window {
        let gain = match (c, p) {
            (Some(c), Some(p)) => format!("{:+.2}", c - p),
            _ => "-".into(),
        };
        let _ = writeln!(out, "| {d} | {} | {} | {} | {gain} | {} |", 2 * d + 1, b(*c), b(*p), b(*g));
    }
    out
}

pub fn json_report(report: &SweepReport) -> Value {
    json!({
        "params": report.params.iter().map(|(p, points)| json!({"param": p.key, "points": points})).collect::<Vec<_>>(),
        "bcic_window": report
            .bcic_window
            .iter()
            .map(|(d, [c, p, g])| json!({"delta": d, "cylindtrack": c, "deptr": p, "gated": g}))
            .collect::<Vec<_>>(),
    })
}

/// A figure like the paper's `fig:params`: panels (a)-(e) draw
/// cylindtrack's HOTA, IDF1 and AssA over each sweep with bars for the
/// IDF1 difference to deptr, and gated's IDF1 dashed; panel (f) the BCIC
/// window sweep.
pub fn plot(report: &SweepReport, path: &Path) -> Result<()> {
    params_figure(report, path).map_err(|e| Error::Internal(format!("plot: {e}")))
}

/// The sweep figure: panels (a)-(e) and the BCIC window (f).
fn params_figure(report: &SweepReport, path: &Path) -> Result<()> {
    let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44)];
    save_png(path, (1500, 900), |root| {
        let areas = root.split_evenly((2, 3));
        let mut order: Vec<usize> = (0..report.params.len()).collect();
        order.sort_by_key(|&k| report.params[k].0.title);
        for (slot, &k) in order.iter().enumerate() {
            let (param, points) = &report.params[k];
            let n = points.len();
            let values: Vec<[f64; 3]> =
                points.iter().map(|p| [p.cylindtrack.hota, p.cylindtrack.idf1, p.cylindtrack.ass_a]).collect();
            let gaps: Vec<f64> = points.iter().map(|p| p.cylindtrack.idf1 - p.deptr.idf1).collect();
            let gated: Vec<f64> = points.iter().map(|p| p.gated.idf1).collect();
            let lo = values.iter().flatten().chain(&gated).copied().fold(f64::INFINITY, f64::min).min(0.0);
            let hi = values.iter().flatten().chain(&gated).copied().fold(f64::NEG_INFINITY, f64::max);
            let gap_lo = gaps.iter().copied().fold(0.0, f64::min);
            let gap_hi = gaps.iter().copied().fold(0.0, f64::max).max(1.0);
            let labels: Vec<String> =
                points.iter().map(|p| p.value.replace(['[', ']'], "").replace(", ", "/")).collect();
            let mut chart = ChartBuilder::on(&areas[slot])
                .caption(param.title, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(45)
                .y_label_area_size(45)
                .right_y_label_area_size(60)
                .build_cartesian_2d(-0.5f64..n as f64 - 0.5, lo..hi + 5.0)
                .map_err(err)?
                .set_secondary_coord(-0.5f64..n as f64 - 0.5, (gap_lo * 1.2).min(-1.0)..gap_hi * 1.2);
            chart
                .configure_mesh()
                .x_labels(n)
                .x_label_formatter(&|x| {
                    let k = x.round();
                    if (x - k).abs() < 1e-6 && k >= 0.0 {
                        labels.get(k as usize).cloned().unwrap_or_default()
                    } else {
                        String::new()
                    }
                })
                .y_desc("cylindtrack (%)")
                .y_label_formatter(&|v| format!("{v:.0}"))
                .label_style(("sans-serif", 10))
                .light_line_style(RGBColor(240, 240, 240))
                .draw()
                .map_err(err)?;
            chart
                .configure_secondary_axes()
                .y_desc("IDF1: cylindtrack - deptr (bars)")
                .y_label_formatter(&|v| format!("{v:.0}"))
                .label_style(("sans-serif", 10))
                .draw()
                .map_err(err)?;
            chart
                .draw_secondary_series(gaps.iter().enumerate().map(|(i, &g)| {
                    let x = i as f64;
                    Rectangle::new([(x - 0.3, 0.0), (x + 0.3, g)], RGBColor(120, 120, 120).mix(0.3).filled())
                }))
                .map_err(err)?;
            for (m, (name, colour)) in ["HOTA", "IDF1", "AssA"].iter().zip(colours).enumerate() {
                let line: Vec<(f64, f64)> = values.iter().enumerate().map(|(i, v)| (i as f64, v[m])).collect();
                chart
                    .draw_series(LineSeries::new(line.clone(), colour.stroke_width(2)))
                    .map_err(err)?
                    .label(*name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
                chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, colour.filled()))).map_err(err)?;
            }
            let gated_line: Vec<(f64, f64)> = gated.iter().enumerate().map(|(i, &v)| (i as f64, v)).collect();
            let gated_colour = RGBColor(148, 103, 189);
            chart
                .draw_series(DashedLineSeries::new(gated_line, 6, 4, gated_colour.stroke_width(2)))
                .map_err(err)?
                .label("gated IDF1")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], gated_colour.stroke_width(2)));
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .label_font(("sans-serif", 11))
                .background_style(WHITE.mix(0.8))
                .border_style(RGBColor(200, 200, 200))
                .draw()
                .map_err(err)?;
        }
        // (f) BCIC against the window length L = 2 Delta + 1
        let w = &report.bcic_window;
        let ls: Vec<f64> = w.iter().map(|(d, _)| (2 * d + 1) as f64).collect();
        let top = w.iter().flat_map(|(_, v)| v.map(|b| b.unwrap_or(0.0))).fold(0.0, f64::max);
        let mut chart = ChartBuilder::on(&areas[5])
            .caption("(f) BCIC by window length L", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(45)
            .y_label_area_size(45)
            .build_cartesian_2d(0f64..ls.last().copied().unwrap_or(1.0) + 10.0, 0f64..top + 10.0)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("L = 2 Delta + 1 (frames)")
            .y_desc("BCIC")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 11))
            .light_line_style(RGBColor(240, 240, 240))
            .draw()
            .map_err(err)?;
        let trackers = [("cylindtrack", colours[0]), ("deptr", colours[1]), ("gated", RGBColor(148, 103, 189))];
        for (k, (name, colour)) in trackers.into_iter().enumerate() {
            let line: Vec<(f64, f64)> = w.iter().zip(&ls).filter_map(|((_, v), &l)| v[k].map(|b| (l, b))).collect();
            chart
                .draw_series(LineSeries::new(line.clone(), colour.stroke_width(2)))
                .map_err(err)?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
            chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, colour.filled()))).map_err(err)?;
        }
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 11))
            .background_style(WHITE.mix(0.8))
            .border_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(err)?;
        Ok(())
    })
}
