//! The policy an actor acts with: the newest weights broadcast (a ring of one), checked here
//! (ordered by run and version, signed by a trusted key when the launch file names any, names,
//! shapes, finite values) before they replace the running policy between two steps.

use agent::policy::Policy;
use bus::{Bus, Declared};
use node::cluster::ClusterConfig;
use policy::signing::{Order, Reject, Trust};
use policy::swap::Accept;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;
use wire::{keys, Message};

pub struct Follow {
    pending: Arc<bus::Newest<wire::Weights>>,
    accept: Accept,
    key: String,
    order: Order,
    pub policy: Option<Policy>,
    /// Versions applied, in order.
    pub applied: Vec<u64>,
    pub rejected: u64,
    /// Messages on the weights key that did not decode.
    pub bad: Arc<AtomicU64>,
    _sub: Declared,
}

impl Follow {
    /// Subscribes to the weights; with `first_timeout` > 0, asks for the current ones first
    /// (a late joiner does not wait for the next broadcast).
    pub fn start(bus: &Bus, cfg: &ClusterConfig, first_timeout: f64) -> anyhow::Result<Self> {
        let prefix = &cfg.bus.prefix;
        let pending: Arc<bus::Newest<wire::Weights>> = Arc::default();
        let (p2, bad, key) = (pending.clone(), bus::counter(), keys::weights(prefix));
        let sub = bus.subscribe(&key, bad.clone(), move |_, m| {
            if let Message::Weights(w) = m {
                p2.put(w);
            }
        })?;
        let trust = match cfg.bus.trust.is_empty() {
            true => {
                tracing::warn!("no bus.trust: this actor takes unsigned weights from anyone on the bus");
                None
            }
            false => Some(Trust::read(&cfg.bus.trust)?),
        };
        let accept = Accept { prefix: prefix.clone(), trust, net: Some(cfg.train.sac.net.clone()) };
        let mut f = Follow {
            pending,
            accept,
            key,
            order: Order::default(),
            policy: None,
            applied: Vec::new(),
            rejected: 0,
            bad,
            _sub: sub,
        };
        if first_timeout > 0.0 {
            let none = "no weights yet: random actions until the first broadcast";
            bus.first_weights(prefix, Duration::from_secs_f64(first_timeout), none, |w| f.offer(w));
        }
        Ok(f)
    }

    /// The running policy's version (none: random actions).
    pub fn version(&self) -> Option<u64> {
        self.policy.as_ref().map(|p| p.version)
    }

    /// Applies the newest weights that arrived, if any passes every check.
    pub fn update(&mut self) {
        if let Some(w) = self.pending.take() {
            self.offer(&w);
        }
    }

    fn offer(&mut self, w: &wire::Weights) -> bool {
        let checked = self.accept.check(self.order, &w.as_ref(), &self.key).and_then(|(next, pw, _)| {
            Policy::from_weights(&pw, &self.key).map(|p| (next, p)).map_err(|e| Reject::Invalid(e.to_string()))
        });
        match checked {
            Ok((o, p)) => {
                self.applied.push(p.version);
                (self.order, self.policy) = (o, Some(p));
                true
            }
            // A repeat of the running weights is no news.
            Err(Reject::Stale { .. }) if (w.run, w.version) == (self.order.run, self.order.version) => false,
            Err(e) => {
                self.rejected += 1;
                tracing::warn!("rejected weights run {} version {}: {e}", w.run, w.version);
                false
            }
        }
    }
}
