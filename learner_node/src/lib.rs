//! learner_node: the SAC learner. It owns the replay buffer, takes transition batches from every
//! actor over Zenoh, updates under the samples-per-insert limiter, broadcasts the actor's
//! weights every N updates, answers queries for the newest weights, and checkpoints.
//!
//! Threads: Zenoh's own (the transitions callback decodes and validates, then hands batches to a
//! bounded queue, blocking when it is full, which is how a slow learner slows its actors down);
//! the learner thread (inserts, updates, publishes, checkpoints). Nothing an actor sends can stop
//! it: bad messages are counted and logged.

use anyhow::Context;
use common::agent::checkpoint;
use common::agent::replay::{Cursor, Limiter, ReplayBuffer};
use common::agent::sac::{Sac, SacConfig, UpdateStats};
use common::agent::weights::PolicyWeights;
use common::bus;
use common::cluster::ClusterConfig;
use common::wire::{self, keys, Message, TransitionBatch};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "learner_node", version, about = "SAC learner: replay buffer, updates, weight broadcast over Zenoh")]
pub struct Args {
    /// The launch file (TOML: [bus], [train], [learner], [actors]); every section is optional.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh endpoints to connect to (repeatable), e.g. tcp/10.0.0.5:7447.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (repeatable); default tcp/127.0.0.1:0.
    #[arg(long)]
    pub listen: Vec<String>,
    /// A Zenoh JSON5 configuration (see configs/zenoh/); --connect/--listen replace its endpoints.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Node name (key chunk).
    #[arg(long, default_value = "learner")]
    pub name: String,
    /// Output folder: checkpoints/, policy.safetensors, returns.csv, losses.csv, training.png.
    #[arg(long, default_value = "out/learner")]
    pub out: PathBuf,
    /// Stop after this many updates (overrides train.updates).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Start afresh even when OUT/checkpoints holds a checkpoint.
    #[arg(long)]
    pub fresh: bool,
}

/// One episode in flight from one actor.
struct EpisodeState {
    cursor: Cursor,
    next_step: u32,
    ret: f64,
    len: u64,
    seen: u64,
}

#[derive(Default)]
struct ActorStats {
    episodes: HashMap<u64, EpisodeState>,
    received: u64,
    lag_sum: u64,
    lag_n: u64,
    last_lag: f64,
}

/// A finished episode as the learner saw it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub actor: String,
    pub episode: u64,
    pub inserted: u64,
    pub updates: u64,
    pub length: u64,
    pub ret: f64,
}

/// Counters the learner reports (and the ingest benchmark reads).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Counters {
    pub batches: u64,
    pub transitions: u64,
    /// Steps of episodes the learner has no start for (begun before a restart, or after a
    /// gap the actor dropped), and steps that did not follow their predecessor.
    pub orphans: u64,
    /// Transitions older than `max_lag` versions (their frames still link the episode).
    pub dropped_lag: u64,
}

/// Replay, per-actor episode cursors and counters: what happens to a decoded batch.
pub struct Ingest {
    pub replay: ReplayBuffer,
    actors: HashMap<String, ActorStats>,
    pub counters: Counters,
    pub max_lag: u64,
    pub finished: Vec<EpisodeRecord>,
}

impl Ingest {
    pub fn new(replay: ReplayBuffer, max_lag: u64) -> Self {
        Ingest { replay, actors: HashMap::new(), counters: Counters::default(), max_lag, finished: Vec::new() }
    }

    /// Inserts one batch; `version` is the learner's current policy version (for lag).
    pub fn insert(&mut self, b: &TransitionBatch, version: u64, updates: u64) {
        if b.side as usize != self.replay.config().side {
            self.counters.orphans += b.steps.len() as u64;
            tracing::warn!("{}: frames of side {} (the replay holds {})", b.actor, b.side, self.replay.config().side);
            return;
        }
        self.counters.batches += 1;
        let a = self.actors.entry(b.actor.clone()).or_default();
        for st in &b.steps {
            a.received += 1;
            let stamp = self.counters.transitions + self.counters.orphans;
            if st.step == 0 {
                match self.replay.start_episode_u8(&st.frame) {
                    Ok(cursor) => {
                        a.episodes
                            .insert(st.episode, EpisodeState { cursor, next_step: 1, ret: 0.0, len: 0, seen: stamp });
                    }
                    Err(e) => tracing::warn!("{}: episode {}: {e}", b.actor, st.episode),
                }
                continue;
            }
            let lag = version.saturating_sub(st.policy_version);
            let Some(ep) = a.episodes.get_mut(&st.episode) else {
                self.counters.orphans += 1;
                continue;
            };
            if st.step != ep.next_step {
                self.counters.orphans += 1;
                a.episodes.remove(&st.episode);
                continue;
            }
            ep.seen = stamp;
            ep.next_step += 1;
            let res = if self.max_lag > 0 && st.policy_version > 0 && lag > self.max_lag {
                self.counters.dropped_lag += 1;
                self.replay.skip_u8(&mut ep.cursor, &st.frame)
            } else {
                // Random warm-up actions (version 0) have no lag to speak of.
                if st.policy_version > 0 {
                    a.lag_sum += lag;
                    a.lag_n += 1;
                }
                self.counters.transitions += 1;
                ep.ret += st.reward as f64;
                ep.len += 1;
                self.replay.push_u8(&mut ep.cursor, &st.frame, st.action, st.reward, st.done)
            };
            if let Err(e) = res {
                // The episode's frames left the buffer (an actor idle for a very long time).
                tracing::warn!("{}: episode {}: {e}", b.actor, st.episode);
                a.episodes.remove(&st.episode);
                continue;
            }
            if st.done {
                let ep = a.episodes.remove(&st.episode).expect("present above");
                self.finished.push(EpisodeRecord {
                    actor: b.actor.clone(),
                    episode: st.episode,
                    inserted: self.replay.inserted(),
                    updates,
                    length: ep.len,
                    ret: ep.ret,
                });
            }
        }
        // Episodes an actor abandoned (it restarted, or dropped their end) are forgotten after
        // a while rather than kept forever.
        if a.episodes.len() > 256 {
            let mut seen: Vec<u64> = a.episodes.values().map(|e| e.seen).collect();
            seen.sort_unstable();
            let cut = seen[seen.len() - 128];
            a.episodes.retain(|_, e| e.seen >= cut);
        }
    }

    /// Steps received per actor (flow-control credit).
    pub fn received(&self) -> Vec<(String, u64)> {
        self.actors.iter().map(|(n, a)| (n.clone(), a.received)).collect()
    }

    /// Per actor: mean policy lag since the last call, and steps received in all.
    fn take_lags(&mut self) -> BTreeMap<String, (f64, u64)> {
        let mut out = BTreeMap::new();
        for (name, a) in &mut self.actors {
            if a.lag_n > 0 {
                a.last_lag = a.lag_sum as f64 / a.lag_n as f64;
            }
            a.lag_sum = 0;
            a.lag_n = 0;
            out.insert(name.clone(), (a.last_lag, a.received));
        }
        out
    }
}

/// State a checkpoint keeps besides the SAC learner.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Saved {
    inserted_before: u64,
}

/// The newest encoded weights message, shared with the queryable.
type Latest = Arc<Mutex<Option<Arc<Vec<u8>>>>>;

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
            cfg,
        })
    }

    pub fn version(&self) -> u64 {
        self.sac.updates
    }

    pub fn weights(&self) -> PolicyWeights {
        PolicyWeights::from_params(&self.sac.cfg.net, &self.sac.actor, self.sac.updates)
    }

    /// The current actor as an encoded `Weights` message.
    pub fn weights_message(&self) -> anyhow::Result<Vec<u8>> {
        let w = self.weights();
        let bytes = w.to_bytes()?;
        Ok(wire::encode(&Message::Weights(wire::Weights {
            version: w.version,
            checksum: w.checksum,
            safetensors: bytes,
        }))?)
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

    /// returns.csv, losses.csv (appended across restarts) and training.png.
    fn write_curves(&mut self) -> anyhow::Result<()> {
        let rp = self.out.join("returns.csv");
        let lp = self.out.join("losses.csv");
        let mut r = String::new();
        if !rp.exists() {
            r.push_str("actor,episode,inserted,updates,length,return\n");
        }
        for e in &self.ingest.finished {
            let _ = writeln!(r, "{},{},{},{},{},{:.6}", e.actor, e.episode, e.inserted, e.updates, e.length, e.ret);
        }
        let mut l = String::new();
        if !lp.exists() {
            l.push_str("update,critic_loss,actor_loss,alpha_loss,alpha,q_mean,entropy\n");
        }
        for (u, s) in &self.losses {
            let _ = writeln!(
                l,
                "{u},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
                s.critic_loss, s.actor_loss, s.alpha_loss, s.alpha, s.q_mean, s.entropy
            );
        }
        append(&rp, &r)?;
        append(&lp, &l)?;
        self.ingest.finished.clear();
        self.losses.clear();
        plot_curves(&self.out)
    }
}

fn append(path: &Path, text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    f.write_all(text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// Draws training.png from returns.csv and losses.csv in `out`.
pub fn plot_curves(out: &Path) -> anyhow::Result<()> {
    use common::plot::{line_chart, Series};
    let read = |name: &str| -> Vec<Vec<String>> {
        std::fs::read_to_string(out.join(name))
            .unwrap_or_default()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect()
    };
    let num = |s: &str| s.parse::<f64>().unwrap_or(f64::NAN);
    let returns = read("returns.csv");
    let per_step = Series {
        name: "episode return per step".into(),
        points: returns
            .iter()
            .filter(|r| r.len() >= 6)
            .map(|r| (num(&r[3]), num(&r[5]) / num(&r[4]).max(1.0)))
            .collect(),
    };
    let losses = read("losses.csv");
    let entropy = Series {
        name: "policy entropy / 10".into(),
        points: losses.iter().filter(|r| r.len() >= 7).map(|r| (num(&r[0]), num(&r[6]) / 10.0)).collect(),
    };
    line_chart(
        &out.join("training.png"),
        "distributed training",
        "updates",
        "per-step return",
        &[per_step, entropy],
        false,
    )
}

/// Runs the learner until its update budget is spent or `stop` is set; returns the learner.
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Learner> {
    wire::check_name(&args.name).map_err(|e| anyhow::anyhow!("--name: {e}"))?;
    let mut cfg =
        ClusterConfig::for_node(args.config.as_deref(), &args.connect, &args.listen, args.zenoh_config.as_deref())?;
    if let Some(u) = args.updates {
        cfg.train.updates = u;
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("launch.toml"), cfg.to_toml()).context("writing launch.toml")?;
    tch::set_num_threads(cfg.train.sac.threads as i32);
    let mut l = Learner::new(cfg.clone(), &args.name, &args.out, args.fresh)?;
    let prefix = cfg.bus.prefix.clone();
    let session = bus::open(&cfg.bus)?;
    let _alive = bus::alive(&session, &prefix, &args.name)?;

    // Transitions: decoded and validated on Zenoh's threads, queued for the learner thread.
    let bad = Arc::new(AtomicU64::new(0));
    let (tx, rx) = flume::bounded::<TransitionBatch>(cfg.learner.queue);
    let tkey = keys::all_transitions(&prefix);
    let (bad2, stop2) = (bad.clone(), stop.clone());
    let _sub = session
        .declare_subscriber(&tkey)
        .callback(move |sample| {
            let key = sample.key_expr().as_str().to_string();
            match bus::decode_or_count(&sample.payload().to_bytes(), &key, &bad2) {
                Some(Message::Transitions(b)) => {
                    if keys::last(&key) != b.actor {
                        bad2.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!("{key}: batch names actor `{}`", b.actor);
                        return;
                    }
                    // Blocks while the queue is full: the actor's publisher then blocks too.
                    let mut b = Some(b);
                    while let Some(m) = b.take() {
                        match tx.send_timeout(m, Duration::from_millis(100)) {
                            Ok(()) => {}
                            Err(flume::SendTimeoutError::Timeout(m)) if !stop2.load(Ordering::Relaxed) => b = Some(m),
                            Err(_) => {}
                        }
                    }
                }
                Some(_) => {
                    bad2.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("{key}: not a transition batch");
                }
                None => {}
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {tkey}: {e}"))?;

    // Weights: broadcast, and the newest kept for the queryable.
    let wkey = keys::weights(&prefix);
    let latest: Latest = Arc::new(Mutex::new(None));
    let latest2 = latest.clone();
    let _queryable = session
        .declare_queryable(&wkey)
        .callback(move |q| {
            let w = latest2.lock().map(|g| g.clone()).unwrap_or(None);
            if let Some(bytes) = w {
                if let Err(e) = q.reply(q.key_expr().clone(), bytes.as_slice()).wait() {
                    tracing::warn!("answering a weights query: {e}");
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the queryable {wkey}: {e}"))?;
    let publisher = session
        .declare_publisher(wkey.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the publisher {wkey}: {e}"))?;
    let publish = |l: &mut Learner| -> anyhow::Result<()> {
        let msg = Arc::new(l.weights_message()?);
        *latest.lock().map_err(|_| anyhow::anyhow!("weights lock poisoned"))? = Some(msg.clone());
        publisher.put(msg.as_slice()).wait().map_err(|e| anyhow::anyhow!("publishing weights: {e}"))?;
        l.published_version = l.version();
        Ok(())
    };
    if l.version() > 0 {
        // Resumed: actors carry on with the restored policy at once.
        publish(&mut l)?;
    }

    // Flow control: steps taken in per actor, with a run id so actors notice a restart.
    let run_id =
        (std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0)
            ^ std::process::id()) as f64;
    let ckey = keys::credit(&prefix);
    let mut last_credit = Instant::now();
    let mut credit_dirty = true;
    let lcfg = cfg.learner.clone();
    let budget = cfg.train.updates;
    let mkey = keys::metrics(&prefix, &args.name);
    let started = Instant::now();
    let (mut last_metrics, mut last_ckpt) = (Instant::now(), Instant::now());
    let (mut last_updates, mut last_inserted) = (l.sac.updates, 0u64);
    let mut last_stats: Option<UpdateStats> = None;
    tracing::info!(
        "learner `{}` up: prefix `{prefix}`, budget {budget} updates, device {:?}, version {}",
        args.name,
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
            if let Ok(b) = rx.recv_timeout(Duration::from_millis(20)) {
                l.ingest.insert(&b, l.version(), l.sac.updates);
                credit_dirty = true;
            }
        }
        if (credit_dirty && last_credit.elapsed() >= Duration::from_millis(2))
            || last_credit.elapsed() >= Duration::from_millis(500)
        {
            let mut v: BTreeMap<String, f64> = l.ingest.received().into_iter().map(|(a, n)| (a, n as f64)).collect();
            v.insert("run".into(), run_id);
            let m = Message::Metrics(wire::Metrics { node: args.name.clone(), role: "credit".into(), values: v });
            if let Err(e) = bus::put(&session, &ckey, &m) {
                tracing::warn!("credit: {e}");
            }
            (last_credit, credit_dirty) = (Instant::now(), false);
        }
        let dt = last_metrics.elapsed().as_secs_f64();
        if dt >= lcfg.metrics_every_s {
            for e in &l.ingest.finished {
                l.returns_window.push_back(e.ret);
            }
            while l.returns_window.len() > 20 {
                l.returns_window.pop_front();
            }
            let inserted = l.ingest.replay.inserted();
            let mut v: BTreeMap<String, f64> = BTreeMap::new();
            let c = &l.ingest.counters;
            v.insert("updates".into(), l.sac.updates as f64);
            v.insert("updates_per_s".into(), (l.sac.updates - last_updates) as f64 / dt);
            v.insert("inserted".into(), (l.inserted_before + inserted) as f64);
            v.insert("frames_per_s".into(), (inserted - last_inserted) as f64 / dt);
            v.insert("replay_len".into(), l.ingest.replay.len() as f64);
            v.insert("replay_fill".into(), l.ingest.replay.len() as f64 / cfg.train.replay.capacity as f64);
            v.insert("version".into(), l.published_version as f64);
            v.insert("bad_messages".into(), bad.load(Ordering::Relaxed) as f64);
            v.insert("orphans".into(), c.orphans as f64);
            v.insert("dropped_lag".into(), c.dropped_lag as f64);
            v.insert("queue".into(), rx.len() as f64);
            v.insert("budget_updates".into(), budget as f64);
            v.insert("samples_per_insert".into(), l.limiter.achieved(inserted));
            v.insert("uptime_s".into(), started.elapsed().as_secs_f64());
            v.insert("run".into(), run_id);
            if !l.returns_window.is_empty() {
                v.insert("mean_return".into(), l.returns_window.iter().sum::<f64>() / l.returns_window.len() as f64);
            }
            if let Some(s) = &last_stats {
                v.insert("critic_loss".into(), s.critic_loss);
                v.insert("alpha".into(), s.alpha);
            }
            for (actor, (lag, received)) in l.ingest.take_lags() {
                v.insert(format!("lag.{actor}"), lag);
                v.insert(format!("received.{actor}"), received as f64);
            }
            v.retain(|_, x| x.is_finite());
            let m = Message::Metrics(wire::Metrics { node: args.name.clone(), role: "learner".into(), values: v });
            if let Err(e) = bus::put(&session, &mkey, &m) {
                tracing::warn!("metrics: {e}");
            }
            l.write_curves()?;
            (last_metrics, last_updates, last_inserted) = (Instant::now(), l.sac.updates, inserted);
        }
        if last_ckpt.elapsed().as_secs_f64() >= lcfg.checkpoint_every_s {
            l.checkpoint()?;
            last_ckpt = Instant::now();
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
