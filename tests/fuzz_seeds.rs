//! The fuzz targets' seeds (fuzz/seeds/<target>/): a valid message, body,
//! file or checkpoint of each kind, made by the library itself, so that the
//! fuzzer starts from inputs that reach deep into each decoder. This test
//! checks the committed seeds are what the library makes today (a changed
//! format would leave the fuzzer starting from refused inputs);
//! `CYLINDTRACK_WRITE_FUZZ_SEEDS=1 cargo test --test fuzz_seeds` rewrites them.

use cylindtrack::geometry::{BBox, ErpFrame};
use cylindtrack::service::proto as pb;
use cylindtrack::store::Checkpoint;
use cylindtrack::tracker::{Detection, Preset, Tracker};
use prost::Message;
use std::path::Path;

fn write(dir: &Path, target: &str, name: &str, bytes: &[u8]) {
    let d = dir.join(target);
    std::fs::create_dir_all(&d).expect("seed dir");
    std::fs::write(d.join(name), bytes).expect("seed written");
}

#[test]
fn the_committed_fuzz_seeds_are_what_the_library_makes() {
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds");
    if std::env::var_os("CYLINDTRACK_WRITE_FUZZ_SEEDS").is_some() {
        make_seeds(&committed);
        return;
    }
    let fresh = tempfile::tempdir().unwrap();
    make_seeds(fresh.path());
    let mut compared = 0;
    for target in std::fs::read_dir(fresh.path()).unwrap() {
        let target = target.unwrap().path();
        for seed in std::fs::read_dir(&target).unwrap() {
            let seed = seed.unwrap().path();
            let name = seed.strip_prefix(fresh.path()).unwrap();
            let stored = std::fs::read(committed.join(name))
                .unwrap_or_else(|_| panic!("fuzz/seeds/{} is missing; rewrite the seeds", name.display()));
            assert!(
                stored == std::fs::read(&seed).unwrap(),
                "fuzz/seeds/{} is stale; rewrite the seeds",
                name.display()
            );
            compared += 1;
        }
    }
    assert!(compared >= 12, "{compared} seeds");
}

fn make_seeds(dir: &Path) {
    let detection = |x: f64| pb::Detection {
        r#box: Some(pb::Box { x, y: 300.0, w: 40.0, h: 100.0 }),
        score: 0.9,
        depth: Some(3.5),
        class_id: Some(0),
        embedding: vec![0.5, -0.5, 0.25, 0.0],
    };
    let frame = |i: u64| pb::Frame {
        frame_index: i,
        ego_yaw: Some(0.01),
        input: Some(pb::frame::Input::Detections(pb::Detections { items: vec![detection(2030.0), detection(500.0)] })),
        ..Default::default()
    };
    let open = pb::SessionOpen {
        session_id: "robot-1/cam-0".into(),
        width: 2048,
        height: 1024,
        fps: 30.0,
        preset: "cylindtrack".into(),
        settings: [("lambda_z".to_string(), "0.3".to_string())].into_iter().collect(),
        ..Default::default()
    };
    write(
        dir,
        "grpc_bytes",
        "open",
        &pb::TrackRequest { kind: Some(pb::track_request::Kind::Open(open.clone())) }.encode_to_vec(),
    );
    write(
        dir,
        "grpc_bytes",
        "frame",
        &pb::TrackRequest { kind: Some(pb::track_request::Kind::Frame(frame(1))) }.encode_to_vec(),
    );
    write(
        dir,
        "grpc_bytes",
        "track_frame",
        &pb::TrackFrameRequest { session_id: "s".into(), frame: Some(frame(7)) }.encode_to_vec(),
    );
    write(dir, "grpc_bytes", "create", &pb::CreateSessionRequest { open: Some(open) }.encode_to_vec());
    write(dir, "grpc_frames", "zeros", &[0u8; 256]);

    write(dir, "json_bodies", "frame", br#"{"frame_index":3,"ego_yaw":0.1,"detections":[{"box":{"x":2030,"y":300,"w":40,"h":100},"score":0.9,"depth":3.5,"class_id":1,"embedding":[0.5,0.5]}]}"#);
    write(dir, "json_bodies", "create", br#"{"session_id":"a","width":2048,"height":1024,"fps":10,"preset":"bytetrack","settings":{"tau_match":"0.7"},"input":"images"}"#);

    write(dir, "mot_text", "det7", b"1,-1,2030.5,300,40,100,0.9\n1,-1,500,300,40,100,0.4\n2,-1,2034,300,40,100,0.9\n");
    write(dir, "mot_text", "det11", b"1,-1,2030.5,300,40,100,0.9,-1,-1,-1,3.5\n3,-1,10,20,30,40,0.6,-1,-1,-1,7\n");
    write(dir, "mot_text", "ego", b"1,0.01\n2,-0.02\n");

    write(dir, "service_toml", "serve", b"grpc_addr = \"127.0.0.1:0\"\n[limits]\nmax_sessions = 10\nidle_timeout_secs = 30.0\n[store]\nurl = \"none\"\n[auth]\nmode = \"none\"\n");
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for entry in std::fs::read_dir(models).into_iter().flatten().flatten() {
        for file in std::fs::read_dir(entry.path()).into_iter().flatten().flatten() {
            let path = file.path();
            if path.extension().is_some_and(|e| e == "toml") {
                // every model's contract is `detector.toml`: name the seed by its folder
                let name = entry.file_name().to_string_lossy().into_owned();
                write(dir, "model_contract", &name, &std::fs::read(&path).unwrap());
            }
        }
    }

    let img = image_rgb(64, 32);
    let mut png = std::io::Cursor::new(Vec::new());
    image::RgbImage::from_raw(64, 32, img.clone())
        .expect("64x32 pixels")
        .write_to(&mut png, image::ImageFormat::Png)
        .expect("png encodes");
    write(dir, "image_header", "png", png.get_ref());
    write(dir, "image_header", "rgb", &img);

    let mut tracker = Tracker::new(Preset::Cylindtrack.config(), ErpFrame::new(2048.0, 1024.0).unwrap(), 30.0).unwrap();
    for f in 1..=12u64 {
        let d = [
            Detection::new(BBox::new((2030.0 + 4.0 * f as f64) % 2048.0, 300.0, 40.0, 100.0), 0.9).with_depth(3.5),
            Detection::new(BBox::new(500.0, 300.0, 40.0, 100.0), 0.8).with_depth(6.0),
        ];
        tracker.step(f, &d, None).unwrap();
    }
    write(dir, "checkpoint", "tracker", Checkpoint::encode(&tracker, 12, 40, None, None).unwrap().as_bytes());
    let detector_state =
        cylindtrack::detector::StreamState { frame: 12, tensors: vec![vec![0.5, -1.25, 3.0e-8], vec![7.0; 4]] };
    let with_state = Checkpoint::encode(&tracker, 12, 40, None, Some(&detector_state)).unwrap();
    write(dir, "checkpoint", "tracker_stream", with_state.as_bytes());
}

fn image_rgb(w: usize, h: usize) -> Vec<u8> {
    (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect()
}
