//! `expo eval` (one controller over a sequence) and `expo eval compare` (several, side by side).

use crate::judge::{self, JudgeKind, Score};
use crate::plot::{line_chart, Series};
use crate::{bail, ensure, Context, Result};
use clap::Args;
use imaging::image::contact_sheet;
use imaging::{control::Controller, registry::ControllerSpec};
use sim::env::SequenceData;
use sim::eval::{evaluate, EvalConfig, EvalRun, Summary};
use sim::reward::RewardKind;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct TableArgs {
    /// Sequences (repeatable).
    #[arg(long, required = true)]
    pub seq: Vec<PathBuf>,
    /// Playback speeds, brackets per frame, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub speeds: Vec<usize>,
    /// Comma-separated controllers (`--help` lists them), e.g. builtin,zhang24,policy:models/drl-feat.safetensors
    #[arg(long, value_delimiter = ',', required = true, long_help = controllers_help())]
    pub controllers: Vec<String>,
    #[arg(long)]
    pub out: PathBuf,
    /// Print the table's JSON on stdout (else the markdown).
    #[arg(long)]
    pub json: bool,
    /// The size frames are rendered, controlled and judged at, WIDTHxHEIGHT (a sequence made
    /// at 512x384, the paper's camera after binning, is judged at that size with `--size
    /// 512x384`; a smaller one would be upsampled).
    #[arg(long, default_value = WORK_SIZE_ARG, value_parser = crate::ui::parse_size)]
    pub size: (usize, usize),
    /// Judge every cell again, ignoring the cells kept in OUT/cells/ by an earlier run (by
    /// default a cell already judged with the same sequence, controller, weights, size, speed
    /// and judge settings is read back: a re-run or an interrupted run picks up where it was).
    #[arg(long)]
    pub no_cache: bool,
    /// Say what the table will take (cells, those read back, frames to judge, the expected
    /// time) and stop.
    #[arg(long)]
    pub plan: bool,
    #[command(flatten)]
    pub judge: JudgeArgs,
}

/// Bump when what a cell's figures mean changes (scoring, evaluation, rendering): cells kept by
/// an older expo are then never read back.
pub const CELL_CACHE_VERSION: u32 = 1;

/// BLAKE3 of every file under `dir` (relative path, length and bytes, in sorted order), hex.
pub fn dir_digest(dir: &Path) -> Result<String> {
    fn walk(d: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        for e in std::fs::read_dir(d).with_context(|| format!("reading {}", d.display()))? {
            let p = e.with_context(|| format!("reading {}", d.display()))?.path();
            if p.is_dir() {
                walk(&p, out)?;
            } else {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(dir, &mut files)?;
    files.sort();
    let mut h = blake3::Hasher::new();
    for f in files {
        let rel = f.strip_prefix(dir).unwrap_or(&f).to_string_lossy().into_owned();
        let bytes = std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?;
        h.update(&(rel.len() as u64).to_le_bytes());
        h.update(rel.as_bytes());
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// What a cell's verdict depends on besides its sequence: the judge, its runs and pace, its
/// vocabulary's bytes, how many runs share the machine.
pub fn judge_settings(judge: &Judge, repeats: usize) -> Result<String> {
    Ok(match judge {
        Judge::Expo => format!("expo repeats={repeats}"),
        Judge::Orbslam3(j) => {
            let vocab = std::fs::read(&j.vocabulary).with_context(|| format!("reading {}", j.vocabulary.display()))?;
            format!(
                "orbslam3 repeats={repeats} period_ms={} jobs={} vocabulary={}",
                j.period_ms,
                j.jobs,
                blake3::hash(&vocab).to_hex()
            )
        }
    })
}

/// The key of one cell in OUT/cells: the cache's version, the sequence's digest, the controller
/// (for `policy:FILE` its column's name, the file's stem, and its weights' digest), the frame size, the speed and the judge's
/// settings. Anything else that moves a verdict must be in one of them.
pub fn cell_key(seq_digest: &str, spec: &str, size: (usize, usize), speed: usize, judge: &str) -> Result<String> {
    let weights = match spec.strip_prefix("policy:") {
        Some(f) => {
            let b = std::fs::read(f).with_context(|| format!("reading {f}"))?;
            blake3::hash(&b).to_hex().to_string()
        }
        None => String::new(),
    };
    // A policy by its column's name and its weights, not by where the file lies: a clone
    // elsewhere (or a relative path) reads back the same cells.
    let controller = if spec.starts_with("policy:") { format!("policy:{}", label(spec)) } else { spec.to_string() };
    let text = format!(
        "v{CELL_CACHE_VERSION}\nexpo {}\nseq {seq_digest}\ncontroller {controller}\nweights {weights}\nsize {}x{}\nspeed {speed}\njudge {judge}",
        env!("CARGO_PKG_VERSION"),
        size.0,
        size.1
    );
    Ok(blake3::hash(text.as_bytes()).to_hex().to_string())
}

/// Which judge scores the runs, and how.
#[derive(Args, Debug, Clone)]
pub struct JudgeArgs {
    /// The judge: orbslam3 (the paper's, the default: an error naming the set-up step when
    /// ORB-SLAM3 or its vocabulary is missing, never a quiet change of judge) or expo (its own
    /// VO, asked for by name).
    #[arg(long, value_enum)]
    pub judge: Option<JudgeKind>,
    /// Runs of the judge per cell (ORB-SLAM3 is multi-threaded and not deterministic); the
    /// median is shown, the spread kept. Default 3 for orbslam3, 1 for expo.
    #[arg(long)]
    pub repeats: Option<usize>,
    /// ORB-SLAM3's vocabulary (DBoW2 text, `expo vo vocabulary`); default
    /// data/vocabulary/orbvoc-expo.txt, which scripts/demo.sh makes from the training scenes.
    #[arg(long)]
    pub vocab: Option<PathBuf>,
    /// Wall-clock milliseconds between frames handed to ORB-SLAM3 (0: as fast as it tracks).
    #[arg(long, default_value_t = judge::DEFAULT_PERIOD_MS)]
    pub judge_period_ms: f64,
    /// ORB-SLAM3 runs at a time: a number, or auto (the default), one run for every 4 cores
    /// and at least one (`judge::auto_jobs`: a run keeps about two busy, and one squeezed onto
    /// fewer changed the verdict); the table's other work waits at the lowest priority.
    #[arg(long, default_value = "auto", value_parser = judge::parse_jobs)]
    pub judge_jobs: usize,
    /// Keep the frames as the judge saw them (one folder per run: rgb.txt, frames/,
    /// exposure.txt, groundtruth.txt, times.txt and camera.txt as TUM-mono and DSO read them, orbslam3.yaml).
    #[arg(long)]
    pub save_frames: Option<PathBuf>,
}

/// The command line's defaults.
impl Default for JudgeArgs {
    fn default() -> Self {
        JudgeArgs {
            judge: None,
            repeats: None,
            vocab: None,
            judge_period_ms: judge::DEFAULT_PERIOD_MS,
            judge_jobs: judge::auto_jobs(),
            save_frames: None,
        }
    }
}

/// The vocabulary scripts/demo.sh makes (`expo vo vocabulary` over the agents' training scenes,
/// seed 1, and the BorealHDR sample; 12 MB of text, so made, not committed).
pub fn default_vocabulary() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/vocabulary/orbvoc-expo.txt")
}

/// A judge resolved from its arguments.
pub enum Judge {
    Expo,
    Orbslam3(judge::Orbslam3),
}

impl JudgeArgs {
    pub fn resolve(&self) -> Result<(Judge, usize)> {
        let vocab = self.vocab.clone().unwrap_or_else(default_vocabulary);
        // The paper's judge unless another is named: a table that quietly switched judges would
        // read like the paper's and not be it.
        let kind = self.judge.unwrap_or(JudgeKind::Orbslam3);
        let repeats = self.repeats.unwrap_or(if kind == JudgeKind::Orbslam3 { 3 } else { 1 });
        ensure!(repeats >= 1, "--repeats must be at least 1");
        Ok(match kind {
            JudgeKind::Expo => (Judge::Expo, repeats),
            JudgeKind::Orbslam3 => {
                (Judge::Orbslam3(judge::Orbslam3::new(&vocab, self.judge_period_ms, self.judge_jobs)?), repeats)
            }
        })
    }
}

pub use crate::judge::FAILURE_RMSE;

/// One cell of the table: a controller on a sequence at a speed. With ORB-SLAM3 the figures
/// are those of the median repeat (`repeats` holds every one).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Cell {
    pub seq: String,
    pub speed: usize,
    pub controller: String,
    pub judge: JudgeKind,
    pub frames: usize,
    /// Frames the judge tracked.
    pub tracked_frames: Option<usize>,
    /// ORB-SLAM3: maps begun after the first (resets and new maps after LOST).
    pub new_maps: Option<usize>,
    /// ORB-SLAM3: times tracking was lost.
    pub losses: Option<usize>,
    /// Translation RPE over every consecutive pair, one not tracked counted as no motion (m):
    /// the row's ranking, comparable with the no-motion column. expo's VO figures are of this
    /// kind already.
    pub rpe_trans_rmse_all: Option<f64>,
    pub rpe_trans_max_all: Option<f64>,
    /// Lowest and highest all-pairs RMSE over the repeats that did not fail.
    pub rmse_spread: Option<(f64, f64)>,
    /// ORB-SLAM3's runs of this cell, one per repeat.
    pub repeats: Vec<Score>,
    /// expo's own VO on the same frames (RPE RMSE, m; an untracked pair as no motion), beside
    /// ORB-SLAM3's for the judges' agreement; `None` when it failed or could not run.
    pub expo_rpe_trans_rmse: Option<f64>,
    pub rpe_trans_max: Option<f64>,
    pub rpe_trans_rmse: Option<f64>,
    pub rpe_rot_rmse_deg: Option<f64>,
    /// expo: times the VO lost track and made a new map; ORB-SLAM3: returns to tracking in the
    /// same map.
    pub relocalisations: Option<usize>,
    /// Frame pairs the VO did not track.
    pub lost_pairs: Option<usize>,
    /// RMSE over `FAILURE_RMSE`, lost over more than half the run, or no VO possible.
    pub failed: bool,
    pub mean_inliers: f64,
    pub on_target_fraction: f64,
    pub reaction_frames: Vec<Option<usize>>,
    /// Frames back to the level the controller held before each step (`Summary::settle_frames`).
    #[serde(default)]
    pub settle_frames: Vec<Option<usize>>,
    pub ms_per_frame: f64,
}

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Sequence to play (no augmentation).
    #[arg(long)]
    pub seq: Option<PathBuf>,
    /// The controller to run (`--help` lists them)
    #[arg(long, long_help = imaging::registry::help_text("The controller to run, one of:"))]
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
    /// The size frames are rendered, controlled and judged at, WIDTHxHEIGHT (as `eval table
    /// --size`; a sequence made at 512x384 is judged at the paper's size with `--size 512x384`).
    #[arg(long, default_value = WORK_SIZE_ARG, value_parser = crate::ui::parse_size)]
    pub size: (usize, usize),
    /// `--judge orbslam3` also runs ORB-SLAM3 over the frames (OUT/orbslam3.json); `--save-frames
    /// DIR` keeps them as it saw them.
    #[command(flatten)]
    pub judge: JudgeArgs,
}

#[derive(Args, Debug)]
pub struct CompareArgs {
    #[arg(long)]
    pub seq: PathBuf,
    /// Comma-separated controllers (`--help` lists them), e.g. builtin,shim,zhang,fixed:2000
    #[arg(long, value_delimiter = ',', long_help = controllers_help())]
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

/// `expo eval` without a subcommand: one controller over one sequence, its summary printed.
pub fn run_one(a: &EvalArgs) -> Result<()> {
    let missing: Vec<&str> =
        [("--seq", a.seq.is_none()), ("--controller", a.controller.is_none()), ("--out", a.out.is_none())]
            .iter()
            .filter(|(_, m)| *m)
            .map(|(n, _)| *n)
            .collect();
    if !missing.is_empty() {
        bail!("expo eval needs {} (or use `expo eval compare`)", missing.join(", "));
    }
    let run = eval_one(a)?;
    if a.json {
        println!("{}", serde_json::to_string(&run.summary)?);
    } else {
        println!("{}", human(&run.summary));
    }
    Ok(())
}

/// `expo eval table`: the table made, its JSON or markdown printed.
pub fn run_table(a: &TableArgs) -> Result<()> {
    let (md, cells) = table(a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&cells)?);
    } else {
        print!("{md}");
    }
    Ok(())
}

/// `expo eval compare`: the comparison made, its table printed.
pub fn run_compare(a: &CompareArgs) -> Result<()> {
    let table = compare(a)?;
    print!("{table}");
    println!("charts, table and image strip in {}", a.out.display());
    Ok(())
}

/// The working size frames are rendered, controlled and judged at unless `--size` says otherwise.
pub const WORK_SIZE: (usize, usize) = (256, 192);
/// `WORK_SIZE` as `--size` spells it (the default of `eval` and `eval table`).
const WORK_SIZE_ARG: &str = "256x192";

fn load(seq: &Path, crf: Option<&str>) -> Result<Arc<SequenceData>> {
    load_at(seq, crf, WORK_SIZE)
}

fn load_at(seq: &Path, crf: Option<&str>, size: (usize, usize)) -> Result<Arc<SequenceData>> {
    let resp = match crf {
        Some(_) => Some(scenes::resolve_response(seq, crf)?.0),
        None => None,
    };
    Ok(Arc::new(SequenceData::load(seq, size, resp).with_context(|| format!("loading {}", seq.display()))?))
}

/// `--controllers`' long help: every controller, from the registry.
fn controllers_help() -> String {
    imaging::registry::help_text("Comma-separated controllers, any of:")
}

/// A controller from its command-line name, with the side of the stacked input it takes.
pub fn controller(spec: &str, data: &SequenceData) -> Result<(Box<dyn Controller>, usize)> {
    let parsed: ControllerSpec = spec.parse()?;
    if let ControllerSpec::Policy(file) = &parsed {
        let p = agent::policy::Policy::load(file).with_context(|| format!("controller `{spec}`"))?;
        let side = p.net.input;
        return Ok((Box::new(p.into_controller()), side));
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
        let _ = write!(t, ", reaction {:?} frames ({:?} to its own level)", s.reaction_frames, s.settle_frames);
    }
    if let Some(v) = &s.vo {
        let _ = write!(t, ", VO RPE {:.4} m / {:.3} deg RMSE", v.rpe_trans_rmse, v.rpe_rot_rmse_deg);
    }
    t
}

/// Writes a run's CSV, summary, plots and trajectories into `out`.
fn write_run(run: &EvalRun, out: &Path) -> Result<()> {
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

fn config(speed: usize, reward: RewardKind) -> Result<EvalConfig> {
    ensure!(speed >= 1, "--speed must be at least 1");
    Ok(EvalConfig { speed, reward, ..EvalConfig::default() })
}

/// `expo eval`: runs one controller and writes its outputs.
pub fn eval_one(a: &EvalArgs) -> Result<EvalRun> {
    let (seq, spec, out) = (
        a.seq.as_ref().context("--seq")?,
        a.controller.as_ref().context("--controller")?,
        a.out.as_ref().context("--out")?,
    );
    let mut cfg = config(a.speed, a.reward)?;
    let data = load_at(seq, a.crf.as_deref(), a.size)?;
    let (mut c, side) = controller(spec, &data)?;
    cfg.state_size = side;
    let orbslam3 = a.judge.judge == Some(JudgeKind::Orbslam3);
    cfg.keep_all_frames = orbslam3 || a.judge.save_frames.is_some();
    let run = evaluate(&data, c.as_mut(), &cfg).with_context(|| format!("evaluating {spec} on {}", seq.display()))?;
    write_run(&run, out)?;
    if cfg.keep_all_frames {
        let dir = a.judge.save_frames.clone().unwrap_or_else(|| out.join("frames"));
        judge::save_frames(&dir, &run, data.intrinsics.as_ref())?;
        if orbslam3 {
            let (j, repeats) = a.judge.resolve()?;
            let Judge::Orbslam3(j) = j else { unreachable!("asked for orbslam3") };
            let scores = judge::judge_run(&j, &dir, &run, seq, repeats)?;
            let median = judge::median(&scores);
            std::fs::write(
                out.join("orbslam3.json"),
                serde_json::to_string_pretty(&serde_json::json!({ "median": median, "repeats": scores }))?,
            )
            .context("writing orbslam3.json")?;
            if let Some(m) = median {
                eprintln!(
                    "ORB-SLAM3 (median of {repeats}): tracked {}/{} frames, {} relocalisations, {} maps, RPE RMSE {}{}",
                    m.tracked,
                    m.frames,
                    m.relocalisations,
                    1 + m.new_maps,
                    m.rpe_trans_rmse.map_or("-".into(), |r| format!("{r:.4} m")),
                    if m.failed { " (a failure)" } else { "" }
                );
            }
        }
    }
    Ok(run)
}

/// `expo eval compare`: returns the markdown table it wrote.
pub fn compare(a: &CompareArgs) -> Result<String> {
    if a.controllers.is_empty() {
        bail!("--controllers needs at least one controller");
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
    let series = |f: &dyn Fn(&sim::eval::FrameRecord) -> f64| -> Vec<Series> {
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
    let mut md = String::from("| controller | frames | mean intensity | saturated | inliers | reward | on target | ms/frame | reaction (frames) | to own level (frames) | VO RPE m | VO RPE deg |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in &runs {
        let s = &r.summary;
        let frames = |v: &[Option<usize>]| -> String {
            let f: Vec<String> = v.iter().map(|f| f.map(|v| v.to_string()).unwrap_or_else(|| "never".into())).collect();
            if f.is_empty() {
                "-".into()
            } else {
                f.join(", ")
            }
        };
        let (vt, vr) =
            s.vo.as_ref()
                .map(|v| (format!("{:.4}", v.rpe_trans_rmse), format!("{:.3}", v.rpe_rot_rmse_deg)))
                .unwrap_or(("-".into(), "-".into()));
        let _ = writeln!(
            md,
            "| {} | {} | {:.3} | {:.3} | {:.1} | {:.4} | {:.0}% | {:.3} | {} | {} | {} | {} |",
            s.controller,
            s.frames,
            s.mean_intensity,
            s.saturated_fraction,
            s.mean_inliers,
            s.mean_reward,
            100.0 * s.on_target_fraction,
            s.ms_per_frame,
            frames(&s.reaction_frames),
            frames(&s.settle_frames),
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

/// The RPE of a camera estimated never to move, per sequence and speed: the table's scale.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct NoMotion {
    pub seq: String,
    pub speed: usize,
    pub rpe_trans_max: f64,
    pub rpe_trans_rmse: f64,
}

/// `table.json`.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct TableJson {
    pub judge: JudgeKind,
    pub repeats: usize,
    pub judge_period_ms: Option<f64>,
    /// ORB-SLAM3 runs that went at once.
    pub judge_jobs: Option<usize>,
    pub vocabulary: Option<String>,
    /// The frames' size as the judge saw them.
    pub frame_size: Option<(usize, usize)>,
    pub cells: Vec<Cell>,
    pub no_motion: Vec<NoMotion>,
    /// With ORB-SLAM3: how expo's own VO ranks the controllers against it, per row.
    pub agreement: Vec<Agreement>,
    /// Per row, the best controller and those the judge cannot tell from it.
    pub rows: Vec<RowVerdict>,
    /// Rows over worlds (`verdict`): sequences named `<scene>-s<seed>` make one row per scene
    /// and speed; empty when no scene has two worlds.
    pub worlds: Vec<WorldRow>,
}

/// One controller on a row over worlds.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct WorldCell {
    pub controller: String,
    pub summary: crate::verdict::Summary,
    /// Against the first controller of the table (Built-in, when it leads the list) and
    /// against the row's best.
    pub against_first: crate::verdict::Paired,
    pub against_best: Option<crate::verdict::Paired>,
}

/// A scene at a speed over its worlds: the verdict of `verdict::leading`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct WorldRow {
    pub scene: String,
    pub speed: usize,
    /// The sequences (worlds) in it, in order.
    pub worlds: Vec<String>,
    pub best: Option<String>,
    pub leading: Vec<String>,
    pub cells: Vec<WorldCell>,
}

/// A table cell's text as a row shows it: bold for the row's best, "≈ " before it in the
/// leading group.
pub fn mark(text: String, best: bool, in_group: bool) -> String {
    if best {
        format!("**{text}**")
    } else if in_group {
        format!("≈ {text}")
    } else {
        text
    }
}

impl WorldRow {
    /// `text` marked as `controller`'s place in this row ([`mark`]).
    pub fn marked(&self, controller: &str, text: String) -> String {
        mark(text, self.best.as_deref() == Some(controller), self.leading.iter().any(|c| c == controller))
    }
}

/// The scene a sequence's folder is a world of: its name without a trailing `-s<seed>`
/// (`corridor-s11` is a world of `corridor`); none when it has no such suffix.
pub fn world_of(name: &str) -> Option<&str> {
    let (scene, seed) = name.rsplit_once("-s")?;
    (!scene.is_empty() && !seed.is_empty() && seed.bytes().all(|b| b.is_ascii_digit())).then_some(scene)
}

/// One row over worlds from its controllers' runs (in `controllers`' order, each over `worlds`
/// in order): `verdict`'s best and leading group, each controller's summary and its paired
/// comparisons against the first controller and the best. The bootstraps are seeded by the
/// scene and speed: the same row, the same verdict.
pub fn world_row(
    scene: &str,
    speed: usize,
    worlds: Vec<String>,
    controllers: &[String],
    runs: &[crate::verdict::Runs],
) -> WorldRow {
    let seed = scene.bytes().fold(speed as u64, |h, b| h.wrapping_mul(131).wrapping_add(b as u64));
    let verdict = crate::verdict::leading(runs, seed);
    let best = verdict.as_ref().map(|v| v.0);
    let group = verdict.as_ref().map(|v| v.1.clone()).unwrap_or_default();
    let cells = runs
        .iter()
        .enumerate()
        .map(|(i, r)| WorldCell {
            controller: controllers[i].clone(),
            summary: crate::verdict::summarise(r),
            against_first: crate::verdict::paired(r, &runs[0], seed ^ 0x5eed ^ i as u64),
            against_best: best.map(|b| crate::verdict::paired(r, &runs[b], seed ^ i as u64)),
        })
        .collect();
    WorldRow {
        scene: scene.to_string(),
        speed,
        worlds,
        best: best.map(|b| controllers[b].clone()),
        leading: group.iter().map(|&g| controllers[g].clone()).collect(),
        cells,
    }
}

/// A controller's runs on a row over `worlds` at `speed`, world by world (a world without its
/// cell has no runs).
pub fn runs_over(cells: &[Cell], worlds: &[String], speed: usize, controller: &str) -> crate::verdict::Runs {
    crate::verdict::Runs {
        worlds: worlds
            .iter()
            .map(|w| {
                cells
                    .iter()
                    .find(|x| &x.seq == w && x.speed == speed && x.controller == controller)
                    .map_or_else(Vec::new, runs_of)
            })
            .collect(),
    }
}

/// A cell's runs as `verdict` takes them: each repeat's all-pairs RMSE, `None` for a failed one.
fn runs_of(c: &Cell) -> Vec<Option<f64>> {
    if c.repeats.is_empty() {
        vec![if c.failed { None } else { c.rpe_trans_rmse_all }]
    } else {
        c.repeats.iter().map(|r| if r.failed { None } else { Some(r.rpe_trans_rmse_all) }).collect()
    }
}

/// Rows over worlds from a table's cells (scenes with at least two worlds), and their markdown.
pub fn world_rows(
    cells: &[Cell],
    seqs: &[String],
    speeds: &[usize],
    controllers: &[String],
) -> (Vec<WorldRow>, String) {
    let mut scenes: Vec<(String, Vec<String>)> = Vec::new();
    for s in seqs {
        if let Some(scene) = world_of(s) {
            match scenes.iter_mut().find(|(n, _)| n == scene) {
                Some((_, w)) => w.push(s.clone()),
                None => scenes.push((scene.to_string(), vec![s.clone()])),
            }
        }
    }
    scenes.retain(|(_, w)| w.len() >= 2);
    let mut out = Vec::new();
    let mut md = String::new();
    if scenes.is_empty() {
        return (out, md);
    }
    let labels: Vec<String> = controllers.iter().map(|c| label(c)).collect();
    let _ = write!(md, "\nOver worlds (sequences `<scene>-s<seed>`; `verdict`'s rule):\n\n| scene | speed | worlds | {} |\n|---|---|---|", labels.join(" | "));
    md += &"---|".repeat(controllers.len());
    md.push('\n');
    for (scene, worlds) in &scenes {
        for &speed in speeds {
            let runs: Vec<crate::verdict::Runs> =
                controllers.iter().map(|c| runs_over(cells, worlds, speed, c)).collect();
            let row = world_row(scene, speed, worlds.clone(), controllers, &runs);
            let _ = write!(md, "| {scene} | x{speed} | {} |", worlds.len());
            for c in &row.cells {
                let summary = &c.summary;
                let failed = if summary.worlds_failed > 0 {
                    format!(", {}/{} failed", summary.worlds_failed, summary.worlds)
                } else {
                    String::new()
                };
                let p = &c.against_first;
                let t = format!(
                    "{:.3} [{:.3}-{:.3}] ±{:.3}{failed}; vs {} {}/{}/{}",
                    summary.median,
                    summary.world_spread.0,
                    summary.world_spread.1,
                    summary.thread_spread / 2.0,
                    labels[0],
                    p.world_wins,
                    p.world_ties,
                    p.world_losses
                );
                let _ = write!(md, " {} |", row.marked(&c.controller, t));
            }
            md.push('\n');
            out.push(row);
        }
    }
    let _ = writeln!(
        md,
        "\nA cell: the median over worlds of each world's median run (a failed run counts as RMSE {FAILURE_RMSE}), [the lowest-highest world], ±half the median range of one world's runs (the judge's threads), the worlds failed, and world wins/ties/losses against {} (ties within {:.0}%). Bold: the lowest figure among controllers that failed in at most half the worlds; ≈: the leading group, every controller whose bootstrap {:.0}% interval against the best (worlds and runs resampled, {} times, seeded per row) reaches zero.",
        labels[0],
        crate::verdict::TIE * 100.0,
        crate::verdict::CONFIDENCE * 100.0,
        crate::verdict::RESAMPLES
    );
    (out, md)
}

/// What a row says: the controller with the lowest median RMSE, and the leading group, the
/// best and every controller one of whose runs came at or under the best's worst run (a failed
/// run counts as worst of all; a controller whose every run failed is never in it). With one run a cell (expo's deterministic VO) the group is the
/// best and its ties; with ORB-SLAM3's repeats, a controller outside it lost to the best on
/// every pair of runs, and one inside could have taken the row in another set of runs.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RowVerdict {
    pub seq: String,
    pub speed: usize,
    /// `None` when every controller failed.
    pub best: Option<String>,
    pub leading: Vec<String>,
}

/// A cell's RMSE over its runs, a failed run as infinite.
fn run_rmses(c: &Cell) -> Vec<f64> {
    runs_of(c).into_iter().map(|r| r.unwrap_or(f64::INFINITY)).collect()
}

/// Wall milliseconds a judged frame costs beyond ORB-SLAM3's pace (rendering, expo's VO beside
/// it, the judge's start and scoring): measured on the 2-core EPYC of 2026-12-24, 32 s for 900
/// frames at 512x384 with a 25 ms pace. expo's VO alone: about this much a frame at 256x192.
const FRAME_OVERHEAD_MS: f64 = 10.5;

/// `--plan`: the cells, those read back, the frames still to judge and the time they should
/// take, at the measured cost of a frame.
fn plan_text(
    a: &TableArgs,
    judge: &Judge,
    repeats: usize,
    data: &[Arc<SequenceData>],
    jobs: &[(usize, usize, &String)],
    kept: &[Option<Cell>],
) -> String {
    let todo: Vec<usize> = (0..jobs.len()).filter(|&j| kept[j].is_none()).collect();
    let frames: usize = todo.iter().map(|&j| data[jobs[j].0].brackets.len().div_ceil(jobs[j].1)).sum();
    let (runs, per_frame_ms) = match judge {
        Judge::Orbslam3(j) => (frames * repeats, j.period_ms + FRAME_OVERHEAD_MS),
        Judge::Expo => (frames, FRAME_OVERHEAD_MS),
    };
    let minutes = runs as f64 * per_frame_ms / 60_000.0;
    format!(
        "table {}: {} cells ({} sequences x {} speeds x {} controllers), {} read back from {}, {} to judge: {frames} frames, {runs} judged with {repeats} run(s) each, about {minutes:.0} min at {per_frame_ms:.1} ms a frame\n",
        a.out.display(),
        jobs.len(),
        a.seq.len(),
        a.speeds.len(),
        a.controllers.len(),
        jobs.len() - todo.len(),
        a.out.join("cells").display(),
        todo.len()
    )
}

/// The row's best (lowest median RMSE among the cells that did not fail) and its leading group
/// (`RowVerdict`), as indices into `row`.
pub fn leading_group(row: &[&Cell]) -> Option<(usize, Vec<usize>)> {
    let key = |c: &Cell| c.rpe_trans_rmse_all.unwrap_or(f64::INFINITY);
    let best = (0..row.len())
        .filter(|&i| !row[i].failed && row[i].rpe_trans_rmse_all.is_some_and(f64::is_finite))
        .min_by(|&x, &y| key(row[x]).total_cmp(&key(row[y])))?;
    let worst_of_best = run_rmses(row[best]).into_iter().fold(f64::NEG_INFINITY, f64::max);
    let group = (0..row.len())
        .filter(|&i| {
            // A cell that never tracked is never in it, even beside a best that once failed.
            let its_best = run_rmses(row[i]).into_iter().fold(f64::INFINITY, f64::min);
            i == best || (its_best.is_finite() && its_best <= worst_of_best)
        })
        .collect();
    Some((best, group))
}

/// The judges' agreement on one row.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Agreement {
    pub seq: String,
    pub speed: usize,
    /// Spearman's rank correlation of the controllers' RMSE by the two judges (failures rank
    /// last, ties share their mean rank); `None` when either judge ranks all alike.
    pub spearman: Option<f64>,
}

/// Ranks from 1, ties given their mean rank (infinities tie with each other, last).
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        for &k in &order[i..=j] {
            r[k] = (i + j) as f64 / 2.0 + 1.0;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation: Pearson's on the ranks.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let (va, vb): (f64, f64) = (ra.iter().map(|x| (x - ma).powi(2)).sum(), rb.iter().map(|y| (y - mb).powi(2)).sum());
    (va > 0.0 && vb > 0.0).then(|| cov / (va * vb).sqrt())
}

/// A controller's column name: a policy's file stem (models/drl-feat.safetensors: drl-feat), else the spec.
pub fn label(spec: &str) -> String {
    match spec.strip_prefix("policy:") {
        Some(p) => Path::new(p).file_stem().map_or(spec.to_string(), |s| s.to_string_lossy().into_owned()),
        None => spec.to_string(),
    }
}

/// A cell from an evaluation (expo's VO figures when it ran).
fn cell_of(seq: &str, speed: usize, spec: &str, run: &EvalRun) -> Cell {
    let s = &run.summary;
    let vo = s.vo.as_ref();
    // A NaN RMSE fails too.
    let failed = vo.is_none_or(|v| v.stays_lost || v.rpe_trans_rmse.is_nan() || v.rpe_trans_rmse > FAILURE_RMSE);
    Cell {
        seq: seq.to_string(),
        speed,
        controller: spec.to_string(),
        judge: JudgeKind::Expo,
        frames: s.frames,
        tracked_frames: vo.map(|v| s.frames - v.lost_pairs.min(s.frames)),
        new_maps: None,
        losses: None,
        rpe_trans_rmse_all: vo.map(|v| v.rpe_trans_rmse),
        rpe_trans_max_all: vo.map(|v| v.rpe_trans_max),
        rmse_spread: None,
        repeats: Vec::new(),
        expo_rpe_trans_rmse: vo.filter(|_| !failed).map(|v| v.rpe_trans_rmse),
        rpe_trans_max: vo.map(|v| v.rpe_trans_max),
        rpe_trans_rmse: vo.map(|v| v.rpe_trans_rmse),
        rpe_rot_rmse_deg: vo.map(|v| v.rpe_rot_rmse_deg),
        relocalisations: vo.map(|v| v.relocalisations),
        lost_pairs: vo.map(|v| v.lost_pairs),
        failed,
        mean_inliers: s.mean_inliers,
        on_target_fraction: s.on_target_fraction,
        reaction_frames: s.reaction_frames.clone(),
        settle_frames: s.settle_frames.clone(),
        ms_per_frame: s.ms_per_frame,
    }
}

/// ORB-SLAM3's repeats into a cell: the median repeat's figures, the spread, every repeat.
fn apply_scores(cell: &mut Cell, scores: Vec<Score>) {
    let m = judge::median(&scores).cloned();
    let ok: Vec<f64> = scores.iter().filter(|s| !s.failed).map(|s| s.rpe_trans_rmse_all).collect();
    cell.judge = JudgeKind::Orbslam3;
    cell.rmse_spread = (!ok.is_empty())
        .then(|| (ok.iter().copied().fold(f64::INFINITY, f64::min), ok.iter().copied().fold(0.0, f64::max)));
    if let Some(m) = m {
        cell.frames = m.frames;
        cell.tracked_frames = Some(m.tracked);
        cell.new_maps = Some(m.new_maps);
        cell.losses = Some(m.losses);
        cell.rpe_trans_rmse_all = Some(m.rpe_trans_rmse_all).filter(|v| v.is_finite());
        cell.rpe_trans_max_all = Some(m.rpe_trans_max_all).filter(|v| v.is_finite());
        cell.relocalisations = Some(m.relocalisations);
        cell.lost_pairs = None;
        cell.rpe_trans_max = m.rpe_trans_max;
        cell.rpe_trans_rmse = m.rpe_trans_rmse;
        cell.rpe_rot_rmse_deg = m.rpe_rot_rmse_deg;
        cell.failed = m.failed;
    }
    cell.repeats = scores;
}

/// `expo eval table`: every (sequence, speed, controller) evaluated in parallel (rayon), with a
/// progress bar; writes `table.md` (per sequence and speed a row, per controller "MAX / RMSE"
/// translation RPE and VO failures, the lowest RMSE of a row in bold, the controllers the judge
/// cannot tell from it marked "≈" (`leading_group`), "-" for a failure),
/// `table.json` (every cell), and `reaction.png` (frames to return on target after each step of
/// light, per controller, on the sequences that have steps). Returns the markdown and the cells.
pub fn table(a: &TableArgs) -> Result<(String, Vec<Cell>)> {
    use rayon::prelude::*;
    ensure!(!a.speeds.is_empty() && a.speeds.iter().all(|&s| s >= 1), "--speeds: each at least 1");
    let names: std::collections::BTreeSet<_> = a.seq.iter().map(|s| s.file_name()).collect();
    ensure!(names.len() == a.seq.len(), "--seq: two sequences share a folder name (rows are named by it)");
    let (judge, repeats) = a.judge.resolve()?;
    let data: Vec<Arc<SequenceData>> = a.seq.iter().map(|s| load_at(s, None, a.size)).collect::<Result<_>>()?;
    // Every controller builds on every sequence before anything runs: a bad name fails at once.
    for d in &data {
        for spec in &a.controllers {
            controller(spec, d)?;
        }
    }
    // A column (and the folder of its frames) is named by its label: no two alike.
    let mut seen = std::collections::BTreeSet::new();
    for spec in &a.controllers {
        ensure!(seen.insert(label(spec)), "--controllers: two share the column name `{}`", label(spec));
    }
    let jobs: Vec<(usize, usize, &String)> = (0..data.len())
        .flat_map(|i| a.speeds.iter().flat_map(move |&sp| a.controllers.iter().map(move |c| (i, sp, c))))
        .collect();
    // Cells judged before with the same inputs are read back (OUT/cells/<key>.json).
    let cache = a.out.join("cells");
    let settings = judge_settings(&judge, repeats)?;
    let digests: Vec<String> = a.seq.iter().map(|s| dir_digest(s)).collect::<Result<_>>()?;
    let keys: Vec<String> = jobs
        .iter()
        .map(|&(i, speed, spec)| cell_key(&digests[i], spec, a.size, speed, &settings))
        .collect::<Result<_>>()?;
    if !a.no_cache {
        std::fs::create_dir_all(&cache).with_context(|| format!("creating {}", cache.display()))?;
    }
    // Each kept cell read once, here: the count, the plan and the run below use what was read.
    let kept: Vec<Option<Cell>> = keys
        .iter()
        .map(|k| {
            if a.no_cache {
                return None;
            }
            let text = std::fs::read(cache.join(format!("{k}.json"))).ok()?;
            serde_json::from_slice(&text).ok()
        })
        .collect();
    let reused = kept.iter().flatten().count();
    if reused > 0 {
        eprintln!(
            "expo: {reused} of {} cells judged before with the same inputs, read back from {} (--no-cache judges them again)",
            jobs.len(),
            cache.display()
        );
    }
    if a.plan {
        return Ok((plan_text(a, &judge, repeats, &data, &jobs, &kept), Vec::new()));
    }
    // Frames for ORB-SLAM3 go where the user asked, else into a folder that goes when we do.
    let scratch = tempfile::tempdir().context("a temporary folder for the judge's frames")?;
    let frames_root = a.judge.save_frames.clone().unwrap_or_else(|| scratch.path().to_path_buf());
    let pb = crate::ui::progress(jobs.len(), "table");
    // Without a terminal (a script's log, a background run) the bar is hidden: a line per
    // judged cell instead, with the time left at the pace so far.
    let quiet_bar = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let started = Instant::now();
    let judged = std::sync::atomic::AtomicUsize::new(0);
    let to_judge = jobs.len() - reused;
    // `judged_now`: the cell just judged, none for one read back.
    let tick = |judged_now: Option<&str>| {
        pb.inc(1);
        if let (true, Some(what)) = (quiet_bar, judged_now) {
            let k = judged.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            let spent = started.elapsed().as_secs_f64() / 60.0;
            let left = spent / k as f64 * to_judge.saturating_sub(k) as f64;
            eprintln!(
                "table {}: {what}, {k} of {to_judge} judged, {spent:.1} min so far, about {left:.0} min left",
                a.out.display()
            );
        }
    };
    // With ORB-SLAM3, rendering and expo's VO run at the lowest priority beside its runs (which
    // its own thread starts at ours): the judge's verdict depends on the CPU it gets.
    let orbslam3 = matches!(judge, Judge::Orbslam3(_));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(rayon::current_num_threads())
        .thread_name(|i| format!("table-{i}"))
        .start_handler(move |_| {
            if orbslam3 {
                judge::lower_this_threads_priority();
            }
        })
        .build()
        .map_err(std::io::Error::other)
        .context("the table's worker threads")?;
    let cells: Vec<Cell> = pool.install(|| {
        jobs.par_iter()
            .zip(&keys)
            .zip(&kept)
            .map(|((&(i, speed, spec), key), kept)| -> Result<Cell> {
                let seq = a.seq[i].file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                if let Some(c) = kept {
                    // The same inputs under another folder name: the row is named by this one.
                    let c = Cell { seq, ..c.clone() };
                    tick(None);
                    return Ok(c);
                }
                let d = &data[i];
                let (mut c, side) = controller(spec, d)?;
                let cfg = EvalConfig {
                    speed,
                    state_size: side,
                    // expo's VO runs beside ORB-SLAM3 too: the judges' agreement.
                    vo: true,
                    keep_all_frames: orbslam3 || a.judge.save_frames.is_some(),
                    ..config(speed, RewardKind::Stat)?
                };
                let run = evaluate(d, c.as_mut(), &cfg)
                    .with_context(|| format!("evaluating {spec} on {} at x{speed}", a.seq[i].display()))?;
                let dir = frames_root.join(format!("{seq}-x{speed}")).join(label(spec).replace([':', '/'], "_"));
                if cfg.keep_all_frames {
                    judge::save_frames(&dir, &run, d.intrinsics.as_ref())?;
                }
                let mut cell = cell_of(&seq, speed, spec, &run);
                if let Judge::Orbslam3(j) = &judge {
                    ensure!(d.intrinsics.is_some(), "{}: no camera.txt for ORB-SLAM3", a.seq[i].display());
                    let scores = judge::judge_run(j, &dir, &run, &a.seq[i], repeats)?;
                    apply_scores(&mut cell, scores);
                    if a.judge.save_frames.is_none() {
                        // Judged: the frames need not wait for the whole table (GBs at 512x384).
                        let _ = std::fs::remove_dir_all(&dir);
                    }
                }
                if !a.no_cache {
                    // Written whole (a temporary file renamed): a kill leaves a cell or none.
                    let f = cache.join(format!("{key}.json"));
                    let tmp = cache.join(format!("{key}.tmp{}", std::process::id()));
                    std::fs::write(&tmp, serde_json::to_vec(&cell)?)
                        .and_then(|_| std::fs::rename(&tmp, &f))
                        .with_context(|| format!("keeping the cell in {}", f.display()))?;
                }
                tick(Some(&format!("{seq} x{speed} {}", label(spec))));
                Ok(cell)
            })
            .collect::<Result<_>>()
    })?;
    pb.finish_and_clear();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let labels: Vec<String> = a.controllers.iter().map(|c| label(c)).collect();
    let mut md = format!("| sequence | speed | {} | no motion |\n|---|---|", labels.join(" | "));
    md += &"---|".repeat(a.controllers.len() + 1);
    md.push('\n');
    let mut no_motion = Vec::new();
    let mut rows = Vec::new();
    for (seq, d) in a.seq.iter().zip(&data) {
        let name = seq.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        for &speed in &a.speeds {
            let row: Vec<&Cell> = cells.iter().filter(|c| c.seq == name && c.speed == speed).collect();
            let verdict = leading_group(&row);
            let best = verdict.as_ref().map(|v| v.0);
            let group = verdict.as_ref().map(|v| v.1.clone()).unwrap_or_default();
            rows.push(RowVerdict {
                seq: name.clone(),
                speed,
                best: best.map(|i| row[i].controller.clone()),
                leading: group.iter().map(|&i| row[i].controller.clone()).collect(),
            });
            let _ = write!(md, "| {name} | x{speed} |");
            for (i, c) in row.iter().enumerate() {
                // The leading group shows its spread: the runs that could reorder it.
                let spread = match c.rmse_spread {
                    Some((lo, hi)) if c.repeats.len() > 1 && group.contains(&i) => format!(" [{lo:.3}-{hi:.3}]"),
                    _ => String::new(),
                };
                let text = match (c.failed, c.rpe_trans_max_all, c.rpe_trans_rmse_all) {
                    (false, Some(mx), Some(rm)) => {
                        let t = match c.judge {
                            JudgeKind::Expo => format!("{mx:.3} / {rm:.3} ({} reloc)", c.relocalisations.unwrap_or(0)),
                            JudgeKind::Orbslam3 => format!(
                                "{mx:.3} / {rm:.3} ({}/{} tracked, {} lost, {} maps; tracked pairs {:.3})",
                                c.tracked_frames.unwrap_or(0),
                                c.frames,
                                c.losses.unwrap_or(0),
                                1 + c.new_maps.unwrap_or(0),
                                c.rpe_trans_rmse.unwrap_or(f64::NAN)
                            ),
                        };
                        mark(format!("{t}{spread}"), best == Some(i), group.contains(&i))
                    }
                    _ if c.judge == JudgeKind::Orbslam3 => {
                        let mark = if group.contains(&i) { "≈ " } else { "" };
                        format!("{mark}- ({}/{} tracked){spread}", c.tracked_frames.unwrap_or(0), c.frames)
                    }
                    _ => "-".into(),
                };
                let _ = write!(md, " {text} |");
            }
            // The RPE of a trajectory that never moves: what a VO whose RMSE comes close to it
            // has told about the motion.
            let still = d.poses.as_ref().filter(|p| !p.is_empty()).map(|p| {
                let shown: Vec<_> = p.iter().step_by(speed).copied().collect();
                let (rm, mx, _, _) = sim::eval::relative_pose_error(&shown, &vec![shown[0]; shown.len()]);
                no_motion.push(NoMotion { seq: name.clone(), speed, rpe_trans_max: mx, rpe_trans_rmse: rm });
                format!("{mx:.3} / {rm:.3}")
            });
            let _ = writeln!(md, " {} |", still.unwrap_or_else(|| "-".into()));
        }
    }
    let agreement: Vec<Agreement> = match judge {
        Judge::Expo => Vec::new(),
        Judge::Orbslam3(_) => {
            let mut out = Vec::new();
            for seq in &a.seq {
                let name = seq.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                for &speed in &a.speeds {
                    let row: Vec<&Cell> = cells.iter().filter(|c| c.seq == name && c.speed == speed).collect();
                    let orb: Vec<f64> = row
                        .iter()
                        .map(|c| if c.failed { f64::INFINITY } else { c.rpe_trans_rmse_all.unwrap_or(f64::INFINITY) })
                        .collect();
                    let own: Vec<f64> = row.iter().map(|c| c.expo_rpe_trans_rmse.unwrap_or(f64::INFINITY)).collect();
                    out.push(Agreement { seq: name.clone(), speed, spearman: spearman(&orb, &own) });
                }
            }
            out
        }
    };
    if !agreement.is_empty() {
        let list: Vec<String> = agreement
            .iter()
            .map(|g| format!("{} x{} {}", g.seq, g.speed, g.spearman.map_or("-".into(), |r| format!("{r:.2}"))))
            .collect();
        let _ = writeln!(
            md,
            "\nAgreement of expo's own VO with ORB-SLAM3 (Spearman rank correlation of the controllers' RMSE, failures last): {}.",
            list.join(", ")
        );
    }
    if repeats > 1 {
        let list: Vec<String> = rows
            .iter()
            .map(|r| {
                let names: Vec<String> = r.leading.iter().map(|c| label(c)).collect();
                format!("{} x{}: {}", r.seq, r.speed, if names.is_empty() { "-".into() } else { names.join(", ") })
            })
            .collect();
        let _ = writeln!(
            md,
            "\nLeading groups (the controllers {repeats} runs a cell cannot order against the best): {}.",
            list.join("; ")
        );
    }
    let seq_names: Vec<String> =
        a.seq.iter().map(|s| s.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()).collect();
    let (worlds, worlds_md) = world_rows(&cells, &seq_names, &a.speeds, &a.controllers);
    md += &worlds_md;
    let (judge_kind, period_ms, jobs, vocabulary) = match &judge {
        Judge::Expo => (JudgeKind::Expo, None, None, None),
        Judge::Orbslam3(j) => {
            (JudgeKind::Orbslam3, Some(j.period_ms), Some(j.jobs), Some(j.vocabulary.display().to_string()))
        }
    };
    match judge_kind {
        JudgeKind::Expo => {
            let _ = writeln!(
                md,
                "\nJudge: expo's VO. Translation RPE MAX / RMSE (m, the VO's scale fitted to ground truth per 10 frames of each map segment), relocalisations (maps made again after losing track); \"-\": a failure (RMSE over {FAILURE_RMSE}, lost over half the run, or no VO). \"no motion\": the RPE of a camera estimated never to move, for scale."
            );
        }
        JudgeKind::Orbslam3 => {
            let _ = writeln!(
                md,
                "\nJudge: ORB-SLAM3 v1.0 monocular, the median of {repeats} runs a cell (frames {}x{}, one handed over per {} ms, {} run(s) at a time, the table's other work at the lowest priority). Translation RPE MAX / RMSE (m) over every consecutive pair, a pair not tracked within one map counted as no motion (the row's ranking; the no-motion column is this figure for a VO that never tracks), each map's scale fitted once to ground truth; frames tracked, times lost, maps, and the RMSE over the tracked pairs alone; the lowest median RMSE of a row in bold; \"≈\": the leading group, a controller one of whose runs came at or under the best's worst run, which another set of runs could make the best ([lowest-highest RMSE over the runs] on each of them). \"-\": a failure (a crash, RMSE over {FAILURE_RMSE}, or tracked on no more than half the frames). \"no motion\": the RPE of a camera estimated never to move, for scale.",
                data.first().map_or(0, |d| d.work_size.0),
                data.first().map_or(0, |d| d.work_size.1),
                period_ms.unwrap_or(0.0),
                jobs.unwrap_or(1)
            );
        }
    }
    std::fs::write(a.out.join("table.md"), &md).context("writing table.md")?;
    let doc = TableJson {
        judge: judge_kind,
        repeats,
        judge_period_ms: period_ms,
        judge_jobs: jobs,
        vocabulary,
        frame_size: data.first().map(|d| d.work_size),
        cells: cells.clone(),
        no_motion,
        agreement,
        rows,
        worlds,
    };
    std::fs::write(a.out.join("table.json"), serde_json::to_string_pretty(&doc)?).context("writing table.json")?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A cell judged by ORB-SLAM3 with these runs' RMSE (`None`: a failed run).
    fn judged(name: &str, runs: &[Option<f64>]) -> Cell {
        let mut c = Cell {
            seq: "s".into(),
            speed: 1,
            controller: name.into(),
            judge: JudgeKind::Expo,
            frames: 100,
            tracked_frames: None,
            new_maps: None,
            losses: None,
            rpe_trans_rmse_all: None,
            rpe_trans_max_all: None,
            rmse_spread: None,
            repeats: Vec::new(),
            expo_rpe_trans_rmse: None,
            rpe_trans_max: None,
            rpe_trans_rmse: None,
            rpe_rot_rmse_deg: None,
            relocalisations: None,
            lost_pairs: None,
            failed: true,
            mean_inliers: 0.0,
            on_target_fraction: 0.0,
            reaction_frames: Vec::new(),
            settle_frames: Vec::new(),
            ms_per_frame: 0.0,
        };
        let scores = runs
            .iter()
            .map(|r| match r {
                None => Score::crash(100, "lost".into(), 1.0),
                Some(v) => Score {
                    tracked: 100,
                    rpe_trans_rmse: Some(*v),
                    rpe_trans_max: Some(*v),
                    rpe_trans_rmse_all: *v,
                    rpe_trans_max_all: *v,
                    failed: false,
                    crashed: None,
                    ..Score::crash(100, String::new(), 1.0)
                },
            })
            .collect();
        apply_scores(&mut c, scores);
        c
    }

    #[test]
    fn the_leading_group_holds_what_the_runs_cannot_order() {
        let row = [
            judged("a", &[Some(0.050), Some(0.060), Some(0.070)]),
            // Median 0.055 under a's 0.060: the best.
            judged("b", &[Some(0.040), Some(0.055), Some(0.090)]),
            // Its best run, 0.085, is under b's worst: in the group.
            judged("c", &[Some(0.085), Some(0.100), Some(0.110)]),
            // Every run over b's worst: out.
            judged("d", &[Some(0.095), Some(0.100), Some(0.120)]),
            // A failure by its median, but one run at 0.080: in the group.
            judged("e", &[None, Some(0.080), None]),
            judged("f", &[None, None, None]),
        ];
        let refs: Vec<&Cell> = row.iter().collect();
        assert_eq!(leading_group(&refs), Some((1, vec![0, 1, 2, 4])));
        // A best with a failed run cannot be told from anything that ever tracked, and still
        // from what never did.
        let row = [
            judged("a", &[Some(0.05), Some(0.06), None]),
            judged("b", &[Some(0.5), Some(0.6), Some(0.7)]),
            judged("c", &[None, None, None]),
        ];
        let refs: Vec<&Cell> = row.iter().collect();
        assert_eq!(leading_group(&refs), Some((0, vec![0, 1])));
        // One run a cell: the best and its ties alone.
        let row = [judged("a", &[Some(0.05)]), judged("b", &[Some(0.05)]), judged("c", &[Some(0.051)])];
        let refs: Vec<&Cell> = row.iter().collect();
        assert_eq!(leading_group(&refs), Some((0, vec![0, 1])));
        let row = [judged("a", &[None]), judged("b", &[None, None])];
        let refs: Vec<&Cell> = row.iter().collect();
        assert_eq!(leading_group(&refs), None);
    }

    #[test]
    fn the_size_flags_default_is_the_working_size() {
        assert_eq!(crate::ui::parse_size(WORK_SIZE_ARG).unwrap(), WORK_SIZE);
    }

    #[test]
    fn spearman_on_ranks_with_ties_and_failures() {
        assert_eq!(spearman(&[0.1, 0.2, 0.3], &[1.0, 2.0, 3.0]), Some(1.0));
        assert_eq!(spearman(&[0.1, 0.2, 0.3], &[3.0, 2.0, 1.0]), Some(-1.0));
        // Failures (infinite) tie last: [1, 2, 3.5, 3.5] against [1, 2, 3, 4].
        let r = spearman(&[0.1, 0.2, f64::INFINITY, f64::INFINITY], &[0.1, 0.2, 0.3, 0.4]).unwrap();
        assert!((r - 0.9486832980505138).abs() < 1e-12, "{r}");
        assert_eq!(spearman(&[1.0, 1.0], &[1.0, 2.0]), None);
    }
}
