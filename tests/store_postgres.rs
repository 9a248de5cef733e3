//! Two server processes sharing one PostgreSQL database: a session is owned
//! by one replica through a lease; when the owner stops, the other takes the
//! session over after the lease from the last checkpoint, and the stale
//! owner, resumed, can no longer write.

#[macro_use]
mod tiers;

mod store_common;
mod store_pg;

use cylindtrack::service::proto as pb;
use sqlx::Row;
use store_common::*;
use store_pg::TestDb;

async fn max_checkpoint(db: &TestDb) -> Option<i64> {
    sqlx::query("SELECT MAX(frame) AS m FROM checkpoints").fetch_one(&db.pool).await.unwrap().get("m")
}

#[tokio::test]
async fn the_other_replica_takes_over_after_the_lease_and_the_stale_owner_is_fenced() {
    needs!("store_postgres", Postgres);
    let db = TestDb::create("takeover").await;
    let dir = tempfile::tempdir().unwrap();
    let env = vec![
        ("CYLINDTRACK__STORE__URL", db.url()),
        ("CYLINDTRACK__STORE__LEASE_SECS", "1.5".to_string()),
        ("CYLINDTRACK__STORE__CHECKPOINT_EVERY", "10".to_string()),
    ];
    let want = reference(60);
    let id = "robot-9/cam-1";
    let a = ServerProcess::start(&env, &dir.path().join("a.log"));
    let b = ServerProcess::start(&env, &dir.path().join("b.log"));

    let mut ca = a.client().await;
    let mut sa = Stream::open(&mut ca, id).await.unwrap();
    for f in 1..=45 {
        assert_same(&sa.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    eventually(200, "A's checkpoint of frame 40", || async { max_checkpoint(&db).await == Some(40) }).await;
    eventually(200, "A's history", || async { a.metric("cylindtrack_store_history_rows_total").await >= 45.0 }).await;
    let (owner_a, epoch_a): (String, i64) = {
        let r = sqlx::query("SELECT owner, epoch FROM sessions").fetch_one(&db.pool).await.unwrap();
        (r.get("owner"), r.get("epoch"))
    };

    // While A holds the lease, B refuses the session, naming the holder.
    let mut cb = b.client().await;
    let open = || pb::CreateSessionRequest { open: Some(open_msg(id)) };
    let err = cb.create_session(open()).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unavailable);
    assert!(err.message().contains(&owner_a), "{}", err.message());

    // A stops (a hung pod); once its lease runs out, B takes the session
    // over from A's last checkpoint.
    a.signal("-STOP");
    let mut taken = None;
    for _ in 0..400 {
        match cb.create_session(open()).await {
            Ok(s) => {
                taken = Some(s.into_inner());
                break;
            }
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::Unavailable, "{}", e.message());
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
        }
    }
    let taken = taken.expect("B takes the session over after the lease");
    assert_eq!(taken.resumed_from_frame, Some(40), "no checkpoint is lost");
    let (owner_b, epoch_b): (String, i64) = {
        let r = sqlx::query("SELECT owner, epoch FROM sessions").fetch_one(&db.pool).await.unwrap();
        (r.get("owner"), r.get("epoch"))
    };
    assert_ne!(owner_b, owner_a);
    assert!(epoch_b > epoch_a);
    let mut sb = Stream::open(&mut cb, id).await.unwrap();
    for f in 41..=60 {
        assert_same(&sb.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    eventually(200, "B's checkpoint of frame 60", || async { max_checkpoint(&db).await == Some(60) }).await;

    // A resumes and goes on with its stream: its writes are fenced, and the
    // stream learns that the session moved.
    a.signal("-CONT");
    let mut aborted = false;
    for f in 46..=200 {
        let r = sa.frame(f).await.unwrap();
        if let Some(e) = r.error {
            assert_eq!(e.code, "ABORTED", "{}", e.message);
            aborted = true;
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert!(aborted, "the stale owner's stream is told the session moved");
    assert!(a.metric("cylindtrack_store_fenced_total").await >= 1.0);
    let stale: i64 = sqlx::query("SELECT COUNT(*) AS n FROM checkpoints WHERE owner <> $1 AND frame > 40")
        .bind(&owner_b)
        .fetch_one(&db.pool)
        .await
        .unwrap()
        .get("n");
    assert_eq!(stale, 0, "no checkpoint after the takeover comes from the stale owner");
    let stale: i64 = sqlx::query("SELECT COUNT(*) AS n FROM track_history WHERE frame > 45 AND epoch <> $1")
        .bind(epoch_b)
        .fetch_one(&db.pool)
        .await
        .unwrap()
        .get("n");
    assert_eq!(stale, 0, "no history row after the takeover comes from the stale owner");
    let owner: String = sqlx::query("SELECT owner FROM sessions").fetch_one(&db.pool).await.unwrap().get("owner");
    assert_eq!(owner, owner_b);
    // The history reads the same from either replica.
    let page = |from| pb::TrackHistoryRequest { session_id: id.into(), from_frame: from, to_frame: Some(60), limit: 0 };
    let from_a = ca.get_track_history(page(41)).await.unwrap().into_inner();
    let from_b = cb.get_track_history(page(41)).await.unwrap().into_inner();
    assert_eq!(from_a.frames.len(), 20);
    assert_eq!(from_a, from_b);
}
