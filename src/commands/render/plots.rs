//! The figures, drawn with plotters into an RGB buffer and written as PNG
//! by the `image` crate. Text uses DejaVu Sans compiled into the binary,
//! so drawing needs no system fonts.

use super::{SequenceView, TrackerRun};
use crate::Result;
use crate::commands::accuracy::Headline;
use crate::commands::figure::{err, fonts, save_image, save_png};
use crate::eval::data::trackeval_iou;
use crate::eval::lsap::linear_sum_assignment;
use crate::geometry::{BBox, ErpFrame, wrap};
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// A colour per track id, spread around the hue circle by the golden
/// ratio so that neighbouring ids differ.
pub fn id_colour(id: u64) -> RGBColor {
    let h = (id as f64 * 0.618_033_988_75).fract();
    let (s, l) = (0.75, if id.is_multiple_of(2) { 0.42 } else { 0.52 });
    let q = if l < 0.5 { l * (1.0 + s) } else { l + s - l * s };
    let p = 2.0 * l - q;
    let channel = |t: f64| {
        let t = t.rem_euclid(1.0);
        let v = if t < 1.0 / 6.0 {
            p + (q - p) * 6.0 * t
        } else if t < 0.5 {
            q
        } else if t < 2.0 / 3.0 {
            p + (q - p) * (2.0 / 3.0 - t) * 6.0
        } else {
            p
        };
        (v * 255.0).round() as u8
    };
    RGBColor(channel(h + 1.0 / 3.0), channel(h), channel(h - 1.0 / 3.0))
}

fn longitude(frame: &ErpFrame, b: &BBox) -> f64 {
    wrap(frame.theta_of_x(b.x_center())).to_degrees()
}

/// Polylines of `(longitude, frame)`, broken where the path jumps across
/// the seam or skips frames (no line across the whole plot).
fn polylines(points: &[(u64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut last: Option<(u64, f64)> = None;
    for &(f, lon) in points {
        let joined = last.is_some_and(|(lf, ll)| f == lf + 1 && (lon - ll).abs() < 180.0);
        if !joined {
            out.push(Vec::new());
        }
        out.last_mut().expect("pushed above").push((lon, f as f64));
        last = Some((f, lon));
    }
    out
}

/// Where CLEAR counts an ID switch: per frame, GT matched to tracks at
/// IoU >= 0.5 with the previous frame's pairs preferred (TrackEval's
/// rule); a switch is a GT whose matched id differs from its last one.
/// Returns `(frame, gt id, longitude)`.
pub fn id_switches(view: &SequenceView, run: &TrackerRun) -> Vec<(u64, u64, f64)> {
    let mut gt_by_frame: BTreeMap<u64, Vec<(u64, BBox)>> = BTreeMap::new();
    for r in &view.gt {
        gt_by_frame.entry(r.frame).or_default().push((r.id, r.bbox));
    }
    let mut previous: BTreeMap<u64, u64> = BTreeMap::new();
    let mut last_matched: BTreeMap<u64, u64> = BTreeMap::new();
    let mut out = Vec::new();
    for step in &run.steps {
        let Some(gts) = gt_by_frame.get(&step.frame) else {
            previous.clear();
            continue;
        };
        let tracks = &step.tracks;
        let (n, m) = (gts.len(), tracks.len());
        let mut cost = vec![0.0; n * m];
        for (i, (gid, gb)) in gts.iter().enumerate() {
            for (j, t) in tracks.iter().enumerate() {
                let iou = trackeval_iou(gb, &t.bbox);
                if iou >= 0.5 - f64::EPSILON {
                    let bonus = if previous.get(gid) == Some(&t.id) { 1000.0 } else { 0.0 };
                    cost[i * m + j] = -(iou + bonus);
                }
            }
        }
        let mut now = BTreeMap::new();
        for (i, j) in linear_sum_assignment(n, m, &cost) {
            if cost[i * m + j] < 0.0 {
                let (gid, gb) = gts[i];
                let tid = tracks[j].id;
                if last_matched.get(&gid).is_some_and(|&l| l != tid) {
                    out.push((step.frame, gid, longitude(&view.frame, &gb)));
                }
                last_matched.insert(gid, tid);
                now.insert(gid, tid);
            }
        }
        previous = now;
    }
    out
}

fn caption(run: &TrackerRun, switches: usize) -> String {
    let h = Headline::of(&run.metrics);
    format!(
        "{}: IDF1 {:.1}, HOTA {:.1}, {} ID switches, BCIC {}",
        run.preset,
        h.idf1,
        h.hota,
        switches,
        h.bcic.map_or("-".into(), |b| format!("{b:.1}"))
    )
}

/// Longitude against frame, one panel per run.
pub fn spacetime(view: &SequenceView, runs: &[TrackerRun], path: &Path) -> Result<()> {
    let panel = (760u32, 920u32);
    let size = (panel.0 * runs.len() as u32, panel.1 + 40);
    let mut gt_paths: BTreeMap<u64, Vec<(u64, f64)>> = BTreeMap::new();
    for r in &view.gt {
        gt_paths.entry(r.id).or_default().push((r.frame, longitude(&view.frame, &r.bbox)));
    }
    save_png(path, size, |root| {
        let (title, body) = root.split_vertically(40);
        title
            .titled(
                &format!("{}: longitude over time (seam at +-180 deg; grey: ground truth, x: ID switch)", view.name),
                ("sans-serif", 20),
            )
            .map_err(err)?;
        for (area, run) in body.split_evenly((1, runs.len())).iter().zip(runs) {
            let switches = id_switches(view, run);
            let mut chart = ChartBuilder::on(area)
                .caption(caption(run, switches.len()), ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(-180f64..180f64, 0f64..view.length as f64 + 1.0)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("longitude (degrees)")
                .y_desc("frame")
                .x_labels(9)
                .y_labels(10)
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_label_formatter(&|v| format!("{v:.0}"))
                .light_line_style(RGBColor(235, 235, 235))
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(err)?;
            for points in gt_paths.values() {
                for line in polylines(points) {
                    chart.draw_series(LineSeries::new(line, RGBColor(200, 200, 200).stroke_width(6))).map_err(err)?;
                }
            }
            let mut paths: BTreeMap<u64, Vec<(u64, f64)>> = BTreeMap::new();
            for s in &run.steps {
                for t in &s.tracks {
                    paths.entry(t.id).or_default().push((s.frame, longitude(&view.frame, &t.bbox)));
                }
            }
            for (id, points) in &paths {
                for line in polylines(points) {
                    chart.draw_series(LineSeries::new(line, id_colour(*id).stroke_width(2))).map_err(err)?;
                }
            }
            chart
                .draw_series(switches.iter().map(|&(f, _, lon)| Cross::new((lon, f as f64), 6, BLACK.stroke_width(2))))
                .map_err(err)?;
        }
        Ok(())
    })
}

/// The first run's tracks on the ground plane around the robot.
pub fn topdown(view: &SequenceView, run: &TrackerRun, path: &Path) -> Result<()> {
    let extent = 10.5;
    // yaw of the camera relative to the robot's first frame
    let mut yaw = BTreeMap::new();
    let mut acc = 0.0;
    for f in 1..=view.length {
        acc += view.ego.get(&f).copied().unwrap_or(0.0);
        yaw.insert(f, acc);
    }
    save_png(path, (860, 900), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{}: {} tracks lifted to the ground (X = r sin theta, Z = r cos theta)", view.name, run.preset),
                ("sans-serif", 18),
            )
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-extent..extent, -extent..extent)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("X (m, right of the robot's start heading)")
            .y_desc("Z (m, ahead)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .light_line_style(RGBColor(240, 240, 240))
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(err)?;
        for r in [2.0, 4.0, 6.0, 8.0, 10.0] {
            let ring: Vec<(f64, f64)> = (0..=120)
                .map(|k| {
                    let a = k as f64 / 120.0 * std::f64::consts::TAU;
                    (r * a.sin(), r * a.cos())
                })
                .collect();
            chart.draw_series(LineSeries::new(ring, RGBColor(215, 215, 215))).map_err(err)?;
            chart
                .draw_series(std::iter::once(Text::new(format!("{r} m"), (0.1, r + 0.1), ("sans-serif", 12))))
                .map_err(err)?;
        }
        // the seam (theta = +-pi) behind the camera at the first frame
        chart
            .draw_series(DashedLineSeries::new(vec![(0.0, 0.0), (0.0, -extent)], 8, 6, RED.stroke_width(2)))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new("seam (frame 1)", (0.2, -extent + 0.4), ("sans-serif", 14))))
            .map_err(err)?;
        if let Some(world) = &view.gt_world {
            chart
                .draw_series(world.iter().map(|&(_, _, x, z)| Circle::new((x, z), 2, RGBColor(200, 200, 200).filled())))
                .map_err(err)?;
        }
        let mut trails: BTreeMap<u64, Vec<(f64, f64)>> = BTreeMap::new();
        for s in &run.steps {
            let psi = yaw.get(&s.frame).copied().unwrap_or(0.0);
            for t in &s.tracks {
                if let Some(r) = t.depth {
                    let a = t.theta + psi;
                    trails.entry(t.id).or_default().push((r * a.sin(), r * a.cos()));
                }
            }
        }
        for (id, points) in &trails {
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 2, id_colour(*id).filled()))).map_err(err)?;
            if let Some(&last) = points.last() {
                chart
                    .draw_series(std::iter::once(Text::new(format!("{id}"), last, ("sans-serif", 13))))
                    .map_err(err)?;
            }
        }
        chart
            .draw_series(std::iter::once(Polygon::new(
                vec![(0.0, 0.45), (-0.25, -0.25), (0.25, -0.25)],
                BLACK.filled(),
            )))
            .map_err(err)?;
        Ok(())
    })
}

/// Frame `index` with the run's boxes; each box is drawn as its pieces in
/// the image, so a box on the seam appears at both edges, each labelled.
pub fn frame_with_boxes(
    view: &SequenceView,
    run: &TrackerRun,
    index: u64,
    mut img: image::RgbImage,
    path: &Path,
) -> Result<()> {
    fonts();
    let (w, h) = img.dimensions();
    let header = 36u32;
    {
        let root = BitMapBackend::with_buffer(&mut img, (w, h)).into_drawing_area();
        let step = run.steps.iter().find(|s| s.frame == index);
        for t in step.map(|s| s.tracks.as_slice()).unwrap_or(&[]) {
            let colour = id_colour(t.id);
            for piece in t.bbox.pieces_in_frame(&view.frame) {
                let (x0, y0) = (piece.x.round() as i32, piece.y.round() as i32);
                let (x1, y1) = ((piece.x + piece.w).round() as i32 - 1, (piece.y + piece.h).round() as i32);
                root.draw(&Rectangle::new([(x0, y0), (x1, y1)], colour.stroke_width(3))).map_err(err)?;
                let label = format!("{}", t.id);
                let ty = (y0 - 20).max(0);
                let tw = 10 * label.len() as i32 + 8;
                let tx = x0.min(w as i32 - tw).max(0);
                root.draw(&Rectangle::new([(tx, ty), (tx + tw, ty + 19)], colour.filled())).map_err(err)?;
                root.draw(&Text::new(label, (tx + 4, ty + 1), ("sans-serif", 16).into_font().color(&WHITE)))
                    .map_err(err)?;
            }
        }
        root.present().map_err(err)?;
    }
    let mut out = image::RgbImage::from_pixel(w, h + header, image::Rgb([255, 255, 255]));
    image::imageops::overlay(&mut out, &img, 0, header as i64);
    {
        let root = BitMapBackend::with_buffer(&mut out, (w, h + header)).into_drawing_area();
        let (bar, _) = root.split_vertically(header);
        bar.draw(&Text::new(
            format!(
                "{} frame {index}: {} tracks and IDs (a box on the seam is drawn at both edges)",
                view.name, run.preset
            ),
            (10, 8),
            ("sans-serif", 20),
        ))
        .map_err(err)?;
        root.present().map_err(err)?;
    }
    save_image(&out, path)
}
