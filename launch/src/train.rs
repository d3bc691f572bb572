//! `expo train --local`: environment and learner in one process, with a progress bar, CSVs of
//! episode returns and losses, a PNG training curve, checkpoints and the final policy.
//! `expo train --launch FILE.toml`: the distributed trainer (see `cluster`).

use agent::replay::Quant;
use agent::trainer::{TrainConfig, Trainer};
use agent::Precision;
use anyhow::Context;
use clap::Args;
use evaluation::plot::{line_chart, Series};
use sim::env::SequenceData;
use sim::reward::{RewardConfig, RewardKind};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Run environment and learner in this process.
    #[arg(long, conflicts_with = "launch")]
    pub local: bool,
    /// Start the local cluster a launch file describes (learner and actors over Zenoh) and
    /// supervise it; outputs go to --out.
    #[arg(long, value_name = "FILE.toml")]
    pub launch: Option<PathBuf>,
    /// With --launch: stop after this many updates (default: the file's train.updates).
    #[arg(long)]
    pub budget_updates: Option<u64>,
    /// With --launch: stop after this many minutes.
    #[arg(long)]
    pub budget_minutes: Option<f64>,
    /// Training sequence(s) for --local; episodes pick one at random.
    #[arg(long)]
    pub seq: Vec<PathBuf>,
    /// A TOML file of `TrainConfig` (see `expo train --print-config`); flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// The reward the policy learns from.
    #[arg(long, value_enum)]
    pub reward: Option<RewardKind>,
    /// Updates to run.
    #[arg(long)]
    pub updates: Option<u64>,
    /// Random transitions before the first update.
    #[arg(long)]
    pub warmup: Option<u64>,
    #[arg(long)]
    pub batch: Option<usize>,
    /// Network input side (pixels); the environment renders at this size.
    #[arg(long)]
    pub input: Option<usize>,
    /// Hidden width of the fully connected layers.
    #[arg(long)]
    pub hidden: Option<usize>,
    /// Convolution channels, e.g. 32,64,64.
    #[arg(long, value_delimiter = ',')]
    pub channels: Option<Vec<usize>>,
    #[arg(long)]
    pub lr: Option<f64>,
    /// Compute precision of the SAC update: auto (the default: bfloat16 where the CPU has
    /// bfloat16 units, AVX512-BF16 or AMX, float32 elsewhere), f32, or bf16 (warned about where
    /// it is emulated: 13-14 times slower than float32 on an AMD EPYC with AVX2).
    #[arg(long, value_enum)]
    pub precision: Option<Precision>,
    /// libtorch threads.
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub episode_len: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Frames in the replay buffer as 8 or 16 bits.
    #[arg(long, value_enum)]
    pub replay_quant: Option<Quant>,
    #[arg(long)]
    pub replay_capacity: Option<usize>,
    /// Output folder: returns.csv, losses.csv, training.png, policy.safetensors, checkpoints/.
    #[arg(long, default_value = "out/train")]
    pub out: PathBuf,
    /// Continue a run from the newest checkpoint in DIR/checkpoints (DIR: --out's folder when
    /// left out). With --launch runs, the launch file and the update budget are the run's own
    /// (DIR/launch-file.toml, DIR/run.json), so `expo train --resume DIR` alone continues a run
    /// stopped or killed anywhere, here or on another machine; the update count, the curves and
    /// the frame and episode counts go on from the checkpoint.
    #[arg(long, value_name = "DIR", num_args = 0..=1)]
    pub resume: Option<Option<PathBuf>>,
}

/// What `expo train --launch` keeps beside a run so that `--resume` needs nothing else.
#[derive(serde::Serialize, serde::Deserialize, Debug, Clone, PartialEq)]
pub struct RunRecord {
    /// The update budget the run was started with (the launch file's, or --budget-updates).
    pub budget_updates: u64,
    /// The launch file it was started from, as given.
    pub launch_file: PathBuf,
    /// Each start's update count: 0 for the first, then where each resume took up.
    pub starts: Vec<u64>,
}

impl RunRecord {
    fn write(&self, path: &Path) -> anyhow::Result<()> {
        Ok(agent::checkpoint::write_atomic(path, serde_json::to_string_pretty(self)?.as_bytes())?)
    }
}

/// The file the launch's configuration is kept in, inside the run's folder.
pub const RUN_LAUNCH_FILE: &str = "launch-file.toml";
/// The run's record.
pub const RUN_RECORD: &str = "run.json";

impl TrainArgs {
    /// The run's folder: --resume's DIR when given, else --out.
    pub fn out_dir(&self) -> anyhow::Result<PathBuf> {
        match &self.resume {
            Some(Some(d)) => {
                let default_out = Path::new("out/train");
                anyhow::ensure!(
                    self.out == *d || self.out == default_out,
                    "--resume {} and --out {} name two folders: give one",
                    d.display(),
                    self.out.display()
                );
                Ok(d.clone())
            }
            _ => Ok(self.out.clone()),
        }
    }
}

/// The launch file and update budget of a `--launch` start or resume, after the checks that keep
/// two runs out of one folder; writes the run's record.
fn launch_plan(a: &TrainArgs, out: &Path) -> anyhow::Result<(PathBuf, u64, Option<u64>)> {
    let record_path = out.join(RUN_RECORD);
    let kept = out.join(RUN_LAUNCH_FILE);
    let at = agent::checkpoint::latest_updates(&out.join("checkpoints"))?;
    if a.resume.is_none() {
        let file = a.launch.clone().context("--launch FILE.toml")?;
        if let Some(u) = at {
            anyhow::bail!(
                "{} holds a run checkpointed at update {u}: `expo train --resume {}` continues it; another --out starts a new one",
                out.display(),
                out.display()
            );
        }
        let cfg = node::cluster::ClusterConfig::read(&file)?;
        // Kept as resolved (relative paths made the launch file's), so the copy in OUT names the
        // same scenes, keys and prior as the file did.
        let text = format!(
            "# {} as `expo train --launch` resolved it at the run's start.\n{}",
            file.display(),
            toml::to_string(&cfg).context("writing the launch file's copy")?
        );
        node::cluster::ClusterConfig::parse(&text, &kept).context("the launch file's copy does not read back")?;
        let budget = a.budget_updates.unwrap_or(cfg.train.updates);
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        agent::checkpoint::write_atomic(&kept, text.as_bytes())?;
        RunRecord { budget_updates: budget, launch_file: file, starts: vec![0] }.write(&record_path)?;
        return Ok((kept, budget, None));
    }
    let u = at.with_context(|| {
        format!(
            "{}: no checkpoint to resume from (a run checkpoints every train.checkpoint_every updates and learner.checkpoint_every_s seconds; one stopped before its first starts again with --launch)",
            out.join("checkpoints").display()
        )
    })?;
    let text = std::fs::read_to_string(&record_path)
        .with_context(|| format!("reading {} (not a run of `expo train --launch`?)", record_path.display()))?;
    let mut record: RunRecord =
        serde_json::from_str(&text).with_context(|| format!("{}: not a run record", record_path.display()))?;
    // A launch file given again wins (a run moved to a machine whose paths differ); else the kept copy.
    let file = a.launch.clone().unwrap_or_else(|| kept.clone());
    node::cluster::ClusterConfig::read(&file)?;
    if let Some(b) = a.budget_updates {
        record.budget_updates = b;
    }
    record.starts.push(u);
    record.write(&record_path)?;
    Ok((file, record.budget_updates, Some(u)))
}

/// The configuration after the file and the flags.
pub fn config(a: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut c = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<TrainConfig>(&text)
                .with_context(|| format!("{}: not a valid training configuration", p.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(kind) = a.reward {
        c.env.reward = RewardConfig { kind, ..c.env.reward.clone() };
    }
    macro_rules! set {
        ($field:expr, $v:expr) => {
            if let Some(v) = $v {
                $field = v;
            }
        };
    }
    set!(c.updates, a.updates);
    set!(c.warmup, a.warmup);
    set!(c.sac.batch, a.batch);
    set!(c.sac.net.hidden, a.hidden);
    set!(c.sac.lr, a.lr);
    set!(c.sac.threads, a.threads);
    set!(c.env.episode_len, a.episode_len);
    set!(c.seed, a.seed);
    set!(c.replay.capacity, a.replay_capacity);
    if let Some(ch) = &a.channels {
        let ch: [usize; 3] =
            ch.as_slice().try_into().map_err(|_| anyhow::anyhow!("--channels takes three numbers, e.g. 32,64,64"))?;
        c.sac.net.channels = ch;
    }
    if let Some(n) = a.input {
        c.sac.net.input = n;
    }
    if let Some(p) = a.precision {
        c.sac.precision = p;
    }
    if let Some(q) = a.replay_quant {
        c.replay.quant = q;
    }
    // The environment renders, and the replay stores, what the network takes.
    c.env.state_size = c.sac.net.input;
    c.env.frame_stack = c.sac.net.frames;
    c.replay.side = c.sac.net.input;
    c.replay.frames = c.sac.net.frames;
    c.validate()?;
    Ok(c)
}

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    if a.launch.is_some() || (a.resume.is_some() && !a.local) {
        if let (Some(file), true) = (&a.launch, a.print_config) {
            print!("{}", node::cluster::ClusterConfig::read(file)?.to_toml());
            return Ok(());
        }
        let out = a.out_dir()?;
        let (file, budget, resumed_at) = launch_plan(&a, &out)?;
        if let Some(u) = resumed_at {
            eprintln!("expo: resuming {} at update {u} of {budget}", out.display());
        }
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let s = stop.clone();
        ctrlc::set_handler(move || s.store(true, std::sync::atomic::Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
        let opts = launcher::LaunchOptions {
            file,
            out,
            budget_updates: Some(budget),
            budget_minutes: a.budget_minutes,
            progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            resumed_at,
        };
        let status = Arc::new(std::sync::Mutex::new(launcher::LaunchStatus::default()));
        let s = launcher::launch(&opts, stop, status)?;
        println!(
            "{}: {} updates in {:.0} s; policy {}, curves {}",
            s.reason,
            s.updates,
            s.elapsed_s,
            s.policy.display(),
            s.plot.display()
        );
        return Ok(());
    }
    if !a.local {
        anyhow::bail!("expo train needs --local (one process) or --launch FILE.toml (learner and actors over Zenoh)");
    }
    anyhow::ensure!(!a.seq.is_empty(), "--local needs at least one --seq");
    let a = TrainArgs { out: a.out_dir()?, ..a };
    let cfg = config(&a)?;
    if a.print_config {
        print!("{}", toml::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let summary = train(&a, cfg)?;
    println!("{summary}");
    Ok(())
}

/// Training sequences at the working size (256x192), each error naming its folder.
pub fn load_sequences(seqs: &[PathBuf]) -> anyhow::Result<Vec<Arc<SequenceData>>> {
    seqs.iter()
        .map(|s| {
            SequenceData::load(s, (256, 192), None).map(Arc::new).with_context(|| format!("loading {}", s.display()))
        })
        .collect()
}

/// Trains and writes all outputs; returns a one-line summary.
pub fn train(a: &TrainArgs, cfg: TrainConfig) -> anyhow::Result<String> {
    let data = load_sequences(&a.seq)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    std::fs::write(a.out.join("config.toml"), toml::to_string_pretty(&cfg)?).context("writing config.toml")?;
    let ckpt = a.out.join("checkpoints");
    let mut t = Trainer::new(&data, cfg.clone())?;
    if a.resume.is_some() && t.resume(&ckpt)? {
        tracing::info!("resumed at update {} (step {})", t.sac.updates, t.steps);
    }
    let pb = evaluation::ui::progress(cfg.updates as usize, "training");
    pb.set_position(t.sac.updates);
    let mut last_ret = f64::NAN;
    t.run(Some(&ckpt), &mut |t| {
        pb.set_position(t.sac.updates);
        if let Some(e) = t.episode_log.last() {
            last_ret = e.ret;
        }
        pb.set_message(format!("ret {last_ret:.1}"));
    })?;
    pb.finish_and_clear();
    write_outputs(&t, &a.out)?;
    let w = t.weights();
    w.write(&a.out.join("policy.safetensors"))?;
    Ok(format!(
        "{} updates, {} steps, {} episodes, samples/insert {:.2}; policy {} (version {})",
        t.sac.updates,
        t.steps,
        t.episodes,
        t.limiter.achieved(t.replay.inserted()),
        a.out.join("policy.safetensors").display(),
        w.version
    ))
}

fn write_outputs(t: &Trainer, out: &Path) -> anyhow::Result<()> {
    /// One row of the local trainer's returns.csv.
    #[derive(serde::Serialize)]
    struct ReturnRow {
        episode: u64,
        steps: u64,
        updates: u64,
        length: u64,
        #[serde(rename = "return")]
        ret: f64,
        mean_intensity: f64,
    }
    evaluation::plot::write_csv(
        &out.join("returns.csv"),
        t.episode_log.iter().map(|e| ReturnRow {
            episode: e.episode,
            steps: e.steps,
            updates: e.updates,
            length: e.length,
            ret: e.ret,
            mean_intensity: e.mean_intensity,
        }),
    )?;
    evaluation::plot::write_csv(
        &out.join("losses.csv"),
        t.update_log.iter().map(|(u, s)| agent::sac::LossRow::new(*u, s)),
    )?;
    let per_step = Series {
        name: "return per step".into(),
        points: t.episode_log.iter().map(|e| (e.steps as f64, e.ret / e.length.max(1) as f64)).collect(),
    };
    let intensity = Series {
        name: "mean intensity".into(),
        points: t.episode_log.iter().map(|e| (e.steps as f64, e.mean_intensity)).collect(),
    };
    line_chart(
        &out.join("training.png"),
        "training episodes",
        "environment steps",
        "per-step return / intensity",
        &[per_step, intensity],
        false,
    )?;
    Ok(())
}
