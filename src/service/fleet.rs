//! The fleet fuser in the service: one per tenant (docs/method.md §13).
//!
//! Every frame of a session whose tracks carry `map` goes through its
//! tenant's fuser after the tracker's step, on the frame path, so the answer
//! carries each track's `fleet_id` with no added wait. Tenants never share a
//! fuser. What changed is published to the tenant's fleet subscribers
//! (`/v1/fleet/events`, `WatchFleet`) and to NATS (`<prefix>.<tenant>.fleet`);
//! the state goes to the store every `persist_interval_secs` when it changed,
//! and comes back at start, so a restart resumes the same fleet ids.

use crate::fleet::{FleetConfig, FleetFrame, FleetFuser, FleetInput, Rejection};
use crate::service::metrics::Metrics;
pub use crate::service::published::{FleetFeedJson, FleetTrackJson, FleetUpdate, FleetUpdateJson};
use crate::tracker::StepOutput;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::broadcast;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FleetSettings {
    /// Fuse every tenant's robots into fleet tracks (off: `fleet_id` is 0
    /// and `/v1/fleet/*` answers 409).
    pub enabled: bool,
    /// Seconds between writes of a changed fleet to the store.
    pub persist_interval_secs: f64,
    /// The fuser's constants (`[fleet.fuser]`, docs/method.md §13).
    pub fuser: FleetConfig,
}

impl Default for FleetSettings {
    fn default() -> Self {
        Self { enabled: false, persist_interval_secs: 1.0, fuser: FleetConfig::default() }
    }
}

impl FleetSettings {
    pub fn validate(&self) -> Result<()> {
        if !(self.persist_interval_secs.is_finite() && (0.01..=3600.0).contains(&self.persist_interval_secs)) {
            return Err(Error::Config(format!(
                "fleet.persist_interval_secs must be in [0.01, 3600], got {}",
                self.persist_interval_secs
            )));
        }
        self.fuser.validate().map_err(|e| Error::Config(e.to_string()))
    }
}

/// One tenant's fleet.
pub struct TenantFleet {
    fuser: Mutex<FleetFuser>,
    updates: broadcast::Sender<Arc<FleetUpdate>>,
    seq: AtomicU64,
    /// Fleet tracks held, for the service-wide gauge.
    held: std::sync::atomic::AtomicI64,
    /// Changed since it was last written to the store.
    dirty: AtomicBool,
}

/// Every tenant's fleet.
pub struct FleetHub {
    settings: FleetSettings,
    metrics: Arc<Metrics>,
    buffer: usize,
    started_ms: u64,
    tenants: Mutex<HashMap<Arc<str>, Arc<TenantFleet>>>,
    pub bus: Option<super::nats::NatsPublisher>,
    /// A fuser process's hub (`cylindtrack fuse`): it holds only the
    /// tenants whose shard it leases, and answers for no other.
    held_only: bool,
    /// A fuser process's link to the bus, for `/readyz`.
    pub fuse_health: FuseHealth,
}

/// A fuser process's link to the bus, as its engine last saw it.
#[derive(Debug, Default)]
pub struct FuseHealth {
    /// Connected once at least (the bucket and stream are open).
    started: AtomicBool,
    /// The NATS connection is up now.
    connected: AtomicBool,
}

/// What `/readyz` says of a fuser's bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FuseLink {
    /// Not connected yet since the process started.
    Waiting,
    Connected,
    /// Connected before, cut off now: its leases run out and other
    /// fusers take its tenants over.
    Lost,
}

impl FuseHealth {
    pub fn set_connected(&self, connected: bool) {
        self.started.store(true, Ordering::SeqCst);
        self.connected.store(connected, Ordering::SeqCst);
    }

    pub fn link(&self) -> FuseLink {
        match (self.started.load(Ordering::SeqCst), self.connected.load(Ordering::SeqCst)) {
            (false, _) => FuseLink::Waiting,
            (true, true) => FuseLink::Connected,
            (true, false) => FuseLink::Lost,
        }
    }
}

fn not_held(tenant: &str) -> Error {
    Error::Unavailable(format!(
        "tenant {tenant:?} is not fused by this process now: another fuser holds its shard, or it is being taken over"
    ))
}

pub fn unix_seconds() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Checks a frame's timestamp (seconds, Unix time on the robot's clock).
pub fn validate_timestamp(timestamp: Option<f64>) -> Result<()> {
    if let Some(t) = timestamp {
        crate::fleet::validate_time("frame.timestamp", t)?;
    }
    Ok(())
}

impl FleetHub {
    pub fn new(settings: FleetSettings, metrics: Arc<Metrics>, buffer: usize) -> Self {
        Self {
            settings,
            metrics,
            buffer,
            started_ms: (unix_seconds() * 1000.0) as u64,
            tenants: Mutex::new(HashMap::new()),
            bus: None,
            held_only: false,
            fuse_health: FuseHealth::default(),
        }
    }

    /// Whether this is a fuser process's hub.
    pub fn is_fuser(&self) -> bool {
        self.held_only
    }

    /// A fuser process's hub: tenants are taken up with [`Self::hold`] and
    /// given up with [`Self::release`].
    pub fn held_only(self) -> Self {
        Self { held_only: true, ..self }
    }

    /// Takes up a tenant (a fuser that won its shard), from its checkpointed
    /// fleet (`None`: an empty one).
    pub fn hold(&self, tenant: &str, fuser: Option<FleetFuser>) -> Result<()> {
        let fleet = self.tenant(tenant);
        if let Some(mut fuser) = fuser {
            fuser.set_config(self.settings.fuser.clone()).map_err(Error::from)?;
            fuser.check_restored().map_err(Error::from)?;
            self.count(&fleet, &fuser);
            *fleet.fuser.lock().expect("fleet fuser") = fuser;
        }
        Ok(())
    }

    /// Gives a tenant up: its subscribers' streams end.
    pub fn release(&self, tenant: &str) {
        if let Some(fleet) = self.tenants.lock().expect("fleet tenants").remove(tenant) {
            self.metrics.fleet_tracks.sub(fleet.held.swap(0, Ordering::Relaxed));
        }
    }

    /// The fuser's constants in force.
    pub fn fuser_config(&self) -> &crate::fleet::FleetConfig {
        &self.settings.fuser
    }

    /// A copy of the tenant's fuser, for a checkpoint.
    pub fn copy_of(&self, tenant: &str) -> Option<FleetFuser> {
        Some(self.existing(tenant)?.fuser.lock().expect("fleet fuser").clone())
    }

    fn tenant(&self, tenant: &str) -> Arc<TenantFleet> {
        let mut tenants = self.tenants.lock().expect("fleet tenants");
        if let Some(t) = tenants.get(tenant) {
            return t.clone();
        }
        let fleet = Arc::new(TenantFleet {
            fuser: Mutex::new(FleetFuser::new(self.settings.fuser.clone()).expect("validated at start")),
            updates: broadcast::channel(self.buffer).0,
            seq: AtomicU64::new(0),
            held: std::sync::atomic::AtomicI64::new(0),
            dirty: AtomicBool::new(false),
        });
        tenants.insert(Arc::from(tenant), fleet.clone());
        fleet
    }

    /// The tenant's fleet, made on first use; `None` for a tenant a fuser
    /// process does not hold now.
    fn fleet_of(&self, tenant: &str) -> Option<Arc<TenantFleet>> {
        if self.held_only { self.existing(tenant) } else { Some(self.tenant(tenant)) }
    }

    fn existing(&self, tenant: &str) -> Option<Arc<TenantFleet>> {
        self.tenants.lock().expect("fleet tenants").get(tenant).cloned()
    }

    /// Takes one session's step as the fuser's `inputs` (with the looks of
    /// the tracker that made it) at its fleet time (the frame's timestamp
    /// or its arrival) and arrival, and sets each track's `fleet_id`.
    pub fn ingest(
        &self,
        tenant: &str,
        session_id: &str,
        (time, arrival): (f64, f64),
        camera: Option<(f64, f64)>,
        inputs: &[FleetInput],
        step: &mut StepOutput,
    ) {
        let Some(fleet) = self.fleet_of(tenant) else { return };
        let frame = FleetFrame { session: session_id, time, arrival, camera, tracks: inputs };
        let wanted = fleet.updates.receiver_count() > 0 || self.bus.is_some();
        match self.apply(tenant, &fleet, &frame, wanted) {
            Ok((answer, _)) => {
                for (t, id) in step.tracks.iter_mut().zip(&answer.fleet_ids) {
                    t.fleet_id = *id;
                }
            }
            // Every number was checked before the step; the tracks keep no
            // fleet ids rather than fail a stepped frame.
            Err(e) => tracing::warn!(session = %session_id, error = %e, "fleet fuser refused a frame"),
        }
    }

    /// Takes one frame read off the bus (`cylindtrack fuse`): its answer,
    /// and what it changed in the fleet (published to this process's
    /// subscribers already), which the caller puts on the bus.
    pub fn ingest_frame(
        &self,
        tenant: &str,
        frame: &FleetFrame<'_>,
    ) -> Result<(crate::fleet::FleetAnswer, Option<FleetUpdateJson>)> {
        let fleet = self.fleet_of(tenant).ok_or_else(|| not_held(tenant))?;
        self.apply(tenant, &fleet, frame, true)
    }

    /// The frame through the tenant's fuser; what it changed, when
    /// `wanted`, to the tenant's subscribers and the bus, and answered.
    fn apply(
        &self,
        tenant: &str,
        fleet: &TenantFleet,
        frame: &FleetFrame<'_>,
        wanted: bool,
    ) -> Result<(crate::fleet::FleetAnswer, Option<FleetUpdateJson>)> {
        let time = frame.time;
        let (answer, update) = {
            let mut fuser = fleet.fuser.lock().expect("fleet fuser");
            let answer = fuser.ingest(frame)?;
            let changed = !answer.changed.is_empty() || !answer.removed.is_empty();
            let update = (wanted && changed).then(|| {
                let views = fuser.views(&answer.changed, time).iter().map(FleetTrackJson::from).collect();
                FleetUpdateJson { time, kind: "update".into(), tracks: views, removed: answer.removed.clone() }
            });
            self.count(fleet, &fuser);
            (answer, update)
        };
        if let Some(reason) = answer.refused {
            self.metrics.fleet_rejected.with_label_values(&[reason.as_str()]).inc();
        }
        if answer.gated > 0 {
            self.metrics.fleet_rejected.with_label_values(&[Rejection::Gate.as_str()]).inc_by(answer.gated as u64);
        }
        fleet.dirty.store(true, Ordering::Release);
        if let Some(update) = &update {
            self.publish(tenant, fleet, update.clone());
        }
        Ok((answer, update))
    }

    fn count(&self, fleet: &TenantFleet, fuser: &FleetFuser) {
        let held = fuser.tracks().count() as i64;
        self.metrics.fleet_tracks.add(held - fleet.held.swap(held, Ordering::Relaxed));
    }

    fn publish(&self, tenant: &str, fleet: &TenantFleet, body: FleetUpdateJson) {
        let seq = fleet.seq.fetch_add(1, Ordering::Relaxed) + 1;
        let update = Arc::new(FleetUpdate::new(Arc::from(tenant), seq, self.started_ms, body));
        // An error only says nobody listens.
        let _ = fleet.updates.send(update.clone());
        if let Some(bus) = &self.bus {
            bus.offer(super::nats::BusEvent::Fleet(update));
        }
    }

    /// The fleet ids a replayed answer had (the tracker's replay has none).
    pub fn fill_ids(&self, tenant: &str, session_id: &str, step: &mut StepOutput) {
        let Some(fleet) = self.existing(tenant) else { return };
        let fuser = fleet.fuser.lock().expect("fleet fuser");
        let ids = fuser.bindings_of(session_id);
        for t in &mut step.tracks {
            t.fleet_id = ids.get(&t.id).copied().unwrap_or(0);
        }
    }

    /// A session that closes, is evicted or is taken over stops feeding.
    /// Answers what that changed in the fleet (published already).
    pub fn close_session(&self, tenant: &str, session_id: &str) -> Option<FleetUpdateJson> {
        let fleet = self.existing(tenant)?;
        let changed = {
            let mut fuser = fleet.fuser.lock().expect("fleet fuser");
            let changed = fuser.close_session(session_id);
            let time = fuser.watermark().unwrap_or_else(unix_seconds);
            let views: Vec<FleetTrackJson> = fuser.views(&changed, time).iter().map(FleetTrackJson::from).collect();
            (!views.is_empty()).then_some(FleetUpdateJson {
                time,
                kind: "update".into(),
                tracks: views,
                removed: vec![],
            })
        };
        fleet.dirty.store(true, Ordering::Release);
        if let Some(body) = &changed {
            self.publish(tenant, &fleet, body.clone());
        }
        changed
    }

    /// Every fleet track of `tenant` now (positions at the newest frame's
    /// time, or now when nothing came yet).
    pub fn snapshot(&self, tenant: &str) -> Result<FleetUpdateJson> {
        let Some(fleet) = self.existing(tenant) else {
            if self.held_only {
                return Err(not_held(tenant));
            }
            return Ok(FleetUpdateJson {
                time: unix_seconds(),
                kind: "snapshot".into(),
                tracks: vec![],
                removed: vec![],
            });
        };
        let fuser = fleet.fuser.lock().expect("fleet fuser");
        Ok(Self::snapshot_of(&fuser))
    }

    fn snapshot_of(fuser: &FleetFuser) -> FleetUpdateJson {
        let time = fuser.watermark().unwrap_or_else(unix_seconds);
        let tracks = fuser.snapshot(time).iter().map(FleetTrackJson::from).collect();
        FleetUpdateJson { time, kind: "snapshot".into(), tracks, removed: vec![] }
    }

    /// The snapshot and a receiver of every later update, taken together so
    /// that nothing falls between them.
    pub fn subscribe(&self, tenant: &str) -> Result<(FleetUpdateJson, broadcast::Receiver<Arc<FleetUpdate>>)> {
        let fleet = self.fleet_of(tenant).ok_or_else(|| not_held(tenant))?;
        let fuser = fleet.fuser.lock().expect("fleet fuser");
        let rx = fleet.updates.subscribe();
        Ok((Self::snapshot_of(&fuser), rx))
    }

    /// A session's refusals by reason (all four reasons, zero or not).
    pub fn rejections(&self, tenant: &str, session_id: &str) -> BTreeMap<String, u64> {
        let counts = match self.existing(tenant) {
            Some(fleet) => fleet.fuser.lock().expect("fleet fuser").rejections(session_id),
            None => Rejection::ALL.iter().map(|r| (*r, 0)).collect(),
        };
        counts.into_iter().map(|(r, n)| (r.as_str().to_owned(), n)).collect()
    }

    /// The tenants whose fleet changed since the last call, serialized for
    /// the store.
    pub fn take_dirty(&self) -> Vec<(String, String)> {
        let tenants: Vec<(Arc<str>, Arc<TenantFleet>)> =
            self.tenants.lock().expect("fleet tenants").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        tenants
            .into_iter()
            .filter(|(_, f)| f.dirty.swap(false, Ordering::AcqRel))
            .map(|(tenant, f)| {
                // Copied under the lock and written out after it: a copy
                // holds the frame path up far less than serializing would.
                let copy = f.fuser.lock().expect("fleet fuser").clone();
                (tenant.to_string(), serde_json::to_string(&copy).expect("fleets serialize"))
            })
            .collect()
    }

    fn mark_dirty(&self, tenant: &str) {
        if let Some(f) = self.existing(tenant) {
            f.dirty.store(true, Ordering::Release);
        }
    }

    /// A tenant's fleet read back from the store, with this service's
    /// constants (a changed configuration applies from the restart on).
    pub fn restore(&self, tenant: &str, json: &str) -> Result<()> {
        let mut fuser: FleetFuser = serde_json::from_str(json)
            .map_err(|e| Error::Internal(format!("stored fleet of tenant {tenant:?} is unreadable: {e}")))?;
        fuser.set_config(self.settings.fuser.clone()).map_err(Error::from)?;
        fuser.check_restored().map_err(Error::from)?;
        let fleet = self.tenant(tenant);
        self.count(&fleet, &fuser);
        *fleet.fuser.lock().expect("fleet fuser") = fuser;
        Ok(())
    }
}

/// Writes every fleet that changed since the last write.
pub async fn save_dirty(fleet: &FleetHub, store: &crate::store::Store) {
    for (tenant, state) in fleet.take_dirty() {
        if let Err(e) = store.save_fleet(&tenant, &state).await {
            // Kept dirty, so the next round writes it again.
            fleet.mark_dirty(&tenant);
            tracing::warn!(tenant = %tenant, error = %e, "fleet not saved; retrying");
        }
    }
}

/// Writes changed fleets every `fleet.persist_interval_secs`.
pub async fn persist_loop(fleet: Arc<FleetHub>, store: Arc<crate::store::Store>) {
    let every = std::time::Duration::from_secs_f64(fleet.settings.persist_interval_secs);
    let mut ticks = tokio::time::interval(every);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        ticks.tick().await;
        save_dirty(&fleet, &store).await;
    }
}
