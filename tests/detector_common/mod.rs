//! What the detector tests share: the venv and runtime set up once, the
//! Python reference's synthetic models, and test pictures.
#![allow(dead_code)]

use cylindtrack::detector::{self, runtime as ort_runtime};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn setup(script: &str) {
    let status = Command::new("bash").arg(root().join("tools").join(script)).status().expect("bash runs");
    assert!(status.success(), "tools/{script} failed");
}

pub fn python() -> PathBuf {
    crate::tiers::venv_python()
}

pub fn runtime() -> detector::Runtime {
    static READY: OnceLock<()> = OnceLock::new();
    READY.get_or_init(|| setup("setup_ort.sh"));
    ort_runtime::load(None, detector::Provider::Cpu).expect("the runtime loads")
}

/// An in-process service on loopback ports detecting with `model` on one
/// ONNX Runtime thread (the runtime set up first); tests set the batching.
pub fn service_config(model: PathBuf) -> cylindtrack::service::config::ServiceConfig {
    setup("setup_ort.sh");
    let mut c = cylindtrack::service::config::ServiceConfig {
        grpc_addr: "127.0.0.1:0".into(),
        http_addr: "127.0.0.1:0".into(),
        ..Default::default()
    };
    c.detector.model = Some(model);
    c.detector.threads = 1;
    c
}

/// The reference's synthetic models, made once per test binary.
pub fn models() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = Command::new(python())
            .arg(root().join("tools/detector_reference.py"))
            .args(["make-models", "--out"])
            .arg(dir.path())
            .output()
            .expect("the reference runs");
        assert!(out.status.success(), "make-models failed: {}", String::from_utf8_lossy(&out.stderr));
        dir
    })
    .path()
}

/// Smooth random blobs on a gradient: content that moves the synthetic
/// models' outputs, of any size.
pub fn picture(width: u32, height: u32, seed: u64) -> image::RgbImage {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let blobs: Vec<(f64, f64, f64, [f64; 3])> = (0..12)
        .map(|_| {
            let c = [rng.random_range(0.0..255.0), rng.random_range(0.0..255.0), rng.random_range(0.0..255.0)];
            (rng.random_range(0.0..width as f64), rng.random_range(0.0..height as f64), rng.random_range(4.0..40.0), c)
        })
        .collect();
    image::RgbImage::from_fn(width, height, |x, y| {
        let (xf, yf) = (x as f64, y as f64);
        let mut v = [xf / width as f64 * 120.0, yf / height as f64 * 120.0, 60.0];
        for (cx, cy, r, c) in &blobs {
            let w = (-((xf - cx).powi(2) + (yf - cy).powi(2)) / (2.0 * r * r)).exp();
            for k in 0..3 {
                v[k] = v[k] * (1.0 - w) + c[k] * w;
            }
        }
        image::Rgb(v.map(|c| c.round().clamp(0.0, 255.0) as u8))
    })
}
