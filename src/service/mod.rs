//! The tracking service: gRPC (tonic) and HTTP (axum) front doors over one
//! session manager. The service owns all concurrency; the tracker below it is
//! plain synchronous code.

pub mod auth;
pub mod config;
pub mod decode_budget;
pub mod doors;
pub mod events;
pub mod fleet;
pub mod frames;
pub mod fuse;
pub mod grpc;
pub mod http;
pub mod layers;
pub mod log_fields;
pub mod metrics;
pub mod nats;
/// The generated gRPC types, generated once in crates/cylindtrack-api.
pub use cylindtrack_api::proto;
pub mod published;
pub mod sessions;
pub mod tls;
pub mod ui;
pub mod wire;

use crate::detector::DetectorSettings;
use crate::{Error, Result};
use config::ServiceConfig;
use metrics::Metrics;
use proto::tracking_service_server::TrackingServiceServer;
use sessions::{DetectorState, SessionManager};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tonic_health::ServingStatus;
use tracing::info;

/// A running service: both listeners bound, tasks spawned.
pub struct Server {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub manager: Arc<SessionManager>,
    health: tonic_health::server::HealthReporter,
    drain_expired: CancellationToken,
    stop_listeners: CancellationToken,
    streams: TaskTracker,
    grpc_task: JoinHandle<std::result::Result<(), tonic::transport::Error>>,
    http_task: JoinHandle<std::io::Result<()>>,
    sweeper: JoinHandle<()>,
    reloader: JoinHandle<()>,
    store_tasks: Vec<JoinHandle<()>>,
}

async fn bind(addr: &str, what: &str) -> Result<TcpListener> {
    TcpListener::bind(addr).await.map_err(|e| Error::Unavailable(format!("cannot listen for {what} on {addr}: {e}")))
}

/// The fleet hub, with every tenant's stored fleet read back and the bus
/// the event hub has.
async fn start_fleet(
    config: &ServiceConfig,
    metrics: &Arc<Metrics>,
    hub: &events::EventHub,
    store: Option<&Arc<crate::store::Store>>,
) -> Result<fleet::FleetHub> {
    let mut fleet = fleet::FleetHub::new(config.fleet.clone(), metrics.clone(), config.events.buffer);
    fleet.bus = hub.bus.clone();
    if let Some(store) = store {
        for (tenant, state) in store.load_fleets().await? {
            // A fleet that does not read back starts empty: sessions and
            // their tracks are unharmed, only the fleet ids begin again.
            if let Err(e) = fleet.restore(&tenant, &state) {
                tracing::warn!(tenant = %tenant, error = %e, "stored fleet not restored; it starts empty");
            }
        }
    }
    Ok(fleet)
}

/// Binds both listeners and starts serving.
pub async fn start(config: ServiceConfig) -> Result<Server> {
    start_as(config, false).await
}

/// The doors of a fuser process (`cylindtrack fuse`): the fleet routes,
/// `WatchFleet`, metrics and health over a fleet hub that holds only the
/// tenants of the shards it leases; no store, no publisher of its own, and
/// no sessions.
pub async fn start_fuser(mut config: ServiceConfig) -> Result<Server> {
    config.fleet.enabled = true;
    config.store.url = "none".into();
    start_as(config, true).await
}

async fn start_as(config: ServiceConfig, fuser: bool) -> Result<Server> {
    config.validate()?;
    let auth = Arc::new(auth::Authenticator::new(&config.auth, &config.sessions.default_tenant)?);
    config.check_exposure(auth.required())?;
    let tls = tls::Tls::load(&config.tls)?;
    let grpc_listener = bind(&config.grpc_addr, "gRPC").await?;
    let http_listener = bind(&config.http_addr, "HTTP").await?;
    let grpc_addr = grpc_listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
    let http_addr = http_listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;

    let metrics = Arc::new(Metrics::new());
    let detector = match fuser {
        true => DetectorState::Off,
        false => start_detector(&config.detector, &metrics).await?,
    };
    let store = crate::store::Store::open(&config.store, metrics.store()).await?;
    let mut store_tasks = store.as_ref().map(|s| s.spawn()).unwrap_or_default();
    let mut hub = events::EventHub::new(config.events.clone(), metrics.clone());
    if config.nats.enabled() && !fuser {
        let (bus, task) = nats::NatsPublisher::start(&config.nats, metrics.clone())?;
        hub.bus = Some(bus);
        store_tasks.push(task);
    }
    let fleet = match (config.fleet.enabled, fuser) {
        (true, false) => Some(Arc::new(start_fleet(&config, &metrics, &hub, store.as_ref()).await?)),
        (true, true) => Some(Arc::new(
            fleet::FleetHub::new(config.fleet.clone(), metrics.clone(), config.events.buffer).held_only(),
        )),
        (false, _) => None,
    };
    if let (Some(fleet), Some(store)) = (&fleet, &store) {
        store_tasks.push(tokio::spawn(fleet::persist_loop(fleet.clone(), store.clone())));
    }
    let hub = Arc::new(hub);
    let manager = Arc::new(
        SessionManager::with_store(config.clone(), metrics.clone(), store)
            .with_detector(detector)
            .with_events(hub.clone())
            .with_fleet(fleet)
            .tracking_sessions(!fuser),
    );
    let drain_expired = CancellationToken::new();
    let stop_listeners = CancellationToken::new();
    let streams = TaskTracker::new();

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<TrackingServiceServer<grpc::GrpcService>>().await;
    health.set_service_status("", ServingStatus::Serving).await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| Error::Internal(e.to_string()))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .map_err(|e| Error::Internal(e.to_string()))?;
    let limit = config.limits.max_message_bytes;
    let tracking =
        TrackingServiceServer::new(grpc::GrpcService::new(manager.clone(), drain_expired.clone(), streams.clone()))
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit);

    let l = &config.limits;
    let body_limits = doors::BodyLimits::new(l);
    let router = tonic::transport::Server::builder()
        .http2_max_header_list_size(Some(doors::MAX_REQUEST_HEAD_BYTES as u32))
        .http2_keepalive_interval(Some(Duration::from_secs_f64(l.keepalive_interval_secs)))
        .http2_keepalive_timeout(Some(Duration::from_secs_f64(l.keepalive_timeout_secs)))
        .max_concurrent_streams(Some(l.max_concurrent_streams))
        .layer(layers::RequestLayer::new(layers::Door::Grpc, metrics.clone(), auth.clone(), limit))
        .layer(doors::MessageGateLayer::new(&body_limits))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(tracking);
    let ready = Arc::new(AtomicBool::new(false));
    let app = http::router(http::HttpState {
        manager: manager.clone(),
        body_limits: body_limits.clone(),
        ready: ready.clone(),
        auth: auth.clone(),
    });
    let stop = || stop_listeners.clone().cancelled_owned();
    let grpc_accepted = doors::accept(grpc_listener, l, stop_listeners.clone());
    let http_accepted = doors::accept(http_listener, l, stop_listeners.clone());
    // The HTTP door's open requests get what is left of the drain once the
    // listeners stop (the gRPC streams had the drain itself).
    let http_drain = Duration::from_secs(2);
    let (grpc_task, http_task) = {
        use tokio_stream::StreamExt;
        use tokio_stream::wrappers::ReceiverStream;
        let limits = l.clone();
        let stop_http = stop_listeners.clone();
        match &tls {
            None => (
                tokio::spawn(router.serve_with_incoming_shutdown(
                    ReceiverStream::new(grpc_accepted).map(Ok::<_, std::io::Error>),
                    stop(),
                )),
                tokio::spawn(
                    async move { doors::serve_http(http_accepted, app, &limits, stop_http, http_drain).await },
                ),
            ),
            Some(tls) => {
                let grpc_incoming =
                    ReceiverStream::new(doors::handshake(tls.clone(), grpc_accepted)).map(Ok::<_, std::io::Error>);
                let http_incoming = doors::handshake(tls.clone(), http_accepted);
                (
                    tokio::spawn(router.serve_with_incoming_shutdown(grpc_incoming, stop())),
                    tokio::spawn(
                        async move { doors::serve_http(http_incoming, app, &limits, stop_http, http_drain).await },
                    ),
                )
            }
        }
    };
    let reloader = tls::spawn_reloader(tls.clone(), auth.clone(), metrics.clone());
    let sweeper = {
        let manager = manager.clone();
        let every = Duration::from_secs_f64(config.sessions.sweep_interval_secs);
        tokio::spawn(async move {
            let mut interval = tokio::time::interval(every);
            loop {
                interval.tick().await;
                let evicted = manager.sweep_idle();
                if evicted > 0 {
                    info!(evicted, "evicted idle sessions");
                }
            }
        })
    };
    ready.store(true, Ordering::SeqCst);
    info!(%grpc_addr, %http_addr, tls = tls.is_some(), credentials = auth.required(), "cylindtrack serving");
    Ok(Server {
        grpc_addr,
        http_addr,
        manager,
        health,
        drain_expired,
        stop_listeners,
        streams,
        grpc_task,
        http_task,
        sweeper,
        reloader,
        store_tasks,
    })
}

/// Loads the detector off the async threads (a model takes a while). With
/// `detector.required` a failure stops the start; without, the service runs
/// and answers image frames with the reason.
async fn start_detector(settings: &DetectorSettings, metrics: &Arc<Metrics>) -> Result<DetectorState> {
    let Some(model) = settings.model_path().map(std::path::Path::to_path_buf) else { return Ok(DetectorState::Off) };
    let required = settings.required;
    let (settings, m) = (settings.clone(), metrics.clone());
    let loaded = tokio::task::spawn_blocking(move || settings.start(|provider| m.detector(provider)))
        .await
        .map_err(|e| Error::Internal(format!("detector start: {e}")))?;
    match loaded {
        Ok(Some(pool)) => {
            let provider = pool.provider().name();
            metrics.detector_info.with_label_values(&[provider, &model.display().to_string()]).set(1);
            info!(provider, model = %model.display(), max_batch = pool.settings().max_batch, workers = pool.settings().workers, "detector ready");
            Ok(DetectorState::Running(Arc::new(pool)))
        }
        Ok(None) => Ok(DetectorState::Off),
        Err(e) if required => Err(e.into()),
        Err(e) => {
            tracing::warn!(error = %e, "detector unavailable (detector.required = false): image frames will be refused");
            Ok(DetectorState::Failed(e.to_string()))
        }
    }
}

impl Server {
    /// Drains and stops: health flips to NOT_SERVING and new sessions are
    /// refused at once; open streams go on until they end or the drain
    /// timeout passes, then close with UNAVAILABLE; then the listeners stop.
    pub async fn shutdown(self) -> Result<()> {
        info!("draining");
        self.manager.start_draining();
        self.health.set_not_serving::<TrackingServiceServer<grpc::GrpcService>>().await;
        self.health.set_service_status("", ServingStatus::NotServing).await;
        // No stream opens after this: new attaches are refused while draining.
        self.streams.close();
        let drain = Duration::from_secs_f64(self.manager.config().drain_timeout_secs);
        let _ = tokio::time::timeout(drain, self.streams.wait()).await;
        self.drain_expired.cancel();
        // Give closing streams a moment to flush their last status.
        let _ = tokio::time::timeout(Duration::from_secs(2), self.streams.wait()).await;
        // Event streams never end by themselves: end them before the HTTP
        // door's graceful shutdown waits for its connections.
        self.manager.events().shutdown.cancel();
        self.stop_listeners.cancel();
        self.sweeper.abort();
        if let Some(store) = self.manager.store() {
            // Every session's state is written and its lease given up, so
            // that another replica (or this one, restarted) resumes at once.
            self.manager.checkpoint_all();
            if let Some(fleet) = self.manager.fleet() {
                fleet::save_dirty(fleet, store).await;
            }
            store.flush_and_stop(Duration::from_secs(5)).await;
        }
        if let Some(bus) = &self.manager.events().bus {
            bus.flush(Duration::from_secs(2)).await;
        }
        // Awaited, not only aborted: each holds the store, whose SQLite file
        // lock is released when the last holder is gone, so that a server
        // started right after this one on the same file can take it.
        for t in self.store_tasks {
            t.abort();
            let _ = t.await;
        }
        let _ = self.sweeper.await;
        self.reloader.abort();
        let _ = self.reloader.await;
        let grpc = self.grpc_task.await.map_err(|e| Error::Internal(e.to_string()))?;
        grpc.map_err(|e| Error::Internal(format!("gRPC server: {e}")))?;
        let http = self.http_task.await.map_err(|e| Error::Internal(e.to_string()))?;
        http.map_err(|e| Error::Internal(format!("HTTP server: {e}")))?;
        info!("stopped");
        Ok(())
    }
}

/// `cylindtrack serve`: runs until SIGTERM or Ctrl-C, then drains.
pub async fn run(config: ServiceConfig) -> Result<()> {
    let server = start(config).await?;
    // One line on stdout with the bound addresses, for scripts and tests that
    // ask for port 0.
    println!("cylindtrack serving grpc={} http={}", server.grpc_addr, server.http_addr);
    wait_for_signal().await;
    server.shutdown().await
}

pub(crate) async fn wait_for_signal() {
    #[cfg(unix)]
    {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

/// Structured logs on stderr, text or JSON.
pub fn init_logging(log: &config::LogSettings) {
    let filter = tracing_subscriber::EnvFilter::try_new(&log.level)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let _ = if log.json { builder.json().try_init() } else { builder.fmt_fields(log_fields::QuotedFields).try_init() };
}
