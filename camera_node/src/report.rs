//! What the camera node reports: the run's `Summary` (with each sink's `SinkReport`), the
//! `CameraMetrics` it publishes about once a second, and a frame as the wire carries it
//! (`image_message`). Below the sinks and the loop, which fill them in.

use crate::camera;
use crate::collect;
use crate::source::Source;

/// What a sink's failure does (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnError {
    /// Best effort: count, warn, go on with the next frame.
    Count,
    /// The user's data: stop this sink, count every frame it then misses, report it.
    Stop,
}

/// What a sink did over the run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SinkReport {
    pub name: String,
    pub on_error: Option<OnError>,
    /// Frames it took (sent or written).
    pub delivered: u64,
    /// Best effort: frames it failed to send.
    pub failed: u64,
    /// A recording: the frame it stopped at and why.
    pub stopped: Option<(u64, String)>,
    /// A recording: frames it did not record (from the one it stopped at).
    pub unrecorded: u64,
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
    /// Publishes that failed, over every best-effort sink.
    pub publish_failures: u64,
    /// Frames some recording did not record (it stopped at a failed write).
    pub frames_unrecorded: u64,
    /// What each sink did (frames taken, failed publishes, a recording stopped and why), filled
    /// in when the run ends.
    pub sinks: Vec<SinkReport>,
    /// `--collect` and the upload: bursts, frames off target, spool, upload (at the end).
    pub collect: collect::CollectFigures,
}

impl Summary {
    /// The source's counts and the newest frame's figures.
    pub(crate) fn tally(&mut self, src: &Source, mean: f64, setting: (f64, f64), brackets: u64) {
        let c = src.counts;
        (self.skipped, self.incomplete, self.outages, self.reconnects) =
            (c.skipped, c.incomplete, c.outages, c.reconnects);
        (self.mean_intensity, self.last_exposure, self.brackets) = (mean, setting, brackets);
    }

    /// The weights the swap refused, in all and by why (unsigned, untrusted, stale, invalid).
    pub(crate) fn count_rejected(&mut self, r: &policy::swap::Rejections) {
        use std::sync::atomic::Ordering::Relaxed;
        self.rejected = r.total();
        self.rejected_by = [&r.unsigned, &r.untrusted, &r.stale, &r.invalid].map(|c| c.load(Relaxed));
    }

    /// An error naming every recording that stopped: the run controlled the camera to its
    /// end, but the user's data is not whole.
    pub fn check_recordings(&self) -> anyhow::Result<()> {
        let stopped: Vec<String> = self
            .sinks
            .iter()
            .filter_map(|s| {
                let (at, why) = s.stopped.as_ref()?;
                let at = if *at == u64::MAX { "its end".to_string() } else { format!("frame {at}") };
                Some(format!("{}: stopped at {at} ({why}); {} frames not recorded", s.name, s.unrecorded))
            })
            .collect();
        anyhow::ensure!(stopped.is_empty(), "{}", stopped.join("; "));
        Ok(())
    }
}

/// A frame as the wire carries it: pixels as acquired (8-bit frames back to 8 bits).
pub fn image_message(
    node: &str,
    id: u64,
    f: &camera::Frame,
    (exposure_us, gain_db, meta): (f64, f64, wire::FrameMeta),
    policy_version: Option<u64>,
    collecting: bool,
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
        collecting,
        pixels,
    }
}

/// The camera node's metrics (declared with how each is exported in `wire::metrics`).
pub use wire::metrics::CameraMetrics;
