//! The command-line tools' work, kept out of `main.rs` so it can be tested
//! and reused.

pub mod accuracy;
pub mod bench;
pub mod bench_detector;
pub mod eval;
pub mod figure;
pub mod health;
pub mod map_accuracy;

pub mod render;
pub mod simulate;
pub mod track;

use crate::Result;

/// Runs `jobs` on `threads` workers; results come back in job order, so
/// the output never depends on the thread count.
pub fn parallel<T: Sync, R: Send>(
    jobs: Vec<T>,
    threads: usize,
    work: impl Fn(&T) -> Result<R> + Sync,
) -> Result<Vec<R>> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<Result<R>>>> = jobs.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..threads.max(1).min(jobs.len().max(1)) {
            s.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if k >= jobs.len() {
                        break;
                    }
                    let r = work(&jobs[k]);
                    *slots[k].lock().expect("result slot") = Some(r);
                }
            });
        }
    });
    slots.into_iter().map(|m| m.into_inner().expect("result slot").expect("every job ran")).collect()
}
