//! `expo dataset generate | import-borealhdr | check`.

use anyhow::Context;
use clap::{Args, Subcommand};
use imaging::dataset::Sequence;
use imaging::image::{contact_sheet, Image};
use scenes::synthetic::{self, GeneratorConfig, SceneKind};
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Subcommand, Debug)]
pub enum DatasetCmd {
    /// Render a synthetic bracketed sequence (the embedded default dataset).
    Generate(GenerateArgs),
    /// Convert BorealHDR's `<camera>/<ms>/<ns>.png` Bayer layout into ours.
    ImportBorealhdr(ImportArgs),
    /// Check a sequence's structure and report what is wrong with it.
    Check(CheckArgs),
    /// Turn an MCAP recording of a camera node (its --record-mcap, or `expo record`) into a
    /// sequence: each frame with the exposure its telemetry names (a bracketing capture
    /// becomes a training sequence).
    ImportMcap(ImportMcapArgs),
    /// The dataset store on the learner's host: takes robots' signed uploads (`camera_node
    /// --collect`), keeps each whole sequence under DIR with its provenance, and announces it
    /// to the actors (`<prefix>/dataset/new/<sequence>`).
    Serve(ServeArgs),
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub bus: node::BusArgs,
    /// Where sequences are kept: DIR/<sequence>/ in the paper's layout beside its
    /// provenance.json; uploads in progress under DIR/.staging.
    #[arg(long)]
    pub dir: PathBuf,
    /// A robot's public key (from `expo keys generate --name ROBOT`; the file's stem names the
    /// robot): only robots named here may upload (repeatable).
    #[arg(long = "robots", value_name = "ROBOT.pub", required = true, num_args = 1..)]
    pub robots: Vec<PathBuf>,
    /// The store's secret key (`expo keys generate --name store`): it signs every answer to a
    /// robot and every sequence it announces; robots (`--store-key`) and actors
    /// (`[actors] trust_store`) take the store's word only under its public half.
    #[arg(long, value_name = "STORE.key")]
    pub key: PathBuf,
    /// The largest sequence taken, MiB.
    #[arg(long, default_value_t = 2048)]
    pub max_sequence_mb: u64,
    /// Bytes one robot's open uploads may stage at once, MiB (its oldest offers are forgotten
    /// for its newest past that).
    #[arg(long, default_value_t = 4096)]
    pub robot_quota_mb: u64,
    /// The largest frame a robot may declare, pixels (its PNG headers are held to it before any
    /// decoding).
    #[arg(long, default_value_t = 4096 * 4096)]
    pub max_frame_pixels: u64,
    /// Seconds between the store's metrics.
    #[arg(long, default_value_t = 1.0)]
    pub metrics_every_s: f64,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
}

#[derive(Args, Debug)]
pub struct ImportMcapArgs {
    /// The recording.
    #[arg(long)]
    pub src: PathBuf,
    /// The image topic to take (needed when the file holds several).
    #[arg(long)]
    pub topic: Option<String>,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// corridor | tunnel | switch | courtyard | parking | hallway
    #[arg(long)]
    pub scene: String,
    /// Number of brackets (each 5 images: 50, 200, 1000, 5000, 20000 µs).
    #[arg(long, default_value_t = 300)]
    pub brackets: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub out: PathBuf,
    /// Image size, WIDTHxHEIGHT.
    #[arg(long, default_value = "256x192", value_parser = evaluation::ui::parse_size)]
    pub size: (usize, usize),
    /// Render through this response (g_func YAML or pcalib) instead of the built-in one.
    #[arg(long)]
    pub crf: Option<PathBuf>,
    /// Only where OUT does not hold this very generation already (its generator.txt names the
    /// same scene version, seed, size and brackets, its crf.yaml the same response): the demo's
    /// and the training script's way to regenerate what a scene change made stale.
    #[arg(long)]
    pub if_stale: bool,
}

#[derive(Args, Debug)]
pub struct ImportArgs {
    /// BorealHDR sequence folder (holding `<camera>/`).
    #[arg(long)]
    pub src: PathBuf,
    #[arg(long, default_value = "camera_left")]
    pub camera: String,
    #[arg(long)]
    pub out: PathBuf,
    /// Bin the Bayer mosaic in blocks of this size (even): 4 turns 1920x1200 into 480x300.
    #[arg(long, default_value_t = 4)]
    pub bin: usize,
    /// Photometric calibration to copy as pcalib.txt.
    #[arg(long)]
    pub pcalib: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    pub dir: PathBuf,
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: DatasetCmd) -> anyhow::Result<()> {
    match cmd {
        DatasetCmd::Generate(a) => generate(&a).map(|_| ()),
        DatasetCmd::ImportMcap(a) => {
            let n = crate::record::import_mcap(&a.src, a.topic.as_deref(), &a.out)?;
            println!("imported {n} frames from {} into {}", a.src.display(), a.out.display());
            Ok(())
        }
        DatasetCmd::ImportBorealhdr(a) => {
            let pb = evaluation::ui::progress(0, "importing");
            let cfg =
                imaging::borealhdr::ImportConfig { camera: a.camera.clone(), bin: a.bin, pcalib: a.pcalib.clone() };
            let s = imaging::borealhdr::import(&a.src, &a.out, &cfg, &|| pb.inc(1))
                .with_context(|| format!("importing {}", a.src.display()))?;
            pb.finish_and_clear();
            for sk in &s.skipped {
                tracing::warn!("skipped {sk}");
            }
            println!(
                "imported {} images ({}x{}, exposures {:?} ms) into {}",
                s.images,
                s.width,
                s.height,
                s.exposures_ms,
                a.out.display()
            );
            Ok(())
        }
        DatasetCmd::Serve(a) => {
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let st = stop.clone();
            ctrlc::set_handler(move || st.store(true, std::sync::atomic::Ordering::Relaxed))?;
            serve(&a, &stop)
        }
        DatasetCmd::Check(a) => {
            let r = check(&a.dir)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", r.human());
            }
            if r.problems.is_empty() {
                Ok(())
            } else {
                anyhow::bail!("{}: {} problem(s)", a.dir.display(), r.problems.len())
            }
        }
    }
}

/// Generates a sequence and its bracket contact sheet; returns the sheet's path.
pub fn generate(a: &GenerateArgs) -> anyhow::Result<PathBuf> {
    let scene = SceneKind::parse(&a.scene)?;
    let mut cfg = GeneratorConfig::new(scene, a.brackets, a.seed);
    (cfg.width, cfg.height) = a.size;
    if let Some(p) = &a.crf {
        cfg.response = imaging::Response::from_file(p).with_context(|| format!("loading response {}", p.display()))?;
    }
    if a.if_stale && cfg.generated_in(&a.out) {
        println!("{}: up to date ({})", a.out.display(), cfg.describe().trim_end());
        return Ok(a.out.join("contact_sheet.png"));
    }
    let pb = evaluation::ui::progress(a.brackets, scene.name());
    synthetic::generate(&cfg, &a.out, &|| pb.inc(1)).with_context(|| format!("generating into {}", a.out.display()))?;
    pb.finish_and_clear();
    let sheet = bracket_sheet(&a.out, 8)?;
    println!(
        "{}: {} brackets of {} exposures; contact sheet {}",
        a.out.display(),
        a.brackets,
        cfg.bracket_us.len(),
        sheet.display()
    );
    Ok(sheet)
}

/// `contact_sheet.png` in `dir`: `rows` brackets spread over the sequence, one column per exposure.
pub fn bracket_sheet(dir: &Path, rows: usize) -> anyhow::Result<PathBuf> {
    let seq = Sequence::open(dir)?;
    let n = seq.len();
    let picks: Vec<usize> = (0..rows.min(n)).map(|i| i * n / rows.min(n)).collect();
    let mut tiles: Vec<Image<u8>> = Vec::new();
    let mut cols = 1;
    for b in picks {
        let br = seq.load_bracket(b, None)?;
        cols = br.images.len();
        tiles.extend(br.images.iter().map(|im| im.to_u8()));
    }
    let sheet = contact_sheet(&tiles, cols, (160, 120), 4)?;
    let path = dir.join("contact_sheet.png");
    imaging::imageio::write(&path, &sheet)?;
    Ok(path)
}

#[derive(Debug, Serialize)]
pub struct CheckReport {
    pub dir: PathBuf,
    pub rows: usize,
    pub brackets: usize,
    pub exposure_states: Vec<f64>,
    pub trimmed_start: usize,
    pub trimmed_end: usize,
    pub expo_ref: bool,
    pub response: Option<PathBuf>,
    pub groundtruth: bool,
    pub image_size: Option<(usize, usize)>,
    pub problems: Vec<String>,
}

impl CheckReport {
    pub fn human(&self) -> String {
        let mut s = format!(
            "{}\n  rows {}  full brackets {}  trimmed {} at start, {} at end\n  exposure states {:?}\n  image size {}\n  expo_ref.txt {}  response {}  groundtruth.txt {}\n",
            self.dir.display(),
            self.rows,
            self.brackets,
            self.trimmed_start,
            self.trimmed_end,
            self.exposure_states,
            self.image_size.map(|(w, h)| format!("{w}x{h}")).unwrap_or_else(|| "unknown".into()),
            yes(self.expo_ref),
            self.response.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none".into()),
            yes(self.groundtruth),
        );
        if self.problems.is_empty() {
            s.push_str("  no problems found\n");
        } else {
            s.push_str(&format!("  {} problem(s):\n", self.problems.len()));
            for p in &self.problems {
                s.push_str(&format!("  - {p}\n"));
            }
        }
        s
    }
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

/// Structure of a sequence and every problem found; only an unreadable cam0.txt is an error.
pub fn check(dir: &Path) -> anyhow::Result<CheckReport> {
    let seq = Sequence::scan(dir)?;
    let mut problems: Vec<String> = seq.layout.problems.iter().map(|e| e.to_string()).collect();
    let mut image_size = None;
    if problems.is_empty() && !seq.is_empty() {
        // Decode every image once: catches 8-bit, colour, corrupt and mismatched files.
        for b in 0..seq.len() {
            match seq.load_bracket(b, None) {
                Ok(br) => {
                    let wh = (br.images[0].width, br.images[0].height);
                    if *image_size.get_or_insert(wh) != wh {
                        problems.push(format!(
                            "bracket {b}: {}x{} images, the first bracket's are {}x{}",
                            wh.0,
                            wh.1,
                            image_size.unwrap().0,
                            image_size.unwrap().1
                        ));
                    }
                }
                Err(e) => problems.push(e.to_string()),
            }
        }
    }
    let gt = dir.join("groundtruth.txt");
    if gt.is_file() {
        match imaging::trajectory::read_tum(&gt) {
            Ok(p) if p.len() != seq.len() => {
                problems.push(format!("{}: {} poses for {} brackets", gt.display(), p.len(), seq.len()))
            }
            Ok(_) => {}
            Err(e) => problems.push(e.to_string()),
        }
    }
    let response = seq.response_path();
    if let Some(p) = &response {
        if let Err(e) = imaging::Response::from_file(p) {
            problems.push(e.to_string());
        }
    }
    Ok(CheckReport {
        dir: dir.into(),
        rows: seq.layout.rows,
        brackets: seq.len(),
        exposure_states: seq.layout.states.iter().map(|e| e.0).collect(),
        trimmed_start: seq.layout.trimmed_start,
        trimmed_end: seq.layout.trimmed_end,
        expo_ref: seq.expo_ref.is_some(),
        response,
        groundtruth: gt.is_file(),
        image_size,
        problems,
    })
}

/// Runs the dataset store until `stop` (or `--seconds`): answers uploads and the list, and
/// publishes its metrics (role `store`).
pub fn serve(a: &ServeArgs, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    use std::sync::atomic::Ordering;
    anyhow::ensure!(
        a.metrics_every_s.is_finite() && a.metrics_every_s > 0.0,
        "--metrics-every-s {}: a positive number of seconds",
        a.metrics_every_s
    );
    let c = a.bus.cluster()?;
    let name = a.bus.name_or("store")?;
    let prefix = c.bus.prefix.clone();
    let robots = collect::Robots::read(&a.robots)?;
    let key = collect::StoreKey::read(&a.key).with_context(|| format!("--key {}", a.key.display()))?;
    let print = collect::fingerprint(&key.verifying_key());
    let mut cfg = collect::store::StoreConfig::new(&a.dir, &prefix, &name, robots.clone(), key);
    cfg.max_sequence_bytes = a.max_sequence_mb.saturating_mul(1 << 20);
    cfg.robot_quota_bytes = a.robot_quota_mb.saturating_mul(1 << 20);
    cfg.max_frame_pixels = a.max_frame_pixels;
    let store = std::sync::Arc::new(collect::store::Store::open(cfg)?);
    let bus = bus::Bus::open(&c.bus)?;
    let _served = store.serve(&bus)?;
    let _alive = bus.alive(&prefix, &name)?;
    let m = store.metrics();
    eprintln!(
        "expo: dataset store `{name}` (key {print}) at {} ({} sequences, {} MiB), taking uploads from {} on `{}`",
        a.dir.display(),
        m.dataset_sequences,
        m.dataset_bytes >> 20,
        robots.names().join(", "),
        wire::keys::all_uploads(&prefix)
    );
    let metrics_key = wire::keys::metrics(&prefix, &name);
    let mut every = bus::Every::secs(a.metrics_every_s);
    let t0 = std::time::Instant::now();
    let mut known = m.dataset_sequences;
    while !stop.load(Ordering::Relaxed) && a.seconds.is_none_or(|s| t0.elapsed().as_secs_f64() < s) {
        std::thread::sleep(std::time::Duration::from_millis(100));
        if every.due().is_none() {
            continue;
        }
        let m = store.metrics();
        if m.dataset_sequences != known {
            if let Some(e) = store.newest() {
                eprintln!(
                    "expo: {} sequences ({} MiB); newest {} from {} ({} brackets, policy {})",
                    m.dataset_sequences,
                    m.dataset_bytes >> 20,
                    e.sequence,
                    e.robot,
                    e.brackets,
                    e.policy_version.map_or("none".into(), |v| format!("v{v}"))
                );
            }
            known = m.dataset_sequences;
        }
        if let Err(e) = bus.publish_metrics(&metrics_key, &name, "store", &m) {
            tracing::warn!("metrics: {e}");
        }
    }
    Ok(())
}
