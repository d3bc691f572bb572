//! The `expo` command line. Each subcommand is a function from typed arguments to a result that
//! tests call directly; `run` only dispatches and prints.

use evaluation::{eval, results, vo};
pub mod crf;
pub mod dataset;
pub mod imitate;
pub mod keys;
pub mod policy;
pub mod record;
pub mod sim;
pub mod tls;
pub mod train;

use clap::{Args, Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "expo", version, about = "Learned camera exposure control: datasets, simulator, training, camera")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Bracketed datasets: generate, import, check.
    #[command(subcommand)]
    Dataset(dataset::DatasetCmd),
    /// Camera response curves: calibrate from brackets, validate against them.
    #[command(subcommand)]
    Crf(crf::CrfCmd),
    /// The photometric simulator.
    #[command(subcommand)]
    Sim(sim::SimCmd),
    /// Run exposure controllers over a sequence and measure them.
    Eval(EvalCmd),
    /// Visual odometry's parts: `vocabulary` (ORB-SLAM3's bag of words, from training scenes).
    #[command(subcommand)]
    Vo(vo::VoCmd),
    /// Train a policy: `--local` (one process) or `--launch FILE.toml` (learner and actors
    /// over Zenoh).
    Train(train::TrainArgs),
    /// A policy that copies a classical controller (Zhang 2024 by default) from single frames:
    /// behaviour cloning in the agents' network, written as a policy file.
    Imitate(imitate::ImitateArgs),
    /// The whole loop on one machine: a learner, its actors, a dataset store and a simulated
    /// robot that collects bursts, uploads them and runs the newest weights (a launch file whose
    /// `[camera]` collects, configs/loop.toml by default); a line per round: data in, updates,
    /// the version deployed, the robot's on-target share.
    Loop(LoopArgs),
    /// Watch a running cluster: every node's role, rates, returns, versions, lag and drops.
    Monitor(monitor::monitor::MonitorArgs),
    /// A Zenoh router (Zenoh's own router mode) for nodes on other hosts to join in client mode
    /// (`--mode client --connect tcp/ROUTER:7447`, or `mode = "client"` in the launch file).
    Router(RouterArgs),
    /// Record a camera node's frames from the bus: to FILE.mcap (ROS 2 profile) or a folder
    /// in the paper's layout.
    Record(record::RecordArgs),
    /// Policy files: act on recorded stacks, export from checkpoints, inspect, publish (signed)
    /// to running camera nodes.
    #[command(subcommand)]
    Policy(policy::PolicyCmd),
    /// Signing keys: `generate` a pair (a learner's for its weights, a robot's for its uploads).
    #[command(subcommand)]
    Keys(keys::KeysCmd),
    /// Certificates for Zenoh's mutual TLS: `init` a CA and one certificate per node name.
    #[command(subcommand)]
    Tls(TlsCmd),
    /// Benchmarks of the hot paths, as one JSON object of named figures.
    Bench(::bench::BenchArgs),
    /// One host's part of `expo bench cluster` (started by it on each host of the bed).
    #[command(hide = true)]
    BenchNode(::bench::cluster::BenchNodeArgs),
    /// Structure-aware fuzzing of every parser of outside input (wire messages, weights, cam0,
    /// pcalib, g_func, launch files); fails when an input panics.
    Fuzz(fuzz::FuzzArgs),
}

#[derive(clap::Args, Debug)]
pub struct LoopArgs {
    /// The launch file (its `[camera]` names a `sim:` camera and `collect`).
    #[arg(long, default_value = "configs/loop.toml")]
    pub launch: std::path::PathBuf,
    /// Outputs: the learner's (policy, curves, checkpoints), OUT/dataset (the store), OUT/spool
    /// (the robot's), OUT/keys, OUT/logs.
    #[arg(long, default_value = "runs/loop")]
    pub out: std::path::PathBuf,
    /// Stop after this many minutes (default: the learner's update budget).
    #[arg(long)]
    pub budget_minutes: Option<f64>,
    #[arg(long)]
    pub budget_updates: Option<u64>,
}

#[derive(clap::Args, Debug)]
pub struct RouterArgs {
    /// Endpoints to listen on (repeatable), e.g. `tcp/0.0.0.0:7447`.
    #[arg(long, default_value = "tcp/0.0.0.0:7447")]
    pub listen: Vec<String>,
    /// A Zenoh JSON5 configuration (TLS, access control: see configs/zenoh/); `--listen`
    /// replaces its endpoints.
    #[arg(long)]
    pub zenoh_config: Option<std::path::PathBuf>,
}

#[derive(Subcommand, Debug)]
pub enum TlsCmd {
    /// A CA (made once, reused) and a certificate per name, each for listening and connecting:
    /// DIR/ca.pem, DIR/NAME.pem, DIR/NAME.key (see configs/zenoh/robot-mtls.json5).
    Init(tls::TlsInitArgs),
}

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalCmd {
    #[command(subcommand)]
    pub sub: Option<EvalSub>,
    #[command(flatten)]
    pub run: eval::EvalArgs,
}

#[derive(Subcommand, Debug)]
pub enum EvalSub {
    /// Several controllers on one sequence: shared charts, a markdown table, an image strip.
    Compare(eval::CompareArgs),
    /// The paper's comparison table: every controller on every sequence at every speed, VO
    /// relative pose error MAX / RMSE, failures, reaction times; markdown and JSON.
    Table(eval::TableArgs),
    /// The verdict of one or more tables (their table.json) as a page: rows over worlds, the
    /// leading groups, the held exposures, each controller's record; with `--again`, whether a
    /// second run of the same command contradicts the first (`crate::results`).
    Results(results::ResultsArgs),
    /// How each reward ranks the runs a judged table ranked: every controller of its worlds run
    /// again under each reward, Spearman's rho with the judge per world and the share of
    /// kept-vs-rejected pairs it orders as the judge does (`evaluation::rewards`).
    Rewards(evaluation::rewards::RewardsArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Dataset(c) => dataset::run(c),
        Command::Crf(c) => crf::run(c),
        Command::Sim(c) => sim::run(c),
        Command::Eval(c) => Ok(match c.sub {
            Some(EvalSub::Table(a)) => eval::run_table(&a),
            Some(EvalSub::Compare(a)) => eval::run_compare(&a),
            Some(EvalSub::Results(a)) => results::run(&a),
            Some(EvalSub::Rewards(a)) => evaluation::rewards::run(&a),
            None => eval::run_one(&c.run),
        }?),
        Command::Vo(c) => Ok(vo::run(c)?),
        Command::Train(a) => train::run(a),
        Command::Imitate(a) => imitate::run(a),
        Command::Policy(c) => policy::run(c),
        Command::Keys(c) => keys::run(c),
        Command::Tls(TlsCmd::Init(a)) => tls::run(a),
        Command::Bench(a) => ::bench::run(a),
        Command::BenchNode(a) => ::bench::cluster::node(a),
        Command::Loop(a) => run_loop(a),
        Command::Monitor(a) => monitor::monitor::run(a),
        Command::Record(a) => record::run(a),
        Command::Router(a) => {
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let st = stop.clone();
            ctrlc::set_handler(move || st.store(true, std::sync::atomic::Ordering::Relaxed))?;
            eprintln!("expo: router on {} (Ctrl-C to stop)", a.listen.join(", "));
            bus::run_router(&a.listen, a.zenoh_config.as_deref(), &stop)?;
            Ok(())
        }
        Command::Fuzz(a) => fuzz::run(a),
    }
}

/// `expo loop`: the launcher on a launch file whose camera collects, printing its rounds.
fn run_loop(a: LoopArgs) -> anyhow::Result<()> {
    let cfg = node::ClusterConfig::read(&a.launch)?;
    anyhow::ensure!(
        !cfg.camera.camera.is_empty() && !cfg.camera.collect.is_empty(),
        "{}: the loop needs a robot: [camera] camera = \"sim:SEQ_DIR\" and collect = \"burst:3,every:20\" (see configs/loop.toml)",
        a.launch.display()
    );
    std::fs::create_dir_all(&a.out)?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, std::sync::atomic::Ordering::Relaxed))?;
    let opts = launcher::LaunchOptions {
        file: a.launch.clone(),
        out: a.out.clone(),
        budget_updates: a.budget_updates,
        budget_minutes: a.budget_minutes,
        progress: false,
        resumed_at: None,
    };
    let status = std::sync::Arc::new(std::sync::Mutex::new(launcher::LaunchStatus::default()));
    let s = launcher::launch(&opts, stop, status)?;
    println!(
        "{}: {} updates in {:.0} s; policy {}, the robot's sequences in {}",
        s.reason,
        s.updates,
        s.elapsed_s,
        s.policy.display(),
        a.out.join("dataset").display()
    );
    Ok(())
}
