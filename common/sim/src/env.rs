//! The exposure-control environment (the paper's Sect. IV): a bracketed sequence replayed through
//! the photometric simulator, with per-episode motion augmentation.
//!
//! Semantics: `reset` renders the start frame at the initial exposure and fills the stack with
//! copies of it. Each `step(a)` sets `e' = clamp(e * 2^(2a))`, advances `speed` brackets (backward
//! when reversed), renders that frame at `e'`, pushes it on the stack, and scores it against the
//! previous frame. An episode ends after `episode_len` steps or when the next frame would leave
//! the sequence. Everything random (start, flips, reversal, speed, initial exposure) comes from
//! the environment's seeded RNG.

use crate::reward::{Reward, RewardInfo, RewardKind};
use imaging::image::Image;
pub use imaging::sequence::SequenceData;
use imaging::synth::{choose_seed, Renderer};
use imaging::{Error, Exposure, ExposureBounds, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
pub use settings::env::{Augment, EnvConfig, Schedule};
use std::sync::Arc;
use vision::geometry::{mirror, relative_ground_truth};

/// One episode's draw.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub start: usize,
    pub hflip: bool,
    pub vflip: bool,
    pub reverse: bool,
    pub speed: usize,
    pub initial: Exposure,
}

/// Outcome of one step.
#[derive(Clone, Copy, Debug)]
pub struct StepResult {
    pub reward: f64,
    pub done: bool,
    /// Bracket shown and the exposure it was rendered at.
    pub frame: usize,
    pub exposure: Exposure,
    pub info: RewardInfo,
}

pub struct Env {
    data: Arc<SequenceData>,
    cfg: EnvConfig,
    rng: ChaCha8Rng,
    renderer: Renderer,
    small: Image<f32>,
    state: Vec<f32>,
    episode: Episode,
    frame: usize,
    steps: usize,
    /// Episodes drawn so far (the difficulty schedule's clock).
    episodes: usize,
    exposure: Exposure,
    reward: Reward,
}

impl Env {
    pub fn new(data: Arc<SequenceData>, cfg: EnvConfig, seed: u64) -> Result<Self> {
        if data.len() < 2 {
            return Err(Error::Dataset {
                path: data.dir.clone(),
                msg: format!("{} bracket(s): an episode needs at least 2", data.len()),
            });
        }
        if cfg.frame_stack == 0 || cfg.state_size < 8 || cfg.episode_len == 0 {
            return Err(Error::invalid(
                "env",
                "frame_stack, state_size and episode_len must be positive (state_size >= 8)",
            ));
        }
        // Bounds and spread from a config file: checked here, or `clamp` and the RNG would panic.
        ExposureBounds::new(cfg.bounds.min, cfg.bounds.max)?;
        if !(cfg.init_spread_ev.is_finite() && cfg.init_spread_ev >= 0.0) {
            return Err(Error::invalid(
                "init_spread_ev",
                format!("{} must be a finite number of EV >= 0", cfg.init_spread_ev),
            ));
        }
        if cfg.augment.speeds.is_empty() || cfg.augment.speeds.contains(&0) {
            return Err(Error::invalid("augment.speeds", "need at least one speed, each >= 1"));
        }
        let s0 = cfg.schedule.start_spread_ev;
        if !(s0.is_finite() && s0 >= 0.0) {
            return Err(Error::invalid("schedule.start_spread_ev", format!("{s0} must be a finite number of EV >= 0")));
        }
        if cfg.reward.kind == RewardKind::Pose && data.poses.is_none() {
            return Err(Error::Dataset {
                path: data.dir.join("groundtruth.txt"),
                msg: "the pose reward needs ground-truth poses, and this sequence has none".into(),
            });
        }
        if cfg.reward.kind == RewardKind::Pose && data.intrinsics.is_none() {
            return Err(Error::Dataset {
                path: data.dir.join("camera.txt"),
                msg: "the pose reward needs camera intrinsics (camera.txt)".into(),
            });
        }
        // Checks the weights too (`RewardConfig::validate`), naming the field.
        let reward = Reward::new(cfg.reward.clone(), data.intrinsics)?;
        let n = cfg.state_size;
        let episode =
            Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: data.expo_ref[0] };
        Ok(Env {
            state: vec![0.0; cfg.frame_stack * n * n],
            small: Image::new(n, n),
            renderer: Renderer::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            exposure: episode.initial,
            episode,
            frame: 0,
            steps: 0,
            episodes: 0,
            reward,
            data,
            cfg,
        })
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    pub fn data(&self) -> &Arc<SequenceData> {
        &self.data
    }

    /// Where the difficulty schedule stands for the next episode: 0 (easiest) to 1 (the full
    /// draw); always 1 without a schedule.
    pub fn difficulty(&self) -> f64 {
        match self.cfg.schedule.ramp_episodes {
            0 => 1.0,
            n => (self.episodes as f64 / n as f64).min(1.0),
        }
    }

    /// Draws an episode as training does: augmentations per the config, a start that leaves room
    /// for a whole episode where the sequence allows, a log-uniform initial exposure; speeds and
    /// spread narrowed by the difficulty schedule while it ramps.
    pub fn sample_episode(&mut self) -> Episode {
        let d = self.difficulty();
        self.episodes = self.episodes.saturating_add(1);
        let a = &self.cfg.augment;
        let n = self.data.len();
        let hflip = a.hflip && self.rng.gen_bool(0.5);
        let vflip = a.vflip && self.rng.gen_bool(0.5);
        let reverse = a.reverse && self.rng.gen_bool(0.5);
        let (lo, hi) = (a.speeds.iter().min().copied().unwrap_or(1), a.speeds.iter().max().copied().unwrap_or(1));
        let reach = lo as f64 + d * (hi - lo) as f64 + 1e-9;
        // A speed that jumps past the sequence's end in one step makes no episode (a robot's
        // burst may be only 2 brackets): at most n - 1, and 1 when no configured speed fits.
        let mut allowed: Vec<usize> = a.speeds.iter().copied().filter(|&s| s as f64 <= reach && s < n).collect();
        if allowed.is_empty() {
            allowed.push(1);
        }
        let speed = allowed[self.rng.gen_range(0..allowed.len())];
        let span = self.cfg.episode_len.saturating_mul(speed).min(n - 1);
        let start = if reverse { self.rng.gen_range(span..n) } else { self.rng.gen_range(0..n - span) };
        let full = self.cfg.init_spread_ev;
        let spread = if d >= 1.0 {
            full
        } else {
            self.cfg.schedule.start_spread_ev + d * (full - self.cfg.schedule.start_spread_ev)
        };
        let u: f64 = self.rng.gen_range(-spread..=spread);
        let initial = self.cfg.bounds.clamp(self.data.expo_ref[start].shifted(u));
        Episode { start, hflip, vflip, reverse, speed, initial }
    }

    /// Starts a drawn episode; returns the state.
    pub fn reset(&mut self) -> Result<&[f32]> {
        let ep = self.sample_episode();
        self.reset_with(ep)
    }

    /// Starts a given episode (evaluation: no augmentation, chosen speed and exposure).
    pub fn reset_with(&mut self, ep: Episode) -> Result<&[f32]> {
        if ep.start >= self.data.len() || ep.speed == 0 {
            return Err(Error::invalid(
                "episode",
                format!("start {} / speed {} outside a {}-bracket sequence", ep.start, ep.speed, self.data.len()),
            ));
        }
        self.exposure = self.cfg.bounds.clamp(ep.initial);
        self.frame = ep.start;
        self.steps = 0;
        self.episode = ep;
        self.render(self.frame, self.exposure)?;
        let frame_len = self.small.data.len();
        for k in 0..self.cfg.frame_stack {
            self.state[k * frame_len..(k + 1) * frame_len].copy_from_slice(&self.small.data);
        }
        self.reward.begin(&self.renderer.full)?;
        Ok(&self.state)
    }

    fn render(&mut self, frame: usize, e: Exposure) -> Result<()> {
        let br = &self.data.brackets[frame];
        let k = choose_seed(&br.exposures, e);
        let flips = (self.episode.hflip, self.episode.vflip);
        self.renderer.render(&self.data.lut, &br.images[k], br.exposures[k], e, flips, &mut self.small)
    }

    /// The bracket the next step will show, if any.
    fn next_frame(&self) -> Option<usize> {
        let s = self.episode.speed;
        if self.episode.reverse {
            self.frame.checked_sub(s)
        } else {
            Some(self.frame + s).filter(|&f| f < self.data.len())
        }
    }

    /// One step of the paper: action `a` in [-1, 1] is an EV change of `2a`.
    pub fn step(&mut self, action: f64) -> Result<StepResult> {
        let e = self.cfg.bounds.step(self.exposure, action);
        self.step_to(e)
    }

    /// One step at a chosen exposure (classical controllers), clamped to the bounds.
    pub fn step_to(&mut self, e: Exposure) -> Result<StepResult> {
        let Some(next) = self.next_frame() else {
            return Err(Error::invalid("step", "the episode is over; call reset"));
        };
        let prev = self.frame;
        self.exposure = self.cfg.bounds.clamp(e);
        self.frame = next;
        self.steps += 1;
        self.render(next, self.exposure)?;
        let frame_len = self.small.data.len();
        self.state.copy_within(frame_len.., 0);
        let last = self.state.len() - frame_len;
        self.state[last..].copy_from_slice(&self.small.data);
        let gt = self.data.poses.as_ref().map(|p| {
            let rel = relative_ground_truth(&p[prev], &p[next]);
            mirror(&rel, self.episode.hflip, self.episode.vflip)
        });
        let info = self.reward.step(&self.renderer.full, gt.as_ref())?;
        let done = self.steps >= self.cfg.episode_len || self.next_frame().is_none();
        Ok(StepResult { reward: info.reward, done, frame: next, exposure: self.exposure, info })
    }

    /// The stacked state, oldest frame first, each `state_size^2` values in [0, 1].
    pub fn state(&self) -> &[f32] {
        &self.state
    }
    /// The newest frame at the working size (what the rewards and classical controllers see).
    pub fn frame_image(&self) -> &Image<u16> {
        &self.renderer.full
    }
    pub fn frame_index(&self) -> usize {
        self.frame
    }
    /// The sequence's bracket at the current frame (working size).
    pub fn bracket(&self) -> &imaging::dataset::Bracket {
        &self.data.brackets[self.frame]
    }
    pub fn exposure(&self) -> Exposure {
        self.exposure
    }
    pub fn episode(&self) -> &Episode {
        &self.episode
    }
    pub fn reward_state(&self) -> &Reward {
        &self.reward
    }
}
