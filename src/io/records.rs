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

/// Numbered, trimmed, non-empty, non-comment lines split on commas.
pub(crate) fn records(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#')).map(
        |(n, l)| {
            let mut cols: Vec<&str> = l.split(',').map(str::trim).collect();
            if cols.len() > 1 && cols.last() == Some(&"") {
                cols.pop();
            }
            (n, cols)
        },
    )
}

pub(crate) struct Fields<'a> {
    pub path: &'a Path,
    pub line: usize,
    pub cols: Vec<&'a str>,
}

impl Fields<'_> {
    /// The column as a number, finite or not (detections are checked
    /// afterwards with their own field names).
    pub(crate) fn parsed(&self, k: usize, name: &str) -> Result<f64> {
        let raw = self.cols[k];
        raw.parse().map_err(|_| parse_error(self.path, self.line, format!("{name} {raw:?} is not a number")))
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
