//! Bytes as a stored checkpoint: refused as unreadable, or restored to a
//! tracker that is valid, steps, and stores again.
#![no_main]

use cylindtrack::geometry::BBox;
use cylindtrack::store::Checkpoint;
use cylindtrack::tracker::Detection;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(checkpoint) = Checkpoint::decode(data) else { return };
    let mut tracker = checkpoint.tracker;
    cylindtrack_fuzz::check_storable(&tracker);
    let next = tracker.last_frame().map_or(0, |f| f.saturating_add(1));
    let detections = [Detection::new(BBox::new(100.0, 100.0, 40.0, 80.0), 0.9).with_depth(3.0)];
    cylindtrack_fuzz::step(&mut tracker, next, &detections, None);
    let _ = tracker.last_output();
});
