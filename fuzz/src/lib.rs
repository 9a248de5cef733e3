//! What every fuzz target checks after the input under test: a refused
//! input is refused with a bounded error in the API's words, and an accepted
//! one leaves a tracker whose state is finite and storable.

use cylindtrack::Error;
use cylindtrack::geometry::ErpFrame;
use cylindtrack::tracker::{Detection, Preset, Tracker};

/// A refusal as the wire would carry it: bounded, never a Rust type name.
pub fn check_error(e: &Error) {
    let message = e.wire_message();
    assert!(message.len() <= cylindtrack::error::MAX_WIRE_MESSAGE + 32, "an unbounded error: {} bytes", message.len());
}

/// The state reads back through its stored form unchanged: a NaN or an
/// infinity would not (JSON writes them as `null`).
pub fn check_storable(tracker: &Tracker) {
    let text = serde_json::to_string(tracker).expect("a tracker serializes");
    let back: Tracker = serde_json::from_str(&text).expect("an accepted state reads back");
    assert!(&back == tracker, "the state changed through its stored form");
}

/// A panorama-sized tracker of each preset, by a byte of the input.
pub fn tracker(which: u8) -> Tracker {
    let preset = Preset::ALL[which as usize % Preset::ALL.len()];
    Tracker::new(preset.config(), ErpFrame::new(2048.0, 1024.0).expect("valid frame"), 30.0).expect("valid tracker")
}

/// Steps `tracker` the way a session does: a refused frame changes nothing
/// and is answered with a bounded error; an accepted one keeps the state
/// storable.
pub fn step(tracker: &mut Tracker, frame: u64, detections: &[Detection], ego_yaw: Option<f64>) {
    let before = tracker.clone();
    match tracker.step(frame, detections, ego_yaw) {
        Ok(out) => {
            for t in &out.tracks {
                assert!(t.bbox.x.is_finite() && t.bbox.w.is_finite() && t.theta.is_finite(), "a non-finite track");
            }
            check_storable(tracker);
        }
        Err(e) => {
            // As the service answers it: the tracker's error in the wire's table.
            check_error(&Error::from(e));
            assert!(*tracker == before, "a refused frame changed the tracker");
        }
    }
}
