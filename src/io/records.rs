//! The one MOTChallenge line reader: numbered, trimmed records split on
//! commas, and typed fields whose errors name the file, the line and the
//! column. Detections (`io`), ground truth and tracker output (`eval::mot`)
//! are all read through it.

use crate::geometry::BBox;
use crate::{Error, Result};
use std::path::Path;

pub(crate) fn parse_error(path: &Path, line: usize, reason: impl Into<String>) -> Error {
    Error::Parse { path: path.to_path_buf(), line, reason: reason.into() }
}

/// Calls `f` with each numbered, trimmed, non-empty, non-comment line
/// split on commas (a trailing comma adds no column). One column buffer
/// serves every line, and the split looks at bytes: a benchmark file has
/// a hundred thousand short lines, where a vector and a `char` searcher per
/// line cost more than the numbers' parsing.
pub(crate) fn each_record<'t>(text: &'t str, mut f: impl FnMut(usize, &[&'t str]) -> Result<()>) -> Result<()> {
    let mut cols: Vec<&'t str> = Vec::with_capacity(16);
    for (i, line) in text.lines().enumerate() {
        let line = trim(line);
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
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
        f(i + 1, &cols)?;
    }
    Ok(())
}

/// A decimal number as `str::parse::<f64>` reads it (the same values and the
/// same refusals), through fast-float2: std's parser spends about twice the
/// instructions on the short fixed-point numbers MOTChallenge files hold.
pub(crate) fn parse_f64(raw: &str) -> Option<f64> {
    // A finite number fast-float2 reads is what std reads; anything else
    // (inf, NaN, out of range, malformed) is std's to decide, so both
    // readers agree on every input (the test below holds them to it).
    match fast_float2::parse::<f64, _>(raw) {
        Ok(v) if v.is_finite() => Some(v),
        _ => raw.parse().ok(),
    }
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
