//! The table's judges and the frames they see.
//!
//! - `expo`: the keyframe VO of `vision::vo`, run inside `sim::eval::evaluate`.
//! - `orbslam3`: the paper's judge, ORB-SLAM3 v1.0 in monocular mode (PyPI's `pyorbslam3`,
//!   GPL-3.0), run by `common/evaluation/judge/orbslam3_judge.py` as a separate process per run, never
//!   linked into expo. It reads a folder written by [`save_frames`]; its per-frame tracking
//!   states and poses come back as JSON and are scored here ([`score`]).
//!
//! A saved run (`expo eval --save-frames DIR`, `expo eval table --save-frames DIR`) is a folder
//! any VO or SLAM can read: `rgb.txt` (TUM's layout: its three header lines, then `timestamp
//! frames/NNNNNN.png`), `times.txt` (TUM-mono's: `id timestamp exposure_ms`), the 8-bit
//! frames as the judge saw them, `exposure.txt` (`timestamp exposure_us time_us gain_db`),
//! `groundtruth.txt` (TUM, when the sequence has poses), `camera.txt` (DSO's and TUM-mono's
//! pinhole layout at the frames' size: `Pinhole fx fy cx cy 0`, `width height`, `none`,
//! `width height`; with `times.txt` and `frames/`, DSO's `files=`, `calib=` read the folder) and
//! `orbslam3.yaml` (ORB-SLAM3's settings for them).

use crate::{bail, ensure, Context, Error, Result};
use imaging::trajectory::StampedPose;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use sim::eval::{relative_pose_error, EvalRun};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::{mpsc, Condvar, Mutex};
use std::time::{Duration, Instant};
use vision::geometry::Intrinsics;

/// Which judge scores the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JudgeKind {
    /// expo's own keyframe VO (deterministic, in-process).
    Expo,
    /// ORB-SLAM3 monocular, the paper's judge (separate process; needs scripts/setup.sh's venv
    /// and a vocabulary).
    Orbslam3,
}

/// ORB-SLAM3's ORB extractor defaults (its EuRoC/TUM settings files), used for the judge and for
/// the vocabulary.
pub const ORB_FEATURES: usize = 1000;
pub const ORB_SCALE: f64 = 1.2;
pub const ORB_LEVELS: usize = 8;
pub const ORB_FAST_INITIAL: u32 = 20;
pub const ORB_FAST_MIN: u32 = 7;

/// Frames are handed to ORB-SLAM3 no faster than one per this many milliseconds of wall clock
/// (40 a second; see [`Orbslam3`] for why it matters). Measured here (AMD EPYC, 6-8 runs a
/// cell): 25 ms keeps the medians of 33 ms (a 30 fps camera) within those runs' spread on four
/// cells (corridor x2 fixed 20 ms at 512x384: 0.050 [0.046-0.054] against 0.046 [0.045-0.051];
/// at 256x192 0.087 against 0.083, parking x2 Built-in 0.152 against 0.154, courtyard x2 Zhang
/// 2024 0.168 against 0.176), and runs 20% sooner; 20 ms moved the corridor cell outside that
/// spread (0.098 [0.089-0.100]) and 0 ms starves the mapper (67 of 150 tracked against 132).
/// At 512x384 ORB-SLAM3 tracks a frame in about 12 ms here, so 25 ms leaves it twice that.
pub const DEFAULT_PERIOD_MS: f64 = 25.0;
/// A run that has not finished in this long is killed and counted as a crash.
pub const RUN_TIMEOUT: Duration = Duration::from_secs(600);
/// A run is the paper's failure ("-") when its RMSE exceeds this (m, after scale alignment)...
pub const FAILURE_RMSE: f64 = 1.0;
/// ...or when it tracks no more than this fraction of its frames.
pub const FAILURE_TRACKED_FRACTION: f64 = 0.5;

const SCRIPT: &str = include_str!("../judge/orbslam3_judge.py");

fn io<T>(r: std::io::Result<T>, what: &str, path: &Path) -> Result<T> {
    r.with_context(|| format!("{what} {}", path.display()))
}

/// ORB-SLAM3's settings (its pre-1.0 layout, which v1.0 reads) for frames of these intrinsics.
/// The synthetic and imported sequences are undistorted pinhole images, hence k = p = 0.
pub fn orbslam3_settings(k: &Intrinsics, fps: f64) -> String {
    format!(
        "%YAML:1.0\n\
         # Written by expo for the frames beside it (pinhole, undistorted).\n\
         Camera.type: \"PinHole\"\n\
         Camera.fx: {fx:.6}\nCamera.fy: {fy:.6}\nCamera.cx: {cx:.6}\nCamera.cy: {cy:.6}\n\
         Camera.k1: 0.0\nCamera.k2: 0.0\nCamera.p1: 0.0\nCamera.p2: 0.0\n\
         Camera.width: {w}\nCamera.height: {h}\n\
         Camera.fps: {fps:.3}\n\
         Camera.RGB: 0\n\
         ORBextractor.nFeatures: {ORB_FEATURES}\n\
         ORBextractor.scaleFactor: {ORB_SCALE}\n\
         ORBextractor.nLevels: {ORB_LEVELS}\n\
         ORBextractor.iniThFAST: {ORB_FAST_INITIAL}\n\
         ORBextractor.minThFAST: {ORB_FAST_MIN}\n\
         Viewer.KeyFrameSize: 0.05\nViewer.KeyFrameLineWidth: 1.0\nViewer.GraphLineWidth: 0.9\n\
         Viewer.PointSize: 2.0\nViewer.CameraSize: 0.08\nViewer.CameraLineWidth: 3.0\n\
         Viewer.ViewpointX: 0.0\nViewer.ViewpointY: -0.7\nViewer.ViewpointZ: -1.8\nViewer.ViewpointF: 500.0\n",
        fx = k.fx,
        fy = k.fy,
        cx = k.cx,
        cy = k.cy,
        w = k.width,
        h = k.height,
    )
}

/// The frame rate of a run's timestamps (median spacing; 1 when it cannot be told).
fn fps_of(stamps: &[f64]) -> f64 {
    let mut d: Vec<f64> = stamps.windows(2).map(|w| w[1] - w[0]).filter(|d| *d > 0.0).collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).map_or(1.0, |m| 1.0 / m)
}

/// Writes a run's frames as the judge sees them into `dir` (see the module's docs).
/// `intrinsics` are the frames' (at the working size).
pub fn save_frames(dir: &Path, run: &EvalRun, intrinsics: Option<&Intrinsics>) -> Result<()> {
    ensure!(!run.frames.is_empty(), "the run kept no frames (EvalConfig::keep_all_frames)");
    let frames_dir = dir.join("frames");
    io(std::fs::create_dir_all(&frames_dir), "creating", &frames_dir)?;
    // TUM's three header lines exactly: ORB-SLAM3's mono_tum skips three lines, no more, no less.
    let mut listing = String::from(
        "# grey images: the frames as the exposure controller made them, 8-bit\n# file: expo eval --save-frames\n# timestamp filename\n",
    );
    let mut exposures = String::from("# timestamp exposure_us time_us gain_db\n");
    // TUM-mono's (and DSO's) times.txt: frame id, timestamp in seconds, exposure time in ms.
    let mut times = String::new();
    for (i, (f, r)) in run.frames.iter().zip(&run.records).enumerate() {
        let name = format!("frames/{i:06}.png");
        imaging::imageio::write(&dir.join(&name), &f.image)?;
        let _ = writeln!(listing, "{:.6} {name}", f.timestamp);
        let _ = writeln!(exposures, "{:.6} {} {} {}", f.timestamp, r.exposure, r.time_us, r.gain_db);
        let _ = writeln!(times, "{i:06} {:.6} {:.6}", f.timestamp, r.time_us / 1000.0);
    }
    io(std::fs::write(dir.join("rgb.txt"), listing), "writing", &dir.join("rgb.txt"))?;
    io(std::fs::write(dir.join("exposure.txt"), exposures), "writing", &dir.join("exposure.txt"))?;
    io(std::fs::write(dir.join("times.txt"), times), "writing", &dir.join("times.txt"))?;
    if run.frames.iter().all(|f| f.pose.is_some()) {
        let gt: Vec<StampedPose> =
            run.frames.iter().filter_map(|f| f.pose.map(|pose| StampedPose { timestamp: f.timestamp, pose })).collect();
        let p = dir.join("groundtruth.txt");
        io(std::fs::write(&p, imaging::trajectory::to_tum(&gt)), "writing", &p)?;
    }
    if let Some(k) = intrinsics {
        let p = dir.join("camera.txt");
        io(
            // DSO's (TUM-mono's) pinhole calibration for images already rectified: the model
            // and K in pixels (cx, cy > 1 tell DSO they are not relative), the input size, no
            // rectification, the output size.
            std::fs::write(
                &p,
                format!(
                    "Pinhole {} {} {} {} 0\n{} {}\nnone\n{} {}\n",
                    k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.width, k.height
                ),
            ),
            "writing",
            &p,
        )?;
        let stamps: Vec<f64> = run.frames.iter().map(|f| f.timestamp).collect();
        let p = dir.join("orbslam3.yaml");
        io(std::fs::write(&p, orbslam3_settings(k, fps_of(&stamps))), "writing", &p)?;
    }
    Ok(())
}

/// One saved frame read back.
#[derive(Clone, Debug)]
pub struct SavedFrame {
    pub timestamp: f64,
    pub path: PathBuf,
    pub exposure_us: f64,
    pub time_us: f64,
    pub gain_db: f64,
}

/// Reads a folder written by [`save_frames`]: every listed frame with its exposure, and the
/// ground truth when there is one. Errors name the file and line.
pub fn read_frames(dir: &Path) -> Result<(Vec<SavedFrame>, Option<Vec<StampedPose>>)> {
    let rows = |name: &str, fields: usize| -> Result<Vec<(usize, Vec<String>)>> {
        let p = dir.join(name);
        let text = io(std::fs::read_to_string(&p), "reading", &p)?;
        let mut out = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let f: Vec<String> = line.split_whitespace().map(String::from).collect();
            if f.len() != fields {
                bail!("{}:{}: {} fields, expected {fields}", p.display(), i + 1, f.len());
            }
            out.push((i + 1, f));
        }
        Ok(out)
    };
    let num = |s: &str, file: &str, line: usize| -> Result<f64> {
        s.parse::<f64>().ok().filter(|v| v.is_finite()).with_context(|| format!("{file}:{line}: `{s}` is not a number"))
    };
    let listed = rows("rgb.txt", 2)?;
    let exposures = rows("exposure.txt", 4)?;
    ensure!(
        listed.len() == exposures.len(),
        "{}: {} frames listed but exposure.txt has {}",
        dir.display(),
        listed.len(),
        exposures.len()
    );
    let mut frames = Vec::new();
    for ((li, l), (ei, e)) in listed.iter().zip(&exposures) {
        let t = num(&l[0], "rgb.txt", *li)?;
        ensure!(
            (num(&e[0], "exposure.txt", *ei)? - t).abs() < 1e-6,
            "exposure.txt:{ei}: timestamp {} is not rgb.txt's {t}",
            e[0]
        );
        let path = dir.join(&l[1]);
        ensure!(path.is_file(), "rgb.txt:{li}: {} does not exist", path.display());
        frames.push(SavedFrame {
            timestamp: t,
            path,
            exposure_us: num(&e[1], "exposure.txt", *ei)?,
            time_us: num(&e[2], "exposure.txt", *ei)?,
            gain_db: num(&e[3], "exposure.txt", *ei)?,
        });
    }
    let gt_path = dir.join("groundtruth.txt");
    let gt = if gt_path.is_file() { Some(imaging::trajectory::read_tum(&gt_path)?) } else { None };
    Ok((frames, gt))
}

/// ORB-SLAM3's tracking state of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum State {
    NotReady,
    NoImagesYet,
    NotInitialized,
    Ok,
    RecentlyLost,
    Lost,
}

impl State {
    fn parse(s: &str) -> Option<State> {
        Some(match s {
            "SYSTEM_NOT_READY" => State::NotReady,
            "NO_IMAGES_YET" => State::NoImagesYet,
            "NOT_INITIALIZED" => State::NotInitialized,
            "OK" | "OK_KLT" => State::Ok,
            "RECENTLY_LOST" => State::RecentlyLost,
            "LOST" => State::Lost,
            _ => return None,
        })
    }
}

/// One ORB-SLAM3 run over a saved folder: per frame its state and (when tracked) its
/// camera-to-world pose.
#[derive(Clone, Debug)]
pub struct TrackRun {
    pub states: Vec<State>,
    pub poses: Vec<Option<Isometry3<f64>>>,
    pub load_s: f64,
    pub track_s: f64,
}

#[derive(Deserialize)]
struct JsonFrame {
    state: String,
    pose_valid: bool,
    pose_wc: Option<Vec<f64>>,
}

#[derive(Deserialize)]
struct JsonRun {
    frames: Vec<JsonFrame>,
    load_s: f64,
    track_s: f64,
}

/// A 4x4 row-major rigid transform, checked (finite, a rotation block within 1e-3 of
/// orthonormal, last row 0 0 0 1).
fn isometry(m: &[f64]) -> Option<Isometry3<f64>> {
    if m.len() != 16 || m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    if (r.transpose() * r - Matrix3::identity()).abs().max() > 1e-3
        || (m[12], m[13], m[14], m[15]) != (0.0, 0.0, 0.0, 1.0)
    {
        return None;
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Some(Isometry3::from_parts(Translation3::new(m[3], m[7], m[11]), rot))
}

impl TrackRun {
    /// Parses the judge script's JSON; nothing in it is trusted (states known, poses rigid).
    pub fn parse(bytes: &[u8], origin: &Path) -> Result<TrackRun> {
        let run: JsonRun =
            serde_json::from_slice(bytes).with_context(|| format!("{}: not the judge's JSON", origin.display()))?;
        let mut states = Vec::with_capacity(run.frames.len());
        let mut poses = Vec::with_capacity(run.frames.len());
        for (i, f) in run.frames.iter().enumerate() {
            let s = State::parse(&f.state)
                .with_context(|| format!("{}: frame {i}: unknown tracking state `{}`", origin.display(), f.state))?;
            let pose = match (&f.pose_wc, f.pose_valid) {
                (Some(m), true) => {
                    Some(isometry(m).with_context(|| format!("{}: frame {i}: pose is not rigid", origin.display()))?)
                }
                _ => None,
            };
            states.push(s);
            poses.push(pose);
        }
        Ok(TrackRun { states, poses, load_s: run.load_s, track_s: run.track_s })
    }
}

/// The interpreter of scripts/setup.sh's ORB-SLAM3 venv: `EXPO_ORBSLAM3_PYTHON` at run time, else
/// the one `.cargo/config.toml` named at build time.
pub fn orbslam3_python() -> Option<PathBuf> {
    std::env::var_os("EXPO_ORBSLAM3_PYTHON")
        .map(PathBuf::from)
        .or_else(|| option_env!("EXPO_ORBSLAM3_PYTHON").map(PathBuf::from))
        .filter(|p| p.is_file())
}

/// ORB-SLAM3 runs at a time by default: one, and the table's other work at the lowest priority.
/// The CPU a run gets changes its verdict more than the pace does. Measured here (AMD EPYC, 2
/// cores, held-out parking x2 at 512x384, Shim, 3 runs each): alone on the machine 140, 140 and
/// 140 of 150 frames tracked; pinned to one core 74, 82 and 124 (one a failure); in a table
/// running two cells at a time beside their evaluations, a failure.
pub const DEFAULT_JOBS: usize = 1;

/// Cores one ORB-SLAM3 run is given by `--judge-jobs auto`: its tracking and local-mapping
/// threads keep about two busy, and the table renders beside them.
pub const CORES_PER_JOB: usize = 4;

/// `--judge-jobs auto`: one run for every [`CORES_PER_JOB`] cores this process may use, at least
/// [`DEFAULT_JOBS`] (so 1 on the 2-core machines here, where it is the measured setting; more
/// on a bigger machine, where `expo eval results --again` on two tables tells whether the
/// verdict moved).
pub fn auto_jobs() -> usize {
    jobs_for(std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// `--judge-jobs auto` on a machine with `cores`.
pub fn jobs_for(cores: usize) -> usize {
    (cores / CORES_PER_JOB).max(DEFAULT_JOBS)
}

/// `--judge-jobs`: `auto` or a count of at least 1.
pub fn parse_jobs(s: &str) -> Result<usize, String> {
    if s == "auto" {
        return Ok(auto_jobs());
    }
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("`{s}`: auto or a count of at least 1")),
    }
}

/// Lowers the calling thread's scheduling priority to the least (nice 19; Linux applies it to
/// the thread alone). The table's workers call it so that rendering and expo's own VO never take
/// CPU from an ORB-SLAM3 run; those runs are started by [`Orbslam3`]'s own thread, at the
/// priority `expo` started with. Best effort: where it fails the work just competes.
pub fn lower_this_threads_priority() {
    // SAFETY: plain system calls on the calling thread; no memory is handed over.
    unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
    }
}

/// ORB-SLAM3 as a judge: the venv's interpreter, the script (written once into a private
/// temporary folder), a vocabulary, the pace, and how many runs may go at once.
///
/// Pace: ORB-SLAM3's monocular tracker makes no keyframe while its local mapper is busy, so how
/// fast frames arrive changes what it tracks. Frames are handed over no faster than one per
/// `period_ms` of wall clock (default [`DEFAULT_PERIOD_MS`], 25 ms), each with the sequence's own
/// timestamp; docs/judge.md ("Pace", "CPU") gives the verdict measured at other paces and CPU.
pub struct Orbslam3 {
    python: PathBuf,
    script: PathBuf,
    _dir: tempfile::TempDir,
    /// Runs going now; at most `jobs`.
    running: Mutex<usize>,
    freed: Condvar,
    pub jobs: usize,
    /// Children are started by a thread made in [`Orbslam3::new`], so that they take the
    /// priority of its caller, not that of a table worker (see [`lower_this_threads_priority`]).
    spawner: mpsc::Sender<(Command, mpsc::Sender<std::io::Result<Child>>)>,
    pub vocabulary: PathBuf,
    pub period_ms: f64,
}

impl Orbslam3 {
    pub fn new(vocabulary: &Path, period_ms: f64, jobs: usize) -> Result<Self> {
        ensure!(jobs >= 1, "--judge-jobs must be at least 1");
        let python = orbslam3_python().context(
            "ORB-SLAM3 (the table's judge) is not installed: run scripts/setup.sh (it makes the pyorbslam3 venv), \
             or set EXPO_ORBSLAM3_PYTHON; --judge expo judges with expo's own VO instead",
        )?;
        ensure!(
            vocabulary.is_file(),
            "ORB-SLAM3's vocabulary {} does not exist: make it with `expo vo vocabulary` (scripts/demo.sh does), \
             or give --vocab; --judge expo judges with expo's own VO instead",
            vocabulary.display()
        );
        ensure!(period_ms.is_finite() && period_ms >= 0.0, "--judge-period-ms must be a non-negative number");
        let dir = tempfile::tempdir().context("a temporary folder for the judge's script")?;
        let script = dir.path().join("orbslam3_judge.py");
        io(std::fs::write(&script, SCRIPT), "writing", &script)?;
        let (spawner, requests) = mpsc::channel::<(Command, mpsc::Sender<std::io::Result<Child>>)>();
        std::thread::Builder::new()
            .name("orbslam3-spawner".into())
            .spawn(move || {
                // Ends when the judge (every sender) is gone.
                for (mut cmd, reply) in requests {
                    let _ = reply.send(cmd.spawn());
                }
            })
            .context("starting the judge's spawner thread")?;
        Ok(Orbslam3 {
            python,
            script,
            _dir: dir,
            running: Mutex::new(0),
            freed: Condvar::new(),
            jobs,
            spawner,
            vocabulary: vocabulary.to_path_buf(),
            period_ms,
        })
    }

    /// Waits for one of the `jobs` slots; the slot is freed when the guard goes.
    fn slot(&self) -> Slot<'_> {
        let mut n = self.running.lock().unwrap_or_else(|e| e.into_inner());
        while *n >= self.jobs {
            n = self.freed.wait(n).unwrap_or_else(|e| e.into_inner());
        }
        *n += 1;
        Slot(self)
    }

    /// One run over a folder from [`save_frames`]; `tag` names its JSON and log beside the
    /// frames. Err: the run crashed, timed out or said nothing readable (its log says why).
    pub fn track(&self, frames: &Path, tag: &str) -> Result<TrackRun> {
        let out = frames.join(format!("orbslam3-{tag}.json"));
        let log_path = frames.join(format!("orbslam3-{tag}.log"));
        let log = io(std::fs::File::create(&log_path), "creating", &log_path)?;
        let _ = std::fs::remove_file(&out);
        let mut cmd = Command::new(&self.python);
        cmd.arg(&self.script)
            .arg("--frames")
            .arg(frames)
            .arg("--vocab")
            .arg(&self.vocabulary)
            .arg("--settings")
            .arg(frames.join("orbslam3.yaml"))
            .arg("--period-ms")
            .arg(self.period_ms.to_string())
            .arg("--out")
            .arg(&out)
            .stdin(std::process::Stdio::null())
            .stdout(log.try_clone().context("the judge's log")?)
            .stderr(log);
        let _slot = self.slot();
        let (reply, spawned) = mpsc::channel();
        let gone = || Error::Judge("the judge's spawner thread is gone".into());
        self.spawner.send((cmd, reply)).map_err(|_| gone())?;
        let mut child =
            spawned.recv().map_err(|_| gone())?.with_context(|| format!("starting {}", self.python.display()))?;
        let start = Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().context("waiting for ORB-SLAM3")? {
                break s;
            }
            if start.elapsed() > RUN_TIMEOUT {
                let _ = child.kill();
                let _ = child.wait();
                return Err(Error::Judge(format!(
                    "ORB-SLAM3 ran over {} s on {} (log: {})",
                    RUN_TIMEOUT.as_secs(),
                    frames.display(),
                    log_path.display()
                )));
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        if !status.success() || !out.is_file() {
            let tail: String = std::fs::read_to_string(&log_path)
                .unwrap_or_default()
                .lines()
                .rev()
                .take(3)
                .collect::<Vec<_>>()
                .join(" | ");
            return Err(Error::Judge(format!(
                "ORB-SLAM3 exited with {status} on {} (log {}: {tail})",
                frames.display(),
                log_path.display()
            )));
        }
        TrackRun::parse(&io(std::fs::read(&out), "reading", &out)?, &out)
    }
}

struct Slot<'a>(&'a Orbslam3);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        let mut n = self.0.running.lock().unwrap_or_else(|e| e.into_inner());
        *n -= 1;
        self.0.freed.notify_one();
    }
}

/// What one judge run says of a controller's frames.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Score {
    pub frames: usize,
    /// Frames tracked (ORB-SLAM3's state OK).
    pub tracked: usize,
    /// Times tracking was lost (a tracked frame followed by one that is not).
    pub losses: usize,
    /// Returns to tracking in the same map after being lost (RECENTLY_LOST then OK).
    pub relocalisations: usize,
    /// Maps begun after the first (a map reset or a new map after LOST).
    pub new_maps: usize,
    /// Translation RPE over consecutive tracked pairs in one map, each map's trajectory scaled
    /// once to the ground truth (m); `None` when no pair was tracked.
    pub rpe_trans_rmse: Option<f64>,
    pub rpe_trans_max: Option<f64>,
    pub rpe_rot_rmse_deg: Option<f64>,
    /// The same over every consecutive pair of the run, a pair not tracked in one map taken as
    /// no motion (what a robot dead-reckoning on the VO would get; the "no motion" column is
    /// this figure for a VO that never tracks). The table's ranking.
    pub rpe_trans_rmse_all: f64,
    pub rpe_trans_max_all: f64,
    /// Crash, RMSE over `FAILURE_RMSE`, or tracked on no more than half the frames.
    pub failed: bool,
    /// Why the run crashed, if it did.
    pub crashed: Option<String>,
    pub wall_s: f64,
}

impl Score {
    pub fn crash(frames: usize, why: String, wall_s: f64) -> Score {
        Score {
            frames,
            tracked: 0,
            losses: 0,
            relocalisations: 0,
            new_maps: 0,
            rpe_trans_rmse: None,
            rpe_trans_max: None,
            rpe_rot_rmse_deg: None,
            rpe_trans_rmse_all: f64::INFINITY,
            rpe_trans_max_all: f64::INFINITY,
            failed: true,
            crashed: Some(why),
            wall_s,
        }
    }

    /// For ordering repeats: the all-pairs RMSE, a failure after every success.
    pub fn rank_key(&self) -> f64 {
        if self.failed || !self.rpe_trans_rmse_all.is_finite() {
            f64::INFINITY
        } else {
            self.rpe_trans_rmse_all
        }
    }
}

/// Scores a run against ground truth `gt` (one pose per frame). Maps: a frame tracked after any
/// frame that was LOST or not initialised (since the previous tracked one) begins a new map; a
/// frame tracked after RECENTLY_LOST frames only is a relocalisation in the same map. Each map's
/// scale is the least-squares factor between its consecutive tracked relative translations and
/// the ground truth's, fitted once over the whole map; RPE then as evo computes it (delta one
/// frame) over those pairs.
pub fn score(gt: &[Isometry3<f64>], run: &TrackRun, wall_s: f64) -> Score {
    // Every ground-truth frame counts; one the judge said nothing of is not tracked.
    let n = gt.len();
    let mut map = 0usize;
    let (mut relocalisations, mut new_maps) = (0, 0);
    let mut map_of: Vec<Option<usize>> = vec![None; n];
    let (mut since_ok_lost, mut since_ok_recent, mut any_ok) = (false, false, false);
    for (i, slot) in map_of.iter_mut().enumerate() {
        let state = run.states.get(i).copied().unwrap_or(State::NotInitialized);
        match (state, run.poses.get(i).copied().flatten()) {
            (State::Ok, Some(_)) => {
                if any_ok && since_ok_lost {
                    map += 1;
                    new_maps += 1;
                } else if any_ok && since_ok_recent {
                    relocalisations += 1;
                }
                any_ok = true;
                since_ok_lost = false;
                since_ok_recent = false;
                *slot = Some(map);
            }
            (State::RecentlyLost, _) | (State::Ok, None) => since_ok_recent = true,
            _ => since_ok_lost = true,
        }
    }
    let tracked = map_of.iter().filter(|m| m.is_some()).count();
    let losses = (0..n.saturating_sub(1)).filter(|&i| map_of[i].is_some() && map_of[i + 1].is_none()).count();
    // Only frames with a pose are tracked (map_of), so this never falls back.
    let pose = |i: usize| run.poses[i].unwrap_or_else(Isometry3::identity);
    // Each map's one scale, from its consecutive tracked pairs.
    let same_map = |i: usize| map_of[i].is_some() && map_of[i] == map_of[i + 1];
    let mut scale = vec![1.0; map + 1];
    for (m, s) in scale.iter_mut().enumerate() {
        let (mut num, mut den) = (0.0, 0.0);
        for i in (0..n.saturating_sub(1)).filter(|&i| same_map(i) && map_of[i] == Some(m)) {
            let g = (gt[i].inverse() * gt[i + 1]).translation.vector;
            let e = (pose(i).inverse() * pose(i + 1)).translation.vector;
            num += e.dot(&g);
            den += e.norm_squared();
        }
        if den > 1e-18 {
            *s = num / den;
        }
    }
    // Per pair: (tracked in one map, translation error, rotation error in degrees), as evo's RPE
    // with delta one frame (relative_pose_error on the pair alone).
    let errors: Vec<(bool, f64, f64)> = (0..n.saturating_sub(1))
        .map(|i| {
            let g = gt[i].inverse() * gt[i + 1];
            let e = if same_map(i) {
                let mut e = pose(i).inverse() * pose(i + 1);
                e.translation.vector *= scale[map_of[i].unwrap_or(0)];
                e
            } else {
                Isometry3::identity()
            };
            let (t, _, r, _) = relative_pose_error(&[Isometry3::identity(), g], &[Isometry3::identity(), e]);
            (same_map(i), t, r)
        })
        .collect();
    let stats = |sel: &dyn Fn(&(bool, f64, f64)) -> bool| -> Option<(f64, f64, f64)> {
        let picked: Vec<&(bool, f64, f64)> = errors.iter().filter(|e| sel(e)).collect();
        if picked.is_empty() {
            return None;
        }
        let m = picked.len() as f64;
        let rmse = (picked.iter().map(|e| e.1 * e.1).sum::<f64>() / m).sqrt();
        let max = picked.iter().map(|e| e.1).fold(0.0, f64::max);
        let rot = (picked.iter().map(|e| e.2 * e.2).sum::<f64>() / m).sqrt();
        Some((rmse, max, rot))
    };
    let on_tracked = stats(&|e| e.0);
    let all = stats(&|_| true).unwrap_or((f64::INFINITY, f64::INFINITY, f64::INFINITY));
    let (rmse, max, rot) = (on_tracked.map(|s| s.0), on_tracked.map(|s| s.1), on_tracked.map(|s| s.2));
    let failed =
        tracked as f64 <= FAILURE_TRACKED_FRACTION * n as f64 || rmse.is_none_or(|r| r.is_nan() || r > FAILURE_RMSE);
    Score {
        frames: n,
        tracked,
        losses,
        relocalisations,
        new_maps,
        rpe_trans_rmse: rmse,
        rpe_trans_max: max,
        rpe_rot_rmse_deg: rot,
        rpe_trans_rmse_all: all.0,
        rpe_trans_max_all: all.1,
        failed,
        crashed: None,
        wall_s,
    }
}

/// Runs ORB-SLAM3 `repeats` times over `dir`, where `run`'s frames were saved, scoring each run
/// against their ground truth; `seq` names the sequence in the error when it has none.
pub fn judge_run(judge: &Orbslam3, dir: &Path, run: &EvalRun, seq: &Path, repeats: usize) -> Result<Vec<Score>> {
    let gt: Option<Vec<Isometry3<f64>>> = run.frames.iter().map(|f| f.pose).collect();
    let gt =
        gt.with_context(|| format!("{}: ORB-SLAM3 is judged against ground truth, and there is none", seq.display()))?;
    Ok(judge_saved(judge, dir, &gt, repeats))
}

/// Runs ORB-SLAM3 `repeats` times over a saved folder and scores each run.
pub fn judge_saved(judge: &Orbslam3, dir: &Path, gt: &[Isometry3<f64>], repeats: usize) -> Vec<Score> {
    (0..repeats)
        .map(|k| {
            let t0 = Instant::now();
            match judge.track(dir, &format!("run{k}")) {
                Ok(run) => score(gt, &run, t0.elapsed().as_secs_f64()),
                Err(e) => Score::crash(gt.len(), format!("{e:#}"), t0.elapsed().as_secs_f64()),
            }
        })
        .collect()
}

/// The median repeat by RMSE (failures last; the lower middle of an even count).
pub fn median(scores: &[Score]) -> Option<&Score> {
    let mut order: Vec<&Score> = scores.iter().collect();
    order.sort_by(|a, b| a.rank_key().total_cmp(&b.rank_key()));
    order.get((order.len().saturating_sub(1)) / 2).copied()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn walk(n: usize, step: f64) -> Vec<Isometry3<f64>> {
        (0..n).map(|i| Isometry3::translation(0.0, 0.0, step * i as f64)).collect()
    }

    #[test]
    fn judge_jobs_auto_gives_a_run_four_cores_and_counts_must_be_positive() {
        assert_eq!((jobs_for(1), jobs_for(2), jobs_for(7), jobs_for(8), jobs_for(16)), (1, 1, 1, 2, 4));
        assert_eq!(parse_jobs("3"), Ok(3));
        assert_eq!(parse_jobs("auto"), Ok(auto_jobs()));
        for bad in ["0", "-1", "two", ""] {
            assert!(parse_jobs(bad).unwrap_err().contains("auto or a count"), "{bad}");
        }
    }

    #[test]
    fn maps_relocalisations_and_per_map_scale() {
        let gt = walk(10, 0.1);
        use State::*;
        // Map 1 at scale 1/2 over frames 0-3, recently lost at 4, back in map 1 at 5-6 (a
        // relocalisation), lost at 7, a new map at scale 1/4 over 8-9.
        let states = vec![Ok, Ok, Ok, Ok, RecentlyLost, Ok, Ok, Lost, Ok, Ok];
        let poses: Vec<Option<Isometry3<f64>>> = (0..10)
            .map(|i| match states[i] {
                Ok if i < 7 => Some(Isometry3::translation(0.0, 0.0, 0.05 * i as f64)),
                Ok => Some(Isometry3::translation(0.0, 0.0, 0.025 * i as f64)),
                _ => None,
            })
            .collect();
        let run = TrackRun { states, poses, load_s: 0.0, track_s: 0.0 };
        let s = score(&gt, &run, 0.0);
        assert_eq!((s.tracked, s.losses, s.relocalisations, s.new_maps), (8, 2, 1, 1));
        assert!(s.rpe_trans_rmse.unwrap() < 1e-12, "each map's scale is found: {s:?}");
        // Over all 9 pairs, the four not tracked in one map (3-4, 4-5, 6-7, 7-8) count as no motion.
        let expect = (4.0 * 0.1f64.powi(2) / 9.0).sqrt();
        assert!((s.rpe_trans_rmse_all - expect).abs() < 1e-12, "{s:?}");
        assert!(!s.failed);
        // Half the frames tracked or fewer: a failure whatever the RMSE.
        let mut half = run.clone();
        for i in 0..5 {
            half.states[i] = NotInitialized;
            half.poses[i] = None;
        }
        assert!(score(&gt, &half, 0.0).failed);
        // A judge that said nothing of the last frames did not track them.
        let mut short = run.clone();
        short.states.truncate(6);
        short.poses.truncate(6);
        let s = score(&gt, &short, 0.0);
        assert_eq!((s.frames, s.tracked), (10, 5));
    }

    #[test]
    fn one_scale_per_map_not_per_window() {
        // A trajectory whose scale drifts within one map: one factor cannot fit both halves.
        let gt = walk(20, 0.1);
        let mut z = 0.0;
        let poses: Vec<Option<Isometry3<f64>>> = (0..20)
            .map(|i| {
                let p = Isometry3::translation(0.0, 0.0, z);
                z += if i < 10 { 0.1 } else { 0.2 };
                Some(p)
            })
            .collect();
        let run = TrackRun { states: vec![State::Ok; 20], poses, load_s: 0.0, track_s: 0.0 };
        let s = score(&gt, &run, 0.0);
        assert!(s.rpe_trans_rmse.unwrap() > 0.02, "{s:?}");
    }

    #[test]
    fn the_judges_json_is_checked() {
        let p = Path::new("run.json");
        let ok = br#"{"frames":[{"t":1.0,"state":"OK","pose_valid":true,"pose_wc":[1,0,0,0.5, 0,1,0,0, 0,0,1,0, 0,0,0,1],"points":5},
                               {"t":2.0,"state":"LOST","pose_valid":false,"pose_wc":null,"points":0}],"load_s":1,"track_s":2,"period_ms":0}"#;
        let r = TrackRun::parse(ok, p).unwrap();
        assert_eq!(r.states, vec![State::Ok, State::Lost]);
        assert_eq!(r.poses[0].unwrap().translation.vector, Vector3::new(0.5, 0.0, 0.0));
        let bad_state = String::from_utf8_lossy(ok).replace("\"LOST\"", "\"DANCING\"");
        assert!(format!("{:#}", TrackRun::parse(bad_state.as_bytes(), p).unwrap_err())
            .contains("frame 1: unknown tracking state `DANCING`"));
        let sheared = String::from_utf8_lossy(ok).replace("[1,0,0,0.5", "[2,0,0,0.5");
        assert!(
            format!("{:#}", TrackRun::parse(sheared.as_bytes(), p).unwrap_err()).contains("frame 0: pose is not rigid")
        );
        assert!(TrackRun::parse(b"{\"frames\": 3}", p).is_err());
    }

    #[test]
    fn the_median_repeat_puts_failures_last() {
        let mk = |r: Option<f64>, failed: bool| Score {
            rpe_trans_rmse: r,
            rpe_trans_rmse_all: r.unwrap_or(f64::INFINITY),
            failed,
            ..Score::crash(10, String::new(), 0.0)
        };
        let s = [mk(Some(0.3), false), mk(None, true), mk(Some(0.1), false)];
        assert_eq!(median(&s).unwrap().rpe_trans_rmse, Some(0.3));
        let s = [mk(None, true), mk(None, true), mk(Some(0.1), false)];
        assert!(median(&s).unwrap().failed);
    }

    /// The nice value of a process, read from /proc (field 19 of `stat`, after the command name).
    fn nice_of(stat: &str) -> i64 {
        let after = &stat[stat.rfind(')').expect("stat has a command name") + 2..];
        after.split_whitespace().nth(16).and_then(|v| v.parse().ok()).expect("stat has a nice field")
    }

    /// What the table relies on: lowering one thread's priority leaves the others alone, a
    /// child started from a lowered thread inherits it (why ORB-SLAM3's runs are started by a
    /// thread of their own), and one started elsewhere does not.
    #[test]
    fn a_lowered_worker_leaves_the_judges_children_at_our_priority() {
        let ours = nice_of(&std::fs::read_to_string("/proc/thread-self/stat").unwrap());
        let child_nice = || {
            let out = Command::new("cat").arg("/proc/self/stat").output().unwrap();
            nice_of(&String::from_utf8(out.stdout).unwrap())
        };
        let (tx, rx) = mpsc::channel();
        let spawner = std::thread::spawn(move || {
            for () in rx {
                assert_eq!(child_nice(), ours, "a child of an untouched thread keeps our priority");
            }
        });
        std::thread::spawn(move || {
            lower_this_threads_priority();
            let me = nice_of(&std::fs::read_to_string("/proc/thread-self/stat").unwrap());
            assert_eq!(me, 19, "the worker is at the lowest priority");
            assert_eq!(child_nice(), 19, "its own children inherit it");
            tx.send(()).unwrap();
        })
        .join()
        .unwrap();
        spawner.join().unwrap();
        assert_eq!(nice_of(&std::fs::read_to_string("/proc/thread-self/stat").unwrap()), ours);
    }
}
