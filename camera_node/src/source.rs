//! The source stage of the frame loop: the camera, its frame ids, the commands sent to it and
//! what they did to each frame, the command-to-frame latency, outages and reconnects. It hands
//! the loop one complete frame at a time with the truth about its exposure, or nothing (an
//! incomplete frame, a timeout, a camera being reopened).

use crate::camera::{self, Camera, Commands, FrameError, FrameIds, Grab, Limits};
use imaging::control::Allocation;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long the loop waits for a frame before counting an outage.
const FRAME_TIMEOUT: Duration = Duration::from_millis(1000);
/// Outages in a row (seconds without a frame) after which the camera is reopened.
const TIMEOUTS_BEFORE_REOPEN: u32 = 3;
/// How often a lost camera is tried again.
const REOPEN_EVERY: Duration = Duration::from_millis(500);
/// How often the camera's own exposure and gain are read back (a register read each).
const READ_BACK_EVERY: Duration = Duration::from_secs(1);
/// The longest command-to-frame latency the start-up measurement looks for, frames.
pub const MAX_LATENCY_FRAMES: u64 = 8;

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

/// Which camera: `aravis` (the first one found), `aravis:ID`, or `sim:SEQ_DIR`.
#[derive(Clone, Debug, PartialEq)]
pub enum CameraSpec {
    Aravis(Option<String>),
    Sim(PathBuf),
}

impl std::str::FromStr for CameraSpec {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        Ok(if let Some(dir) = s.strip_prefix("sim:") {
            CameraSpec::Sim(PathBuf::from(dir))
        } else if s == "aravis" {
            CameraSpec::Aravis(None)
        } else if let Some(id) = s.strip_prefix("aravis:") {
            CameraSpec::Aravis(Some(id.to_string()))
        } else {
            anyhow::bail!("--camera `{s}`: expected aravis, aravis:ID or sim:SEQ_DIR");
        })
    }
}

/// How a camera is opened (and reopened).
#[derive(Clone, Debug)]
pub struct CameraOpts {
    pub fps: Option<f64>,
    pub packet_size: Option<u32>,
    pub sim_size: (usize, usize),
}

impl CameraSpec {
    pub fn open(&self, o: &CameraOpts) -> anyhow::Result<Box<dyn Camera>> {
        Ok(match self {
            CameraSpec::Aravis(id) => {
                Box::new(crate::aravis_cam::AravisCamera::open(id.as_deref(), o.fps, o.packet_size)?)
            }
            CameraSpec::Sim(dir) => Box::new(camera::SimCamera::open(dir, o.sim_size, o.fps.unwrap_or(30.0))?),
        })
    }
}

/// What a frame was taken with: its own chunk data, else the command that applied to it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shown {
    pub exposure_us: f64,
    pub gain_db: f64,
    pub meta: wire::FrameMeta,
}

/// A complete frame as the loop gets it.
pub struct Arrival {
    /// The frame's id, extended to 64 bits across counter wraps and reconnects.
    pub id: u64,
    pub frame: camera::Frame,
    pub shown: Shown,
    /// Complete frames passed over to get this one (the loop was busy).
    pub skipped: u64,
    /// Frames that never became complete since the last frame handed out.
    pub incomplete: u64,
}

/// What one wait for a frame gave.
pub enum Next {
    Frame(Arrival),
    /// No frame this time (incomplete ones, a timeout, the camera reopened): ask again.
    Nothing,
    /// Asked to stop while the camera was being reopened.
    Stopped,
}

/// The source's counts over the run.
#[derive(Clone, Copy, Debug, Default)]
pub struct SourceCounts {
    pub skipped: u64,
    pub incomplete: u64,
    pub outages: u64,
    pub reconnects: u64,
}

pub struct Source {
    spec: CameraSpec,
    opts: CameraOpts,
    cam: Box<dyn Camera>,
    ids: FrameIds,
    commands: Commands,
    /// The setting last sent (rounded as the camera runs it).
    setting: (f64, f64),
    last_id: u64,
    timeouts: u32,
    pending_incomplete: u64,
    incomplete_logged: Option<Instant>,
    read_back: (Option<(f64, f64)>, Option<Instant>),
    pub counts: SourceCounts,
}

impl Source {
    /// Opens the camera; nothing is commanded until [`Source::start`].
    pub fn open(spec: CameraSpec, opts: CameraOpts) -> anyhow::Result<Source> {
        let cam = spec.open(&opts)?;
        Ok(Source::from_camera(spec, opts, cam))
    }

    /// A source around a camera already open (`spec` and `opts` reopen it when it is lost).
    pub fn from_camera(spec: CameraSpec, opts: CameraOpts, cam: Box<dyn Camera>) -> Source {
        Source {
            spec,
            opts,
            cam,
            ids: FrameIds::default(),
            commands: Commands::new(1, 0.0, 0.0),
            setting: (0.0, 0.0),
            last_id: 0,
            timeouts: 0,
            pending_incomplete: 0,
            incomplete_logged: None,
            read_back: (None, None),
            counts: SourceCounts::default(),
        }
    }

    pub fn describe(&self) -> String {
        self.cam.describe()
    }

    pub fn limits(&self) -> Limits {
        self.cam.limits()
    }

    /// Sets the first exposure, measures the command-to-frame latency (unless `latency` gives
    /// it) and returns it. Frames without chunk data are labelled `hold` frames later than the
    /// latency says (a bracket capture keeps a frame only once a command has surely landed).
    pub fn start(&mut self, first: (f64, f64), latency: Option<u64>, hold: u64) -> u64 {
        let (t, g) = self.cam.round(first.0, first.1);
        let latency = match latency {
            Some(n) => n,
            None => match measure_latency(self.cam.as_mut(), &mut self.ids, t, g) {
                Some(n) => {
                    tracing::info!("{}: an exposure command shows {n} frame(s) later", self.describe());
                    n
                }
                None => {
                    tracing::warn!(
                        "{}: the command-to-frame latency could not be measured (the scene did not change \
                         with the exposure); taking 1 frame (give --command-latency)",
                        self.describe()
                    );
                    1
                }
            },
        };
        // A camera lost while starting (during the latency measurement, say) is not the end:
        // `next` finds no frames and reconnects, as it does for a camera lost later.
        if let Err(e) = self.cam.set_exposure(t, g) {
            tracing::warn!("{}: {e:#}", self.describe());
        }
        self.commands = Commands::new(latency + hold, t, g);
        self.last_id = self.ids.last().unwrap_or(0);
        self.commands.sent(self.last_id, t, g);
        self.setting = (t, g);
        latency
    }

    /// The setting last sent, as the camera runs it.
    pub fn setting(&self) -> (f64, f64) {
        self.setting
    }

    /// Waits up to a second for the next complete frame. Incomplete frames are counted and
    /// never handed out; three seconds without a frame (or a camera that says it is gone)
    /// reopen the camera, every half second until it answers or `stop`.
    pub fn next(&mut self, stop: &AtomicBool) -> Next {
        let Grab { frame, skipped, incomplete } = match self.cam.next_frame(FRAME_TIMEOUT) {
            Ok(g) => {
                self.timeouts = 0;
                g
            }
            Err(FrameError::Incomplete(n)) => {
                // The stream is up, the link loses packets: count, never control on them.
                self.timeouts = 0;
                self.counts.incomplete += n;
                self.pending_incomplete += n;
                if self.incomplete_logged.is_none_or(|t| t.elapsed() >= Duration::from_secs(5)) {
                    tracing::warn!(
                        "{}: {} incomplete frames so far (packets lost)",
                        self.describe(),
                        self.counts.incomplete
                    );
                    self.incomplete_logged = Some(Instant::now());
                }
                return Next::Nothing;
            }
            Err(FrameError::Timeout) if self.timeouts < TIMEOUTS_BEFORE_REOPEN => {
                if self.timeouts == 0 {
                    self.counts.outages += 1;
                }
                self.timeouts += 1;
                tracing::warn!("no frame from {} for {} s", self.describe(), self.timeouts);
                return Next::Nothing;
            }
            Err(e) => {
                if self.timeouts == 0 {
                    self.counts.outages += 1;
                }
                let why = match e {
                    FrameError::Lost(m) => m,
                    _ => "no frame for 4 s".into(),
                };
                tracing::warn!("camera {} lost: {why}; reconnecting", self.describe());
                return self.reopen(stop);
            }
        };
        let id = self.ids.extend(frame.raw_id);
        self.last_id = id;
        self.counts.skipped += skipped;
        self.counts.incomplete += incomplete;
        let incomplete = incomplete + std::mem::take(&mut self.pending_incomplete);
        let shown = match frame.chunk {
            Some((t, g)) => Shown { exposure_us: t, gain_db: g, meta: wire::FrameMeta::Chunk },
            None => {
                let (t, g) = self.commands.at(id);
                Shown { exposure_us: t, gain_db: g, meta: wire::FrameMeta::Commanded }
            }
        };
        Next::Frame(Arrival { id, frame, shown, skipped, incomplete })
    }

    fn reopen(&mut self, stop: &AtomicBool) -> Next {
        // The old handle goes first: a camera takes one controlling application at a time.
        self.cam = Box::new(Closed(self.cam.describe(), self.cam.limits()));
        loop {
            if stop.load(Ordering::Relaxed) {
                return Next::Stopped;
            }
            std::thread::sleep(REOPEN_EVERY);
            match self.spec.open(&self.opts) {
                Ok(c) => {
                    self.cam = c;
                    break;
                }
                Err(e) => tracing::debug!("reopening: {e:#}"),
            }
        }
        self.counts.reconnects += 1;
        self.ids.restart();
        tracing::info!("camera back: {}", self.describe());
        let (t, g) = self.setting;
        if let Err(e) = self.cam.set_exposure(t, g) {
            tracing::warn!("{}: {e:#}", self.describe());
        }
        self.commands.sent(self.last_id, t, g);
        self.timeouts = 0;
        Next::Nothing
    }

    /// Sends the next setting after frame `after`, rounded as the camera runs it; returns it.
    /// A camera that cannot take a command is gone: the next wait finds out and reconnects.
    pub fn command(&mut self, after: u64, time_us: f64, gain_db: f64) -> (f64, f64) {
        let (t, g) = self.cam.round(time_us, gain_db);
        if let Err(e) = self.cam.set_exposure(t, g) {
            tracing::warn!("{}: {e:#}", self.describe());
        }
        self.commands.sent(after, t, g);
        self.setting = (t, g);
        (t, g)
    }

    /// What the camera reports it runs at, read at most once a second (`fresh`: now).
    pub fn read_back(&mut self, fresh: bool) -> Option<(f64, f64)> {
        if fresh || self.read_back.1.is_none_or(|t| t.elapsed() >= READ_BACK_EVERY) {
            self.read_back = (self.cam.read_back().ok(), Some(Instant::now()));
        }
        self.read_back.0
    }
}

/// The place of a camera being reopened: no frames, no commands.
struct Closed(String, Limits);

impl Camera for Closed {
    fn describe(&self) -> String {
        self.0.clone()
    }
    fn limits(&self) -> Limits {
        self.1
    }
    fn set_exposure(&mut self, _: f64, _: f64) -> anyhow::Result<()> {
        anyhow::bail!("{}: being reopened", self.0)
    }
    fn read_back(&mut self) -> anyhow::Result<(f64, f64)> {
        anyhow::bail!("{}: being reopened", self.0)
    }
    fn next_frame(&mut self, _: Duration) -> Result<Grab, FrameError> {
        Err(FrameError::Lost("being reopened".into()))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_strings_name_a_camera_or_say_what_is_expected() {
        assert_eq!("aravis".parse::<CameraSpec>().unwrap(), CameraSpec::Aravis(None));
        assert_eq!("aravis:Fake_1".parse::<CameraSpec>().unwrap(), CameraSpec::Aravis(Some("Fake_1".into())));
        assert_eq!("sim:data/x".parse::<CameraSpec>().unwrap(), CameraSpec::Sim("data/x".into()));
        let e = "usb:3".parse::<CameraSpec>().unwrap_err().to_string();
        assert!(e.contains("expected aravis, aravis:ID or sim:SEQ_DIR"), "{e}");
    }
}
