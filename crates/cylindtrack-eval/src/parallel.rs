//! Independent pieces of one evaluation on the machine's cores, with
//! results in order, so that what comes out never depends on the cores.

/// Below this many items a thread costs more than it saves.
const MIN_ITEMS_PER_THREAD: usize = 64;

/// `f(0), ..., f(n - 1)`, computed on up to as many threads as there are
/// cores (fewer for small `n`), in index order.
pub fn map_in_order<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let threads = cores.min(n / MIN_ITEMS_PER_THREAD).max(1);
    if threads == 1 {
        return (0..n).map(f).collect();
    }
    let chunk = n.div_ceil(threads);
    std::thread::scope(|scope| {
        let f = &f;
        let piece = move |k: usize| (k * chunk..((k + 1) * chunk).min(n)).map(f).collect::<Vec<T>>();
        // A thread the system will not give (a process limit) is a piece
        // computed here instead.
        let parts: Vec<_> = (0..threads)
            .map(|k| std::thread::Builder::new().spawn_scoped(scope, move || piece(k)).map_err(|_| k))
            .collect();
        parts
            .into_iter()
            .flat_map(|p| match p {
                Ok(handle) => handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)),
                Err(k) => piece(k),
            })
            .collect()
    })
}

/// `a()` and `b()`, `a` on a thread of its own when the system gives one.
pub fn both<A: Send, B>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B) -> (A, B) {
    // Taken by whichever runs it: the thread, or this one when no thread
    // could be made.
    let a = std::sync::Mutex::new(Some(a));
    let run_a = || (a.lock().expect("taken once").take().expect("run once"))();
    std::thread::scope(|scope| match std::thread::Builder::new().spawn_scoped(scope, run_a) {
        Ok(handle) => {
            let b = b();
            (handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)), b)
        }
        Err(_) => (run_a(), b()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_order_for_any_size() {
        for n in [0, 1, 63, 64, 129, 1000, 1001] {
            assert_eq!(map_in_order(n, |i| i * 3), (0..n).map(|i| i * 3).collect::<Vec<_>>(), "n = {n}");
        }
    }

    #[test]
    fn both_gives_each_side_its_own_result() {
        let (a, b) = both(|| (0..1000u64).sum::<u64>(), || "b");
        assert_eq!((a, b), (499_500, "b"));
    }
}
