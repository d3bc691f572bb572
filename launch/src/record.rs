//! `expo record`: a camera node's frames (`<prefix>/image/<node>`, `wire::ImageFrame`) from
//! anywhere on the bus to an MCAP file (ROS 2 profile, a topic group per camera) or to a
//! sequence folder in the paper's layout (`cam0.txt` with each frame's exposure and gain,
//! `cam0/%08d.png`). `expo dataset import-mcap` turns such a recording back into a sequence.

use anyhow::Context;
use bus::{Bus, BusConfig};
use clap::Args;
use imaging::dataset::SequenceWriter;
use imaging::Image;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};
use wire::Message;

/// Frames that may wait for the writer before new ones are dropped (and counted).
const QUEUE: usize = 64;

#[derive(Args, Debug, Clone)]
pub struct RecordArgs {
    /// The frames' key: `<prefix>/image/<node>` (one camera per recording; with a wildcard
    /// the first camera heard is recorded).
    #[arg(long)]
    pub from: String,
    /// FILE.mcap, or a folder for the paper's layout.
    #[arg(long)]
    pub out: PathBuf,
    /// Zenoh endpoint(s) to connect to (the camera node's, or a router's).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration instead of the defaults (see configs/zenoh/).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub seconds: Option<f64>,
}

/// What a recording took.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordSummary {
    pub frames: u64,
    /// Messages on the key that were not valid frames.
    pub invalid: u64,
    /// Frames dropped because the disk fell behind.
    pub dropped: u64,
    /// Frames of other cameras than the first heard (one camera per recording).
    pub other_cameras: u64,
}

enum Sink {
    Mcap(Option<Box<ros::record::Recorder>>, PathBuf),
    Folder(SequenceWriter),
}

impl Sink {
    /// Writes a frame of `node` (the first camera seen; others are counted and skipped).
    fn write(&mut self, f: &wire::ImageFrame, node: &mut Option<String>, s: &mut RecordSummary) -> anyhow::Result<()> {
        if node.get_or_insert_with(|| f.node.clone()) != &f.node {
            s.other_cameras += 1;
            return Ok(());
        }
        match self {
            Sink::Mcap(r, path) => {
                if r.is_none() {
                    // Topics `/<node>/image_raw`, `/<node>/expo_telemetry`.
                    let base = format!("/{}", ros::rmw::name_part(&f.node));
                    *r = Some(Box::new(
                        ros::record::Recorder::create(path, &base, &f.node, None).map_err(anyhow::Error::msg)?,
                    ));
                }
                r.as_mut().expect("created").write(f, None).map_err(anyhow::Error::msg)?;
            }
            Sink::Folder(w) => {
                let img = Image::from_vec(f.width as usize, f.height as usize, wire::mono_values(&f.pixels, f.bits))?;
                w.write_stamped(&img, f.host_stamp_ns as f64 * 1e-9, f.exposure_us, f.gain_db)?;
            }
        }
        s.frames += 1;
        Ok(())
    }

    fn finish(self) -> anyhow::Result<()> {
        if let Sink::Mcap(Some(r), _) = self {
            r.finish().map_err(anyhow::Error::msg)?;
        }
        Ok(())
    }
}

/// Records from `bus` until `stop`, or the frame or time budget.
pub fn record_on(bus: &Bus, a: &RecordArgs, stop: &AtomicBool) -> anyhow::Result<RecordSummary> {
    anyhow::ensure!(a.from.contains("/image/"), "--from `{}`: expected PREFIX/image/NODE", a.from);
    let mcap = a.out.extension().is_some_and(|e| e == "mcap");
    let mut sink = if mcap {
        Sink::Mcap(Default::default(), a.out.clone())
    } else {
        Sink::Folder(SequenceWriter::new(&a.out).with_context(|| format!("--out {}", a.out.display()))?)
    };
    let (tx, rx) = mpsc::sync_channel::<wire::ImageFrame>(QUEUE);
    let (invalid, dropped) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let (bad, dr) = (invalid.clone(), dropped.clone());
    let _sub = bus.subscribe(&a.from, invalid.clone(), move |_, m| match m {
        Message::Image(f) => {
            if tx.try_send(f).is_err() {
                dr.fetch_add(1, Ordering::Relaxed);
            }
        }
        _ => {
            bad.fetch_add(1, Ordering::Relaxed);
        }
    })?;
    let end = a.seconds.map(|s| Instant::now() + Duration::from_secs_f64(s.clamp(0.0, node::cluster::MAX_SECONDS)));
    let mut s = RecordSummary::default();
    let mut node = None;
    let mut last_report = Instant::now();
    tracing::info!("recording {} to {}", a.from, a.out.display());
    while !stop.load(Ordering::Relaxed)
        && a.frames.is_none_or(|n| s.frames < n)
        && end.is_none_or(|e| Instant::now() < e)
    {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(f) => sink.write(&f, &mut node, &mut s)?,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if last_report.elapsed() >= Duration::from_secs(5) {
            tracing::info!("{} frames recorded, {} dropped", s.frames, dropped.load(Ordering::Relaxed));
            last_report = Instant::now();
        }
    }
    drop(_sub);
    sink.finish()?;
    s.invalid = invalid.load(Ordering::Relaxed);
    s.dropped = dropped.load(Ordering::Relaxed);
    Ok(s)
}

pub fn run(a: RecordArgs) -> anyhow::Result<()> {
    let bus = Bus::open(&BusConfig {
        connect: a.connect.clone(),
        zenoh_config: a.zenoh_config.clone(),
        ..BusConfig::default()
    })?;
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    ctrlc::set_handler(move || st.store(true, Ordering::Relaxed)).context("installing the Ctrl-C handler")?;
    let s = record_on(&bus, &a, &stop)?;
    println!(
        "recorded {} frames to {} ({} dropped while the disk was behind, {} invalid messages{})",
        s.frames,
        a.out.display(),
        s.dropped,
        s.invalid,
        if s.other_cameras > 0 {
            format!(", {} frames of other cameras skipped", s.other_cameras)
        } else {
            String::new()
        }
    );
    Ok(())
}

/// `expo dataset import-mcap`: the frames of an MCAP recording (the camera node's
/// `--record-mcap`, or `expo record ... FILE.mcap`) as a sequence in the paper's layout, each
/// frame with the exposure and gain its telemetry names. A bracketing capture
/// (`camera_node --bracket ... --record-mcap`) becomes a training sequence.
pub fn import_mcap(file: &Path, topic: Option<&str>, out: &Path) -> anyhow::Result<u64> {
    let frames = ros::record::read(file).map_err(anyhow::Error::msg)?;
    let topics: std::collections::BTreeSet<&str> = frames.iter().map(|f| f.topic.as_str()).collect();
    let topic = match topic {
        Some(t) => t,
        None if topics.len() == 1 => topics.iter().next().copied().unwrap_or_default(),
        None => anyhow::bail!(
            "{}: {} image topics ({}); choose one with --topic",
            file.display(),
            topics.len(),
            topics.iter().copied().collect::<Vec<_>>().join(", ")
        ),
    };
    let mut w = SequenceWriter::new(out).with_context(|| format!("--out {}", out.display()))?;
    for (i, f) in frames.iter().filter(|f| f.topic == topic).enumerate() {
        let t = f.telemetry.as_ref().ok_or_else(|| {
            anyhow::anyhow!(
                "{}: frame {i} on {topic} has no expo telemetry, so no exposure: not an expo recording",
                file.display()
            )
        })?;
        let im = &f.image;
        let pixels = match im.encoding.as_str() {
            "mono8" => wire::mono_values(&im.data, 8),
            "mono16" if !im.is_bigendian => wire::mono_values(&im.data, 16),
            e => {
                anyhow::bail!("{}: frame {i} on {topic}: encoding `{e}`; mono8 or little-endian mono16", file.display())
            }
        };
        let img = Image::from_vec(im.width as usize, im.height as usize, pixels)
            .with_context(|| format!("{}: frame {i} on {topic}", file.display()))?;
        w.write_stamped(&img, im.stamp.to_ns() as f64 * 1e-9, t.exposure_us, t.gain_db)?;
    }
    anyhow::ensure!(w.frames() > 0, "{}: no frames on {topic}", file.display());
    Ok(w.frames())
}
