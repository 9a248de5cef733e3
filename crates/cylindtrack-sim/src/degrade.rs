//! A robot camera's faults, on top of the clean renders: the degraded-sensor
//! suite. Each condition is named, seeded and combinable with the others:
//!
//! - `blur`: motion blur along the camera's turn (the whole panorama) and
//!   along each person's own motion in the image, over the exposure;
//! - `noise`: a dim scene's shot noise (Poisson, drawn as its Gaussian
//!   limit) and read noise, after the camera's gain brings it back up;
//! - `flicker`: the exposure changing from frame to frame;
//! - `jpeg`: compression at a quality drawn from 30-60 for every frame;
//! - `occlusion`: a pillar covering one person for 3-15 frames;
//! - `drop`: frames the camera never delivers.
//!
//! The ground truth stays the scene's: an occluded person is still there,
//! and a dropped frame's people still moved. What was done to each frame is
//! [`FrameEffects`], written beside the frames (`degradations.txt`), so an
//! evaluation can score every condition on its own frames.
//!
//! Each condition draws from its own random stream, per frame, so adding a
//! condition changes nothing the others did, and one frame's effects do not
//! depend on which frames were rendered before it.

use super::raster::{background, far_to_near, figure_pixels, fog_of, paint_blurred};
use super::sequence::{SimFrame, SimSequence, stream};
use cylindtrack_core::geometry::{ErpFrame, wrap};
use cylindtrack_eval::{Error, Result};
use image::{Rgb, RgbImage};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::collections::{BTreeMap, BTreeSet};
use std::f64::consts::TAU;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One fault of the suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Condition {
    Blur,
    Noise,
    Flicker,
    Jpeg,
    Occlusion,
    Drop,
}

impl Condition {
    /// Every condition, in the order they act on a frame.
    pub const ALL: [Condition; 6] =
        [Condition::Occlusion, Condition::Blur, Condition::Flicker, Condition::Noise, Condition::Jpeg, Condition::Drop];

    /// The name options and files use.
    pub fn name(self) -> &'static str {
        match self {
            Condition::Blur => "blur",
            Condition::Noise => "noise",
            Condition::Flicker => "flicker",
            Condition::Jpeg => "jpeg",
            Condition::Occlusion => "occlusion",
            Condition::Drop => "drop",
        }
    }

    fn stream_purpose(self) -> u64 {
        100 + Condition::ALL.iter().position(|c| *c == self).expect("listed") as u64
    }
}

/// How long the sensor integrates, as a fraction of the frame interval: a
/// dim scene's auto-exposure keeps the shutter open nearly all of it.
pub const EXPOSURE_FRACTION: f64 = 0.8;
/// How much light a dim corridor gives the sensor, relative to the clean
/// renders' scene.
pub const LOW_LIGHT: f64 = 0.25;
/// Photo-electrons a pixel collects at full scale in good light; at
/// [`LOW_LIGHT`] a mid-grey pixel holds about 125, so its shot noise is
/// about 9 % of its value.
pub const FULL_WELL_ELECTRONS: f64 = 1000.0;
/// The sensor's read noise, electrons.
pub const READ_NOISE_ELECTRONS: f64 = 3.0;
/// Spread of the exposure from frame to frame (log-normal sigma), and its
/// bounds.
pub const FLICKER_SIGMA: f64 = 0.2;
pub const FLICKER_RANGE: (f64, f64) = (0.6, 1.6);
/// The JPEG qualities a frame is compressed at (inclusive).
pub const JPEG_QUALITY: (u8, u8) = (30, 60);
/// Chance, per visible person and frame, that an occlusion starts, and its
/// length in frames (inclusive).
pub const OCCLUSION_START: f64 = 0.01;
pub const OCCLUSION_FRAMES: (u64, u64) = (3, 15);
/// Chance that the camera drops a frame.
pub const DROP_PROBABILITY: f64 = 0.05;
/// The occluder's colour (a concrete pillar).
const OCCLUDER: [u8; 3] = [88, 84, 80];

/// Which conditions are on, and the seed they draw from.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Degradations {
    pub conditions: BTreeSet<Condition>,
    pub seed: u64,
}

impl Degradations {
    /// `blur,noise,...`, `all`, or `clean` (none); `field` names the option
    /// in the message.
    pub fn parse(field: &str, text: &str, seed: u64) -> Result<Self> {
        let mut conditions = BTreeSet::new();
        for name in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match name {
                "all" => conditions.extend(Condition::ALL),
                "clean" | "none" => {}
                _ => match Condition::ALL.iter().find(|c| c.name() == name) {
                    Some(c) => {
                        conditions.insert(*c);
                    }
                    None => {
                        let known: Vec<&str> = Condition::ALL.iter().map(|c| c.name()).collect();
                        return Err(Error::invalid(
                            field,
                            format!("unknown condition {name:?}; known: {}, all, clean", known.join(", ")),
                        ));
                    }
                },
            }
        }
        Ok(Degradations { conditions, seed })
    }

    pub fn has(&self, c: Condition) -> bool {
        self.conditions.contains(&c)
    }

    pub fn is_clean(&self) -> bool {
        self.conditions.is_empty()
    }

    fn rng(&self, c: Condition, sequence: &str, frame: u64) -> ChaCha8Rng {
        stream(self.seed ^ frame.wrapping_mul(0x2545_f491_4f6c_dd1d), sequence, c.stream_purpose())
    }
}

/// A person hidden behind an occluder in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occluder {
    /// The GT id of the person covered.
    pub person: u64,
    /// Longitude of the occluder's axis, radians (the person's).
    pub theta: f64,
    /// Half its angular width, radians (wider than the person).
    pub half_width: f64,
    pub y_top: f64,
    pub y_bottom: f64,
}

/// What the suite does to one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameEffects {
    pub index: u64,
    /// Blur of the whole panorama from the camera's turn, pixels.
    pub camera_blur_px: f64,
    /// Blur of each person along their motion in the image, pixels, by GT id.
    pub person_blur_px: BTreeMap<u64, f64>,
    /// The exposure's factor this frame (1 without flicker).
    pub exposure: f64,
    /// Whether the scene is dim and noisy.
    pub low_light: bool,
    pub jpeg_quality: Option<u8>,
    pub occluders: Vec<Occluder>,
    /// The camera never delivered this frame.
    pub dropped: bool,
}

/// Every frame's effects, in order. Occlusions run across frames, so they
/// are planned over the whole sequence.
pub fn plan(sequence: &SimSequence, d: &Degradations) -> Vec<FrameEffects> {
    let ppr = sequence.frame.width / TAU;
    let mut running: BTreeMap<u64, u64> = BTreeMap::new();
    let mut previous_theta: BTreeMap<u64, f64> = BTreeMap::new();
    let mut out = Vec::with_capacity(sequence.frames.len());
    for f in &sequence.frames {
        let mut e = FrameEffects { index: f.index, exposure: 1.0, ..FrameEffects::default() };
        let thetas: BTreeMap<u64, f64> =
            f.figures.iter().filter_map(|fig| Some((fig.person?, fig.projection.theta))).collect();
        if d.has(Condition::Blur) {
            e.camera_blur_px = f.ego_yaw.abs() * ppr * EXPOSURE_FRACTION;
            for (&person, &theta) in &thetas {
                // The image motion of a person already holds the camera's turn.
                let moved = previous_theta.get(&person).map_or(f.ego_yaw.abs(), |&before| wrap(theta - before).abs());
                e.person_blur_px.insert(person, moved * ppr * EXPOSURE_FRACTION);
            }
        }
        if d.has(Condition::Flicker) {
            let mut rng = d.rng(Condition::Flicker, &sequence.name, f.index);
            let z: f64 = Normal::new(0.0, FLICKER_SIGMA).expect("positive sigma").sample(&mut rng);
            e.exposure = z.exp().clamp(FLICKER_RANGE.0, FLICKER_RANGE.1);
        }
        e.low_light = d.has(Condition::Noise);
        if d.has(Condition::Jpeg) {
            let mut rng = d.rng(Condition::Jpeg, &sequence.name, f.index);
            e.jpeg_quality = Some(rng.random_range(JPEG_QUALITY.0..=JPEG_QUALITY.1));
        }
        if d.has(Condition::Occlusion) {
            let mut rng = d.rng(Condition::Occlusion, &sequence.name, f.index);
            // One that just ended does not start again at once: each
            // occlusion is one run of frames.
            let ended: BTreeSet<u64> = running.iter().filter(|(_, left)| **left == 0).map(|(p, _)| *p).collect();
            running.retain(|_, left| *left > 0);
            for g in f.gt.iter().filter(|g| g.visibility > 0.5 && !ended.contains(&g.id)) {
                if !running.contains_key(&g.id) && rng.random_bool(OCCLUSION_START) {
                    running.insert(g.id, rng.random_range(OCCLUSION_FRAMES.0..=OCCLUSION_FRAMES.1));
                }
            }
            for (person, left) in running.iter_mut() {
                *left -= 1;
                let Some(fig) = f.figures.iter().find(|fig| fig.person == Some(*person)) else { continue };
                let p = &fig.projection;
                // A pillar from above the frame to below the person's feet:
                // nothing person-shaped, so a detector that finds the person
                // has not just found the pillar.
                let margin = 0.15 * (p.y_bottom - p.y_top);
                e.occluders.push(Occluder {
                    person: *person,
                    theta: p.theta,
                    half_width: p.half_width * 1.4,
                    y_top: 0.0,
                    y_bottom: p.y_bottom + margin,
                });
            }
        }
        if d.has(Condition::Drop) {
            let mut rng = d.rng(Condition::Drop, &sequence.name, f.index);
            e.dropped = f.index > 1 && rng.random_bool(DROP_PROBABILITY);
        }
        previous_theta = thetas;
        out.push(e);
    }
    out
}

/// The frame as the faulty camera delivers it (its compression decoded
/// again); `None` when it was dropped.
pub fn render_degraded(
    frame: &ErpFrame,
    f: &SimFrame,
    effects: &FrameEffects,
    sequence: &str,
    d: &Degradations,
) -> Result<Option<RgbImage>> {
    if effects.dropped {
        return Ok(None);
    }
    let img = sensor_image(frame, f, effects, sequence, d);
    let Some(quality) = effects.jpeg_quality else { return Ok(Some(img)) };
    let bytes = jpeg(&img, quality, f.index)?;
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map_err(|e| Error::Internal(format!("cannot decode frame {}: {e}", f.index)))?;
    Ok(Some(decoded.to_rgb8()))
}

fn jpeg(img: &RgbImage, quality: u8, index: u64) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
        .encode_image(img)
        .map_err(|e| Error::Internal(format!("cannot encode frame {index}: {e}")))?;
    Ok(bytes)
}

/// The picture the sensor reads out, before compression.
fn sensor_image(frame: &ErpFrame, f: &SimFrame, effects: &FrameEffects, sequence: &str, d: &Degradations) -> RgbImage {
    let mut img = background(frame, f);
    blur_rows(&mut img, effects.camera_blur_px);
    for k in far_to_near(f) {
        let fig = &f.figures[k];
        let blur = fig.person.and_then(|p| effects.person_blur_px.get(&p)).copied().unwrap_or(effects.camera_blur_px);
        paint_blurred(&mut img, frame, fog_of(fig), blur, |put| figure_pixels(frame, fig, put));
    }
    for o in &effects.occluders {
        // Opaque: the clean renderer's haze shows what is behind a figure,
        // which here is the person the occluder hides.
        paint_blurred(&mut img, frame, 0.0, effects.camera_blur_px, |put| {
            let ppr = frame.width / TAU;
            let centre = frame.x_of_theta(o.theta);
            let half = o.half_width * ppr;
            let (w, h) = (frame.width as i64, frame.height as u32);
            for xi in (centre - half).floor() as i64..=(centre + half).ceil() as i64 {
                let column = xi.rem_euclid(w) as u32;
                for y in o.y_top.max(0.0).floor() as u32..(o.y_bottom.min(frame.height).ceil().max(0.0) as u32).min(h) {
                    put(column, y, OCCLUDER);
                }
            }
        });
    }
    if effects.exposure != 1.0 {
        for p in img.pixels_mut() {
            p.0 = p.0.map(|v| (v as f64 * effects.exposure).round().clamp(0.0, 255.0) as u8);
        }
    }
    if effects.low_light {
        let mut rng = d.rng(Condition::Noise, sequence, f.index);
        let unit = Normal::new(0.0f64, 1.0).expect("unit normal");
        let scale = LOW_LIGHT * FULL_WELL_ELECTRONS;
        for p in img.pixels_mut() {
            p.0 = p.0.map(|v| {
                let electrons = v as f64 / 255.0 * scale;
                let noisy =
                    electrons + electrons.sqrt() * unit.sample(&mut rng) + READ_NOISE_ELECTRONS * unit.sample(&mut rng);
                (noisy / scale * 255.0).round().clamp(0.0, 255.0) as u8
            });
        }
    }
    img
}

/// Writes the degraded frames as `<dir>/img1/NNNNNN.jpg` (a dropped frame
/// has no file; a compressed one is written at its own quality, the others
/// at the clean renders' 88) and `<dir>/degradations.txt`; calls `written`
/// after each frame. Answers the files written.
pub fn write_frames(
    sequence: &SimSequence,
    dir: &Path,
    d: &Degradations,
    mut written: impl FnMut(usize),
) -> Result<Vec<PathBuf>> {
    let effects = plan(sequence, d);
    let img_dir = dir.join("img1");
    std::fs::create_dir_all(&img_dir).map_err(|e| Error::io(&img_dir, e))?;
    let mut paths = Vec::new();
    for (k, (f, e)) in sequence.frames.iter().zip(&effects).enumerate() {
        if !e.dropped {
            let img = sensor_image(&sequence.frame, f, e, &sequence.name, d);
            let bytes = jpeg(&img, e.jpeg_quality.unwrap_or(super::raster::JPEG_QUALITY), f.index)?;
            let path = img_dir.join(format!("{:06}.jpg", f.index));
            std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
            paths.push(path);
        }
        written(k + 1);
    }
    let path = dir.join("degradations.txt");
    std::fs::write(&path, effects_text(&effects)).map_err(|e| Error::io(&path, e))?;
    Ok(paths)
}

/// Box blur of `length` pixels along each row, the panorama wrapping at
/// the seam.
fn blur_rows(img: &mut RgbImage, length: f64) {
    let n = length.round() as i64;
    if n <= 1 {
        return;
    }
    let (w, h) = (img.width() as i64, img.height());
    let half = n / 2;
    let mut row = vec![[0u32; 3]; w as usize];
    for y in 0..h {
        for x in 0..w {
            row[x as usize] = img.get_pixel(x as u32, y).0.map(u32::from);
        }
        for x in 0..w {
            let mut sum = [0u32; 3];
            for k in 0..n {
                let c = row[(x - half + k).rem_euclid(w) as usize];
                for (total, v) in sum.iter_mut().zip(c) {
                    *total += v;
                }
            }
            img.put_pixel(x as u32, y, Rgb(sum.map(|s| ((s as f64) / n as f64).round() as u8)));
        }
    }
}

/// `degradations.txt`: one line per frame,
/// `frame,dropped,camera_blur_px,exposure,low_light,jpeg_quality,occluded`
/// (quality 0 when not compressed; the occluded GT ids `;`-separated).
pub fn effects_text(effects: &[FrameEffects]) -> String {
    let mut out = String::from("frame,dropped,camera_blur_px,exposure,low_light,jpeg_quality,occluded\n");
    for e in effects {
        let occluded: Vec<String> = e.occluders.iter().map(|o| o.person.to_string()).collect();
        let _ = writeln!(
            out,
            "{},{},{:.3},{:.4},{},{},{}",
            e.index,
            e.dropped as u8,
            e.camera_blur_px,
            e.exposure,
            e.low_light as u8,
            e.jpeg_quality.unwrap_or(0),
            occluded.join(";")
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::render_frame;
    use crate::{ScenarioConfig, simulate};

    /// A small turning scene (a quarter of the renders' width, to keep the
    /// debug build quick; 10 fps, so a turn moves the quarter-width frame
    /// by as many pixels a frame as the full one at 30): the camera sweeps,
    /// people walk.
    fn scene(frames: u64) -> SimSequence {
        let mut config = ScenarioConfig::named("turning").unwrap();
        config.frame = ErpFrame::new(512.0, 120.0).unwrap();
        config.fps = 10.0;
        config.frames = frames;
        simulate(&config, 4).unwrap()
    }

    fn suite(text: &str, seed: u64) -> Degradations {
        Degradations::parse("--degrade", text, seed).unwrap()
    }

    fn pixels(img: &RgbImage) -> Vec<f64> {
        img.pixels().flat_map(|p| p.0.map(f64::from)).collect()
    }

    #[test]
    fn a_clean_suite_renders_exactly_the_clean_frames() {
        let seq = scene(6);
        let clean = suite("clean", 1);
        for (f, e) in seq.frames.iter().zip(plan(&seq, &clean)) {
            let img = render_degraded(&seq.frame, f, &e, &seq.name, &clean).unwrap().unwrap();
            assert_eq!(img, render_frame(&seq.frame, f), "frame {}", f.index);
        }
    }

    #[test]
    fn names_parse_and_a_wrong_one_is_named_with_its_option() {
        assert_eq!(suite("all", 0).conditions.len(), Condition::ALL.len());
        assert_eq!(suite("blur, jpeg", 0).conditions, BTreeSet::from([Condition::Blur, Condition::Jpeg]));
        assert!(suite("clean", 0).is_clean());
        let err = Degradations::parse("--degrade", "blur,fog", 0).unwrap_err().to_string();
        assert!(err.contains("--degrade") && err.contains("\"fog\"") && err.contains("occlusion"), "{err}");
    }

    #[test]
    fn the_same_seed_gives_the_same_frames_and_conditions_do_not_disturb_each_other() {
        let seq = scene(30);
        let a = plan(&seq, &suite("all", 7));
        assert_eq!(a, plan(&seq, &suite("all", 7)));
        assert_ne!(a, plan(&seq, &suite("all", 8)));
        let flicker_alone = plan(&seq, &suite("flicker", 7));
        let exposures = |p: &[FrameEffects]| p.iter().map(|e| e.exposure).collect::<Vec<_>>();
        assert_eq!(exposures(&a), exposures(&flicker_alone));
        let f = &seq.frames[10];
        let all = suite("all", 7);
        let once = render_degraded(&seq.frame, f, &a[10], &seq.name, &all).unwrap();
        let again = render_degraded(&seq.frame, f, &a[10], &seq.name, &all).unwrap();
        assert_eq!(once, again);
    }

    #[test]
    fn blur_follows_the_cameras_turn_and_smooths_the_rows() {
        let seq = scene(60);
        let blur = suite("blur", 1);
        let effects = plan(&seq, &blur);
        let ppr = seq.frame.width / TAU;
        let turning = seq.frames.iter().zip(&effects).filter(|(f, _)| f.ego_yaw.abs() * ppr * EXPOSURE_FRACTION > 3.0);
        let mut checked = 0;
        for (f, e) in turning {
            assert!((e.camera_blur_px - f.ego_yaw.abs() * ppr * EXPOSURE_FRACTION).abs() < 1e-9);
            let sharp = render_frame(&seq.frame, f);
            let smeared = render_degraded(&seq.frame, f, e, &seq.name, &blur).unwrap().unwrap();
            // Horizontal contrast: the sum of differences between neighbours in a row.
            let contrast = |img: &RgbImage| {
                let mut sum = 0.0;
                for y in 0..img.height() {
                    for x in 1..img.width() {
                        let (a, b) = (img.get_pixel(x - 1, y).0, img.get_pixel(x, y).0);
                        sum += (0..3).map(|k| (a[k] as f64 - b[k] as f64).abs()).sum::<f64>();
                    }
                }
                sum
            };
            assert!(contrast(&smeared) < 0.9 * contrast(&sharp), "frame {}", f.index);
            checked += 1;
        }
        assert!(checked > 5, "the camera turned in {checked} frames");
    }

    #[test]
    fn low_light_noise_has_the_shot_and_read_noise_of_the_sensor_model() {
        let seq = scene(2);
        let noise = suite("noise", 3);
        let f = &seq.frames[1];
        let e = &plan(&seq, &noise)[1];
        let clean = pixels(&render_frame(&seq.frame, f));
        let noisy = pixels(&render_degraded(&seq.frame, f, e, &seq.name, &noise).unwrap().unwrap());
        // Against the model: a value v holds v / 255 * LOW_LIGHT * FULL_WELL
        // electrons, so its noise is sqrt(electrons + read^2), scaled back.
        let scale = LOW_LIGHT * FULL_WELL_ELECTRONS;
        let (mut z2, mut bias, mut n) = (0.0, 0.0, 0.0);
        for (c, d) in clean.iter().zip(&noisy) {
            if *c < 40.0 || *c > 215.0 {
                continue; // clipping at 0 and 255 shrinks the spread there
            }
            let electrons = c / 255.0 * scale;
            let sigma = (electrons + READ_NOISE_ELECTRONS.powi(2)).sqrt() / scale * 255.0;
            z2 += ((d - c) / sigma).powi(2);
            bias += d - c;
            n += 1.0;
        }
        let spread = (z2 / n).sqrt();
        assert!((0.9..1.1).contains(&spread), "noise {spread} of the model's");
        assert!((bias / n).abs() < 0.5, "brightness kept: {}", bias / n);
    }

    #[test]
    fn flicker_scales_the_exposure_and_jpeg_compresses_at_30_to_60() {
        let seq = scene(60);
        let effects = plan(&seq, &suite("flicker,jpeg", 5));
        let exposures: Vec<f64> = effects.iter().map(|e| e.exposure).collect();
        assert!(exposures.iter().all(|x| (FLICKER_RANGE.0..=FLICKER_RANGE.1).contains(x)));
        assert!(exposures.iter().any(|x| *x < 0.9) && exposures.iter().any(|x| *x > 1.1), "{exposures:?}");
        let qualities: BTreeSet<u8> = effects.iter().map(|e| e.jpeg_quality.unwrap()).collect();
        assert!(qualities.iter().all(|q| (30..=60).contains(q)) && qualities.len() > 10, "{qualities:?}");
        let only_flicker = suite("flicker", 5);
        let e = &plan(&seq, &only_flicker)[20];
        let f = &seq.frames[20];
        let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
        let ratio = mean(pixels(&render_degraded(&seq.frame, f, e, &seq.name, &only_flicker).unwrap().unwrap()))
            / mean(pixels(&render_frame(&seq.frame, f)));
        assert!((ratio - e.exposure).abs() < 0.05 * e.exposure, "{ratio} vs {}", e.exposure);
    }

    #[test]
    fn occlusions_cover_one_person_for_3_to_15_frames() {
        let seq = scene(300);
        let occlusion = suite("occlusion", 2);
        let effects = plan(&seq, &occlusion);
        // Runs of consecutive frames per person.
        let mut runs: BTreeMap<u64, Vec<u64>> = BTreeMap::new();
        let mut open: BTreeMap<u64, u64> = BTreeMap::new();
        for e in &effects {
            let now: BTreeSet<u64> = e.occluders.iter().map(|o| o.person).collect();
            for p in &now {
                *open.entry(*p).or_default() += 1;
            }
            for (p, n) in open.clone() {
                if !now.contains(&p) {
                    runs.entry(p).or_default().push(n);
                    open.remove(&p);
                }
            }
        }
        let lengths: Vec<u64> = runs.values().flatten().copied().collect();
        assert!(lengths.len() > 5, "{lengths:?}");
        assert!(lengths.iter().all(|n| (1..=15).contains(n)), "{lengths:?}");
        assert!(lengths.iter().filter(|n| **n >= 3).count() * 10 >= lengths.len() * 8, "{lengths:?}");
        // The person's box is the occluder's colour where it stands.
        let (e, f) = effects.iter().zip(&seq.frames).find(|(e, _)| !e.occluders.is_empty()).unwrap();
        let img = render_degraded(&seq.frame, f, e, &seq.name, &occlusion).unwrap().unwrap();
        let o = e.occluders[0];
        let g = f.gt.iter().find(|g| g.id == o.person).unwrap();
        let (x, y) = ((g.bbox.x + g.bbox.w / 2.0).rem_euclid(seq.frame.width), g.bbox.y + g.bbox.h / 2.0);
        assert_eq!(img.get_pixel(x as u32, y as u32).0, OCCLUDER);
    }

    #[test]
    fn dropped_frames_have_no_file_and_are_listed() {
        let seq = scene(120);
        let drop = suite("drop", 9);
        let dir = tempfile::tempdir().unwrap();
        let written = write_frames(&seq, dir.path(), &drop, |_| {}).unwrap();
        let effects = plan(&seq, &drop);
        let dropped: Vec<u64> = effects.iter().filter(|e| e.dropped).map(|e| e.index).collect();
        assert!(!dropped.is_empty() && dropped.len() < 20, "{dropped:?}");
        assert_eq!(written.len() + dropped.len(), seq.frames.len());
        for index in &dropped {
            assert!(!dir.path().join(format!("img1/{index:06}.jpg")).exists());
        }
        let listed = std::fs::read_to_string(dir.path().join("degradations.txt")).unwrap();
        let from_file: Vec<u64> = listed
            .lines()
            .skip(1)
            .filter(|l| l.split(',').nth(1) == Some("1"))
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect();
        assert_eq!(from_file, dropped);
    }
}
