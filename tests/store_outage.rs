//! The database goes away mid-run and comes back. The machine's PostgreSQL
//! is shared with other tests, so it is never stopped: the server reaches
//! its database through a TCP proxy that the test owns, and "stopping the
//! database" cuts every proxied connection and refuses new ones, which is
//! what a client sees of a stopped or unreachable server.

#[macro_use]
mod tiers;

mod store_common;
mod store_pg;

use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::{self, Server};
use sqlx::Row;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use store_common::*;
use store_pg::TestDb;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;

struct Proxy {
    port: u16,
    up: Arc<AtomicBool>,
    cut: watch::Sender<u64>,
    open: Arc<AtomicUsize>,
}

/// Counts a proxied connection as open until dropped.
struct Open(Arc<AtomicUsize>);

impl Drop for Open {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Proxy {
    async fn start(upstream: &'static str) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let up = Arc::new(AtomicBool::new(true));
        let (cut, cut_rx) = watch::channel(0u64);
        let up2 = up.clone();
        let open = Arc::new(AtomicUsize::new(0));
        let open2 = open.clone();
        tokio::spawn(async move {
            while let Ok((mut client, _)) = listener.accept().await {
                if !up2.load(Ordering::SeqCst) {
                    continue; // dropped: connection refused in effect
                }
                let mut cut = cut_rx.clone();
                cut.mark_unchanged();
                open2.fetch_add(1, Ordering::SeqCst);
                let guard = Open(open2.clone());
                tokio::spawn(async move {
                    let _guard = guard;
                    let Ok(mut server) = TcpStream::connect(upstream).await else { return };
                    tokio::select! {
                        _ = tokio::io::copy_bidirectional(&mut client, &mut server) => {}
                        _ = cut.changed() => {}
                    }
                });
            }
        });
        Proxy { port, up, cut, open }
    }

    /// Returns once every proxied connection is closed.
    async fn stop(&self) {
        self.up.store(false, Ordering::SeqCst);
        self.cut.send_modify(|n| *n += 1);
        eventually(200, "proxied connections closed", || async { self.open.load(Ordering::SeqCst) == 0 }).await;
    }

    fn start_again(&self) {
        self.up.store(true, Ordering::SeqCst);
    }
}

async fn ready(server: &Server) -> serde_json::Value {
    let (status, body) = http(&server.http_addr.to_string(), "GET", "/readyz").await;
    assert_eq!(status, 200, "a database outage does not make the replica unready: {body}");
    serde_json::from_str(&body).unwrap()
}

async fn rows(db: &TestDb) -> i64 {
    sqlx::query("SELECT COUNT(*) AS n FROM track_history").fetch_one(&db.pool).await.unwrap().get("n")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tracking_goes_on_through_a_database_outage_and_the_drop_counter_is_exact() {
    needs!("store_outage", Postgres);
    let db = TestDb::create("outage").await;
    let proxy = Proxy::start("127.0.0.1:5432").await;
    let capacity = 30;
    let mut config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    config.store.url = db.url_via(proxy.port);
    config.store.queue_capacity = capacity;
    config.store.batch_size = 8;
    config.store.checkpoint_every = 1000;
    config.store.connect_timeout_secs = 0.5;
    let server = service::start(config).await.unwrap();
    let http_addr = server.http_addr.to_string();
    let mut c = connect(server.grpc_addr).await;
    let mut s = Stream::open(&mut c, "outage").await.unwrap();
    let want = reference(130);

    for f in 1..=10 {
        assert_same(&s.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    eventually(200, "ten rows", || async { rows(&db).await == 10 }).await;
    assert_eq!(ready(&server).await["degraded"], false);

    proxy.stop().await;
    // Every frame is answered while the database is away.
    for f in 11..=110 {
        assert_same(&s.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    eventually(200, "readyz degraded", || async { ready(&server).await["degraded"] == true }).await;
    let body = ready(&server).await;
    assert!(body["components"]["store"].as_str().unwrap().starts_with("degraded"), "{body}");
    // The bound holds `capacity` frames; the other 70 are counted as dropped.
    assert_eq!(metric(&http_addr, "cylindtrack_store_dropped_total").await, (100 - capacity) as f64);
    assert_eq!(metric(&http_addr, "cylindtrack_store_queue_depth").await, capacity as f64);
    assert_eq!(rows(&db).await, 10);

    proxy.start_again();
    eventually(400, "writes resume", || async { ready(&server).await["degraded"] == false }).await;
    eventually(200, "the buffered rows", || async { rows(&db).await == 10 + capacity as i64 }).await;
    for f in 111..=130 {
        assert_same(&s.frame(f).await.unwrap(), &want[f as usize - 1]);
    }
    eventually(200, "the rows after the outage", || async { rows(&db).await == 30 + capacity as i64 }).await;
    let dropped = metric(&http_addr, "cylindtrack_store_dropped_total").await;
    assert_eq!(rows(&db).await as f64 + dropped, 130.0, "every frame is either written or counted as dropped");
    drop((s, c));
    server.shutdown().await.unwrap();
}
