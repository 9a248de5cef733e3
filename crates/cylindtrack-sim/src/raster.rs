//! Rendered frames: a plain ERP picture of the simulated scene (sky,
//! ground with range rings, people as shaded figures painted far to near),
//! so that boxes can be drawn over something that looks like the scene.

use super::camera::elevation_of_row;
use super::sequence::{Figure, SimFrame, SimSequence};
use cylindtrack_core::geometry::ErpFrame;
use cylindtrack_eval::{Error, Result};
use image::{Rgb, RgbImage};
use std::collections::BTreeMap;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

fn mix(a: [u8; 3], b: [u8; 3], t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    [0, 1, 2].map(|k| (a[k] as f64 * (1.0 - t) + b[k] as f64 * t).round() as u8)
}

fn shade(c: [u8; 3], k: f64) -> [u8; 3] {
    c.map(|v| (v as f64 * k).clamp(0.0, 255.0) as u8)
}

/// The picture of one frame.
pub fn render_frame(frame: &ErpFrame, f: &SimFrame) -> RgbImage {
    let mut img = background(frame, f);
    for k in far_to_near(f) {
        let fig = &f.figures[k];
        paint_blurred(&mut img, frame, fog_of(fig), 0.0, |put| figure_pixels(frame, fig, put));
    }
    img
}

/// Sky and ground, with range rings, as the camera's tilt shows them.
pub(crate) fn background(frame: &ErpFrame, f: &SimFrame) -> RgbImage {
    let (w, h) = (frame.width as u32, frame.height as u32);
    let mut img = RgbImage::new(w, h);
    let ppr = frame.width / TAU;
    for x in 0..w {
        let theta = TAU * ((x as f64 + 0.5) / frame.width - 0.5);
        // the horizon follows the camera's tilt in this direction
        let tilt = f.pose.pitch * theta.cos() + f.pose.roll * theta.sin();
        for y in 0..h {
            let elevation = elevation_of_row(frame, y as f64 + 0.5) + tilt;
            let c = if elevation > 0.0 {
                mix([200, 222, 240], [110, 160, 215], elevation / 0.7)
            } else {
                let range = f.pose.height / (-elevation).tan().max(1e-6);
                let ring = (range % 2.0).min(2.0 - range % 2.0) * ppr * (-elevation).tan().powi(2) / f.pose.height;
                let ground = mix([150, 145, 130], [95, 100, 85], (range / 12.0).min(1.0));
                if ring < 0.6 && range < 12.0 { shade(ground, 0.82) } else { ground }
            };
            img.put_pixel(x, y, Rgb(c));
        }
    }
    img
}

/// The figures' indices, farthest first: nearer ones are painted over them.
pub(crate) fn far_to_near(f: &SimFrame) -> Vec<usize> {
    let mut order: Vec<usize> = (0..f.figures.len()).collect();
    order.sort_by(|&a, &b| f.figures[b].projection.range.total_cmp(&f.figures[a].projection.range));
    order
}

/// How much of the background shows through a figure at its range (a
/// little haze with distance).
pub(crate) fn fog_of(fig: &Figure) -> f64 {
    (fig.projection.range / 25.0).min(0.5)
}

/// Calls `put(column, row, colour)` for every pixel `fig` covers, its
/// column wrapped onto the frame, with the figure's own shading (before
/// fog).
pub(crate) fn figure_pixels(frame: &ErpFrame, fig: &Figure, mut put: impl FnMut(u32, u32, [u8; 3])) {
    let (w, h) = (frame.width as u32, frame.height as u32);
    let ppr = frame.width / TAU;
    let p = &fig.projection;
    let half = p.half_width * ppr;
    let x_center = frame.x_of_theta(p.theta);
    let (top, bottom) = (p.y_top, p.y_bottom);
    let height = bottom - top;
    let x0 = (x_center - half).floor() as i64;
    let x1 = (x_center + half).ceil() as i64;
    for xi in x0..=x1 {
        let u = (xi as f64 + 0.5 - x_center) / half.max(0.5);
        if u.abs() > 1.0 {
            continue;
        }
        let column = xi.rem_euclid(w as i64) as u32;
        let light = 0.55 + 0.45 * (1.0 - u * u).sqrt();
        let y0 = top.max(0.0).floor() as u32;
        let y1 = bottom.min(frame.height).ceil().max(0.0) as u32;
        for y in y0..y1.min(h) {
            let v = (y as f64 + 0.5 - top) / height;
            let colour = match fig.look {
                None => Some([120, 120, 125]),
                Some(look) => {
                    if v < 0.13 {
                        ((u.abs() < 0.55) && ((v - 0.065) / 0.065).powi(2) + (u / 0.55).powi(2) <= 1.0)
                            .then_some(look.skin)
                    } else if v < 0.52 {
                        (u.abs() < 0.95).then_some(look.shirt)
                    } else {
                        // two legs with a gap between them
                        (u.abs() < 0.8 && u.abs() > 0.08).then_some(look.trousers)
                    }
                }
            };
            if let Some(c) = colour {
                put(column, y, shade(c, light));
            }
        }
    }
}

/// Paints what `draw` puts over what is there, through `fog`; smeared by
/// `length` pixels along the row and blended by its coverage when that is
/// more than a pixel (the degraded-sensor suite's motion blur).
pub(crate) fn paint_blurred(
    img: &mut RgbImage,
    frame: &ErpFrame,
    fog: f64,
    length: f64,
    draw: impl FnOnce(&mut dyn FnMut(u32, u32, [u8; 3])),
) {
    let n = length.round() as i64;
    if n <= 1 {
        draw(&mut |column, y, lit| {
            let old = img.get_pixel(column, y).0;
            img.put_pixel(column, y, Rgb(mix(lit, old, fog)));
        });
        return;
    }
    let w = frame.width as i64;
    let mut layer: BTreeMap<(u32, u32), [u8; 3]> = BTreeMap::new();
    draw(&mut |column, y, lit| {
        layer.insert((y, column), lit);
    });
    let half = n / 2;
    let mut smeared: BTreeMap<(u32, u32), ([f64; 3], f64)> = BTreeMap::new();
    for (&(y, column), lit) in &layer {
        for k in 0..n {
            let x = (column as i64 - half + k).rem_euclid(w) as u32;
            let e = smeared.entry((y, x)).or_insert(([0.0; 3], 0.0));
            for (sum, v) in e.0.iter_mut().zip(lit) {
                *sum += *v as f64 / n as f64;
            }
            e.1 += 1.0 / n as f64;
        }
    }
    for ((y, column), (sum, coverage)) in smeared {
        let coverage = coverage.min(1.0);
        let colour = sum.map(|s| (s / coverage.max(1e-9)).round().clamp(0.0, 255.0) as u8);
        let old = img.get_pixel(column, y).0;
        let painted = mix(colour, old, fog);
        img.put_pixel(column, y, Rgb(mix(old, painted, coverage)));
    }
}

/// The JPEG quality clean frames are written at.
pub const JPEG_QUALITY: u8 = 88;

/// Writes every frame as `<dir>/img1/000001.jpg`...
pub fn write_frames(sequence: &SimSequence, dir: &Path) -> Result<Vec<PathBuf>> {
    write_frames_with_progress(sequence, dir, |_| {})
}

/// [`write_frames`], calling `written` after each frame (a progress bar).
pub fn write_frames_with_progress(
    sequence: &SimSequence,
    dir: &Path,
    mut written: impl FnMut(usize),
) -> Result<Vec<PathBuf>> {
    let img_dir = dir.join("img1");
    std::fs::create_dir_all(&img_dir).map_err(|e| Error::io(&img_dir, e))?;
    let mut paths = Vec::with_capacity(sequence.frames.len());
    for f in &sequence.frames {
        let img = render_frame(&sequence.frame, f);
        let path = img_dir.join(format!("{:06}.jpg", f.index));
        let file = std::fs::File::create(&path).map_err(|e| Error::io(&path, e))?;
        let mut out = std::io::BufWriter::new(file);
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
            .encode_image(&img)
            .map_err(|e| Error::Internal(format!("cannot encode {}: {e}", path.display())))?;
        paths.push(path);
        written(paths.len());
    }
    Ok(paths)
}
