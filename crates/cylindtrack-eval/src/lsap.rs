//! Dense linear sum assignment with the tie-breaking of
//! `scipy.optimize.linear_sum_assignment`, which TrackEval calls for every
//! matching it does.
//!
//! Why not [`cylindtrack_core::tracker::assign`]: an optimal assignment is often not
//! unique (a GT box overlapped equally by two predictions, a row of zeros),
//! and HOTA's AssA, CLEAR's IDSW and MOTP depend on *which* optimum is
//! picked. Agreement with TrackEval to the last count therefore needs the
//! same algorithm making the same choices: the shortest augmenting path
//! method of Crouse (IEEE TAES 52(4), 2016, pp. 1685-1686), rows augmented
//! in index order, with scipy's conventions:
//! - a tall matrix (more rows than columns) is solved transposed, and the
//!   pairs are reported in ascending row order of the original matrix;
//! - the columns still to scan are kept in a list that starts in descending
//!   index order and loses its chosen entry by swap-removal;
//! - among columns at equal shortest-path cost, an unassigned one (a sink)
//!   is preferred, otherwise the first one met in that list wins.
//!
//! The reduced cost is evaluated as `((d + c) - u) - v` in that order; any
//! other grouping rounds differently and can flip a tie.

/// Minimises `sum cost[r][c]` over a full assignment of the shorter side of
/// a row-major `rows x cols` matrix. Returns `(row, col)` pairs in ascending
/// row order.
///
/// # Panics
/// When an entry is NaN or `-inf` (scipy raises `ValueError`); callers
/// build their matrices from finite similarities.
pub fn linear_sum_assignment(rows: usize, cols: usize, cost: &[f64]) -> Vec<(usize, usize)> {
    assert_eq!(cost.len(), rows * cols, "cost matrix shape");
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    assert!(cost.iter().all(|c| !c.is_nan() && *c != f64::NEG_INFINITY), "cost matrix has NaN or -inf entries");
    if cols < rows {
        let mut transposed = vec![0.0; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                transposed[c * rows + r] = cost[r * cols + c];
            }
        }
        // Rows of the transposed problem are the original columns; report by
        // original row, ascending (scipy argsorts the solution).
        let col_of_row = solve(cols, rows, &transposed);
        let mut pairs: Vec<(usize, usize)> = col_of_row.into_iter().enumerate().map(|(c, r)| (r, c)).collect();
        pairs.sort_unstable();
        pairs
    } else {
        solve(rows, cols, cost).into_iter().enumerate().collect()
    }
}

const NONE: usize = usize::MAX;

/// `nr <= nc`. Returns the column assigned to each row.
fn solve(nr: usize, nc: usize, cost: &[f64]) -> Vec<usize> {
    // Dual variables u (rows) and v (columns); the current partial matching.
    let mut u = vec![0.0f64; nr];
    let mut v = vec![0.0f64; nc];
    let mut col_of_row = vec![NONE; nr];
    let mut row_of_col = vec![NONE; nc];
    // Per augmentation: shortest-path cost to each column, the row it was
    // reached from, and the rows/columns the search has visited.
    let mut shortest = vec![f64::INFINITY; nc];
    let mut path = vec![NONE; nc];
    let mut row_seen = vec![false; nr];
    let mut col_seen = vec![false; nc];
    let mut remaining = vec![0usize; nc];

    for cur_row in 0..nr {
        for (k, slot) in remaining.iter_mut().enumerate() {
            *slot = nc - 1 - k;
        }
        let mut num_remaining = nc;
        row_seen.fill(false);
        col_seen.fill(false);
        shortest.fill(f64::INFINITY);

        let mut min_val = 0.0f64;
        let mut i = cur_row;
        let sink = loop {
            row_seen[i] = true;
            let mut lowest = f64::INFINITY;
            let mut index = NONE;
            for (k, &j) in remaining[..num_remaining].iter().enumerate() {
                let reduced = min_val + cost[i * nc + j] - u[i] - v[j];
                if reduced < shortest[j] {
                    path[j] = i;
                    shortest[j] = reduced;
                }
                if shortest[j] < lowest || (shortest[j] == lowest && row_of_col[j] == NONE) {
                    lowest = shortest[j];
                    index = k;
                }
            }
            min_val = lowest;
            assert!(min_val.is_finite(), "finite cost matrices always have a full assignment");
            let j = remaining[index];
            col_seen[j] = true;
            num_remaining -= 1;
            remaining[index] = remaining[num_remaining];
            if row_of_col[j] == NONE {
                break j;
            }
            i = row_of_col[j];
        };

        u[cur_row] += min_val;
        for r in 0..nr {
            if row_seen[r] && r != cur_row {
                u[r] += min_val - shortest[col_of_row[r]];
            }
        }
        for c in 0..nc {
            if col_seen[c] {
                v[c] -= min_val - shortest[c];
            }
        }

        // Flip the alternating path back to cur_row.
        let mut j = sink;
        loop {
            let r = path[j];
            row_of_col[j] = r;
            std::mem::swap(&mut col_of_row[r], &mut j);
            if r == cur_row {
                break;
            }
        }
    }
    col_of_row
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn total(cost: &[f64], cols: usize, pairs: &[(usize, usize)]) -> f64 {
        pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum()
    }

    /// Exhaustive optimum over all injections of the shorter side.
    fn brute_force(rows: usize, cols: usize, cost: &[f64]) -> f64 {
        fn go(r: usize, rows: usize, cols: usize, cost: &[f64], used: &mut Vec<bool>, transpose: bool) -> f64 {
            let (n, m) = if transpose { (cols, rows) } else { (rows, cols) };
            if r == n {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for c in 0..m {
                if !used[c] {
                    used[c] = true;
                    let v = if transpose { cost[c * cols + r] } else { cost[r * cols + c] };
                    best = best.min(v + go(r + 1, rows, cols, cost, used, transpose));
                    used[c] = false;
                }
            }
            best
        }
        let transpose = cols < rows;
        let mut used = vec![false; rows.max(cols)];
        go(0, rows, cols, cost, &mut used, transpose)
    }

    #[test]
    fn optimal_on_random_matrices() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..400 {
            let rows = rng.random_range(1..6);
            let cols = rng.random_range(1..6);
            // Small integers make ties common.
            let cost: Vec<f64> = (0..rows * cols).map(|_| rng.random_range(0..4) as f64).collect();
            let pairs = linear_sum_assignment(rows, cols, &cost);
            assert_eq!(pairs.len(), rows.min(cols));
            assert!(pairs.windows(2).all(|w| w[0].0 < w[1].0), "ascending rows");
            let cols_used: std::collections::BTreeSet<usize> = pairs.iter().map(|p| p.1).collect();
            assert_eq!(cols_used.len(), pairs.len(), "distinct columns");
            assert_eq!(total(&cost, cols, &pairs), brute_force(rows, cols, &cost));
        }
    }

    #[test]
    fn scipy_tie_breaking() {
        // Constant matrices give the identity (scipy issue 11602).
        assert_eq!(linear_sum_assignment(3, 3, &[0.0; 9]), vec![(0, 0), (1, 1), (2, 2)]);
        assert_eq!(linear_sum_assignment(2, 4, &[1.0; 8]), vec![(0, 0), (1, 1)]);
        // Tall: solved transposed, reported by row.
        assert_eq!(linear_sum_assignment(4, 2, &[1.0; 8]), vec![(0, 0), (1, 1)]);
        let c = [-0.5, -0.5, 0.0, 0.0];
        assert_eq!(linear_sum_assignment(2, 2, &c), vec![(0, 0), (1, 1)]);
    }

    /// Tie-heavy integer matrices with the answers of scipy 1.17.1's
    /// `linear_sum_assignment` (numpy seed 11, entries in -2..=1).
    #[allow(clippy::type_complexity)]
    const SCIPY_CASES: &[(usize, usize, &[f64], &[(usize, usize)])] = &[
        (1, 1, &[1.0], &[(0, 0)]),
        (3, 3, &[0.0, 0.0, -2.0, -1.0, -2.0, -1.0, 1.0, 0.0, -2.0], &[(0, 0), (1, 1), (2, 2)]),
        (3, 1, &[1.0, 1.0, 1.0], &[(0, 0)]),
        (
            4,
            5,
            &[
                -1.0, -2.0, 0.0, -1.0, 0.0, 1.0, -1.0, 1.0, -2.0, -1.0, 1.0, -2.0, 0.0, -1.0, 0.0, 1.0, 1.0, 1.0, 0.0,
                1.0,
            ],
            &[(0, 0), (1, 3), (2, 1), (3, 2)],
        ),
        (5, 1, &[-2.0, -1.0, 0.0, 1.0, -1.0], &[(0, 0)]),
        (5, 2, &[1.0, 0.0, 0.0, -2.0, 0.0, 1.0, 1.0, 1.0, 1.0, -2.0], &[(1, 0), (4, 1)]),
        (4, 3, &[0.0, -1.0, -2.0, -2.0, 1.0, 1.0, -1.0, -1.0, -2.0, -2.0, 1.0, 0.0], &[(0, 1), (1, 0), (2, 2)]),
        (1, 2, &[0.0, 1.0], &[(0, 0)]),
        (5, 2, &[0.0, -2.0, -2.0, -2.0, -1.0, -1.0, 0.0, -1.0, -1.0, 1.0], &[(0, 1), (1, 0)]),
        (
            4,
            4,
            &[0.0, -1.0, 1.0, -2.0, -1.0, -2.0, -2.0, 1.0, -2.0, -1.0, 1.0, 0.0, 1.0, -2.0, -1.0, -2.0],
            &[(0, 3), (1, 2), (2, 0), (3, 1)],
        ),
        (1, 5, &[-2.0, 0.0, -2.0, -1.0, 1.0], &[(0, 0)]),
        (2, 2, &[-2.0, 1.0, -2.0, -1.0], &[(0, 0), (1, 1)]),
        (1, 1, &[1.0], &[(0, 0)]),
        (1, 3, &[-1.0, -2.0, 0.0], &[(0, 1)]),
        (
            4,
            5,
            &[
                -2.0, 1.0, -2.0, -2.0, 0.0, 1.0, 1.0, 0.0, -2.0, -1.0, 1.0, 0.0, -2.0, 0.0, -2.0, 0.0, -2.0, -1.0,
                -1.0, 1.0,
            ],
            &[(0, 0), (1, 3), (2, 2), (3, 1)],
        ),
        (
            4,
            4,
            &[-1.0, -1.0, 1.0, 1.0, -2.0, -2.0, -1.0, -1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 0.0, -1.0, 1.0],
            &[(0, 0), (1, 1), (2, 3), (3, 2)],
        ),
        (3, 4, &[-1.0, 1.0, 0.0, 1.0, -2.0, -2.0, -2.0, 0.0, -1.0, 1.0, -2.0, -2.0], &[(0, 0), (1, 1), (2, 2)]),
        (5, 2, &[0.0, -1.0, 0.0, -2.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0], &[(0, 0), (1, 1)]),
        (
            5,
            3,
            &[-2.0, 0.0, 0.0, -2.0, -2.0, 0.0, -1.0, -1.0, 1.0, 0.0, 1.0, -2.0, 1.0, 0.0, -2.0],
            &[(0, 0), (1, 1), (3, 2)],
        ),
        (1, 2, &[0.0, -2.0], &[(0, 1)]),
        (
            3,
            5,
            &[-2.0, -2.0, 1.0, -2.0, 1.0, -1.0, 1.0, -2.0, 0.0, 1.0, -1.0, 0.0, -2.0, -2.0, -2.0],
            &[(0, 0), (1, 2), (2, 3)],
        ),
        (3, 3, &[-2.0, -2.0, 0.0, -1.0, -2.0, -2.0, -2.0, 0.0, -2.0], &[(0, 0), (1, 1), (2, 2)]),
        (
            5,
            3,
            &[-1.0, 0.0, -2.0, -1.0, -1.0, 0.0, -2.0, -1.0, -2.0, -2.0, -2.0, -1.0, 1.0, -1.0, -2.0],
            &[(0, 2), (2, 0), (3, 1)],
        ),
        (
            5,
            3,
            &[-2.0, -2.0, -2.0, 1.0, 0.0, 0.0, 1.0, -1.0, 1.0, -1.0, 0.0, 1.0, -2.0, 0.0, 1.0],
            &[(0, 2), (2, 1), (4, 0)],
        ),
        (
            5,
            4,
            &[
                -1.0, -2.0, 1.0, -1.0, 1.0, -2.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, -1.0, -2.0, 1.0, -1.0,
                -2.0,
            ],
            &[(0, 1), (1, 2), (3, 3), (4, 0)],
        ),
        (1, 1, &[-2.0], &[(0, 0)]),
        (2, 2, &[-1.0, 0.0, -1.0, 0.0], &[(0, 0), (1, 1)]),
        (
            4,
            4,
            &[0.0, -2.0, -2.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0, -1.0, -1.0, -2.0, 1.0, 0.0, -1.0, 0.0],
            &[(0, 1), (1, 0), (2, 3), (3, 2)],
        ),
        (3, 3, &[0.0, 1.0, 0.0, -1.0, -1.0, -1.0, 1.0, -2.0, -2.0], &[(0, 0), (1, 1), (2, 2)]),
        (4, 2, &[-2.0, 0.0, 0.0, -2.0, -1.0, -2.0, 0.0, 1.0], &[(0, 0), (1, 1)]),
        (
            5,
            4,
            &[
                -1.0, 0.0, 0.0, 1.0, 0.0, 1.0, -2.0, -1.0, -1.0, 0.0, 1.0, -1.0, -1.0, 0.0, -2.0, -1.0, -2.0, -2.0,
                0.0, 1.0,
            ],
            &[(1, 2), (2, 0), (3, 3), (4, 1)],
        ),
        (1, 4, &[0.0, 0.0, 0.0, 0.0], &[(0, 0)]),
        (1, 4, &[-2.0, -1.0, 1.0, 0.0], &[(0, 0)]),
        (2, 1, &[-1.0, 0.0], &[(0, 0)]),
        (
            5,
            5,
            &[
                -2.0, 0.0, 0.0, 1.0, -1.0, -1.0, -1.0, 1.0, 0.0, -2.0, 0.0, 1.0, 1.0, -1.0, 1.0, -2.0, 0.0, 0.0, -2.0,
                -1.0, -1.0, -1.0, -1.0, 1.0, 1.0,
            ],
            &[(0, 0), (1, 4), (2, 3), (3, 1), (4, 2)],
        ),
        (1, 4, &[0.0, -2.0, -1.0, -1.0], &[(0, 1)]),
        (3, 1, &[-1.0, -2.0, -2.0], &[(1, 0)]),
        (
            5,
            3,
            &[-1.0, 1.0, -1.0, -2.0, 1.0, -2.0, 1.0, -2.0, 1.0, -1.0, -2.0, 1.0, -1.0, -2.0, 0.0],
            &[(0, 2), (1, 0), (2, 1)],
        ),
        (5, 1, &[0.0, 1.0, -2.0, 1.0, -1.0], &[(2, 0)]),
        (1, 2, &[1.0, 0.0], &[(0, 1)]),
    ];

    #[test]
    fn same_choices_as_scipy() {
        for &(rows, cols, cost, expected) in SCIPY_CASES {
            assert_eq!(linear_sum_assignment(rows, cols, cost), expected, "{rows}x{cols} {cost:?}");
        }
    }

    #[test]
    fn empty_sides() {
        assert!(linear_sum_assignment(0, 3, &[]).is_empty());
        assert!(linear_sum_assignment(3, 0, &[]).is_empty());
    }
}
