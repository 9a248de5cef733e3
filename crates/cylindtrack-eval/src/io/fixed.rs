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

    #[inline]
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Appends `text`; false (and nothing appended) when it does not fit.
    /// Byte by byte: the texts are a few bytes, where a `memcpy` call costs
    /// more than the copy.
    #[inline]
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
    /// front).
    #[inline]
    pub fn digits(&mut self, v: u64, min_digits: usize) -> bool {
        let end = self.len + decimal_digits(v).max(min_digits);
        if end > self.bytes.len() {
            return false;
        }
        write_backwards(&mut self.bytes[self.len..end], v);
        self.len = end;
        true
    }

    #[inline]
    pub fn integer(&mut self, v: u64) -> bool {
        self.digits(v, 1)
    }

    /// Appends `v` as `{:.DECIMALS$}` would; false when `v` needs std's
    /// exact algorithm (near a rounding boundary, too large, not finite) or
    /// does not fit, and then the row is left as it was. The number of
    /// decimals is a constant so that the scale's divisions are
    /// multiplications, and the sign, the whole part, the point and the
    /// decimals are placed with one length check.
    #[inline]
    pub fn fixed<const DECIMALS: usize>(&mut self, v: f64) -> bool {
        const { assert!(DECIMALS <= 9) };
        let scale = POWERS_U64[DECIMALS];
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
        let rounded = whole + u64::from(fraction > 0.5);
        let (units, decimals) = (rounded / scale, rounded % scale);
        let sign = usize::from(v.is_sign_negative());
        let point = self.len + sign + decimal_digits(units);
        let end = if DECIMALS > 0 { point + 1 + DECIMALS } else { point };
        if end > self.bytes.len() {
            return false;
        }
        if sign == 1 {
            self.bytes[self.len] = b'-';
        }
        write_backwards(&mut self.bytes[self.len + sign..point], units);
        if DECIMALS > 0 {
            self.bytes[point] = b'.';
            write_backwards(&mut self.bytes[point + 1..end], decimals);
        }
        self.len = end;
        true
    }

    #[inline]
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.bytes[..self.len]).expect("a row holds ASCII")
    }
}

/// "00" to "99", each two ASCII bytes.
const DIGIT_PAIRS: [u8; 200] = {
    let mut pairs = [0u8; 200];
    let mut k = 0;
    while k < 100 {
        pairs[2 * k] = b'0' + (k / 10) as u8;
        pairs[2 * k + 1] = b'0' + (k % 10) as u8;
        k += 1;
    }
    pairs
};

/// How many decimal digits `v` has (1 for 0), counted up from one digit:
/// the numbers of a track row have a few digits, where this is cheaper
/// than `ilog10` (which was a third of writing the digits).
#[inline]
fn decimal_digits(v: u64) -> usize {
    let mut count = 1;
    while count < POWERS_U64.len() && v >= POWERS_U64[count] {
        count += 1;
    }
    count
}

/// 10^0 to 10^19, every power of ten a `u64` holds.
const POWERS_U64: [u64; 20] = {
    let mut powers = [1u64; 20];
    let mut k = 1;
    while k < 20 {
        powers[k] = powers[k - 1] * 10;
        k += 1;
    }
    powers
};

/// `v`'s last `slot.len()` decimal digits into `slot`, zeros in front, from
/// the last digit two at a time (one division per pair, half the divisions
/// of a digit-by-digit loop), byte by byte: two bytes, where a `memcpy` call
/// costs more than the copy.
#[inline]
fn write_backwards(slot: &mut [u8], mut v: u64) {
    let mut at = slot.len();
    while at >= 2 {
        let pair = (v % 100) as usize * 2;
        v /= 100;
        at -= 2;
        slot[at] = DIGIT_PAIRS[pair];
        slot[at + 1] = DIGIT_PAIRS[pair + 1];
    }
    if at == 1 {
        slot[0] = b'0' + (v % 10) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// The row's digits, or `{:.N}`'s where the row declines (as
    /// `io::format_tracks` falls back), are std's.
    fn check(v: f64, decimals: usize) {
        let mut row = Row::new();
        let taken = match decimals {
            0 => row.fixed::<0>(v),
            2 => row.fixed::<2>(v),
            4 => row.fixed::<4>(v),
            _ => unreachable!("the decimals the tests use"),
        };
        let fast = if taken { row.as_str().to_string() } else { format!("{v:.decimals$}") };
        assert_eq!(fast, format!("{v:.decimals$}"), "{v:e} with {decimals} decimals");
    }

    /// Every digit count and zero padding, against std's integer text.
    #[test]
    fn digits_are_std_digits() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut values: Vec<u64> = (0..=20)
            .flat_map(|e| {
                let p = 10u64.checked_pow(e).unwrap_or(u64::MAX);
                [p.saturating_sub(1), p, p.saturating_add(1)]
            })
            .collect();
        values.extend((0..100_000).map(|_| rng.random::<u64>() >> rng.random_range(0..64)));
        values.push(u64::MAX);
        for v in values {
            for min_digits in [1, 2, 4, 9] {
                let mut row = Row::new();
                assert!(row.digits(v, min_digits));
                assert_eq!(row.as_str(), format!("{v:0min_digits$}"));
            }
        }
    }

    #[test]
    fn the_fast_path_takes_nearly_every_value() {
        // A test that the fallback is rare, so the equality tests above
        // exercise the row's own digits and not std against itself.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let taken = (0..10_000).filter(|_| Row::new().fixed::<2>(rng.random_range(-4000.0..4000.0))).count();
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
