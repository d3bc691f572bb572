//! Data collection on the robot (`--collect`): bursts of consecutive brackets, written to the
//! spool as sequences in the paper's layout for the learner, while the camera otherwise runs
//! under its controller.
//!
//! A burst pauses the controller: for K brackets the camera cycles the paper's five exposures
//! at 0 dB (each held until a frame shows it, that frame kept, as `--bracket` does), then the
//! setting from before the burst is commanded again and control goes on. Every frame taken
//! while the burst runs, and the command latency's frames after it, is marked `collecting`: on
//! the bus (`ImageFrame::collecting`, `CameraTelemetry::collecting`), in the ROS 2 telemetry
//! (`expo_msgs/FrameTelemetry.collecting`), and the ROS 2 image topic withholds them, so a VO
//! fed from it sees a gap (as for skipped frames) rather than frames at a bracket's exposure.
//! What a burst costs the controlled stream is counted: `collect_frames` (frames off target).
//!
//! When: `every:T` (a burst every T seconds), or `on-change[:F]` (when the scene's brightness,
//! the controlled frames' mean intensity per unit of exposure, has moved by more than a factor
//! F, 2 by default, since the last burst: the policy meets a scene it has not seen collected;
//! `every:T` then is the shortest time between two bursts), or `continuous` (one burst after the
//! other and no control at all: a second camera beside the controlled one, as in the paper's
//! rig, whose every frame is the collection's).
//!
//! The PNG writes happen on a thread of their own (`Writer`): the frame loop only copies the
//! kept frame and hands it over; a writer that falls behind (a full queue) makes the burst be
//! given up rather than the loop wait.

use crate::source::Arrival;
use crate::stage::{Bracketer, Claim, Now, BRACKET_MAX_FRAMES, BRACKET_US};
use collect::pack::Collected;
use collect::spool::Spool;
use policy::step::StepOut;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;

/// Kept frames the writer thread may lag behind by (a burst's frames in flight).
const WRITE_QUEUE: usize = 64;
/// The bracket exposure whose frames give a burst's brightness range (1 ms, the middle one).
const REFERENCE: usize = 2;

/// When a burst starts.
#[derive(Clone, Debug, PartialEq)]
pub enum Trigger {
    Every(f64),
    /// One burst after the other, the camera never controlled: the paper's second camera,
    /// bracketing beside the one that controls.
    Continuous,
    /// The brightness factor, and the shortest time between bursts (seconds, 0: none).
    OnChange {
        factor: f64,
        every: f64,
    },
}

/// `--collect burst:K,every:T`, `burst:K,on-change[:F][,every:T]` or `burst:K,continuous`.
#[derive(Clone, Debug, PartialEq)]
pub struct CollectSpec {
    pub brackets: u32,
    pub trigger: Trigger,
}

impl std::str::FromStr for CollectSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let usage = "expected burst:K,every:T (seconds), burst:K,on-change[:F][,every:T] or burst:K,continuous";
        let (mut k, mut every, mut change, mut continuous) = (None, None, None, false);
        for part in s.split(',') {
            let (name, value) = part.split_once(':').map_or((part, None), |(n, v)| (n, Some(v)));
            let num = |v: Option<&str>| -> Result<f64, String> {
                let v = v.ok_or_else(|| format!("`{s}`: `{name}` needs a value; {usage}"))?;
                let x: f64 = v.trim().parse().map_err(|_| format!("`{s}`: `{name}:{v}` is not a number"))?;
                if !x.is_finite() || x <= 0.0 {
                    return Err(format!("`{s}`: `{name}:{v}` must be positive"));
                }
                Ok(x)
            };
            match name.trim() {
                "burst" => {
                    let x = num(value)?;
                    if x.fract() != 0.0 || !(2.0..=10_000.0).contains(&x) {
                        return Err(format!(
                            "`{s}`: burst:{x}: 2 to 10000 whole brackets (a training sequence needs two)"
                        ));
                    }
                    k = Some(x as u32);
                }
                "every" => every = Some(num(value)?),
                "continuous" if value.is_none() => continuous = true,
                "on-change" => {
                    let f = if value.is_some() { num(value)? } else { 2.0 };
                    if f <= 1.0 {
                        return Err(format!("`{s}`: on-change:{f}: a brightness factor above 1"));
                    }
                    change = Some(f);
                }
                other => return Err(format!("`{s}`: unknown `{other}`; {usage}")),
            }
        }
        let brackets = k.ok_or_else(|| format!("`{s}`: no burst:K; {usage}"))?;
        let trigger = match (change, every) {
            _ if continuous && (change.is_some() || every.is_some()) => {
                return Err(format!("`{s}`: continuous takes no every or on-change"));
            }
            _ if continuous => Trigger::Continuous,
            (Some(factor), every) => Trigger::OnChange { factor, every: every.unwrap_or(0.0) },
            (None, Some(t)) => Trigger::Every(t),
            (None, None) => return Err(format!("`{s}`: no every:T or on-change; {usage}")),
        };
        Ok(CollectSpec { brackets, trigger })
    }
}

/// What the collection did, for the metrics (shared with the writer thread).
#[derive(Default, Debug)]
pub struct CollectStats {
    /// Bursts begun, written whole into the spool, given up.
    pub bursts: AtomicU64,
    pub bursts_written: AtomicU64,
    pub bursts_abandoned: AtomicU64,
    /// Frames taken for collection: off the controller's target (the burst's cost).
    pub frames: AtomicU64,
    /// Of those, the frames of bursts kept whole with their tails (the cost per burst is this
    /// over `bursts_written`).
    pub frames_whole: AtomicU64,
    /// Brackets kept; of them, those in sequences written whole, and the PNG bytes those took
    /// on disk (index and provenance included).
    pub brackets: AtomicU64,
    pub brackets_written: AtomicU64,
    pub png_bytes: AtomicU64,
    /// The same frames as 16-bit pixels (the compression's reference).
    pub raw_bytes: AtomicU64,
}

enum Job {
    /// A burst's name, and the camera's response curve to write beside its frames.
    Begin(String, Arc<(String, Vec<u8>)>),
    Frame {
        image: imaging::Image<u16>,
        stamp_s: f64,
        exposure_us: f64,
    },
    End(Collected),
    Abandon,
}

/// The thread that writes bursts into the spool.
struct Writer {
    tx: Option<SyncSender<Job>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn write_jobs(rx: Receiver<Job>, spool: Arc<Spool>, stats: Arc<CollectStats>) {
    let mut open: Option<(String, std::path::PathBuf, imaging::dataset::SequenceWriter)> = None;
    let mut failed = false;
    for job in rx {
        match job {
            Job::Begin(name, response) => {
                if let Some((old, ..)) = open.take() {
                    spool.abandon(&old);
                }
                failed = false;
                let begun = spool.begin(&name).map_err(anyhow::Error::from).and_then(|dir| {
                    let curve = dir.join(&response.0);
                    std::fs::write(&curve, &response.1).map_err(|e| anyhow::anyhow!("{}: {e}", curve.display()))?;
                    Ok(imaging::dataset::SequenceWriter::new(&dir).map(|w| (dir, w))?)
                });
                match begun {
                    Ok((dir, w)) => open = Some((name, dir, w)),
                    Err(e) => {
                        tracing::error!("collect: {e:#}; this burst is not kept");
                        failed = true;
                    }
                }
            }
            Job::Frame { image, stamp_s, exposure_us } => {
                if let Some((name, _, w)) = open.as_mut() {
                    if let Err(e) = w.write_stamped(&image, stamp_s, exposure_us, 0.0) {
                        tracing::error!("collect: {name}: {e}; this burst is not kept");
                        spool.abandon(name);
                        open = None;
                        failed = true;
                    }
                }
            }
            Job::End(mut c) => match open.take() {
                Some((name, dir, w)) if !failed && name == c.provenance.sequence => {
                    drop(w);
                    let png = collect::spool::size_of(&dir);
                    c.raw_bytes = c.raw_bytes.max(1);
                    match spool.finish(&c) {
                        Ok(_) => {
                            stats.bursts_written.fetch_add(1, Ordering::Relaxed);
                            stats.brackets_written.fetch_add(c.provenance.brackets as u64, Ordering::Relaxed);
                            stats.png_bytes.fetch_add(png, Ordering::Relaxed);
                            stats.raw_bytes.fetch_add(c.raw_bytes, Ordering::Relaxed);
                            tracing::info!(
                                "collected {} ({} brackets, {} kB as PNG, {:.2} of the raw 16-bit frames) into the spool",
                                c.provenance.sequence,
                                c.provenance.brackets,
                                png / 1000,
                                png as f64 / c.raw_bytes as f64
                            );
                        }
                        Err(e) => {
                            tracing::error!("collect: {e:#}; {} is not kept", c.provenance.sequence);
                            spool.abandon(&c.provenance.sequence);
                            stats.bursts_abandoned.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
                Some((name, ..)) => {
                    spool.abandon(&name);
                    stats.bursts_abandoned.fetch_add(1, Ordering::Relaxed);
                }
                None => {
                    stats.bursts_abandoned.fetch_add(1, Ordering::Relaxed);
                }
            },
            Job::Abandon => {
                if let Some((name, ..)) = open.take() {
                    spool.abandon(&name);
                }
                stats.bursts_abandoned.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
    if let Some((name, ..)) = open.take() {
        spool.abandon(&name);
    }
}

impl Writer {
    fn start(spool: Arc<Spool>, stats: Arc<CollectStats>) -> anyhow::Result<Writer> {
        let (tx, rx) = sync_channel(WRITE_QUEUE);
        let thread =
            std::thread::Builder::new().name("collect-write".into()).spawn(move || write_jobs(rx, spool, stats))?;
        Ok(Writer { tx: Some(tx), thread: Some(thread) })
    }

    /// Hands a job over; false when the writer is behind (the queue full) or gone.
    fn send(&self, job: Job) -> bool {
        self.tx.as_ref().is_some_and(|tx| tx.try_send(job).is_ok())
    }

    /// Waits for every queued write.
    fn finish(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        self.finish();
    }
}

struct Burst {
    name: String,
    started_unix_ms: u64,
    policy_version: Option<u64>,
    bracketer: Bracketer,
    /// Frames kept in the bracket under way, and brackets done.
    kept: usize,
    brackets: u32,
    /// Frames since the last one kept (a camera that cannot show an exposure gives up).
    since_kept: usize,
    /// Frames taken in the burst.
    frames: u64,
    /// The setting to command when the burst ends (the controller's, from before it).
    resume: (f64, f64),
    brightness: [f64; 2],
    raw_bytes: u64,
}

/// The collection's state machine, driven by the frame loop: no camera, no clock (times come
/// in as seconds since the node started).
pub struct Collector {
    spec: CollectSpec,
    robot: String,
    /// The camera's response curve as written beside each burst (its file name, its bytes).
    response: Arc<(String, Vec<u8>)>,
    writer: Writer,
    burst: Option<Burst>,
    /// When the next burst may start (seconds).
    next_at: f64,
    /// The scene's brightness at the last burst (`on-change`).
    reference: Option<f64>,
    /// Frames after a burst still taken with its exposures (the command latency).
    tail: u64,
    latency: u64,
    pub stats: Arc<CollectStats>,
}

/// A frame's brightness: mean intensity per unit of exposure (µs at 0 dB), when the frame is
/// neither nearly black nor nearly white.
fn scene_brightness(mean: f64, exposure_us: f64, gain_db: f64) -> Option<f64> {
    let e = exposure_us * 10f64.powf(gain_db / 20.0);
    (mean > 0.05 && mean < 0.95 && e > 0.0).then(|| mean / e)
}

impl Collector {
    /// Bursts by `spec` for `robot` into `spool`, each with the camera's response curve
    /// `response` (pcalib.txt or a g_func crf.yaml; checked here) beside its frames.
    pub fn new(
        spec: CollectSpec,
        robot: &str,
        spool: Arc<Spool>,
        response: &std::path::Path,
    ) -> anyhow::Result<Collector> {
        imaging::Response::from_file(response)
            .map_err(|e| anyhow::anyhow!("--response {}: {e}", response.display()))?;
        let is_yaml = response.extension().is_some_and(|e| e == "yaml" || e == "yml");
        let bytes = std::fs::read(response).map_err(|e| anyhow::anyhow!("--response {}: {e}", response.display()))?;
        let response = Arc::new((if is_yaml { "crf.yaml" } else { "pcalib.txt" }.to_string(), bytes));
        let stats = Arc::new(CollectStats::default());
        let writer = Writer::start(spool, stats.clone())?;
        let next_at = match spec.trigger {
            Trigger::Every(t) => t,
            Trigger::OnChange { .. } | Trigger::Continuous => 0.0,
        };
        Ok(Collector {
            spec,
            robot: robot.to_string(),
            response,
            writer,
            burst: None,
            next_at,
            reference: None,
            tail: 0,
            latency: 1,
            stats,
        })
    }

    /// The command-to-frame latency (frames after a burst still taken with its exposures).
    pub fn set_latency(&mut self, frames: u64) {
        self.latency = frames.max(1);
    }

    /// Whether a burst is under way.
    pub fn active(&self) -> bool {
        self.burst.is_some()
    }

    /// One frame in, before the controller. `Some(out)`: the frame belongs to a burst; command
    /// `out` and do not control on it. `None`: control as usual. `collecting` (the second
    /// value) says whether the frame was taken for collection (a burst's, or its tail's).
    /// `setting` is what the camera runs now (to resume to), `unix_ms` the wall clock for the
    /// sequence's name.
    pub fn frame(
        &mut self,
        f: &Arrival,
        now_s: f64,
        unix_ms: u64,
        setting: (f64, f64),
        policy_version: Option<u64>,
    ) -> (Option<StepOut>, bool) {
        let image = &f.frame.image;
        let (shown_us, shown_db) = (f.shown.exposure_us, f.shown.gain_db);
        let Some(b) = self.burst.as_mut() else {
            let tail = self.tail > 0;
            self.tail = self.tail.saturating_sub(1);
            if tail {
                self.stats.frames.fetch_add(1, Ordering::Relaxed);
                return (None, true);
            }
            if self.due(image.mean_normalised(), shown_us, shown_db, now_s) {
                let name = format!("{}-{unix_ms:013}", self.robot);
                if self.writer.send(Job::Begin(name.clone(), self.response.clone())) {
                    self.stats.bursts.fetch_add(1, Ordering::Relaxed);
                    let bracketer = Bracketer::new(&BRACKET_US);
                    let first = bracketer.exposure();
                    self.burst = Some(Burst {
                        name,
                        started_unix_ms: unix_ms,
                        policy_version,
                        bracketer,
                        kept: 0,
                        brackets: 0,
                        since_kept: 0,
                        frames: 0,
                        resume: setting,
                        brightness: [f64::INFINITY, f64::NEG_INFINITY],
                        raw_bytes: 0,
                    });
                    // This frame was the controller's (continuously: the last burst's): it goes
                    // out as it was, and the bracket's first exposure is commanded after it.
                    let continuous = self.spec.trigger == Trigger::Continuous;
                    return (Some(held(first, image)), continuous);
                }
                tracing::warn!("collect: the spool's writer is behind; no burst now");
            }
            return (None, false);
        };
        self.stats.frames.fetch_add(1, Ordering::Relaxed);
        b.since_kept += 1;
        b.frames += 1;
        if shown_db.abs() < 0.1 && b.bracketer.frame(shown_us).is_some() {
            let slot = b.kept;
            b.kept += 1;
            b.since_kept = 0;
            let mean = image.mean_normalised();
            if slot == REFERENCE {
                b.brightness = [b.brightness[0].min(mean), b.brightness[1].max(mean)];
            }
            b.raw_bytes += (image.width * image.height * 2) as u64;
            let stamp_s = f.frame.host_stamp_ns as f64 * 1e-9;
            let job = Job::Frame { image: image.clone(), stamp_s, exposure_us: shown_us };
            if !self.writer.send(job) {
                tracing::warn!("collect: the spool's writer is behind; burst {} given up", b.name);
                return (Some(self.end(false)), true);
            }
            if b.kept == BRACKET_US.len() {
                b.kept = 0;
                b.brackets += 1;
                self.stats.brackets.fetch_add(1, Ordering::Relaxed);
                if b.brackets >= self.spec.brackets {
                    return (Some(self.end(true)), true);
                }
            }
        } else if b.since_kept > BRACKET_MAX_FRAMES {
            tracing::warn!(
                "collect: {} frames without the exposure asked for ({:.0} µs); burst {} given up",
                b.since_kept,
                b.bracketer.exposure(),
                b.name
            );
            return (Some(self.end(false)), true);
        }
        let next = self.burst.as_ref().map_or(BRACKET_US[0], |b| b.bracketer.exposure());
        (Some(held(next, image)), true)
    }

    fn due(&mut self, mean: f64, shown_us: f64, shown_db: f64, now_s: f64) -> bool {
        if now_s < self.next_at {
            return false;
        }
        match self.spec.trigger {
            Trigger::Every(_) | Trigger::Continuous => true,
            Trigger::OnChange { factor, .. } => {
                let Some(x) = scene_brightness(mean, shown_us, shown_db) else { return false };
                match self.reference {
                    // The first scene the node sees is collected once.
                    None => true,
                    Some(r) => x > r * factor || x < r / factor,
                }
            }
        }
        .then(|| {
            self.reference = scene_brightness(mean, shown_us, shown_db).or(self.reference);
            self.next_at = now_s
                + match self.spec.trigger {
                    Trigger::Every(t) => t,
                    Trigger::OnChange { every, .. } => every,
                    Trigger::Continuous => 0.0,
                };
        })
        .is_some()
    }

    /// Ends the burst (kept whole, or given up): the setting to go back to.
    fn end(&mut self, whole: bool) -> StepOut {
        let b = self.burst.take().expect("a burst under way");
        // Continuously: no controller to hand back to; the next burst starts at the next frame
        // (which shows the last bracket exposure: it is the trigger frame, not kept).
        let continuous = self.spec.trigger == Trigger::Continuous;
        let tail = if continuous { 0 } else { self.latency };
        if whole {
            self.stats.frames_whole.fetch_add(b.frames + tail, Ordering::Relaxed);
        }
        self.tail = tail;
        let sent = if whole {
            let c = Collected {
                provenance: wire::Provenance {
                    robot: self.robot.clone(),
                    sequence: b.name.clone(),
                    collected_unix_ms: b.started_unix_ms,
                    policy_version: b.policy_version,
                    brightness: if b.brightness[0].is_finite() { b.brightness } else { [0.0, 0.0] },
                    brackets: b.brackets,
                },
                raw_bytes: b.raw_bytes,
            };
            self.writer.send(Job::End(c))
        } else {
            self.writer.send(Job::Abandon)
        };
        if !sent {
            // The writer never hears of the end: the partial burst stays in the spool's staging
            // until the node starts again (the spool clears it then).
            self.stats.bursts_abandoned.fetch_add(1, Ordering::Relaxed);
        }
        let resume = if continuous { (BRACKET_US[0], 0.0) } else { b.resume };
        StepOut { time_us: resume.0, gain_db: resume.1, mean: 0.0, under: 0.0, over: 0.0 }
    }

    /// At the end of a run: a burst under way is given up, and every write waited for.
    pub fn finish(&mut self) {
        if self.burst.is_some() {
            self.end(false);
        }
        self.writer.finish();
    }
}

/// The collector is the stage ahead of the controller: a burst claims its frames.
impl Claim for Collector {
    fn set_latency(&mut self, frames: u64) {
        Collector::set_latency(self, frames);
    }

    fn claim(&mut self, f: &Arrival, now: &Now) -> (Option<StepOut>, bool) {
        self.frame(f, now.seconds, now.unix_ms, now.setting, now.policy_version)
    }

    fn finish(&mut self) {
        Collector::finish(self);
    }
}

/// The collection's and the upload's handles, for the metrics.
#[derive(Clone, Default)]
pub struct Collecting {
    pub collect: Option<Arc<CollectStats>>,
    pub upload: Option<Arc<collect::upload::UploadStats>>,
    pub spool: Option<Arc<Spool>>,
}

pub use wire::metrics::CollectFigures;

impl Collecting {
    pub fn figures(&self) -> CollectFigures {
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let mut f = CollectFigures::default();
        if let Some(c) = &self.collect {
            let (png, raw, written) = (n(&c.png_bytes), n(&c.raw_bytes), n(&c.brackets_written));
            f.collect_bursts = n(&c.bursts);
            f.collect_bursts_written = n(&c.bursts_written);
            f.collect_bursts_abandoned = n(&c.bursts_abandoned);
            f.collect_frames = n(&c.frames);
            let whole = n(&c.bursts_written);
            if whole > 0 {
                f.collect_frames_per_burst = n(&c.frames_whole) as f64 / whole as f64;
            }
            f.collect_brackets = n(&c.brackets);
            if raw > 0 && written > 0 {
                f.collect_png_ratio = png as f64 / raw as f64;
                f.collect_bytes_per_bracket = png as f64 / written as f64;
            }
        }
        if let Some(s) = &self.spool {
            f.spool_bytes = s.bytes();
            f.spool_dropped = n(&s.dropped);
        }
        if let Some(u) = &self.upload {
            f.upload_sequences = n(&u.sequences);
            f.upload_chunks = n(&u.chunks_sent);
            f.upload_bytes = n(&u.bytes_sent);
            f.upload_chunks_refused = n(&u.chunks_refused);
            f.upload_link_failures = n(&u.link_failures);
            f.upload_refused = n(&u.refused);
            f.upload_active = n(&u.active);
            f.upload_rogue_answers = n(&u.rogue_answers);
            f.upload_dropped_mid_upload = n(&u.dropped_mid_upload);
        }
        f
    }
}

fn held(us: f64, image: &imaging::Image<u16>) -> StepOut {
    StepOut { time_us: us, gain_db: 0.0, mean: image.mean_normalised(), ..StepOut::default() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Frame;
    use crate::source::Shown;

    #[test]
    fn the_collect_flag_parses_and_says_what_is_wrong() {
        let s: CollectSpec = "burst:3,every:30".parse().unwrap();
        assert_eq!(s, CollectSpec { brackets: 3, trigger: Trigger::Every(30.0) });
        let s: CollectSpec = "burst:4,on-change".parse().unwrap();
        assert_eq!(s.trigger, Trigger::OnChange { factor: 2.0, every: 0.0 });
        let s: CollectSpec = "burst:4,on-change:1.5,every:10".parse().unwrap();
        assert_eq!(s.trigger, Trigger::OnChange { factor: 1.5, every: 10.0 });
        let s: CollectSpec = "burst:10,continuous".parse().unwrap();
        assert_eq!(s.trigger, Trigger::Continuous);
        for (bad, says) in [
            ("burst:3,continuous,every:4", "continuous takes no"),
            ("burst:1,every:3", "two"),
            ("burst:3", "no every"),
            ("every:3", "no burst"),
            ("burst:3,every:-1", "positive"),
            ("burst:3,on-change:0.5", "above 1"),
            ("burst:3,every:x", "not a number"),
            ("burst:3,sometimes", "unknown"),
        ] {
            let e = bad.parse::<CollectSpec>().unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    /// A linear response curve as a g_func file, in `dir`.
    fn linear(dir: &std::path::Path) -> std::path::PathBuf {
        let p = dir.join("camera_crf.yaml");
        std::fs::write(&p, imaging::Response::linear().to_g_func_yaml()).unwrap();
        p
    }

    fn arrival(level: u16, exposure_us: f64, ns: u64) -> Arrival {
        let mut image = imaging::Image::<u16>::new(32, 24);
        image.data.iter_mut().for_each(|p| *p = level);
        let frame = Frame { image, raw_id: 1, camera_stamp_ns: 0, host_stamp_ns: ns, bits: 16, chunk: None };
        let shown = Shown { exposure_us, gain_db: 0.0, meta: wire::FrameMeta::Commanded };
        Arrival { id: 1, frame, shown, skipped: 0, incomplete: 0 }
    }

    /// A camera that shows each command on the next frame: a burst of 2 brackets every 1 s
    /// takes 10 frames past its first, writes one whole sequence, and resumes the setting it
    /// paused; frames off target are counted.
    #[test]
    fn a_burst_cycles_the_bracket_writes_a_sequence_and_resumes_control() {
        let d = tempfile::tempdir().unwrap();
        let spool = Arc::new(Spool::open(d.path(), 1 << 30).unwrap());
        let spec: CollectSpec = "burst:2,every:1".parse().unwrap();
        let mut c = Collector::new(spec, "robot1", spool.clone(), &linear(d.path())).unwrap();
        c.set_latency(1);
        let setting = (2500.0, 3.0);
        let mut shown = setting.0;
        let mut t = 0.0;
        let mut log = Vec::new();
        // Before the first second: control.
        let (out, coll) = c.frame(&arrival(30_000, shown, 1), 0.5, 1_700_000_000_000, setting, Some(3));
        assert!(out.is_none() && !coll);
        for k in 0..30 {
            t = 1.0 + k as f64 * 0.03;
            let (out, coll) = c.frame(&arrival(30_000, shown, 1 + k), t, 1_700_000_000_000, setting, Some(3));
            log.push(coll);
            if let Some(o) = out {
                shown = o.time_us;
            } else {
                shown = setting.0;
            }
            if !c.active() && k > 2 && !coll {
                break;
            }
        }
        c.finish();
        // The trigger frame, then 10 frames at the bracket (2 x 5), then one tail frame.
        assert_eq!(log.iter().filter(|&&x| x).count(), 11, "{log:?}");
        assert_eq!(shown, setting.0, "the controller's setting is back");
        assert_eq!(c.stats.frames.load(Ordering::Relaxed), 11);
        assert_eq!(c.stats.bursts_written.load(Ordering::Relaxed), 1);
        let seqs = spool.sequences().unwrap();
        assert_eq!(seqs.len(), 1);
        let s = imaging::dataset::Sequence::open(&seqs[0]).unwrap();
        assert_eq!(s.len(), 2, "two whole brackets");
        assert_eq!(s.response_path(), Some(seqs[0].join("crf.yaml")), "the camera's response beside them");
        let got = Spool::collected(&seqs[0]).unwrap();
        assert_eq!(
            (got.provenance.brackets, got.provenance.policy_version, got.provenance.robot.as_str()),
            (2, Some(3), "robot1")
        );
        assert_eq!(got.raw_bytes, 10 * 32 * 24 * 2);
        assert!(t < 2.0, "the next burst was not due");
    }

    /// `continuous` (a second camera bracketing beside the controlled one): one burst after the
    /// other, every frame the collection's, one frame between two sequences.
    #[test]
    fn continuously_one_burst_follows_the_other_with_no_controller() {
        let d = tempfile::tempdir().unwrap();
        let spool = Arc::new(Spool::open(d.path(), 1 << 30).unwrap());
        let spec: CollectSpec = "burst:2,continuous".parse().unwrap();
        let mut c = Collector::new(spec, "robot1", spool.clone(), &linear(d.path())).unwrap();
        let mut shown = 1234.0;
        let mut all = true;
        for k in 0..33 {
            let (out, coll) =
                c.frame(&arrival(30_000, shown, k), k as f64 * 0.03, 1_700_000_000_000 + k, (1234.0, 0.0), None);
            all &= coll;
            shown = out.expect("every frame is a burst's").time_us;
        }
        c.finish();
        assert!(all, "every frame marked collecting");
        // 1 trigger frame, then 10 kept, per sequence: 33 frames make 3.
        assert_eq!(c.stats.bursts_written.load(Ordering::Relaxed), 3);
        assert_eq!(spool.sequences().unwrap().len(), 3);
    }

    /// A camera stuck at one exposure: the burst is given up, nothing reaches the spool, and
    /// control resumes.
    #[test]
    fn a_burst_the_camera_cannot_show_is_given_up() {
        let d = tempfile::tempdir().unwrap();
        let spool = Arc::new(Spool::open(d.path(), 1 << 30).unwrap());
        let mut c =
            Collector::new("burst:2,every:1".parse().unwrap(), "robot1", spool.clone(), &linear(d.path())).unwrap();
        let setting = (4000.0, 0.0);
        let mut last = None;
        for k in 0..(BRACKET_MAX_FRAMES as u64 + 3) {
            let (out, _) = c.frame(&arrival(30_000, 4000.0, k), 2.0, 1, setting, None);
            last = out;
            if k > 0 && !c.active() {
                break;
            }
        }
        assert!(!c.active());
        assert_eq!(last.map(|o| o.time_us), Some(4000.0), "back to the controller's setting");
        c.finish();
        assert_eq!(c.stats.bursts_abandoned.load(Ordering::Relaxed), 1);
        assert!(spool.sequences().unwrap().is_empty());
    }

    /// `on-change`: a burst at the first scene, none while the scene stays, one when it is
    /// four times brighter.
    #[test]
    fn on_change_collects_when_the_scene_leaves_what_was_collected() {
        let d = tempfile::tempdir().unwrap();
        let spool = Arc::new(Spool::open(d.path(), 1 << 30).unwrap());
        let mut c = Collector::new("burst:2,on-change:2".parse().unwrap(), "robot1", spool, &linear(d.path())).unwrap();
        assert!(c.due(0.4, 1000.0, 0.0, 0.0), "the first scene");
        assert!(!c.due(0.5, 1000.0, 0.0, 1.0), "1.25 times: the same scene");
        assert!(!c.due(0.4, 600.0, 0.0, 2.0), "1.67 times");
        assert!(c.due(0.8, 500.0, 0.0, 3.0), "four times brighter");
        assert!(!c.due(0.99, 500.0, 0.0, 4.0), "a saturated frame says nothing");
        c.finish();
    }
}
