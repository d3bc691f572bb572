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

pub mod flow;

use agent::policy::Policy;
use agent::replay::quantise_u8;
use anyhow::Context;
use bus::Bus;
use flow::{make_room, Credit, Room};
use imaging::env::{Env, SequenceData};
use node::cluster::{Backpressure, ClusterConfig};
use node::BusArgs;
use policy::signing::{Order, Reject, Trust};
use policy::swap::Accept;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use wire::{self, keys, Message, Step, TransitionBatch};

/// How long the sender waits for a batch, or for a learner to subscribe, before looking again.
const SENDER_POLL: Duration = Duration::from_millis(50);
/// How long the actor waits for credit before looking again.
const CREDIT_POLL: Duration = Duration::from_millis(1);
/// How long a blocked actor waits for room in the outbox before looking again.
const ROOM_POLL: Duration = Duration::from_millis(100);
/// How long the outbox may still drain to a learner after the actor stops.
const DRAIN: Duration = Duration::from_secs(1);
/// Episode returns the reported mean runs over.
const RETURN_WINDOW: usize = 20;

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
    fn begin(&mut self, rng: &mut ChaCha8Rng, next_episode: &mut u64) -> imaging::Result<Step> {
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

/// The actor's metrics, about once a second on `<prefix>/metrics/<name>`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ActorMetrics {
    pub steps: u64,
    pub steps_per_s: f64,
    pub episodes: u64,
    /// The version of the weights the actor acts with; absent while it has none (random
    /// actions), so that no figure stands for both "none" and a policy of version 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy_version: Option<u64>,
    /// Transitions dropped by `drop-oldest`.
    pub dropped: u64,
    /// Seconds spent waiting for credit or for room in the outbox.
    pub blocked_s: f64,
    /// Batches waiting in the outbox.
    pub outbox: usize,
    /// Transitions put on the bus.
    pub sent: u64,
    pub weights_rejected: u64,
    /// Messages on the weights key that did not decode.
    pub bad_messages: u64,
    /// Mean return of the last episodes (absent before the first ends).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_return: Option<f64>,
}

/// Opens the bus the arguments describe and runs the actor on it.
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let cfg = args.bus.cluster()?;
    let bus = Bus::open(&cfg.bus)?;
    run_on(args, cfg, &bus, stop)
}

/// Runs the actor on `bus` (Zenoh, or a `MemoryHub` in tests) with the launch file `cfg`
/// (the arguments' overrides are applied here).
pub fn run_on(args: Args, mut cfg: ClusterConfig, bus: &Bus, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let name = args.bus.name_or("actor-0")?;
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
    let seed = args.seed.unwrap_or_else(|| fnv(&name));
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
                .collect::<imaging::Result<Vec<_>>>()?;
            Ok(Slot { envs, cur: 0, episode: 0, step: 0, ret: 0.0 })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;

    let prefix = cfg.bus.prefix.clone();
    let _alive = bus.alive(&prefix, &name)?;

    // Weights: the callback keeps only the newest; the actor thread applies it between steps.
    let pending: Arc<bus::Newest<wire::Weights>> = Arc::default();
    let bad = bus::counter();
    let wkey = keys::weights(&prefix);
    let p2 = pending.clone();
    // The newest arrival waits (checked in the loop: ordered by (run, version), signed by a
    // trusted key when the launch file's bus.trust or --trust names any).
    let _wsub = bus.subscribe(&wkey, bad.clone(), move |_, m| {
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
    let mut order = Order::default();
    let acceptance = Accept { prefix: prefix.clone(), trust, net: Some(cfg.train.sac.net.clone()) };
    let accept = |w: &wire::Weights, order: Order| -> Result<(Order, Policy), Reject> {
        let (next, pw, _) = acceptance.check(order, &w.as_ref(), &wkey)?;
        Policy::from_weights(&pw, &wkey).map(|p| (next, p)).map_err(|e| Reject::Invalid(e.to_string()))
    };
    // Flow control: the learner's count of our steps it took in, and its run id.
    let credit: Arc<bus::Newest<(u64, u64)>> = Arc::default();
    let (c2, me) = (credit.clone(), name.clone());
    let _csub = bus.subscribe(&keys::credit(&prefix), bus::counter(), move |_, m| {
        if let Message::Credit(c) = m {
            c2.put((c.run, c.received.get(&me).copied().unwrap_or(0)));
        }
    })?;
    // A late joiner asks for the current weights instead of waiting for the next broadcast.
    let mut policy: Option<Policy> = None;
    let mut summary = Summary::default();
    if a.weights_timeout_s > 0.0 {
        let none = "no weights yet: random actions until the first broadcast";
        bus.first_weights(&prefix, Duration::from_secs_f64(a.weights_timeout_s), none, |w| match accept(w, order) {
            Ok((o, p)) => {
                (order, policy) = (o, Some(p));
                summary.versions_applied.push(w.version);
                true
            }
            Err(e) => {
                summary.rejected += 1;
                tracing::warn!("rejected weights run {} version {}: {e}", w.run, w.version);
                false
            }
        });
    }

    // The sender: holds batches while nobody subscribes, puts them (blocking when congested).
    let outbox = Arc::new(Outbox { q: Mutex::new(VecDeque::new()), room: Condvar::new(), ready: Condvar::new() });
    let publisher = bus.publisher(&keys::transitions(&prefix, &name))?;
    let sent = Arc::new(AtomicU64::new(0));
    let sender_done = Arc::new(AtomicBool::new(false));
    let sender = {
        let (ob, sent, done) = (outbox.clone(), sent.clone(), sender_done.clone());
        std::thread::Builder::new().name("sender".into()).spawn(move || loop {
            let matching = publisher.has_subscribers();
            let item = {
                let mut q = ob.q.lock().expect("outbox lock");
                if q.is_empty() || !matching {
                    if done.load(Ordering::Relaxed) && (q.is_empty() || !matching) {
                        return;
                    }
                    let _ = ob.ready.wait_timeout(q, SENDER_POLL);
                    continue;
                }
                q.pop_front()
            };
            ob.room.notify_all();
            if let Some((n, bytes)) = item {
                if let Err(e) = publisher.put_bytes(bytes) {
                    tracing::warn!("publishing transitions: {e}");
                } else {
                    sent.fetch_add(n as u64, Ordering::Relaxed);
                }
            }
        })?
    };

    let mut steps_out: Vec<Step> = Vec::with_capacity(a.batch);
    let mut returns: VecDeque<f64> = VecDeque::new();
    let mut next_episode = 0u64;
    let mut blocked = Duration::ZERO;
    let mut reporter = Reporter {
        bus,
        key: keys::metrics(&prefix, &name),
        name: name.clone(),
        every: bus::Every::secs(a.metrics_every_s),
        steps: bus::Rate::default(),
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
    tracing::info!("actor `{name}` up: {k} environments on {} sequence(s)", data.len());
    // Steps handed to the outbox, and what of them the current learner run has acknowledged.
    let mut produced = steps_out.len() as u64;
    let mut flow = Credit::default();
    while summary.steps < max_steps && !stop.load(Ordering::Relaxed) {
        if a.backpressure == Backpressure::Block {
            // Wait for the learner to take in what is in flight before making more.
            let t = Instant::now();
            loop {
                let c = credit.get().map(|c| *c);
                if flow.may_step(c, produced, a.in_flight, a.batch as u64) || stop.load(Ordering::Relaxed) {
                    break;
                }
                std::thread::sleep(CREDIT_POLL);
                reporter.maybe(&summary, policy.as_ref().map(|p| p.version), &returns, blocked + t.elapsed(), 0);
            }
            blocked += t.elapsed();
        }
        // New weights, validated here (names, shapes, finite values, checksum) before use.
        if let Some(w) = pending.take() {
            match accept(&w, order) {
                Ok((o, p)) => {
                    summary.versions_applied.push(p.version);
                    (order, policy) = (o, Some(p));
                }
                // A repeat of the running weights is no news.
                Err(Reject::Stale { .. }) if (w.run, w.version) == (order.run, order.version) => {}
                Err(e) => {
                    summary.rejected += 1;
                    tracing::warn!("rejected weights run {} version {}: {e}", w.run, w.version);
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
                if returns.len() > RETURN_WINDOW {
                    returns.pop_front();
                }
                steps_out.push(s.begin(&mut rng, &mut next_episode)?);
            }
        }
        if steps_out.len() >= a.batch {
            let batch = TransitionBatch {
                actor: name.clone(),
                side: env_cfg.state_size as u16,
                steps: std::mem::take(&mut steps_out),
            };
            let n = batch.steps.len();
            produced += n as u64;
            let bytes = wire::encode(&Message::Transitions(batch))?;
            let mut q = outbox.q.lock().expect("outbox lock");
            loop {
                match make_room(&mut q, a.outbox, a.backpressure) {
                    Room::Free => break,
                    Room::Dropped(n) => summary.dropped += n,
                    Room::Wait => {
                        if stop.load(Ordering::Relaxed) {
                            break;
                        }
                        let t = Instant::now();
                        q = outbox.room.wait_timeout(q, ROOM_POLL).expect("outbox lock").0;
                        blocked += t.elapsed();
                        // Still reporting while blocked: a monitor sees why the actor stands.
                        reporter.maybe(&summary, policy.as_ref().map(|p| p.version), &returns, blocked, q.len());
                    }
                }
            }
            q.push_back((n, bytes));
            drop(q);
            outbox.ready.notify_one();
        }
        let outbox_len = outbox.q.lock().map(|q| q.len()).unwrap_or(0);
        reporter.maybe(&summary, policy.as_ref().map(|p| p.version), &returns, blocked, outbox_len);
    }
    summary.policy_version = policy.as_ref().map_or(0, |p| p.version);
    // What is still in the outbox goes out if a learner is there to take it (a second at most).
    sender_done.store(true, Ordering::Relaxed);
    outbox.ready.notify_all();
    let deadline = Instant::now() + DRAIN;
    while !sender.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::info!(
        "actor `{name}` stopped: {} steps, {} episodes, policy version {}, {} dropped",
        summary.steps,
        summary.episodes,
        summary.policy_version,
        summary.dropped
    );
    Ok(summary)
}

/// Publishes the actor's metrics about every `every` seconds.
struct Reporter<'a> {
    bus: &'a Bus,
    key: String,
    name: String,
    every: bus::Every,
    steps: bus::Rate,
    sent: Arc<AtomicU64>,
    bad: Arc<AtomicU64>,
}

impl Reporter<'_> {
    fn maybe(&mut self, s: &Summary, version: Option<u64>, returns: &VecDeque<f64>, blocked: Duration, outbox: usize) {
        let Some(dt) = self.every.due() else { return };
        let m = ActorMetrics {
            steps: s.steps,
            steps_per_s: self.steps.per_s(s.steps, dt),
            episodes: s.episodes,
            policy_version: version,
            dropped: s.dropped,
            blocked_s: blocked.as_secs_f64(),
            outbox,
            sent: self.sent.load(Ordering::Relaxed),
            weights_rejected: s.rejected,
            bad_messages: self.bad.load(Ordering::Relaxed),
            mean_return: (!returns.is_empty()).then(|| returns.iter().sum::<f64>() / returns.len() as f64),
        };
        if let Err(e) = self.bus.publish_metrics(&self.key, &self.name, "actor", &m) {
            tracing::warn!("metrics: {e}");
        }
    }
}
