//! Policies from the weights topic: decoded, checked and built on a swap thread (broadcast
//! subscription, or `--weights-pull` a piece at a time), handed to the frame loop finished.

use bus::{Bus, Declared};
use policy::swap::Swap;
use policy::{PolicyController as Policy, PolicyWeights};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use wire::keys;

/// How the camera node computes a policy's action.
#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum InferenceMode {
    /// The policy runtime's one-stack path (16-bit integer hidden layers), any CPU, no libtorch.
    #[default]
    Fast,
    /// libtorch, float32 throughout (builds with the `exact` feature, on by default).
    Exact,
}

/// Whether this build links libtorch (`--inference exact`).
pub const HAS_EXACT: bool = cfg!(feature = "exact");

/// A validated policy as the camera's controller, computed the way `mode` says.
pub fn build_policy(w: &PolicyWeights, name: &str, mode: InferenceMode) -> anyhow::Result<Policy> {
    match mode {
        InferenceMode::Fast => Ok(Policy::fast(w, name)?),
        #[cfg(feature = "exact")]
        InferenceMode::Exact => {
            let exact = agent::policy::Policy::from_weights(w, name)?;
            Ok(exact.into_controller())
        }
        #[cfg(not(feature = "exact"))]
        InferenceMode::Exact => anyhow::bail!(
            "--inference exact: this camera_node was built without libtorch (--no-default-features); \
             use --inference fast, or build it with the default features"
        ),
    }
}

/// How long a node following the topic waits for a learner's current weights at start.
const WEIGHTS_QUERY_TIMEOUT: Duration = Duration::from_secs(2);
/// How often `--weights-pull` asks for the newest weights' head.
const PULL_EVERY: Duration = Duration::from_millis(500);

/// What `--weights-pull` has done, for the metrics.
#[derive(Default)]
pub struct PullStats {
    pub pulls: AtomicU64,
    pub failed: AtomicU64,
    /// The last whole pull's duration, µs, and size.
    pub last_us: AtomicU64,
    pub last_bytes: AtomicU64,
}

/// The weights a run follows (none unless `--controller topic`), and the threads doing it.
pub struct Follow {
    pub swap: Arc<Swap>,
    pub pulls: Arc<PullStats>,
    threads: Vec<JoinHandle<()>>,
    _sub: Option<Declared>,
}

impl Follow {
    /// Starts following `<prefix>/weights` (`follow`), by broadcast or by pulls (`pull`); the
    /// learner's current weights are asked for first. Not following: the swap stays idle.
    pub fn start(
        bus: &Bus,
        prefix: &str,
        swap: Swap,
        follow: bool,
        pull: bool,
        stop: &Arc<AtomicBool>,
    ) -> anyhow::Result<Self> {
        let swap = Arc::new(swap);
        let pulls = Arc::new(PullStats::default());
        let mut f = Follow { swap: swap.clone(), pulls: pulls.clone(), threads: Vec::new(), _sub: None };
        if !follow {
            return Ok(f);
        }
        let spawn =
            |name: &str, body: Box<dyn FnOnce() + Send>| std::thread::Builder::new().name(name.into()).spawn(body);
        let (s, st) = (swap.clone(), stop.clone());
        f.threads.push(spawn("swap", Box::new(move || s.serve(&st)))?);
        if pull {
            let (s, st, b, key) = (swap.clone(), stop.clone(), bus.clone(), keys::weights_pieces(prefix));
            f.threads.push(spawn("pull", Box::new(move || pull_weights(&b, &key, &s, &pulls, &st)))?);
        } else {
            let s = swap.clone();
            // Undecoded: the swap thread reads the message in place.
            f._sub = Some(bus.subscribe_bytes(&keys::weights(prefix), move |_, bytes| s.offer(bytes.to_vec()))?);
            // The current weights: the newest reply that passes every check (any peer may answer).
            let none = format!("no weights on {}: Built-in until they come", keys::weights(prefix));
            bus.first_weights(prefix, WEIGHTS_QUERY_TIMEOUT, &none, |w| swap.take_decoded(&w.as_ref()).is_ok());
        }
        Ok(f)
    }

    /// Waits for the threads (after `stop` is set).
    pub fn join(self) {
        for t in self.threads {
            let _ = t.join();
        }
    }
}

/// `--weights-pull`: asks the learner for its newest weights' tag every `PULL_EVERY`, pulls a
/// tag it has not had yet a piece at a time, and offers it to the swap (which checks it as it
/// checks a broadcast). A failed pull (the link down, the version dropped meanwhile) is tried
/// again on the next round, with the newest tag then.
fn pull_weights(bus: &Bus, key: &str, swap: &Swap, stats: &PullStats, stop: &AtomicBool) {
    let mut have = String::new();
    let mut warned = false;
    while !stop.load(Ordering::Relaxed) {
        let round = Instant::now();
        match bus.pull_head(key, WEIGHTS_QUERY_TIMEOUT) {
            Ok(Some((tag, len))) if tag != have => {
                let t = Instant::now();
                match bus.pull(key, &tag, len, bus::Pull::default()) {
                    Ok(bytes) => {
                        stats.pulls.fetch_add(1, Ordering::Relaxed);
                        stats.last_us.store(t.elapsed().as_micros() as u64, Ordering::Relaxed);
                        stats.last_bytes.store(len as u64, Ordering::Relaxed);
                        tracing::debug!("pulled weights {tag} ({len} bytes) in {:.2} s", t.elapsed().as_secs_f64());
                        swap.offer(bytes);
                        (have, warned) = (tag, false);
                    }
                    Err(e) => {
                        stats.failed.fetch_add(1, Ordering::Relaxed);
                        if !warned {
                            tracing::warn!("pulling weights {tag}: {e} (trying again)");
                            warned = true;
                        }
                    }
                }
            }
            Ok(_) => {}
            Err(e) if !warned => {
                tracing::warn!("asking for the newest weights: {e}");
                warned = true;
            }
            Err(_) => {}
        }
        std::thread::sleep(PULL_EVERY.saturating_sub(round.elapsed()));
    }
}
