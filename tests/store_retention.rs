//! The store on SQLite under concurrent writers, and its retention settings:
//! claims, lease renewals and history batches at once write without a
//! single "database is locked", and the writer's retention deletes the
//! oldest history first, by age and by size, and no more than it must.

use cylindtrack::geometry::{BBox, ErpFrame};
use cylindtrack::service::metrics::Metrics;
use cylindtrack::session::{InputKind, SessionKey, SessionSpec};
use cylindtrack::store::{Store, StoreSettings};
use cylindtrack::tracker::{Detection, Preset, StepOutput, Tracker};
use std::sync::Arc;
use std::time::Duration;

fn spec() -> SessionSpec {
    SessionSpec {
        width: 2048,
        height: 480,
        fps: 30.0,
        preset: "cylindtrack".into(),
        settings: Default::default(),
        input: InputKind::Detections,
        mounting: None,
    }
}

/// `frames` steps of a four-person scene.
fn steps(frames: u64) -> Vec<Arc<StepOutput>> {
    let mut tracker = Tracker::new(Preset::Cylindtrack.config(), ErpFrame::new(2048.0, 480.0).unwrap(), 30.0).unwrap();
    (1..=frames)
        .map(|f| {
            let dets: Vec<Detection> = (0..4)
                .map(|k| Detection::new(BBox::new(100.0 + 400.0 * k as f64 + 2.0 * f as f64, 120.0, 40.0, 100.0), 0.9))
                .collect();
            Arc::new(tracker.step(f, &dets, None).unwrap())
        })
        .collect()
}

async fn open(dir: &std::path::Path, tune: impl FnOnce(&mut StoreSettings)) -> (Arc<Store>, Arc<Metrics>) {
    let mut settings = StoreSettings { url: format!("sqlite://{}", dir.join("s.db").display()), ..Default::default() };
    tune(&mut settings);
    let metrics = Arc::new(Metrics::new());
    let store = Store::open(&settings, metrics.store()).await.unwrap().expect("sqlite store");
    store.spawn();
    (store, metrics)
}

/// Bytes of one stored row of `tracks` tracks (store::history's layout).
/// A history row's size (`store::history`: a version byte, then per track
/// an id, a state and fifteen single-precision values).
fn row_bytes(tracks: usize) -> usize {
    // id, state, 15 single-precision numbers, the fleet id (format 3).
    1 + tracks * (8 + 1 + 15 * 4 + 8)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn claims_renewals_and_history_batches_never_collide() {
    let dir = tempfile::tempdir().unwrap();
    // Short leases: the renewer writes every 100 ms beside the writer.
    let (store, metrics) = open(dir.path(), |s| {
        s.lease_secs = 0.3;
        s.batch_size = 64;
    })
    .await;
    let streams: Vec<_> = (0..8).map(|i| SessionKey::new("default", &format!("busy-{i}")).unwrap()).collect();
    let mut leases = Vec::new();
    for key in &streams {
        leases.push(store.claim(key, &spec(), &spec(), true).await.unwrap().lease);
    }
    let frames = steps(300);
    let writer = {
        let (store, leases) = (store.clone(), leases.clone());
        tokio::spawn(async move {
            for step in &frames {
                for lease in &leases {
                    store.record_frame(lease, step.clone());
                }
                tokio::time::sleep(Duration::from_micros(500)).await;
            }
        })
    };
    // New sessions claimed while the history flows: each claim is a write
    // transaction of its own on another connection.
    let claimer = {
        let store = store.clone();
        tokio::spawn(async move {
            for i in 0..150 {
                let key = SessionKey::new("default", &format!("new-{i}")).unwrap();
                store.claim(&key, &spec(), &spec(), true).await.unwrap();
                store.renew_once().await.unwrap();
            }
        })
    };
    writer.await.unwrap();
    claimer.await.unwrap();
    store.flush_and_stop(Duration::from_secs(10)).await;
    assert_eq!(metrics.store_write_errors.get(), 0, "{:?}", store.health());
    assert_eq!(metrics.store_history_rows.get(), 8 * 300);
    for key in &streams {
        assert_eq!(store.history(key, 0, u64::MAX, 1000).await.unwrap().len(), 300);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_by_size_deletes_the_oldest_rows_and_no_more() {
    let dir = tempfile::tempdir().unwrap();
    let row = row_bytes(4);
    let max = 20 * row + row / 2;
    let (store, metrics) = open(dir.path(), |s| s.history_max_bytes = max as u64).await;
    let key = SessionKey::new("default", "sized").unwrap();
    let lease = store.claim(&key, &spec(), &spec(), true).await.unwrap().lease;
    let all = steps(100);
    assert!(all.iter().all(|s| s.tracks.len() == 4), "every frame stores four tracks");
    for step in &all {
        store.record_frame(&lease, step.clone());
    }
    store.flush_and_stop(Duration::from_secs(10)).await;
    // The writer's own pass (every 5 s) may have come first on a slow machine.
    let deleted = store.enforce_retention().await.unwrap() + metrics.store_retention_deleted.get();
    let kept = store.history(&key, 0, u64::MAX, 1000).await.unwrap();
    let frames: Vec<u64> = kept.iter().map(|f| f.frame_index).collect();
    // The largest suffix of frames that fits under the bound.
    assert_eq!(frames, (81..=100).collect::<Vec<_>>());
    assert_eq!(deleted, 80);
    assert!(frames.len() * row <= max && (frames.len() + 1) * row > max);
    assert_eq!(store.enforce_retention().await.unwrap(), 0, "a second pass has nothing to do");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_by_age_deletes_rows_written_before_the_cutoff() {
    let dir = tempfile::tempdir().unwrap();
    let (store, metrics) = open(dir.path(), |s| s.history_max_age_secs = 0.4).await;
    let key = SessionKey::new("default", "aged").unwrap();
    let lease = store.claim(&key, &spec(), &spec(), true).await.unwrap().lease;
    let all = steps(60);
    for step in &all[..30] {
        store.record_frame(&lease, step.clone());
    }
    store.flush_and_stop(Duration::from_secs(10)).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    for step in &all[30..] {
        store.record_frame(&lease, step.clone());
    }
    store.flush_and_stop(Duration::from_secs(10)).await;
    let deleted = store.enforce_retention().await.unwrap() + metrics.store_retention_deleted.get();
    assert_eq!(deleted, 30);
    let kept = store.history(&key, 0, u64::MAX, 1000).await.unwrap();
    assert_eq!(kept.iter().map(|f| f.frame_index).collect::<Vec<_>>(), (31..=60).collect::<Vec<_>>());
}

#[test]
fn retention_settings_are_validated() {
    let mut s = StoreSettings { history_max_age_secs: -1.0, ..Default::default() };
    assert!(s.validate().unwrap_err().to_string().contains("store.history_max_age_secs"));
    s.history_max_age_secs = f64::NAN;
    assert!(s.validate().is_err());
    s.history_max_age_secs = 0.0;
    assert!(s.validate().is_ok());
}

/// A lease this replica released itself (a close whose release commits
/// while the lease is still referenced, as when CloseSession races the
/// renewer) is not reported as lost to another replica; one that another
/// replica claimed is.
#[tokio::test]
async fn a_lease_released_here_is_not_lost_to_another_replica() {
    let dir = tempfile::tempdir().unwrap();
    let (store, metrics) = open(dir.path(), |_| {}).await;
    let key = SessionKey::new("default", "closing").unwrap();
    let lease = store.claim(&key, &spec(), &spec(), true).await.unwrap().lease;
    store.release_now(&lease, cylindtrack::store::Release::Closed).await.unwrap();
    store.renew_once().await.unwrap();
    assert_eq!(metrics.store_fenced.get(), 0, "a released lease counted as fenced");
    assert!(lease.is_lost(), "no more writes under a released lease");

    // A purged row is not another replica either.
    let key = SessionKey::new("default", "purged").unwrap();
    let _lease = store.claim(&key, &spec(), &spec(), true).await.unwrap().lease;
    store.close_stored(&key, true).await.unwrap();
    store.renew_once().await.unwrap();
    assert_eq!(metrics.store_fenced.get(), 0);

    // A newer claim of the session (on SQLite the same process takes over
    // a lease at once): a write under the old lease is fenced and counted.
    let key = SessionKey::new("default", "taken").unwrap();
    let old = store.claim(&key, &spec(), &spec(), true).await.unwrap().lease;
    let _new = store.claim(&key, &spec(), &spec(), true).await.unwrap().lease;
    store.record_frame(&old, steps(1).remove(0));
    for _ in 0..100 {
        if metrics.store_fenced.get() > 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(old.is_lost());
    assert_eq!(metrics.store_fenced.get(), 1, "a newer epoch fences the old lease");
}
