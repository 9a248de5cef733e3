//! The embedded SQLite store with real server processes: a server killed
//! with SIGKILL mid-stream resumes its sessions from the last checkpoint,
//! and the track history is served over HTTP and gRPC.

mod http_common;
mod store_common;

use cylindtrack::service::proto as pb;
use store_common::*;

#[tokio::test]
async fn kill_9_mid_stream_then_restart_resumes_from_the_checkpoint_with_the_same_ids() {
    let dir = tempfile::tempdir().unwrap();
    let env = vec![
        ("CYLINDTRACK__STORE__DATA_DIR", dir.path().join("data").display().to_string()),
        ("CYLINDTRACK__STORE__CHECKPOINT_EVERY", "10".to_string()),
    ];
    let want = reference(80);
    let id = "robot-3/cam-0";

    let mut first = ServerProcess::start(&env, &dir.path().join("first.log"));
    let mut c = first.client().await;
    let mut s = Stream::open(&mut c, id).await.unwrap();
    for f in 1..=45 {
        assert_same(&s.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    // Checkpoints at frames 10, 20, 30, 40 are committed before the kill.
    eventually(200, "four checkpoints", || async { first.metric("cylindtrack_store_checkpoints_total").await >= 4.0 })
        .await;
    first.kill9();
    drop(s);

    // The same data directory: the dead process's lock is gone with it.
    let second = ServerProcess::start(&env, &dir.path().join("second.log"));
    let mut c = second.client().await;
    let session = c.create_session(pb::CreateSessionRequest { open: Some(open_msg(id)) }).await.unwrap().into_inner();
    assert_eq!(session.resumed_from_frame, Some(40));
    assert_eq!(session.last_frame, Some(40));
    let mut s = Stream::open(&mut c, id).await.unwrap();
    // Frame 40 again is the restored tracker's own answer; 39 is below it.
    let replay = s.frame(40).await.unwrap();
    assert!(replay.replayed);
    assert_same(&replay, &want[39]);
    assert_eq!(replay.resumed_from_frame, Some(40), "the stream's first response names the checkpoint");
    assert_eq!(s.frame(39).await.unwrap().error.unwrap().code, "FAILED_PRECONDITION");
    // From the checkpoint on, exactly what a tracker that never stopped computes.
    for f in 41..=80 {
        let r = s.frame(f).await.unwrap();
        assert_same(&r, &want[f as usize - 1]);
        assert_eq!(r.resumed_from_frame, None);
    }
    assert!(want[79].tracks.iter().all(|t| want[0].tracks.iter().any(|t0| t0.id == t.id)), "no identity changed");

    // History: every frame the second server answered, over HTTP and gRPC.
    eventually(200, "history rows", || async { second.metric("cylindtrack_store_history_rows_total").await >= 40.0 })
        .await;
    let path = format!("/v1/sessions/{}/tracks?from_frame=41&to_frame=80", "robot-3%2Fcam-0");
    let (status, body) = http(&second.http, "GET", &path).await;
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 40);
    for (got, want) in frames.iter().zip(&want[40..80]) {
        assert_eq!(got["frame_index"], want.frame);
        let tracks = got["tracks"].as_array().unwrap();
        assert_eq!(tracks.len(), want.tracks.len());
        for (g, w) in tracks.iter().zip(&want.tracks) {
            assert_eq!(g["id"], w.id);
            assert!((g["box"]["x"].as_f64().unwrap() - w.bbox.x).abs() < 1e-3);
            assert_eq!(g["state"], "tracked");
            assert!((g["depth"].as_f64().unwrap() - w.depth.unwrap()).abs() < 1e-5);
        }
    }
    assert!(v.get("next_from_frame").is_some_and(|n| n.is_null()), "{v}");
    let page = c
        .get_track_history(pb::TrackHistoryRequest {
            session_id: id.into(),
            from_frame: 41,
            to_frame: Some(80),
            limit: 16,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(page.frames.iter().map(|f| f.frame_index).collect::<Vec<_>>(), (41..=56).collect::<Vec<_>>());
    assert_eq!(page.next_from_frame, Some(57));
    assert_eq!(page.frames[0].tracks.iter().map(|t| t.id).collect::<Vec<_>>(), r_ids(&want[40]));
    let (status, _) = http(&second.http, "GET", "/v1/sessions/nope/tracks").await;
    assert_eq!(status, 404);
    let (status, body) = http(&second.http, "GET", &format!("/v1/sessions/{}/tracks?from=9&to=3", "x")).await;
    assert_eq!(status, 400, "{body}");
    let (status, body) = http(&second.http, "GET", "/readyz").await;
    assert_eq!(status, 200);
    let ready: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(ready["degraded"], false);
    assert!(ready["components"]["store"].as_str().unwrap().starts_with("sqlite ok"), "{body}");
}

fn r_ids(step: &cylindtrack::tracker::StepOutput) -> Vec<u64> {
    step.tracks.iter().map(|t| t.id).collect()
}

#[tokio::test]
async fn sigterm_drains_a_checkpoint_of_every_session_and_a_second_process_on_the_same_file_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let env = vec![("CYLINDTRACK__STORE__DATA_DIR", dir.path().join("data").display().to_string())];
    let want = reference(17);
    let mut server = ServerProcess::start(&env, &dir.path().join("a.log"));
    // One file, one process: a second server on it exits naming the lock.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
        .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
        .env("CYLINDTRACK__STORE__DATA_DIR", dir.path().join("data"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("in use by another cylindtrack process"));

    let mut c = server.client().await;
    let mut s = Stream::open(&mut c, "drained").await.unwrap();
    for f in 1..=17 {
        assert_same(&s.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    drop((s, c));
    // Frame 17 is no multiple of the checkpoint interval: only the drain writes it.
    server.signal("-TERM");
    assert!(server.exited().await.success());
    let again = ServerProcess::start(&env, &dir.path().join("b.log"));
    let mut c = again.client().await;
    let session =
        c.create_session(pb::CreateSessionRequest { open: Some(open_msg("drained")) }).await.unwrap().into_inner();
    assert_eq!(session.resumed_from_frame, Some(17));
    // Closing writes a last checkpoint; reopening a closed id starts afresh.
    c.close_session(pb::CloseSessionRequest { session_id: "drained".into(), purge: false }).await.unwrap();
    let fresh =
        c.create_session(pb::CreateSessionRequest { open: Some(open_msg("drained")) }).await.unwrap().into_inner();
    assert_eq!((fresh.resumed_from_frame, fresh.last_frame), (None, None));
}

fn in_process(dir: &std::path::Path) -> cylindtrack::service::config::ServiceConfig {
    let mut config = cylindtrack::service::config::ServiceConfig {
        grpc_addr: "127.0.0.1:0".into(),
        http_addr: "127.0.0.1:0".into(),
        ..Default::default()
    };
    config.store.url = format!("sqlite://{}", dir.join("x.db").display());
    config
}

#[tokio::test]
async fn sync_durability_answers_a_frame_only_once_its_row_is_committed() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = in_process(dir.path());
    config.store.durability = cylindtrack::store::Durability::Sync;
    let server = cylindtrack::service::start(config).await.unwrap();
    let mut c = connect(server.grpc_addr).await;
    let mut s = Stream::open(&mut c, "sync").await.unwrap();
    let http = server.http_addr.to_string();
    for f in 1..=5 {
        assert!(s.frame(f).await.unwrap().error.is_none());
        // No waiting: the answer came after the commit.
        let (status, body) = http_get_tracks(&http, "sync", f).await;
        assert_eq!(status, 200, "{body}");
        let v: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["frames"].as_array().unwrap().len(), 1, "frame {f} is stored when answered");
    }
    drop((s, c));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn history_none_keeps_checkpoints_but_no_rows_and_persistence_off_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = in_process(dir.path());
    config.store.history = cylindtrack::store::HistoryMode::None;
    config.store.checkpoint_every = 5;
    let server = cylindtrack::service::start(config).await.unwrap();
    let mut c = connect(server.grpc_addr).await;
    let mut s = Stream::open(&mut c, "quiet").await.unwrap();
    for f in 1..=10 {
        assert!(s.frame(f).await.unwrap().error.is_none());
    }
    let http = server.http_addr.to_string();
    eventually(200, "two checkpoints", || async { metric(&http, "cylindtrack_store_checkpoints_total").await >= 2.0 })
        .await;
    assert_eq!(metric(&http, "cylindtrack_store_history_rows_total").await, 0.0);
    let (status, body) = http_get_tracks(&http, "quiet", 1).await;
    assert_eq!((status, body.contains("\"frames\":[]")), (200, true), "{body}");
    drop((s, c));
    server.shutdown().await.unwrap();

    let off = cylindtrack::service::start(cylindtrack::service::config::ServiceConfig {
        grpc_addr: "127.0.0.1:0".into(),
        http_addr: "127.0.0.1:0".into(),
        ..Default::default()
    })
    .await
    .unwrap();
    let (status, body) = http_get_tracks(&off.http_addr.to_string(), "quiet", 1).await;
    assert_eq!(status, 409);
    assert!(body.contains("persistence is off"), "{body}");
    off.shutdown().await.unwrap();
}

async fn http_get_tracks(http_addr: &str, id: &str, frame: u64) -> (u16, String) {
    http(http_addr, "GET", &format!("/v1/sessions/{id}/tracks?from={frame}&to={frame}")).await
}

#[tokio::test]
async fn an_evicted_idle_session_is_checkpointed_and_restored_on_its_next_attach() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = in_process(dir.path());
    config.sessions.idle_timeout_secs = 0.2;
    config.sessions.sweep_interval_secs = 0.05;
    let server = cylindtrack::service::start(config).await.unwrap();
    let mut c = connect(server.grpc_addr).await;
    let want = reference(12);
    c.create_session(pb::CreateSessionRequest { open: Some(open_msg("idle")) }).await.unwrap();
    for f in 1..=7 {
        let r = c
            .track_frame(pb::TrackFrameRequest { session_id: "idle".into(), frame: Some(frame_msg(f)) })
            .await
            .unwrap()
            .into_inner();
        assert_same(&r, &want[f as usize - 1]);
    }
    eventually(200, "eviction", || {
        let mut c = c.clone();
        // Evicted: still listed, from the store, no longer in memory.
        async move {
            let listed = c.list_sessions(pb::ListSessionsRequest {}).await.unwrap().into_inner().sessions;
            matches!(listed.as_slice(), [s] if s.session_id == "idle" && s.status == pb::SessionStatus::Stored as i32)
        }
    })
    .await;
    let back = c.create_session(pb::CreateSessionRequest { open: Some(open_msg("idle")) }).await.unwrap().into_inner();
    assert_eq!((back.resumed_from_frame, back.last_frame, back.frames), (Some(7), Some(7), 7));
    for f in 8..=12 {
        let r = c
            .track_frame(pb::TrackFrameRequest { session_id: "idle".into(), frame: Some(frame_msg(f)) })
            .await
            .unwrap()
            .into_inner();
        assert_same(&r, &want[f as usize - 1]);
    }
    drop(c);
    server.shutdown().await.unwrap();
}

fn frame_json(frame: u64) -> String {
    let dets: Vec<String> = scene(frame)
        .into_iter()
        .map(|(x, y, w, h, score, depth)| {
            format!(r#"{{"box":{{"x":{x},"y":{y},"w":{w},"h":{h}}},"score":{score},"depth":{depth}}}"#)
        })
        .collect();
    format!(r#"{{"frame_index":{frame},"detections":[{}]}}"#, dets.join(","))
}

/// A session only in the store (here after an eviction; after a restart the
/// same) is attached by its first frame on either door, lists the frames it
/// has tracked and the time it was first created, and an attach over HTTP
/// may leave the geometry out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stored_session_is_attached_by_its_next_frame_and_keeps_its_created_time_and_frame_count() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = in_process(dir.path());
    config.sessions.idle_timeout_secs = 0.2;
    config.sessions.sweep_interval_secs = 0.05;
    let server = cylindtrack::service::start(config).await.unwrap();
    let body = r#"{"session_id":"fr","width":2048,"height":480,"preset":"cylindtrack","settings":{"track_buffer":30}}"#;
    let (status, made) = http_common::json(&server, "POST", "/v1/sessions", body).await;
    assert_eq!(status, 200, "a setting may be a JSON number: {made}");
    let created = made["created_unix"].as_f64().unwrap();
    for f in 1..=7 {
        let (status, r) = http_common::json(&server, "POST", "/v1/sessions/fr/frames", &frame_json(f)).await;
        assert_eq!(status, 200, "{r}");
        assert_eq!(r["timings"]["detections"], 5, "the frame's own detections are counted: {r}");
    }
    let lister = connect(server.grpc_addr).await;
    let stored = || {
        let mut c = lister.clone();
        async move {
            let listed = c.list_sessions(pb::ListSessionsRequest {}).await.unwrap().into_inner().sessions;
            matches!(listed.as_slice(), [s] if s.status == pb::SessionStatus::Stored as i32)
        }
    };
    eventually(200, "eviction", stored).await;
    let (_, listed) = http_common::json(&server, "GET", "/v1/sessions", "").await;
    let row = &listed[0];
    assert_eq!((row["frames"].as_u64(), row["last_frame"].as_u64()), (Some(7), Some(7)), "{listed}");
    assert!((row["created_unix"].as_f64().unwrap() - created).abs() < 0.01, "{row} vs {created}");
    // An event stream does not attach: it says how.
    let (status, _, said) = http_common::request(server.http_addr, "GET", "/v1/sessions/fr/events", None, "").await;
    assert_eq!(status, 404);
    assert!(said.contains("stored") && said.contains("attach it first"), "{said}");

    // The next frame over HTTP attaches it and resumes from its checkpoint.
    let (status, r) = http_common::json(&server, "POST", "/v1/sessions/fr/frames", &frame_json(8)).await;
    assert_eq!(status, 200, "{r}");
    let (_, got) = http_common::json(&server, "GET", "/v1/sessions/fr", "").await;
    assert_eq!((got["frames"].as_u64(), got["status"].as_str()), (Some(8), Some("active")), "{got}");
    assert!((got["created_unix"].as_f64().unwrap() - created).abs() < 0.01, "restored, not new: {got}");

    // Stored again; gRPC's TrackFrame attaches it the same way.
    eventually(200, "eviction", stored).await;
    let r = connect(server.grpc_addr)
        .await
        .track_frame(pb::TrackFrameRequest { session_id: "fr".into(), frame: Some(frame_msg(9)) })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.frame_index, 9);

    // An attach that leaves width and height out takes the session's.
    eventually(200, "eviction", stored).await;
    let (status, back) = http_common::json(&server, "POST", "/v1/sessions", r#"{"session_id":"fr"}"#).await;
    assert_eq!(status, 200, "{back}");
    assert_eq!((back["width"].as_u64(), back["frames"].as_u64()), (Some(2048), Some(9)), "{back}");
    // A session that does not exist still needs them, and says so.
    let (status, e) = http_common::json(&server, "POST", "/v1/sessions", r#"{"session_id":"new"}"#).await;
    assert_eq!(status, 400, "{e}");
    assert!(e["message"].as_str().unwrap().contains("width"), "{e}");
    drop(lister);
    server.shutdown().await.unwrap();
}

/// Closing queues the session's last checkpoint and the release that marks
/// it closed; an attach right after must see them, even while the writer has
/// taken them from the queue and is still writing them. Each round leaves an
/// older checkpoint in the database first, which an attach that missed the
/// close would resume from. Repeated, because the window is the writer's own
/// batch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reopening_a_session_just_closed_always_starts_afresh() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = in_process(dir.path());
    config.store.checkpoint_every = 2;
    let server = cylindtrack::service::start(config).await.unwrap();
    let http = server.http_addr.to_string();
    let mut c = connect(server.grpc_addr).await;
    for round in 0..40u64 {
        let opened =
            c.create_session(pb::CreateSessionRequest { open: Some(open_msg("again")) }).await.unwrap().into_inner();
        assert_eq!((opened.resumed_from_frame, opened.last_frame), (None, None), "round {round}");
        let written = metric(&http, "cylindtrack_store_checkpoints_total").await;
        for f in 1..=3 {
            let request = pb::TrackFrameRequest { session_id: "again".into(), frame: Some(frame_msg(f)) };
            assert!(c.track_frame(request).await.unwrap().into_inner().error.is_none());
            if f == 2 {
                eventually(200, "the periodic checkpoint written", || async {
                    metric(&http, "cylindtrack_store_checkpoints_total").await > written
                })
                .await;
            }
        }
        c.close_session(pb::CloseSessionRequest { session_id: "again".into(), purge: false }).await.unwrap();
    }
    drop(c);
    server.shutdown().await.unwrap();
}

async fn post_frame(addr: &str, id: &str, frame: u64) -> serde_json::Value {
    let path = format!("/v1/sessions/{id}/frames");
    let (status, _, body) =
        http_common::request(addr.parse().unwrap(), "POST", &path, Some("application/json"), &frame_json(frame)).await;
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

#[tokio::test]
async fn http_frame_answers_after_a_resume_name_the_checkpoint_as_the_grpc_stream_does() {
    let dir = tempfile::tempdir().unwrap();
    let env = vec![
        ("CYLINDTRACK__STORE__DATA_DIR", dir.path().join("data").display().to_string()),
        ("CYLINDTRACK__STORE__CHECKPOINT_EVERY", "10".to_string()),
    ];
    let mut first = ServerProcess::start(&env, &dir.path().join("first.log"));
    let mut c = first.client().await;
    // Two sessions, fed the same frames: one goes on over gRPC, one over HTTP.
    for id in ["by-grpc", "by-http"] {
        let mut s = Stream::open(&mut c, id).await.unwrap();
        for f in 1..=25 {
            s.frame(f).await.unwrap();
        }
    }
    eventually(200, "two checkpoints each", || async {
        first.metric("cylindtrack_store_checkpoints_total").await >= 4.0
    })
    .await;
    first.kill9();

    let second = ServerProcess::start(&env, &dir.path().join("second.log"));
    let mut c = second.client().await;
    let mut s = Stream::open(&mut c, "by-grpc").await.unwrap();
    let mut grpc_resumed = Vec::new();
    for f in [21, 22] {
        grpc_resumed.push(s.send(frame_msg(f)).await.unwrap().resumed_from_frame);
    }
    // The stored session attaches on its first HTTP frame, restored from
    // its checkpoint at frame 20; that answer names it, the next does not.
    let first_answer = post_frame(&second.http, "by-http", 21).await;
    let second_answer = post_frame(&second.http, "by-http", 22).await;
    let http_resumed = [first_answer["resumed_from_frame"].as_u64(), second_answer["resumed_from_frame"].as_u64()];
    assert_eq!(grpc_resumed, vec![Some(20), None]);
    assert_eq!(http_resumed.to_vec(), grpc_resumed, "{first_answer} {second_answer}");
    assert!(second_answer["resumed_from_frame"].is_null(), "{second_answer}");
}
