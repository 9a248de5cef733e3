//! Independent pieces of one evaluation on the machine's cores, with
//! results in order, so that what comes out never depends on the cores.

/// Below this many items a thread costs more than it saves.
const MIN_ITEMS_PER_THREAD: usize = 64;

/// `f(0), ..., f(n - 1)`, computed on up to as many threads as there are
/// cores, in index order.
pub(crate) fn map_in_order<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let threads = cores.min(n / MIN_ITEMS_PER_THREAD).max(1);
    if threads == 1 {
        return (0..n).map(f).collect();
    }
    let chunk = n.div_ceil(threads);
    std::thread::scope(|scope| {
        let f = &f;
        let parts: Vec<_> = (0..threads)
            .map(|k| scope.spawn(move || (k * chunk..((k + 1) * chunk).min(n)).map(f).collect::<Vec<T>>()))
            .collect();
        parts.into_iter().flat_map(|p| p.join().expect("a piece of the evaluation does not panic")).collect()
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
}
