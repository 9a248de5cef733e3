//! The commands' progress bars: on stderr when it is a terminal (indicatif
//! hides them otherwise), with a whole-number rate.

use indicatif::{ProgressBar, ProgressState, ProgressStyle};
use std::fmt::Write;

/// A bar over `len` frames (0: set later), labelled `label`.
pub fn bar(label: impl Into<String>, len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} frames {rate} eta {eta}")
            .expect("static template")
            // indicatif's own {per_sec} prints e.g. "5,598.6887/s".
            .with_key("rate", |state: &ProgressState, w: &mut dyn Write| {
                let _ = write!(w, "{}", rate_text(state.per_sec()));
            })
            .progress_chars("=> "),
    );
    bar.set_prefix(label.into());
    bar
}

/// A rate as a person reads it: whole frames per second, one decimal below 10.
pub fn rate_text(per_sec: f64) -> String {
    if !per_sec.is_finite() {
        "- frames/s".into()
    } else if per_sec < 10.0 {
        format!("{per_sec:.1} frames/s")
    } else {
        format!("{per_sec:.0} frames/s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_print_without_long_fractions() {
        assert_eq!(rate_text(5598.6887), "5599 frames/s");
        assert_eq!(rate_text(2.345), "2.3 frames/s");
        assert_eq!(rate_text(f64::INFINITY), "- frames/s");
    }
}
