//! learner_node: the SAC learner. It owns the replay buffer, takes transition batches from every
//! actor over Zenoh, updates under the samples-per-insert limiter, broadcasts the actor's
//! weights every N updates, answers queries for the newest weights, and checkpoints.
//!
//! Threads: Zenoh's own (the transitions callback decodes and validates, then hands batches to a
//! bounded queue, blocking when it is full, which is how a slow learner slows its actors down);
//! the learner thread (inserts, updates, publishes, checkpoints). Nothing an actor sends can stop
//! it: bad messages are counted and logged.

use agent::checkpoint;
pub use agent::ingest::{Counters, EpisodeRecord, Ingest};
use agent::replay::{Limiter, ReplayBuffer};
use agent::sac::{LossRow, Sac, SacConfig, UpdateStats};
use anyhow::Context;
use bus::Bus;
use node::cluster::ClusterConfig;
use node::BusArgs;
use policy::signing::{self, Signer};
use policy::PolicyWeights;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{self, keys, Message, TransitionBatch};

/// How long the transitions callback waits for room in the queue before looking at `stop`.
const QUEUE_POLL: Duration = Duration::from_millis(100);
/// How long the learner thread waits for a batch when it has nothing else to do.
const IDLE_WAIT: Duration = Duration::from_millis(20);
/// Credit goes out at most this often while batches come in...
const CREDIT_MIN_INTERVAL: Duration = Duration::from_millis(2);
/// ...and at least this often (so a restarted actor hears the run id soon).
const CREDIT_MAX_INTERVAL: Duration = Duration::from_millis(500);
/// Episode returns the reported mean runs over.
const RETURN_WINDOW: usize = 20;
/// Weights messages kept for pulls: a pull started on one finishes on it while newer ones go
/// out (8 broadcasts; a paper-size message is 7.8 MB, so 62 MB at most).
const SERVED_VERSIONS: usize = 8;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "learner_node", version, about = "SAC learner: replay buffer, updates, weight broadcast over Zenoh")]
pub struct Args {
    /// The bus (the launch file's [bus], [train] and [learner] sections apply; `--name`
    /// defaults to `learner`).
    #[command(flatten)]
    pub bus: BusArgs,
    /// Output folder: checkpoints/, policy.safetensors, returns.csv, losses.csv.
    #[arg(long, default_value = "out/learner")]
    pub out: PathBuf,
    /// Stop after this many updates (overrides train.updates).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Start afresh even when OUT/checkpoints holds a checkpoint.
    #[arg(long)]
    pub fresh: bool,
    /// Sign the weights with this ed25519 secret key (PKCS#8 PEM, `expo keys generate`;
    /// replaces the launch file's `learner.signing_key`).
    #[arg(long, value_name = "FILE.key")]
    pub signing_key: Option<PathBuf>,
}

/// State a checkpoint keeps besides the SAC learner.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Saved {
    inserted_before: u64,
}

/// The learner's metrics, about once a second on `<prefix>/metrics/<name>`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LearnerMetrics {
    pub updates: u64,
    pub updates_per_s: f64,
    /// Transitions inserted, earlier runs of this learner included.
    pub inserted: u64,
    pub frames_per_s: f64,
    pub replay_len: usize,
    pub replay_fill: f64,
    /// The newest version broadcast.
    pub version: u64,
    /// Messages that did not decode, or came on the wrong key.
    pub bad_messages: u64,
    pub orphans: u64,
    pub dropped_lag: u64,
    /// Batches waiting in the queue.
    pub queue: usize,
    pub budget_updates: u64,
    pub samples_per_insert: f64,
    pub uptime_s: f64,
    pub run: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_return: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critic_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// `lag.<actor>` (mean policy lag, versions) and `received.<actor>` (steps) per actor.
    #[serde(flatten)]
    pub per_actor: BTreeMap<String, f64>,
}

pub struct Learner {
    pub cfg: ClusterConfig,
    pub name: String,
    pub out: PathBuf,
    pub sac: Sac,
    pub ingest: Ingest,
    pub limiter: Limiter,
    rng: ChaCha8Rng,
    /// Inserted by earlier runs of this learner (the replay restarts empty on resume).
    inserted_before: u64,
    losses: Vec<(u64, UpdateStats)>,
    returns_window: VecDeque<f64>,
    pub published_version: u64,
    /// This run's id (its start, µs since the Unix epoch): receivers order weights by (run,
    /// version), so a restarted learner's weights are taken.
    pub run: u64,
    /// Signs each weights message (`learner.signing_key`); none: unsigned.
    signer: Option<Signer>,
}

impl Learner {
    /// A learner for `cfg`, resumed from `out/checkpoints` when a checkpoint is there (unless
    /// `fresh`).
    pub fn new(cfg: ClusterConfig, name: &str, out: &Path, fresh: bool) -> anyhow::Result<Self> {
        let t = &cfg.train;
        let mut sac = Sac::new(SacConfig { seed: t.seed, ..t.sac.clone() })?;
        let replay = ReplayBuffer::new(t.replay.clone())?;
        let limiter = Limiter { ratio: t.samples_per_insert, warmup: t.warmup, batch: t.sac.batch, sampled: 0 };
        let mut saved = Saved::default();
        let ckpt = out.join("checkpoints");
        if !fresh {
            if let Some(ck) =
                checkpoint::load_latest(&ckpt).with_context(|| format!("resuming from {}", ckpt.display()))?
            {
                anyhow::ensure!(
                    ck.sac.cfg.net == t.sac.net,
                    "{}: checkpoint network {:?} differs from the configured {:?}",
                    ck.dir.display(),
                    ck.sac.cfg.net,
                    t.sac.net
                );
                saved = serde_json::from_value(ck.trainer.get("learner").cloned().unwrap_or_default())
                    .with_context(|| format!("{}: learner state", ck.dir.display()))?;
                tracing::info!("resumed from {} at update {}", ck.dir.display(), ck.sac.updates);
                sac = ck.sac;
                // The replay is not in the checkpoint: it fills again from a fresh warm-up, and
                // the limiter (from the configuration) counts samples from zero.
            }
        }
        let rng = ChaCha8Rng::seed_from_u64(t.seed ^ 0x1ea2 ^ sac.updates);
        let run = signing::run_id_now();
        let signer = match &cfg.learner.signing_key {
            Some(k) => Some(
                Signer::read(k, &cfg.bus.prefix, run)
                    .with_context(|| format!("learner.signing_key {}", k.display()))?,
            ),
            None => {
                tracing::warn!(
                    "no learner.signing_key: weights go out unsigned (receivers that trust keys refuse them)"
                );
                None
            }
        };
        Ok(Learner {
            ingest: Ingest::new(replay, cfg.learner.max_lag),
            name: name.to_string(),
            out: out.to_path_buf(),
            sac,
            limiter,
            rng,
            inserted_before: saved.inserted_before,
            losses: Vec::new(),
            returns_window: VecDeque::new(),
            published_version: 0,
            run,
            signer,
            cfg,
        })
    }

    pub fn version(&self) -> u64 {
        self.sac.updates
    }

    pub fn weights(&self) -> PolicyWeights {
        agent::policy_weights(&self.sac.cfg.net, &self.sac.actor, self.sac.updates)
    }

    /// The current actor as an encoded `Weights` message of this run, signed when the learner
    /// has a key.
    pub fn weights_message(&self) -> anyhow::Result<Vec<u8>> {
        let w = self.weights();
        let form = self.cfg.learner.weights_wire;
        Ok(match &self.signer {
            Some(s) => s.message_as(&w, form)?,
            None => signing::unsigned_message_as(&w, self.run, form)?,
        })
    }

    fn update(&mut self) -> anyhow::Result<UpdateStats> {
        let batch = self.ingest.replay.sample(self.sac.cfg.batch, &mut self.rng, self.sac.device)?;
        let s = self.sac.update(&batch)?;
        self.limiter.record_update();
        self.losses.push((self.sac.updates, s));
        Ok(s)
    }

    pub fn checkpoint(&self) -> anyhow::Result<PathBuf> {
        let saved = Saved { inserted_before: self.inserted_before + self.ingest.replay.inserted() };
        let state = serde_json::json!({ "learner": saved, "config": self.cfg });
        Ok(checkpoint::save(&self.out.join("checkpoints"), &self.sac, self.sac.updates, &state, None)?)
    }

    /// returns.csv and losses.csv (appended across restarts; `expo train --launch` draws them).
    fn write_curves(&mut self) -> anyhow::Result<()> {
        append_rows(&self.out.join("returns.csv"), self.ingest.finished.iter().map(ReturnRow::from))?;
        append_rows(&self.out.join("losses.csv"), self.losses.iter().map(|(u, s)| LossRow::new(*u, s)))?;
        self.ingest.finished.clear();
        self.losses.clear();
        Ok(())
    }
}

/// One row of the learner's returns.csv.
#[derive(Serialize)]
struct ReturnRow<'a> {
    actor: &'a str,
    episode: u64,
    inserted: u64,
    updates: u64,
    length: u64,
    #[serde(rename = "return")]
    ret: f64,
}

impl<'a> From<&'a EpisodeRecord> for ReturnRow<'a> {
    fn from(e: &'a EpisodeRecord) -> Self {
        ReturnRow {
            actor: &e.actor,
            episode: e.episode,
            inserted: e.inserted,
            updates: e.updates,
            length: e.length,
            ret: e.ret,
        }
    }
}

/// Appends rows to a CSV file, with the header when the file is new.
fn append_rows<T: Serialize>(path: &Path, rows: impl Iterator<Item = T>) -> anyhow::Result<()> {
    let mut rows = rows.peekable();
    // The header goes with the first row (the csv writer derives it from the row type): a file
    // is only made once there is a row to write.
    if rows.peek().is_none() {
        return Ok(());
    }
    let fresh = !path.exists();
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let mut w = csv::WriterBuilder::new().has_headers(fresh).from_writer(f);
    for r in rows {
        w.serialize(r).with_context(|| format!("writing {}", path.display()))?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))
}

/// Runs the learner until its update budget is spent or `stop` is set; returns the learner.
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Learner> {
    let cfg = args.bus.cluster()?;
    let bus = Bus::open(&cfg.bus)?;
    run_on(args, cfg, &bus, stop)
}

/// Runs the learner on `bus` (Zenoh, or a `MemoryHub` in tests) with the launch file `cfg`
/// (the arguments' overrides are applied here).
pub fn run_on(args: Args, mut cfg: ClusterConfig, bus: &Bus, stop: Arc<AtomicBool>) -> anyhow::Result<Learner> {
    let name = args.bus.name_or("learner")?;
    if let Some(u) = args.updates {
        cfg.train.updates = u;
    }
    if let Some(k) = &args.signing_key {
        cfg.learner.signing_key = Some(k.clone());
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("launch.toml"), cfg.to_toml()).context("writing launch.toml")?;
    tch::set_num_threads(cfg.train.sac.threads as i32);
    let mut l = Learner::new(cfg.clone(), &name, &args.out, args.fresh)?;
    let prefix = cfg.bus.prefix.clone();
    let _alive = bus.alive(&prefix, &name)?;

    // Transitions: decoded and validated on the bus's threads, queued for the learner thread.
    let bad = bus::counter();
    let (tx, rx) = flume::bounded::<TransitionBatch>(cfg.learner.queue);
    let (bad2, stop2) = (bad.clone(), stop.clone());
    let _sub = bus.subscribe(&keys::all_transitions(&prefix), bad.clone(), move |key, m| match m {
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

    // Weights: broadcast, and the newest kept for the queryable.
    let wkey = keys::weights(&prefix);
    let latest = bus.serve_latest(&wkey)?;
    // Robots on slow links pull the weights a piece at a time instead (a push through a router
    // waits for its slowest subscriber; bus::chunks).
    let pieces = bus.serve_pieces(&keys::weights_pieces(&prefix), SERVED_VERSIONS)?;
    let publisher = bus.publisher(&wkey)?;
    let publish = |l: &mut Learner| -> anyhow::Result<()> {
        let msg = Arc::new(l.weights_message()?);
        latest.set(msg.clone());
        pieces.set(&format!("{}-{}", l.run, l.version()), msg.clone());
        publisher.put_bytes(msg.as_slice()).context("publishing weights")?;
        l.published_version = l.version();
        Ok(())
    };
    if l.version() > 0 {
        // Resumed: actors carry on with the restored policy at once.
        publish(&mut l)?;
    }

    // Flow control: steps taken in per actor, with the run id so actors notice a restart.
    let ckey = keys::credit(&prefix);
    let mut last_credit = Instant::now();
    let mut credit_dirty = true;
    let lcfg = cfg.learner.clone();
    let budget = cfg.train.updates;
    let mkey = keys::metrics(&prefix, &name);
    let started = Instant::now();
    let (mut metrics_every, mut ckpt_every) =
        (bus::Every::secs(lcfg.metrics_every_s), bus::Every::secs(lcfg.checkpoint_every_s));
    let (mut updates_rate, mut frames_rate) = (bus::Rate::from(l.sac.updates), bus::Rate::default());
    let mut last_stats: Option<UpdateStats> = None;
    tracing::info!(
        "learner `{name}` up: prefix `{prefix}`, budget {budget} updates, device {:?}, version {}",
        l.sac.device,
        l.version()
    );
    while l.sac.updates < budget && !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        while l.limiter.can_insert(l.ingest.replay.inserted(), lcfg.insert_slack) {
            let Ok(b) = rx.try_recv() else { break };
            l.ingest.insert(&b, l.version(), l.sac.updates);
            busy = true;
            credit_dirty = true;
        }
        if l.limiter.can_update(l.ingest.replay.inserted()) && !l.ingest.replay.is_empty() {
            last_stats = Some(l.update()?);
            busy = true;
            if l.sac.updates.is_multiple_of(lcfg.publish_every) {
                publish(&mut l)?;
            }
            if cfg.train.checkpoint_every > 0 && l.sac.updates.is_multiple_of(cfg.train.checkpoint_every) {
                l.checkpoint()?;
            }
        }
        if !busy && l.limiter.can_insert(l.ingest.replay.inserted(), lcfg.insert_slack) {
            if let Ok(b) = rx.recv_timeout(IDLE_WAIT) {
                l.ingest.insert(&b, l.version(), l.sac.updates);
                credit_dirty = true;
            }
        }
        if (credit_dirty && last_credit.elapsed() >= CREDIT_MIN_INTERVAL)
            || last_credit.elapsed() >= CREDIT_MAX_INTERVAL
        {
            let received = l.ingest.received().into_iter().collect();
            let m = Message::Credit(wire::Credit { learner: name.clone(), run: l.run, received });
            if let Err(e) = bus.put(&ckey, &m) {
                tracing::warn!("credit: {e}");
            }
            (last_credit, credit_dirty) = (Instant::now(), false);
        }
        if let Some(dt) = metrics_every.due() {
            for e in &l.ingest.finished {
                l.returns_window.push_back(e.ret);
            }
            while l.returns_window.len() > RETURN_WINDOW {
                l.returns_window.pop_front();
            }
            let inserted = l.ingest.replay.inserted();
            let c = &l.ingest.counters;
            let mut m = LearnerMetrics {
                updates: l.sac.updates,
                updates_per_s: updates_rate.per_s(l.sac.updates, dt),
                inserted: l.inserted_before + inserted,
                frames_per_s: frames_rate.per_s(inserted, dt),
                replay_len: l.ingest.replay.len(),
                replay_fill: l.ingest.replay.len() as f64 / cfg.train.replay.capacity as f64,
                version: l.published_version,
                bad_messages: bus::count(&bad),
                orphans: c.orphans,
                dropped_lag: c.dropped_lag,
                queue: rx.len(),
                budget_updates: budget,
                samples_per_insert: l.limiter.achieved(inserted),
                uptime_s: started.elapsed().as_secs_f64(),
                run: l.run as f64,
                mean_return: (!l.returns_window.is_empty())
                    .then(|| l.returns_window.iter().sum::<f64>() / l.returns_window.len() as f64),
                critic_loss: last_stats.as_ref().map(|s| s.critic_loss),
                alpha: last_stats.as_ref().map(|s| s.alpha),
                per_actor: BTreeMap::new(),
            };
            for (actor, (lag, received)) in l.ingest.take_lags() {
                m.per_actor.insert(format!("lag.{actor}"), lag);
                m.per_actor.insert(format!("received.{actor}"), received as f64);
            }
            if let Err(e) = bus.publish_metrics(&mkey, &name, "learner", &m) {
                tracing::warn!("metrics: {e}");
            }
            l.write_curves()?;
        }
        if ckpt_every.due().is_some() {
            l.checkpoint()?;
        }
    }
    // Budget spent or asked to stop: the final policy goes out, then to disk with a checkpoint.
    if l.sac.updates > l.published_version {
        publish(&mut l)?;
    }
    let dir = l.checkpoint()?;
    l.weights().write(&args.out.join("policy.safetensors"))?;
    l.write_curves()?;
    tracing::info!(
        "learner stopped at update {} ({}); policy {}",
        l.sac.updates,
        dir.display(),
        args.out.join("policy.safetensors").display()
    );
    drop(_sub);
    Ok(l)
}
