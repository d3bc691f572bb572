//! `expo bench`: timings of the hot paths on one core, printed as one JSON object. Later work
//! adds its figures here; each is the median of many timed repetitions after a warm-up.

use clap::Args;
use common::synth::{synthesize_into, Renderer};
use common::synthetic::{render_bracket, GeneratorConfig, SceneCache, SceneKind};
use common::{Exposure, Image};
use serde_json::json;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Print JSON only (the default output is JSON too, with a short note on stderr).
    #[arg(long)]
    pub json: bool,
    /// Timed repetitions per figure.
    #[arg(long, default_value_t = 2000)]
    pub iters: usize,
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

pub fn figures(iters: usize) -> anyhow::Result<serde_json::Value> {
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
    Ok(json!({
        "synth_ms": synth_ms,
        "synth_ms_p90": synth_p90,
        "synth_ms_mean": synth_mean,
        "synth_full_only_ms": synth_only,
        "synth_input": format!("{}x{} u16 -> {}x{} f32, one thread", seed.width, seed.height, small.width, small.height),
        "iters": iters,
    }))
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    if !a.json {
        eprintln!("timing on one thread, median of {} repetitions (ms)", a.iters);
    }
    println!("{}", serde_json::to_string_pretty(&figures(a.iters)?)?);
    Ok(())
}
