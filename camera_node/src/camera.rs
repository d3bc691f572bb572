//! Cameras behind one trait: a GenICam camera through Aravis (`aravis_cam`), and a simulated
//! camera that replays a bracketed sequence through the photometric simulator.

use anyhow::Context;
use imaging::env::SequenceData;
use imaging::synth::{choose_seed, synthesize_into};
use imaging::{Exposure, Image};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// One frame as the control loop sees it: grey, 16-bit (8-bit cameras scaled by 257).
#[derive(Clone, Debug)]
pub struct Frame {
    pub image: Image<u16>,
    /// The camera's frame counter (gaps are frames the node never saw).
    pub id: u64,
    /// Exposure time and gain the frame was taken with, as far as the node knows.
    pub exposure_us: f64,
    pub gain_db: f64,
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
    /// The camera is gone (unplugged, its process killed): reopen it.
    Lost(String),
}

pub trait Camera {
    fn describe(&self) -> String;
    fn limits(&self) -> Limits;
    /// Requests exposure time and gain for the coming frames (within `limits`).
    fn set_exposure(&mut self, time_us: f64, gain_db: f64) -> anyhow::Result<()>;
    /// Exposure time and gain as the camera reports them now.
    fn read_back(&mut self) -> anyhow::Result<(f64, f64)>;
    /// The newest frame, waiting up to `timeout`, and how many older frames were skipped to
    /// get it (the control loop was busy).
    fn next_frame(&mut self, timeout: Duration) -> Result<(Frame, u64), FrameError>;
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
            let mut id = 0u64;
            while !st.load(Ordering::Relaxed) {
                let b = &data.brackets[id as usize % data.brackets.len()];
                let e = Exposure(active.0 * 10f64.powf(active.1 / 20.0));
                let k = choose_seed(&b.exposures, e);
                synthesize_into(&data.lut, &b.images[k], b.exposures[k], e, &mut out);
                lat.put(Frame { image: out.clone(), id, exposure_us: active.0, gain_db: active.1 });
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
    fn next_frame(&mut self, timeout: Duration) -> Result<(Frame, u64), FrameError> {
        self.latest.take(timeout).ok_or(FrameError::Timeout)
    }
}
