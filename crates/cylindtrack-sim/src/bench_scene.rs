//! The tracker benchmark's scene (docs/benchmarks.md): a 3840x1920 panorama with
//! N objects moving at constant velocity (up to 3 px/frame per axis), box
//! noise sigma 1 px, 5 % of detections dropped, scores uniform in [0.3, 1].
//! Objects wrap around the seam horizontally and bounce vertically.

use cylindtrack_core::geometry::{BBox, ErpFrame};
use cylindtrack_core::tracker::Detection;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub struct BenchScene {
    pub frame: ErpFrame,
    /// Detections of frames 1..=len, index 0 is frame 1.
    pub frames: Vec<Vec<Detection>>,
}

impl BenchScene {
    /// MOTChallenge 7-column text (`frame,-1,x,y,w,h,score`), the form the
    /// Python harness reads.
    pub fn to_mot(&self) -> String {
        let mut out = String::new();
        for (i, dets) in self.frames.iter().enumerate() {
            for d in dets {
                let b = &d.bbox;
                out.push_str(&format!("{},-1,{:.3},{:.3},{:.3},{:.3},{:.4}\n", i + 1, b.x, b.y, b.w, b.h, d.score));
            }
        }
        out
    }
}

pub fn bench_scene(objects: usize, frames: usize, seed: u64) -> BenchScene {
    let frame = ErpFrame { width: 3840.0, height: 1920.0 };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 1.0).expect("valid sigma");
    struct Object {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        vx: f64,
        vy: f64,
    }
    let mut objects: Vec<Object> = (0..objects)
        .map(|_| {
            let h = rng.random_range(40.0..160.0);
            Object {
                x: rng.random_range(0.0..frame.width),
                y: rng.random_range(0.0..frame.height - h),
                w: h * rng.random_range(0.3..0.6),
                h,
                vx: rng.random_range(-3.0..3.0),
                vy: rng.random_range(-3.0..3.0),
            }
        })
        .collect();
    let mut out = Vec::with_capacity(frames);
    for _ in 0..frames {
        let mut dets = Vec::with_capacity(objects.len());
        for o in &mut objects {
            o.x = (o.x + o.vx).rem_euclid(frame.width);
            o.y += o.vy;
            if o.y < 0.0 || o.y + o.h > frame.height {
                o.vy = -o.vy;
                o.y = o.y.clamp(0.0, frame.height - o.h);
            }
            if rng.random_bool(0.05) {
                continue;
            }
            let b = BBox::new(
                o.x + noise.sample(&mut rng),
                o.y + noise.sample(&mut rng),
                (o.w + noise.sample(&mut rng)).max(2.0),
                (o.h + noise.sample(&mut rng)).max(2.0),
            );
            dets.push(Detection::new(b, rng.random_range(0.3..=1.0)));
        }
        out.push(dets);
    }
    BenchScene { frame, frames: out }
}
