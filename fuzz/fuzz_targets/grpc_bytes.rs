//! Raw bytes as each request message the gRPC door decodes, then the
//! conversions and checks a decoded request goes through.
#![no_main]

use cylindtrack::service::wire::frame::FramePayload;
use cylindtrack::service::proto as pb;
use cylindtrack::service::wire::proto::{frame_from_proto, spec_from_open};
use libfuzzer_sys::fuzz_target;
use prost::Message;

fn open(open: &pb::SessionOpen) {
    if let Err(e) = cylindtrack::session::SessionKey::new("t", &open.session_id) {
        cylindtrack_fuzz::check_error(&e.into());
    }
    let requested = spec_from_open(open);
    match requested.clone().with_defaults().tracker() {
        Ok(tracker) => cylindtrack_fuzz::check_storable(&tracker),
        Err(e) => cylindtrack_fuzz::check_error(&e.into()),
    }
}

fn frame(frame: pb::Frame) {
    let mut tracker = cylindtrack_fuzz::tracker(0);
    match frame_from_proto(frame) {
        Ok(input) => {
            if let FramePayload::Detections(d) = input.payload {
                cylindtrack_fuzz::step(&mut tracker, input.frame_index, &d, input.ego_yaw);
            }
        }
        Err(e) => cylindtrack_fuzz::check_error(&e.into()),
    }
}

fuzz_target!(|data: &[u8]| {
    match pb::TrackRequest::decode(data).map(|r| r.kind) {
        Ok(Some(pb::track_request::Kind::Open(o))) => open(&o),
        Ok(Some(pb::track_request::Kind::Frame(f))) => frame(f),
        _ => {}
    }
    if let Ok(r) = pb::TrackFrameRequest::decode(data)
        && let Some(f) = r.frame
    {
        frame(f);
    }
    if let Ok(r) = pb::CreateSessionRequest::decode(data)
        && let Some(o) = r.open
    {
        open(&o);
    }
    let _ = pb::TrackHistoryRequest::decode(data);
    let _ = pb::CloseSessionRequest::decode(data);
});
