//! `expo bench`: timings of the hot paths on one core, printed as one JSON object. Later work
//! adds its figures here; each is the median of many timed repetitions after a warm-up.
//!
//! - `synth_ms`: one 256x192 frame synthesised to a new exposure and resized to 84x84;
//! - `env_step_{stat,feat,pose}_ms`: one environment step (render, stack, reward);
//! - `builtin_ms`, `shim_ms`, `zhang_ms`: one controller decision on a 256x192 frame.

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
    Ok(json!({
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
    }))
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    if !a.json {
        eprintln!("timing on one thread, median of {} repetitions (ms)", a.iters);
    }
    println!("{}", serde_json::to_string_pretty(&figures(a.iters, a.seq.as_deref())?)?);
    Ok(())
}
