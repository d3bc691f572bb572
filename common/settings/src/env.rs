//! The environment's settings: episode length, the state stack, exposure bounds, the initial
//! exposure's spread, augmentation, the reward and the difficulty schedule (`sim::env` runs
//! them).

use crate::reward::RewardConfig;
use imaging::ExposureBounds;
use serde::{Deserialize, Serialize};

/// Which augmentations training draws per episode (evaluation uses none).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Augment {
    pub hflip: bool,
    pub vflip: bool,
    pub reverse: bool,
    /// Playback speeds to draw from, in brackets per step (the paper: 1, 2, 3).
    pub speeds: Vec<usize>,
}

impl Augment {
    pub fn paper() -> Self {
        Augment { hflip: true, vflip: true, reverse: true, speeds: vec![1, 2, 3] }
    }
    pub fn none() -> Self {
        Augment { hflip: false, vflip: false, reverse: false, speeds: vec![1] }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Steps per episode (the paper: 500).
    pub episode_len: usize,
    /// Frames in the state stack (4) and their side in pixels (84).
    pub frame_stack: usize,
    pub state_size: usize,
    pub bounds: ExposureBounds,
    /// Initial exposure: the bracket's reference times 2^u, u uniform in [-spread, spread] EV
    /// (log-uniform; the reference's uniform factor in [-1, 1) clamps half its starts to 50).
    pub init_spread_ev: f64,
    pub augment: Augment,
    pub reward: RewardConfig,
    /// Easy episodes first (off by default: the paper draws every episode at full difficulty).
    pub schedule: Schedule,
}

/// A difficulty schedule for training: an environment's first episodes are drawn easy (the
/// slowest playback speed only, initial exposures close to the reference) and difficulty rises
/// linearly to the full draw (`augment.speeds`, `init_spread_ev`) over `ramp_episodes` of that
/// environment's episodes. Difficulty `d` in [0, 1] allows the speeds up to
/// `min + d * (max - min)` and an initial spread of `start_spread_ev + d * (init_spread_ev -
/// start_spread_ev)`. Counted per environment, so it repeats for a seed whatever the cluster.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Schedule {
    /// Episodes over which difficulty rises from 0 to 1; 0 turns the schedule off.
    pub ramp_episodes: usize,
    /// Initial-exposure spread at difficulty 0, in EV.
    pub start_spread_ev: f64,
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule { ramp_episodes: 0, start_spread_ev: 0.5 }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            episode_len: 500,
            frame_stack: 4,
            state_size: 84,
            bounds: ExposureBounds::default(),
            init_spread_ev: 3.0,
            augment: Augment::paper(),
            reward: RewardConfig::default(),
            schedule: Schedule::default(),
        }
    }
}
