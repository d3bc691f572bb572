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

use anyhow::Context;
use common::agent::policy::Policy;
use common::agent::replay::quantise_u8;
use common::agent::weights::PolicyWeights;
use common::bus;
use common::cluster::{Backpressure, ClusterConfig};
use common::env::{Env, SequenceData};
use common::wire::{self, keys, Message, Step, TransitionBatch};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "actor_node", version, about = "Simulated environments that act and stream transitions over Zenoh")]
pub struct Args {
    /// The launch file (TOML: [bus], [train], [learner], [actors]); every section is optional.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh endpoints to connect to (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (repeatable); default tcp/127.0.0.1:0.
    #[arg(long)]
    pub listen: Vec<String>,
    /// A Zenoh JSON5 configuration (see configs/zenoh/); --connect/--listen replace its endpoints.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Node name (key chunk), e.g. actor-3.
    #[arg(long, default_value = "actor-0")]
    pub name: String,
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
}

/// The outbox between the actor thread and the sender.
struct Outbox {
    q: Mutex<VecDeque<(usize, Vec<u8>)>>,
    room: Condvar,
    ready: Condvar,
}

struct Slot {
    envs: Vec<Env>,
    cur: usize,
    episode: u64,
    step: u32,
    ret: f64,
}

impl Slot {
    /// Starts the slot's next episode on a sequence drawn at random; returns its first frame
    /// as step 0.
    fn begin(&mut self, rng: &mut ChaCha8Rng, next_episode: &mut u64) -> common::Result<Step> {
        self.cur = rng.gen_range(0..self.envs.len());
        self.envs[self.cur].reset()?;
        (self.episode, self.step, self.ret) = (*next_episode, 0, 0.0);
        *next_episode += 1;
        Ok(Step {
            episode: self.episode,
            step: 0,
            frame: newest_u8(&self.envs[self.cur]),
            action: 0.0,
            reward: 0.0,
            done: false,
            policy_version: 0,
        })
    }
}

fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

fn newest_u8(env: &Env) -> Vec<u8> {
    let n = env.config().state_size * env.config().state_size;
    env.state()[env.state().len() - n..].iter().map(|&v| quantise_u8(v)).collect()
}

pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    wire::check_name(&args.name).map_err(|e| anyhow::anyhow!("--name: {e}"))?;
    let mut cfg =
        ClusterConfig::for_node(args.config.as_deref(), &args.connect, &args.listen, args.zenoh_config.as_deref())?;
    if !args.seq.is_empty() {
        cfg.actors.seq = args.seq.clone();
    }
    if let Some(k) = args.envs {
        anyhow::ensure!(k > 0, "--envs must be positive");
        cfg.actors.envs = k;
    }
    anyhow::ensure!(
        !cfg.actors.seq.is_empty(),
        "actors.seq: no training sequence (give --seq or set it in the launch file)"
    );
    let a = cfg.actors.clone();
    tch::set_num_threads(a.threads as i32);
    let seed = args.seed.unwrap_or_else(|| fnv(&args.name));
    let data: Vec<Arc<SequenceData>> = a
        .seq
        .iter()
        .map(|s| {
            SequenceData::load(s, (256, 192), None).map(Arc::new).with_context(|| format!("loading {}", s.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    let env_cfg = cfg.train.env.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut slots = (0..a.envs)
        .map(|k| -> anyhow::Result<Slot> {
            let envs = data
                .iter()
                .enumerate()
                .map(|(i, d)| {
                    Env::new(
                        d.clone(),
                        env_cfg.clone(),
                        seed.wrapping_mul(31).wrapping_add((k * data.len() + i) as u64),
                    )
                })
                .collect::<common::Result<Vec<_>>>()?;
            Ok(Slot { envs, cur: 0, episode: 0, step: 0, ret: 0.0 })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;

    let prefix = cfg.bus.prefix.clone();
    let session = bus::open(&cfg.bus)?;
    let _alive = bus::alive(&session, &prefix, &args.name)?;

    // Weights: the callback keeps only the newest; the actor thread applies it between steps.
    let pending: Arc<Mutex<Option<wire::Weights>>> = Arc::new(Mutex::new(None));
    let bad = Arc::new(AtomicU64::new(0));
    let wkey = keys::weights(&prefix);
    let (p2, bad2) = (pending.clone(), bad.clone());
    let _wsub = session
        .declare_subscriber(&wkey)
        .callback(move |s| {
            let key = s.key_expr().as_str().to_string();
            if let Some(Message::Weights(w)) = bus::decode_or_count(&s.payload().to_bytes(), &key, &bad2) {
                if let Ok(mut g) = p2.lock() {
                    if g.as_ref().is_none_or(|old| w.version > old.version) {
                        *g = Some(w);
                    }
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {wkey}: {e}"))?;
    // Flow control: the learner's count of our steps it took in, and its run id.
    let credit: Arc<Mutex<Option<(f64, u64)>>> = Arc::new(Mutex::new(None));
    let (c2, me) = (credit.clone(), args.name.clone());
    let ckey = keys::credit(&prefix);
    let _csub = session
        .declare_subscriber(&ckey)
        .callback(move |s| {
            if let Ok(Message::Metrics(m)) = wire::decode(&s.payload().to_bytes()) {
                if let (Some(&run), Ok(mut g)) = (m.values.get("run"), c2.lock()) {
                    *g = Some((run, m.values.get(&me).copied().unwrap_or(0.0) as u64));
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {ckey}: {e}"))?;
    // A late joiner asks for the current weights instead of waiting for the next broadcast.
    if a.weights_timeout_s > 0.0 {
        match bus::latest_weights(&session, &prefix, Duration::from_secs_f64(a.weights_timeout_s)) {
            Ok(Some(w)) => {
                if let Ok(mut g) = pending.lock() {
                    if g.as_ref().is_none_or(|old| w.version > old.version) {
                        *g = Some(w);
                    }
                }
            }
            Ok(None) => tracing::info!("no weights yet: random actions until the first broadcast"),
            Err(e) => tracing::warn!("asking for the current weights: {e}"),
        }
    }

    // The sender: holds batches while nobody subscribes, puts them (blocking when congested).
    let outbox = Arc::new(Outbox { q: Mutex::new(VecDeque::new()), room: Condvar::new(), ready: Condvar::new() });
    let tkey = keys::transitions(&prefix, &args.name);
    let publisher = session
        .declare_publisher(tkey.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the publisher {tkey}: {e}"))?;
    let sent = Arc::new(AtomicU64::new(0));
    let sender_done = Arc::new(AtomicBool::new(false));
    let sender = {
        let (ob, sent, done) = (outbox.clone(), sent.clone(), sender_done.clone());
        std::thread::Builder::new().name("sender".into()).spawn(move || loop {
            let matching = publisher.matching_status().wait().map(|m| m.matching()).unwrap_or(false);
            let item = {
                let mut q = ob.q.lock().expect("outbox lock");
                if q.is_empty() || !matching {
                    if done.load(Ordering::Relaxed) && (q.is_empty() || !matching) {
                        return;
                    }
                    let _ = ob.ready.wait_timeout(q, Duration::from_millis(if matching { 50 } else { 20 }));
                    continue;
                }
                q.pop_front()
            };
            ob.room.notify_all();
            if let Some((n, bytes)) = item {
                if let Err(e) = publisher.put(bytes).wait() {
                    tracing::warn!("publishing transitions: {e}");
                } else {
                    sent.fetch_add(n as u64, Ordering::Relaxed);
                }
            }
        })?
    };

    let mut policy: Option<Policy> = None;
    let mut summary = Summary::default();
    let mut steps_out: Vec<Step> = Vec::with_capacity(a.batch);
    let mut returns: VecDeque<f64> = VecDeque::new();
    let mut next_episode = 0u64;
    let mut blocked = Duration::ZERO;
    let mut reporter = Reporter {
        session: &session,
        key: keys::metrics(&prefix, &args.name),
        name: args.name.clone(),
        every: a.metrics_every_s,
        last: Instant::now(),
        last_steps: 0,
        sent: sent.clone(),
        bad: bad.clone(),
    };
    let max_steps = args.steps.unwrap_or(u64::MAX);
    let k = slots.len();
    let per = env_cfg.frame_stack * env_cfg.state_size * env_cfg.state_size;
    let mut stacks = vec![0f32; k * per];

    // Every slot starts an episode: its first frame goes out as step 0.
    for s in &mut slots {
        steps_out.push(s.begin(&mut rng, &mut next_episode)?);
    }
    tracing::info!("actor `{}` up: {k} environments on {} sequence(s)", args.name, data.len());
    // Steps handed to the outbox, and what of them the current learner run has acknowledged.
    let mut produced = steps_out.len() as u64;
    // (learner run id, offset from its count of our steps to ours): counts from an earlier
    // actor of the same name, or steps an earlier learner run never took, cancel out.
    let mut run: Option<(f64, i64)> = None;
    while summary.steps < max_steps && !stop.load(Ordering::Relaxed) {
        if a.backpressure == Backpressure::Block {
            // Wait for the learner to take in what is in flight before making more.
            let t = Instant::now();
            loop {
                let c = credit.lock().ok().and_then(|g| *g);
                let acked = match (c, run) {
                    (Some((id, n)), Some((rid, off))) if id == rid => n as i64 + off,
                    (Some((id, n)), _) => {
                        // A learner run new to us: what is in flight now counts as taken.
                        run = Some((id, produced as i64 - n as i64));
                        produced as i64
                    }
                    (None, _) => 0,
                };
                if (produced as i64 - acked) < (a.in_flight + a.batch as u64) as i64 || stop.load(Ordering::Relaxed) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
                reporter.maybe(&summary, policy.as_ref().map_or(0, |p| p.version), &returns, blocked + t.elapsed(), 0);
            }
            blocked += t.elapsed();
        }
        // New weights, validated here (names, shapes, finite values, checksum) before use.
        let w = pending.lock().ok().and_then(|mut g| g.take());
        if let Some(w) = w {
            let current = policy.as_ref().map_or(0, |p| p.version);
            if w.version > current {
                let res =
                    PolicyWeights::from_message(w.version, w.checksum, &w.safetensors, &wkey, Some(&cfg.train.sac.net))
                        .and_then(|pw| Policy::from_weights(&pw, &wkey));
                match res {
                    Ok(p) => {
                        summary.versions_applied.push(p.version);
                        policy = Some(p);
                    }
                    Err(e) => {
                        summary.rejected += 1;
                        tracing::warn!("rejected weights version {}: {e}", w.version);
                    }
                }
            }
        }
        let version = policy.as_ref().map_or(0, |p| p.version);
        for (i, s) in slots.iter().enumerate() {
            stacks[i * per..(i + 1) * per].copy_from_slice(s.envs[s.cur].state());
        }
        let actions: Vec<f32> = match &policy {
            Some(p) => p.sample_actions(&stacks, k, &mut rng)?,
            None => (0..k).map(|_| rng.gen_range(-1.0f32..1.0)).collect(),
        };
        for (s, &act) in slots.iter_mut().zip(&actions) {
            let env = &mut s.envs[s.cur];
            let r = env.step(act as f64)?;
            s.step += 1;
            s.ret += r.reward;
            summary.steps += 1;
            steps_out.push(Step {
                episode: s.episode,
                step: s.step,
                frame: newest_u8(env),
                action: act,
                reward: r.reward as f32,
                done: r.done,
                policy_version: version,
            });
            if r.done {
                summary.episodes += 1;
                returns.push_back(s.ret);
                if returns.len() > 20 {
                    returns.pop_front();
                }
                steps_out.push(s.begin(&mut rng, &mut next_episode)?);
            }
        }
        if steps_out.len() >= a.batch {
            let batch = TransitionBatch {
                actor: args.name.clone(),
                side: env_cfg.state_size as u16,
                steps: std::mem::take(&mut steps_out),
            };
            let n = batch.steps.len();
            produced += n as u64;
            let bytes = wire::encode(&Message::Transitions(batch))?;
            let mut q = outbox.q.lock().expect("outbox lock");
            while q.len() >= a.outbox {
                match a.backpressure {
                    Backpressure::DropOldest => {
                        if let Some((m, _)) = q.pop_front() {
                            summary.dropped += m as u64;
                        }
                    }
                    Backpressure::Block => {
                        if stop.load(Ordering::Relaxed) {
                            break;
                        }
                        let t = Instant::now();
                        q = outbox.room.wait_timeout(q, Duration::from_millis(100)).expect("outbox lock").0;
                        blocked += t.elapsed();
                        // Still reporting while blocked: a monitor sees why the actor stands.
                        reporter.maybe(&summary, version, &returns, blocked, q.len());
                    }
                }
            }
            q.push_back((n, bytes));
            drop(q);
            outbox.ready.notify_one();
        }
        let outbox_len = outbox.q.lock().map(|q| q.len()).unwrap_or(0);
        reporter.maybe(&summary, version, &returns, blocked, outbox_len);
    }
    summary.policy_version = policy.as_ref().map_or(0, |p| p.version);
    // What is still in the outbox goes out if a learner is there to take it (a second at most).
    sender_done.store(true, Ordering::Relaxed);
    outbox.ready.notify_all();
    let deadline = Instant::now() + Duration::from_secs(1);
    while !sender.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::info!(
        "actor `{}` stopped: {} steps, {} episodes, policy version {}, {} dropped",
        args.name,
        summary.steps,
        summary.episodes,
        summary.policy_version,
        summary.dropped
    );
    Ok(summary)
}

/// Publishes the actor's metrics about every `every` seconds.
struct Reporter<'a> {
    session: &'a bus::Session,
    key: String,
    name: String,
    every: f64,
    last: Instant,
    last_steps: u64,
    sent: Arc<AtomicU64>,
    bad: Arc<AtomicU64>,
}

impl Reporter<'_> {
    fn maybe(&mut self, s: &Summary, version: u64, returns: &VecDeque<f64>, blocked: Duration, outbox: usize) {
        let dt = self.last.elapsed().as_secs_f64();
        if dt < self.every {
            return;
        }
        let mut v = BTreeMap::new();
        v.insert("steps".to_string(), s.steps as f64);
        v.insert("steps_per_s".to_string(), (s.steps - self.last_steps) as f64 / dt);
        v.insert("episodes".to_string(), s.episodes as f64);
        v.insert("policy_version".to_string(), version as f64);
        v.insert("dropped".to_string(), s.dropped as f64);
        v.insert("blocked_s".to_string(), blocked.as_secs_f64());
        v.insert("outbox".to_string(), outbox as f64);
        v.insert("sent".to_string(), self.sent.load(Ordering::Relaxed) as f64);
        v.insert("weights_rejected".to_string(), s.rejected as f64);
        v.insert("bad_messages".to_string(), self.bad.load(Ordering::Relaxed) as f64);
        if !returns.is_empty() {
            v.insert("mean_return".to_string(), returns.iter().sum::<f64>() / returns.len() as f64);
        }
        v.retain(|_, x| x.is_finite());
        let m = Message::Metrics(wire::Metrics { node: self.name.clone(), role: "actor".into(), values: v });
        if let Err(e) = bus::put(self.session, &self.key, &m) {
            tracing::warn!("metrics: {e}");
        }
        (self.last, self.last_steps) = (Instant::now(), s.steps);
    }
}
