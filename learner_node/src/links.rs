//! The learner's ends of the bus: the transitions inbox (decoded and validated on the bus's
//! threads, queued for the learner thread), the weights broadcast (pushed, kept for queries and
//! served in pieces for pulls), the credit each actor's flow control waits on, and the metrics.

use crate::{Learner, LearnerMetrics, QUEUE_POLL, RETURN_WINDOW, SERVED_VERSIONS};
use agent::sac::UpdateStats;
use anyhow::Context;
use bus::{Bus, Declared};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{keys, Message, TransitionBatch};

/// Credit goes out at most this often while batches come in...
const CREDIT_MIN_INTERVAL: Duration = Duration::from_millis(2);
/// ...and at least this often (so a restarted actor hears the run id soon).
const CREDIT_MAX_INTERVAL: Duration = Duration::from_millis(500);

/// Batches from every actor, queued (bounded: a full queue blocks the bus's callback, and so
/// the actors' publishers: that is how a slow learner slows its actors down).
pub struct Inbox {
    pub rx: flume::Receiver<TransitionBatch>,
    /// Messages that were not a batch of the actor their key names.
    pub bad: Arc<AtomicU64>,
    _sub: Declared,
}

impl Inbox {
    pub fn subscribe(bus: &Bus, prefix: &str, queue: usize, stop: &Arc<AtomicBool>) -> anyhow::Result<Self> {
        let bad = bus::counter();
        let (tx, rx) = flume::bounded::<TransitionBatch>(queue);
        let (bad2, stop2) = (bad.clone(), stop.clone());
        let sub = bus.subscribe(&keys::all_transitions(prefix), bad.clone(), move |key, m| match m {
            Message::Transitions(b) => {
                if keys::last(key) != b.actor {
                    bad2.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("{key}: batch names actor `{}`", b.actor);
                    return;
                }
                // Blocks while the queue is full: the actor's publisher then blocks too.
                let mut b = Some(b);
                while let Some(m) = b.take() {
                    match tx.send_timeout(m, QUEUE_POLL) {
                        Ok(()) => {}
                        Err(flume::SendTimeoutError::Timeout(m)) if !stop2.load(Ordering::Relaxed) => b = Some(m),
                        Err(_) => {}
                    }
                }
            }
            _ => {
                bad2.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("{key}: not a transition batch");
            }
        })?;
        Ok(Inbox { rx, bad, _sub: sub })
    }
}

/// The weights going out: broadcast, the newest kept for the queryable, and recent versions
/// served in pieces for robots on slow links (a push through a router waits for its slowest
/// subscriber; bus::chunks).
pub struct Broadcast {
    latest: bus::Latest,
    pieces: bus::Served,
    publisher: bus::Publisher,
}

impl Broadcast {
    pub fn open(bus: &Bus, prefix: &str) -> anyhow::Result<Self> {
        let key = keys::weights(prefix);
        Ok(Broadcast {
            latest: bus.serve_latest(&key)?,
            pieces: bus.serve_pieces(&keys::weights_pieces(prefix), SERVED_VERSIONS)?,
            publisher: bus.publisher(&key)?,
        })
    }

    pub fn publish(&self, l: &mut Learner) -> anyhow::Result<()> {
        let msg = Arc::new(l.weights_message()?);
        self.latest.set(msg.clone());
        self.pieces.set(&format!("{}-{}", l.run, l.version()), msg.clone());
        self.publisher.put_bytes(msg.as_slice()).context("publishing weights")?;
        l.published_version = l.version();
        Ok(())
    }
}

/// Flow control: the steps taken in per actor, with the run id so actors notice a restart.
pub struct CreditOut {
    key: String,
    last: Instant,
    /// Batches came in since the last credit.
    pub dirty: bool,
}

impl CreditOut {
    pub fn new(prefix: &str) -> Self {
        CreditOut { key: keys::credit(prefix), last: Instant::now(), dirty: true }
    }

    /// Sends the credit when batches came in (at most every 2 ms), and every half second anyway.
    pub fn maybe_send(&mut self, bus: &Bus, l: &Learner) {
        let since = self.last.elapsed();
        if !(self.dirty && since >= CREDIT_MIN_INTERVAL || since >= CREDIT_MAX_INTERVAL) {
            return;
        }
        let received = l.ingest.received().into_iter().collect();
        let m = Message::Credit(wire::Credit { learner: l.name.clone(), run: l.run, received });
        if let Err(e) = bus.put(&self.key, &m) {
            tracing::warn!("credit: {e}");
        }
        (self.last, self.dirty) = (Instant::now(), false);
    }
}

/// The learner's metrics, every `learner.metrics_every_s`.
pub struct Reporter {
    key: String,
    every: bus::Every,
    started: Instant,
    updates: bus::Rate,
    frames: bus::Rate,
    pub last_stats: Option<UpdateStats>,
}

impl Reporter {
    pub fn new(prefix: &str, l: &Learner) -> Self {
        Reporter {
            key: keys::metrics(prefix, &l.name),
            every: bus::Every::secs(l.cfg.learner.metrics_every_s),
            started: Instant::now(),
            updates: bus::Rate::from(l.sac.updates),
            frames: bus::Rate::default(),
            last_stats: None,
        }
    }

    /// When due: the metrics out, and the curves (returns.csv, losses.csv) to disk.
    pub fn maybe(&mut self, bus: &Bus, l: &mut Learner, inbox: &Inbox) -> anyhow::Result<()> {
        let Some(dt) = self.every.due() else { return Ok(()) };
        for e in &l.ingest.finished {
            l.returns_window.push_back(e.ret);
        }
        while l.returns_window.len() > RETURN_WINDOW {
            l.returns_window.pop_front();
        }
        let inserted = l.ingest.replay.inserted();
        let c = &l.ingest.counters;
        let w = &l.returns_window;
        let mut m = LearnerMetrics {
            updates: l.sac.updates,
            updates_per_s: self.updates.per_s(l.sac.updates, dt),
            inserted: l.inserted_before + inserted,
            episodes: l.episodes(),
            frames_per_s: self.frames.per_s(inserted, dt),
            replay_len: l.ingest.replay.len(),
            replay_fill: l.ingest.replay.len() as f64 / l.cfg.train.replay.capacity as f64,
            version: l.published_version,
            bad_messages: bus::count(&inbox.bad),
            orphans: c.orphans,
            dropped_lag: c.dropped_lag,
            queue: inbox.rx.len(),
            budget_updates: l.cfg.train.updates,
            samples_per_insert: l.limiter.achieved(inserted),
            uptime_s: self.started.elapsed().as_secs_f64(),
            run: l.run as f64,
            mean_return: (!w.is_empty()).then(|| w.iter().sum::<f64>() / w.len() as f64),
            critic_loss: self.last_stats.as_ref().map(|s| s.critic_loss),
            alpha: self.last_stats.as_ref().map(|s| s.alpha),
            per_actor: BTreeMap::new(),
        };
        for (actor, (lag, received)) in l.ingest.take_lags() {
            m.per_actor.insert(format!("lag.{actor}"), lag);
            m.per_actor.insert(format!("received.{actor}"), received as f64);
        }
        if let Err(e) = bus.publish_metrics(&self.key, &l.name, "learner", &m) {
            tracing::warn!("metrics: {e}");
        }
        l.write_curves()
    }
}
