//! The distributed trainer's configuration: one TOML file (a "launch file") describes the bus,
//! the training, the learner and the actors. Every node reads the same file and takes its part;
//! `expo train --launch` reads it to know what to start. Every section and field is optional
//! (defaults are the paper's settings); unknown fields are errors naming the field.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use settings::train::TrainConfig;
use std::path::{Path, PathBuf};
use wire::keys;

pub use bus::{BusConfig, BusMode};

/// The longest duration a launch file may give, seconds (a week).
pub const MAX_SECONDS: f64 = 7.0 * 24.0 * 3600.0;
/// The frame-rate range a camera may be given, frames per second.
pub const FPS_RANGE: (f64, f64) = (0.01, 10_000.0);

/// A duration in seconds that `Duration::from_secs_f64` takes: finite, at least `min`, at most
/// `MAX_SECONDS`.
pub fn check_seconds(name: &str, v: f64, min: f64) -> Result<()> {
    if v.is_finite() && v >= min && v <= MAX_SECONDS {
        Ok(())
    } else {
        Err(Error::invalid(name, format!("{v} s: must be between {min} and {MAX_SECONDS} s")))
    }
}

/// A frame rate within `FPS_RANGE`.
pub fn check_fps(name: &str, v: f64) -> Result<()> {
    if v.is_finite() && (FPS_RANGE.0..=FPS_RANGE.1).contains(&v) {
        Ok(())
    } else {
        Err(Error::invalid(name, format!("{v}: must be between {} and {} frames/s", FPS_RANGE.0, FPS_RANGE.1)))
    }
}

/// What the launcher does when a node exits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    Never,
    /// Restart after a non-zero exit or a signal.
    OnFailure,
    Always,
}

/// What an actor does when its outbox is full (the learner is slow, or away).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backpressure {
    /// Stop stepping until there is room (nothing is lost; the actor's time blocked is counted).
    Block,
    /// Drop the oldest batch to make room (counted as dropped transitions).
    DropOldest,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// Broadcast weights every this many updates.
    pub publish_every: u64,
    /// Drop transitions whose acting policy is more than this many versions behind (0: keep all).
    pub max_lag: u64,
    /// Transitions the learner takes ahead of its updates before it stops taking more (so the
    /// samples-per-insert ratio holds and actors wait, by their backpressure policy).
    pub insert_slack: u64,
    /// Decoded batches waiting for the learner, at most.
    pub queue: usize,
    /// Checkpoint at least this often (seconds; also every `train.checkpoint_every` updates,
    /// and on SIGINT/SIGTERM).
    pub checkpoint_every_s: f64,
    pub metrics_every_s: f64,
    pub restart: Restart,
    /// The ed25519 secret key (PKCS#8 PEM, `expo keys generate`) the learner signs its weights
    /// with; none: unsigned weights (which only receivers trusting no key take).
    pub signing_key: Option<PathBuf>,
    /// How weights travel: `f32` as trained, or `q16` (the fully connected matrices as 16-bit
    /// rows with a scale each: 4.1 MB instead of 7.8 for the paper's actor; the actions then
    /// differ from float32's by `weights_q16_max_action_deviation` of `expo bench`, about
    /// 1e-5). Receivers take either.
    pub weights_wire: policy::weights::WireForm,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            publish_every: 10,
            max_lag: 0,
            insert_slack: 64,
            queue: 16,
            checkpoint_every_s: 300.0,
            metrics_every_s: 1.0,
            restart: Restart::OnFailure,
            signing_key: None,
            weights_wire: policy::weights::WireForm::F32,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorsConfig {
    /// Actor processes the launcher starts.
    pub count: usize,
    /// Environments per actor (stepped in turn, acted on in one batch).
    pub envs: usize,
    /// Training sequences (the paper's layout); episodes pick one at random.
    pub seq: Vec<PathBuf>,
    /// Transitions per message.
    pub batch: usize,
    /// Messages held while the learner is slow or away.
    pub outbox: usize,
    /// With `block`: steps sent but not yet taken in by the learner (it says so on
    /// `<prefix>/credit`) before the actor waits. Small keeps the policy lag small.
    pub in_flight: u64,
    pub backpressure: Backpressure,
    /// libtorch threads per actor.
    pub threads: usize,
    /// Seconds to wait for the learner's current weights at start.
    pub weights_timeout_s: f64,
    pub metrics_every_s: f64,
    pub restart: Restart,
    /// Take in, while running, the sequences a dataset store (`expo dataset serve`) announces
    /// (robots' bursts), fetched over the bus; needs `trust_store`.
    pub follow_dataset: bool,
    /// The dataset store's public key (`expo keys generate --name store`): only entries it
    /// signed are taken, and every fetched file is checked against the manifest they name.
    /// Setting it turns `follow_dataset` on.
    pub trust_store: Option<PathBuf>,
    /// The share of episodes played on those sequences once there are any (0 to 1); the rest
    /// play on `seq`.
    pub new_data_share: f64,
    /// Where fetched sequences are kept, each actor in its folder `<actor>` under it (default:
    /// the system's temp dir, `expo-dataset/<prefix>`).
    pub dataset_cache: Option<PathBuf>,
}

impl Default for ActorsConfig {
    fn default() -> Self {
        ActorsConfig {
            count: 2,
            envs: 2,
            seq: Vec::new(),
            batch: 32,
            outbox: 8,
            in_flight: 64,
            backpressure: Backpressure::Block,
            threads: 1,
            weights_timeout_s: 2.0,
            metrics_every_s: 1.0,
            restart: Restart::Always,
            follow_dataset: false,
            trust_store: None,
            new_data_share: 0.5,
            dataset_cache: None,
        }
    }
}

/// An optional camera node the launcher starts beside the learner (on the simulated camera, say).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// `aravis`, `aravis:ID` or `sim:SEQ_DIR`; empty: no camera node.
    pub camera: String,
    /// What camera_node's --controller takes (`imaging::registry::REGISTRY`, a policy file, or
    /// `topic`, which follows the learner).
    pub controller: String,
    pub fps: f64,
    pub restart: Restart,
    /// camera_node's `--collect` (`burst:K,every:T`, `burst:K,on-change`; empty: none): the
    /// launcher then runs a dataset store beside the learner (OUT/dataset), makes the robot's
    /// key pair (OUT/keys/camera.key) and starts the camera with a spool (OUT/spool) uploading
    /// to it: the whole loop on one machine.
    pub collect: String,
    /// The camera's `--upload-kbps` and `--spool-mb` with `collect`.
    pub upload_kbps: f64,
    pub spool_mb: u64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            camera: String::new(),
            controller: "topic".into(),
            fps: 30.0,
            restart: Restart::OnFailure,
            collect: String::new(),
            upload_kbps: 5000.0,
            spool_mb: 2048,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClusterConfig {
    pub bus: BusConfig,
    pub train: TrainConfig,
    pub learner: LearnerConfig,
    pub actors: ActorsConfig,
    pub camera: CameraConfig,
    /// Restarts per node before the launcher gives up on it.
    pub max_restarts: u32,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            bus: BusConfig::default(),
            train: TrainConfig::default(),
            learner: LearnerConfig::default(),
            actors: ActorsConfig::default(),
            camera: CameraConfig::default(),
            max_restarts: 5,
        }
    }
}

impl ClusterConfig {
    /// Reads and checks a launch file; errors name the file and the field.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
        Self::parse(&text, path)
    }

    /// `read` of text already in memory; `path` names it in errors and anchors relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut c: ClusterConfig = toml::from_str(text).map_err(|e| Error::Field {
            path: path.to_path_buf(),
            field: "launch file".into(),
            msg: e.to_string().trim_end().to_string(),
        })?;
        // Relative sequence paths are relative to the launch file.
        // Made absolute, so a node started in another folder (the launcher runs each in its
        // own) and the run's kept copy name the same files.
        let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let base_abs = std::path::absolute(parent).unwrap_or_else(|_| parent.to_path_buf());
        let base = base_abs.as_path();
        for s in &mut c.actors.seq {
            if s.is_relative() && !s.exists() {
                *s = base.join(&*s);
            }
        }
        if let Some(d) = c.actors.dataset_cache.as_mut().filter(|d| d.is_relative()) {
            *d = base.join(&*d);
        }
        // So are key files and the policy a warm start begins from.
        for k in c.bus.trust.iter_mut().chain(c.learner.signing_key.as_mut()).chain(c.train.sac.prior.actor.as_mut()) {
            if k.is_relative() {
                *k = base.join(&*k);
            }
        }
        if let Some(dir) = c.camera.camera.strip_prefix("sim:") {
            let d = Path::new(dir);
            if d.is_relative() && !d.exists() {
                c.camera.camera = format!("sim:{}", base.join(d).display());
            }
        }
        c.check().map_err(|e| e.in_file(path))?;
        Ok(c)
    }

    /// What a node runs with: the launch file (or the defaults), then its command-line
    /// endpoints, which replace the file's.
    pub fn for_node(
        file: Option<&Path>,
        connect: &[String],
        listen: &[String],
        zenoh_config: Option<&Path>,
    ) -> Result<Self> {
        let mut c = match file {
            Some(p) => Self::read(p)?,
            None => {
                let mut c = ClusterConfig::default();
                c.check()?;
                c
            }
        };
        if !connect.is_empty() {
            c.bus.connect = connect.to_vec();
        }
        if c.bus.mode == BusMode::Client && c.bus.connect.is_empty() && c.bus.zenoh_config.is_none() {
            return Err(Error::invalid(
                "bus.mode",
                "client mode needs a router to connect to (bus.connect or --connect)",
            ));
        }
        if !listen.is_empty() {
            c.bus.listen = listen.to_vec();
        }
        if let Some(z) = zenoh_config {
            c.bus.zenoh_config = Some(z.to_path_buf());
        }
        Ok(c)
    }

    /// Makes the parts agree (environment renders what the network takes) and checks ranges.
    pub fn check(&mut self) -> Result<()> {
        let t = &mut self.train;
        t.env.state_size = t.sac.net.input;
        t.env.frame_stack = t.sac.net.frames;
        t.replay.side = t.sac.net.input;
        t.replay.frames = t.sac.net.frames;
        t.validate().map_err(|e| Error::invalid("train", e.to_string()))?;
        keys::check_prefix(&self.bus.prefix).map_err(|m| Error::invalid("bus.prefix", m))?;
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(Error::invalid(name, format!("{v}: must be positive")))
            }
        };
        pos("learner.publish_every", self.learner.publish_every as f64)?;
        pos("learner.queue", self.learner.queue as f64)?;
        check_seconds("learner.checkpoint_every_s", self.learner.checkpoint_every_s, 0.001)?;
        check_seconds("learner.metrics_every_s", self.learner.metrics_every_s, 0.001)?;
        pos("actors.envs", self.actors.envs as f64)?;
        pos("actors.batch", self.actors.batch as f64)?;
        pos("actors.outbox", self.actors.outbox as f64)?;
        pos("actors.in_flight", self.actors.in_flight as f64)?;
        pos("actors.threads", self.actors.threads as f64)?;
        check_seconds("actors.metrics_every_s", self.actors.metrics_every_s, 0.001)?;
        if !self.camera.camera.is_empty() {
            check_fps("camera.fps", self.camera.fps)?;
            self.camera
                .controller
                .parse::<imaging::registry::ControllerSpec>()
                .map_err(|e| Error::invalid("camera.controller", e.to_string()))?;
        }
        check_seconds("actors.weights_timeout_s", self.actors.weights_timeout_s, 0.0)?;
        let share = self.actors.new_data_share;
        if !(0.0..=1.0).contains(&share) {
            return Err(Error::invalid("actors.new_data_share", format!("{share}: a share from 0 to 1")));
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the configuration serialises")
    }
}
