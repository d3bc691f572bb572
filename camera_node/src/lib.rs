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

pub mod aravis_cam;
pub mod camera;
pub mod ros2;

use anyhow::Context;
use bus::Bus;
use camera::{Camera, Commands, FrameError, FrameIds, Grab, Limits};
use imaging::control::{Allocation, Controller, ControllerSpec};
use imaging::Exposure;
use node::BusArgs;
use policy::signing::Trust;
use policy::step::{ControlStep, StepOut};
use policy::swap::{Accept, Swap};
use policy::{PolicyController as Policy, PolicyWeights};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{self, keys, Message};

/// How long the loop waits for a frame before counting an outage.
const FRAME_TIMEOUT: Duration = Duration::from_millis(1000);
/// Outages in a row (seconds without a frame) after which the camera is reopened.
const TIMEOUTS_BEFORE_REOPEN: u32 = 3;
/// How often a lost camera is tried again.
const REOPEN_EVERY: Duration = Duration::from_millis(500);
/// How long a node following the topic waits for a learner's current weights at start.
const WEIGHTS_QUERY_TIMEOUT: Duration = Duration::from_secs(2);
/// Metrics go out this often, seconds.
const METRICS_EVERY_S: f64 = 1.0;
/// The longest command-to-frame latency the start-up measurement looks for, frames.
pub const MAX_LATENCY_FRAMES: u64 = 8;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "camera_node", version, about = "Live exposure control of a GenICam or simulated camera")]
pub struct Args {
    /// aravis (the first camera found), aravis:ID, or sim:SEQ_DIR (a bracketed sequence).
    #[arg(long, default_value = "aravis")]
    pub camera: String,
    /// The controller (`--help` lists them; `topic` follows the weights topic, Built-in until
    /// valid weights arrive)
    #[arg(long, default_value = "builtin", long_help = imaging::control::help_text("The controller, one of:"))]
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

fn parse_fps(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number"))?;
    node::cluster::check_fps("--fps", v).map_err(|(_, m)| m)?;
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

enum Source {
    Aravis(Option<String>),
    Sim(PathBuf),
}

fn open_camera(src: &Source, a: &Args) -> anyhow::Result<Box<dyn Camera>> {
    Ok(match src {
        Source::Aravis(id) => Box::new(aravis_cam::AravisCamera::open(id.as_deref(), a.fps, a.packet_size)?),
        Source::Sim(dir) => Box::new(camera::SimCamera::open(dir, a.sim_size, a.fps.unwrap_or(30.0))?),
    })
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

/// Opens the camera again, every half second, until it answers or `stop`.
fn reopen(src: &Source, a: &Args, stop: &AtomicBool) -> Option<Box<dyn Camera>> {
    loop {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        std::thread::sleep(REOPEN_EVERY);
        match open_camera(src, a) {
            Ok(c) => return Some(c),
            Err(e) => tracing::debug!("reopening: {e:#}"),
        }
    }
}

/// What a run did.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub frames: u64,
    pub skipped: u64,
    /// Frames that never became complete (packets lost): not controlled on, not published.
    pub incomplete: u64,
    /// Frames from a command to the first frame taken with it (measured or given).
    pub command_latency: u64,
    /// Frames put on `<prefix>/image/<node>`.
    pub published: u64,
    pub rejected: u64,
    /// Of those: [unsigned, untrusted, stale, invalid] (see `CameraMetrics`).
    pub rejected_by: [u64; 4],
    pub reconnects: u64,
    /// Times no frame came for a second or more (reported in the log and the metrics).
    pub outages: u64,
    pub versions: Vec<u64>,
    pub last_exposure: (f64, f64),
    pub read_back: Option<(f64, f64)>,
    pub mean_intensity: f64,
    pub max_swap_pause_ms: f64,
    /// Brackets captured for the controller (Zhang 2024).
    pub brackets: u64,
}

/// The paper's bracket: 50 µs, 200 µs, 1 ms, 5 ms, 20 ms.
pub const BRACKET_US: [f64; 5] = [50.0, 200.0, 1000.0, 5000.0, 20_000.0];

/// How close a frame's exposure must be to the one asked for to count as taken with it: the
/// camera rounds to its increments.
pub const BRACKET_TOLERANCE: f64 = 0.02;

/// Bracketing capture as a state machine: hold an exposure until a frame shows it (by its
/// chunk data, or by the command that applied to it), record that frame, move to the next
/// exposure of the cycle. No camera, no clock: `frame` is told each frame's exposure.
#[derive(Clone, Debug)]
pub struct Bracketer {
    exposures: Vec<f64>,
    slot: usize,
}

impl Bracketer {
    /// Starts at the first exposure, which the caller writes before the first frame.
    pub fn new(exposures: &[f64]) -> Self {
        assert!(!exposures.is_empty(), "a bracket has at least one exposure");
        Bracketer { exposures: exposures.to_vec(), slot: 0 }
    }

    /// The exposure to hold now, µs.
    pub fn exposure(&self) -> f64 {
        self.exposures[self.slot]
    }

    /// A frame taken at `shown_us` arrived. `Some(us)`: record it as taken at `us` (it is the
    /// exposure asked for); the exposure to write next is then `exposure()`. `None`: let it
    /// pass (it still shows an earlier setting).
    pub fn frame(&mut self, shown_us: f64) -> Option<f64> {
        let want = self.exposure();
        if (shown_us - want).abs() > BRACKET_TOLERANCE * want {
            return None;
        }
        self.slot = (self.slot + 1) % self.exposures.len();
        Some(shown_us)
    }
}

/// Frames a live bracket may take before it is given up (a camera that cannot show one of the
/// exposures within the tolerance).
pub const BRACKET_MAX_FRAMES: usize = 4 * BRACKET_US.len();

/// A bracket captured live for a controller that asks for one (Zhang 2024): the paper's five
/// exposures at 0 dB, each held until a frame shows it, that frame kept. No camera, no clock.
pub struct LiveBracket {
    bracketer: Bracketer,
    bracket: imaging::dataset::Bracket,
    frames: usize,
}

/// What a frame did to a live bracket.
pub enum BracketStep {
    /// Hold this exposure (µs, 0 dB) for the next frame.
    Hold(f64),
    Done(imaging::dataset::Bracket),
    /// `BRACKET_MAX_FRAMES` passed without every exposure shown.
    GaveUp,
}

impl Default for LiveBracket {
    fn default() -> Self {
        Self::new()
    }
}

impl LiveBracket {
    pub fn new() -> Self {
        LiveBracket {
            bracketer: Bracketer::new(&BRACKET_US),
            bracket: imaging::dataset::Bracket { exposures: Vec::new(), images: Vec::new(), timestamp: 0.0 },
            frames: 0,
        }
    }

    /// The first exposure to write, µs.
    pub fn first(&self) -> f64 {
        self.bracketer.exposure()
    }

    /// A frame shown at (`shown_us`, `shown_db`) arrived; `image` makes the copy to keep when it
    /// is the one asked for.
    pub fn frame(
        &mut self,
        shown_us: f64,
        shown_db: f64,
        image: impl FnOnce() -> imaging::Result<imaging::Image<u16>>,
    ) -> imaging::Result<BracketStep> {
        self.frames += 1;
        if shown_db.abs() < 0.1 {
            if let Some(us) = self.bracketer.frame(shown_us) {
                self.bracket.images.push(image()?);
                self.bracket.exposures.push(Exposure(us));
                if self.bracket.images.len() == BRACKET_US.len() {
                    return Ok(BracketStep::Done(std::mem::replace(&mut self.bracket, Self::new().bracket)));
                }
            }
        }
        if self.frames >= BRACKET_MAX_FRAMES {
            return Ok(BracketStep::GaveUp);
        }
        Ok(BracketStep::Hold(self.bracketer.exposure()))
    }
}

/// Frames from a command to the first frame that shows it: the mean brightness is read at one
/// exposure, then the exposure is moved by a factor of 4 (away from the clipped end) and frames
/// are counted until the brightness has moved half of the way it finally moves. `None`: the
/// scene did not answer (all black, all white, or no frames).
pub fn measure_latency(cam: &mut dyn Camera, ids: &mut FrameIds, time_us: f64, gain_db: f64) -> Option<u64> {
    const SETTLE: usize = 3;
    let timeout = Duration::from_millis(1500);
    let mut next = |cam: &mut dyn Camera| -> Option<(u64, f64)> {
        for _ in 0..4 {
            match cam.next_frame(timeout) {
                Ok(g) => return Some((ids.extend(g.frame.raw_id), g.frame.image.mean_normalised())),
                Err(FrameError::Incomplete(_)) => continue,
                Err(_) => return None,
            }
        }
        None
    };
    cam.set_exposure(time_us, gain_db).ok()?;
    let mut before = (0, 0.0);
    for _ in 0..SETTLE + MAX_LATENCY_FRAMES as usize {
        before = next(cam)?;
    }
    let l = cam.limits();
    let other = if before.1 > 0.5 { time_us / 4.0 } else { time_us * 4.0 };
    let other = other.clamp(l.exposure_us.0, l.exposure_us.1);
    if (other - time_us).abs() < 0.1 * time_us {
        return None;
    }
    cam.set_exposure(other, gain_db).ok()?;
    let mut seen = Vec::new();
    while seen.len() < MAX_LATENCY_FRAMES as usize + SETTLE {
        seen.push(next(cam)?);
    }
    cam.set_exposure(time_us, gain_db).ok()?;
    let end = seen.last()?.1;
    let moved = end - before.1;
    if moved.abs() < 0.02 {
        return None;
    }
    let first = seen.iter().find(|(_, m)| (m - before.1) / moved > 0.5)?;
    Some((first.0 - before.0).min(MAX_LATENCY_FRAMES))
}

/// A frame as the wire carries it: pixels as acquired (8-bit frames back to 8 bits).
pub fn image_message(
    node: &str,
    id: u64,
    f: &camera::Frame,
    (exposure_us, gain_db, meta): (f64, f64, wire::FrameMeta),
    policy_version: u64,
) -> wire::ImageFrame {
    let pixels = wire::mono_pixels(&f.image.data, f.bits);
    wire::ImageFrame {
        node: node.to_string(),
        frame: id,
        camera_stamp_ns: f.camera_stamp_ns,
        host_stamp_ns: f.host_stamp_ns,
        width: f.image.width as u32,
        height: f.image.height as u32,
        bits: f.bits,
        exposure_us,
        gain_db,
        meta,
        policy_version,
        pixels,
    }
}

/// One row of `--telemetry-csv`.
#[derive(serde::Serialize)]
struct TelemetryRow {
    frame: u64,
    exposure_us: f64,
    gain_db: f64,
    mean_intensity: f64,
    under: f64,
    over: f64,
    latency_ms: f64,
    policy_version: u64,
    skipped: u64,
    incomplete: u64,
    /// `chunk` (the frame's own) or `commanded`.
    meta: &'static str,
}

/// The camera node's metrics, about once a second on `<prefix>/metrics/<name>`.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct CameraMetrics {
    pub frames: u64,
    pub fps: f64,
    /// Frames that came while a step ran (the loop takes the newest).
    pub skipped: u64,
    /// Frames that never became complete (packets lost past the resends).
    pub incomplete: u64,
    /// Frames from an exposure command to the first frame taken with it.
    pub command_latency_frames: u64,
    /// Frames put on `<prefix>/image/<name>`.
    pub published: u64,
    pub weights_rejected: u64,
    /// Of those: unsigned (while keys are trusted), signed by no trusted key, not newer than
    /// the running weights (replays, older runs), malformed or of another architecture.
    pub weights_unsigned: u64,
    pub weights_untrusted: u64,
    pub weights_stale: u64,
    pub weights_invalid: u64,
    /// `--weights-pull`: weights pulled whole, pulls that failed, the last one's seconds and
    /// bytes.
    pub weights_pulls: u64,
    pub weights_pull_failed: u64,
    pub weights_pull_s: f64,
    pub weights_pull_bytes: u64,
    /// The learner run of the running weights (0: none from the topic yet).
    pub policy_run: u64,
    /// The version of the policy that steers the camera; absent while none does (Built-in,
    /// a classical controller, or the topic before valid weights came), so that no figure
    /// stands for both "none" and a policy of version 0 (`expo policy publish` of a file at
    /// version 0 runs as `policy_run` = the publish's run, version 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy_version: Option<u64>,
    pub latency_ms: f64,
    pub mean_intensity: f64,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub reconnects: u64,
    pub outages: u64,
    /// What the camera reports it runs at, when it can say.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub exposure_readback_us: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gain_readback_db: Option<f64>,
}

/// How often `--weights-pull` asks for the newest weights' head.
const PULL_EVERY: Duration = Duration::from_millis(500);

/// What `--weights-pull` has done, for the metrics.
#[derive(Default)]
pub struct PullStats {
    pub pulls: AtomicU64,
    pub failed: AtomicU64,
    /// The last whole pull's duration, µs, and size.
    pub last_us: AtomicU64,
    pub last_bytes: AtomicU64,
}

/// `--weights-pull`: asks the learner for its newest weights' tag every `PULL_EVERY`, pulls a
/// tag it has not had yet a piece at a time, and offers it to the swap (which checks it as it
/// checks a broadcast). A failed pull (the link down, the version dropped meanwhile) is tried
/// again on the next round, with the newest tag then.
fn pull_weights(bus: &Bus, key: &str, swap: &Swap, stats: &PullStats, stop: &AtomicBool) {
    let mut have = String::new();
    let mut warned = false;
    while !stop.load(Ordering::Relaxed) {
        let round = Instant::now();
        match bus.pull_head(key, WEIGHTS_QUERY_TIMEOUT) {
            Ok(Some((tag, len))) if tag != have => {
                let t = Instant::now();
                match bus.pull(key, &tag, len, bus::Pull::default()) {
                    Ok(bytes) => {
                        stats.pulls.fetch_add(1, Ordering::Relaxed);
                        stats.last_us.store(t.elapsed().as_micros() as u64, Ordering::Relaxed);
                        stats.last_bytes.store(len as u64, Ordering::Relaxed);
                        tracing::debug!("pulled weights {tag} ({len} bytes) in {:.2} s", t.elapsed().as_secs_f64());
                        swap.offer(bytes);
                        (have, warned) = (tag, false);
                    }
                    Err(e) => {
                        stats.failed.fetch_add(1, Ordering::Relaxed);
                        if !warned {
                            tracing::warn!("pulling weights {tag}: {e} (trying again)");
                            warned = true;
                        }
                    }
                }
            }
            Ok(_) => {}
            Err(e) if !warned => {
                tracing::warn!("asking for the newest weights: {e}");
                warned = true;
            }
            Err(_) => {}
        }
        std::thread::sleep(PULL_EVERY.saturating_sub(round.elapsed()));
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
/// (its prefix and architecture), taking weights as `accept` says.
pub fn run_on(
    a: Args,
    cfg: &node::ClusterConfig,
    accept: Accept,
    bus: &Bus,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<Summary> {
    let prefix = cfg.bus.prefix.as_str();
    let name = a.bus.name_or("camera")?;
    let src = if let Some(dir) = a.camera.strip_prefix("sim:") {
        Source::Sim(PathBuf::from(dir))
    } else if a.camera == "aravis" {
        Source::Aravis(None)
    } else if let Some(id) = a.camera.strip_prefix("aravis:") {
        Source::Aravis(Some(id.to_string()))
    } else {
        anyhow::bail!("--camera `{}`: expected aravis, aravis:ID or sim:SEQ_DIR", a.camera);
    };
    // The controller: a pinned policy, the topic, or a classical baseline.
    let mut policy: Option<Policy> = None;
    let mut classical: Option<Box<dyn Controller>> = None;
    let follow = a.controller == ControllerSpec::Topic;
    if let ControllerSpec::Policy(path) = &a.controller {
        let f = path.display();
        let w = PolicyWeights::read(path, None).with_context(|| format!("--controller policy:{f}"))?;
        let p = build_policy(&w, &format!("policy:{f}"), a.inference)
            .with_context(|| format!("--controller policy:{f}"))?;
        tracing::info!("policy {f}: version {}, inference {}", p.version, p.describe());
        policy = Some(p);
    } else if !follow {
        classical = a.controller.classical(&imaging::Response::linear());
    }
    let mut cam = open_camera(&src, &a)?;
    let limits = cam.limits();
    let alloc = allocation(&limits, a.max_exposure_us, a.max_gain_db)?;
    // The stack the policy (or the topic's architecture) takes.
    let net = policy.as_ref().map_or(&cfg.train.sac.net, |p| &p.net);
    let (side, frames) = (net.input, net.frames);
    let mut step = ControlStep::new(alloc, classical, side, frames);

    let _alive = bus.alive(prefix, &name)?;
    let mode = a.inference;
    let swap = Arc::new(Swap::new(
        Box::new(move |w, name| {
            build_policy(w, name, mode)
                .map_err(|e| imaging::Error::Weights { origin: name.to_string(), msg: format!("{e:#}") })
        }),
        accept,
    ));
    let mut _wsub = None;
    let mut swap_thread = None;
    let pulls = Arc::new(PullStats::default());
    let mut pull_thread = None;
    if follow && a.weights_pull {
        let (s3, st) = (swap.clone(), stop.clone());
        swap_thread = Some(std::thread::Builder::new().name("swap".into()).spawn(move || s3.serve(&st))?);
        let (s2, st, pb, key) = (swap.clone(), stop.clone(), bus.clone(), keys::weights_pieces(prefix));
        let ps = pulls.clone();
        pull_thread = Some(std::thread::Builder::new().name("pull".into()).spawn(move || {
            pull_weights(&pb, &key, &s2, &ps, &st);
        })?);
    } else if follow {
        let s2 = swap.clone();
        // Undecoded: the swap thread reads the message in place.
        _wsub = Some(bus.subscribe_bytes(&keys::weights(prefix), move |_, bytes| s2.offer(bytes.to_vec()))?);
        let (s3, st) = (swap.clone(), stop.clone());
        swap_thread = Some(std::thread::Builder::new().name("swap".into()).spawn(move || s3.serve(&st))?);
        // The current weights: the newest reply that passes every check (any peer may answer).
        let none = format!("no weights on {}: Built-in until they come", keys::weights(prefix));
        bus.first_weights(prefix, WEIGHTS_QUERY_TIMEOUT, &none, |w| swap.take_decoded(&w.as_ref()).is_ok());
    }
    let telemetry = bus.publisher(&keys::telemetry(prefix, &name))?;
    let preview_key = keys::preview(prefix, &name);
    let mkey = keys::metrics(prefix, &name);
    let mut csv = match &a.telemetry_csv {
        Some(p) => Some(csv::Writer::from_path(p).with_context(|| format!("creating {}", p.display()))?),
        None => None,
    };
    let mut recorder = match (&a.record, &a.bracket) {
        (Some(d), _) | (_, Some(d)) => Some(imaging::dataset::SequenceWriter::new(d)?),
        _ => None,
    };

    let mut s = Summary::default();
    let (mut t_us, mut g_db) = match &a.bracket {
        Some(_) => (BRACKET_US[0], 0.0),
        None => (alloc.split(Exposure(5000.0)).0, 0.0),
    };
    (t_us, g_db) = cam.round(t_us, g_db);
    let mut ids = FrameIds::default();
    let latency = match a.command_latency {
        Some(n) => n,
        None => match measure_latency(cam.as_mut(), &mut ids, t_us, g_db) {
            Some(n) => {
                tracing::info!("{}: an exposure command shows {n} frame(s) later", cam.describe());
                n
            }
            None => {
                tracing::warn!(
                    "{}: the command-to-frame latency could not be measured (the scene did not change \
                     with the exposure); taking 1 frame (give --command-latency)",
                    cam.describe()
                );
                1
            }
        },
    };
    s.command_latency = latency;
    // A camera lost while starting (during the latency measurement, say) is not the end: the
    // loop below finds no frames and reconnects, as it does for a camera lost later.
    if let Err(e) = cam.set_exposure(t_us, g_db) {
        tracing::warn!("{}: {e:#}", cam.describe());
    }
    // A bracket frame without chunk data is kept one frame later than the latency says, so a
    // command that lands while a frame starts cannot mislabel it.
    let mut commands = Commands::new(latency + a.bracket.is_some() as u64, t_us, g_db);
    let mut last_id = ids.last().unwrap_or(0);
    commands.sent(last_id, t_us, g_db);
    let publish_every = a.publish_every.unwrap_or(1);
    let images = if a.publish || a.publish_every.is_some() {
        Some(bus.stream_publisher(&keys::image(prefix, &name))?)
    } else {
        None
    };
    let info = match &a.camera_info {
        Some(p) => {
            let i = imaging::geometry::Intrinsics::read(p).with_context(|| format!("--camera-info {}", p.display()))?;
            Some(ros::msg::PinholeInfo {
                fx: i.fx,
                fy: i.fy,
                cx: i.cx,
                cy: i.cy,
                width: i.width as u32,
                height: i.height as u32,
            })
        }
        None => None,
    };
    let mut ros2 = if a.ros2 {
        Some(ros2::Ros2Out::open(bus, a.ros_domain, &a.ros_topic, &name, &a.frame_id, info)?)
    } else {
        None
    };
    let mut mcap = match &a.record_mcap {
        Some(p) => {
            let base = Some(ros2::namespace(&a.ros_topic)).filter(|b| !b.is_empty()).unwrap_or("/camera");
            Some(
                ros::record::Recorder::create(p, base, &a.frame_id, info)
                    .map_err(|e| anyhow::anyhow!("--record-mcap {e}"))?,
            )
        }
        None => None,
    };
    let max_frames = a.frames.map(|n| if a.bracket.is_some() { n * 5 } else { n }).unwrap_or(u64::MAX);
    let (mut metrics_every, mut fps) = (bus::Every::secs(METRICS_EVERY_S), bus::Rate::default());
    let mut timeouts = 0u32;
    let mut bracketer = Bracketer::new(&BRACKET_US);
    // A bracket being captured for the controller (Zhang 2024 asks for one every 15 frames).
    let mut live: Option<LiveBracket> = None;
    let mut latency_ms = 0.0;
    let mut incomplete_logged = Instant::now() - Duration::from_secs(10);
    // Incomplete frames since the last controlled one (reported in its telemetry row).
    let mut pending_incomplete = 0u64;
    tracing::info!("camera node `{}`: {} with {}", name, cam.describe(), a.controller);
    while s.frames < max_frames && !stop.load(Ordering::Relaxed) {
        // Between two frames: a validated policy moves in (the old one is dropped after the
        // frame, off the critical path).
        let mut retired = None;
        if let Some(p) = swap.take_ready() {
            let t = Instant::now();
            if !step.fits(&p) {
                tracing::info!(
                    "policy v{} takes {} frames of {}x{}: the stack starts over",
                    p.version,
                    p.net.frames,
                    p.net.input,
                    p.net.input
                );
                step.refit(p.net.input, p.net.frames);
            }
            s.versions.push(p.version);
            retired = policy.replace(p);
            s.max_swap_pause_ms = s.max_swap_pause_ms.max(t.elapsed().as_secs_f64() * 1e3);
        }
        let Grab { frame, skipped, incomplete } = match cam.next_frame(FRAME_TIMEOUT) {
            Ok(g) => {
                timeouts = 0;
                g
            }
            Err(FrameError::Incomplete(n)) => {
                // The stream is up, the link loses packets: count, never control on them.
                timeouts = 0;
                s.incomplete += n;
                pending_incomplete += n;
                if incomplete_logged.elapsed() >= Duration::from_secs(5) {
                    tracing::warn!("{}: {} incomplete frames so far (packets lost)", cam.describe(), s.incomplete);
                    incomplete_logged = Instant::now();
                }
                continue;
            }
            Err(FrameError::Timeout) if timeouts < TIMEOUTS_BEFORE_REOPEN => {
                if timeouts == 0 {
                    s.outages += 1;
                }
                timeouts += 1;
                tracing::warn!("no frame from {} for {} s", cam.describe(), timeouts);
                continue;
            }
            Err(e) => {
                if timeouts == 0 {
                    s.outages += 1;
                }
                let why = match e {
                    FrameError::Lost(m) => m,
                    _ => "no frame for 4 s".into(),
                };
                tracing::warn!("camera {} lost: {why}; reconnecting", cam.describe());
                drop(cam);
                let Some(c) = reopen(&src, &a, &stop) else { return Ok(s) };
                cam = c;
                s.reconnects += 1;
                ids.restart();
                tracing::info!("camera back: {}", cam.describe());
                if let Err(e) = cam.set_exposure(t_us, g_db) {
                    tracing::warn!("{}: {e:#}", cam.describe());
                }
                commands.sent(last_id, t_us, g_db);
                timeouts = 0;
                continue;
            }
        };
        let t0 = Instant::now();
        let id = ids.extend(frame.raw_id);
        last_id = id;
        s.skipped += skipped;
        s.incomplete += incomplete;
        let incomplete = incomplete + std::mem::take(&mut pending_incomplete);
        // The truth about this frame: its own chunk data, else what was commanded for it.
        let shown = match frame.chunk {
            Some((t, g)) => (t, g, wire::FrameMeta::Chunk),
            None => {
                let (t, g) = commands.at(id);
                (t, g, wire::FrameMeta::Commanded)
            }
        };
        let out = if a.bracket.is_some() {
            // Bracketing: each exposure held until a frame taken with it arrives, that frame
            // recorded, then the next exposure.
            let mean = frame.image.mean_normalised();
            if let Some(taken_us) = bracketer.frame(shown.0) {
                if let Some(r) = recorder.as_mut() {
                    r.write(&frame.image, taken_us, shown.1)?;
                }
            } else {
                // Not yet at the exposure asked for: wait for the next frame.
                continue;
            }
            StepOut { time_us: bracketer.exposure(), gain_db: 0.0, mean, under: 0.0, over: 0.0 }
        } else {
            let e = Exposure(shown.0 * 10f64.powf(shown.1 / 20.0));
            let held = |us: f64| StepOut {
                time_us: us,
                gain_db: 0.0,
                mean: frame.image.mean_normalised(),
                ..StepOut::default()
            };
            let out = match live.as_mut() {
                // A controller's bracket (Zhang 2024) is being captured; its frames still go out.
                Some(b) => match b.frame(shown.0, shown.1, || step.bracket_frame(&frame.image))? {
                    BracketStep::Hold(us) => held(us),
                    BracketStep::Done(bracket) => {
                        live = None;
                        s.brackets += 1;
                        step.step_with(&frame.image, e, policy.as_mut(), Some(&bracket))?
                    }
                    BracketStep::GaveUp => {
                        live = None;
                        tracing::warn!("{}: a bracket took over {BRACKET_MAX_FRAMES} frames; given up", cam.describe());
                        step.step(&frame.image, e, policy.as_mut())?
                    }
                },
                None if step.wants_bracket(&frame.image, policy.is_some())? => {
                    let b = LiveBracket::new();
                    let first = b.first();
                    live = Some(b);
                    held(first)
                }
                None => step.step(&frame.image, e, policy.as_mut())?,
            };
            if let Some(r) = recorder.as_mut() {
                r.write(&frame.image, shown.0, shown.1)?;
            }
            out
        };
        (t_us, g_db) = cam.round(out.time_us, out.gain_db);
        if let Err(e) = cam.set_exposure(t_us, g_db) {
            // A camera that cannot take a command is gone: the next wait for a frame finds out
            // and reconnects.
            tracing::warn!("{}: {e:#}", cam.describe());
        }
        commands.sent(id, t_us, g_db);
        latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        drop(retired);
        s.frames += 1;
        s.mean_intensity = out.mean;
        s.last_exposure = (t_us, g_db);
        let version = policy.as_ref().map_or(0, |p| p.version);
        let nth = s.frames.is_multiple_of(publish_every);
        if (images.is_some() || ros2.is_some()) && nth || mcap.is_some() {
            let m = image_message(&name, id, &frame, shown, version);
            if nth {
                if let Some(r) = ros2.as_mut() {
                    if let Err(e) = r.publish(&m) {
                        tracing::warn!("ROS 2 frame: {e:#}");
                    }
                }
            }
            if let Some(r) = mcap.as_mut() {
                let t = ros::msg::FrameTelemetry {
                    stamp: ros::msg::Time::from_ns(m.host_stamp_ns),
                    frame_id: a.frame_id.clone(),
                    frame: id,
                    exposure_us: shown.0,
                    gain_db: shown.1,
                    from_chunk_data: shown.2 == wire::FrameMeta::Chunk,
                    mean_intensity: out.mean,
                    under_fraction: out.under,
                    over_fraction: out.over,
                    latency_ms,
                    policy_version: version,
                };
                r.write(&m, Some(&t)).map_err(|e| anyhow::anyhow!("--record-mcap {e}"))?;
            }
            if let (Some(p), true) = (&images, nth) {
                match p.put(&Message::Image(m)) {
                    Ok(()) => s.published += 1,
                    Err(e) => tracing::warn!("image: {e}"),
                }
            }
        }
        let tm = wire::CameraTelemetry {
            node: name.clone(),
            frame: id,
            exposure_us: shown.0,
            gain_db: shown.1,
            mean_intensity: out.mean,
            under_fraction: out.under,
            over_fraction: out.over,
            latency_ms,
            policy_version: version,
        };
        if let Some(f) = csv.as_mut() {
            f.serialize(TelemetryRow {
                frame: id,
                exposure_us: shown.0,
                gain_db: shown.1,
                mean_intensity: out.mean,
                under: out.under,
                over: out.over,
                latency_ms,
                policy_version: version,
                skipped,
                incomplete,
                meta: match shown.2 {
                    wire::FrameMeta::Chunk => "chunk",
                    wire::FrameMeta::Commanded => "commanded",
                },
            })?;
        }
        if let Err(e) = telemetry.put(&Message::CameraTelemetry(tm)) {
            tracing::warn!("telemetry: {e}");
        }
        if a.preview_every > 0 && s.frames.is_multiple_of(a.preview_every) && a.bracket.is_none() {
            let (side, pixels) = step.preview();
            let p = wire::Preview { node: name.clone(), frame: id, width: side as u16, height: side as u16, pixels };
            if let Err(e) = bus.put(&preview_key, &Message::Preview(p)) {
                tracing::warn!("preview: {e}");
            }
        }
        if let Some(dt) = metrics_every.due() {
            let rb = cam.read_back().ok();
            s.read_back = rb;
            let m = CameraMetrics {
                frames: s.frames,
                fps: fps.per_s(s.frames, dt),
                skipped: s.skipped,
                incomplete: s.incomplete,
                command_latency_frames: s.command_latency,
                published: s.published,
                weights_rejected: swap.rejected.total(),
                weights_unsigned: swap.rejected.unsigned.load(Ordering::Relaxed),
                weights_untrusted: swap.rejected.untrusted.load(Ordering::Relaxed),
                weights_stale: swap.rejected.stale.load(Ordering::Relaxed),
                weights_invalid: swap.rejected.invalid.load(Ordering::Relaxed),
                weights_pulls: pulls.pulls.load(Ordering::Relaxed),
                weights_pull_failed: pulls.failed.load(Ordering::Relaxed),
                weights_pull_s: pulls.last_us.load(Ordering::Relaxed) as f64 * 1e-6,
                weights_pull_bytes: pulls.last_bytes.load(Ordering::Relaxed),
                policy_run: swap.accepted().run,
                policy_version: policy.as_ref().map(|p| p.version),
                latency_ms,
                mean_intensity: out.mean,
                exposure_us: t_us,
                gain_db: g_db,
                reconnects: s.reconnects,
                outages: s.outages,
                exposure_readback_us: rb.map(|r| r.0),
                gain_readback_db: rb.map(|r| r.1),
            };
            if let Err(e) = bus.publish_metrics(&mkey, &name, "camera", &m) {
                tracing::warn!("metrics: {e}");
            }
        }
    }
    if let Some(f) = csv.as_mut() {
        f.flush()?;
    }
    if let Some(r) = mcap.take() {
        let n = r.finish().map_err(|e| anyhow::anyhow!("--record-mcap {e}"))?;
        tracing::info!("recorded {n} frames");
    }
    s.read_back = cam.read_back().ok();
    s.rejected = swap.rejected.total();
    let r = &swap.rejected;
    s.rejected_by = [&r.unsigned, &r.untrusted, &r.stale, &r.invalid].map(|c| c.load(Ordering::Relaxed));
    stop.store(true, Ordering::Relaxed);
    for t in [swap_thread, pull_thread].into_iter().flatten() {
        let _ = t.join();
    }
    tracing::info!(
        "camera node stopped: {} frames, {} skipped, {} weights rejected, {} reconnects, last latency {latency_ms:.2} ms",
        s.frames,
        s.skipped,
        s.rejected,
        s.reconnects
    );
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bracketing_keeps_a_frame_only_once_it_shows_the_exposure_asked_for() {
        let mut b = Bracketer::new(&[50.0, 200.0, 1000.0]);
        // What each frame showed: the camera lags the writes by two frames, rounds 200 to 201.
        let shown = [5000.0, 5000.0, 50.0, 50.0, 50.0, 201.0, 201.0, 1000.0, 50.0];
        let mut recorded = Vec::new();
        let mut writes = vec![b.exposure()];
        for us in shown {
            if let Some(us) = b.frame(us) {
                recorded.push(us);
                writes.push(b.exposure());
            }
        }
        // Each recorded frame is labelled with the exposure it showed, never the one before.
        assert_eq!(recorded, [50.0, 201.0, 1000.0, 50.0]);
        assert_eq!(writes, [50.0, 200.0, 1000.0, 50.0, 200.0]);
        // Far off (10%) is not "taken with it".
        let mut b = Bracketer::new(&[1000.0]);
        assert_eq!(b.frame(1100.0), None);
        assert_eq!(b.frame(1015.0), Some(1015.0));
    }
}
