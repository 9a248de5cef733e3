//! Fixed-precision decimal text of an `f64`, byte for byte what `{:.N}`
//! writes, without its exact-decimal algorithm in the common case.
//!
//! `format!("{:.2}", v)` rounds the exact binary value of `v` and so takes
//! the slow exact path for most values; it was a quarter of a whole
//! `cylindtrack track` run (docs/benchmarks.md, offline tools). Here `v` is
//! scaled by `10^N` in double precision and rounded to an integer, which
//! gives the same digits unless the scaled value lies near a rounding
//! boundary, where the scaling's own rounding error could decide it; those
//! values, and any too large for the error bound, are left to `{:.N}`. No
//! crate writes this exact format: `ryu` and friends give the shortest
//! round-trip text, not a fixed number of decimals.

/// A line of text built on the stack and appended to its output in one
/// copy: the track rows are a hundred thousand short lines, where growing
/// the output a few bytes at a time costs more than their digits.
pub struct Row {
    bytes: [u8; 128],
    len: usize,
}

impl Default for Row {
    fn default() -> Self {
        Self::new()
    }
}

impl Row {
    pub fn new() -> Self {
        Self { bytes: [0; 128], len: 0 }
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Appends `text`; false (and nothing appended) when it does not fit.
    /// Byte by byte: the texts are a few bytes, where a `memcpy` call costs
    /// more than the copy.
    pub fn text(&mut self, text: &str) -> bool {
        let end = self.len + text.len();
        if end > self.bytes.len() {
            return false;
        }
        for (slot, &b) in self.bytes[self.len..end].iter_mut().zip(text.as_bytes()) {
            *slot = b;
        }
        self.len = end;
        true
    }

    /// Appends `v` in decimal with at least `min_digits` digits (zeros in
    /// front), written in place from its last digit.
    pub fn digits(&mut self, mut v: u64, min_digits: usize) -> bool {
        let count = v.checked_ilog10().map_or(1, |l| l as usize + 1).max(min_digits);
        let end = self.len + count;
        if end > self.bytes.len() {
            return false;
        }
        for slot in self.bytes[self.len..end].iter_mut().rev() {
            *slot = b'0' + (v % 10) as u8;
            v /= 10;
        }
        self.len = end;
        true
    }

    pub fn integer(&mut self, v: u64) -> bool {
        self.digits(v, 1)
    }

    /// Appends `v` as `{:.decimals$}` would; false when `v` needs std's
    /// exact algorithm (near a rounding boundary, too large, not finite) or
    /// does not fit, and then the row is left as it was.
    pub fn fixed(&mut self, v: f64, decimals: usize) -> bool {
        debug_assert!(decimals <= 9);
        let scale = POWERS[decimals];
        let scaled = v * scale as f64;
        // |scaled| < 2^31: the product's error is below 2^-22 absolute, far
        // inside the margin kept from the halfway point. NaN and the
        // infinities fail the range check.
        let magnitude = scaled.abs();
        let in_range = magnitude < 2_147_483_648.0;
        if !in_range {
            return false;
        }
        // In range, truncation is the floor, and with the halfway band
        // excluded, rounding is one comparison: no libm `floor`/`round` call
        // (the baseline x86-64 target has no rounding instruction).
        let whole = magnitude as u64;
        let fraction = magnitude - whole as f64;
        if (fraction - 0.5).abs() < 1e-4 {
            return false;
        }
        let start = self.len;
        let rounded = whole + u64::from(fraction > 0.5);
        let mut ok = (!v.is_sign_negative() || self.text("-")) && self.digits(rounded / scale, 1);
        if ok && decimals > 0 {
            ok = self.text(".") && self.digits(rounded % scale, decimals);
        }
        if !ok {
            self.len = start;
        }
        ok
    }

    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.bytes[..self.len]).expect("a row holds ASCII")
    }
}

const POWERS: [u64; 10] = [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000, 100_000_000, 1_000_000_000];

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// The row's digits, or `{:.N}`'s where the row declines (as
    /// `io::format_tracks` falls back), are std's.
    fn check(v: f64, decimals: usize) {
        let mut row = Row::new();
        let fast = if row.fixed(v, decimals) { row.as_str().to_string() } else { format!("{v:.decimals$}") };
        assert_eq!(fast, format!("{v:.decimals$}"), "{v:e} with {decimals} decimals");
    }

    #[test]
    fn the_fast_path_takes_nearly_every_value() {
        // A test that the fallback is rare, so the equality tests above
        // exercise the row's own digits and not std against itself.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let taken = (0..10_000).filter(|_| Row::new().fixed(rng.random_range(-4000.0..4000.0), 2)).count();
        assert!(taken > 9_900, "{taken}");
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
