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
    /// The paper's comparison table: every controller on every sequence at every speed, VO
    /// relative pose error MAX / RMSE, failures, reaction times; markdown and JSON.
    Table(TableArgs),
}

#[derive(Args, Debug)]
pub struct TableArgs {
    /// Sequences (repeatable).
    #[arg(long, required = true)]
    pub seq: Vec<PathBuf>,
    /// Playback speeds, brackets per frame, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub speeds: Vec<usize>,
    /// Comma-separated controllers, e.g. builtin,shim,zhang,kim,zhang24,policy:models/drl-feat.safetensors
    #[arg(long, value_delimiter = ',', required = true)]
    pub controllers: Vec<String>,
    #[arg(long)]
    pub out: PathBuf,
    /// Print the table's JSON on stdout (else the markdown).
    #[arg(long)]
    pub json: bool,
}

/// A run whose translation RPE RMSE exceeds this (m, at ground-truth scale) is a failure, as the
/// paper marks "-".
pub const FAILURE_RMSE: f64 = 1.0;

/// One cell of the table: a controller on a sequence at a speed.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Cell {
    pub seq: String,
    pub speed: usize,
    pub controller: String,
    pub rpe_trans_max: Option<f64>,
    pub rpe_trans_rmse: Option<f64>,
    pub rpe_rot_rmse_deg: Option<f64>,
    /// Times the VO lost track and made a new map.
    pub relocalisations: Option<usize>,
    /// Frame pairs the VO did not track.
    pub lost_pairs: Option<usize>,
    /// RMSE over `FAILURE_RMSE`, lost over more than half the run, or no VO possible.
    pub failed: bool,
    pub mean_inliers: f64,
    pub on_target_fraction: f64,
    pub reaction_frames: Vec<Option<usize>>,
    pub ms_per_frame: f64,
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
        Some(EvalSub::Table(a)) => {
            let (md, cells) = table(&a)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&cells)?);
            } else {
                print!("{md}");
            }
            Ok(())
        }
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

/// `expo eval table`: every (sequence, speed, controller) evaluated in parallel (rayon), with a
/// progress bar; writes `table.md` (per sequence and speed a row, per controller "MAX / RMSE"
/// translation RPE and VO failures, the lowest RMSE of a row in bold, "-" for a failure),
/// `table.json` (every cell), and `reaction.png` (frames to return on target after each step of
/// light, per controller, on the sequences that have steps). Returns the markdown and the cells.
pub fn table(a: &TableArgs) -> anyhow::Result<(String, Vec<Cell>)> {
    use rayon::prelude::*;
    anyhow::ensure!(!a.speeds.is_empty() && a.speeds.iter().all(|&s| s >= 1), "--speeds: each at least 1");
    let names: std::collections::BTreeSet<_> = a.seq.iter().map(|s| s.file_name()).collect();
    anyhow::ensure!(names.len() == a.seq.len(), "--seq: two sequences share a folder name (rows are named by it)");
    let data: Vec<Arc<SequenceData>> = a.seq.iter().map(|s| load(s, None)).collect::<anyhow::Result<_>>()?;
    // Every controller builds on every sequence before anything runs: a bad name fails at once.
    for d in &data {
        for spec in &a.controllers {
            controller(spec, d)?;
        }
    }
    let jobs: Vec<(usize, usize, &String)> = (0..data.len())
        .flat_map(|i| a.speeds.iter().flat_map(move |&sp| a.controllers.iter().map(move |c| (i, sp, c))))
        .collect();
    let pb = crate::progress(jobs.len(), "table");
    let cells: Vec<Cell> = jobs
        .par_iter()
        .map(|&(i, speed, spec)| -> anyhow::Result<Cell> {
            let d = &data[i];
            let (mut c, side) = controller(spec, d)?;
            let cfg = EvalConfig { speed, state_size: side, ..config(speed, RewardKind::Stat)? };
            let run = evaluate(d, c.as_mut(), &cfg)
                .with_context(|| format!("evaluating {spec} on {} at x{speed}", a.seq[i].display()))?;
            pb.inc(1);
            let s = run.summary;
            let vo = s.vo.as_ref();
            Ok(Cell {
                seq: a.seq[i].file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
                speed,
                controller: spec.clone(),
                rpe_trans_max: vo.map(|v| v.rpe_trans_max),
                rpe_trans_rmse: vo.map(|v| v.rpe_trans_rmse),
                rpe_rot_rmse_deg: vo.map(|v| v.rpe_rot_rmse_deg),
                relocalisations: vo.map(|v| v.relocalisations),
                lost_pairs: vo.map(|v| v.lost_pairs),
                // A NaN RMSE fails too.
                failed: vo.is_none_or(|v| v.stays_lost || v.rpe_trans_rmse.is_nan() || v.rpe_trans_rmse > FAILURE_RMSE),
                mean_inliers: s.mean_inliers,
                on_target_fraction: s.on_target_fraction,
                reaction_frames: s.reaction_frames,
                ms_per_frame: s.ms_per_frame,
            })
        })
        .collect::<anyhow::Result<_>>()?;
    pb.finish_and_clear();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // A policy's column is named by its file (models/drl-feat.safetensors: drl-feat).
    let label = |spec: &str| match spec.strip_prefix("policy:") {
        Some(p) => Path::new(p).file_stem().map_or(spec.to_string(), |s| s.to_string_lossy().into_owned()),
        None => spec.to_string(),
    };
    let labels: Vec<String> = a.controllers.iter().map(|c| label(c)).collect();
    let mut md = format!("| sequence | speed | {} | no motion |\n|---|---|", labels.join(" | "));
    md += &"---|".repeat(a.controllers.len() + 1);
    md.push('\n');
    for (seq, d) in a.seq.iter().zip(&data) {
        let name = seq.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        for &speed in &a.speeds {
            let row: Vec<&Cell> = cells.iter().filter(|c| c.seq == name && c.speed == speed).collect();
            let best = row.iter().filter(|c| !c.failed).filter_map(|c| c.rpe_trans_rmse).fold(f64::INFINITY, f64::min);
            let _ = write!(md, "| {name} | x{speed} |");
            for c in &row {
                let text = match (c.failed, c.rpe_trans_max, c.rpe_trans_rmse) {
                    (false, Some(mx), Some(rm)) => {
                        let t = format!("{mx:.3} / {rm:.3} ({} reloc)", c.relocalisations.unwrap_or(0));
                        if rm == best {
                            format!("**{t}**")
                        } else {
                            t
                        }
                    }
                    _ => "-".into(),
                };
                let _ = write!(md, " {text} |");
            }
            // The RPE of a trajectory that never moves: what a VO whose RMSE comes close to it
            // has told about the motion.
            let still = d.poses.as_ref().filter(|p| !p.is_empty()).map(|p| {
                let shown: Vec<_> = p.iter().step_by(speed).copied().collect();
                let (rm, mx, _, _) = imaging::eval::relative_pose_error(&shown, &vec![shown[0]; shown.len()]);
                format!("{mx:.3} / {rm:.3}")
            });
            let _ = writeln!(md, " {} |", still.unwrap_or_else(|| "-".into()));
        }
    }
    let _ = writeln!(
        md,
        "\nTranslation RPE MAX / RMSE (m, the VO's scale fitted to ground truth per 10 frames of each map segment), relocalisations (maps made again after losing track); \"-\": a failure (RMSE over {FAILURE_RMSE}, lost over half the run, or no VO). \"no motion\": the RPE of a camera estimated never to move, for scale."
    );
    std::fs::write(a.out.join("table.md"), &md).context("writing table.md")?;
    std::fs::write(a.out.join("table.json"), serde_json::to_string_pretty(&cells)?).context("writing table.json")?;
    // Reaction: per controller, frames to recover after each light step (x1 runs).
    let stepped: Vec<&Cell> =
        cells.iter().filter(|c| c.speed == a.speeds[0] && !c.reaction_frames.is_empty()).collect();
    if !stepped.is_empty() {
        let series: Vec<Series> = a
            .controllers
            .iter()
            .map(|spec| Series {
                name: spec.clone(),
                points: stepped
                    .iter()
                    .filter(|c| &c.controller == spec)
                    .flat_map(|c| c.reaction_frames.iter().map(|f| f.map_or(f64::NAN, |v| v as f64)))
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(k, v)| ((k + 1) as f64, v))
                    .collect(),
            })
            .collect();
        line_chart(
            &a.out.join("reaction.png"),
            "reaction to steps of light",
            "light step",
            "frames back on target",
            &series,
            false,
        )?;
    }
    Ok((md, cells))
}
