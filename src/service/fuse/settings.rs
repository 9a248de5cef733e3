//! `[fuse]`: the settings of `cylindtrack fuse` (docs/configuration.md).

use crate::service::nats::NatsSettings;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::time::Duration;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FuseSettings {
    /// Shards the tenants are hashed onto; every fuser process of a fleet
    /// must use the same number. More shards than processes spread the
    /// tenants more evenly and move fewer at a takeover.
    pub shards: u32,
    /// The tenants to fuse; empty: every tenant found on the stream.
    pub tenants: Vec<String>,
    /// The key-value buckets' name: `<bucket>_leases`, `<bucket>_checkpoints`.
    pub bucket: String,
    /// A lease runs out this long after its holder last wrote it, seconds:
    /// how long a dead fuser's tenants wait for a successor.
    pub lease_secs: f64,
    /// Frames are fused in robot-time order within this window, seconds,
    /// whatever order the robots' messages reached the bus in.
    pub reorder_secs: f64,
    /// With nothing read for this long, seconds, the frames waiting in the
    /// reorder window are fused.
    pub idle_flush_secs: f64,
    /// Seconds between checkpoints of a tenant that changed; at most a
    /// quarter of the stream's de-duplication window.
    pub checkpoint_interval_secs: f64,
    /// Seconds between looks for new tenants on the stream.
    pub discover_interval_secs: f64,
    /// Messages read at once.
    pub batch: usize,
    /// Where a tenant with no checkpoint starts: `all` (everything the
    /// stream holds) or `new` (what comes from now on).
    pub start: String,
}

impl Default for FuseSettings {
    fn default() -> Self {
        Self {
            shards: 16,
            tenants: Vec::new(),
            bucket: "cylindtrack_fuse".into(),
            lease_secs: 5.0,
            reorder_secs: 0.2,
            idle_flush_secs: 1.0,
            checkpoint_interval_secs: 1.0,
            discover_interval_secs: 5.0,
            batch: 512,
            start: "all".into(),
        }
    }
}

impl FuseSettings {
    /// The section's own bounds (checked by `serve` too, which reads the
    /// same file).
    pub fn validate(&self) -> Result<()> {
        if !(1..=4096).contains(&self.shards) {
            return Err(Error::Config(format!("fuse.shards must be in [1, 4096], got {}", self.shards)));
        }
        let bucket_ok = !self.bucket.is_empty()
            && self.bucket.len() <= 64
            && self.bucket.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if !bucket_ok {
            return Err(Error::Config(format!(
                "fuse.bucket {:?} must be at most 64 letters, digits, _ and - (a key-value bucket name)",
                self.bucket
            )));
        }
        for (name, v, low, high) in [
            ("fuse.lease_secs", self.lease_secs, 0.5, 600.0),
            ("fuse.reorder_secs", self.reorder_secs, 0.0, 60.0),
            ("fuse.idle_flush_secs", self.idle_flush_secs, 0.05, 600.0),
            ("fuse.checkpoint_interval_secs", self.checkpoint_interval_secs, 0.05, 3600.0),
            ("fuse.discover_interval_secs", self.discover_interval_secs, 0.1, 3600.0),
        ] {
            if !(v.is_finite() && (low..=high).contains(&v)) {
                return Err(Error::Config(format!("{name} must be in [{low}, {high}], got {v}")));
            }
        }
        if !(1..=100_000).contains(&self.batch) {
            return Err(Error::Config(format!("fuse.batch must be in [1, 100000], got {}", self.batch)));
        }
        if !matches!(self.start.as_str(), "all" | "new") {
            return Err(Error::Config(format!("fuse.start must be \"all\" or \"new\", got {:?}", self.start)));
        }
        if let Some(t) = self.tenants.iter().find(|t| t.is_empty() || t.len() > 128) {
            return Err(Error::Config(format!("fuse.tenants: {t:?} is not a tenant id (1 to 128 bytes)")));
        }
        Ok(())
    }

    /// What only a fuser needs of the bus's settings: `serve` with a short
    /// duplicate window and no fuser stays valid.
    pub fn check_against(&self, nats: &NatsSettings) -> Result<()> {
        self.validate()?;
        // A successor publishes again what followed the last checkpoint;
        // JetStream drops the copies only within its window.
        if self.checkpoint_interval_secs * 4.0 > nats.duplicate_window_secs {
            return Err(Error::Config(format!(
                "fuse.checkpoint_interval_secs ({}) must be at most a quarter of nats.duplicate_window_secs ({}): \
                 updates sent again after a takeover are only de-duplicated within that window",
                self.checkpoint_interval_secs, nats.duplicate_window_secs
            )));
        }
        Ok(())
    }

    pub(crate) fn idle_flush(&self) -> Duration {
        Duration::from_secs_f64(self.idle_flush_secs)
    }

    pub(crate) fn checkpoint_interval(&self) -> Duration {
        Duration::from_secs_f64(self.checkpoint_interval_secs)
    }

    pub(crate) fn lease(&self) -> Duration {
        Duration::from_secs_f64(self.lease_secs)
    }
}
