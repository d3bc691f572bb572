//! actor_node: K simulated environments acting with the newest policy the learner broadcast,
//! publishing each new frame once in transition batches.
//!
//! Threads: the actor thread (steps the environments, acts in one batched forward, applies new
//! weights between steps); a sender thread (puts batches from a bounded outbox, and holds them
//! while no learner subscribes); Zenoh's own (the weights callback keeps only the newest
//! weights: a ring of one).
//!
//! Backpressure (`actors.backpressure`): when the outbox is full, `block` stops stepping until
//! there is room (time blocked is reported), `drop-oldest` drops the oldest batch (transitions
//! dropped are reported). Either way memory stays bounded and nothing is lost silently.

pub mod dataset;
pub mod envs;
pub mod flow;
pub mod outbox;
pub mod weights;

use anyhow::Context as _;
use bus::Bus;
use envs::Envs;
use flow::Credit;
use node::cluster::{Backpressure, ClusterConfig};
use node::BusArgs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{self, keys, Message, Step, TransitionBatch};

/// How long the actor waits for credit before looking again.
const CREDIT_POLL: Duration = Duration::from_millis(1);

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "actor_node", version, about = "Simulated environments that act and stream transitions over Zenoh")]
pub struct Args {
    /// The bus (the launch file's [bus] and [actors] sections apply; `--name` defaults to
    /// `actor-0`).
    #[command(flatten)]
    pub bus: BusArgs,
    /// Training sequence(s), replacing actors.seq.
    #[arg(long)]
    pub seq: Vec<PathBuf>,
    /// Environments in this actor (replaces actors.envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Seed of the environments and the exploration noise (default: from the name).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many environment steps (default: run until stopped).
    #[arg(long)]
    pub steps: Option<u64>,
    /// The dataset store's public key: follow its sequences (replaces actors.trust_store, and
    /// turns actors.follow_dataset on).
    #[arg(long, value_name = "STORE.pub")]
    pub trust_store: Option<PathBuf>,
}

/// What an actor did, for callers that embed one.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub steps: u64,
    pub episodes: u64,
    pub policy_version: u64,
    pub versions_applied: Vec<u64>,
    pub dropped: u64,
    pub rejected: u64,
    /// Sequences taken in from the dataset store while running, and episodes played on them.
    pub new_sequences: u64,
    pub new_episodes: u64,
}

fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// The actor's metrics (declared with how each is exported in `wire::metrics`).
pub use wire::metrics::ActorMetrics;

/// Opens the bus the arguments describe and runs the actor on it.
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let cfg = args.bus.cluster()?;
    let bus = Bus::open(&cfg.bus)?;
    run_on(args, cfg, &bus, stop)
}

/// Runs the actor on `bus` (Zenoh, or a `MemoryHub` in tests) with the launch file `cfg`
/// (the arguments' overrides are applied here): step the environments with the running policy
/// while the learner's credit allows, queue each batch in the outbox, report.
pub fn run_on(args: Args, mut cfg: ClusterConfig, bus: &Bus, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let name = args.bus.name_or("actor-0")?;
    merge_flags(&args, &mut cfg)?;
    let (a, env_cfg, prefix) = (cfg.actors.clone(), cfg.train.env.clone(), cfg.bus.prefix.clone());
    tch::set_num_threads(a.threads as i32);
    let mut envs = Envs::load(&a.seq, a.envs, &env_cfg, args.seed.unwrap_or_else(|| fnv(&name)))?;
    envs.new_data_share = a.new_data_share;
    let _alive = bus.alive(&prefix, &name)?;
    let mut follower = follow_store(bus, &a, &prefix, &name)?;
    let mut weights = weights::Follow::start(bus, &cfg, a.weights_timeout_s)?;
    // Flow control: the learner's count of our steps it took in, and its run id.
    let credit: Arc<bus::Newest<(u64, u64)>> = Arc::default();
    let (c2, me) = (credit.clone(), name.clone());
    let _csub = bus.subscribe(&keys::credit(&prefix), bus::counter(), move |_, m| {
        if let Message::Credit(c) = m {
            c2.put((c.run, c.received.get(&me).copied().unwrap_or(0)));
        }
    })?;
    let outbox = outbox::Outbox::start(bus.publisher(&keys::transitions(&prefix, &name))?, a.outbox, a.backpressure)?;
    let mut reporter = Reporter::new(bus, &prefix, &name, a.metrics_every_s);
    reporter.follow = follower.as_ref().map(|f| f.stats.clone());
    let mut s = Summary::default();
    let mut blocked = Duration::ZERO;
    // Every slot starts an episode: its first frame goes out as step 0.
    let mut steps_out: Vec<Step> = envs.begin()?;
    tracing::info!("actor `{name}` up: {} environments on {} sequence(s)", envs.len(), envs.sequences);
    // Steps handed to the outbox, and what of them the current learner run has acknowledged.
    let (mut produced, mut flow) = (steps_out.len() as u64, Credit::default());
    while s.steps < args.steps.unwrap_or(u64::MAX) && !stop.load(Ordering::Relaxed) {
        if a.backpressure == Backpressure::Block {
            // Wait for the learner to take in what is in flight before making more.
            let t = Instant::now();
            while !flow.may_step(credit.get().map(|c| *c), produced, a.in_flight, a.batch as u64)
                && !stop.load(Ordering::Relaxed)
            {
                std::thread::sleep(CREDIT_POLL);
                reporter.maybe(&s, &envs, &weights, &outbox, blocked + t.elapsed(), 0);
            }
            blocked += t.elapsed();
        }
        // New weights, validated (names, shapes, finite values, checksum) before use.
        weights.update();
        if let Some(f) = &follower {
            add_arrivals(f, &mut envs);
        }
        let actions = envs.act(weights.policy.as_ref())?;
        envs.step(&actions, weights.version().unwrap_or(0), &mut steps_out)?;
        s.steps += actions.len() as u64;
        if steps_out.len() >= a.batch {
            let batch = TransitionBatch {
                actor: name.clone(),
                side: env_cfg.state_size as u16,
                steps: std::mem::take(&mut steps_out),
            };
            let n = batch.steps.len();
            produced += n as u64;
            let bytes = wire::encode(&Message::Transitions(batch))?;
            // Still reporting while blocked: a monitor sees why the actor stands.
            let p =
                outbox.push(n, bytes, &stop, |b, len| reporter.maybe(&s, &envs, &weights, &outbox, blocked + b, len));
            (s.dropped, blocked) = (s.dropped + p.dropped, blocked + p.blocked);
        }
        reporter.maybe(&s, &envs, &weights, &outbox, blocked, outbox.len());
    }
    (s.episodes, s.policy_version, s.rejected) = (envs.episodes, weights.version().unwrap_or(0), weights.rejected);
    s.versions_applied = std::mem::take(&mut weights.applied);
    (s.new_sequences, s.new_episodes) = (envs.new_sequences() as u64, envs.new_episodes);
    outbox.drain();
    if let Some(f) = follower.as_mut() {
        f.stop();
    }
    let (st, ep, v, d) = (s.steps, s.episodes, s.policy_version, s.dropped);
    tracing::info!("actor `{name}` stopped: {st} steps, {ep} episodes, policy version {v}, {d} dropped");
    Ok(s)
}

/// The node's own flags over the launch file's `[actors]` (a flag wins), checked.
fn merge_flags(args: &Args, cfg: &mut ClusterConfig) -> anyhow::Result<()> {
    if !args.seq.is_empty() {
        cfg.actors.seq = args.seq.clone();
    }
    if let Some(k) = args.envs {
        anyhow::ensure!(k > 0, "--envs must be positive");
        cfg.actors.envs = k;
    }
    if let Some(k) = &args.trust_store {
        cfg.actors.trust_store = Some(k.clone());
        cfg.actors.follow_dataset = true;
    }
    anyhow::ensure!(
        !cfg.actors.seq.is_empty(),
        "actors.seq: no training sequence (give --seq or set it in the launch file)"
    );
    Ok(())
}

/// The dataset store's follower when the actor follows it (its key is needed), else `None`.
fn follow_store(
    bus: &Bus,
    a: &node::cluster::ActorsConfig,
    prefix: &str,
    name: &str,
) -> anyhow::Result<Option<dataset::Follower>> {
    if !(a.follow_dataset || a.trust_store.is_some()) {
        return Ok(None);
    }
    let Some(k) = &a.trust_store else {
        anyhow::bail!(
            "actors.follow_dataset: the store's public key is needed to follow it (actors.trust_store or \
             --trust-store); {}",
            collect::MAKE_STORE_KEY
        )
    };
    let store = collect::TrustedStore::read(k).with_context(|| format!("actors.trust_store {}", k.display()))?;
    tracing::info!("following the dataset store whose key is {} ({})", store.fingerprint(), k.display());
    // Each actor fetches into a folder of its own (two on one host never share one).
    let cache =
        a.dataset_cache.clone().unwrap_or_else(|| std::env::temp_dir().join("expo-dataset").join(prefix)).join(name);
    Ok(Some(dataset::Follower::start(bus, prefix, cache, store)?))
}

/// New sequences from the dataset store (loaded on the follower's thread) into the
/// environments; one that does not fit is counted and left out.
fn add_arrivals(f: &dataset::Follower, envs: &mut Envs) {
    while let Ok(arrived) = f.rx.try_recv() {
        if let Err(e) = envs.add(arrived.data) {
            f.stats.failed.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("new sequence {}: {e}; not used", arrived.entry.sequence);
        }
    }
}

/// Publishes the actor's metrics about every `every` seconds.
struct Reporter<'a> {
    bus: &'a Bus,
    key: String,
    name: String,
    every: bus::Every,
    steps: bus::Rate,
    follow: Option<Arc<dataset::FollowStats>>,
}

impl<'a> Reporter<'a> {
    fn new(bus: &'a Bus, prefix: &str, name: &str, every_s: f64) -> Self {
        let key = keys::metrics(prefix, name);
        Reporter {
            bus,
            key,
            name: name.to_string(),
            every: bus::Every::secs(every_s),
            steps: bus::Rate::default(),
            follow: None,
        }
    }

    fn maybe(
        &mut self,
        s: &Summary,
        envs: &Envs,
        w: &weights::Follow,
        ob: &outbox::Outbox,
        blocked: Duration,
        outbox: usize,
    ) {
        let Some(dt) = self.every.due() else { return };
        let f = |c: fn(&dataset::FollowStats) -> &std::sync::atomic::AtomicU64| {
            self.follow.as_ref().map_or(0, |s| c(s).load(Ordering::Relaxed))
        };
        let m = ActorMetrics {
            steps: s.steps,
            steps_per_s: self.steps.per_s(s.steps, dt),
            episodes: envs.episodes,
            policy_version: w.version(),
            dropped: s.dropped,
            blocked_s: blocked.as_secs_f64(),
            outbox,
            sent: ob.sent.load(Ordering::Relaxed),
            weights_rejected: w.rejected,
            bad_messages: w.bad.load(Ordering::Relaxed),
            mean_return: envs.mean_return(),
            new_sequences: envs.new_sequences() as u64,
            new_sequences_failed: f(|s| &s.failed),
            new_fetched_bytes: f(|s| &s.fetched_bytes),
            new_newest_collected_unix_ms: f(|s| &s.newest_collected_unix_ms),
            new_data_share: envs.new_share(),
            new_rogue_entries: f(|s| &s.rogue_entries),
            new_rogue_files: f(|s| &s.rogue_files),
        };
        if let Err(e) = self.bus.publish_metrics(&self.key, &self.name, "actor", &m) {
            tracing::warn!("metrics: {e}");
        }
    }
}
