//! Hyper-parameters of training: the SAC update, the replay memory, the single-process and
//! distributed trainers. Plain data (no tch), so a config file is checked by every node, the
//! camera node's lean build included. Defaults are the paper's.

use crate::env::EnvConfig;
use crate::net::NetConfig;
use imaging::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Arithmetic of forward and backward passes. Master weights and optimiser state stay float32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[value(alias = "float32")]
    F32,
    /// Weights and activations cast to bfloat16 for the convolutions and matrix products (what
    /// PyTorch's CPU autocast does); losses in float32.
    #[value(alias = "bfloat16")]
    Bf16,
    /// What this machine runs fast (`agent::cpu::resolve`): bfloat16 on a CPU with bfloat16
    /// units (AVX512-BF16, AMX), float32 elsewhere (emulated bfloat16 is over ten times slower)
    /// and on CUDA. The default.
    Auto,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "float32",
            Precision::Bf16 => "bfloat16",
            Precision::Auto => "auto",
        }
    }
}

/// SAC hyper-parameters; defaults are the paper's.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    pub net: NetConfig,
    /// Adam learning rate of actor and critics.
    pub lr: f64,
    /// Adam learning rate of log alpha.
    pub alpha_lr: f64,
    pub log_alpha_init: f64,
    /// Target entropy of the adaptive temperature (minus the action dimension).
    pub target_entropy: f64,
    /// Discount per step.
    pub gamma: f64,
    /// Soft target update rate per update.
    pub tau: f64,
    /// Transitions per update.
    pub batch: usize,
    pub precision: Precision,
    /// Intra-op threads for libtorch on CPU.
    pub threads: usize,
    /// Use CUDA when available.
    pub cuda: bool,
    /// Seeds initial weights and the policy noise.
    pub seed: u64,
    /// A policy the actor starts from and is pulled toward (none: the paper's pure SAC).
    pub prior: PriorConfig,
}

/// Warm start from a policy file (`[train.sac.prior]`): the actor starts as that policy, the
/// critic learns it first, and the actor loss carries a behaviour-cloning term that pulls
/// `tanh(mean)` toward the prior's action, scaled by the batch's mean |Q| (so `bc_weight` is
/// free of the reward's scale) and annealed to zero.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorConfig {
    /// The policy file (relative: to the launch file). The network must be the configured one.
    pub actor: Option<PathBuf>,
    /// Updates at the start that move the critics alone (the actor and temperature held).
    pub critic_updates: u64,
    /// Weight of the behaviour-cloning term when the actor starts moving.
    pub bc_weight: f64,
    /// Updates over which that weight falls linearly to zero after `critic_updates` (0: it
    /// never falls).
    pub bc_updates: u64,
    /// The starting policy's log standard deviation (its log-std layer set to this constant),
    /// so exploration begins near the prior rather than with its untrained spread; none: kept.
    pub log_std: Option<f64>,
}

impl PriorConfig {
    /// The behaviour-cloning weight at update `u`.
    pub fn bc_weight_at(&self, u: u64) -> f64 {
        if self.actor.is_none() || u < self.critic_updates {
            return 0.0;
        }
        if self.bc_updates == 0 {
            return self.bc_weight;
        }
        let t = (u - self.critic_updates) as f64 / self.bc_updates as f64;
        self.bc_weight * (1.0 - t).max(0.0)
    }

    /// Whether update `u` moves the critics alone.
    pub fn critic_only(&self, u: u64) -> bool {
        self.actor.is_some() && u < self.critic_updates
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            net: NetConfig::default(),
            lr: 1e-4,
            alpha_lr: 1e-4,
            log_alpha_init: -1.0,
            target_entropy: -1.0,
            gamma: 0.99,
            tau: 0.005,
            batch: 256,
            precision: Precision::Auto,
            threads: 2,
            cuda: true,
            seed: 0,
            prior: PriorConfig::default(),
        }
    }
}

/// How replay frames are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Quant {
    U8,
    U16,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Transitions kept (the paper: 50 000).
    pub capacity: usize,
    /// Frame side, pixels, and frames per stack.
    pub side: usize,
    pub frames: usize,
    pub quant: Quant,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig { capacity: 50_000, side: 84, frames: 4, quant: Quant::U8 }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub env: EnvConfig,
    pub sac: SacConfig,
    pub replay: ReplayConfig,
    /// Samples per inserted transition (the paper: 256 per 50).
    pub samples_per_insert: f64,
    /// Random-action transitions before the first update (the paper: 5 000).
    pub warmup: u64,
    /// Stop after this many updates.
    pub updates: u64,
    /// Checkpoint every this many updates (0: only at the end).
    pub checkpoint_every: u64,
    /// Save the replay contents with checkpoints.
    pub checkpoint_replay: bool,
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            env: EnvConfig::default(),
            sac: SacConfig::default(),
            replay: ReplayConfig::default(),
            samples_per_insert: 256.0 / 50.0,
            warmup: 5_000,
            updates: 10_000,
            checkpoint_every: 0,
            checkpoint_replay: false,
            seed: 0,
        }
    }
}

/// Most transitions a replay memory may hold (about 72 GB of 84x84 frames).
pub const MAX_REPLAY: usize = 10_000_000;
/// Largest minibatch.
pub const MAX_BATCH: usize = 65_536;

impl TrainConfig {
    /// Makes the parts agree: the environment renders what the network takes.
    pub fn validate(&self) -> Result<()> {
        let n = &self.sac.net;
        if self.env.state_size != n.input || self.env.frame_stack != n.frames {
            return Err(Error::invalid(
                "train",
                format!(
                    "the environment renders {} frames of {}x{}, the network takes {} of {}x{}",
                    self.env.frame_stack, self.env.state_size, self.env.state_size, n.frames, n.input, n.input
                ),
            ));
        }
        if self.replay.side != n.input || self.replay.frames != n.frames {
            return Err(Error::invalid("train", "replay frame size and stack must match the network"));
        }
        if !(self.samples_per_insert.is_finite() && self.samples_per_insert > 0.0 && self.samples_per_insert <= 1e6) {
            return Err(Error::invalid(
                "samples_per_insert",
                format!("{}: must be in (0, 1e6]", self.samples_per_insert),
            ));
        }
        if self.replay.capacity == 0 || self.replay.capacity > MAX_REPLAY {
            return Err(Error::invalid(
                "train.replay.capacity",
                format!("{}: must be between 1 and {MAX_REPLAY}", self.replay.capacity),
            ));
        }
        let c = &self.sac;
        let within = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(Error::invalid(name, format!("{v}: must be in [{lo}, {hi}]")))
            }
        };
        within("train.sac.lr", c.lr, 1e-12, 1.0)?;
        within("train.sac.alpha_lr", c.alpha_lr, 0.0, 1.0)?;
        within("train.sac.log_alpha_init", c.log_alpha_init, -50.0, 50.0)?;
        within("train.sac.target_entropy", c.target_entropy, -1e3, 1e3)?;
        within("train.sac.gamma", c.gamma, 0.0, 1.0)?;
        within("train.sac.tau", c.tau, 1e-9, 1.0)?;
        within("train.sac.batch", c.batch as f64, 1.0, MAX_BATCH as f64)?;
        within("train.sac.threads", c.threads as f64, 1.0, 1024.0)?;
        within("train.sac.prior.bc_weight", c.prior.bc_weight, 0.0, 1e3)?;
        if let Some(v) = c.prior.log_std {
            within("train.sac.prior.log_std", v, -20.0, 2.0)?;
        }
        if c.prior.actor.is_none() && c.prior != PriorConfig::default() {
            return Err(Error::invalid(
                "train.sac.prior",
                "settings without `actor`: name the policy file to start from",
            ));
        }
        n.validate()
    }
}
