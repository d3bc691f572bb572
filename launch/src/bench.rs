//! `expo bench`: timings of the hot paths on one core, printed as one JSON object. Later work
//! adds its figures here; each is the median of many timed repetitions after a warm-up.
//!
//! - `synth_ms`: one 256x192 frame synthesised to a new exposure and resized to 84x84;
//! - `env_step_{stat,feat,pose}_ms`: one environment step (render, stack, reward);
//! - `builtin_ms`, `shim_ms`, `zhang_ms`: one controller decision on a 256x192 frame;
//! - the agent's figures (replay bytes, SAC update, actor forward) and the bus's
//!   (`learner_ingest_per_s`, `weights_broadcast_ms`; see `bench_bus`).

use clap::Args;
use common::control::Observation;
use common::env::{Augment, Env, EnvConfig, SequenceData};
use common::reward::{RewardConfig, RewardKind};
use common::synth::{synthesize_into, Renderer};
use common::synthetic::{render_bracket, GeneratorConfig, SceneCache, SceneKind};
use common::{Exposure, Image};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::sync::Arc;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// `train`: only the end-to-end training figure (minutes; see bench_bus.rs).
    pub what: Option<String>,
    /// With `train`: seconds each of the two loops is measured.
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
}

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
    common::image::opencv_single_threaded()?;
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
            common::synthetic::generate(&gen, dir.path(), &|| {})?;
            dir.path().to_path_buf()
        }
    };
    let data = Arc::new(SequenceData::load(&seq_dir, (256, 192), None)?);
    let env_ms = |kind: RewardKind, iters: usize| -> anyhow::Result<f64> {
        let cfg = EnvConfig { augment: Augment::none(), reward: RewardConfig::with_kind(kind), ..EnvConfig::default() };
        let mut env = Env::new(data.clone(), cfg, 1)?;
        env.reset()?;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut times = Vec::with_capacity(iters);
        while times.len() < iters {
            let a: f64 = rng.gen_range(-1.0..1.0);
            let t = Instant::now();
            let r = env.step(a)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            if r.done {
                env.reset()?;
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
    let mut env = Env::new(data.clone(), EnvConfig { augment: Augment::none(), ..EnvConfig::default() }, 1)?;
    env.reset()?;
    env.step(0.0)?;
    let frame = env.frame_image().clone();
    let stack = env.state().to_vec();
    let controller_ms = |spec: &str, iters: usize| -> anyhow::Result<f64> {
        let mut c = common::control::classical(spec, &data.response)?;
        let obs = Observation { frame: &frame, stack: &stack };
        let e = env.exposure();
        Ok(time_ms(iters, || {
            std::hint::black_box(c.next_exposure(&obs, e));
        })
        .0)
    };
    let builtin_ms = controller_ms("builtin", iters)?;
    let shim_ms = controller_ms("shim", (iters / 10).max(20))?;
    let zhang_ms = controller_ms("zhang", (iters / 10).max(20))?;
    let agent = agent_figures(iters)?;
    let mut out = json!({
        "env_step_stat_ms": env_step_stat_ms,
        "env_step_feat_ms": env_step_feat_ms,
        "env_step_pose_ms": env_step_pose_ms,
        "builtin_ms": builtin_ms,
        "shim_ms": shim_ms,
        "zhang_ms": zhang_ms,
        "synth_ms": synth_ms,
        "synth_ms_p90": synth_p90,
        "synth_ms_mean": synth_mean,
        "synth_full_only_ms": synth_only,
        "synth_input": format!("{}x{} u16 -> {}x{} f32, one thread", seed.width, seed.height, small.width, small.height),
        "iters": iters,
        "env_sequence": seq_dir.display().to_string(),
    });
    if let (Some(o), serde_json::Value::Object(a)) = (out.as_object_mut(), agent) {
        o.extend(a);
    }
    let ingest = crate::bench_bus::ingest_per_s(40_000)?;
    let (broadcast, bytes) = crate::bench_bus::weights_broadcast_ms(4, 10)?;
    let (apply, apply_decode, apply_validate, apply_load) = crate::bench_bus::weights_apply_ms(10)?;
    let (control_step, swap_pause) = crate::bench_bus::camera_figures(iters.min(1000))?;
    if let Some(o) = out.as_object_mut() {
        o.insert("learner_ingest_per_s".into(), json!(ingest));
        o.insert("weights_broadcast_ms".into(), json!(broadcast));
        o.insert("weights_broadcast_bytes".into(), json!(bytes));
        o.insert("weights_broadcast_subscribers".into(), json!(4));
        o.insert("weights_apply_ms".into(), json!(apply));
        o.insert("control_step_ms".into(), json!(control_step));
        o.insert(
            "control_step_input".into(),
            json!("512x384 u16 -> 84x84 stack -> policy (fast path) -> allocation, one thread"),
        );
        o.insert("swap_pause_ms".into(), json!(swap_pause));
        o.insert(
            "weights_apply_parts_ms".into(),
            json!({"decode": apply_decode, "validate": apply_validate, "load": apply_load}),
        );
    }
    Ok(out)
}

/// Replay memory, SAC update (float32 and bf16, batch 256, paper sizes, 2 threads), and the
/// actor's one-frame forward on 1 thread.
fn agent_figures(iters: usize) -> anyhow::Result<serde_json::Value> {
    use common::agent::replay::{Quant, ReplayBuffer, ReplayConfig};
    use common::agent::{Precision, Sac, SacConfig};
    let side = 84;
    let frame_len = side * side;
    // A buffer filled with episodes of 500 steps; sized to 6 000 so the fill stays quick, and the
    // per-transition figure is the same at any capacity.
    let mut replay = ReplayBuffer::new(ReplayConfig { capacity: 6_000, ..ReplayConfig::default() })?;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut frame = vec![0f32; frame_len];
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
    let u16_bytes = ReplayBuffer::new(ReplayConfig { capacity: 6_000, quant: Quant::U16, ..ReplayConfig::default() })?
        .bytes_per_transition();
    let naive_bytes = 2 * 4 * frame_len * 8;
    let mut update_ms = |precision: Precision| -> anyhow::Result<(f64, f64)> {
        let mut sac = Sac::new(SacConfig { precision, threads: 2, cuda: false, ..SacConfig::default() })?;
        let reps = (iters / 400).clamp(3, 8);
        let (mut total, mut only) = (Vec::new(), Vec::new());
        for _ in 0..reps + 1 {
            let t0 = Instant::now();
            let batch = replay.sample(256, &mut rng, sac.device)?;
            let t1 = Instant::now();
            sac.update(&batch)?;
            total.push(t0.elapsed().as_secs_f64() * 1e3);
            only.push(t1.elapsed().as_secs_f64() * 1e3);
        }
        // The first update warms libtorch's kernels up; it is not counted.
        let (mut total, mut only) = (total.split_off(1), only.split_off(1));
        total.sort_by(f64::total_cmp);
        only.sort_by(f64::total_cmp);
        Ok((total[total.len() / 2], only[only.len() / 2]))
    };
    let (f32_ms, f32_only) = update_ms(Precision::F32)?;
    let (bf16_ms, bf16_only) = update_ms(Precision::Bf16)?;
    let sac = Sac::new(SacConfig { threads: 1, cuda: false, ..SacConfig::default() })?;
    tch::set_num_threads(1);
    let weights = common::agent::weights::PolicyWeights::from_params(&sac.cfg.net, &sac.actor, 1);
    let mut policy = common::agent::policy::Policy::from_weights(&weights, "bench")?;
    let stack: Vec<f32> = (0..4 * frame_len).map(|_| rng.gen()).collect();
    let forward = |policy: &mut common::agent::policy::Policy| -> anyhow::Result<f64> {
        let mut err = None;
        let (ms, _, _) = time_ms(iters.min(500), || {
            if let Err(e) = policy.action(&stack) {
                err = Some(e);
            }
        });
        err.map_or(Ok(ms), |e| Err(e.into()))
    };
    let exact_ms = forward(&mut policy)?;
    let exact: Vec<f32> = (0..20)
        .map(|k| {
            let s: Vec<f32> = stack.iter().map(|v| (v + 0.05 * k as f32).fract()).collect();
            policy.action(&s)
        })
        .collect::<common::Result<_>>()?;
    let mode = policy.set_inference(common::agent::policy::Inference::Fast);
    let fast_ms = forward(&mut policy)?;
    let mut deviation = 0f32;
    for (k, e) in exact.iter().enumerate() {
        let s: Vec<f32> = stack.iter().map(|v| (v + 0.05 * k as f32).fract()).collect();
        deviation = deviation.max((policy.action(&s)? - e).abs());
    }
    Ok(json!({
        "replay_bytes_per_transition": replay.bytes_per_transition(),
        "replay_bytes_per_transition_u16": u16_bytes,
        "replay_bytes_per_transition_naive_f64": naive_bytes,
        "sac_update_ms": f32_ms,
        "sac_update_only_ms": f32_only,
        "sac_update_bf16_ms": bf16_ms,
        "sac_update_bf16_only_ms": bf16_only,
        "sac_threads": 2,
        "actor_forward_ms": fast_ms,
        "actor_forward_mode": format!("{mode:?}"),
        "actor_forward_exact_ms": exact_ms,
        "actor_fast_max_action_deviation": deviation,
    }))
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
                    common::synthetic::generate(&gen, &dir.path().join("corridor"), &|| {})?;
                    dir.path().join("corridor")
                }
            };
            let v = crate::bench_bus::train_figures(&seq, a.seconds, &dir.path().join("run"))?;
            println!("{}", serde_json::to_string_pretty(&v)?);
            return Ok(());
        }
        Some(other) => anyhow::bail!("expo bench {other}: the only named benchmark is `train`"),
    }
    if !a.json {
        eprintln!("timing on one thread, median of {} repetitions (ms)", a.iters);
    }
    println!("{}", serde_json::to_string_pretty(&figures(a.iters, a.seq.as_deref())?)?);
    Ok(())
}
