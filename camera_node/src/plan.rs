//! A run of the camera node, typed: where frames come from ([`SourcePlan`]), what a frame does
//! ([`StagePlan`]), what is collected for the learner ([`CollectPlan`]) and where the records
//! go ([`SinkPlan`]). Made once from the command line (`Args::plan`), checked there; the frame
//! loop (`run_on`) reads it and nothing else. A new camera output is one sink and one
//! `SinkPlan` field; a new way for a frame to be claimed is one stage and one field here.

use crate::collect::CollectSpec;
use crate::source::{CameraOpts, CameraSpec};
use crate::weights::InferenceMode;
use imaging::registry::ControllerSpec;
use std::path::PathBuf;

pub use crate::sinks::SinkPlan;

/// Everything a run does.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The node's name on the bus (`--name`, `camera` by default).
    pub name: String,
    pub source: SourcePlan,
    pub stage: StagePlan,
    /// `--spool`: bursts into a spool and its upload (none: nothing collected).
    pub collect: Option<CollectPlan>,
    pub sinks: SinkPlan,
    /// Frames the loop runs for (a capture's brackets counted as their five frames); none:
    /// until stopped.
    pub frames: Option<u64>,
}

/// The camera and how its settings are bounded.
#[derive(Clone, Debug)]
pub struct SourcePlan {
    pub camera: CameraSpec,
    pub opts: CameraOpts,
    /// Frames from a command to the first frame taken with it (none: measured at start-up).
    pub command_latency: Option<u64>,
    /// The allocation's longest exposure and highest gain (none: 20 ms and 24 dB, or the
    /// camera's limit).
    pub max_exposure_us: Option<f64>,
    pub max_gain_db: Option<f64>,
}

/// What a frame does to the exposure.
#[derive(Clone, Debug)]
pub enum StagePlan {
    /// `--bracket`: the paper's five exposures in turn, for a dataset; no controller.
    Capture,
    /// Exposure control by `controller`, a policy's action computed by `inference`.
    Control {
        controller: ControllerSpec,
        inference: InferenceMode,
        /// `--controller topic`: how the weights topic is followed.
        weights: Option<WeightsPlan>,
    },
}

/// How the weights topic is followed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WeightsPlan {
    /// `--weights-pull`: a piece at a time instead of the broadcast.
    pub pull: bool,
    /// `--insecure-accept-any-weights`: unsigned weights from anyone taken.
    pub insecure_accept_any: bool,
}

/// Data collection for the learner.
#[derive(Clone, Debug)]
pub struct CollectPlan {
    /// The spool's folder and its limit in bytes.
    pub spool: PathBuf,
    pub spool_bytes: u64,
    /// `--collect`: bursts of brackets, each with the camera's response curve beside it.
    pub bursts: Option<BurstPlan>,
    /// `--robot-key`: the spool uploaded to the dataset store.
    pub upload: Option<UploadPlan>,
}

/// When bursts are taken, and the response curve written beside each.
#[derive(Clone, Debug)]
pub struct BurstPlan {
    pub spec: CollectSpec,
    pub response: PathBuf,
}

/// The upload: this robot's secret key, the store's public key, the pace and the end's wait.
#[derive(Clone, Debug)]
pub struct UploadPlan {
    pub key: PathBuf,
    pub store_key: PathBuf,
    pub kbps: f64,
    pub wait_s: f64,
}

impl StagePlan {
    /// The controller named (none while capturing).
    pub fn controller(&self) -> Option<&ControllerSpec> {
        match self {
            StagePlan::Capture => None,
            StagePlan::Control { controller, .. } => Some(controller),
        }
    }

    /// How the weights topic is followed, if it is.
    pub fn weights(&self) -> Option<WeightsPlan> {
        match self {
            StagePlan::Capture => None,
            StagePlan::Control { weights, .. } => *weights,
        }
    }

    /// How policies are computed (`fast` while capturing: none is).
    pub fn inference(&self) -> InferenceMode {
        match self {
            StagePlan::Capture => InferenceMode::Fast,
            StagePlan::Control { inference, .. } => *inference,
        }
    }
}

impl std::fmt::Display for StagePlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StagePlan::Capture => write!(f, "bracket capture"),
            StagePlan::Control { controller, .. } => write!(f, "{controller}"),
        }
    }
}
