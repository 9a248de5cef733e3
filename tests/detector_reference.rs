//! The Rust detector pipeline (preprocess, ONNX Runtime, decode, NMS, seam
//! merge) against the independent Python reference
//! `tools/detector_reference.py` (onnxruntime + numpy, written from
//! docs/detector.md), on the same models and images, for every decoder; and
//! batched against one-by-one inference.
//!
//! Needs the project's venv (`tools/setup_venv.sh`) and the ONNX Runtime
//! library (`tools/setup_ort.sh`); both are built when missing.

#[macro_use]
mod tiers;

mod detector_common;

use cylindtrack::detector::{self, Engine, EngineOptions, ModelSpec, RgbFrame};
use cylindtrack::tracker::Detection;
use detector_common::{models, picture, python, root, runtime};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

struct TestImage {
    path: PathBuf,
    frame: RgbFrame,
}

fn images(dir: &Path) -> Vec<TestImage> {
    [(200, 100, 1), (512, 128, 2), (2048, 480, 3), (360, 180, 4)]
        .into_iter()
        .map(|(w, h, seed)| {
            let img = picture(w, h, seed);
            let path = dir.join(format!("img{seed}.png"));
            img.save(&path).unwrap();
            TestImage { path, frame: RgbFrame::new(w as usize, h as usize, img.into_raw()).unwrap() }
        })
        .collect()
}

fn engine(name: &str) -> Engine {
    let model = models().join(format!("{name}.onnx"));
    let spec = Arc::new(ModelSpec::load(&model, None).expect("the reference's contract loads"));
    Engine::load(&runtime(), &model, spec, &EngineOptions::default()).expect("the model loads")
}

#[derive(Debug, serde::Deserialize)]
struct RefDetection {
    x: f64,
    y: f64,
    w: f64,
    h: f64,
    score: f64,
    class: i64,
    depth: Option<f64>,
}

#[derive(Debug, serde::Deserialize)]
struct RefImage {
    detections: Vec<RefDetection>,
}

#[derive(Debug, serde::Deserialize)]
struct RefOutput {
    images: Vec<RefImage>,
}

fn reference(model: &str, images: &[TestImage]) -> Vec<Vec<RefDetection>> {
    let out = Command::new(python())
        .arg(root().join("tools/detector_reference.py"))
        .args(["decode", "--model"])
        .arg(models().join(format!("{model}.onnx")))
        .args(images.iter().map(|i| &i.path))
        .output()
        .expect("the reference runs");
    assert!(out.status.success(), "reference decode failed: {}", String::from_utf8_lossy(&out.stderr));
    let parsed: RefOutput = serde_json::from_slice(&out.stdout).expect("the reference prints JSON");
    parsed.images.into_iter().map(|i| i.detections).collect()
}

fn close(a: f64, b: f64, tolerance: f64) -> bool {
    (a - b).abs() <= tolerance * (1.0 + a.abs().max(b.abs()))
}

fn assert_same(model: &str, image: usize, ours: &[Detection], theirs: &[RefDetection]) {
    assert_eq!(
        ours.len(),
        theirs.len(),
        "{model}, image {image}: {} detections here, {} in the reference",
        ours.len(),
        theirs.len()
    );
    for (k, (o, t)) in ours.iter().zip(theirs).enumerate() {
        let b = &o.bbox;
        let same_box = [(b.x, t.x), (b.y, t.y), (b.w, t.w), (b.h, t.h)].iter().all(|&(p, q)| close(p, q, 1e-5));
        assert!(same_box, "{model}, image {image}, detection {k}: box {b:?} vs reference {t:?}");
        assert!(
            close(o.score, t.score, 1e-5),
            "{model}, image {image}, detection {k}: score {} vs {}",
            o.score,
            t.score
        );
        assert_eq!(o.class, Some(t.class), "{model}, image {image}, detection {k}: class");
        match (o.depth, t.depth) {
            (Some(p), Some(q)) => assert!(close(p, q, 1e-5), "{model}, image {image}, detection {k}: depth {p} vs {q}"),
            (None, None) => {}
            other => panic!("{model}, image {image}, detection {k}: depth {other:?}"),
        }
    }
}

fn check_against_reference(model: &str) {
    let dir = tempfile::tempdir().unwrap();
    let images = images(dir.path());
    let frames: Vec<RgbFrame> = images.iter().map(|i| i.frame.clone()).collect();
    let mut engine = engine(model);
    // one image per call: the same contract whatever the batch
    let ours: Vec<Vec<Detection>> =
        frames.iter().map(|f| engine.detect(std::slice::from_ref(f)).unwrap().remove(0)).collect();
    let theirs = reference(model, &images);
    assert_eq!(theirs.len(), images.len());
    let mut total = 0;
    for (k, (o, t)) in ours.iter().zip(&theirs).enumerate() {
        assert_same(model, k, o, t);
        total += o.len();
    }
    assert!(total > images.len(), "{model}: the images must produce detections to compare ({total})");
}

#[test]
fn yolo_decoder_matches_the_reference() {
    needs!("detector_reference", Pip);
    check_against_reference("yolo");
}

#[test]
fn transposed_yolo_decoder_matches_the_reference() {
    needs!("detector_reference", Pip);
    check_against_reference("yolo_t");
}

#[test]
fn detr_decoder_with_depth_and_seam_padding_matches_the_reference() {
    needs!("detector_reference", Pip);
    check_against_reference("detr");
}

#[test]
fn detr_softmax_decoder_matches_the_reference() {
    needs!("detector_reference", Pip);
    check_against_reference("detr_softmax");
}

#[test]
fn boxes_decoder_matches_the_reference() {
    needs!("detector_reference", Pip);
    check_against_reference("boxes");
}

#[test]
fn fixed_batch_one_model_matches_the_reference() {
    needs!("detector_reference", Pip);
    check_against_reference("boxes_b1");
}

/// Batching must not change what a frame gets (the contract is per image).
fn batched_equals_one_by_one(mut engine: Engine, frames: &[RgbFrame]) {
    let batched = engine.detect(frames).unwrap();
    for (k, frame) in frames.iter().enumerate() {
        let alone = engine.detect(std::slice::from_ref(frame)).unwrap().remove(0);
        assert_eq!(batched[k].len(), alone.len(), "image {k}");
        for (a, b) in batched[k].iter().zip(&alone) {
            for (p, q) in [(a.bbox.x, b.bbox.x), (a.bbox.y, b.bbox.y), (a.bbox.w, b.bbox.w), (a.bbox.h, b.bbox.h)] {
                assert!(close(p, q, 1e-5), "image {k}: {a:?} vs {b:?}");
            }
            assert!(close(a.score, b.score, 1e-5));
            assert_eq!(a.class, b.class);
            assert!(close(a.depth.unwrap_or(0.0), b.depth.unwrap_or(0.0), 1e-5));
        }
    }
}

#[test]
fn batched_and_unbatched_inference_agree_for_every_synthetic_model() {
    needs!("detector_reference", Pip);
    let dir = tempfile::tempdir().unwrap();
    let frames: Vec<RgbFrame> = images(dir.path()).into_iter().map(|i| i.frame).collect();
    for model in ["yolo", "detr", "boxes", "boxes_b1"] {
        batched_equals_one_by_one(engine(model), &frames);
    }
}

#[test]
fn batched_and_unbatched_inference_agree_for_the_reference_detector() {
    needs!("detector_reference", Pip);
    let model = root().join("models/reference/detector.onnx");
    let spec = Arc::new(ModelSpec::load(&model, None).unwrap());
    let engine = Engine::load(&runtime(), &model, spec, &EngineOptions::default()).unwrap();
    let frames: Vec<RgbFrame> = (0..4)
        .map(|k| {
            let img = picture(2048, 480, 10 + k);
            RgbFrame::new(2048, 480, img.into_raw()).unwrap()
        })
        .collect();
    batched_equals_one_by_one(engine, &frames);
}

#[test]
fn a_contract_that_does_not_fit_the_model_is_refused_at_load() {
    needs!("detector_reference", Pip);
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.onnx");
    std::fs::copy(models().join("detr.onnx"), &model).unwrap();
    let contract = std::fs::read_to_string(models().join("detr.toml")).unwrap();
    std::fs::write(dir.path().join("m.toml"), contract.replace("\"logits\"", "\"scores\"")).unwrap();
    let spec = Arc::new(ModelSpec::load(&model, None).unwrap());
    let e = Engine::load(&runtime(), &model, spec, &EngineOptions::default()).unwrap_err().to_string();
    assert!(e.contains("`scores`") && e.contains("logits"), "{e}");
}

#[test]
fn a_gpu_provider_that_does_not_register_fails_unless_fallback_is_allowed() {
    needs!("detector_reference", Pip);
    let model = models().join("boxes.onnx");
    let spec = Arc::new(ModelSpec::load(&model, None).unwrap());
    let cuda = EngineOptions { provider: detector::Provider::Cuda, ..EngineOptions::default() };
    // The CPU runtime has no CUDA provider: no silent fallback.
    let e = Engine::load(&runtime(), &model, spec.clone(), &cuda).unwrap_err().to_string();
    assert!(e.contains("CUDA"), "{e}");
    let fallback = EngineOptions { allow_cpu_fallback: true, ..cuda };
    let engine = Engine::load(&runtime(), &model, spec, &fallback).unwrap();
    assert_eq!(engine.provider(), detector::Provider::Cpu);
}
