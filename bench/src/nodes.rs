//! Benchmarks of the distributed trainer (part of `expo bench`, and `expo bench train`):
//!
//! - `learner_ingest_per_s`: transitions per second through the learner's decode + validate +
//!   replay insert (84x84 frames, batches of 32 from 4 actors), one thread, no network;
//! - `weights_broadcast_ms`: a full actor's weights (paper sizes, ~7.6 MB) from `put` on the
//!   learner's session to decoded, verified (signature), validated and loaded as a policy at
//!   all of 4 subscriber sessions over loopback TCP; median of repeated broadcasts;
//! - `weights_apply_ms`, `weights_verify_ms`: one signed message decoded, verified, validated and
//!   loaded, and the verification alone (BLAKE3 over the payload, one ed25519 `verify_strict`);
//! - `frame_publish_latency_ms`: a camera frame (512x384 Mono16) from the moment the host has
//!   it to decoded and validated at a subscriber session on the same host (loopback TCP):
//!   conversion to the wire's `ImageFrame`, encoding, Zenoh put (express, drop under
//!   congestion, as the camera node publishes), decoding; median over paced frames;
//! - `train_frames_per_s` (`expo bench train`): environment frames per second a learner and 2
//!   actor processes sustain at the paper's settings (batch 256, 256 samples per 50 inserted,
//!   stat reward), beside the sequential loop (step, insert, update every 50 steps) in this
//!   process with the same settings; and `per_reward`: the shipped agents' own configurations
//!   (`configs/train/drl-*.toml`) launched as they ship, frames and updates per second each
//!   (`shipped_figures`), with the CPU named.

use agent::policy::Policy;
use agent::replay::{ReplayBuffer, ReplayConfig};
use agent::{Sac, SacConfig};
use anyhow::Context;
use bus::{self, Bus, BusConfig};
use policy::signing::{Signer, Trust};
use policy::PolicyWeights;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wire::{self, keys, Message, Step, TransitionBatch};

/// The reference's stat environment step on this machine, ms (shared/MISSION.md).
const REFERENCE_ENV_STEP_STAT_MS: f64 = 1.51;
/// The reference's SAC update (batch 256, CPU) on this machine, ms (shared/MISSION.md).
const REFERENCE_SAC_UPDATE_MS: f64 = 803.0;

/// Decode + insert throughput of the learner's ingest path.
pub fn ingest_per_s(transitions: usize) -> anyhow::Result<f64> {
    let mut ingest = agent::ingest::Ingest::new(ReplayBuffer::new(ReplayConfig::default())?, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let frame_len = 84 * 84;
    let actors = 4;
    let mut step = vec![0u32; actors];
    let mut episode = vec![0u64; actors];
    let (mut busy, mut done) = (Duration::ZERO, 0usize);
    let mut k = 0;
    while done < transitions {
        let a = k % actors;
        k += 1;
        let mut steps = Vec::with_capacity(32);
        for _ in 0..32 {
            let frame: Vec<u8> = (0..frame_len).map(|_| rng.gen()).collect();
            let s = step[a];
            steps.push(Step {
                episode: episode[a],
                step: s,
                frame,
                action: rng.gen_range(-1.0..1.0),
                reward: rng.gen(),
                done: s == 499,
                policy_version: 1,
            });
            if s == 499 {
                step[a] = 0;
                episode[a] += 1;
            } else {
                step[a] += 1;
            }
        }
        let bytes =
            wire::encode(&Message::Transitions(TransitionBatch { actor: format!("actor-{a}"), side: 84, steps }))?;
        let t = Instant::now();
        let Message::Transitions(b) = wire::decode(&bytes)? else { anyhow::bail!("not a batch") };
        ingest.insert(&b, 1, 0);
        busy += t.elapsed();
        done += b.steps.len();
    }
    let inserted = ingest.counters.transitions as usize;
    // Every step but an episode's first frame becomes a transition.
    anyhow::ensure!(inserted >= done * 99 / 100, "only {inserted} of {done} steps inserted");
    Ok(done as f64 / busy.as_secs_f64())
}

/// A signing key for the benchmarks (fixed: nothing here is secret), and the `Trust` in it.
pub(crate) fn bench_signer(prefix: &str) -> (Signer, Trust) {
    let key = ed25519_dalek::SigningKey::from_bytes(&[7; 32]);
    let trust = Trust::from_keys(vec![("bench".into(), key.verifying_key())]);
    (Signer::new(key, prefix, 1), trust)
}

/// One full actor's weights message, signed: the time to decode, verify (BLAKE3 of the payload
/// and the ed25519 signature), validate and load it, ms (median of `reps`), and the parts.
pub struct ApplyTimes {
    pub total: f64,
    pub decode: f64,
    pub verify: f64,
    pub validate: f64,
    pub load: f64,
    pub bytes: usize,
}

pub fn weights_apply_ms(reps: usize) -> anyhow::Result<ApplyTimes> {
    let sac = Sac::new(SacConfig { threads: 1, cuda: false, ..SacConfig::default() })?;
    let w = agent::policy_weights(&sac.cfg.net, &sac.actor, 1);
    let (signer, trust) = bench_signer("bench");
    let msg = signer.message(&w)?;
    let mut parts = Vec::new();
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        let m = wire::decode_weights(&msg)?;
        let t1 = Instant::now();
        trust.verify("bench", &m).map_err(|e| anyhow::anyhow!("bench weights: {e}"))?;
        let t2 = Instant::now();
        let pw = PolicyWeights::from_bytes(m.safetensors, "bench", Some(&sac.cfg.net))?;
        let t3 = Instant::now();
        let p = Policy::from_weights(&pw, "bench")?;
        let t4 = Instant::now();
        std::hint::black_box(p);
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        parts.push(ApplyTimes {
            total: ms(t0, t4),
            decode: ms(t0, t1),
            verify: ms(t1, t2),
            validate: ms(t2, t3),
            load: ms(t3, t4),
            bytes: msg.len(),
        });
    }
    parts.sort_by(|a, b| a.total.total_cmp(&b.total));
    let verify = {
        let mut v: Vec<f64> = parts.iter().map(|p| p.verify).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mid = parts.swap_remove(parts.len() / 2);
    Ok(ApplyTimes { verify, ..mid })
}

/// Median time from publishing a full actor's weights to all `subscribers` having loaded them.
/// Median and 90th percentile of a frame's latency to a same-host subscriber, ms, and the
/// message size.
pub fn frame_publish_latency_ms(frames: usize) -> anyhow::Result<(f64, f64, usize)> {
    let prefix = "bench-frames";
    let ep = bus::free_loopback_endpoint()?;
    let camera = Bus::open(&BusConfig { prefix: prefix.into(), listen: vec![ep.clone()], ..BusConfig::default() })?;
    let viewer = Bus::open(&BusConfig { prefix: prefix.into(), connect: vec![ep], ..BusConfig::default() })?;
    let key = keys::image(prefix, "camera");
    let got: Arc<Mutex<Vec<(u64, Instant)>>> = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    let _sub = viewer.subscribe(&key, bus::counter(), move |_, m| {
        if let Message::Image(f) = m {
            g.lock().expect("lock").push((f.frame, Instant::now()));
        }
    })?;
    let publisher = camera.stream_publisher(&key)?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while !publisher.has_subscribers() {
        anyhow::ensure!(Instant::now() < deadline, "no subscriber matched the frame publisher in 10 s");
        std::thread::sleep(Duration::from_millis(10));
    }
    let (w, h) = (512usize, 384usize);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let image: Vec<u16> = (0..w * h).map(|_| rng.gen()).collect();
    let (mut times, mut bytes) = (Vec::new(), 0);
    // The first frames open the links' buffers; they are not counted.
    let warmup = 10;
    for k in 0..(frames + warmup) as u64 {
        let t0 = Instant::now();
        let m = wire::ImageFrame {
            node: "camera".into(),
            frame: k,
            camera_stamp_ns: k,
            host_stamp_ns: k,
            width: w as u32,
            height: h as u32,
            bits: 16,
            exposure_us: 1000.0,
            gain_db: 0.0,
            meta: wire::FrameMeta::Commanded,
            policy_version: Some(1),
            collecting: false,
            pixels: wire::mono_pixels(&image, 16),
        };
        let msg = wire::encode(&Message::Image(m))?;
        bytes = msg.len();
        publisher.put_bytes(msg)?;
        let end = t0 + Duration::from_secs(5);
        let at = loop {
            if let Some(&(_, t)) = got.lock().expect("lock").iter().find(|(f, _)| *f == k) {
                break Some(t);
            }
            if Instant::now() > end {
                break None;
            }
            std::thread::yield_now();
        };
        let at = at.ok_or_else(|| anyhow::anyhow!("frame {k} never reached the subscriber"))?;
        if k >= warmup as u64 {
            times.push((at - t0).as_secs_f64() * 1e3);
        }
        // About 30 frames a second, as a camera sends them.
        std::thread::sleep(Duration::from_millis(30));
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], times[times.len() * 9 / 10], bytes))
}

pub fn weights_broadcast_ms(subscribers: usize, reps: usize) -> anyhow::Result<(f64, usize)> {
    let prefix = "bench-weights";
    let ep = bus::free_loopback_endpoint()?;
    let learner = Bus::open(&BusConfig { prefix: prefix.into(), listen: vec![ep.clone()], ..BusConfig::default() })?;
    let key = keys::weights(prefix);
    let sac = Sac::new(SacConfig { threads: 1, cuda: false, ..SacConfig::default() })?;
    let net = sac.cfg.net.clone();
    let applied: Arc<Mutex<Vec<(u64, Instant)>>> = Arc::new(Mutex::new(Vec::new()));
    let mut sessions = Vec::new();
    let mut subs = Vec::new();
    for _ in 0..subscribers {
        let s = Bus::open(&BusConfig { prefix: prefix.into(), connect: vec![ep.clone()], ..BusConfig::default() })?;
        let (applied, net) = (applied.clone(), net.clone());
        let trust = bench_signer(prefix).1;
        let sub = s.subscribe_bytes(&key, move |_, bytes| {
            let Ok(w) = wire::decode_weights(bytes) else { return };
            if trust.verify(prefix, &w).is_err() {
                return;
            }
            let Ok(pw) = PolicyWeights::from_message(w.version, w.checksum, w.safetensors, "bench", Some(&net)) else {
                return;
            };
            if Policy::from_weights(&pw, "bench").is_ok() {
                applied.lock().expect("lock").push((w.version, Instant::now()));
            }
        })?;
        sessions.push(s);
        subs.push(sub);
    }
    let publisher = learner.publisher(&key)?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while !publisher.has_subscribers() {
        anyhow::ensure!(Instant::now() < deadline, "no subscriber matched the weights publisher in 10 s");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    let mut times = Vec::new();
    let mut bytes_len = 0;
    let signer = bench_signer(prefix).0;
    for v in 1..=(reps as u64 + 1) {
        let w = agent::policy_weights(&net, &sac.actor, v);
        let msg = signer.message(&w)?;
        bytes_len = msg.len();
        let t0 = Instant::now();
        publisher.put_bytes(msg)?;
        let end = Instant::now() + Duration::from_secs(10);
        let last = loop {
            {
                let a = applied.lock().expect("lock");
                let got: Vec<Instant> = a.iter().filter(|(ver, _)| *ver == v).map(|(_, t)| *t).collect();
                if got.len() == subscribers {
                    break got.into_iter().max().expect("non-empty");
                }
            }
            anyhow::ensure!(
                Instant::now() < end,
                "weights version {v} did not reach all {subscribers} subscribers in 10 s"
            );
            std::thread::sleep(Duration::from_micros(200));
        };
        // The first broadcast opens the links' buffers; it is not counted.
        if v > 1 {
            times.push((last - t0).as_secs_f64() * 1e3);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], bytes_len))
}

/// Frames per second of the sequential loop (one process) and of a learner with 2 actor
/// processes, both at the paper's settings, each measured over `seconds` once updates run.
pub fn train_figures(seq: &Path, seconds: f64, out: &Path) -> anyhow::Result<serde_json::Value> {
    use agent::trainer::{TrainConfig, Trainer};
    use sim::env::SequenceData;
    let warmup = 1000;
    let mut cfg = TrainConfig { warmup, updates: u64::MAX, ..TrainConfig::default() };
    cfg.sac.cuda = false;
    cfg.sac.threads = 2;
    cfg.env.reward = sim::reward::RewardConfig::with_kind(sim::reward::RewardKind::Stat);
    cfg.replay.capacity = 20_000;
    eprintln!("bench train: sequential loop for {seconds:.0} s after a warm-up of {warmup} steps");
    let data =
        Arc::new(SequenceData::load(seq, (256, 192), None).with_context(|| format!("loading {}", seq.display()))?);
    let mut t = Trainer::new(&[data], cfg.clone())?;
    tch::set_num_threads(2);
    while t.replay.inserted() < warmup {
        t.step()?;
    }
    // Steady state from the first update on.
    while t.sac.updates == 0 {
        t.step()?;
    }
    let (s0, t0) = (t.steps, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds {
        t.step()?;
    }
    let sequential = (t.steps - s0) as f64 / t0.elapsed().as_secs_f64();
    let seq_updates = t.sac.updates;
    drop(t);

    eprintln!("bench train: learner + 2 actor processes for {seconds:.0} s after their warm-up");
    std::fs::create_dir_all(out)?;
    let file = out.join("bench-train.toml");
    std::fs::write(
        &file,
        format!(
            "[bus]\nprefix = \"bench-train\"\n[train]\nwarmup = {warmup}\nupdates = 100000000\n\
             [train.sac]\nthreads = 2\ncuda = false\n[train.replay]\ncapacity = 20000\n\
             [train.env.reward]\nkind = \"stat\"\n[actors]\ncount = 2\nenvs = 1\nseq = [\"{}\"]\n",
            seq.display()
        ),
    )?;
    let rate = watch_launch(file, out, seconds)?;
    let (distributed, lag) = (rate.frames_per_s, rate.lag);
    // The reference's loop at the same settings, from its figures measured on this machine
    // (shared/MISSION.md): one stat env step plus a 50th of one SAC update per frame.
    let reference = 1000.0 / (REFERENCE_ENV_STEP_STAT_MS + REFERENCE_SAC_UPDATE_MS / 50.0);
    Ok(json!({
        "train_frames_per_s": distributed,
        "train_updates_per_s": rate.updates_per_s,
        "train_policy_lag_updates": if lag.is_empty() { serde_json::Value::Null } else { json!(lag.iter().sum::<f64>() / lag.len() as f64) },
        "train_sequential_frames_per_s": sequential,
        "train_sequential_updates": seq_updates,
        "train_reference_frames_per_s": reference,
        "train_reference_source": "1000 / (reference env step 1.51 ms + SAC update 803 ms / 50), measured on this machine (shared/MISSION.md)",
        "train_speedup_vs_reference": distributed / reference,
        "train_speedup_vs_sequential": distributed / sequential,
        "train_settings": "paper net and batch 256, 256 samples per 50 inserted, stat reward, f32, learner 2 threads, 2 actors x 1 env on 1 thread each, this machine's cores shared",
        "train_seconds": seconds,
    }))
}

/// The camera node's per-frame control step (a 512x384 frame to an exposure command, the
/// paper-size policy on its fast path, one thread), median ms; and the time the control loop
/// is paused by a policy swap (taking the validated policy and putting it in place), median ms.
pub fn camera_figures(iters: usize, kernel: policy::fast::Kernel) -> anyhow::Result<(f64, f64)> {
    use policy::swap::{Accept, Swap};
    tch::set_num_threads(1);
    let sac = Sac::new(SacConfig { threads: 1, cuda: false, ..SacConfig::default() })?;
    let w = agent::policy_weights(&sac.cfg.net, &sac.actor, 1);
    let mut policy = policy::PolicyController::fast_with(&w, "bench", kernel)?;
    let times = control_step_times(&mut policy, iters)?;
    let step_ms = times[times.len() / 2];
    // Swaps: a validated policy waits in the slot; the loop takes it and puts it in place.
    let (signer, trust) = bench_signer("bench");
    let accept = Accept { prefix: "bench".into(), trust: Some(trust), net: Some(sac.cfg.net.clone()) };
    let swap = Swap::new(Box::new(policy::PolicyController::fast), accept);
    let mut pauses = Vec::new();
    let mut current = Some(policy);
    for v in 2..40u64 {
        let w = agent::policy_weights(&sac.cfg.net, &sac.actor, v);
        swap.take(&signer.message(&w)?).map_err(|e| anyhow::anyhow!("bench weights: {e}"))?;
        let t = Instant::now();
        let new = swap.take_ready().context("a ready policy")?;
        let old = current.replace(new);
        pauses.push(t.elapsed().as_secs_f64() * 1e3);
        drop(old);
    }
    pauses.sort_by(f64::total_cmp);
    Ok((step_ms, pauses[pauses.len() / 2]))
}

/// The control step's per-call times (ms), sorted: 512x384 16-bit frames in turn through the
/// 84x84 stack, `policy` and the allocation, `iters` of them after a tenth as many untimed.
pub fn control_step_times(policy: &mut policy::PolicyController, iters: usize) -> anyhow::Result<Vec<f64>> {
    use policy::step::ControlStep;
    let mut step = ControlStep::new(imaging::control::Allocation::default(), None, 84, 4);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let frames: Vec<imaging::Image<u16>> = (0..8)
        .map(|_| imaging::Image::from_vec(512, 384, (0..512 * 384).map(|_| rng.gen_range(5000..60000)).collect()))
        .collect::<imaging::Result<_>>()?;
    let mut e = imaging::Exposure(5000.0);
    let mut times = Vec::with_capacity(iters);
    for k in 0..iters + iters / 10 {
        let t = Instant::now();
        let out = step.step(&frames[k % frames.len()], e, Some(&mut *policy))?;
        let dt = t.elapsed().as_secs_f64() * 1e3;
        e = imaging::Exposure(out.time_us * 10f64.powf(out.gain_db / 20.0));
        if k >= iters / 10 {
            times.push(dt);
        }
    }
    times.sort_by(f64::total_cmp);
    Ok(times)
}

/// The agents' own training configurations (`configs/train/drl-*.toml`, what
/// `scripts/train_agents.sh` runs), each launched as it ships (a learner and its actor
/// processes over Zenoh) and measured over `seconds` once updates run: environment frames and
/// SAC updates per second, per reward. A training sequence of a config that is missing here
/// (the demo generates `data/synthetic/`) is generated short (60 brackets, seed 1) in `out`:
/// the per-frame cost does not depend on the sequence's length.
pub fn shipped_figures(configs: &[std::path::PathBuf], seconds: f64, out: &Path) -> anyhow::Result<serde_json::Value> {
    use node::cluster::ClusterConfig;
    use scenes::synthetic::{generate, GeneratorConfig, SceneKind};
    let mut rows = serde_json::Map::new();
    for file in configs {
        let name = file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let mut cfg = ClusterConfig::read(file).with_context(|| format!("bench train: {}", file.display()))?;
        for s in &mut cfg.actors.seq {
            if s.join("cam0.txt").is_file() {
                continue;
            }
            let scene = s.file_name().and_then(|n| SceneKind::parse(&n.to_string_lossy()).ok()).with_context(|| {
                format!("{}: training sequence {} is missing and is no generated scene", file.display(), s.display())
            })?;
            let dir = out.join("seq").join(scene.name());
            if !dir.join("cam0.txt").is_file() {
                eprintln!("bench train: generating a short {} (60 brackets) for {name}", scene.name());
                generate(&GeneratorConfig::new(scene, 60, 1), &dir, &|| {})?;
            }
            *s = dir;
        }
        let reward = cfg.train.env.reward.kind;
        let precision = agent::cpu::resolve(cfg.train.sac.precision, cfg.train.sac.cuda && tch::Cuda::is_available());
        // As shipped, but on a bus of its own and without an update budget.
        cfg.bus.prefix = format!("bench-{name}");
        cfg.bus.listen = vec![bus::LOOPBACK_ANY.into()];
        cfg.train.updates = 100_000_000;
        let run = out.join(&name);
        std::fs::create_dir_all(&run)?;
        let launch_file = run.join("launch.toml");
        std::fs::write(&launch_file, toml::to_string(&cfg).context("the launch file as TOML")?)?;
        eprintln!(
            "bench train: {name} ({} reward, {} actors x {} envs) for {seconds:.0} s after its warm-up of {} frames",
            reward.name(),
            cfg.actors.count,
            cfg.actors.envs,
            cfg.train.warmup
        );
        let rate = watch_launch(launch_file, &run, seconds).with_context(|| format!("bench train: {name}"))?;
        let net = &cfg.train.sac.net;
        // Keyed by reward; a second configuration of the same reward by its file's name.
        let key = if rows.contains_key(reward.name()) { name.clone() } else { reward.name().to_string() };
        rows.insert(
            key,
            json!({
                "config": file.display().to_string(),
                "frames_per_s": rate.frames_per_s,
                "updates_per_s": rate.updates_per_s,
                "samples_per_insert": rate.updates_per_s * cfg.train.sac.batch as f64 / rate.frames_per_s.max(1e-9),
                "start_to_first_update_s": rate.start_s,
                "net": format!("{} px, channels {:?}, hidden {}", net.input, net.channels, net.hidden),
                "batch": cfg.train.sac.batch,
                "learner_threads": cfg.train.sac.threads,
                "precision": precision.name(),
                "actors": cfg.actors.count,
                "envs_per_actor": cfg.actors.envs,
            }),
        );
    }
    Ok(serde_json::Value::Object(rows))
}

/// What a launched cluster sustained once its learner updated.
struct LaunchRate {
    /// Frames inserted into the learner's replay per second.
    frames_per_s: f64,
    updates_per_s: f64,
    /// From the launch to the learner's second update.
    start_s: f64,
    /// The learner's policy lag per actor, updates.
    lag: Vec<f64>,
}

/// Runs `file` with the launcher (its logs in `out/cluster/logs`) until the learner updates,
/// watches its counters for `seconds`, and stops it. A cluster that does not start updating
/// within 300 s is an error carrying the last lines of the learner's and an actor's logs (the
/// logs may be in a temporary folder that goes with the caller).
fn watch_launch(file: std::path::PathBuf, out: &Path, seconds: f64) -> anyhow::Result<LaunchRate> {
    let stop = Arc::new(AtomicBool::new(false));
    let status = Arc::new(Mutex::new(launcher::LaunchStatus::default()));
    let logs = out.join("cluster/logs");
    let opts = launcher::LaunchOptions {
        file,
        out: out.join("cluster"),
        budget_updates: None,
        budget_minutes: Some(10.0),
        progress: false,
        resumed_at: None,
    };
    let (st, sp) = (status.clone(), stop.clone());
    let started = Instant::now();
    let h = std::thread::spawn(move || launcher::launch(&opts, sp, st));
    let learner = |k: &str| status.lock().ok()?.metrics.get("learner")?.values.get(k).copied();
    let deadline = Instant::now() + Duration::from_secs(300);
    while learner("updates").unwrap_or(0.0) < 2.0 {
        if Instant::now() >= deadline || h.is_finished() {
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            let why = h.join().map_err(|_| anyhow::anyhow!("launcher thread panicked"))?.err();
            let mut tails = String::new();
            for node in ["learner", "actor-0"] {
                if let Ok(text) = std::fs::read_to_string(logs.join(format!("{node}.log"))) {
                    let lines: Vec<&str> = text.lines().collect();
                    tails += &format!("\n{node}.log:\n  {}", lines[lines.len().saturating_sub(4)..].join("\n  "));
                }
            }
            anyhow::bail!(
                "the cluster did not start updating{}{tails}",
                why.map_or(String::new(), |e| format!(": {e:#}"))
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let start_s = started.elapsed().as_secs_f64();
    let (i0, u0, t0) = (learner("inserted").unwrap_or(0.0), learner("updates").unwrap_or(0.0), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let (i1, u1, dt) =
        (learner("inserted").unwrap_or(0.0), learner("updates").unwrap_or(0.0), t0.elapsed().as_secs_f64());
    let lag: Vec<f64> = status
        .lock()
        .map(|s| {
            s.metrics.get("learner").map_or(Vec::new(), |m| {
                m.values.iter().filter(|(k, _)| k.starts_with("lag.")).map(|(_, v)| *v).collect()
            })
        })
        .unwrap_or_default();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    h.join().map_err(|_| anyhow::anyhow!("launcher thread panicked"))??;
    Ok(LaunchRate { frames_per_s: (i1 - i0) / dt, updates_per_s: (u1 - u0) / dt, start_s, lag })
}
