//! A GenICam camera (USB3 Vision, GigE Vision) through Aravis. Feature names differ between
//! cameras (SFNC `ExposureTime`/`Gain` on a Blackfly S, `ExposureTimeAbs`/`GainRaw` on Aravis's
//! fake camera); Aravis's camera calls cover both. Optional features that are missing (auto
//! exposure switches, frame rate) are logged, not fatal.

use crate::camera::{Camera, Frame, FrameError, Limits};
use aravis::prelude::*;
use std::sync::OnceLock;
use std::time::Duration;

/// The library token, taken once per process.
fn aravis() -> &'static Result<aravis::Aravis, String> {
    static A: OnceLock<Result<aravis::Aravis, String>> = OnceLock::new();
    A.get_or_init(|| aravis::Aravis::initialize().map_err(|e| e.to_string()))
}

/// Ids of the cameras Aravis sees now.
pub fn list() -> Vec<String> {
    match aravis() {
        Ok(a) => a.get_device_list().into_iter().map(|d| d.id.to_string_lossy().into_owned()).collect(),
        Err(_) => Vec::new(),
    }
}

pub struct AravisCamera {
    id: Option<String>,
    camera: aravis::Camera,
    stream: aravis::Stream,
    limits: Limits,
    mono16: bool,
    width: usize,
    height: usize,
    last: (f64, f64),
}

fn gerr(what: &str) -> impl FnOnce(aravis::glib::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

impl AravisCamera {
    /// Opens the camera `id` (or the first found), turns its automatic exposure and gain off,
    /// reads its limits, and starts streaming Mono8 or Mono16 frames.
    pub fn open(id: Option<&str>, fps: Option<f64>) -> anyhow::Result<Self> {
        aravis().as_ref().map_err(|e| anyhow::anyhow!("aravis: {e}"))?;
        let seen = list();
        if let Some(id) = id {
            anyhow::ensure!(
                seen.iter().any(|s| s == id),
                "camera `{id}` not found; cameras seen: {}",
                if seen.is_empty() { "none".to_string() } else { seen.join(", ") }
            );
        } else {
            anyhow::ensure!(!seen.is_empty(), "no GenICam camera found (USB3 Vision or GigE Vision)");
        }
        let camera = aravis::Camera::new(id).map_err(gerr(&format!("opening camera {}", id.unwrap_or("(first)"))))?;
        let name = camera.device_id().map(|s| s.to_string()).unwrap_or_else(|_| "?".into());
        // Optional switches: a camera without them is already manual.
        if camera.is_exposure_auto_available().unwrap_or(false) {
            camera.set_exposure_time_auto(aravis::Auto::Off).map_err(gerr("ExposureAuto off"))?;
        } else {
            tracing::info!("{name}: no ExposureAuto feature (exposure is manual already)");
        }
        if camera.is_gain_auto_available().unwrap_or(false) {
            camera.set_gain_auto(aravis::Auto::Off).map_err(gerr("GainAuto off"))?;
        } else {
            tracing::info!("{name}: no GainAuto feature");
        }
        anyhow::ensure!(camera.is_exposure_time_available().unwrap_or(false), "{name}: has no exposure time feature");
        let exposure_us = camera.exposure_time_bounds().map_err(gerr("exposure time bounds"))?;
        let gain_db = if camera.is_gain_available().unwrap_or(false) {
            camera.gain_bounds().map_err(gerr("gain bounds"))?
        } else {
            tracing::warn!("{name}: no gain feature; gain stays at 0 dB");
            (0.0, 0.0)
        };
        let mono16 = camera.set_pixel_format(aravis::PixelFormat::MONO_16).is_ok();
        if !mono16 {
            camera.set_pixel_format(aravis::PixelFormat::MONO_8).map_err(gerr("pixel format Mono8 or Mono16"))?;
        }
        if let Some(f) = fps {
            if camera.is_frame_rate_available().unwrap_or(false) {
                camera.set_frame_rate(f).map_err(gerr("frame rate"))?;
            } else {
                tracing::info!("{name}: no frame rate feature; streaming at its own rate");
            }
        }
        let (_, _, w, h) = camera.region().map_err(gerr("region"))?;
        let payload = camera.payload().map_err(gerr("payload size"))?;
        let stream = camera.create_stream().map_err(gerr("creating the stream"))?;
        for _ in 0..8 {
            stream.push_buffer(aravis::Buffer::new_allocate(payload as usize));
        }
        camera.start_acquisition().map_err(gerr("starting acquisition"))?;
        let last = (camera.exposure_time().unwrap_or(0.0), camera.gain().unwrap_or(0.0));
        tracing::info!(
            "{name}: {w}x{h} {}, exposure {:.0}-{:.0} us, gain {:.1}-{:.1} dB",
            if mono16 { "Mono16" } else { "Mono8" },
            exposure_us.0,
            exposure_us.1,
            gain_db.0,
            gain_db.1
        );
        Ok(AravisCamera {
            id: Some(name),
            camera,
            stream,
            limits: Limits { exposure_us, gain_db },
            mono16,
            width: w as usize,
            height: h as usize,
            last,
        })
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        let _ = self.camera.stop_acquisition();
    }
}

impl Camera for AravisCamera {
    fn describe(&self) -> String {
        format!("aravis:{}", self.id.as_deref().unwrap_or("?"))
    }
    fn limits(&self) -> Limits {
        self.limits
    }
    fn set_exposure(&mut self, time_us: f64, gain_db: f64) -> anyhow::Result<()> {
        // A register write each: skip the ones that would change nothing.
        if (time_us - self.last.0).abs() > 1e-3 * self.last.0.max(1.0) {
            self.camera.set_exposure_time(time_us).map_err(gerr("setting the exposure time"))?;
            self.last.0 = time_us;
        }
        if self.limits.gain_db.1 > self.limits.gain_db.0 && (gain_db - self.last.1).abs() > 0.01 {
            self.camera.set_gain(gain_db).map_err(gerr("setting the gain"))?;
            self.last.1 = gain_db;
        }
        Ok(())
    }
    fn read_back(&mut self) -> anyhow::Result<(f64, f64)> {
        let t = self.camera.exposure_time().map_err(gerr("reading the exposure time"))?;
        let g = if self.limits.gain_db.1 > self.limits.gain_db.0 {
            self.camera.gain().map_err(gerr("reading the gain"))?
        } else {
            0.0
        };
        Ok((t, g))
    }
    fn next_frame(&mut self, timeout: Duration) -> Result<(Frame, u64), FrameError> {
        let Some(mut buf) = self.stream.timeout_pop_buffer(timeout.as_micros() as u64) else {
            // A camera that stopped answering its control channel is gone, not just slow.
            return Err(match self.camera.exposure_time() {
                Ok(_) => FrameError::Timeout,
                Err(e) => FrameError::Lost(e.to_string()),
            });
        };
        // The newest frame wins; older ones waiting in the stream are skipped.
        let mut skipped = 0;
        while let Some(newer) = self.stream.try_pop_buffer() {
            self.stream.push_buffer(std::mem::replace(&mut buf, newer));
            skipped += 1;
        }
        let ok = buf.status() == aravis::BufferStatus::Success;
        let (w, h, id) = (buf.image_width() as usize, buf.image_height() as usize, buf.frame_id());
        let data = if ok { buf.image_data() } else { Vec::new() };
        self.stream.push_buffer(buf);
        if !ok {
            return Err(FrameError::Timeout);
        }
        let (w, h) = if w * h > 0 { (w, h) } else { (self.width, self.height) };
        let pixels: Vec<u16> = if self.mono16 {
            data.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()
        } else {
            data.iter().map(|&v| v as u16 * 257).collect()
        };
        let image = imaging::Image::from_vec(w, h, pixels).map_err(|e| FrameError::Lost(format!("frame size: {e}")))?;
        Ok((Frame { image, id, exposure_us: self.last.0, gain_db: self.last.1 }, skipped))
    }
}
