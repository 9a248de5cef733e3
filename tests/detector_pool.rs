//! The batched worker pool: what a frame gets through the queue equals what
//! the engine gives it directly, batches form across callers, a fixed
//! batch-1 model is run one frame at a time, a full queue refuses with
//! RESOURCE_EXHAUSTED and goes on working, and bad images are refused
//! without harm.

#[macro_use]
mod tiers;

mod detector_common;

use cylindtrack::detector::Error;
use cylindtrack::detector::{
    DetectorPool, Engine, EngineOptions, ImageFormat, ImageInput, ModelSpec, PoolMetrics, PoolSettings, RgbFrame,
};
use detector_common::{models, picture, runtime};
use std::io::Cursor;
use std::sync::Arc;

fn spec(model: &str) -> (std::path::PathBuf, Arc<ModelSpec>) {
    let path = models().join(format!("{model}.onnx"));
    let spec = Arc::new(ModelSpec::load(&path, None).unwrap());
    (path, spec)
}

fn pool(model: &str, settings: PoolSettings) -> DetectorPool {
    let (path, spec) = spec(model);
    DetectorPool::start(&runtime(), &path, spec, &EngineOptions::default(), &settings, |_| PoolMetrics::default())
        .unwrap()
}

fn png(img: &image::RgbImage) -> ImageInput {
    let mut data = Vec::new();
    img.write_to(&mut Cursor::new(&mut data), image::ImageFormat::Png).unwrap();
    ImageInput { format: ImageFormat::Png, data, width: None, height: None }
}

const W: u32 = 320;
const H: u32 = 160;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pooled_frames_get_what_the_engine_gives_them_and_batches_form() {
    needs!("detector_pool", Pip);
    let pictures: Vec<image::RgbImage> = (0..8).map(|k| picture(W, H, 100 + k)).collect();
    let (path, spec) = spec("detr");
    let mut direct = Engine::load(&runtime(), &path, spec, &EngineOptions::default()).unwrap();
    let expected: Vec<_> = pictures
        .iter()
        .map(|p| {
            direct.detect(&[RgbFrame::new(W as usize, H as usize, p.clone().into_raw()).unwrap()]).unwrap().remove(0)
        })
        .collect();

    // A long delay so that the eight callers land in batches of four.
    let pool = Arc::new(pool(
        "detr",
        PoolSettings { workers: 1, max_batch: 4, max_queue_delay_us: 200_000, queue_capacity: 16 },
    ));
    let tasks: Vec<_> = pictures
        .iter()
        .map(|p| {
            let (pool, input) = (pool.clone(), png(p));
            tokio::spawn(async move { pool.detect(input, (W, H), None).await })
        })
        .collect();
    let mut largest_batch = 0;
    for (k, task) in tasks.into_iter().enumerate() {
        let got = task.await.unwrap().unwrap();
        largest_batch = largest_batch.max(got.batch_size);
        assert_eq!(got.detections.len(), expected[k].len(), "frame {k}");
        for (a, b) in got.detections.iter().zip(&expected[k]) {
            assert!((a.bbox.x - b.bbox.x).abs() < 1e-4 && (a.bbox.w - b.bbox.w).abs() < 1e-4, "frame {k}");
            assert!((a.score - b.score).abs() < 1e-5 && a.depth.is_some());
        }
        assert!(!got.detections.is_empty(), "frame {k} must have detections to compare");
    }
    assert!(largest_batch > 1, "callers waiting together must share a batch (largest {largest_batch})");
    assert!(largest_batch <= 4, "max_batch is 4, got {largest_batch}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fixed_batch_one_model_runs_one_frame_per_call() {
    needs!("detector_pool", Pip);
    let pool =
        Arc::new(pool("boxes_b1", PoolSettings { max_batch: 8, max_queue_delay_us: 50_000, ..Default::default() }));
    assert_eq!(pool.settings().max_batch, 1);
    let tasks: Vec<_> = (0..4)
        .map(|k| {
            let (pool, input) = (pool.clone(), png(&picture(W, H, k)));
            tokio::spawn(async move { pool.detect(input, (W, H), None).await })
        })
        .collect();
    for task in tasks {
        assert_eq!(task.await.unwrap().unwrap().batch_size, 1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_refuses_with_the_limit_named_and_the_pool_goes_on() {
    needs!("detector_pool", Pip);
    let pool = pool("boxes", PoolSettings { workers: 1, max_batch: 1, max_queue_delay_us: 0, queue_capacity: 2 });
    let spec = pool.spec().clone();
    let frame = RgbFrame::new(W as usize, H as usize, picture(W, H, 7).into_raw()).unwrap();
    let (input, geometry) = cylindtrack::detector::pool::preprocess(&spec, &frame);
    let mut accepted = Vec::new();
    let mut refused = 0;
    for _ in 0..200 {
        match pool.submit(input.clone(), geometry, None) {
            Ok(rx) => accepted.push(rx),
            Err(Error::ResourceExhausted(m)) => {
                assert!(m.contains("detector.queue_capacity = 2"), "{m}");
                refused += 1;
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(refused > 0, "200 frames at once must overflow a queue of 2");
    // nothing accepted is lost
    for rx in accepted {
        assert!(rx.await.unwrap().is_ok());
    }
    let again = pool.detect(png(&picture(W, H, 8)), (W, H), None).await;
    assert!(again.is_ok(), "the pool must work after an overflow: {again:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_images_are_refused_naming_the_field_and_the_pool_stays_up() {
    needs!("detector_pool", Pip);
    let pool = pool("detr", PoolSettings::default());
    let wrong_size = pool.detect(png(&picture(100, 50, 1)), (W, H), None).await.unwrap_err();
    assert!(matches!(wrong_size, Error::InvalidInput { .. }));
    assert!(wrong_size.to_string().contains("100x50") && wrong_size.to_string().contains("320x160"), "{wrong_size}");

    let mut corrupt = Vec::new();
    image::RgbImage::from_pixel(W, H, image::Rgb([9, 9, 9]))
        .write_to(&mut Cursor::new(&mut corrupt), image::ImageFormat::Jpeg)
        .unwrap();
    corrupt.truncate(100);
    corrupt.extend([0x13; 64]);
    let jpeg = ImageInput { format: ImageFormat::Jpeg, data: corrupt, width: None, height: None };
    let e = pool.detect(jpeg, (W, H), None).await.unwrap_err();
    assert!(e.to_string().contains("frame.image.data") && e.to_string().contains("JPEG"), "{e}");

    let raw = ImageInput { format: ImageFormat::Rgb8, data: vec![0; 10], width: Some(W), height: Some(H) };
    let e = pool.detect(raw, (W, H), None).await.unwrap_err().to_string();
    assert!(e.contains("frame.image.data") && e.contains(&(W * H * 3).to_string()), "{e}");

    assert!(pool.detect(png(&picture(W, H, 2)), (W, H), None).await.is_ok());
}

#[test]
fn a_missing_model_is_a_clear_configuration_error() {
    needs!("detector_pool", Pip);
    let settings =
        cylindtrack::detector::DetectorSettings { model: Some("/nonexistent/model.onnx".into()), ..Default::default() };
    let e = settings.start(|_| PoolMetrics::default()).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/model.onnx") && e.contains("does not exist"), "{e}");
}
