//! `bench service` compares like with like: the echo it measures against
//! answers the same stream with responses of the service's shape and size,
//! and every row reports each of its rounds.

use cylindtrack::client::loadgen::synthetic_frame;
use cylindtrack::commands::bench;
use cylindtrack::commands::bench::echo;
use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use prost::Message;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// Streams `frames` loadgen frames to `addr` and returns the responses.
async fn stream(addr: String, frames: u64) -> Vec<pb::TrackResponse> {
    let mut client = TrackingServiceClient::connect(format!("http://{addr}")).await.unwrap();
    let (tx, rx) = mpsc::channel(4);
    let open =
        pb::SessionOpen { session_id: "fairness".into(), width: 2048, height: 480, fps: 30.0, ..Default::default() };
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.unwrap();
    let mut responses = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut out = Vec::new();
    for f in 1..=frames {
        let frame = synthetic_frame(f, 20, 2048, 480);
        tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame)) }).await.unwrap();
        out.push(responses.message().await.unwrap().expect("one response per frame"));
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_echo_answers_with_the_services_shape_and_size() {
    let config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    let server = cylindtrack::service::start(config).await.unwrap();
    let (echo_addr, echo_task) = echo::spawn("127.0.0.1:0").await.unwrap();
    let frames = 30;
    let service = stream(server.grpc_addr.to_string(), frames).await;
    let echoed = stream(echo_addr.to_string(), frames).await;
    // From frame 2 on every detection has its confirmed track in the service.
    for (s, e) in service.iter().zip(&echoed).skip(2) {
        assert!(s.error.is_none(), "{:?}", s.error);
        assert_eq!(s.tracks.len(), e.tracks.len(), "frame {}", s.frame_index);
        assert_eq!(e.session_id, s.session_id);
        assert!(e.timings.is_some() && s.timings.is_some());
        // Every field the service sets is set in the echo, so that the two
        // encode to about the same bytes (the values differ).
        let fields = |t: &pb::TrackOut| {
            [
                t.theta != 0.0,
                t.theta_velocity != 0.0,
                t.y_center_velocity != 0.0,
                t.aspect_velocity != 0.0,
                t.height_velocity != 0.0,
                t.depth.is_some(),
                t.depth_velocity.is_some(),
                t.observed_depth.is_some(),
                t.ground_x.is_some(),
                t.ground_z.is_some(),
                t.age != 0,
                t.hits != 0,
            ]
        };
        for (ts, te) in s.tracks.iter().zip(&e.tracks) {
            for (k, (set_by_service, set_by_echo)) in fields(ts).into_iter().zip(fields(te)).enumerate() {
                assert!(!set_by_service || set_by_echo, "frame {} field {k}", s.frame_index);
            }
        }
        let (ls, le) = (s.encoded_len() as f64, e.encoded_len() as f64);
        assert!((le / ls - 1.0).abs() < 0.05, "frame {}: service {ls} bytes, echo {le}", s.frame_index);
    }
    echo_task.abort();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_row_reports_its_rounds_and_their_median() {
    let rows = bench::service(&[1, 3], 60, 20, 3, &bench::Baseline::Echo).await.unwrap();
    assert_eq!(rows.iter().map(|r| r.sessions).collect::<Vec<_>>(), vec![1, 3]);
    for r in &rows {
        assert_eq!(r.round_ratios.len(), 3);
        assert_eq!(r.round_p50_overheads_us.len(), 3);
        let mut sorted = r.round_ratios.clone();
        sorted.sort_by(f64::total_cmp);
        assert_eq!(r.throughput_ratio, sorted[1], "the median of three");
        assert!(r.service.errors.is_empty() && r.echo.errors.is_empty(), "{:?} {:?}", r.service.errors, r.echo.errors);
        assert_eq!(r.service.frames_answered, r.service.frames_sent);
        assert_eq!(r.echo.frames_answered, r.echo.frames_sent);
        // The server's own time, read from its responses, lies inside the
        // round trip and holds the tracker's.
        let (server, round_trip) = (&r.service.server_us, &r.service.latency_us);
        assert!(server.server_mean > 0.0 && server.server_mean <= round_trip.mean, "{server:?} {round_trip:?}");
        assert!(server.tracker_mean <= server.server_mean, "{server:?}");
    }
}

/// The security baselines run end to end: the keyed service against itself
/// without keys, and the TLS service against the TLS echo, every frame
/// answered on both sides.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_key_and_tls_comparisons_answer_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    let made = std::process::Command::new("bash")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tools/make_test_certs.sh"))
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    for baseline in [bench::Baseline::Keyless, bench::Baseline::TlsEcho(dir.path().to_path_buf())] {
        let rows = bench::service(&[2], 40, 10, 1, &baseline).await.unwrap();
        let r = &rows[0];
        assert!(
            r.service.errors.is_empty() && r.echo.errors.is_empty(),
            "{baseline:?}: {:?} {:?}",
            r.service.errors,
            r.echo.errors
        );
        assert_eq!((r.service.frames_answered, r.echo.frames_answered), (r.service.frames_sent, r.echo.frames_sent));
        assert!(r.service.frames_answered > 0, "{baseline:?}");
    }
}
