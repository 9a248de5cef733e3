//! Fixed-precision decimal text of an `f64`, byte for byte what `{:.N}`
//! writes, without its exact-decimal algorithm in the common case.
//!
//! `format!("{:.2}", v)` rounds the exact binary value of `v` and so takes
//! the slow exact path for most values; it was a quarter of a whole
//! `cylindtrack track` run (docs/benchmarks.md, offline tools). Here `v` is
//! scaled by `10^N` in double precision and rounded to an integer, which
//! gives the same digits unless the scaled value lies near a rounding
//! boundary, where the scaling's own rounding error could decide it; those
//! values, and any too large for the error bound, take `{:.N}` itself. No
//! crate writes this exact format: `ryu` and friends give the shortest
//! round-trip text, not a fixed number of decimals.

use std::fmt::Write as _;

/// Appends `v` with `decimals` digits after the point (at most 9), exactly
/// as `write!(out, "{:.decimals$}", v)` would.
pub fn push_fixed(out: &mut String, v: f64, decimals: usize) {
    debug_assert!(decimals <= 9);
    let scale = POWERS[decimals];
    let scaled = v * scale as f64;
    // |scaled| < 2^31: the product's error is below 2^-22 absolute, far
    // inside the margin kept from the halfway point.
    let magnitude = scaled.abs();
    let fraction = magnitude - magnitude.floor();
    // NaN and infinities fail the range check and take the std path too.
    let in_range = magnitude < 2_147_483_648.0;
    if !in_range || (fraction - 0.5).abs() < 1e-4 {
        let _ = write!(out, "{v:.decimals$}");
        return;
    }
    let rounded = magnitude.round() as u64;
    if v.is_sign_negative() {
        out.push('-');
    }
    let mut digits = itoa::Buffer::new();
    out.push_str(digits.format(rounded / scale));
    if decimals > 0 {
        out.push('.');
        let fraction = digits.format(rounded % scale);
        for _ in fraction.len()..decimals {
            out.push('0');
        }
        out.push_str(fraction);
    }
}

const POWERS: [u64; 10] = [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000, 100_000_000, 1_000_000_000];

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn check(v: f64, decimals: usize) {
        let mut fast = String::new();
        push_fixed(&mut fast, v, decimals);
        assert_eq!(fast, format!("{v:.decimals$}"), "{v:e} with {decimals} decimals");
    }

    #[test]
    fn the_same_bytes_as_std_on_random_values() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200_000 {
            let v: f64 = match rng.random_range(0..4) {
                0 => rng.random_range(-5000.0..5000.0),
                1 => rng.random_range(-1.0..1.0),
                2 => rng.random_range(-1e7..1e7),
                _ => f64::from_bits(rng.random::<u64>()),
            };
            check(v, 2);
            check(v, 4);
        }
    }

    #[test]
    fn halfway_values_and_edges_follow_std() {
        // Exactly halfway in binary (k/8, k/16) and the decimal halfways that
        // binary cannot hold (x.xx5), around every second decimal.
        for k in -4000..4000 {
            for v in
                [k as f64 / 8.0, k as f64 / 16.0, k as f64 / 200.0, (k as f64 + 0.5) / 100.0, k as f64 * 0.005 + 1e-12]
            {
                check(v, 2);
                check(v, 4);
                check(v, 0);
            }
        }
        for v in [0.0, -0.0, -0.001, 0.004_999, 0.005, 2.675, 1.005, 1e15, -1e300, f64::MAX, f64::MIN_POSITIVE] {
            check(v, 2);
            check(v, 4);
        }
        for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            check(v, 2);
        }
    }
}
