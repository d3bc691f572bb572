//! The sinks of the frame loop: everything a controlled frame goes to, each taking the one
//! per-frame record built once ([`FrameRecord`]), each with a written error policy.
//!
//! Error policy, chosen for a robot (control never stops for a sink):
//! - **Network publishes** (frames on the bus, ROS 2, telemetry, preview, metrics) are best
//!   effort ([`OnError::Count`]): a failed publish is counted (`publish_failures` in the
//!   metrics and the summary), logged once and then at most every 10 s, and the next frame is
//!   tried; the link may come back.
//! - **Recordings** (`--record`/`--bracket` datasets, `--record-mcap`, `--telemetry-csv`) are
//!   the user's data ([`OnError::Stop`]): the first failed write (a full disk, a removed drive)
//!   is logged as an error naming the file and the frame, the recording is closed with what it
//!   had, and every frame after it is counted as unrecorded (`frames_unrecorded` in the metrics;
//!   the summary names the sink, the frame and the error; `camera_node` then exits with status 1
//!   once the run ends). Writes are not retried: a half-written MCAP chunk or PNG cannot be
//!   continued safely. The CSV is flushed every row, so the frame it stopped at is the first
//!   one missing from it.

use crate::report::{CameraMetrics, OnError, SinkReport, Summary};
use crate::source::Shown;
use crate::weights::PullStats;
use anyhow::Context;
use bus::{Bus, Publisher};
use policy::step::{ControlStep, StepOut};
use policy::swap::Swap;
use std::cell::OnceCell;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use wire::{keys, Message};

/// A controlled frame is on target when its mean intensity is within this of mid-grey (the
/// metrics' `on_target_share`).
pub const ON_TARGET: f64 = 0.2;
/// Metrics go out this often, seconds.
const METRICS_EVERY_S: f64 = 1.0;
/// A best-effort sink that keeps failing is logged about this often.
const WARN_EVERY: Duration = Duration::from_secs(10);

/// One controlled frame and what the loop did with it, built once for every sink.
pub struct FrameRecord<'a> {
    pub node: &'a str,
    /// Frames controlled so far, this one included.
    pub n: u64,
    pub id: u64,
    pub frame: &'a crate::camera::Frame,
    /// The setting the frame was taken with (its chunk data, or the command that applied).
    pub shown: Shown,
    /// What the stage saw in the frame (mean, under- and over-exposed fractions).
    pub out: StepOut,
    /// The setting commanded after this frame, as the camera runs it.
    pub setting: (f64, f64),
    /// The frame's arrival to its command, ms.
    pub latency_ms: f64,
    /// The policy that chose the setting (none: a classical controller, a capture).
    pub policy_version: Option<u64>,
    pub skipped: u64,
    pub incomplete: u64,
    /// The control step, for the network's view (none while capturing brackets).
    pub control: Option<&'a ControlStep>,
    /// The run so far (the sinks' counts up to the frame before this one; `sinks` empty until
    /// the end).
    pub totals: &'a Summary,
    /// Taken during a burst of data collection (`--collect`): its exposure is the bracket's.
    pub collecting: bool,
    image: OnceCell<Message>,
}

impl<'a> FrameRecord<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        node: &'a str,
        a: &'a crate::source::Arrival,
        out: StepOut,
        setting: (f64, f64),
        latency_ms: f64,
        policy_version: Option<u64>,
        control: Option<&'a ControlStep>,
        totals: &'a Summary,
    ) -> Self {
        FrameRecord {
            node,
            n: totals.frames,
            id: a.id,
            frame: &a.frame,
            shown: a.shown,
            out,
            setting,
            latency_ms,
            policy_version,
            skipped: a.skipped,
            incomplete: a.incomplete,
            control,
            totals,
            collecting: false,
            image: OnceCell::new(),
        }
    }

    /// The frame as the wire carries it (made on first use, once for every sink that sends it).
    pub fn image_message(&self) -> &Message {
        self.image.get_or_init(|| {
            Message::Image(crate::report::image_message(
                self.node,
                self.id,
                self.frame,
                (self.shown.exposure_us, self.shown.gain_db, self.shown.meta),
                self.policy_version,
                self.collecting,
            ))
        })
    }

    pub fn image(&self) -> &wire::ImageFrame {
        match self.image_message() {
            Message::Image(f) => f,
            _ => unreachable!("image_message holds an image"),
        }
    }

    /// The frame's figures as the bus carries them.
    pub fn telemetry(&self) -> wire::CameraTelemetry {
        wire::CameraTelemetry {
            node: self.node.to_string(),
            frame: self.id,
            exposure_us: self.shown.exposure_us,
            gain_db: self.shown.gain_db,
            mean_intensity: self.out.mean,
            under_fraction: self.out.under,
            over_fraction: self.out.over,
            latency_ms: self.latency_ms,
            policy_version: self.policy_version,
            collecting: self.collecting,
        }
    }

    /// The frame's figures as ROS 2 messages carry them (`expo_msgs/FrameTelemetry`), made from
    /// `telemetry`.
    pub fn ros_telemetry(&self, frame_id: &str) -> ros::msg::FrameTelemetry {
        let stamp = ros::msg::Time::from_ns(self.frame.host_stamp_ns);
        ros::msg::FrameTelemetry::from_wire(
            &self.telemetry(),
            stamp,
            frame_id,
            self.shown.meta == wire::FrameMeta::Chunk,
        )
    }
}

pub trait Sink {
    /// How the user named it (`--record-mcap run.mcap`, `ROS 2 /camera/image_raw`).
    fn name(&self) -> String;
    fn on_error(&self) -> OnError;
    /// One frame. `Ok(false)`: not this frame's turn (every Nth), nothing sent.
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool>;
    /// The run ended: flush and close.
    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}

struct Slot {
    sink: Box<dyn Sink>,
    report: SinkReport,
    warned: Option<Instant>,
}

/// The sinks of a run, each fed every controlled frame under its error policy.
#[derive(Default)]
pub struct Sinks {
    slots: Vec<Slot>,
}

impl Sinks {
    pub fn push(&mut self, sink: Box<dyn Sink>) {
        let report = SinkReport { name: sink.name(), on_error: Some(sink.on_error()), ..SinkReport::default() };
        self.slots.push(Slot { sink, report, warned: None });
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// One frame to every sink; no sink's failure reaches the caller (module docs).
    pub fn frame(&mut self, r: &FrameRecord) {
        for s in &mut self.slots {
            if s.report.stopped.is_some() {
                s.report.unrecorded += 1;
                continue;
            }
            match s.sink.frame(r) {
                Ok(true) => s.report.delivered += 1,
                Ok(false) => {}
                Err(e) if s.report.on_error == Some(OnError::Count) => {
                    s.report.failed += 1;
                    if s.warned.is_none_or(|t| t.elapsed() >= WARN_EVERY) {
                        tracing::warn!("{}: {e:#} ({} failed so far; going on)", s.report.name, s.report.failed);
                        s.warned = Some(Instant::now());
                    }
                }
                Err(e) => {
                    tracing::error!(
                        "{}: {e:#}: recording stopped at frame {} (control goes on; the frames from this one \
                         on are not recorded, and the run ends with an error)",
                        s.report.name,
                        r.id
                    );
                    s.report.stopped = Some((r.id, format!("{e:#}")));
                    s.report.unrecorded += 1;
                    if let Err(e) = s.sink.finish() {
                        tracing::warn!("{}: closing what it recorded: {e:#}", s.report.name);
                    }
                }
            }
        }
    }

    /// Flushes and closes every sink still running; a recording that cannot be finished is
    /// reported as stopped at the end.
    pub fn finish(&mut self) {
        for s in &mut self.slots {
            if s.report.stopped.is_some() {
                continue;
            }
            if let Err(e) = s.sink.finish() {
                tracing::error!("{}: finishing: {e:#}", s.report.name);
                if s.report.on_error == Some(OnError::Stop) {
                    s.report.stopped = Some((u64::MAX, format!("finishing: {e:#}")));
                }
            }
        }
    }

    pub fn reports(&self) -> Vec<SinkReport> {
        self.slots.iter().map(|s| s.report.clone()).collect()
    }

    /// The run's counts of what the sinks did (no allocation: this runs every frame): frames
    /// on the bus, publishes that failed, frames a recording missed.
    pub fn tally(&self, s: &mut Summary) {
        s.published = self.delivered(IMAGE_SINK);
        s.publish_failures = self.slots.iter().map(|x| x.report.failed).sum();
        s.frames_unrecorded = self.slots.iter().map(|x| x.report.unrecorded).sum();
    }

    /// Frames delivered by the sink of this name.
    pub fn delivered(&self, name: &str) -> u64 {
        self.slots.iter().filter(|s| s.report.name == name).map(|s| s.report.delivered).sum()
    }
}

// --- the user's recordings ------------------------------------------------------------------

/// `--record DIR` / `--bracket DIR`: the frames as a sequence in the paper's layout.
pub struct DatasetSink {
    flag: &'static str,
    dir: PathBuf,
    w: imaging::dataset::SequenceWriter,
}

impl DatasetSink {
    pub fn create(flag: &'static str, dir: &Path) -> anyhow::Result<Self> {
        let w = imaging::dataset::SequenceWriter::new(dir).with_context(|| format!("{flag} {}", dir.display()))?;
        Ok(DatasetSink { flag, dir: dir.to_path_buf(), w })
    }
}

impl Sink for DatasetSink {
    fn name(&self) -> String {
        format!("{} {}", self.flag, self.dir.display())
    }
    fn on_error(&self) -> OnError {
        OnError::Stop
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        self.w.write(&r.frame.image, r.shown.exposure_us, r.shown.gain_db)?;
        Ok(true)
    }
}

/// `--record-mcap FILE`: frames, camera info and telemetry as MCAP (ROS 2 profile).
pub struct McapSink {
    path: PathBuf,
    frame_id: String,
    rec: Option<ros::record::Recorder>,
}

impl McapSink {
    pub fn create(
        path: &Path,
        ros_topic: &str,
        frame_id: &str,
        info: Option<ros::msg::PinholeInfo>,
    ) -> anyhow::Result<Self> {
        let base = Some(crate::ros2::namespace(ros_topic)).filter(|b| !b.is_empty()).unwrap_or("/camera");
        let rec = ros::record::Recorder::create(path, base, frame_id, info)
            .map_err(|e| anyhow::anyhow!("--record-mcap {e}"))?;
        Ok(McapSink { path: path.to_path_buf(), frame_id: frame_id.to_string(), rec: Some(rec) })
    }
}

impl Sink for McapSink {
    fn name(&self) -> String {
        format!("--record-mcap {}", self.path.display())
    }
    fn on_error(&self) -> OnError {
        OnError::Stop
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        let rec = self.rec.as_mut().ok_or_else(|| anyhow::anyhow!("closed"))?;
        rec.write(r.image(), Some(&r.ros_telemetry(&self.frame_id))).map_err(anyhow::Error::msg)?;
        Ok(true)
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(rec) = self.rec.take() {
            let n = rec.finish().map_err(anyhow::Error::msg)?;
            tracing::info!("{}: recorded {n} frames", self.name());
        }
        Ok(())
    }
}

/// One row of `--telemetry-csv`: the frame's `telemetry` (its node apart; `under_fraction` and
/// `over_fraction` as `under` and `over`) and what only the file keeps.
#[derive(serde::Serialize)]
struct TelemetryRow {
    frame: u64,
    exposure_us: f64,
    gain_db: f64,
    mean_intensity: f64,
    under: f64,
    over: f64,
    latency_ms: f64,
    /// Empty while no policy steers the camera.
    policy_version: Option<u64>,
    skipped: u64,
    incomplete: u64,
    /// `chunk` (the frame's own) or `commanded`.
    meta: &'static str,
    /// 1: taken during a burst of data collection (the bracket's exposure, not the
    /// controller's).
    collecting: u8,
}

impl TelemetryRow {
    fn new(t: &wire::CameraTelemetry, r: &FrameRecord) -> Self {
        TelemetryRow {
            frame: t.frame,
            exposure_us: t.exposure_us,
            gain_db: t.gain_db,
            mean_intensity: t.mean_intensity,
            under: t.under_fraction,
            over: t.over_fraction,
            latency_ms: t.latency_ms,
            policy_version: t.policy_version,
            skipped: r.skipped,
            incomplete: r.incomplete,
            meta: match r.shown.meta {
                wire::FrameMeta::Chunk => "chunk",
                wire::FrameMeta::Commanded => "commanded",
            },
            collecting: t.collecting as u8,
        }
    }
}

/// `--telemetry-csv FILE`: one row per frame, flushed every row.
pub struct CsvSink {
    path: PathBuf,
    w: csv::Writer<std::fs::File>,
}

impl CsvSink {
    pub fn create(path: &Path) -> anyhow::Result<Self> {
        let w = csv::Writer::from_path(path).with_context(|| format!("--telemetry-csv {}", path.display()))?;
        Ok(CsvSink { path: path.to_path_buf(), w })
    }
}

impl Sink for CsvSink {
    fn name(&self) -> String {
        format!("--telemetry-csv {}", self.path.display())
    }
    fn on_error(&self) -> OnError {
        OnError::Stop
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        self.w.serialize(TelemetryRow::new(&r.telemetry(), r))?;
        self.w.flush()?;
        Ok(true)
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(self.w.flush()?)
    }
}

// --- network publishes (best effort) ---------------------------------------------------------

/// `--publish`: every Nth frame at full resolution on `<prefix>/image/<node>`.
pub struct ImageSink {
    p: Publisher,
    every: u64,
}

/// The image sink's name, for [`Sinks::delivered`].
pub const IMAGE_SINK: &str = "frames on the bus";

impl ImageSink {
    pub fn open(bus: &Bus, prefix: &str, node: &str, every: u64) -> anyhow::Result<Self> {
        Ok(ImageSink { p: bus.stream_publisher(&keys::image(prefix, node))?, every: every.max(1) })
    }
}

impl Sink for ImageSink {
    fn name(&self) -> String {
        IMAGE_SINK.into()
    }
    fn on_error(&self) -> OnError {
        OnError::Count
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        if !r.n.is_multiple_of(self.every) {
            return Ok(false);
        }
        self.p.put(r.image_message())?;
        Ok(true)
    }
}

/// `--ros2`: every Nth frame as `sensor_msgs/msg/Image` (and camera info). Frames of a burst
/// of data collection are withheld (a ROS consumer, VO, cannot tell a bracket's exposure from
/// the controller's; `collect_frames` in the metrics counts them).
pub struct Ros2Sink {
    out: crate::ros2::Ros2Out,
    topic: String,
    every: u64,
}

impl Ros2Sink {
    pub fn new(out: crate::ros2::Ros2Out, topic: &str, every: u64) -> Self {
        Ros2Sink { out, topic: topic.to_string(), every: every.max(1) }
    }
}

impl Sink for Ros2Sink {
    fn name(&self) -> String {
        format!("ROS 2 {}", self.topic)
    }
    fn on_error(&self) -> OnError {
        OnError::Count
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        if !r.n.is_multiple_of(self.every) {
            return Ok(false);
        }
        if r.collecting {
            return Ok(false);
        }
        self.out.publish(r.image())?;
        Ok(true)
    }
}

/// Every frame's figures on `<prefix>/telemetry/<node>`.
pub struct TelemetrySink {
    p: Publisher,
}

impl TelemetrySink {
    pub fn open(bus: &Bus, prefix: &str, node: &str) -> anyhow::Result<Self> {
        Ok(TelemetrySink { p: bus.publisher(&keys::telemetry(prefix, node))? })
    }
}

impl Sink for TelemetrySink {
    fn name(&self) -> String {
        "telemetry".into()
    }
    fn on_error(&self) -> OnError {
        OnError::Count
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        self.p.put(&Message::CameraTelemetry(r.telemetry()))?;
        Ok(true)
    }
}

/// `--preview-every N`: the network's view (84x84, 8-bit) on `<prefix>/preview/<node>`.
pub struct PreviewSink {
    bus: Bus,
    key: String,
    every: u64,
}

impl PreviewSink {
    pub fn new(bus: &Bus, prefix: &str, node: &str, every: u64) -> Self {
        PreviewSink { bus: bus.clone(), key: keys::preview(prefix, node), every: every.max(1) }
    }
}

impl Sink for PreviewSink {
    fn name(&self) -> String {
        "preview".into()
    }
    fn on_error(&self) -> OnError {
        OnError::Count
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        let Some(step) = r.control.filter(|_| r.n.is_multiple_of(self.every)) else { return Ok(false) };
        let (side, pixels) = step.preview();
        let p =
            wire::Preview { node: r.node.to_string(), frame: r.id, width: side as u16, height: side as u16, pixels };
        self.bus.put(&self.key, &Message::Preview(p))?;
        Ok(true)
    }
}

/// The node's metrics on `<prefix>/metrics/<node>`, about once a second.
pub struct MetricsSink {
    bus: Bus,
    key: String,
    swap: Arc<Swap>,
    pulls: Arc<PullStats>,
    collecting: crate::collect::Collecting,
    /// Controlled frames since the last report, and those on target (see `ON_TARGET`).
    window: (u64, u64),
    every: bus::Every,
    fps: bus::Rate,
}

impl MetricsSink {
    /// Metrics every `every_s` seconds.
    pub fn new(bus: &Bus, prefix: &str, node: &str, (swap, pulls): (Arc<Swap>, Arc<PullStats>), every_s: f64) -> Self {
        MetricsSink {
            bus: bus.clone(),
            key: keys::metrics(prefix, node),
            swap,
            pulls,
            collecting: Default::default(),
            window: (0, 0),
            every: bus::Every::secs(every_s),
            fps: bus::Rate::default(),
        }
    }
}

impl Sink for MetricsSink {
    fn name(&self) -> String {
        "metrics".into()
    }
    fn on_error(&self) -> OnError {
        OnError::Count
    }
    fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
        if !r.collecting {
            self.window.0 += 1;
            self.window.1 += ((r.out.mean - 0.5).abs() <= ON_TARGET) as u64;
        }
        let Some(dt) = self.every.due() else { return Ok(false) };
        let on_target_share = match std::mem::take(&mut self.window) {
            (0, _) => None,
            (n, on) => Some(on as f64 / n as f64),
        };
        let (s, w, p) = (r.totals, &self.swap.rejected, &self.pulls);
        let load = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
        let m = CameraMetrics {
            frames: s.frames,
            fps: self.fps.per_s(s.frames, dt),
            skipped: s.skipped,
            incomplete: s.incomplete,
            command_latency_frames: s.command_latency,
            published: s.published,
            publish_failures: s.publish_failures,
            frames_unrecorded: s.frames_unrecorded,
            weights_rejected: w.total(),
            weights_unsigned: load(&w.unsigned),
            weights_untrusted: load(&w.untrusted),
            weights_stale: load(&w.stale),
            weights_invalid: load(&w.invalid),
            weights_pulls: load(&p.pulls),
            weights_pull_failed: load(&p.failed),
            weights_pull_s: load(&p.last_us) as f64 * 1e-6,
            weights_pull_bytes: load(&p.last_bytes),
            policy_run: self.swap.accepted().run,
            policy_version: r.policy_version,
            latency_ms: r.latency_ms,
            mean_intensity: r.out.mean,
            exposure_us: r.setting.0,
            gain_db: r.setting.1,
            reconnects: s.reconnects,
            outages: s.outages,
            exposure_readback_us: s.read_back.map(|r| r.0),
            gain_readback_db: s.read_back.map(|r| r.1),
            collect: self.collecting.figures(),
            on_target_share,
        };
        self.bus.publish_metrics(&self.key, r.node, "camera", &m)?;
        Ok(true)
    }
}

/// What the camera node records and publishes, each its own field: made once from the
/// arguments (`Args::sink_plan`), read by `open`. A new output is a sink and a field here.
#[derive(Clone, Debug, Default)]
pub struct SinkPlan {
    /// `--record DIR`: every controlled frame as a dataset.
    pub record: Option<PathBuf>,
    /// `--bracket DIR`: the brackets as a dataset.
    pub bracket: Option<PathBuf>,
    /// `--camera-info FILE`: intrinsics for the MCAP and ROS 2 camera info.
    pub camera_info: Option<PathBuf>,
    /// `--record-mcap FILE`: a ROS 2 bag.
    pub record_mcap: Option<PathBuf>,
    /// `--telemetry-csv FILE`: one row a frame.
    pub telemetry_csv: Option<PathBuf>,
    /// Frames on `<prefix>/image/<node>`: `publish`, or every Nth with `publish_every`.
    pub publish: bool,
    pub publish_every: Option<u64>,
    /// ROS 2 through rmw_zenoh: on, its domain, topic and frame id.
    pub ros2: bool,
    pub ros_domain: u32,
    pub ros_topic: String,
    pub frame_id: String,
    /// A preview every Nth frame (0: none).
    pub preview_every: u64,
}

/// The sinks the plan asks for, recordings first, then the publishes.
pub fn open(
    a: &SinkPlan,
    bus: &Bus,
    prefix: &str,
    node: &str,
    weights: (&Arc<Swap>, &Arc<PullStats>),
    collecting: &crate::collect::Collecting,
) -> anyhow::Result<Sinks> {
    let mut s = Sinks::default();
    if let Some(d) = &a.record {
        s.push(Box::new(DatasetSink::create("--record", d)?));
    }
    if let Some(d) = &a.bracket {
        s.push(Box::new(DatasetSink::create("--bracket", d)?));
    }
    let info = match &a.camera_info {
        Some(p) => {
            let i =
                imaging::intrinsics::Intrinsics::read(p).with_context(|| format!("--camera-info {}", p.display()))?;
            let (width, height) = (i.width as u32, i.height as u32);
            Some(ros::msg::PinholeInfo { fx: i.fx, fy: i.fy, cx: i.cx, cy: i.cy, width, height })
        }
        None => None,
    };
    if let Some(p) = &a.record_mcap {
        s.push(Box::new(McapSink::create(p, &a.ros_topic, &a.frame_id, info)?));
    }
    if let Some(p) = &a.telemetry_csv {
        s.push(Box::new(CsvSink::create(p)?));
    }
    let every = a.publish_every.unwrap_or(1);
    if a.publish || a.publish_every.is_some() {
        s.push(Box::new(ImageSink::open(bus, prefix, node, every)?));
    }
    if a.ros2 {
        let out = crate::ros2::Ros2Out::open(bus, a.ros_domain, &a.ros_topic, node, &a.frame_id, info)?;
        s.push(Box::new(Ros2Sink::new(out, &a.ros_topic, every)));
    }
    s.push(Box::new(TelemetrySink::open(bus, prefix, node)?));
    if a.preview_every > 0 {
        s.push(Box::new(PreviewSink::new(bus, prefix, node, a.preview_every)));
    }
    let weights = (weights.0.clone(), weights.1.clone());
    let mut metrics = MetricsSink::new(bus, prefix, node, weights, METRICS_EVERY_S);
    metrics.collecting = collecting.clone();
    s.push(Box::new(metrics));
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Frame;
    use crate::source::Arrival;
    use std::sync::Mutex;

    /// A frame of 32x24 at `level`, shown at `us` µs, id `id`.
    fn arrival(id: u64, level: u16, us: f64) -> Arrival {
        let mut image = imaging::Image::<u16>::new(32, 24);
        image.data.iter_mut().enumerate().for_each(|(i, p)| *p = level.saturating_add(i as u16 % 7));
        let frame = Frame {
            image,
            raw_id: id,
            camera_stamp_ns: 5,
            host_stamp_ns: 1_700_000_000_000_000_000 + id,
            bits: 16,
            chunk: None,
        };
        Arrival {
            id,
            frame,
            shown: Shown { exposure_us: us, gain_db: 1.5, meta: wire::FrameMeta::Commanded },
            skipped: 0,
            incomplete: id % 2,
        }
    }

    /// Feeds frames 1..=n (frame k at k*100 µs) through `sinks`, as the loop does.
    fn run(sinks: &mut Sinks, n: u64, version: Option<u64>, control: Option<&ControlStep>) -> Summary {
        let mut s = Summary::default();
        for k in 1..=n {
            let a = arrival(k, 20_000, k as f64 * 100.0);
            s.frames += 1;
            let out = StepOut { time_us: 999.0, gain_db: 0.0, mean: 0.3, under: 0.01, over: 0.02 };
            sinks.frame(&FrameRecord::new("cam", &a, out, (1000.0, 0.0), 0.5, version, control, &s));
            sinks.tally(&mut s);
        }
        sinks.finish();
        s.sinks = sinks.reports();
        sinks.tally(&mut s);
        s
    }

    #[test]
    fn the_csv_has_a_row_per_frame_and_no_version_while_no_policy_steers() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.csv");
        let mut sinks = Sinks::default();
        sinks.push(Box::new(CsvSink::create(&p).unwrap()));
        run(&mut sinks, 3, None, None);
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "frame,exposure_us,gain_db,mean_intensity,under,over,latency_ms,policy_version,skipped,incomplete,meta,collecting"
        );
        assert_eq!(lines[1], "1,100.0,1.5,0.3,0.01,0.02,0.5,,0,1,commanded,0");
        assert_eq!(lines.len(), 4);
        let mut sinks = Sinks::default();
        sinks.push(Box::new(CsvSink::create(&p).unwrap()));
        run(&mut sinks, 1, Some(0), None);
        assert!(std::fs::read_to_string(&p).unwrap().contains(",0.5,0,0,1,commanded"), "version 0 is a version");
    }

    #[test]
    fn every_telemetry_figure_reaches_the_csv_and_the_ros_message_with_its_value() {
        // The figures are declared once (`wire::CameraTelemetry`); a field added there and not
        // carried to the file or the ROS message fails here.
        let a = arrival(7, 20_000, 700.0);
        let out = StepOut { time_us: 999.0, gain_db: 0.0, mean: 0.3, under: 0.01, over: 0.02 };
        let summary = Summary::default();
        let mut r = FrameRecord::new("cam", &a, out, (1000.0, 0.0), 0.5, Some(4), None, &summary);
        r.collecting = true;
        let t = r.telemetry();
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(&t).unwrap();
        let wire_csv = String::from_utf8(w.into_inner().unwrap()).unwrap();
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(TelemetryRow::new(&t, &r)).unwrap();
        let row_csv = String::from_utf8(w.into_inner().unwrap()).unwrap();
        let table = |text: &str| -> Vec<(String, String)> {
            let mut l = text.lines();
            let (h, v) = (l.next().unwrap(), l.next().unwrap());
            h.split(',').map(String::from).zip(v.split(',').map(String::from)).collect()
        };
        let row = table(&row_csv);
        let column = |name: &str| row.iter().find(|(h, _)| h == name).map(|(_, v)| v.clone());
        for (field, value) in table(&wire_csv) {
            let (name, value) = match field.as_str() {
                "node" => continue,
                "under_fraction" => ("under", value),
                "over_fraction" => ("over", value),
                // csv writes a bool as `true`; the file's column is 0/1.
                "collecting" => ("collecting", if value == "true" { "1".into() } else { "0".into() }),
                f => (f, value),
            };
            assert_eq!(column(name), Some(value), "`{field}` in the CSV row");
        }
        let ros = r.ros_telemetry("camera");
        assert_eq!(
            (ros.frame, ros.exposure_us, ros.gain_db, ros.mean_intensity, ros.under_fraction, ros.over_fraction),
            (t.frame, t.exposure_us, t.gain_db, t.mean_intensity, t.under_fraction, t.over_fraction)
        );
        assert_eq!((ros.latency_ms, ros.policy_version, ros.collecting), (t.latency_ms, Some(4), true));
        assert_eq!(ros.stamp, ros::msg::Time::from_ns(a.frame.host_stamp_ns));
        assert!(!ros.from_chunk_data, "a commanded frame");
    }

    #[test]
    fn a_dataset_recording_keeps_every_frame_with_the_exposure_it_was_taken_with() {
        let d = tempfile::tempdir().unwrap();
        let mut sinks = Sinks::default();
        sinks.push(Box::new(DatasetSink::create("--record", d.path()).unwrap()));
        let s = run(&mut sinks, 3, None, None);
        assert_eq!(s.sinks[0].delivered, 3);
        let index = std::fs::read_to_string(d.path().join("cam0.txt")).unwrap();
        let rows: Vec<Vec<&str>> = index.lines().map(|l| l.split(' ').collect()).collect();
        assert_eq!(
            rows.iter().map(|r| (r[0], r[2], r[3])).collect::<Vec<_>>(),
            [("0", "100.000", "1.500"), ("1", "200.000", "1.500"), ("2", "300.000", "1.500")]
        );
        let img = imaging::imageio::read_u16(&d.path().join("cam0/00000002.png")).unwrap();
        assert_eq!(img.data, arrival(3, 20_000, 0.0).frame.image.data, "the frame's own pixels, 16-bit");
    }

    #[test]
    fn an_mcap_recording_holds_every_frame_and_its_telemetry() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("r.mcap");
        let mut sinks = Sinks::default();
        sinks.push(Box::new(McapSink::create(&p, "/cam/image_raw", "cam_optical", None).unwrap()));
        run(&mut sinks, 4, Some(7), None);
        let rec = ros::record::read(&p).unwrap();
        let frames: Vec<u64> = rec.iter().filter_map(|r| r.telemetry.as_ref().map(|t| t.frame)).collect();
        assert_eq!(frames, [1, 2, 3, 4]);
        let t = rec[0].telemetry.as_ref().unwrap();
        assert_eq!(
            (t.exposure_us, t.gain_db, t.policy_version, t.frame_id.as_str()),
            (100.0, 1.5, Some(7), "cam_optical")
        );
        assert_eq!((rec[0].image.width, rec[0].image.height), (32, 24));
    }

    /// Every message of `key` a memory bus carries, decoded.
    fn collect(bus: &Bus, key: &str) -> (Arc<Mutex<Vec<Message>>>, bus::Declared) {
        let got = Arc::new(Mutex::new(Vec::new()));
        let g = got.clone();
        let sub = bus.subscribe(key, bus::counter(), move |_, m| g.lock().unwrap().push(m)).unwrap();
        (got, sub)
    }

    #[test]
    fn the_bus_sinks_send_frames_telemetry_and_previews_at_their_pace() {
        let hub = bus::MemoryHub::new();
        let bus = Bus::memory(&hub);
        let (images, _a) = collect(&bus, &keys::image("p", "cam"));
        let (tele, _b) = collect(&bus, &keys::telemetry("p", "cam"));
        let (prev, _c) = collect(&bus, &keys::preview("p", "cam"));
        let mut sinks = Sinks::default();
        sinks.push(Box::new(ImageSink::open(&bus, "p", "cam", 2).unwrap()));
        sinks.push(Box::new(TelemetrySink::open(&bus, "p", "cam").unwrap()));
        sinks.push(Box::new(PreviewSink::new(&bus, "p", "cam", 3)));
        let step = ControlStep::new(imaging::control::Allocation::default(), None, 8, 1);
        let s = run(&mut sinks, 6, Some(4), Some(&step));
        assert_eq!(sinks.delivered(IMAGE_SINK), 3, "every 2nd of 6");
        let images = images.lock().unwrap();
        let ids: Vec<(u64, Option<u64>, f64)> = images
            .iter()
            .map(|m| match m {
                Message::Image(f) => (f.frame, f.policy_version, f.exposure_us),
                _ => panic!("{m:?}"),
            })
            .collect();
        assert_eq!(ids, [(2, Some(4), 200.0), (4, Some(4), 400.0), (6, Some(4), 600.0)]);
        let tele = tele.lock().unwrap();
        assert_eq!(tele.len(), 6);
        assert!(
            matches!(&tele[2], Message::CameraTelemetry(t) if t.frame == 3 && t.exposure_us == 300.0 && t.mean_intensity == 0.3)
        );
        let prev = prev.lock().unwrap();
        assert!(
            matches!(&prev[..], [Message::Preview(a), Message::Preview(b)] if a.frame == 3 && b.frame == 6 && a.pixels.len() == 64)
        );
        assert_eq!(s.publish_failures, 0);
    }

    #[test]
    fn the_metrics_say_what_runs_and_what_the_sinks_lost() {
        let hub = bus::MemoryHub::new();
        let bus = Bus::memory(&hub);
        let (got, _s) = collect(&bus, &keys::metrics("p", "cam"));
        let swap = Arc::new(Swap::new(
            Box::new(|_, n| Err(imaging::Error::Weights { origin: n.into(), msg: "none here".into() })),
            policy::swap::Accept { prefix: "p".into(), trust: None, net: None },
        ));
        let mut sinks = Sinks::default();
        sinks.push(Box::new(MetricsSink::new(&bus, "p", "cam", (swap, Arc::new(PullStats::default())), 0.0)));
        run(&mut sinks, 2, None, None);
        let got = got.lock().unwrap();
        let Some(Message::Metrics(m)) = got.first() else { panic!("{got:?}") };
        let v = &m.values;
        assert_eq!((m.node.as_str(), m.role.as_str(), v["frames"]), ("cam", "camera", 1.0));
        assert_eq!((v["exposure_us"], v["frames_unrecorded"], v["publish_failures"]), (1000.0, 0.0, 0.0));
        assert!(!v.contains_key("policy_version"), "no policy: no version, {v:?}");
    }

    /// A publish that fails on every odd frame.
    struct Flaky(u64);
    impl Sink for Flaky {
        fn name(&self) -> String {
            "flaky".into()
        }
        fn on_error(&self) -> OnError {
            OnError::Count
        }
        fn frame(&mut self, r: &FrameRecord) -> anyhow::Result<bool> {
            anyhow::ensure!(r.n.is_multiple_of(2), "link down");
            self.0 += 1;
            Ok(true)
        }
    }

    #[test]
    fn a_failing_sink_loses_nothing_silently_and_stops_no_other_sink() {
        let d = tempfile::tempdir().unwrap();
        let kept = d.path().join("kept.csv");
        let mut sinks = Sinks::default();
        // A full disk: Linux's /dev/full fails every write with ENOSPC.
        sinks.push(Box::new(CsvSink::create(Path::new("/dev/full")).unwrap()));
        sinks.push(Box::new(Flaky(0)));
        sinks.push(Box::new(CsvSink::create(&kept).unwrap()));
        let s = run(&mut sinks, 10, None, None);
        let [full, flaky, ok] = &s.sinks[..] else { panic!("{:?}", s.sinks) };
        assert_eq!(full.stopped.as_ref().map(|x| x.0), Some(1), "stopped at the first frame: {full:?}");
        assert!(full.stopped.as_ref().unwrap().1.contains("No space left on device"), "{full:?}");
        assert_eq!((full.delivered, full.unrecorded), (0, 10), "every frame after it counted");
        assert_eq!((flaky.delivered, flaky.failed, flaky.stopped.is_none()), (5, 5, true), "a publish goes on");
        assert_eq!((ok.delivered, ok.unrecorded), (10, 0));
        assert_eq!(std::fs::read_to_string(&kept).unwrap().lines().count(), 11, "the other recording is whole");
        assert_eq!((s.frames_unrecorded, s.publish_failures), (10, 5));
        let e = s.check_recordings().unwrap_err().to_string();
        assert!(
            e.contains("--telemetry-csv /dev/full: stopped at frame 1") && e.contains("10 frames not recorded"),
            "{e}"
        );
    }
}
