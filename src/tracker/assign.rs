//! Optimal assignment with rejection (SPEC 5).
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
    pub row: usize,
    pub col: usize,
    pub cost: f64,
}

/// Matches as `(row, col)` in ascending row order, the order ByteTrack's
/// `linear_assignment` returns them in.
pub fn assign_sparse(rows: usize, cols: usize, edges: &[Edge], tau: f64) -> Vec<(usize, usize)> {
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
