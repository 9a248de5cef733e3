//! numpy's summation order, where a TrackEval sum feeds a later decision.
//!
//! `ndarray.sum` over a contiguous run uses pairwise summation (8 partial
//! sums, blocks of at most 128); a sum across rows adds row after row. The
//! results differ in the last bits, and the HOTA alignment score that such
//! sums produce decides the per-frame matching, so a near-tie could be
//! resolved differently if the order were not the same.

/// Unrolling width and block size of numpy's `pairwise_sum`.
const UNROLL: usize = 8;
const BLOCK: usize = 128;

/// `numpy.add.reduce` over a contiguous 1-D run of float64.
pub fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < UNROLL {
        // numpy starts from -0.0 so that a sum of negative zeros stays negative.
        a.iter().fold(-0.0, |acc, &x| acc + x)
    } else if n <= BLOCK {
        let mut r = [0.0f64; UNROLL];
        r.copy_from_slice(&a[..UNROLL]);
        let whole = n - n % UNROLL;
        let mut i = UNROLL;
        while i < whole {
            for (k, rk) in r.iter_mut().enumerate() {
                *rk += a[i + k];
            }
            i += UNROLL;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[whole..] {
            res += x;
        }
        res
    } else {
        let mut half = n / 2;
        half -= half % UNROLL;
        pairwise_sum(&a[..half]) + pairwise_sum(&a[half..])
    }
}

/// `numpy.mean` of a contiguous 1-D run.
pub fn mean(a: &[f64]) -> f64 {
    pairwise_sum(a) / a.len() as f64
}

/// Row sums (`m.sum(1)`) and column sums (`m.sum(0)`) of a row-major
/// `rows x cols` matrix, in numpy's order: a row is contiguous (pairwise);
/// columns accumulate row by row, except when there is a single column,
/// which numpy sees as one contiguous run.
pub fn row_and_column_sums(rows: usize, cols: usize, m: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let row_sums: Vec<f64> = m.chunks_exact(cols.max(1)).take(rows).map(pairwise_sum).collect();
    let col_sums = if cols == 1 {
        vec![pairwise_sum(m)]
    } else {
        let mut sums = vec![-0.0f64; cols];
        for row in m.chunks_exact(cols.max(1)) {
            for (s, &x) in sums.iter_mut().zip(row) {
                *s += x;
            }
        }
        sums
    };
    (row_sums, col_sums)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_grouping_matches_numpy() {
        // Sequential and pairwise sums of these differ in the last bits; the
        // expected values are numpy 2.4.6's `ndarray.sum()`.
        let a: Vec<f64> = (0..20).map(|i| 0.1 * i as f64 + 1.0 / (i + 1) as f64).collect();
        assert_eq!(a.iter().fold(0.0, |s, x| s + x), 22.597739657143684);
        assert_eq!(pairwise_sum(&a), 22.59773965714368);
        let long: Vec<f64> = (0..300).map(|i| 0.1 * i as f64 + 1.0 / (i + 1) as f64).collect();
        assert_eq!(long.iter().fold(0.0, |s, x| s + x), 4491.282663880303);
        assert_eq!(pairwise_sum(&long), 4491.2826638803);
        assert_eq!(pairwise_sum(&[]), 0.0);
        assert_eq!(pairwise_sum(&[1.5, 2.5]), 4.0);
    }

    #[test]
    fn row_and_column_sums_shape() {
        let m = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let (r, c) = row_and_column_sums(2, 3, &m);
        assert_eq!(r, vec![6.0, 15.0]);
        assert_eq!(c, vec![5.0, 7.0, 9.0]);
        let (r, c) = row_and_column_sums(3, 1, &[1.0, 2.0, 3.0]);
        assert_eq!((r, c), (vec![1.0, 2.0, 3.0], vec![6.0]));
    }
}
