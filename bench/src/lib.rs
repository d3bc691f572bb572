//! `expo bench`: timings of the hot paths on one core, printed as one JSON object. Later work
//! adds its figures here; each is the median of many timed repetitions after a warm-up.
//!
//! - `synth_ms`: one 256x192 frame synthesised to a new exposure and resized to 84x84;
//! - `env_step_{stat,feat,pose}_ms`: one environment step (render, stack, reward);
//!   `feat_reward_ms` the feature reward's parts (ORB, matching, RANSAC) on its frames;
//! - `<name>_ms` for every controller of `imaging::registry::REGISTRY` that takes no argument
//!   (`builtin_ms`, `shim_ms`, `zhang_ms`, ...): one controller decision on a 256x192 frame;
//!   `zhang24_ms` one bracket decision of Zhang 2024 (40 candidates from a 5-image bracket);
//!   `kim_ms` one decision of Kim 2020 (10 synthesised images, a GP fitted to each new one);
//! - `vo_eval_ms_per_frame_512x384`: one frame of `expo eval` with the keyframe VO at 512x384
//!   (render, measures, ORB, tracking), and `vo_eval_600_frames_512x384_s` for a 600-frame run;
//! - `orbslam3_cell_s`: one 300-frame cell of the ORB-SLAM3 table (render, save, one judge run at
//!   the default pace), with what it tracked in `orbslam3_cell`;
//! - the agent's figures (replay bytes, SAC update, actor forward) and the bus's
//!   (`learner_ingest_per_s`, `weights_broadcast_ms`; see `nodes`);
//! - the loop back from the robot: bytes per bracket, the paced upload's throughput, the control
//!   step's p99 idle and during an upload (`upload`).
//! - `expo bench cluster` (`cluster`): the bus across hosts of a `launcher::netbed` bed.
//!
//! Above every library it times and `launcher`; the `expo` command line only dispatches here.

pub mod cluster;
pub mod nodes;
pub mod upload;

use clap::Args;

/// The weight scale of a trained actor relative to a fresh one (as `tests/agent.rs` uses).
const TRAINED_SCALE: f32 = 2.6;
use imaging::control::Observation;
use imaging::synth::{synthesize_into, Renderer};
use imaging::{Exposure, Image};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use scenes::synthetic::{render_bracket, GeneratorConfig, SceneCache, SceneKind};
use serde_json::json;
use sim::env::{Augment, Env, EnvConfig, SequenceData};
use sim::reward::{RewardConfig, RewardKind};
use std::sync::Arc;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// `train`: only the end-to-end training figure (minutes; see nodes.rs). `cluster`: the
    /// transport across separate hosts through a router (network namespaces; needs root; see
    /// cluster.rs). `upload`: only the robot's upload figures (upload.rs).
    pub what: Option<String>,
    /// With `train`: seconds each of the two loops is measured; with `cluster`: seconds of
    /// ingest (at most 30).
    #[arg(long, default_value_t = 40.0)]
    pub seconds: f64,
    /// Print JSON only (the default output is JSON too, with a short note on stderr).
    #[arg(long)]
    pub json: bool,
    /// Timed repetitions per figure.
    #[arg(long, default_value_t = 2000)]
    pub iters: usize,
    /// Sequence for the environment and controller figures (default: a generated corridor).
    #[arg(long)]
    pub seq: Option<std::path::PathBuf>,
    /// With `train`: training configurations to run as they ship, one after another (repeatable;
    /// default configs/train/drl-{stat,feat,pose}.toml, the shipped agents').
    #[arg(long)]
    pub config: Vec<std::path::PathBuf>,
}

/// The shipped agents' training configurations (`scripts/train_agents.sh`).
pub fn shipped_train_configs() -> Vec<std::path::PathBuf> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train");
    let dir = std::fs::canonicalize(&dir).unwrap_or(dir);
    ["stat", "feat", "pose"].iter().map(|r| dir.join(format!("drl-{r}.toml"))).collect()
}

/// Steps of each episode the environment figures leave untimed (the controller settles).
const ENV_WARMUP_STEPS: usize = 10;

/// Median, 90th percentile and mean of per-repetition times, in ms.
fn time_ms(iters: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..iters / 10 + 1 {
        f();
    }
    let mut t: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    let mean = t.iter().sum::<f64>() / t.len() as f64;
    (t[t.len() / 2], t[t.len() * 9 / 10], mean)
}

pub fn figures(iters: usize, seq: Option<&std::path::Path>) -> anyhow::Result<serde_json::Value> {
    imaging::image::opencv_single_threaded()?;
    let cfg = GeneratorConfig::new(SceneKind::Corridor, 2, 7);
    let bracket = render_bracket(&cfg, &SceneCache::new(&cfg), 0);
    let lut = cfg.response.lut();
    let seed = &bracket.images[2];
    let (e0, e1) = (Exposure(cfg.bracket_us[2]), Exposure(3100.0));
    let mut renderer = Renderer::default();
    let mut small = Image::<f32>::new(84, 84);
    let mut err = None;
    let (synth_ms, synth_p90, synth_mean) = time_ms(iters, || {
        if let Err(e) = renderer.render(&lut, seed, e0, e1, (false, false), &mut small) {
            err = Some(e);
        }
    });
    if let Some(e) = err {
        return Err(e.into());
    }
    let mut full = Image::<u16>::new(seed.width, seed.height);
    let (synth_only, _, _) = time_ms(iters, || synthesize_into(&lut, seed, e0, e1, &mut full));

    // Environment steps and controllers on a generated corridor sequence.
    let dir = tempfile::tempdir()?;
    let seq_dir = match seq {
        Some(s) => s.to_path_buf(),
        None => {
            let gen = GeneratorConfig::new(SceneKind::Corridor, 40, 7);
            scenes::synthetic::generate(&gen, dir.path(), &|| {})?;
            dir.path().to_path_buf()
        }
    };
    let data = Arc::new(SequenceData::load(&seq_dir, (256, 192), None)?);
    // Driven as a controller drives it (Built-in), and timed only after a warm-up of each
    // episode: random actions wander into black or white frames, where ORB and matching are
    // cheap, and would flatter the feature and pose rewards.
    let env_ms = |kind: RewardKind, iters: usize| -> anyhow::Result<f64> {
        let cfg = EnvConfig { augment: Augment::none(), reward: RewardConfig::with_kind(kind), ..EnvConfig::default() };
        let mut env = Env::new(data.clone(), cfg, 1)?;
        env.reset()?;
        let mut driver = imaging::registry::classical("builtin", &data.response)?;
        let mut since_reset = 0usize;
        let mut times = Vec::with_capacity(iters);
        while times.len() < iters {
            let e = driver.next_exposure(
                &Observation { frame: env.frame_image(), stack: env.state(), bracket: None },
                env.exposure(),
            );
            let t = Instant::now();
            let r = env.step_to(e)?;
            let dt = t.elapsed().as_secs_f64() * 1e3;
            since_reset += 1;
            if since_reset > ENV_WARMUP_STEPS {
                times.push(dt);
            }
            if r.done {
                env.reset()?;
                driver.reset();
                since_reset = 0;
            }
        }
        times.sort_by(f64::total_cmp);
        Ok(times[times.len() / 2])
    };
    let env_step_stat_ms = env_ms(RewardKind::Stat, iters)?;
    let env_step_feat_ms = env_ms(RewardKind::Feat, (iters / 4).max(20))?;
    let env_step_pose_ms = if data.poses.is_some() && data.intrinsics.is_some() {
        Some(env_ms(RewardKind::Pose, (iters / 4).max(20))?)
    } else {
        None
    };
    let feat = feat_reward_parts(&data, iters)?;
    let mut env = Env::new(data.clone(), EnvConfig { augment: Augment::none(), ..EnvConfig::default() }, 1)?;
    env.reset()?;
    env.step(0.0)?;
    let frame = env.frame_image().clone();
    let stack = env.state().to_vec();
    let bracket = env.bracket().clone();
    let controller_ms = |spec: &str, iters: usize| -> anyhow::Result<f64> {
        let mut c = imaging::registry::classical(spec, &data.response)?;
        let obs = Observation { frame: &frame, stack: &stack, bracket: Some(&bracket) };
        let e = env.exposure();
        Ok(time_ms(iters, || {
            std::hint::black_box(c.next_exposure(&obs, e));
        })
        .0)
    };
    // Every registered controller that takes no argument, `<name>_ms`; Built-in, the cheapest,
    // with the most repetitions. Zhang 2024 is timed below, at its worst case.
    let mut per_controller = serde_json::Map::new();
    for r in imaging::registry::REGISTRY.iter().filter(|r| r.arg.is_none() && r.name != "zhang24") {
        let reps = if r.name == "builtin" { iters } else { (iters / 20).max(20) };
        per_controller.insert(format!("{}_ms", r.name), json!(controller_ms(r.name, reps)?));
    }
    // Every decision a bracket decision (the worst case; between brackets it is Built-in's cost).
    let zhang24_ms = {
        use imaging::control::Controller as _;
        let mut c = imaging::zhang24::Zhang24::new(&data.response);
        c.period = 1;
        let obs = Observation { frame: &frame, stack: &stack, bracket: Some(&bracket) };
        let e = env.exposure();
        time_ms((iters / 20).max(20), || {
            std::hint::black_box(c.next_exposure(&obs, e));
        })
        .0
    };
    // The table's judge: a whole evaluation (render, the stat reward's feature measure, the VO's
    // own ORB and tracking) at 512x384, the paper's working size; the same frames upsampled.
    let vo_ms = {
        let big = Arc::new(SequenceData::load(&seq_dir, (512, 384), None)?);
        let mut c = imaging::registry::classical("builtin", &big.response)?;
        let cfg = sim::eval::EvalConfig { reward: RewardKind::Stat, ..Default::default() };
        sim::eval::evaluate(&big, c.as_mut(), &cfg)?;
        let t = Instant::now();
        let run = sim::eval::evaluate(&big, c.as_mut(), &cfg)?;
        t.elapsed().as_secs_f64() * 1e3 / run.records.len().max(1) as f64
    };
    let orbslam3 = orbslam3_cell()?;
    let agent = agent_figures(iters)?;
    // Zhang 2024's figure is its worst case, a bracket decision every frame (with its period of
    // 15 a decision is mostly the online control in between).
    per_controller.insert("zhang24_ms".into(), json!(zhang24_ms));
    let mut out = json!({
        "orbslam3_cell_s": orbslam3.as_ref().map(|o| o.0),
        "orbslam3_cell": orbslam3.as_ref().map(|o| o.1.clone()),
        "vo_eval_ms_per_frame_512x384": vo_ms,
        "vo_eval_600_frames_512x384_s": vo_ms * 600.0 / 1e3,
        "env_step_stat_ms": env_step_stat_ms,
        "env_step_feat_ms": env_step_feat_ms,
        "env_step_pose_ms": env_step_pose_ms,
        "feat_reward_ms": feat,
        "synth_ms": synth_ms,
        "synth_ms_p90": synth_p90,
        "synth_ms_mean": synth_mean,
        "synth_full_only_ms": synth_only,
        "synth_input": format!("{}x{} u16 -> {}x{} f32, one thread", seed.width, seed.height, small.width, small.height),
        "iters": iters,
        "env_sequence": seq_dir.display().to_string(),
    });
    if let Some(o) = out.as_object_mut() {
        o.extend(per_controller);
        if let serde_json::Value::Object(a) = agent {
            o.extend(a);
        }
    }
    // Twice the replay's capacity, so eviction and retirement are timed too.
    let ingest = crate::nodes::ingest_per_s(2 * agent::replay::ReplayConfig::default().capacity)?;
    let (broadcast, bytes) = crate::nodes::weights_broadcast_ms(4, 10)?;
    let apply = crate::nodes::weights_apply_ms(10)?;
    let (frame_median, frame_p90, frame_bytes) = crate::nodes::frame_publish_latency_ms(100)?;
    let best = policy::fast::Kernel::from_env().map_err(|e| anyhow::anyhow!(e))?;
    let (control_step, swap_pause) = crate::nodes::camera_figures(iters.min(1000), best)?;
    let avx2 = policy::fast::Kernel::Avx2;
    let control_avx2 = match avx2.available() {
        true => Some(crate::nodes::camera_figures(iters.min(1000), avx2)?.0),
        false => None,
    };
    if let Some(o) = out.as_object_mut() {
        o.insert("learner_ingest_per_s".into(), json!(ingest));
        o.insert("weights_broadcast_ms".into(), json!(broadcast));
        o.insert("weights_broadcast_bytes".into(), json!(bytes));
        o.insert("weights_broadcast_subscribers".into(), json!(4));
        o.insert("weights_apply_ms".into(), json!(apply.total));
        o.insert("weights_verify_ms".into(), json!(apply.verify));
        o.insert("weights_verify_bytes".into(), json!(apply.bytes));
        o.insert("control_step_ms".into(), json!(control_step));
        o.insert("control_step_kernel".into(), json!(best.name()));
        o.insert("control_step_avx2_ms".into(), json!(control_avx2));
        o.insert(
            "control_step_avx2_kernel".into(),
            json!(if avx2.available() { avx2.name() } else { "unavailable on this CPU" }),
        );
        o.insert(
            "control_step_input".into(),
            json!("512x384 u16 -> 84x84 stack -> policy (fast path, the *_kernel named) -> allocation, one thread"),
        );
        o.insert("swap_pause_ms".into(), json!(swap_pause));
        if let serde_json::Value::Object(u) = crate::upload::figures(iters.min(1000))? {
            o.extend(u);
        }
        o.insert("frame_publish_latency_ms".into(), json!(frame_median));
        o.insert("frame_publish_latency_ms_p90".into(), json!(frame_p90));
        o.insert("frame_publish_bytes".into(), json!(frame_bytes));
        o.insert(
            "frame_publish_input".into(),
            json!("512x384 Mono16 frame -> wire ImageFrame -> Zenoh put -> subscriber on the same host (loopback TCP, no shared memory), decoded and validated"),
        );
        o.insert(
            "weights_apply_parts_ms".into(),
            json!({"decode": apply.decode, "verify": apply.verify, "validate": apply.validate, "load": apply.load}),
        );
    }
    Ok(out)
}

/// What the feature reward's share of an environment step is made of, median ms each, on
/// consecutive frames a Built-in-driven episode renders at the working size: the 8-bit
/// conversion and ORB (500 features, OpenCV), the cross-checked match against the previous
/// frame's descriptors, and the homography RANSAC that counts inliers.
fn feat_reward_parts(data: &Arc<SequenceData>, iters: usize) -> anyhow::Result<serde_json::Value> {
    use vision::features::{homography_inliers, Features, Match, Matcher, Orb};
    let cfg = RewardConfig::with_kind(RewardKind::Feat);
    let mut env = Env::new(data.clone(), EnvConfig { augment: Augment::none(), ..EnvConfig::default() }, 1)?;
    env.reset()?;
    let mut driver = imaging::registry::classical("builtin", &data.response)?;
    let mut frames = Vec::new();
    for k in 0..(ENV_WARMUP_STEPS + 24) {
        let e = driver.next_exposure(
            &Observation { frame: env.frame_image(), stack: env.state(), bracket: None },
            env.exposure(),
        );
        if env.step_to(e)?.done {
            break;
        }
        if k >= ENV_WARMUP_STEPS {
            let mut u8img = Image::default();
            env.frame_image().to_u8_into(&mut u8img);
            frames.push(u8img);
        }
    }
    anyhow::ensure!(frames.len() >= 2, "the benchmark sequence is too short for the feature reward's figures");
    let mut orb = Orb::new(cfg.orb_features)?;
    let mut feats: Vec<Features> = Vec::new();
    for f in &frames {
        let mut out = Features::default();
        orb.detect(f, &mut out)?;
        feats.push(out);
    }
    let n = frames.len();
    let reps = (iters / 50).max(4);
    let (mut k, mut scratch) = (0usize, Features::default());
    let (detect, ..) = time_ms(reps * n, || {
        orb.detect(&frames[k % n], &mut scratch).ok();
        k += 1;
    });
    let mut matcher = Matcher::default();
    let mut matches: Vec<Match> = Vec::new();
    let mut k = 1usize;
    let (matching, ..) = time_ms(reps * n, || {
        let i = 1 + k % (n - 1);
        matcher.match_cross_checked(&feats[i].descriptors, &feats[i - 1].descriptors, &mut matches);
        k += 1;
    });
    let pairs: Vec<Vec<Match>> = (1..n)
        .map(|i| {
            let mut m = Vec::new();
            matcher.match_cross_checked(&feats[i].descriptors, &feats[i - 1].descriptors, &mut m);
            m
        })
        .collect();
    let mut k = 0usize;
    let (ransac, ..) = time_ms(reps * n, || {
        let i = k % (n - 1);
        std::hint::black_box(homography_inliers(&feats[i + 1], &feats[i], &pairs[i], cfg.ransac_px).ok());
        k += 1;
    });
    let mean = |v: Vec<usize>| v.iter().sum::<usize>() as f64 / v.len().max(1) as f64;
    Ok(json!({
        "orb_detect_ms": detect,
        "match_ms": matching,
        "ransac_ms": ransac,
        "features_per_frame": mean(feats.iter().map(|f| f.len()).collect()),
        "matches_per_pair": mean(pairs.iter().map(|m| m.len()).collect()),
        "frames": n,
        "size": format!("{}x{}", frames[0].width, frames[0].height),
    }))
}

/// A replay of `side`-pixel frames filled with 6 000 transitions in episodes of 500 steps (the
/// per-transition figures are the same at any capacity; 6 000 keeps the fill quick).
fn bench_replay(side: usize, rng: &mut ChaCha8Rng) -> anyhow::Result<agent::replay::ReplayBuffer> {
    use agent::replay::{ReplayBuffer, ReplayConfig};
    let mut replay = ReplayBuffer::new(ReplayConfig { capacity: 6_000, side, ..ReplayConfig::default() })?;
    let mut frame = vec![0f32; side * side];
    let mut cursor = None;
    for k in 0..6_000usize {
        for v in frame.iter_mut() {
            *v = rng.gen();
        }
        match cursor.as_mut() {
            Some(c) => replay.push(c, &frame, rng.gen_range(-1.0..1.0), rng.gen(), k % 500 == 499)?,
            None => cursor = Some(replay.start_episode(&frame)?),
        }
        if k % 500 == 499 {
            cursor = None;
        }
    }
    Ok(replay)
}

/// One SAC update (the batch drawn, and the update alone), median ms over `reps` after one
/// warm-up update (libtorch's kernels), for `cfg` on `replay`.
fn update_ms(
    cfg: agent::SacConfig,
    replay: &agent::replay::ReplayBuffer,
    reps: usize,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<(f64, f64)> {
    let mut sac = agent::Sac::new(cfg)?;
    let (mut total, mut only) = (Vec::new(), Vec::new());
    for _ in 0..reps + 1 {
        let t0 = Instant::now();
        let batch = replay.sample(sac.cfg.batch, rng, sac.device)?;
        let t1 = Instant::now();
        sac.update(&batch)?;
        total.push(t0.elapsed().as_secs_f64() * 1e3);
        only.push(t1.elapsed().as_secs_f64() * 1e3);
    }
    let (mut total, mut only) = (total.split_off(1), only.split_off(1));
    total.sort_by(f64::total_cmp);
    only.sort_by(f64::total_cmp);
    Ok((total[total.len() / 2], only[only.len() / 2]))
}

/// The network the shipped agents train (`configs/train/drl-*.toml`: 42 px, 16/32/32, 64
/// hidden, batch 64, one libtorch thread), beside the paper's.
pub fn shipped_sac(precision: agent::Precision) -> agent::SacConfig {
    agent::SacConfig {
        net: policy::NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 },
        batch: 64,
        threads: 1,
        precision,
        cuda: false,
        ..agent::SacConfig::default()
    }
}

/// Replay memory, SAC updates (float32 and bf16: the paper's network at batch 256 on 2
/// threads, and the shipped agents' as they train), and the actor's one-frame forward on 1
/// thread.
fn agent_figures(iters: usize) -> anyhow::Result<serde_json::Value> {
    use agent::replay::{Quant, ReplayBuffer, ReplayConfig};
    use agent::{Precision, Sac, SacConfig};
    let side = 84;
    let frame_len = side * side;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let replay = bench_replay(side, &mut rng)?;
    let u16_bytes = ReplayBuffer::new(ReplayConfig { capacity: 6_000, quant: Quant::U16, ..ReplayConfig::default() })?
        .bytes_per_transition();
    let naive_bytes = 2 * 4 * frame_len * 8;
    let reps = (iters / 400).clamp(3, 8);
    let paper = |precision| SacConfig { precision, threads: 2, cuda: false, ..SacConfig::default() };
    let (f32_ms, f32_only) = update_ms(paper(Precision::F32), &replay, reps, &mut rng)?;
    let (bf16_ms, bf16_only) = update_ms(paper(Precision::Bf16), &replay, reps, &mut rng)?;
    let small = bench_replay(42, &mut rng)?;
    let (shipped_ms, _) = update_ms(shipped_sac(Precision::F32), &small, reps * 4, &mut rng)?;
    let (shipped_bf16_ms, _) = update_ms(shipped_sac(Precision::Bf16), &small, reps * 4, &mut rng)?;
    let sac = Sac::new(SacConfig { threads: 1, cuda: false, ..SacConfig::default() })?;
    tch::set_num_threads(1);
    let weights = agent::policy_weights(&sac.cfg.net, &sac.actor, 1);
    let mut exact = agent::policy::Policy::from_weights(&weights, "bench")?;
    let stack: Vec<f32> = (0..4 * frame_len).map(|_| rng.gen()).collect();
    let stacks: Vec<Vec<f32>> =
        (0..20).map(|k| stack.iter().map(|v| (v + 0.05 * k as f32).fract()).collect()).collect();
    let timed = |f: &mut dyn FnMut(&[f32]) -> imaging::Result<f32>| -> anyhow::Result<f64> {
        let mut err = None;
        let (ms, _, _) = time_ms(iters.min(500), || {
            if let Err(e) = f(&stack) {
                err = Some(e);
            }
        });
        err.map_or(Ok(ms), |e| Err(e.into()))
    };
    let exact_ms = timed(&mut |s| exact.action(s))?;
    // Deviations at a trained weight scale (every weight x2.6, as the kernel test in
    // tests/agent.rs): a fresh actor's actions are so small that the kernels round to the same
    // float as libtorch, and a deviation of 0 would say nothing.
    let mut trained = agent::policy_weights(&sac.cfg.net, &sac.actor, 1);
    for (name, _, d) in &mut trained.tensors {
        if name.ends_with(".weight") {
            d.iter_mut().for_each(|v| *v *= TRAINED_SCALE);
        }
    }
    trained.checksum = policy::weights::checksum(&trained.tensors);
    let mut exact_trained = agent::policy::Policy::from_weights(&trained, "bench")?;
    let want: Vec<f32> = stacks.iter().map(|s| exact_trained.action(s)).collect::<imaging::Result<_>>()?;
    // The q16 wire form (`learner.weights_wire = "q16"`): the exact path on what a receiver
    // loads against the exact path on float32's, same stacks, trained scale.
    let (q16, q16_bytes) = trained.encode_q16()?;
    let mut exact_q16 = agent::policy::Policy::from_weights(&q16, "bench")?;
    let mut q16_deviation = 0f32;
    for (s, e) in stacks.iter().zip(&want) {
        q16_deviation = q16_deviation.max((exact_q16.action(s)? - e).abs());
    }
    let f32_bytes = trained.to_bytes()?.len();
    // Each kernel this CPU runs, against the exact path on the same stacks.
    let mut kernels = serde_json::Map::new();
    let mut deviation = 0f32;
    for k in policy::fast::Kernel::ALL {
        let id = k.name().replace('-', "_");
        if !k.available() {
            kernels.insert(format!("actor_forward_{id}_ms"), serde_json::Value::Null);
            kernels.insert(format!("actor_forward_{id}_kernel"), json!("unavailable on this CPU"));
            continue;
        }
        let mut p = policy::PolicyController::fast_with(&weights, "bench", k)?;
        kernels.insert(format!("actor_forward_{id}_ms"), json!(timed(&mut |s| p.action(s))?));
        kernels.insert(format!("actor_forward_{id}_kernel"), json!(p.describe()));
        let mut pt = policy::PolicyController::fast_with(&trained, "bench", k)?;
        for (s, e) in stacks.iter().zip(&want) {
            deviation = deviation.max((pt.action(s)? - e).abs());
        }
    }
    let best = policy::fast::Kernel::from_env().map_err(|e| anyhow::anyhow!(e))?;
    let mut fast = policy::PolicyController::fast_with(&weights, "bench", best)?;
    let fast_ms = timed(&mut |s| fast.action(s))?;
    // The first fully connected layer reads the weights of its non-zero inputs only: what share
    // that was on the timed stack (the figures above depend on it; all inputs non-zero would
    // read the whole 3.2 MB).
    let mut head = policy::fast::FastHead::new(&weights.tensors, best).map_err(|e| anyhow::anyhow!(e))?;
    head.forward(&stack, sac.cfg.net.input)
        .ok_or_else(|| anyhow::anyhow!("the bench stack does not fit its network"))?;
    let (nz, cols) = head.l1_nonzero();
    Ok(json!({
        "replay_bytes_per_transition": replay.bytes_per_transition(),
        "replay_bytes_per_transition_u16": u16_bytes,
        "replay_bytes_per_transition_naive_f64": naive_bytes,
        "sac_update_ms": f32_ms,
        "sac_update_only_ms": f32_only,
        "cpu": agent::cpu::model(),
        "cpu_native_bf16": agent::cpu::native_bf16(),
        "sac_update_bf16_ms": bf16_ms,
        "sac_update_bf16_only_ms": bf16_only,
        "sac_threads": 2,
        "sac_update_shipped_ms": shipped_ms,
        "sac_update_shipped_bf16_ms": shipped_bf16_ms,
        "sac_update_shipped_is": "the shipped agents' network and batch (42 px, 16/32/32, 64 hidden, batch 64, 1 thread); sac_update_* without it: the paper's (84 px, 32/64/64, 512, batch 256, 2 threads)",
        "actor_forward_ms": fast_ms,
        "actor_forward_kernel": fast.describe(),
        "actor_forward_exact_ms": exact_ms,
        "actor_l1_nonzero_fraction": nz as f64 / cols as f64,
        "actor_fast_max_action_deviation": deviation,
        "actor_fast_deviation_over": "every kernel this CPU runs, 20 stacks, paper-size actor at a trained weight scale (x2.6)",
        "weights_q16_max_action_deviation": q16_deviation,
        "weights_q16_bytes": q16_bytes.len(),
        "weights_f32_bytes": f32_bytes,
    }))
    .map(|mut v| {
        if let Some(o) = v.as_object_mut() {
            o.extend(kernels);
        }
        v
    })
}

/// One cell of the ORB-SLAM3 table: a 300-frame corridor run of Built-in saved and tracked once
/// at the default pace, with the shipped vocabulary. Seconds, and what it tracked. `None` (with
/// a warning) when ORB-SLAM3 or the vocabulary is missing.
fn orbslam3_cell() -> anyhow::Result<Option<(f64, serde_json::Value)>> {
    let vocab = evaluation::eval::default_vocabulary();
    let judge = match evaluation::judge::Orbslam3::new(&vocab, evaluation::judge::DEFAULT_PERIOD_MS, 1) {
        Ok(j) => j,
        Err(e) => {
            tracing::warn!("orbslam3_cell_s not measured: {e:#}");
            return Ok(None);
        }
    };
    let dir = tempfile::tempdir()?;
    let gen = GeneratorConfig::new(SceneKind::Corridor, 300, 2);
    scenes::synthetic::generate(&gen, &dir.path().join("seq"), &|| {})?;
    let data = Arc::new(SequenceData::load(&dir.path().join("seq"), (256, 192), None)?);
    let t = Instant::now();
    let mut c = imaging::registry::classical("builtin", &data.response)?;
    let cfg = sim::eval::EvalConfig { vo: false, keep_all_frames: true, ..Default::default() };
    let run = sim::eval::evaluate(&data, c.as_mut(), &cfg)?;
    let frames = dir.path().join("frames");
    evaluation::judge::save_frames(&frames, &run, data.intrinsics.as_ref())?;
    let score = evaluation::judge::judge_run(&judge, &frames, &run, &dir.path().join("seq"), 1)?.remove(0);
    Ok(Some((t.elapsed().as_secs_f64(), serde_json::to_value(&score)?)))
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    match a.what.as_deref() {
        None => {}
        Some("train") => {
            let dir = tempfile::tempdir()?;
            let seq = match &a.seq {
                Some(s) => s.clone(),
                None => {
                    let gen = GeneratorConfig::new(SceneKind::Corridor, 60, 7);
                    scenes::synthetic::generate(&gen, &dir.path().join("corridor"), &|| {})?;
                    dir.path().join("corridor")
                }
            };
            let configs = if a.config.is_empty() { shipped_train_configs() } else { a.config.clone() };
            let mut v = crate::nodes::train_figures(&seq, a.seconds, &dir.path().join("run"))?;
            let shipped = crate::nodes::shipped_figures(&configs, a.seconds, &dir.path().join("shipped"))?;
            if let Some(m) = v.as_object_mut() {
                m.insert("cpu".into(), json!(agent::cpu::model()));
                m.insert("cpu_native_bf16".into(), json!(agent::cpu::native_bf16()));
                m.insert("per_reward".into(), shipped);
            }
            println!("{}", serde_json::to_string_pretty(&v)?);
            return Ok(());
        }
        Some("cluster") => {
            let v = crate::cluster::figures(a.seconds.min(30.0))?;
            println!("{}", serde_json::to_string_pretty(&v)?);
            return Ok(());
        }
        Some("upload") => {
            let mut v = crate::upload::figures(a.iters.min(1000))?;
            if let Some(m) = v.as_object_mut() {
                m.insert("cpu".into(), json!(agent::cpu::model()));
            }
            println!("{}", serde_json::to_string_pretty(&v)?);
            return Ok(());
        }
        Some(other) => anyhow::bail!("expo bench {other}: the named benchmarks are `train`, `cluster` and `upload`"),
    }
    if !a.json {
        eprintln!("timing on one thread, median of {} repetitions (ms)", a.iters);
    }
    println!("{}", serde_json::to_string_pretty(&figures(a.iters, a.seq.as_deref())?)?);
    Ok(())
}
