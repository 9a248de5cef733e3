//! Text as a MOTChallenge detection file and as an `ego.txt`, read the way
//! `track` reads them, and the detections read tracked.
#![no_main]

use cylindtrack::geometry::ErpFrame;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|text: &str| {
    let frame = ErpFrame::new(2048.0, 1024.0).unwrap();
    let path = Path::new("fuzz.txt");
    match cylindtrack::io::parse_detections(text, path, &frame) {
        Ok(frames) => {
            let mut tracker = cylindtrack_fuzz::tracker(text.len() as u8);
            for (f, detections) in frames.iter().take(32) {
                cylindtrack_fuzz::step(&mut tracker, *f, detections, None);
            }
        }
        Err(e) => cylindtrack_fuzz::check_error(&e.into()),
    }
    if let Err(e) = cylindtrack::io::parse_ego(text, path) {
        cylindtrack_fuzz::check_error(&e.into());
    }
});
