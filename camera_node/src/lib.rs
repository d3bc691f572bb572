//! camera_node: live exposure control of a camera, frame by frame (the paper's Fig. 2b:
//! ModuleExpo, then ModuleAlloc, then the camera), with the policy hot-swapped from the weights
//! topic the actors use.
//!
//! Per frame: grey frame -> 84x84 -> stack of 4 -> controller (the policy, deterministic, or a
//! classical baseline; Built-in while no valid policy is loaded) -> exposure -> allocation into
//! time and gain within the camera's limits, rounded to its increments -> camera. Frames that
//! arrive while a step runs are skipped and counted (the camera streams on its own; the loop
//! always takes the newest); incomplete frames (packets lost) are counted and never controlled
//! on.
//!
//! Each frame's exposure and gain are the camera's own (chunk data) where it sends them, else
//! the command that applied to that frame by the command-to-frame latency measured at start-up.
//! With `--publish`, frames go out at full resolution, as acquired, with that metadata, on
//! `<prefix>/image/<node>` (`wire::ImageFrame`).
//!
//! New weights are decoded, validated (names, shapes, finite values, checksum, a version newer
//! than the running one) and built into a policy on a swap thread; the control loop only moves
//! the finished policy in between two frames. Invalid weights are logged and counted; the old
//! policy keeps running.
//!
//! The frame loop ([`run_on`]) is three stages: the [`source`] (the camera, frame ids, the
//! commands and what each frame was taken with, outages and reconnects), the [`stage`] (control,
//! or bracket capture), and the [`sinks`] (recordings, the bus, ROS 2, metrics), which take one
//! record per frame built once and fail by a written policy: control never stops for a sink, a
//! publish that fails is counted, a recording that fails stops and says which frames it lost.
//! The policies come in on their own threads ([`weights`]).

pub mod aravis_cam;
pub mod camera;
pub mod collect;
pub mod report;
pub mod ros2;
pub mod sinks;
pub mod source;
pub mod stage;
pub mod weights;

use anyhow::Context;
use bus::Bus;
use camera::Limits;
use imaging::{control::Allocation, registry::ControllerSpec};
use node::BusArgs;
use policy::signing::Trust;
use policy::swap::{Accept, Swap};
use policy::{PolicyController as Policy, PolicyWeights};
use sinks::{FrameRecord, SinkPlan};
use source::{CameraOpts, Next, Source};
use stage::Stage;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

pub use report::{image_message, CameraMetrics, Summary};
pub use source::MAX_LATENCY_FRAMES;
pub use stage::{BracketStep, Bracketer, LiveBracket, BRACKET_MAX_FRAMES, BRACKET_TOLERANCE, BRACKET_US};
pub use weights::PullStats;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "camera_node", version, about = "Live exposure control of a GenICam or simulated camera")]
pub struct Args {
    /// aravis (the first camera found), aravis:ID, or sim:SEQ_DIR (a bracketed sequence).
    #[arg(long, default_value = "aravis")]
    pub camera: String,
    /// The controller (`--help` lists them; `topic` follows the weights topic, Built-in until
    /// valid weights arrive)
    #[arg(long, default_value = "builtin", long_help = imaging::registry::help_text("The controller, one of:"))]
    pub controller: ControllerSpec,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// One row per frame: frame, exposure_us, gain_db, mean_intensity, under, over, latency_ms,
    /// policy_version, skipped.
    #[arg(long)]
    pub telemetry_csv: Option<PathBuf>,
    /// Frame rate (the simulated camera's, or asked of a real one that has the feature).
    #[arg(long, value_parser = parse_fps)]
    pub fps: Option<f64>,
    /// Longest exposure time the allocation may use, µs (default 20 000, or the camera's limit).
    #[arg(long)]
    pub max_exposure_us: Option<f64>,
    /// Highest gain the allocation may use, dB (default 24, or the camera's limit).
    #[arg(long)]
    pub max_gain_db: Option<f64>,
    /// Record the controlled stream as a sequence (cam0.txt, cam0/%08d.png) in this folder.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Capture brackets instead of controlling: cycle the paper's 5 exposures (50 µs to 20 ms)
    /// and write a dataset in the paper's layout to this folder (with --frames brackets x 5).
    #[arg(long, conflicts_with = "record")]
    pub bracket: Option<PathBuf>,
    /// Publish the network's view (the 84x84 frame, 8-bit) on `<prefix>/preview/<name>` every
    /// this many frames (0: never).
    #[arg(long, default_value_t = 0)]
    pub preview_every: u64,
    /// Publish every frame at full resolution, Mono8 or Mono16 as acquired, with its exposure,
    /// gain, timestamps and policy version, on `<prefix>/image/<name>` (`expo record` takes it).
    #[arg(long)]
    pub publish: bool,
    /// Publish every Nth frame only (implies --publish; 1 by default).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub publish_every: Option<u64>,
    /// Publish frames to ROS 2 nodes on rmw_zenoh (`sensor_msgs/msg/Image`, and
    /// `sensor_msgs/msg/CameraInfo` with --camera-info): connect to the ROS system's Zenoh
    /// router (`--connect tcp/HOST:7447`).
    #[arg(long)]
    pub ros2: bool,
    /// ROS domain id (`ROS_DOMAIN_ID` of the ROS side).
    #[arg(long, default_value_t = 0)]
    pub ros_domain: u32,
    /// ROS topic of the frames (camera info goes on the sibling `camera_info`).
    #[arg(long, default_value = "/camera/image_raw")]
    pub ros_topic: String,
    /// Intrinsics (`camera.txt`: `fx fy cx cy width height`), published as CameraInfo and
    /// recorded.
    #[arg(long)]
    pub camera_info: Option<PathBuf>,
    /// `header.frame_id` of the ROS messages.
    #[arg(long, default_value = "camera", value_parser = parse_frame_id)]
    pub frame_id: String,
    /// Record every controlled frame and its telemetry as MCAP (ROS 2 profile: Foxglove opens
    /// it, `ros2 bag play` plays it), topics under the --ros-topic's namespace.
    #[arg(long)]
    pub record_mcap: Option<PathBuf>,
    /// Frames from an exposure command to the first frame taken with it; measured at start-up
    /// when not given (a few frames at two exposures).
    #[arg(long, value_parser = clap::value_parser!(u64).range(0..=MAX_LATENCY_FRAMES))]
    pub command_latency: Option<u64>,
    /// The bus (`--connect` the learner's endpoint for `topic`; `--name` defaults to `camera`).
    #[command(flatten)]
    pub bus: BusArgs,
    /// How a policy computes its action: `fast` (the policy runtime, no libtorch; the SIMD
    /// kernel from `EXPO_SIMD`, else the best this CPU runs) or `exact` (libtorch, float32 as
    /// trained; needs the default `exact` feature).
    #[arg(long, value_enum, default_value_t = InferenceMode::Fast)]
    pub inference: InferenceMode,
    /// Take weights from the topic without checking who signed them (anyone who can reach the
    /// bus then steers this camera). Without it, `--controller topic` needs `--trust`.
    #[arg(long)]
    pub insecure_accept_any_weights: bool,
    /// Pull the learner's weights a piece at a time instead of subscribing to their broadcast:
    /// for a robot on a slow link (Wi-Fi) behind a router, which forwards a broadcast to its
    /// subscribers in turn, so one slow subscriber would hold it back for all (and the learner
    /// with it). The newest version is asked for every half second.
    #[arg(long)]
    pub weights_pull: bool,
    /// GigE Vision stream packet size, bytes (default: the largest the link carries, negotiated
    /// with the camera; 9000 needs jumbo frames on every hop).
    #[arg(long, value_parser = clap::value_parser!(u32).range(576..=65_000))]
    pub packet_size: Option<u32>,
    /// Collect training data for the learner while controlling: `burst:K,every:T` (K
    /// consecutive brackets of the paper's five exposures every T seconds, the controller
    /// paused meanwhile) or `burst:K,on-change[:F]` (when the scene's brightness moved by more
    /// than a factor F, 2 by default, since the last burst; with `,every:T` at most one per T
    /// seconds), or `burst:K,continuous` (one burst after the other: a second camera that only
    /// brackets, as in the paper's rig). Needs --spool; frames of a burst are marked
    /// `collecting` (see docs/loop.md).
    #[arg(long, requires = "spool", conflicts_with = "bracket")]
    pub collect: Option<collect::CollectSpec>,
    /// The camera's response curve (pcalib.txt, or a g_func crf.yaml as `expo crf calibrate`
    /// writes it), written beside every collected sequence; a `sim:DIR` camera's default is
    /// its sequence's own.
    #[arg(long)]
    pub response: Option<PathBuf>,
    /// The robot's bounded spool of collected sequences (kept across restarts; uploaded
    /// oldest first with --robot-key).
    #[arg(long)]
    pub spool: Option<PathBuf>,
    /// The spool's limit, MB: past it the oldest sequences are dropped (and counted).
    #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u64).range(1..))]
    pub spool_mb: u64,
    /// Upload the spool's sequences to the dataset store (`expo dataset serve`), signed with
    /// this robot's secret key (`expo keys generate --name ROBOT`; the store trusts ROBOT.pub,
    /// and this node's --name must be ROBOT).
    #[arg(long, requires = "spool")]
    pub robot_key: Option<PathBuf>,
    /// The dataset store's public key (`expo keys generate --name store`; the store runs with
    /// its secret half): the uploader takes an answer only when the store signed it for that
    /// very request, so no other peer can make the robot drop what it collected. Needed with
    /// --robot-key.
    #[arg(long, value_name = "STORE.pub")]
    pub store_key: Option<PathBuf>,
    /// The upload's pace, kbit/s: what the frames stream and control keep of a robot's link
    /// (5000 leaves three quarters of a 20 Mbit/s link; 0: unpaced).
    #[arg(long, default_value_t = 5000.0, value_parser = parse_non_negative)]
    pub upload_kbps: f64,
    /// At the end of a run (--frames), wait this many seconds at most for the spool's
    /// uploads to finish.
    #[arg(long, default_value_t = 0.0, value_parser = parse_non_negative)]
    pub upload_wait_s: f64,
    /// Frame size of the simulated camera.
    #[arg(long, default_value = "512x384", value_parser = |s: &str| imaging::image::parse_size(s, 16))]
    pub sim_size: (usize, usize),
}

fn parse_frame_id(s: &str) -> Result<String, String> {
    if s.is_empty() || s.len() > 128 || !s.chars().all(|c| c.is_ascii_graphic()) {
        return Err(format!("`{s}`: 1 to 128 printable characters, no spaces"));
    }
    Ok(s.to_string())
}

fn parse_non_negative(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("`{s}`: zero or more"));
    }
    Ok(v)
}

fn parse_fps(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number"))?;
    node::cluster::check_fps("--fps", v).map_err(|e| e.message())?;
    Ok(v)
}

/// How the camera node computes a policy's action.
#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum InferenceMode {
    /// The policy runtime's one-stack path (16-bit integer hidden layers), any CPU, no libtorch.
    #[default]
    Fast,
    /// libtorch, float32 throughout (builds with the `exact` feature, on by default).
    Exact,
}

/// Whether this build links libtorch (`--inference exact`).
pub const HAS_EXACT: bool = cfg!(feature = "exact");

/// A validated policy as the camera's controller, computed the way `mode` says.
pub fn build_policy(w: &PolicyWeights, name: &str, mode: InferenceMode) -> anyhow::Result<Policy> {
    match mode {
        InferenceMode::Fast => Ok(Policy::fast(w, name)?),
        #[cfg(feature = "exact")]
        InferenceMode::Exact => {
            let exact = agent::policy::Policy::from_weights(w, name)?;
            Ok(exact.into_controller())
        }
        #[cfg(not(feature = "exact"))]
        InferenceMode::Exact => anyhow::bail!(
            "--inference exact: this camera_node was built without libtorch (--no-default-features); \
             use --inference fast, or build it with the default features"
        ),
    }
}

/// The allocation the arguments ask for, within what the camera can do.
pub fn allocation(
    limits: &Limits,
    max_exposure_us: Option<f64>,
    max_gain_db: Option<f64>,
) -> anyhow::Result<Allocation> {
    let d = Allocation::default();
    let t = max_exposure_us.unwrap_or(d.max_time_us.min(limits.exposure_us.1));
    let g = max_gain_db.unwrap_or(d.max_gain_db.min(limits.gain_db.1));
    anyhow::ensure!(
        t >= limits.exposure_us.0 && t <= limits.exposure_us.1,
        "--max-exposure-us {t}: the camera's exposure time is {:.0} to {:.0} µs",
        limits.exposure_us.0,
        limits.exposure_us.1
    );
    anyhow::ensure!(
        g >= limits.gain_db.0 && g <= limits.gain_db.1,
        "--max-gain-db {g}: the camera's gain is {:.1} to {:.1} dB",
        limits.gain_db.0,
        limits.gain_db.1
    );
    Ok(Allocation { min_time_us: limits.exposure_us.0.max(1.0), max_time_us: t, max_gain_db: g.max(limits.gain_db.0) })
}

impl Args {
    /// The sinks' part of the arguments.
    pub fn sink_plan(&self) -> SinkPlan {
        SinkPlan {
            record: self.record.clone(),
            bracket: self.bracket.clone(),
            camera_info: self.camera_info.clone(),
            record_mcap: self.record_mcap.clone(),
            telemetry_csv: self.telemetry_csv.clone(),
            publish: self.publish,
            publish_every: self.publish_every,
            ros2: self.ros2,
            ros_domain: self.ros_domain,
            ros_topic: self.ros_topic.clone(),
            frame_id: self.frame_id.clone(),
            preview_every: self.preview_every,
        }
    }
}

/// Opens the bus the arguments describe and runs the camera node on it.
pub fn run(a: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let cfg = a.bus.cluster()?;
    // Refused before anything opens: following the topic without knowing whom to trust.
    let accept = weights_acceptance(&a, &cfg)?;
    let bus = Bus::open(&cfg.bus)?;
    run_on(a, &cfg, accept, &bus, stop)
}

/// What the node takes from the weights topic: signed by the launch file's `bus.trust` and
/// `--trust` keys (or anything, with `--insecure-accept-any-weights`, said loudly), for this
/// prefix, of the launch file's architecture (`train.sac.net`, the paper's by default).
pub fn weights_acceptance(a: &Args, cfg: &node::ClusterConfig) -> anyhow::Result<Accept> {
    let trust = match (cfg.bus.trust.is_empty(), a.insecure_accept_any_weights) {
        (false, _) => Some(Trust::read(&cfg.bus.trust)?),
        (true, true) => None,
        (true, false) if a.controller == ControllerSpec::Topic => anyhow::bail!(
            "--controller topic takes weights from the bus: give the learner's public key with --trust \
             FILE.pub (or bus.trust in the launch file; `expo keys generate` makes a pair), or \
             --insecure-accept-any-weights to let anyone on the bus steer this camera"
        ),
        (true, false) => None,
    };
    if trust.is_none() && a.controller == ControllerSpec::Topic {
        tracing::warn!(
            "INSECURE: --insecure-accept-any-weights: this camera takes unsigned weights from anyone on the bus"
        );
    }
    Ok(Accept { prefix: cfg.bus.prefix.clone(), trust, net: Some(cfg.train.sac.net.clone()) })
}

/// Runs the camera node on `bus` (Zenoh, or a `MemoryHub` in tests) with the launch file `cfg`
/// (its prefix and architecture), taking weights as `accept` says: the frame loop of a source
/// (the camera), a stage (control or bracket capture) and the sinks, each frame's record built
/// once for all of them.
pub fn run_on(
    a: Args,
    cfg: &node::ClusterConfig,
    accept: Accept,
    bus: &Bus,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<Summary> {
    let prefix = cfg.bus.prefix.as_str();
    let name = a.bus.name_or("camera")?;
    let spec = a.camera.parse()?;
    let pinned = pinned_policy(&a)?;
    let mut src = Source::open(spec, CameraOpts { fps: a.fps, packet_size: a.packet_size, sim_size: a.sim_size })?;
    let alloc = allocation(&src.limits(), a.max_exposure_us, a.max_gain_db)?;
    let mut stage = first_stage(&a, alloc, pinned, cfg);
    let _alive = bus.alive(prefix, &name)?;
    let weights = follow_weights(&a, accept, bus, prefix, &stop)?;
    let (mut collector, collecting, uploader) = start_collecting(&a, bus, prefix, &name, &stop)?;
    let mut sinks = sinks::open(&a.sink_plan(), bus, prefix, &name, (&weights.swap, &weights.pulls), &collecting)?;
    let latency = src.start(stage.first_setting(), a.command_latency, stage.hold());
    collector.iter_mut().for_each(|c| c.set_latency(latency));
    let mut s = Summary { command_latency: latency, ..Summary::default() };
    let started = Instant::now();
    let max_frames = a.frames.map(|n| if a.bracket.is_some() { n * 5 } else { n }).unwrap_or(u64::MAX);
    tracing::info!("camera node `{}`: {} with {}", name, src.describe(), a.controller);
    while s.frames < max_frames && !stop.load(Ordering::Relaxed) {
        // Between two frames: a validated policy moves in (the old one is dropped after the
        // frame, off the critical path).
        let retired = weights.swap.take_ready().map(|p| {
            let t = Instant::now();
            s.versions.push(p.version);
            let old = stage.swap_in(p);
            s.max_swap_pause_ms = s.max_swap_pause_ms.max(t.elapsed().as_secs_f64() * 1e3);
            old
        });
        let f = match src.next(&stop) {
            Next::Frame(f) => f,
            Next::Nothing => continue,
            Next::Stopped => break,
        };
        let t0 = Instant::now();
        // A burst of data collection takes the frame before the controller does.
        let (burst, collecting) = claim(collector.as_mut(), &f, &s, &stage, started);
        let out = match burst {
            Some(out) => out,
            None => match stage.process(&f)? {
                Some(out) => out,
                None => continue,
            },
        };
        let setting = src.command(f.id, out.time_us, out.gain_db);
        let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        drop(retired);
        s.frames += 1;
        s.tally(&src, out.mean, setting, stage.brackets());
        s.read_back = src.read_back(false);
        let version = stage.policy_version();
        let mut record = FrameRecord::new(&name, &f, out, setting, latency_ms, version, stage.control(), &s);
        record.collecting = collecting;
        sinks.frame(&record);
        sinks.tally(&mut s);
    }
    collector.iter_mut().for_each(|c| c.finish());
    finish_uploads(&a, uploader, &collecting, &stop);
    s.collect = collecting.figures();
    sinks.finish();
    (s.sinks, s.read_back) = (sinks.reports(), src.read_back(true));
    sinks.tally(&mut s);
    s.tally(&src, s.mean_intensity, s.last_exposure, stage.brackets());
    let r = &weights.swap.rejected;
    s.rejected = r.total();
    s.rejected_by = [&r.unsigned, &r.untrusted, &r.stale, &r.invalid].map(|c| c.load(Ordering::Relaxed));
    stop.store(true, Ordering::Relaxed);
    weights.join();
    let (n, sk, rj, rc, un) = (s.frames, s.skipped, s.rejected, s.reconnects, s.frames_unrecorded);
    tracing::info!(
        "camera node stopped: {n} frames, {sk} skipped, {rj} weights rejected, {rc} reconnects, {un} frames unrecorded"
    );
    Ok(s)
}

/// The stage the loop starts with: bracket capture (`--bracket`), else control by the pinned
/// policy, the classical controller named, or Built-in until the topic's first weights.
fn first_stage(a: &Args, alloc: Allocation, pinned: Option<Policy>, cfg: &node::ClusterConfig) -> Stage {
    match a.bracket {
        Some(_) => Stage::Capture(Bracketer::new(&BRACKET_US)),
        None => {
            let classical = if pinned.is_none() { a.controller.classical(&imaging::Response::linear()) } else { None };
            stage::control(alloc, pinned, classical, &cfg.train.sac.net)
        }
    }
}

/// The weights topic followed (when the controller is `topic` and the node does not capture
/// brackets): each message checked by `accept`, built by `--inference`'s runtime on its thread.
fn follow_weights(
    a: &Args,
    accept: Accept,
    bus: &Bus,
    prefix: &str,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<weights::Follow> {
    let mode = a.inference;
    let swap = Swap::new(
        Box::new(move |w, name| {
            build_policy(w, name, mode)
                .map_err(|e| imaging::Error::Weights { origin: name.to_string(), msg: format!("{e:#}") })
        }),
        accept,
    );
    let follow = a.controller == ControllerSpec::Topic && a.bracket.is_none();
    weights::Follow::start(bus, prefix, swap, follow, a.weights_pull, stop)
}

/// The collector's claim on a frame, before the controller's: `Some(out)` when a burst takes
/// it, and whether the frame was taken for collection.
fn claim(
    collector: Option<&mut collect::Collector>,
    f: &source::Arrival,
    s: &Summary,
    stage: &Stage,
    started: Instant,
) -> (Option<policy::step::StepOut>, bool) {
    match collector {
        Some(c) => {
            let now = if s.frames == 0 { stage.first_setting() } else { s.last_exposure };
            c.frame(f, started.elapsed().as_secs_f64(), ::collect::unix_ms(), now, stage.policy_version())
        }
        None => (None, false),
    }
}

/// `--collect`'s state machine and writer, and `--robot-key`'s uploader on a thread of its own.
#[allow(clippy::type_complexity)]
fn start_collecting(
    a: &Args,
    bus: &Bus,
    prefix: &str,
    name: &str,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<(Option<collect::Collector>, collect::Collecting, Option<std::thread::JoinHandle<()>>)> {
    let mut handles = collect::Collecting::default();
    let Some(dir) = &a.spool else { return Ok((None, handles, None)) };
    let spool = Arc::new(::collect::spool::Spool::open(dir, a.spool_mb.saturating_mul(1_000_000))?);
    handles.spool = Some(spool.clone());
    let collector = match &a.collect {
        Some(spec) => {
            let response = match (&a.response, &a.camera.parse::<source::CameraSpec>()?) {
                (Some(r), _) => r.clone(),
                (None, source::CameraSpec::Sim(dir)) => imaging::Response::find_beside(dir).ok_or_else(|| {
                    anyhow::anyhow!("--collect: {} has no response curve; give --response FILE", dir.display())
                })?,
                (None, _) => anyhow::bail!(
                    "--collect: give the camera's response curve with --response FILE (pcalib.txt, or the \
                     crf.yaml `expo crf calibrate` writes): the simulator re-exposes collected frames through it"
                ),
            };
            let c = collect::Collector::new(spec.clone(), name, spool.clone(), &response)?;
            handles.collect = Some(c.stats.clone());
            tracing::info!("collecting bursts ({spec:?}) into the spool {}", dir.display());
            Some(c)
        }
        None => None,
    };
    let uploader = match &a.robot_key {
        Some(k) => {
            let key = ::collect::RobotKey::read(k).with_context(|| format!("--robot-key {}", k.display()))?;
            let Some(sk) = &a.store_key else {
                anyhow::bail!(
                    "--robot-key: the dataset store's public key is needed too (--store-key STORE.pub), so that only \
                     the store's answers count; {}",
                    ::collect::MAKE_STORE_KEY
                )
            };
            let store = ::collect::TrustedStore::read(sk).with_context(|| format!("--store-key {}", sk.display()))?;
            let print = store.fingerprint();
            let cfg = ::collect::upload::UploadConfig::new(prefix, name, a.upload_kbps);
            let mut up = ::collect::upload::Uploader::new(bus.clone(), cfg, key, store, spool);
            handles.upload = Some(up.stats.clone());
            let stop = stop.clone();
            tracing::info!(
                "uploading the spool {} to the dataset store (key {}) as robot `{name}` at {} kbit/s",
                dir.display(),
                print,
                a.upload_kbps
            );
            Some(std::thread::Builder::new().name("upload".into()).spawn(move || up.run(&stop))?)
        }
        None => None,
    };
    Ok((collector, handles, uploader))
}

/// At the end of a run: waits up to `--upload-wait-s` for the spool to empty, then stops the
/// uploader (a sequence under way resumes at the next start).
fn finish_uploads(
    a: &Args,
    uploader: Option<std::thread::JoinHandle<()>>,
    handles: &collect::Collecting,
    stop: &AtomicBool,
) {
    let Some(thread) = uploader else { return };
    let until = Instant::now() + std::time::Duration::from_secs_f64(a.upload_wait_s);
    let waiting = || handles.spool.as_ref().is_some_and(|s| s.sequences().is_ok_and(|v| !v.is_empty()));
    while Instant::now() < until && waiting() && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = thread.join();
}

/// `--controller policy:FILE`: the policy, read and built before anything opens.
fn pinned_policy(a: &Args) -> anyhow::Result<Option<Policy>> {
    let ControllerSpec::Policy(path) = &a.controller else { return Ok(None) };
    let f = path.display();
    let w = PolicyWeights::read(path, None).with_context(|| format!("--controller policy:{f}"))?;
    let p =
        build_policy(&w, &format!("policy:{f}"), a.inference).with_context(|| format!("--controller policy:{f}"))?;
    tracing::info!("policy {f}: version {}, inference {}", p.version, p.describe());
    Ok(Some(p))
}
