//! Bytes as each JSON body the HTTP door parses (a frame, a session to
//! create), then the conversions and the tracker.
#![no_main]

use cylindtrack::service::wire::frame::{FrameInput, FramePayload};
use cylindtrack::service::wire::json::{CreateSessionJson, FrameJson};
use cylindtrack::session::SessionSpec;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(body) = serde_json::from_slice::<FrameJson>(data) {
        let input: FrameInput = body.into();
        let mut tracker = cylindtrack_fuzz::tracker(data.len() as u8);
        if let FramePayload::Detections(d) = input.payload {
            cylindtrack_fuzz::step(&mut tracker, input.frame_index, &d, input.ego_yaw);
            cylindtrack_fuzz::step(&mut tracker, input.frame_index.saturating_add(1), &d, input.ego_yaw);
        }
    } else if let Err(e) = serde_json::from_slice::<FrameJson>(data) {
        let words = cylindtrack::error::in_api_terms(&e.to_string());
        assert!(!words.contains(" f64") && !words.contains(" u64"), "{words}");
    }
    if let Ok(body) = serde_json::from_slice::<CreateSessionJson>(data) {
        let spec: SessionSpec = body.into();
        match spec.with_defaults().tracker() {
            Ok(t) => cylindtrack_fuzz::check_storable(&t),
            Err(e) => cylindtrack_fuzz::check_error(&e.into()),
        }
    }
});
