//! `Tracker::step` per frame on the tracker benchmark's synthetic scene:
//! 3840x1920, constant velocity +-3 px/frame, box noise sigma 1 px, 5 %
//! dropped, scores uniform in [0.3, 1], 1000 frames, N = 20..1000.
//!
//! Each measured iteration is one frame of a continuing sequence, so the
//! tracker is in its steady state (tracks confirmed, some lost); at the end
//! of the sequence a fresh tracker starts, outside the timed region.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use cylindtrack::client::loadgen::synthetic_detections;
use cylindtrack::geometry::ErpFrame;
use cylindtrack::sim::bench_scene;
use cylindtrack::tracker::{Preset, Tracker};
use std::time::{Duration, Instant};

fn step(c: &mut Criterion) {
    let mut group = c.benchmark_group("tracker_step");
    group.sample_size(20).measurement_time(Duration::from_secs(4)).warm_up_time(Duration::from_secs(1));
    for n in [20usize, 100, 500, 1000] {
        let scene = bench_scene(n, 1000, 1);
        group.throughput(Throughput::Elements(1));
        for preset in [Preset::Cylindtrack, Preset::Gated, Preset::Bytetrack] {
            group.bench_with_input(BenchmarkId::new(preset.name(), n), &scene, |b, scene| {
                let mut tracker = Tracker::new(preset.config(), scene.frame, 30.0).unwrap();
                let mut next = 0usize;
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        if next == scene.frames.len() {
                            tracker = Tracker::new(preset.config(), scene.frame, 30.0).unwrap();
                            next = 0;
                        }
                        let start = Instant::now();
                        let out = tracker.step(next as u64 + 1, &scene.frames[next], None).unwrap();
                        total += start.elapsed();
                        std::hint::black_box(out);
                        next += 1;
                    }
                    total
                });
            });
        }
    }
    group.finish();
}

/// The stream `cylindtrack loadgen` and `bench service` send (20 boxes with
/// depth on 2048x480): with depth on both sides the paper's cost lets pairs
/// with zero overlap pass, so nearly every pair is feasible and assigned.
fn service_stream(c: &mut Criterion) {
    let mut group = c.benchmark_group("service_stream");
    group.sample_size(20).measurement_time(Duration::from_secs(4)).warm_up_time(Duration::from_secs(1));
    let frames: Vec<_> = (1..=1000u64).map(|f| synthetic_detections(f, 20, 2048, 480)).collect();
    let erp = ErpFrame::new(2048.0, 480.0).unwrap();
    group.throughput(Throughput::Elements(1));
    for preset in [Preset::Cylindtrack, Preset::Gated] {
        group.bench_function(format!("{}/20", preset.name()), |b| {
            let mut tracker = Tracker::new(preset.config(), erp, 30.0).unwrap();
            let mut next = 0usize;
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    if next == frames.len() {
                        tracker = Tracker::new(preset.config(), erp, 30.0).unwrap();
                        next = 0;
                    }
                    let start = Instant::now();
                    let out = tracker.step(next as u64 + 1, &frames[next], None).unwrap();
                    total += start.elapsed();
                    std::hint::black_box(out);
                    next += 1;
                }
                total
            });
        });
    }
    group.finish();
}

// Text reports only: the HTML plots need system fonts these machines lack.
criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = step, service_stream
}
criterion_main!(benches);
