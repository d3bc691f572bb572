//! `expo bench cluster`: the distributed trainer's transport measured across separate hosts
//! (network namespaces on one machine, `netbed::Bed`; needs root), every node a client of one
//! `expo router` on a host of its own:
//!
//! - `cluster_ingest_per_s`: transitions per second the learner host takes in (decoded, validated,
//!   inserted into a paper-size replay, as the learner does) from two actor hosts sending 84x84
//!   batches of 32 as fast as the path carries them;
//! - `cluster_bytes_per_transition`: what the actor hosts sent on their links per transition
//!   (TCP/IP and Zenoh framing included);
//! - `cluster_weights_broadcast_ms`: a signed paper-size weights message from `put` on the
//!   learner host to verified and loaded as a policy on each of 4 subscriber hosts (the slowest),
//!   median over broadcasts (the hosts share one clock);
//! - `cluster_learner_bytes_per_broadcast_{1,4}_subscribers`: what the learner host sent per
//!   broadcast with 1 and with 4 subscribers: the router fans out, so the learner sends each
//!   broadcast once, whatever the number of subscribers.
//!
//! Each role runs as `expo bench-node ROLE` on its host and writes its figures to a JSON file.

use agent::ingest::Ingest;
use agent::replay::{ReplayBuffer, ReplayConfig};
use anyhow::Context;
use bus::{Bus, BusConfig};
use launcher::netbed::Bed;
use policy::PolicyWeights;
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{keys, Message, Step, TransitionBatch};

/// What one host of the benchmark does.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Put transition batches as fast as the link takes them, for `--seconds` or until the
    /// learner host goes.
    Send,
    /// Take transitions in as the learner does, `--seconds` from the first one.
    Ingest,
    /// Broadcast `--reps` signed weights messages once `--subscribers` subscribers are up.
    WeightsPub,
    /// Load weights as they come, until `--reps` versions or `--seconds`.
    WeightsSub,
}

#[derive(clap::Args, Debug)]
pub struct BenchNodeArgs {
    #[arg(value_enum)]
    pub role: Role,
    /// The router's endpoint.
    #[arg(long)]
    pub connect: String,
    #[arg(long, default_value = "bench-cluster")]
    pub prefix: String,
    #[arg(long, default_value = "node")]
    pub name: String,
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 6)]
    pub reps: u64,
    #[arg(long, default_value_t = 1)]
    pub subscribers: usize,
    /// Where the role's figures go (JSON).
    #[arg(long)]
    pub out: PathBuf,
}

fn client(prefix: &str, router: &str) -> anyhow::Result<Bus> {
    let cfg = BusConfig {
        prefix: prefix.into(),
        mode: bus::BusMode::Client,
        connect: vec![router.into()],
        ..BusConfig::default()
    };
    Ok(Bus::open(&cfg)?)
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

fn write(out: &Path, v: serde_json::Value) -> anyhow::Result<()> {
    std::fs::write(out, serde_json::to_vec(&v)?).with_context(|| format!("writing {}", out.display()))
}

/// Runs one role (`expo bench-node`).
pub fn node(a: BenchNodeArgs) -> anyhow::Result<()> {
    let bus = client(&a.prefix, &a.connect)?;
    let _alive = bus.alive(&a.prefix, &a.name)?;
    let secs = Duration::from_secs_f64(a.seconds);
    match a.role {
        Role::Send => {
            let p = bus.publisher(&keys::transitions(&a.prefix, &a.name))?;
            anyhow::ensure!(
                bus::wait_until(Duration::from_secs(30), || p.has_subscribers()),
                "no learner subscribed to the transitions in 30 s"
            );
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.name.len() as u64);
            let frames: Vec<Vec<u8>> = (0..32).map(|_| (0..84 * 84).map(|_| rng.gen()).collect()).collect();
            let (mut episode, mut step, mut sent) = (0u64, 0u32, 0u64);
            let t = Instant::now();
            // Until the learner host has gone (so every transition counted went on the wire:
            // a put nobody subscribes to is not sent), or `--seconds`.
            let mut puts = 0u64;
            while t.elapsed() < secs && (!puts.is_multiple_of(4) || p.has_subscribers()) {
                puts += 1;
                let steps = frames
                    .iter()
                    .map(|f| {
                        let s = Step {
                            episode,
                            step,
                            frame: f.clone(),
                            action: 0.1,
                            reward: 0.5,
                            done: step == 499,
                            policy_version: 1,
                        };
                        (episode, step) = if step == 499 { (episode + 1, 0) } else { (episode, step + 1) };
                        s
                    })
                    .collect();
                p.put(&Message::Transitions(TransitionBatch { actor: a.name.clone(), side: 84, steps }))?;
                sent += 32;
            }
            write(&a.out, json!({ "sent": sent, "seconds": t.elapsed().as_secs_f64() }))
        }
        Role::Ingest => {
            let (tx, rx) = std::sync::mpsc::sync_channel::<TransitionBatch>(64);
            let bad = bus::counter();
            let _sub = bus.subscribe(&keys::all_transitions(&a.prefix), bad.clone(), move |_, m| {
                if let Message::Transitions(b) = m {
                    let _ = tx.send(b);
                }
            })?;
            let mut ingest = Ingest::new(ReplayBuffer::new(ReplayConfig::default())?, 0);
            let first = rx.recv_timeout(Duration::from_secs(60)).context("no transitions in 60 s")?;
            let t = Instant::now();
            let mut taken = first.steps.len() as u64;
            ingest.insert(&first, 1, 0);
            while t.elapsed() < secs {
                if let Ok(b) = rx.recv_timeout(Duration::from_millis(100)) {
                    taken += b.steps.len() as u64;
                    ingest.insert(&b, 1, 0);
                }
            }
            let s = t.elapsed().as_secs_f64();
            write(
                &a.out,
                json!({ "taken": taken, "seconds": s, "inserted": ingest.counters.transitions,
                        "bad_messages": bus::count(&bad) }),
            )
        }
        Role::WeightsPub => {
            let key = keys::weights(&a.prefix);
            let p = bus.publisher(&key)?;
            let want = a.subscribers;
            let up = bus::wait_until(Duration::from_secs(60), || {
                bus.alive_nodes(&a.prefix, Duration::from_millis(500))
                    .map(|n| n.iter().filter(|x| x.starts_with("sub-")).count() >= want)
                    .unwrap_or(false)
            });
            anyhow::ensure!(up, "fewer than {want} subscribers came up in 60 s");
            std::thread::sleep(Duration::from_secs(1));
            let sac = agent::Sac::new(agent::SacConfig { threads: 1, cuda: false, ..agent::SacConfig::default() })?;
            let signer = crate::nodes::bench_signer(&a.prefix).0;
            let mut puts = Vec::new();
            let mut bytes = 0;
            for v in 1..=a.reps {
                let msg = signer.message(&agent::policy_weights(&sac.cfg.net, &sac.actor, v))?;
                bytes = msg.len();
                let t = now_ns();
                p.put_bytes(&msg)?;
                puts.push(json!([v, t]));
                std::thread::sleep(secs);
            }
            write(&a.out, json!({ "puts": puts, "bytes": bytes }))
        }
        Role::WeightsSub => {
            let loaded: Arc<Mutex<Vec<serde_json::Value>>> = Arc::default();
            let (l2, prefix) = (loaded.clone(), a.prefix.clone());
            let trust = crate::nodes::bench_signer(&a.prefix).1;
            let net = policy::NetConfig::default();
            let _sub = bus.subscribe_bytes(&keys::weights(&a.prefix), move |_, bytes| {
                let Ok(w) = wire::decode_weights(bytes) else { return };
                if trust.verify(&prefix, &w).is_err() {
                    return;
                }
                let Ok(pw) = PolicyWeights::from_message(w.version, w.checksum, w.safetensors, "bench", Some(&net))
                else {
                    return;
                };
                if policy::PolicyController::fast(&pw, "bench").is_ok() {
                    l2.lock().unwrap_or_else(|p| p.into_inner()).push(json!([w.version, now_ns()]));
                }
            })?;
            let t = Instant::now();
            while t.elapsed() < secs && (loaded.lock().unwrap_or_else(|p| p.into_inner()).len() as u64) < a.reps {
                std::thread::sleep(Duration::from_millis(20));
            }
            let v = loaded.lock().unwrap_or_else(|p| p.into_inner()).clone();
            write(&a.out, json!({ "loaded": v }))
        }
    }
}

fn read(path: &Path) -> anyhow::Result<serde_json::Value> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&b).with_context(|| format!("parsing {}", path.display()))
}

/// Waits for process `k` of `bed` to end (at most `secs`); an error with its log otherwise.
fn wait(bed: &mut Bed, k: usize, secs: u64, log: &Path) -> anyhow::Result<()> {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(s) = bed.exited(k) {
            let text = std::fs::read_to_string(log).unwrap_or_default();
            anyhow::ensure!(s.success(), "{} failed ({s}):\n{text}", log.display());
            return Ok(());
        }
        anyhow::ensure!(Instant::now() < end, "{} still running after {secs} s", log.display());
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// One broadcast round with `subs` subscriber hosts: the median (over broadcasts after the
/// first) of the slowest subscriber's delay, ms; the learner host's bytes per broadcast; the
/// message's size.
fn broadcast(bed: &mut Bed, expo: &Path, router: &str, dir: &Path, subs: usize) -> anyhow::Result<(f64, f64, u64)> {
    let reps = 6u64;
    let prefix = format!("bench-cluster-{subs}");
    let mut waits = Vec::new();
    for i in 0..subs {
        let (name, out) = (format!("sub-{i}"), dir.join(format!("sub-{subs}-{i}.json")));
        let log = dir.join(format!("sub-{subs}-{i}.log"));
        let args = ["bench-node", "weights-sub", "--connect", router, "--prefix", &prefix, "--name", &name];
        let k = bed.try_spawn(
            &format!("sub{i}"),
            expo,
            &[&args[..], &["--reps", &reps.to_string(), "--seconds", "90", "--out", out.to_str().unwrap_or("")]]
                .concat(),
            &log,
        )?;
        waits.push((k, log, out));
    }
    let (out, log) = (dir.join(format!("pub-{subs}.json")), dir.join(format!("pub-{subs}.log")));
    let tx0 = bed.tx_bytes("learner");
    let args = ["bench-node", "weights-pub", "--connect", router, "--prefix", &prefix, "--name", "learner"];
    let subs_s = subs.to_string();
    let more = ["--subscribers", &subs_s, "--reps", &reps.to_string(), "--seconds", "1.5"];
    let k =
        bed.try_spawn("learner", expo, &[&args[..], &more, &["--out", out.to_str().unwrap_or("")]].concat(), &log)?;
    wait(bed, k, 120, &log)?;
    let learner_bytes = bed.tx_bytes("learner").saturating_sub(tx0);
    for (k, log, _) in &waits {
        wait(bed, *k, 60, log)?;
    }
    let p = read(&out)?;
    let put_at = |v: u64| p["puts"].as_array().and_then(|a| a.iter().find(|x| x[0] == v)).and_then(|x| x[1].as_u64());
    let mut delays = Vec::new();
    for v in 2..=reps {
        let t0 = put_at(v).context("a put missing from the publisher's figures")?;
        let mut slowest = 0u64;
        for (_, _, o) in &waits {
            let s = read(o)?;
            let at = s["loaded"].as_array().and_then(|a| a.iter().find(|x| x[0] == v)).and_then(|x| x[1].as_u64());
            let at = at.with_context(|| format!("version {v} never loaded at {}", o.display()))?;
            slowest = slowest.max(at.saturating_sub(t0));
        }
        delays.push(slowest as f64 / 1e6);
    }
    delays.sort_by(f64::total_cmp);
    Ok((delays[delays.len() / 2], learner_bytes as f64 / reps as f64, p["bytes"].as_u64().unwrap_or(0)))
}

/// The cluster figures (see the module's doc).
pub fn figures(seconds: f64) -> anyhow::Result<serde_json::Value> {
    let expo = std::env::current_exe().context("locating expo")?;
    let dir = tempfile::tempdir()?;
    let d = dir.path();
    let hosts = ["router", "learner", "actor0", "actor1", "sub0", "sub1", "sub2", "sub3"];
    let mut bed = Bed::new("bench", &hosts)?;
    let router = format!("tcp/{}:7447", bed.addr("router"));
    bed.try_spawn("router", &expo, &["router", "--listen", &router], &d.join("router.log"))?;

    // Ingest from two actor hosts.
    let prefix = "bench-cluster";
    let secs = seconds.to_string();
    let ingest_out = d.join("ingest.json");
    let ingest = bed.try_spawn(
        "learner",
        &expo,
        &["bench-node", "ingest", "--connect", &router, "--prefix", prefix, "--seconds", &secs, "--out"]
            .into_iter()
            .chain([ingest_out.to_str().unwrap_or("")])
            .collect::<Vec<_>>(),
        &d.join("ingest.log"),
    )?;
    let send_secs = (seconds + 5.0).to_string();
    let tx0: u64 = ["actor0", "actor1"].iter().map(|h| bed.tx_bytes(h)).sum();
    let mut senders = Vec::new();
    for i in 0..2 {
        let (out, log) = (d.join(format!("send-{i}.json")), d.join(format!("send-{i}.log")));
        let name = format!("actor-{i}");
        let k = bed.try_spawn(
            &format!("actor{i}"),
            &expo,
            &[
                "bench-node",
                "send",
                "--connect",
                &router,
                "--prefix",
                prefix,
                "--name",
                &name,
                "--seconds",
                &send_secs,
                "--out",
                out.to_str().unwrap_or(""),
            ],
            &log,
        )?;
        senders.push((k, log, out));
    }
    wait(&mut bed, ingest, seconds as u64 + 90, &d.join("ingest.log"))?;
    let mut sent = 0;
    for (k, log, out) in &senders {
        wait(&mut bed, *k, 60, log)?;
        sent += read(out)?["sent"].as_u64().unwrap_or(0);
    }
    let sent_bytes = ["actor0", "actor1"].iter().map(|h| bed.tx_bytes(h)).sum::<u64>().saturating_sub(tx0);
    let ing = read(&ingest_out)?;
    let per_s = ing["taken"].as_f64().unwrap_or(0.0) / ing["seconds"].as_f64().unwrap_or(1.0);
    let bad = ing["bad_messages"].as_u64().unwrap_or(0);
    anyhow::ensure!(bad == 0, "the learner host counted {bad} bad messages");

    let (_, one, _) = broadcast(&mut bed, &expo, &router, d, 1)?;
    let (ms4, four, bytes) = broadcast(&mut bed, &expo, &router, d, 4)?;
    Ok(json!({
        "cluster_ingest_per_s": per_s,
        "cluster_bytes_per_transition": sent_bytes as f64 / sent.max(1) as f64,
        "cluster_weights_broadcast_ms": ms4,
        "cluster_weights_bytes": bytes,
        "cluster_learner_bytes_per_broadcast_1_subscriber": one,
        "cluster_learner_bytes_per_broadcast_4_subscribers": four,
        "cluster_learner_bytes_4_over_1": four / one.max(1.0),
        "cluster_hosts": "router, learner, 2 actor hosts, 4 subscriber hosts: network namespaces on one bridge, \
                          every node a Zenoh client of `expo router`",
    }))
}
