//! Cameras behind one trait: a GenICam camera through Aravis (`aravis_cam`), and a simulated
//! camera that replays a bracketed sequence through the photometric simulator.

use anyhow::Context;
use imaging::sequence::SequenceData;
use imaging::synth::{choose_seed, synthesize_into};
use imaging::{Exposure, Image};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// One frame as the camera gave it: grey, 16-bit (8-bit cameras scaled by 257).
#[derive(Clone, Debug)]
pub struct Frame {
    pub image: Image<u16>,
    /// The camera's frame counter as it sends it (GigE Vision 1.x: 16-bit, 65535 then 1);
    /// [`FrameIds`] extends it.
    pub raw_id: u64,
    /// The camera's timestamp, ns on its clock (0: none).
    pub camera_stamp_ns: u64,
    /// When the host had the frame, ns since the Unix epoch.
    pub host_stamp_ns: u64,
    /// Bits per pixel as acquired: 8 or 16.
    pub bits: u8,
    /// Exposure time (µs) and gain (dB) the frame itself reports (chunk data; the simulated
    /// camera's own settings). `None`: the node goes by what it commanded.
    pub chunk: Option<(f64, f64)>,
}

/// Nanoseconds since the Unix epoch now (a frame's host stamp).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// What `next_frame` got: the newest complete frame, and what it passed over to get it.
#[derive(Debug)]
pub struct Grab {
    pub frame: Frame,
    /// Complete frames that came while the loop was busy (older than `frame`).
    pub skipped: u64,
    /// Frames that never became complete (GigE Vision packets lost beyond resend, no free
    /// buffer): never shown to the controller.
    pub incomplete: u64,
}

/// What the camera can do, read from it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    pub exposure_us: (f64, f64),
    pub gain_db: (f64, f64),
}

/// Why `next_frame` returned without a frame.
#[derive(Debug)]
pub enum FrameError {
    /// Nothing arrived in time (the camera may be slow, or gone).
    Timeout,
    /// Only incomplete frames arrived (this many): the stream is up, the link lossy.
    Incomplete(u64),
    /// The camera is gone (unplugged, its process killed): reopen it.
    Lost(String),
}

pub trait Camera {
    fn describe(&self) -> String;
    fn limits(&self) -> Limits;
    /// The exposure time and gain the camera would really run at for a request: clamped to
    /// its limits and rounded to its increments.
    fn round(&self, time_us: f64, gain_db: f64) -> (f64, f64) {
        let l = self.limits();
        (time_us.clamp(l.exposure_us.0, l.exposure_us.1), gain_db.clamp(l.gain_db.0, l.gain_db.1))
    }
    /// Requests exposure time and gain for the coming frames (rounded as `round` says).
    fn set_exposure(&mut self, time_us: f64, gain_db: f64) -> anyhow::Result<()>;
    /// Exposure time and gain as the camera reports them now.
    fn read_back(&mut self) -> anyhow::Result<(f64, f64)>;
    /// The newest complete frame, waiting up to `timeout`.
    fn next_frame(&mut self, timeout: Duration) -> Result<Grab, FrameError>;
}

/// Extends a camera's frame counter to 64 bits, rising across wraps and reconnects.
#[derive(Clone, Debug, Default)]
pub struct FrameIds {
    last_raw: Option<u64>,
    ext: Option<u64>,
}

impl FrameIds {
    /// The extended id of the next frame the camera numbered `raw`.
    pub fn extend(&mut self, raw: u64) -> u64 {
        let ext = match (self.last_raw, self.ext) {
            (Some(last), Some(ext)) => ext + step(last, raw),
            // After a reconnect the camera's count says nothing about the frames between.
            (None, Some(ext)) => ext + 1,
            _ => raw,
        };
        (self.last_raw, self.ext) = (Some(raw), Some(ext));
        ext
    }

    /// The extended id of the newest frame so far.
    pub fn last(&self) -> Option<u64> {
        self.ext
    }

    /// The camera was reopened: its next frame follows on from the last one seen.
    pub fn restart(&mut self) {
        self.last_raw = None;
    }
}

/// Frames from counter value `last` to `raw`. GigE Vision 1.x block ids are 16-bit and skip 0
/// (65535 is followed by 1); any other step back is a counter that started over.
fn step(last: u64, raw: u64) -> u64 {
    const WRAP: u64 = 0xFFFF;
    if raw > last {
        raw - last
    } else if last <= WRAP && last > WRAP - 4096 && raw < 4096 {
        raw + WRAP - last
    } else {
        1
    }
}

/// What was commanded, frame by frame: a command sent after frame `n` shows from frame
/// `n + latency` on (the measured command-to-frame latency). For cameras without chunk data
/// this is each frame's exposure as best known.
#[derive(Clone, Debug)]
pub struct Commands {
    latency: u64,
    /// (first frame it applies to, time µs, gain dB), oldest first.
    log: std::collections::VecDeque<(u64, f64, f64)>,
}

impl Commands {
    /// Starts with the setting the camera had before any frame.
    pub fn new(latency: u64, time_us: f64, gain_db: f64) -> Self {
        Commands { latency, log: [(0, time_us, gain_db)].into() }
    }

    pub fn latency(&self) -> u64 {
        self.latency
    }

    /// A command sent once frame `after` had arrived.
    pub fn sent(&mut self, after: u64, time_us: f64, gain_db: f64) {
        let from = after + self.latency;
        while self.log.back().is_some_and(|c| c.0 >= from) {
            self.log.pop_back();
        }
        self.log.push_back((from, time_us, gain_db));
        // Only the newest command at or before any frame still to come is needed.
        while self.log.len() > 64 {
            self.log.pop_front();
        }
    }

    /// The setting frame `id` was taken with.
    pub fn at(&mut self, id: u64) -> (f64, f64) {
        while self.log.len() > 1 && self.log[1].0 <= id {
            self.log.pop_front();
        }
        let c = self.log[0];
        (c.1, c.2)
    }
}

/// The newest frame, shared between a producer thread and the control loop (a ring of one).
#[derive(Default)]
pub struct Latest {
    slot: Mutex<(Option<Frame>, u64)>,
    ready: Condvar,
}

impl Latest {
    /// Puts a frame; one not yet taken is replaced (and counted as skipped).
    pub fn put(&self, f: Frame) {
        let mut g = self.slot.lock().expect("frame slot");
        if g.0.is_some() {
            g.1 += 1;
        }
        g.0 = Some(f);
        self.ready.notify_one();
    }

    pub fn take(&self, timeout: Duration) -> Option<(Frame, u64)> {
        let g = self.slot.lock().expect("frame slot");
        let (mut g, _) = self.ready.wait_timeout_while(g, timeout, |s| s.0.is_none()).expect("frame slot");
        let f = g.0.take()?;
        let skipped = std::mem::take(&mut g.1);
        Some((f, skipped))
    }
}

/// A simulated camera: the sequence's brackets one after the other (looping), each rendered at
/// the exposure requested through the camera response, at `fps`. Like a real camera, a request
/// takes effect one frame late: the frame being exposed when it comes keeps the old setting.
/// Each frame carries the setting it was rendered with, as chunk data would.
pub struct SimCamera {
    name: String,
    limits: Limits,
    requested: Arc<Mutex<(f64, f64)>>,
    latest: Arc<Latest>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SimCamera {
    pub fn open(dir: &std::path::Path, size: (usize, usize), fps: f64) -> anyhow::Result<Self> {
        anyhow::ensure!(fps.is_finite() && fps > 0.0 && fps <= 1000.0, "--fps {fps}: between 0 and 1000");
        let data = Arc::new(
            SequenceData::load(dir, size, None).with_context(|| format!("sim camera: loading {}", dir.display()))?,
        );
        anyhow::ensure!(!data.is_empty(), "sim camera: {} holds no full bracket", dir.display());
        let limits = Limits { exposure_us: (20.0, 100_000.0), gain_db: (0.0, 24.0) };
        let requested = Arc::new(Mutex::new((5000.0, 0.0)));
        let latest = Arc::new(Latest::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (req, lat, st) = (requested.clone(), latest.clone(), stop.clone());
        let period = Duration::from_secs_f64(1.0 / fps);
        let thread = std::thread::Builder::new().name("sim-camera".into()).spawn(move || {
            let mut active = *req.lock().expect("exposure");
            let mut out = Image::<u16>::new(size.0, size.1);
            let mut next = Instant::now();
            let mut id = 1u64;
            let start = Instant::now();
            while !st.load(Ordering::Relaxed) {
                let b = &data.brackets[id as usize % data.brackets.len()];
                let e = Exposure(active.0 * 10f64.powf(active.1 / 20.0));
                let k = choose_seed(&b.exposures, e);
                synthesize_into(&data.lut, &b.images[k], b.exposures[k], e, &mut out);
                lat.put(Frame {
                    image: out.clone(),
                    raw_id: id,
                    camera_stamp_ns: start.elapsed().as_nanos() as u64,
                    host_stamp_ns: unix_ns(),
                    bits: 16,
                    chunk: Some(active),
                });
                id += 1;
                // What was requested during this frame applies from the next one.
                active = *req.lock().expect("exposure");
                next += period;
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                } else {
                    next = now;
                }
            }
        })?;
        Ok(SimCamera { name: format!("sim:{}", dir.display()), limits, requested, latest, stop, thread: Some(thread) })
    }
}

impl Drop for SimCamera {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Camera for SimCamera {
    fn describe(&self) -> String {
        self.name.clone()
    }
    fn limits(&self) -> Limits {
        self.limits
    }
    fn set_exposure(&mut self, time_us: f64, gain_db: f64) -> anyhow::Result<()> {
        *self.requested.lock().map_err(|_| anyhow::anyhow!("sim camera lock"))? = (time_us, gain_db);
        Ok(())
    }
    fn read_back(&mut self) -> anyhow::Result<(f64, f64)> {
        Ok(*self.requested.lock().map_err(|_| anyhow::anyhow!("sim camera lock"))?)
    }
    fn next_frame(&mut self, timeout: Duration) -> Result<Grab, FrameError> {
        let (frame, skipped) = self.latest.take(timeout).ok_or(FrameError::Timeout)?;
        Ok(Grab { frame, skipped, incomplete: 0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ids_rise_through_the_16_bit_wrap_and_reconnects() {
        let mut ids = FrameIds::default();
        let got: Vec<u64> = [65_533, 65_534, 65_535, 1, 2, 5].into_iter().map(|r| ids.extend(r)).collect();
        // 65535 is followed by 1 (GigE Vision skips 0); 2 -> 5 leaves two frames out.
        assert_eq!(got, [65_533, 65_534, 65_535, 65_536, 65_537, 65_540]);
        ids.restart();
        assert_eq!(ids.extend(40_000), 65_541, "a reopened camera follows on");
        assert_eq!(ids.extend(40_001), 65_542);
        // A counter that starts over without a wrap still rises.
        assert_eq!(ids.extend(3), 65_543);
        // Cameras with 64-bit counters pass through.
        let mut ids = FrameIds::default();
        assert_eq!((ids.extend(1 << 40), ids.extend((1 << 40) + 3)), (1 << 40, (1 << 40) + 3));
    }

    #[test]
    fn commands_show_from_the_frame_the_latency_says() {
        let mut c = Commands::new(2, 100.0, 0.0);
        c.sent(10, 200.0, 1.0);
        // Sent after frame 10 with a latency of 2: frames 11 keeps the old setting, 12 on the new.
        assert_eq!((c.at(10), c.at(11), c.at(12)), ((100.0, 0.0), (100.0, 0.0), (200.0, 1.0)));
        c.sent(12, 300.0, 1.0);
        c.sent(13, 400.0, 1.0);
        assert_eq!((c.at(13), c.at(14), c.at(15), c.at(99)), ((200.0, 1.0), (300.0, 1.0), (400.0, 1.0), (400.0, 1.0)));
        // A later command for the same frame replaces the earlier one.
        let mut c = Commands::new(1, 1.0, 0.0);
        c.sent(5, 2.0, 0.0);
        c.sent(5, 3.0, 0.0);
        assert_eq!(c.at(6), (3.0, 0.0));
    }
}
