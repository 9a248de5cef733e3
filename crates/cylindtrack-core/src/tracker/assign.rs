//! Optimal assignment with rejection (docs/method.md §5).
//!
//! Chooses the pairs that minimise `sum (c_ij - tau)`, where a pair with
//! `c_ij > tau` can never be chosen: the semantics of ByteTrack's
//! `lap.lapjv(cost, extend_cost=True, cost_limit=tau)`. It is *not* Hungarian
//! followed by dropping pairs over tau.
//!
//! The problem is solved exactly on each connected component of the graph of
//! feasible pairs: an optimal matching never crosses components, and the
//! components of a tracking frame are small, so the cubic solver runs on a few
//! rows at a time instead of on the whole frame.

/// A feasible pair: row, column, cost (`cost <= tau`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    /// Row of the pair (in the tracker's stages, a track).
    pub row: usize,
    /// Column of the pair (in the tracker's stages, a detection).
    pub col: usize,
    /// Cost of the pair; a pair above `tau` is never chosen.
    pub cost: f64,
}

/// Matches as `(row, col)` in ascending row order, the order ByteTrack's
/// `linear_assignment` returns them in. Each `(row, col)` appears at most once
/// in `edges`, as `feasible_edges` gives them.
pub fn assign_sparse(rows: usize, cols: usize, edges: &[Edge], tau: f64) -> Vec<(usize, usize)> {
    if let Some(matches) = distinct_row_minima(rows, cols, edges, tau) {
        return matches;
    }
    let mut edges: Vec<Edge> = edges.iter().copied().filter(|e| e.cost <= tau).collect();
    if edges.is_empty() {
        return Vec::new();
    }
    let mut components = UnionFind::new(rows + cols);
    for e in &edges {
        components.union(e.row, rows + e.col);
    }
    // Edges of one component become one contiguous run.
    let mut keyed: Vec<(usize, Edge)> = edges.drain(..).map(|e| (components.find(e.row), e)).collect();
    keyed.sort_by_key(|(root, _)| *root);

    let mut matches = Vec::with_capacity(rows.min(cols));
    let mut local_row = vec![usize::MAX; rows];
    let mut local_col = vec![usize::MAX; cols];
    let (mut row_ids, mut col_ids, mut cost) = (Vec::new(), Vec::new(), Vec::new());
    for run in keyed.chunk_by(|a, b| a.0 == b.0) {
        if let [(_, e)] = run {
            matches.push((e.row, e.col));
            continue;
        }
        row_ids.clear();
        col_ids.clear();
        for (_, e) in run {
            if local_row[e.row] == usize::MAX {
                local_row[e.row] = row_ids.len();
                row_ids.push(e.row);
            }
            if local_col[e.col] == usize::MAX {
                local_col[e.col] = col_ids.len();
                col_ids.push(e.col);
            }
        }
        cost.clear();
        cost.resize(row_ids.len() * col_ids.len(), f64::INFINITY);
        for (_, e) in run {
            cost[local_row[e.row] * col_ids.len() + local_col[e.col]] = e.cost;
        }
        for (r, c) in assign_dense(row_ids.len(), col_ids.len(), &cost, tau) {
            matches.push((row_ids[r], col_ids[c]));
        }
        for &r in &row_ids {
            local_row[r] = usize::MAX;
        }
        for &c in &col_ids {
            local_col[c] = usize::MAX;
        }
    }
    matches.sort_unstable();
    matches
}

/// The frame-to-frame common case, solved without the components and the
/// cubic solver: every row's cheapest feasible pair is strictly cheaper than
/// its other pairs and than tau, and no two rows want the same column. Then
/// those pairs are the one optimal matching: a row adds either nothing (0) or
/// one of its pairs (`c - tau`), so no matching goes below the sum of the rows'
/// strictly negative minima, and only this one reaches it. An exact solver
/// would return it too (on the costs themselves: where subtracting tau rounds
/// two costs to one weight, the dense solver sees a tie, and this keeps the
/// strictly cheaper pair, as lapjv comparing costs does); any tie, or two rows
/// after one column, returns `None` and the full solver decides.
fn distinct_row_minima(rows: usize, cols: usize, edges: &[Edge], tau: f64) -> Option<Vec<(usize, usize)>> {
    if tau.is_nan() {
        return None;
    }
    // (cheapest cost, its column, second cheapest cost) per row.
    let mut best = vec![(f64::INFINITY, usize::MAX, f64::INFINITY); rows];
    for e in edges {
        // A NaN cost is skipped, as the full solver's `cost <= tau` skips it.
        if e.cost.is_nan() || e.cost > tau {
            continue;
        }
        let b = &mut best[e.row];
        if e.cost < b.0 {
            *b = (e.cost, e.col, b.0);
        } else if e.cost < b.2 {
            b.2 = e.cost;
        }
    }
    let mut column_taken = vec![false; cols];
    let mut matches = Vec::with_capacity(rows.min(cols));
    for (row, &(cheapest, col, second)) in best.iter().enumerate() {
        if col == usize::MAX {
            // No feasible pair: unmatched in every solution.
            continue;
        }
        // Costs here are never NaN, so `>=` is the negation of `<`.
        if cheapest >= tau || cheapest >= second || std::mem::replace(&mut column_taken[col], true) {
            return None;
        }
        matches.push((row, col));
    }
    Some(matches)
}

/// Dense version over a row-major `rows x cols` matrix; infeasible entries may
/// be anything above tau (infinity included).
pub fn assign_dense(rows: usize, cols: usize, cost: &[f64], tau: f64) -> Vec<(usize, usize)> {
    assert_eq!(cost.len(), rows * cols, "cost matrix shape");
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    // Rejection as weights: a feasible pair gains `c - tau <= 0`, anything else
    // is worth exactly as much as leaving both sides unmatched (0). A full
    // assignment of the shorter side then has the optimal partial matching as
    // its feasible pairs, with the same objective.
    let transpose = rows > cols;
    let (n, m) = if transpose { (cols, rows) } else { (rows, cols) };
    let weight = |i: usize, j: usize| {
        let c = if transpose { cost[j * cols + i] } else { cost[i * cols + j] };
        if c <= tau { c - tau } else { 0.0 }
    };
    let assignment = hungarian(n, m, weight);
    // Sized up front: a filtered collect grows from empty.
    let mut matches: Vec<(usize, usize)> = Vec::with_capacity(n);
    matches.extend(
        assignment
            .into_iter()
            .enumerate()
            .map(|(i, j)| if transpose { (j, i) } else { (i, j) })
            .filter(|&(r, c)| cost[r * cols + c] <= tau),
    );
    matches.sort_unstable();
    matches
}

/// Minimum-cost assignment of each of `n` rows to a distinct one of `m >= n`
/// columns (shortest augmenting paths with potentials, O(n^2 m)).
/// Returns the column of each row.
fn hungarian(n: usize, m: usize, weight: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    debug_assert!(n <= m);
    // 1-based with column 0 as the virtual start, as in the textbook algorithm.
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut row_of_col = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    let mut min_to = vec![0.0f64; m + 1];
    let mut used = vec![false; m + 1];
    for i in 1..=n {
        row_of_col[0] = i;
        let mut j0 = 0usize;
        min_to.fill(f64::INFINITY);
        used.fill(false);
        loop {
            used[j0] = true;
            let i0 = row_of_col[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if !used[j] {
                    let reduced = weight(i0 - 1, j - 1) - u[i0] - v[j];
                    if reduced < min_to[j] {
                        min_to[j] = reduced;
                        way[j] = j0;
                    }
                    if min_to[j] < delta {
                        delta = min_to[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[row_of_col[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_to[j] -= delta;
                }
            }
            j0 = j1;
            if row_of_col[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            row_of_col[j0] = row_of_col[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut col_of_row = vec![0usize; n];
    for j in 1..=m {
        if row_of_col[j] != 0 {
            col_of_row[row_of_col[j] - 1] = j - 1;
        }
    }
    col_of_row
}

struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        Self { parent: (0..n).collect() }
    }

    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }

    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb)] = ra.min(rb);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn objective(matches: &[(usize, usize)], cost: &[f64], cols: usize, tau: f64) -> f64 {
        matches.iter().map(|&(r, c)| cost[r * cols + c] - tau).sum()
    }

    /// Every partial matching, by recursion over rows.
    fn exhaustive_best(rows: usize, cols: usize, cost: &[f64], tau: f64) -> f64 {
        fn go(r: usize, rows: usize, cols: usize, cost: &[f64], tau: f64, used: &mut Vec<bool>) -> f64 {
            if r == rows {
                return 0.0;
            }
            let mut best = go(r + 1, rows, cols, cost, tau, used);
            for c in 0..cols {
                let w = cost[r * cols + c];
                if !used[c] && w <= tau {
                    used[c] = true;
                    best = best.min(w - tau + go(r + 1, rows, cols, cost, tau, used));
                    used[c] = false;
                }
            }
            best
        }
        go(0, rows, cols, cost, tau, &mut vec![false; cols])
    }

    fn check_valid(matches: &[(usize, usize)], cost: &[f64], cols: usize, tau: f64) {
        let mut rows_seen = std::collections::HashSet::new();
        let mut cols_seen = std::collections::HashSet::new();
        for &(r, c) in matches {
            assert!(rows_seen.insert(r) && cols_seen.insert(c), "each side used once");
            assert!(cost[r * cols + c] <= tau, "never a pair over tau");
        }
    }

    #[test]
    fn rejection_is_not_hungarian_then_drop() {
        // Hungarian on the full matrix takes (0,1)+(1,0) = 1.8; dropping pairs
        // over 0.8 leaves nothing. With rejection, (0,0) alone is optimal.
        let cost = [0.1, 0.9, 0.9, 5.0];
        assert_eq!(assign_dense(2, 2, &cost, 0.8), vec![(0, 0)]);
    }

    #[test]
    fn dense_against_exhaustive_enumeration() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..3000 {
            let rows = rng.random_range(0..6);
            let cols = rng.random_range(0..6);
            let tau = rng.random_range(0.2..1.0);
            let cost: Vec<f64> = (0..rows * cols)
                .map(|_| if rng.random_bool(0.3) { f64::INFINITY } else { rng.random_range(0.0..1.2) })
                .collect();
            let matches = assign_dense(rows, cols, &cost, tau);
            check_valid(&matches, &cost, cols, tau);
            let best = exhaustive_best(rows, cols, &cost, tau);
            let got = objective(&matches, &cost, cols, tau);
            assert!((got - best).abs() < 1e-9, "{rows}x{cols} tau {tau}: {got} vs {best}, {cost:?}");
        }
    }

    /// The cubic solver on the whole matrix, the shortcut's reference.
    fn dense_from_edges(rows: usize, cols: usize, edges: &[Edge], tau: f64) -> Vec<(usize, usize)> {
        let mut cost = vec![f64::INFINITY; rows * cols];
        for e in edges {
            cost[e.row * cols + e.col] = e.cost;
        }
        assign_dense(rows, cols, &cost, tau)
    }

    #[test]
    fn distinct_row_minima_is_the_unique_optimum_or_declines() {
        let mut rng = ChaCha8Rng::seed_from_u64(19);
        // `taken` counts only answers with a pair in them: an empty problem
        // is answered by both paths alike and proves nothing.
        let (mut taken, mut declined) = (0, 0);
        for trial in 0..4000 {
            let rows = rng.random_range(0..7);
            let cols = rng.random_range(0..7);
            let tau = 0.8;
            // Costs on a coarse grid in some trials, so that exact ties and
            // pairs at exactly tau occur; near-diagonal costs in others, the
            // shape of a tracked frame, so that the shortcut fires often.
            let coarse = trial % 3 == 0;
            let mut edges = Vec::new();
            for r in 0..rows {
                for c in 0..cols {
                    let w = if coarse {
                        f64::from(rng.random_range(0..6u8)) * 0.2
                    } else if r == c {
                        rng.random_range(0.0..0.5)
                    } else {
                        rng.random_range(0.3..1.2)
                    };
                    if w <= tau && rng.random_bool(0.8) {
                        edges.push(Edge { row: r, col: c, cost: w });
                    }
                }
            }
            let full = dense_from_edges(rows, cols, &edges, tau);
            match distinct_row_minima(rows, cols, &edges, tau) {
                Some(quick) => {
                    taken += usize::from(!quick.is_empty());
                    assert_eq!(quick, full, "trial {trial}: {edges:?}");
                }
                None => declined += 1,
            }
            // Where it declines, the components decide: the same optimum,
            // though with exact ties not always the same pairs as the dense solve.
            let mut cost = vec![f64::INFINITY; rows * cols];
            for e in &edges {
                cost[e.row * cols + e.col] = e.cost;
            }
            let sparse = assign_sparse(rows, cols, &edges, tau);
            check_valid(&sparse, &cost, cols, tau);
            let (a, b) = (objective(&sparse, &cost, cols, tau), objective(&full, &cost, cols, tau));
            assert!((a - b).abs() < 1e-9, "trial {trial}: {a} vs {b}");
        }
        assert!(taken > 500 && declined > 500, "both paths exercised: {taken} taken, {declined} declined");
    }

    #[test]
    fn shortcut_declines_ties_shared_columns_and_pairs_at_tau() {
        let e = |row, col, cost| Edge { row, col, cost };
        // two rows whose cheapest pair is the same column
        assert_eq!(distinct_row_minima(2, 2, &[e(0, 0, 0.1), e(1, 0, 0.2), e(1, 1, 0.3)], 0.8), None);
        // a row with two equally cheap pairs
        assert_eq!(distinct_row_minima(1, 2, &[e(0, 0, 0.4), e(0, 1, 0.4)], 0.8), None);
        // a cheapest pair at exactly tau is worth as much as no pair
        assert_eq!(distinct_row_minima(1, 1, &[e(0, 0, 0.8)], 0.8), None);
        // pairs over tau and NaN are ignored, rows without pairs stay unmatched
        let edges = [e(0, 1, 0.2), e(0, 0, 0.9), e(0, 0, f64::NAN), e(2, 0, 0.5)];
        assert_eq!(distinct_row_minima(3, 2, &edges, 0.8), Some(vec![(0, 1), (2, 0)]));
        // a NaN tau is the full solver's to judge
        assert_eq!(distinct_row_minima(1, 1, &[e(0, 0, 0.1)], f64::NAN), None);
    }

    #[test]
    fn component_split_matches_dense_on_large_sparse_problems() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for trial in 0..20 {
            let rows = rng.random_range(50..300);
            let cols = rng.random_range(50..300);
            let tau = 0.8;
            let mut cost = vec![f64::INFINITY; rows * cols];
            let mut edges = Vec::new();
            // Points on a line: pairs are feasible only between neighbours,
            // giving chains of varying length like crowded tracking frames.
            let rp: Vec<f64> = (0..rows).map(|_| rng.random_range(0.0..100.0)).collect();
            let cp: Vec<f64> = (0..cols).map(|_| rng.random_range(0.0..100.0)).collect();
            let reach = if trial % 2 == 0 { 0.5 } else { 2.0 };
            for (r, &x) in rp.iter().enumerate() {
                for (c, &y) in cp.iter().enumerate() {
                    let d = (x - y).abs();
                    if d < reach {
                        let w = d / reach + rng.random_range(0.0..0.3);
                        cost[r * cols + c] = w;
                        edges.push(Edge { row: r, col: c, cost: w });
                    }
                }
            }
            let sparse = assign_sparse(rows, cols, &edges, tau);
            let dense = assign_dense(rows, cols, &cost, tau);
            check_valid(&sparse, &cost, cols, tau);
            let (a, b) = (objective(&sparse, &cost, cols, tau), objective(&dense, &cost, cols, tau));
            assert!((a - b).abs() < 1e-9, "trial {trial}: {a} vs {b}");
            assert!(sparse.windows(2).all(|w| w[0].0 < w[1].0), "ascending rows");
        }
    }
}
