//! The one MOTChallenge line reader: numbered, trimmed records split on
//! commas, and typed fields whose errors name the file, the line and the
//! column. Detections (`io`), ground truth and tracker output (`eval::mot`)
//! are all read through it.

use crate::{Error, Result};
use cylindtrack_core::geometry::BBox;
use std::path::Path;

pub(crate) fn parse_error(path: &Path, line: usize, reason: impl Into<String>) -> Error {
    Error::Parse { path: path.to_path_buf(), line, reason: reason.into() }
}

/// Calls `f` with each numbered, trimmed, non-empty, non-comment line
/// split on commas (a trailing comma adds no column). One column buffer
/// serves every line: a benchmark file has a hundred thousand short lines,
/// where a vector per line costs more than the numbers' parsing.
pub(crate) fn each_record<'t>(text: &'t str, mut f: impl FnMut(usize, &[&'t str]) -> Result<()>) -> Result<()> {
    let mut cols: Vec<&'t str> = Vec::with_capacity(16);
    each_line(text, |line, record| {
        split_columns(record, &mut cols);
        f(line, &cols)
    })
}

/// Calls `f` with each numbered, trimmed, non-empty, non-comment line. The
/// lines are found with `memchr`'s vector search: `str::lines`' `char`
/// searcher cost a fifth of reading a detection row.
pub(crate) fn each_line<'t>(text: &'t str, mut f: impl FnMut(usize, &'t str) -> Result<()>) -> Result<()> {
    let ends = memchr::memchr_iter(b'\n', text.as_bytes()).chain(std::iter::once(text.len()));
    let mut start = 0;
    for (i, end) in ends.enumerate() {
        // '\n' is ASCII, so both sides of it are whole characters; a '\r'
        // before it is trimmed with the other white space.
        let line = trim(&text[start..end]);
        start = end + 1;
        if !line.is_empty() && !line.starts_with('#') {
            f(i + 1, line)?;
        }
    }
    Ok(())
}

/// `line`'s trimmed comma-separated columns into `cols` (a trailing comma
/// adds no column). Byte by byte: the columns are a few bytes apart, where
/// a vector search per comma costs more than it saves.
pub(crate) fn split_columns<'t>(line: &'t str, cols: &mut Vec<&'t str>) {
    cols.clear();
    let mut start = 0;
    for (at, byte) in line.bytes().enumerate() {
        if byte == b',' {
            // ',' is ASCII, so both sides of it are whole characters.
            cols.push(trim(&line[start..at]));
            start = at + 1;
        }
    }
    let last = trim(&line[start..]);
    if cols.is_empty() || !last.is_empty() {
        cols.push(last);
    }
}

/// A decimal number as `str::parse::<f64>` reads it (the same values and the
/// same refusals). A MOTChallenge file's numbers are short fixed-point
/// decimals (`1093.689`), read here by [`plain_decimal`]; the rest go
/// through fast-float2, and whatever that does not read as a finite number
/// to std (the test below holds all three to std's answers).
pub(crate) fn parse_f64(raw: &str) -> Option<f64> {
    if let Some(v) = plain_decimal(raw.as_bytes()) {
        return Some(v);
    }
    match fast_float2::parse::<f64, _>(raw) {
        Ok(v) if v.is_finite() => Some(v),
        _ => raw.parse().ok(),
    }
}

/// `[-]digits[.digits]` with at most 19 digits whose value, without the
/// point, is at most 2^53: that integer and the power of ten (10^k exact
/// for k <= 22) are both exact doubles, so one IEEE division rounds the
/// exact quotient correctly, which is the value std reads (Clinger's fast
/// path). `None` for anything else, which the general readers decide. A
/// general reader spent about 170 instructions on each such number, most of
/// reading a detection row (docs/benchmarks.md, offline tracking).
pub(crate) fn plain_decimal(raw: &[u8]) -> Option<f64> {
    match plain_decimal_field(raw)? {
        (v, None) => Some(v),
        (_, Some(_)) => None,
    }
}

/// [`plain_decimal`] of the bytes up to the first comma, with what follows
/// the comma (`None`: the field ran to the end). A row read field by field
/// this way is split and parsed in one pass.
pub(crate) fn plain_decimal_field(raw: &[u8]) -> Option<(f64, Option<&[u8]>)> {
    const EXACT_POWERS: [f64; 23] = [
        1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19,
        1e20, 1e21, 1e22,
    ];
    let (negative, body) = match raw.split_first() {
        Some((b'-', rest)) => (true, rest),
        _ => (false, raw),
    };
    // The whole digits, then the point and the decimals: two tight loops.
    // The arithmetic wraps because a field of over 19 digits, which could
    // overflow, is refused after them.
    let mut mantissa: u64 = 0;
    let mut digit_run = |from: usize| {
        let mut at = from;
        while let Some(d) = body.get(at).map(|b| b.wrapping_sub(b'0')).filter(|&d| d < 10) {
            mantissa = mantissa.wrapping_mul(10).wrapping_add(u64::from(d));
            at += 1;
        }
        at
    };
    let units_end = digit_run(0);
    let (end, decimals) = if body.get(units_end) == Some(&b'.') {
        let end = digit_run(units_end + 1);
        (end, end - units_end - 1)
    } else {
        (units_end, 0)
    };
    let rest = match body.get(end) {
        None => None,
        Some(b',') => Some(&body[end + 1..]),
        Some(_) => return None,
    };
    let digits = units_end + decimals;
    if digits == 0 || digits > 19 || mantissa > 1 << 53 {
        return None;
    }
    let v = mantissa as f64 / EXACT_POWERS[decimals];
    Some((if negative { -v } else { v }, rest))
}

/// A field of nothing but ASCII digits (at most 19, so no overflow) as its
/// integer; `None` for anything else, which is read as a number first.
fn plain_integer(raw: &[u8]) -> Option<u64> {
    match plain_integer_field(raw)? {
        (v, None) => Some(v),
        (_, Some(_)) => None,
    }
}

/// [`plain_integer`] of the bytes up to the first comma, with what follows
/// it, as [`plain_decimal_field`].
pub(crate) fn plain_integer_field(raw: &[u8]) -> Option<(u64, Option<&[u8]>)> {
    let (field, rest) = match raw.iter().position(|&b| b == b',') {
        Some(at) => (&raw[..at], Some(&raw[at + 1..])),
        None => (raw, None),
    };
    if field.is_empty() || field.len() > 19 {
        return None;
    }
    let v = field.iter().try_fold(0u64, |acc, &b| b.is_ascii_digit().then(|| acc * 10 + u64::from(b - b'0')))?;
    Some((v, rest))
}

/// `str::trim`, with its Unicode search skipped when both ends are
/// printable ASCII (every whitespace character is a control or space byte,
/// or not ASCII), as nearly every field is.
fn trim(s: &str) -> &str {
    let printable = |b: Option<&u8>| b.is_some_and(|&b| b > b' ' && b < 0x7f);
    if printable(s.as_bytes().first()) && printable(s.as_bytes().last()) { s } else { s.trim() }
}

pub(crate) struct Fields<'a> {
    pub path: &'a Path,
    pub line: usize,
    pub cols: &'a [&'a str],
}

impl Fields<'_> {
    /// The column as a number, finite or not (detections are checked
    /// afterwards with their own field names).
    pub(crate) fn parsed(&self, k: usize, name: &str) -> Result<f64> {
        let raw = self.cols[k];
        parse_f64(raw).ok_or_else(|| parse_error(self.path, self.line, format!("{name} {raw:?} is not a number")))
    }

    pub(crate) fn number(&self, k: usize, name: &str) -> Result<f64> {
        let v = self.parsed(k, name)?;
        if !v.is_finite() {
            return Err(parse_error(self.path, self.line, format!("{name} {:?} is not finite", self.cols[k])));
        }
        Ok(v)
    }

    pub(crate) fn optional(&self, k: usize, name: &str) -> Result<Option<f64>> {
        if k < self.cols.len() { self.number(k, name).map(Some) } else { Ok(None) }
    }

    pub(crate) fn integer(&self, k: usize, name: &str, min: f64) -> Result<u64> {
        // The common case, digits only, skips the float; what it does not
        // take (signs, points, exponents, out of range) is read as before.
        if let Some(v) = plain_integer(self.cols[k].as_bytes())
            && v as f64 >= min
            && v <= u64::from(u32::MAX)
        {
            return Ok(v);
        }
        let v = self.number(k, name)?;
        if v.fract() != 0.0 || v < min || v > u32::MAX as f64 {
            let what = if min > 0.0 { "an integer >= 1" } else { "a non-negative integer" };
            return Err(parse_error(self.path, self.line, format!("{name} {:?} is not {what}", self.cols[k])));
        }
        Ok(v as u64)
    }

    pub(crate) fn bbox(&self) -> Result<BBox> {
        let b = BBox::new(self.number(2, "x")?, self.number(3, "y")?, self.number(4, "w")?, self.number(5, "h")?);
        if b.w < 0.0 || b.h < 0.0 {
            return Err(parse_error(self.path, self.line, format!("negative box size {} x {}", b.w, b.h)));
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn numbers_parse_as_std_parses_them() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut texts: Vec<String> = [
            "0",
            "-0",
            "+1",
            "1.",
            ".5",
            "-.5",
            "1e5",
            "1E-5",
            "1e400",
            "-1e-400",
            "12.345678901234567890",
            "inf",
            "-inf",
            "NaN",
            "infinity",
            "",
            "-",
            ".",
            "e5",
            "1e",
            "1.2.3",
            "1,5",
            " 1",
            "0x10",
            "1_000",
            "--1",
            "1e+",
            "9007199254740993",
            "4.9406564584124654e-324",
            "2.2250738585072011e-308",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        for _ in 0..100_000 {
            let v: f64 = match rng.random_range(0..3) {
                0 => rng.random_range(-5000.0..5000.0),
                1 => f64::from_bits(rng.random::<u64>()),
                _ => rng.random_range(-1e6..1e6_f64).round() / 100.0,
            };
            texts.push(format!("{v}"));
            texts.push(format!("{v:.2}"));
            texts.push(format!("{v:e}"));
            // Plain decimals of up to 21 digits with the point anywhere:
            // either side of the 19-digit and 2^53 limits of the fast path.
            let digits: String =
                (0..rng.random_range(1..=21)).map(|_| char::from(b'0' + rng.random_range(0..10u8))).collect();
            let at = rng.random_range(0..=digits.len());
            let sign = if rng.random_bool(0.5) { "-" } else { "" };
            texts.push(format!("{sign}{}.{}", &digits[..at], &digits[at..]));
            texts.push(format!("{sign}{digits}"));
        }
        for m in [(1u64 << 53) - 1, 1 << 53, (1 << 53) + 1, 9_999_999_999_999_999_999] {
            for decimals in [0, 1, 5, 19] {
                let text = m.to_string();
                let at = text.len().saturating_sub(decimals);
                texts.push(format!("{}.{}", &text[..at], &text[at..]));
            }
        }
        for t in &texts {
            let std = t.parse::<f64>().ok();
            let ours = parse_f64(t);
            assert!(
                std.map(f64::to_bits) == ours.map(f64::to_bits)
                    || (std.is_some_and(f64::is_nan) && ours.is_some_and(f64::is_nan)),
                "{t:?}: std {std:?}, ours {ours:?}"
            );
        }
    }
}
