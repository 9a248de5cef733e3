//! Who fuses which shard: leases in a JetStream key-value bucket.
//!
//! The bucket's `max_age` is the lease: a key not written again within it
//! is gone. Every fuser process writes `members.<instance>` each round, so
//! the live members can be counted; a shard is held by whoever created
//! `shards.<k>` (a create fails while the key exists) and keeps writing it
//! at the revision it last wrote (an update at another revision fails, so a
//! process paused past its lease learns that it lost the shard instead of
//! overwriting its successor's claim).

use async_nats::jetstream::kv;
use futures_util::StreamExt;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// The leases this process holds, by shard: the revision it last wrote and
/// when.
pub struct Leases {
    kv: kv::Store,
    instance: String,
    shards: u32,
    ttl: Duration,
    held: BTreeMap<u32, (u64, Instant)>,
}

fn shard_key(shard: u32) -> String {
    format!("shards.{shard}")
}

impl Leases {
    pub fn new(kv: kv::Store, instance: String, shards: u32, ttl: Duration) -> Self {
        Self { kv, instance, shards, ttl, held: BTreeMap::new() }
    }

    pub fn held(&self) -> impl Iterator<Item = u32> + '_ {
        self.held.keys().copied()
    }

    pub fn holds(&self, shard: u32) -> bool {
        self.held.contains_key(&shard)
    }

    /// Says this process is alive; an error leaves the leases as they are.
    pub async fn heartbeat(&self) -> Result<(), String> {
        let key = format!("members.{}", self.instance);
        self.kv.put(key, self.instance.clone().into()).await.map(|_| ()).map_err(|e| e.to_string())
    }

    /// Live fuser processes (this one included, at least one).
    pub async fn members(&self) -> Result<usize, String> {
        let mut keys = self.kv.keys().await.map_err(|e| e.to_string())?;
        let mut n = 0;
        while let Some(key) = keys.next().await {
            if key.map_err(|e| e.to_string())?.starts_with("members.") {
                n += 1;
            }
        }
        Ok(n.max(1))
    }

    /// Writes every held lease again. Answers the shards lost: taken by
    /// another process, or not renewed for so long that another may have.
    pub async fn renew(&mut self) -> Vec<u32> {
        let mut lost = Vec::new();
        let shards: Vec<(u32, u64, Instant)> = self.held.iter().map(|(s, (r, at))| (*s, *r, *at)).collect();
        for (shard, revision, at) in shards {
            match self.kv.update(shard_key(shard), self.instance.clone().into(), revision).await {
                Ok(next) => {
                    self.held.insert(shard, (next, Instant::now()));
                }
                Err(e) if matches!(e.kind(), kv::UpdateErrorKind::WrongLastRevision) => lost.push(shard),
                // Unreachable bus: ours until the lease may have run out
                // (with a margin for the server's clock).
                Err(_) if at.elapsed() * 3 >= self.ttl * 2 => lost.push(shard),
                Err(_) => {}
            }
        }
        for shard in &lost {
            self.held.remove(shard);
        }
        lost
    }

    /// Tries to take `shard`: true when this process holds it now.
    pub async fn try_acquire(&mut self, shard: u32) -> bool {
        if self.holds(shard) {
            return true;
        }
        match self.kv.create(shard_key(shard), self.instance.clone().into()).await {
            Ok(revision) => {
                self.held.insert(shard, (revision, Instant::now()));
                true
            }
            Err(_) => false,
        }
    }

    /// Gives `shard` up (after its tenants have written their last
    /// checkpoint), so that another process takes it at once.
    pub async fn release(&mut self, shard: u32) {
        if let Some((revision, _)) = self.held.remove(&shard)
            && let Err(e) = self.kv.delete_expect_revision(shard_key(shard), Some(revision)).await
        {
            tracing::warn!(shard, error = %e, "fuse lease not released; it runs out by itself");
        }
    }

    /// How many shards this process should hold with `members` live:
    /// an even share, rounded up, so that every shard has a holder.
    pub fn share(&self, members: usize) -> usize {
        (self.shards as usize).div_ceil(members.max(1))
    }

    /// The shards in the order this process tries them: from an offset of
    /// its own, so that processes starting together do not all race for
    /// shard 0.
    pub fn candidates(&self) -> Vec<u32> {
        let start = (super::stable_hash(&self.instance) % self.shards as u64) as u32;
        (0..self.shards).map(|i| (start + i) % self.shards).collect()
    }

    /// Gives up the member key at shutdown, so that the others count one
    /// fewer at once.
    pub async fn leave(&self) {
        let _ = self.kv.delete(format!("members.{}", self.instance)).await;
    }
}
