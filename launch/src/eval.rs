//! `expo eval` (one controller over a sequence) and `expo eval compare` (several, side by side).

use crate::plot::{line_chart, Series};
use anyhow::Context;
use clap::{Args, Subcommand};
use imaging::control::{Controller, ControllerSpec};
use imaging::env::SequenceData;
use imaging::eval::{evaluate, EvalConfig, EvalRun, Summary};
use imaging::image::contact_sheet;
use imaging::reward::RewardKind;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalCmd {
    #[command(subcommand)]
    pub sub: Option<EvalSub>,
    #[command(flatten)]
    pub run: EvalArgs,
}

#[derive(Subcommand, Debug)]
pub enum EvalSub {
    /// Several controllers on one sequence: shared charts, a markdown table, an image strip.
    Compare(CompareArgs),
}

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Sequence to play (no augmentation).
    #[arg(long)]
    pub seq: Option<PathBuf>,
    /// builtin | shim | zhang | fixed:<us> | policy:<file.safetensors>
    #[arg(long)]
    pub controller: Option<String>,
    /// Playback speed, brackets per frame.
    #[arg(long, default_value_t = 1)]
    pub speed: usize,
    /// The reward the summary reports.
    #[arg(long, value_enum, default_value_t = RewardKind::Stat)]
    pub reward: RewardKind,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Response file; default: the sequence's own.
    #[arg(long)]
    pub crf: Option<String>,
}

#[derive(Args, Debug)]
pub struct CompareArgs {
    #[arg(long)]
    pub seq: PathBuf,
    /// Comma-separated controllers, e.g. builtin,shim,zhang,fixed:2000
    #[arg(long, value_delimiter = ',')]
    pub controllers: Vec<String>,
    #[arg(long, default_value_t = 1)]
    pub speed: usize,
    #[arg(long, value_enum, default_value_t = RewardKind::Stat)]
    pub reward: RewardKind,
    #[arg(long)]
    pub out: PathBuf,
    /// Frames shown side by side in the image strip.
    #[arg(long, default_value_t = 6)]
    pub strip_frames: usize,
    #[arg(long)]
    pub crf: Option<String>,
}

pub fn run(cmd: EvalCmd) -> anyhow::Result<()> {
    match cmd.sub {
        Some(EvalSub::Compare(a)) => {
            let table = compare(&a)?;
            print!("{table}");
            println!("charts, table and image strip in {}", a.out.display());
            Ok(())
        }
        None => {
            let a = &cmd.run;
            let missing: Vec<&str> =
                [("--seq", a.seq.is_none()), ("--controller", a.controller.is_none()), ("--out", a.out.is_none())]
                    .iter()
                    .filter(|(_, m)| *m)
                    .map(|(n, _)| *n)
                    .collect();
            if !missing.is_empty() {
                anyhow::bail!("expo eval needs {} (or use `expo eval compare`)", missing.join(", "));
            }
            let run = eval_one(a)?;
            if a.json {
                println!("{}", serde_json::to_string(&run.summary)?);
            } else {
                println!("{}", human(&run.summary));
            }
            Ok(())
        }
    }
}

fn load(seq: &Path, crf: Option<&str>) -> anyhow::Result<Arc<SequenceData>> {
    let resp = match crf {
        Some(_) => Some(crate::crf::resolve_response(seq, crf)?.0),
        None => None,
    };
    Ok(Arc::new(SequenceData::load(seq, (256, 192), resp).with_context(|| format!("loading {}", seq.display()))?))
}

/// A controller from its command-line name, with the side of the stacked input it takes.
pub fn controller(spec: &str, data: &SequenceData) -> anyhow::Result<(Box<dyn Controller>, usize)> {
    let parsed: ControllerSpec = spec.parse()?;
    if let ControllerSpec::Policy(file) = &parsed {
        let p = agent::policy::Policy::load(file).with_context(|| format!("controller `{spec}`"))?;
        let side = p.net.input;
        return Ok((Box::new(p), side));
    }
    let c = parsed
        .classical(&data.response)
        .with_context(|| format!("controller `{spec}`: only the camera node follows the weights topic"))?;
    Ok((c, 84))
}

fn human(s: &Summary) -> String {
    let mut t = format!(
        "{}: {} frames, mean intensity {:.3}, saturated {:.3}, inliers {:.1}, reward {:.4}, on target {:.0}%, {:.3} ms/frame",
        s.controller,
        s.frames,
        s.mean_intensity,
        s.saturated_fraction,
        s.mean_inliers,
        s.mean_reward,
        100.0 * s.on_target_fraction,
        s.ms_per_frame
    );
    if !s.reaction_frames.is_empty() {
        let _ = write!(t, ", reaction {:?} frames", s.reaction_frames);
    }
    if let Some(v) = &s.vo {
        let _ = write!(t, ", VO RPE {:.4} m / {:.3} deg RMSE", v.rpe_trans_rmse, v.rpe_rot_rmse_deg);
    }
    t
}

/// Writes a run's CSV, summary, plots and trajectories into `out`.
fn write_run(run: &EvalRun, out: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    crate::plot::write_csv(&out.join("frames.csv"), run.records.iter())?;
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&run.summary)?)
        .context("writing summary.json")?;
    let name = run.summary.controller.clone();
    let exposure =
        Series { name: name.clone(), points: run.records.iter().map(|r| (r.frame as f64, r.exposure)).collect() };
    line_chart(&out.join("exposure.png"), "exposure", "frame", "exposure (µs at 0 dB)", &[exposure], true)?;
    let inliers = Series { name, points: run.records.iter().map(|r| (r.frame as f64, r.inliers as f64)).collect() };
    line_chart(
        &out.join("inliers.png"),
        "homography inliers with the previous frame",
        "frame",
        "inliers",
        &[inliers],
        false,
    )?;
    if let Some((gt, vo)) = &run.trajectories {
        std::fs::write(out.join("groundtruth_tum.txt"), imaging::trajectory::to_tum(gt))
            .context("writing groundtruth_tum.txt")?;
        std::fs::write(out.join("vo_tum.txt"), imaging::trajectory::to_tum(vo)).context("writing vo_tum.txt")?;
    }
    Ok(())
}

fn config(speed: usize, reward: RewardKind) -> anyhow::Result<EvalConfig> {
    anyhow::ensure!(speed >= 1, "--speed must be at least 1");
    Ok(EvalConfig { speed, reward, ..EvalConfig::default() })
}

/// `expo eval`: runs one controller and writes its outputs.
pub fn eval_one(a: &EvalArgs) -> anyhow::Result<EvalRun> {
    let (seq, spec, out) = (
        a.seq.as_ref().context("--seq")?,
        a.controller.as_ref().context("--controller")?,
        a.out.as_ref().context("--out")?,
    );
    let mut cfg = config(a.speed, a.reward)?;
    let data = load(seq, a.crf.as_deref())?;
    let (mut c, side) = controller(spec, &data)?;
    cfg.state_size = side;
    let run = evaluate(&data, c.as_mut(), &cfg).with_context(|| format!("evaluating {spec} on {}", seq.display()))?;
    write_run(&run, out)?;
    Ok(run)
}

/// `expo eval compare`: returns the markdown table it wrote.
pub fn compare(a: &CompareArgs) -> anyhow::Result<String> {
    if a.controllers.is_empty() {
        anyhow::bail!("--controllers needs at least one controller");
    }
    let data = load(&a.seq, a.crf.as_deref())?;
    let mut controllers = Vec::new();
    for spec in &a.controllers {
        controllers.push(controller(spec, &data)?);
    }
    let frames = (data.len() - 1) / a.speed.max(1) + 1;
    let k = a.strip_frames.clamp(1, frames);
    let mut cfg = config(a.speed, a.reward)?;
    cfg.keep_frames = (0..k).map(|i| i * (frames - 1) / (k.max(2) - 1).max(1)).collect();
    let mut runs = Vec::new();
    for (spec, (c, side)) in a.controllers.iter().zip(controllers.iter_mut()) {
        cfg.state_size = *side;
        let run = evaluate(&data, c.as_mut(), &cfg).with_context(|| format!("evaluating {spec}"))?;
        write_run(&run, &a.out.join(spec.replace([':', '/'], "_")))?;
        runs.push(run);
    }
    let series = |f: &dyn Fn(&imaging::eval::FrameRecord) -> f64| -> Vec<Series> {
        runs.iter()
            .map(|r| Series {
                name: r.summary.controller.clone(),
                points: r.records.iter().map(|x| (x.frame as f64, f(x))).collect(),
            })
            .collect()
    };
    line_chart(
        &a.out.join("exposure.png"),
        "exposure",
        "frame",
        "exposure (µs at 0 dB)",
        &series(&|r| r.exposure),
        true,
    )?;
    line_chart(
        &a.out.join("inliers.png"),
        "homography inliers with the previous frame",
        "frame",
        "inliers",
        &series(&|r| r.inliers as f64),
        false,
    )?;
    line_chart(
        &a.out.join("mean_intensity.png"),
        "mean intensity",
        "frame",
        "mean intensity",
        &series(&|r| r.mean_intensity),
        false,
    )?;
    let tiles: Vec<_> = runs.iter().flat_map(|r| r.thumbnails.iter().map(|(_, t)| t.clone())).collect();
    let strip = contact_sheet(&tiles, runs[0].thumbnails.len().max(1), (192, 144), 4)?;
    imaging::imageio::write(&a.out.join("strip.png"), &strip)?;
    let mut md = String::from("| controller | frames | mean intensity | saturated | inliers | reward | on target | ms/frame | reaction (frames) | VO RPE m | VO RPE deg |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in &runs {
        let s = &r.summary;
        let react: Vec<String> =
            s.reaction_frames.iter().map(|f| f.map(|v| v.to_string()).unwrap_or_else(|| "never".into())).collect();
        let (vt, vr) =
            s.vo.as_ref()
                .map(|v| (format!("{:.4}", v.rpe_trans_rmse), format!("{:.3}", v.rpe_rot_rmse_deg)))
                .unwrap_or(("-".into(), "-".into()));
        let _ = writeln!(
            md,
            "| {} | {} | {:.3} | {:.3} | {:.1} | {:.4} | {:.0}% | {:.3} | {} | {} | {} |",
            s.controller,
            s.frames,
            s.mean_intensity,
            s.saturated_fraction,
            s.mean_inliers,
            s.mean_reward,
            100.0 * s.on_target_fraction,
            s.ms_per_frame,
            if react.is_empty() { "-".into() } else { react.join(", ") },
            vt,
            vr
        );
    }
    let _ = writeln!(md, "\nStrip: one row per controller (in table order), frames {:?}.", cfg.keep_frames);
    std::fs::write(a.out.join("summary.md"), &md).context("writing summary.md")?;
    let all: Vec<&Summary> = runs.iter().map(|r| &r.summary).collect();
    std::fs::write(a.out.join("summary.json"), serde_json::to_string_pretty(&all)?).context("writing summary.json")?;
    Ok(md)
}
