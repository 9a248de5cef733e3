//! Structure-aware: streams of `Frame` messages built from the proto's
//! types (any field values, boxes, depths, embeddings, indices and yaws),
//! through the wire (encode, decode), the conversion the gRPC door uses and
//! a session's tracker.
#![no_main]

use arbitrary::Arbitrary;
use cylindtrack::service::proto as pb;
use cylindtrack::service::wire::proto::frame_from_proto;
use cylindtrack::service::wire::frame::FramePayload;
use libfuzzer_sys::fuzz_target;
use prost::Message;

#[derive(Arbitrary, Debug)]
struct FuzzDetection {
    has_box: bool,
    x: f64,
    y: f64,
    w: f64,
    h: f64,
    score: f64,
    depth: Option<f64>,
    class_id: Option<i64>,
    embedding: Vec<f32>,
}

#[derive(Arbitrary, Debug)]
struct FuzzFrame {
    frame_index: u64,
    ego_yaw: Option<f64>,
    detections: Vec<FuzzDetection>,
}

#[derive(Arbitrary, Debug)]
struct Stream {
    preset: u8,
    frames: Vec<FuzzFrame>,
}

fuzz_target!(|stream: Stream| {
    let mut tracker = cylindtrack_fuzz::tracker(stream.preset);
    for f in stream.frames.into_iter().take(64) {
        let items = f
            .detections
            .into_iter()
            .take(64)
            .map(|d| pb::Detection {
                r#box: d.has_box.then_some(pb::Box { x: d.x, y: d.y, w: d.w, h: d.h }),
                score: d.score,
                depth: d.depth,
                class_id: d.class_id,
                embedding: d.embedding,
            })
            .collect();
        let frame = pb::Frame {
            frame_index: f.frame_index,
            ego_yaw: f.ego_yaw,
            input: Some(pb::frame::Input::Detections(pb::Detections { items })),
            ..Default::default()
        };
        let wire = pb::TrackRequest { kind: Some(pb::track_request::Kind::Frame(frame)) }.encode_to_vec();
        let Ok(pb::TrackRequest { kind: Some(pb::track_request::Kind::Frame(frame)) }) = pb::TrackRequest::decode(&wire[..]) else {
            panic!("an encoded frame does not decode");
        };
        match frame_from_proto(frame) {
            Ok(input) => {
                let FramePayload::Detections(detections) = input.payload else { panic!("detections became an image") };
                cylindtrack_fuzz::step(&mut tracker, input.frame_index, &detections, input.ego_yaw);
            }
            Err(e) => cylindtrack_fuzz::check_error(&e.into()),
        }
    }
});
