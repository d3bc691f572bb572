//! A single-process trainer: environments and learner in one loop, for tests and quick
//! experiments. The distributed trainer runs the same pieces across processes.
//!
//! Each iteration steps one environment (random actions until the warm-up is inserted, then the
//! stochastic policy), stores the transition, and runs as many updates as the samples-per-insert
//! limiter allows.

use crate::checkpoint;
use crate::replay::{Cursor, Limiter, ReplayBuffer};
use crate::sac::{Sac, SacConfig, UpdateStats};
use imaging::{Error, Result};
use policy::PolicyWeights;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
pub use settings::train::TrainConfig;
use sim::env::{Env, SequenceData};
use std::path::Path;
use std::sync::Arc;

/// One finished episode.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeLog {
    pub episode: u64,
    /// Environment steps taken so far (all episodes).
    pub steps: u64,
    pub updates: u64,
    pub length: u64,
    pub ret: f64,
    /// Mean of the frames' mean intensity over the episode.
    pub mean_intensity: f64,
}

/// Counters a resumed run continues from.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Counters {
    steps: u64,
    episodes: u64,
    rng: Option<ChaCha8Rng>,
    limiter: Option<Limiter>,
    env_index: usize,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub sac: Sac,
    pub replay: ReplayBuffer,
    pub limiter: Limiter,
    envs: Vec<Env>,
    current: usize,
    cursor: Option<Cursor>,
    rng: ChaCha8Rng,
    ret: f64,
    len: u64,
    intensity: f64,
    pub steps: u64,
    pub episodes: u64,
    pub episode_log: Vec<EpisodeLog>,
    pub update_log: Vec<(u64, UpdateStats)>,
}

impl Trainer {
    pub fn new(data: &[Arc<SequenceData>], cfg: TrainConfig) -> Result<Self> {
        cfg.validate()?;
        if data.is_empty() {
            return Err(Error::invalid("train", "no training sequence"));
        }
        let envs = data
            .iter()
            .enumerate()
            .map(|(i, d)| Env::new(d.clone(), cfg.env.clone(), cfg.seed.wrapping_add(1 + i as u64)))
            .collect::<Result<Vec<_>>>()?;
        let sac = Sac::new(SacConfig { seed: cfg.seed, ..cfg.sac.clone() })?;
        let replay = ReplayBuffer::new(cfg.replay.clone())?;
        let limiter = Limiter { ratio: cfg.samples_per_insert, warmup: cfg.warmup, batch: cfg.sac.batch, sampled: 0 };
        Ok(Trainer {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed),
            cfg,
            sac,
            replay,
            limiter,
            envs,
            current: 0,
            cursor: None,
            ret: 0.0,
            len: 0,
            intensity: 0.0,
            steps: 0,
            episodes: 0,
            episode_log: Vec::new(),
            update_log: Vec::new(),
        })
    }

    /// The current actor as versioned weights (the version is the update count).
    pub fn weights(&self) -> PolicyWeights {
        crate::policy_weights(&self.sac.cfg.net, &self.sac.actor, self.sac.updates)
    }

    fn begin_episode(&mut self) -> Result<()> {
        self.current = self.rng.gen_range(0..self.envs.len());
        let env = &mut self.envs[self.current];
        env.reset()?;
        let n = env.config().state_size * env.config().state_size;
        let newest = &env.state()[env.state().len() - n..];
        self.cursor = Some(self.replay.start_episode(newest)?);
        self.ret = 0.0;
        self.len = 0;
        self.intensity = 0.0;
        Ok(())
    }

    /// One environment step and the updates it allows; returns the updates' statistics.
    pub fn step(&mut self) -> Result<Vec<UpdateStats>> {
        if self.cursor.is_none() {
            self.begin_episode()?;
        }
        let warm = self.replay.inserted() < self.cfg.warmup;
        let action = if warm {
            self.rng.gen_range(-1.0f32..1.0)
        } else {
            let env = &self.envs[self.current];
            self.sac.act(env.state(), 1, Some(&mut self.rng))?[0]
        };
        let env = &mut self.envs[self.current];
        let r = env.step(action as f64)?;
        let n = env.config().state_size * env.config().state_size;
        let newest = &env.state()[env.state().len() - n..];
        let cursor = self.cursor.as_mut().expect("episode started above");
        self.replay.push(cursor, newest, action, r.reward as f32, r.done)?;
        self.steps += 1;
        self.len += 1;
        self.ret += r.reward;
        self.intensity += r.info.mean;
        if r.done {
            self.episodes += 1;
            self.episode_log.push(EpisodeLog {
                episode: self.episodes,
                steps: self.steps,
                updates: self.sac.updates,
                length: self.len,
                ret: self.ret,
                mean_intensity: self.intensity / self.len.max(1) as f64,
            });
            self.cursor = None;
        }
        let mut stats = Vec::new();
        while self.sac.updates < self.cfg.updates && self.limiter.can_update(self.replay.inserted()) {
            let batch = self.replay.sample(self.cfg.sac.batch, &mut self.rng, self.sac.device)?;
            let s = self.sac.update(&batch)?;
            self.limiter.record_update();
            self.update_log.push((self.sac.updates, s));
            stats.push(s);
        }
        Ok(stats)
    }

    pub fn done(&self) -> bool {
        self.sac.updates >= self.cfg.updates
    }

    /// Trains until the update budget is spent; `progress` sees the trainer after every step
    /// that ran an update or finished an episode.
    pub fn run(&mut self, checkpoints: Option<&Path>, progress: &mut dyn FnMut(&Trainer)) -> Result<()> {
        while !self.done() {
            let before = self.episodes;
            let stats = self.step()?;
            if !stats.is_empty() || self.episodes != before {
                progress(self);
            }
            if let (Some(dir), false) = (checkpoints, stats.is_empty()) {
                if self.cfg.checkpoint_every > 0 && self.sac.updates.is_multiple_of(self.cfg.checkpoint_every) {
                    self.checkpoint(dir)?;
                }
            }
        }
        if let Some(dir) = checkpoints {
            self.checkpoint(dir)?;
        }
        Ok(())
    }

    /// Saves the learner and the loop's counters (and the replay, if configured).
    pub fn checkpoint(&self, dir: &Path) -> Result<std::path::PathBuf> {
        let counters = Counters {
            steps: self.steps,
            episodes: self.episodes,
            rng: Some(self.rng.clone()),
            limiter: Some(self.limiter.clone()),
            env_index: self.current,
        };
        let trainer = serde_json::json!({ "counters": counters, "config": self.cfg });
        checkpoint::save(dir, &self.sac, self.sac.updates, &trainer, self.cfg.checkpoint_replay.then_some(&self.replay))
    }

    /// Restores the learner, counters and (when saved) the replay from the newest checkpoint in
    /// `dir`; the episode in progress at the checkpoint starts afresh. Returns false when there
    /// is none. On error the trainer is left as it was.
    pub fn resume(&mut self, dir: &Path) -> Result<bool> {
        let Some(ck) = checkpoint::load_latest(dir)? else { return Ok(false) };
        if ck.sac.cfg.net != self.cfg.sac.net {
            return Err(Error::Weights {
                origin: ck.dir.display().to_string(),
                msg: format!(
                    "checkpoint network {:?} differs from the configured {:?}",
                    ck.sac.cfg.net, self.cfg.sac.net
                ),
            });
        }
        let counters: Counters = serde_json::from_value(ck.trainer.get("counters").cloned().unwrap_or_default())
            .map_err(|e| Error::Weights { origin: ck.dir.display().to_string(), msg: format!("trainer state: {e}") })?;
        let mut sac = ck.sac;
        sac.attach_prior(self.cfg.sac.prior.clone(), false)?;
        self.sac = sac;
        let replay_restored = ck.replay.is_some();
        if let Some(r) = ck.replay {
            self.replay = r;
        }
        self.steps = counters.steps;
        self.episodes = counters.episodes;
        if let Some(rng) = counters.rng {
            self.rng = rng;
        }
        match counters.limiter {
            // Without its replay contents the buffer fills again from a fresh warm-up.
            Some(l) if replay_restored => self.limiter = l,
            _ => self.limiter.sampled = 0,
        }
        self.current = counters.env_index.min(self.envs.len() - 1);
        self.cursor = None;
        Ok(true)
    }
}
