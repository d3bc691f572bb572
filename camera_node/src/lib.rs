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
//! The command line ([`args`]) is turned once into a typed [`plan`] (source, stage, collection,
//! sinks); the frame loop ([`run_on`]) reads the plan and composes three parts: the [`source`]
//! (the camera, frame ids, the commands and what each frame was taken with, outages and
//! reconnects), the [`stage`]s (data collection's bursts, which claim their frames first, then
//! control or bracket capture), and the [`sinks`] (recordings, the bus, ROS 2, metrics), which
//! take one record per frame built once and fail by a written policy: control never stops for a
//! sink, a publish that fails is counted, a recording that fails stops and says which frames it
//! lost. The policies come in on their own threads ([`weights`]); what a run did is its
//! [`report`].

pub mod aravis_cam;
pub mod args;
pub mod camera;
pub mod collect;
pub mod plan;
pub mod report;
pub mod ros2;
pub mod sinks;
pub mod source;
pub mod stage;
pub mod weights;

use anyhow::Context;
use bus::Bus;
use imaging::{control::Allocation, registry::ControllerSpec};
use plan::{CollectPlan, Plan, StagePlan, UploadPlan};
use policy::signing::Trust;
use policy::swap::{Accept, Swap};
use policy::{PolicyController as Policy, PolicyWeights};
use sinks::FrameRecord;
use source::{Next, Source};
use stage::{Stage, Stages};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

pub use args::Args;
pub use report::{image_message, CameraMetrics, Summary};
pub use source::{allocation, MAX_LATENCY_FRAMES};
pub use stage::{BracketStep, Bracketer, LiveBracket, BRACKET_MAX_FRAMES, BRACKET_TOLERANCE, BRACKET_US};
pub use weights::{build_policy, InferenceMode, PullStats, HAS_EXACT};

/// Opens the bus the arguments describe and runs the camera node on it.
pub fn run(a: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    let cfg = a.bus.cluster()?;
    let plan = a.plan()?;
    // Refused before anything opens: following the topic without knowing whom to trust.
    let accept = weights_acceptance(&plan.stage, &cfg)?;
    let bus = Bus::open(&cfg.bus)?;
    run_on(plan, &cfg, accept, &bus, stop)
}

/// What the node takes from the weights topic: signed by the launch file's `bus.trust` and
/// `--trust` keys (or anything, with `--insecure-accept-any-weights`, said loudly), for this
/// prefix, of the launch file's architecture (`train.sac.net`, the paper's by default).
pub fn weights_acceptance(stage: &StagePlan, cfg: &node::ClusterConfig) -> anyhow::Result<Accept> {
    let following = stage.weights();
    let trust = match (cfg.bus.trust.is_empty(), following) {
        (false, _) => Some(Trust::read(&cfg.bus.trust)?),
        (true, Some(w)) if !w.insecure_accept_any => anyhow::bail!(
            "--controller topic takes weights from the bus: give the learner's public key with --trust \
             FILE.pub (or bus.trust in the launch file; `expo keys generate` makes a pair), or \
             --insecure-accept-any-weights to let anyone on the bus steer this camera"
        ),
        (true, _) => None,
    };
    if trust.is_none() && following.is_some() {
        tracing::warn!(
            "INSECURE: --insecure-accept-any-weights: this camera takes unsigned weights from anyone on the bus"
        );
    }
    Ok(Accept { prefix: cfg.bus.prefix.clone(), trust, net: Some(cfg.train.sac.net.clone()) })
}

/// Runs the camera node's `plan` on `bus` (Zenoh, or a `MemoryHub` in tests) with the launch
/// file `cfg` (its prefix and architecture), taking weights as `accept` says: the frame loop of
/// a source (the camera), the stages (collection's claims, then control or bracket capture) and
/// the sinks, each frame's record built once for all of them.
pub fn run_on(
    plan: Plan,
    cfg: &node::ClusterConfig,
    accept: Accept,
    bus: &Bus,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<Summary> {
    let (prefix, name) = (cfg.bus.prefix.as_str(), plan.name.as_str());
    let pinned = pinned_policy(&plan.stage)?;
    let mut src = Source::open(plan.source.camera.clone(), plan.source.opts.clone())?;
    let alloc = allocation(&src.limits(), plan.source.max_exposure_us, plan.source.max_gain_db)?;
    let mut stages = Stages::new(first_stage(&plan.stage, alloc, pinned, cfg));
    let _alive = bus.alive(prefix, name)?;
    let weights = follow_weights(&plan.stage, accept, bus, prefix, &stop)?;
    let (collecting, uploader) = start_collecting(plan.collect.as_ref(), &mut stages, bus, prefix, name, &stop)?;
    let mut sinks = sinks::open(&plan.sinks, bus, prefix, name, (&weights.swap, &weights.pulls), &collecting)?;
    let latency = src.start(stages.main.first_setting(), plan.source.command_latency, stages.main.hold());
    stages.set_latency(latency);
    let mut s = Summary { command_latency: latency, ..Summary::default() };
    let started = Instant::now();
    tracing::info!("camera node `{name}`: {} with {}", src.describe(), plan.stage);
    while s.frames < plan.frames.unwrap_or(u64::MAX) && !stop.load(Ordering::Relaxed) {
        // Between two frames: a validated policy moves in (the old one is dropped after the
        // frame, off the critical path).
        let retired = weights.swap.take_ready().map(|p| {
            let t = Instant::now();
            s.versions.push(p.version);
            let old = stages.main.swap_in(p);
            s.max_swap_pause_ms = s.max_swap_pause_ms.max(t.elapsed().as_secs_f64() * 1e3);
            old
        });
        let f = match src.next(&stop) {
            Next::Frame(f) => f,
            Next::Nothing => continue,
            Next::Stopped => break,
        };
        let t0 = Instant::now();
        let setting_now = if s.frames == 0 { stages.main.first_setting() } else { s.last_exposure };
        let Some((out, collecting)) = stages.process(&f, &stages.now(started, setting_now))? else { continue };
        let setting = src.command(f.id, out.time_us, out.gain_db);
        let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        drop(retired);
        s.frames += 1;
        s.tally(&src, out.mean, setting, stages.main.brackets());
        s.read_back = src.read_back(false);
        let (version, control) = (stages.main.policy_version(), stages.main.control());
        let mut record = FrameRecord::new(name, &f, out, setting, latency_ms, version, control, &s);
        record.collecting = collecting;
        sinks.frame(&record);
        sinks.tally(&mut s);
    }
    stages.finish();
    finish_uploads(uploader, &collecting, &stop);
    s.collect = collecting.figures();
    sinks.finish();
    (s.sinks, s.read_back) = (sinks.reports(), src.read_back(true));
    sinks.tally(&mut s);
    s.tally(&src, s.mean_intensity, s.last_exposure, stages.main.brackets());
    s.count_rejected(&weights.swap.rejected);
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
fn first_stage(plan: &StagePlan, alloc: Allocation, pinned: Option<Policy>, cfg: &node::ClusterConfig) -> Stage {
    match plan {
        StagePlan::Capture => Stage::Capture(Bracketer::new(&BRACKET_US)),
        StagePlan::Control { controller, .. } => {
            let classical = if pinned.is_none() { controller.classical(&imaging::Response::linear()) } else { None };
            stage::control(alloc, pinned, classical, &cfg.train.sac.net)
        }
    }
}

/// The weights topic followed (when the controller is `topic`): each message checked by
/// `accept`, built by `--inference`'s runtime on its thread.
fn follow_weights(
    plan: &StagePlan,
    accept: Accept,
    bus: &Bus,
    prefix: &str,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<weights::Follow> {
    let mode = plan.inference();
    let swap = Swap::new(
        Box::new(move |w, name| {
            build_policy(w, name, mode)
                .map_err(|e| imaging::Error::Weights { origin: name.to_string(), msg: format!("{e:#}") })
        }),
        accept,
    );
    let follow = plan.weights();
    weights::Follow::start(bus, prefix, swap, follow.is_some(), follow.is_some_and(|w| w.pull), stop)
}

/// `--spool`'s collection: the collector, the stage that claims a burst's frames ahead of the
/// controller, and `--robot-key`'s uploader on a thread of its own.
fn start_collecting(
    plan: Option<&CollectPlan>,
    stages: &mut Stages,
    bus: &Bus,
    prefix: &str,
    name: &str,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<(collect::Collecting, Option<Uploading>)> {
    let mut handles = collect::Collecting::default();
    let Some(plan) = plan else { return Ok((handles, None)) };
    let spool = Arc::new(::collect::spool::Spool::open(&plan.spool, plan.spool_bytes)?);
    handles.spool = Some(spool.clone());
    if let Some(b) = &plan.bursts {
        let c = collect::Collector::new(b.spec.clone(), name, spool.clone(), &b.response)?;
        handles.collect = Some(c.stats.clone());
        tracing::info!("collecting bursts ({:?}) into the spool {}", b.spec, plan.spool.display());
        stages.claim_first(Box::new(c));
    }
    let Some(up) = &plan.upload else { return Ok((handles, None)) };
    let uploader = start_upload(up, bus, prefix, name, spool, &mut handles, stop)?;
    Ok((handles, Some(uploader)))
}

/// The uploader's thread, and how long the end of a run waits for it (`--upload-wait-s`).
struct Uploading {
    thread: std::thread::JoinHandle<()>,
    wait_s: f64,
}

/// The uploader on its thread (and `--upload-wait-s`): the robot's key and the store's read,
/// each error naming its flag.
fn start_upload(
    up: &UploadPlan,
    bus: &Bus,
    prefix: &str,
    name: &str,
    spool: Arc<::collect::spool::Spool>,
    handles: &mut collect::Collecting,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Uploading> {
    let key = ::collect::RobotKey::read(&up.key).with_context(|| format!("--robot-key {}", up.key.display()))?;
    let store = ::collect::TrustedStore::read(&up.store_key)
        .with_context(|| format!("--store-key {}", up.store_key.display()))?;
    tracing::info!(
        "uploading the spool to the dataset store (key {}) as robot `{name}` at {} kbit/s",
        store.fingerprint(),
        up.kbps
    );
    let cfg = ::collect::upload::UploadConfig::new(prefix, name, up.kbps);
    let mut u = ::collect::upload::Uploader::new(bus.clone(), cfg, key, store, spool);
    handles.upload = Some(u.stats.clone());
    let stop = stop.clone();
    let thread = std::thread::Builder::new().name("upload".into()).spawn(move || u.run(&stop))?;
    Ok(Uploading { thread, wait_s: up.wait_s })
}

/// At the end of a run: waits up to `--upload-wait-s` for the spool to empty, then stops the
/// uploader (a sequence under way resumes at the next start).
fn finish_uploads(uploader: Option<Uploading>, handles: &collect::Collecting, stop: &AtomicBool) {
    let Some(Uploading { thread, wait_s }) = uploader else { return };
    let until = Instant::now() + std::time::Duration::from_secs_f64(wait_s);
    let waiting = || handles.spool.as_ref().is_some_and(|s| s.sequences().is_ok_and(|v| !v.is_empty()));
    while Instant::now() < until && waiting() && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = thread.join();
}

/// `--controller policy:FILE`: the policy, read and built before anything opens.
fn pinned_policy(plan: &StagePlan) -> anyhow::Result<Option<Policy>> {
    let Some(ControllerSpec::Policy(path)) = plan.controller() else { return Ok(None) };
    let f = path.display();
    let w = PolicyWeights::read(path, None).with_context(|| format!("--controller policy:{f}"))?;
    let p = build_policy(&w, &format!("policy:{f}"), plan.inference())
        .with_context(|| format!("--controller policy:{f}"))?;
    tracing::info!("policy {f}: version {}, inference {}", p.version, p.describe());
    Ok(Some(p))
}
