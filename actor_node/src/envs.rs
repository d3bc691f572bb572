//! The actor's environments: K slots, each holding one environment per training sequence and
//! playing one episode at a time on a sequence drawn at random. Stepping them makes the steps
//! that go to the learner; each new frame goes out once.
//!
//! Sequences taken in while the actor runs (a robot's bursts, from the dataset store) are
//! added to every slot (`add`); once there are any, an episode plays on one of them with
//! probability `new_data_share`, else on the launch file's sequences.

use agent::policy::Policy;
use agent::replay::quantise_u8;
use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::env::{Env, EnvConfig, SequenceData};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use wire::Step;

/// Episode returns the reported mean runs over.
const RETURN_WINDOW: usize = 20;

struct Slot {
    envs: Vec<Env>,
    cur: usize,
    episode: u64,
    step: u32,
    ret: f64,
}

/// The environments of one actor, their random draws (seeded) and the episode count.
pub struct Envs {
    slots: Vec<Slot>,
    /// Which sequences (by index in every slot's `envs`) were taken in while running.
    new: Vec<bool>,
    /// The share of episodes on those, once there are any.
    pub new_data_share: f64,
    /// Episodes begun on them, and episodes begun since the first of them came.
    pub new_episodes: u64,
    pub since_new: u64,
    cfg: EnvConfig,
    seed: u64,
    rng: ChaCha8Rng,
    next_episode: u64,
    /// The stacked observations of every slot, one after the other.
    stacks: Vec<f32>,
    per: usize,
    pub sequences: usize,
    /// Returns of the last episodes to end.
    pub returns: VecDeque<f64>,
    pub episodes: u64,
}

impl Envs {
    /// `k` slots over the sequences `seq` (loaded at the environment's working size), seeded by
    /// `seed`.
    pub fn load(seq: &[PathBuf], k: usize, cfg: &EnvConfig, seed: u64) -> anyhow::Result<Self> {
        let data: Vec<Arc<SequenceData>> = seq
            .iter()
            .map(|s| {
                SequenceData::load(s, (256, 192), None)
                    .map(Arc::new)
                    .with_context(|| format!("loading {}", s.display()))
            })
            .collect::<anyhow::Result<_>>()?;
        let slots = (0..k)
            .map(|k| -> anyhow::Result<Slot> {
                let envs = data
                    .iter()
                    .enumerate()
                    .map(|(i, d)| {
                        Env::new(
                            d.clone(),
                            cfg.clone(),
                            seed.wrapping_mul(31).wrapping_add((k * data.len() + i) as u64),
                        )
                    })
                    .collect::<imaging::Result<Vec<_>>>()?;
                Ok(Slot { envs, cur: 0, episode: 0, step: 0, ret: 0.0 })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let per = cfg.frame_stack * cfg.state_size * cfg.state_size;
        Ok(Envs {
            stacks: vec![0.0; k * per],
            slots,
            new: vec![false; data.len()],
            new_data_share: 0.0,
            new_episodes: 0,
            since_new: 0,
            cfg: cfg.clone(),
            seed,
            rng: ChaCha8Rng::seed_from_u64(seed),
            next_episode: 0,
            per,
            sequences: data.len(),
            returns: VecDeque::new(),
            episodes: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Adds a sequence taken in while running to every slot (its episodes start from the next
    /// episode on). An error (the pose reward on a sequence without ground truth) adds nothing.
    pub fn add(&mut self, data: Arc<SequenceData>) -> imaging::Result<()> {
        let i = self.new.len();
        let k = self.slots.len();
        let envs = (0..k)
            .map(|s| {
                let seed = self.seed.wrapping_mul(31).wrapping_add(0x5eed_0000 + (s * 4096 + i) as u64);
                Env::new(data.clone(), self.cfg.clone(), seed)
            })
            .collect::<imaging::Result<Vec<_>>>()?;
        for (slot, env) in self.slots.iter_mut().zip(envs) {
            slot.envs.push(env);
        }
        self.new.push(true);
        self.sequences += 1;
        Ok(())
    }

    /// Sequences taken in while running.
    pub fn new_sequences(&self) -> usize {
        self.new.iter().filter(|&&n| n).count()
    }

    /// The share of episodes begun on sequences taken in while running, of those begun since
    /// the first came (0 before).
    pub fn new_share(&self) -> f64 {
        if self.since_new == 0 {
            0.0
        } else {
            self.new_episodes as f64 / self.since_new as f64
        }
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Every slot starts an episode: their first frames, as step 0 each.
    pub fn begin(&mut self) -> imaging::Result<Vec<Step>> {
        (0..self.slots.len()).map(|i| self.begin_slot(i)).collect()
    }

    fn begin_slot(&mut self, i: usize) -> imaging::Result<Step> {
        let s = &mut self.slots[i];
        let (old, new): (Vec<usize>, Vec<usize>) = (0..s.envs.len()).partition(|&j| !self.new[j]);
        let on_new = !new.is_empty() && (old.is_empty() || self.rng.gen_bool(self.new_data_share));
        let pool = if on_new { &new } else { &old };
        s.cur = pool[self.rng.gen_range(0..pool.len())];
        self.new_episodes += on_new as u64;
        self.since_new += !new.is_empty() as u64;
        s.envs[s.cur].reset()?;
        (s.episode, s.step, s.ret) = (self.next_episode, 0, 0.0);
        self.next_episode += 1;
        Ok(Step {
            episode: s.episode,
            step: 0,
            frame: newest_u8(&s.envs[s.cur]),
            action: 0.0,
            reward: 0.0,
            done: false,
            policy_version: 0,
        })
    }

    /// One action per slot: sampled from `policy` in one batched forward over every slot's
    /// stacked observation, or uniform at random while there is none.
    pub fn act(&mut self, policy: Option<&Policy>) -> anyhow::Result<Vec<f32>> {
        let k = self.slots.len();
        let Some(p) = policy else { return Ok((0..k).map(|_| self.rng.gen_range(-1.0f32..1.0)).collect()) };
        for (i, s) in self.slots.iter().enumerate() {
            self.stacks[i * self.per..(i + 1) * self.per].copy_from_slice(s.envs[s.cur].state());
        }
        Ok(p.sample_actions(&self.stacks, k, &mut self.rng)?)
    }

    /// One action per slot; the steps they made (and the first frame of every episode that
    /// began because one ended) go to `out`.
    pub fn step(&mut self, actions: &[f32], version: u64, out: &mut Vec<Step>) -> imaging::Result<()> {
        for (i, &act) in actions.iter().enumerate().take(self.slots.len()) {
            let s = &mut self.slots[i];
            let env = &mut s.envs[s.cur];
            let r = env.step(act as f64)?;
            s.step += 1;
            s.ret += r.reward;
            out.push(Step {
                episode: s.episode,
                step: s.step,
                frame: newest_u8(env),
                action: act,
                reward: r.reward as f32,
                done: r.done,
                policy_version: version,
            });
            if r.done {
                self.episodes += 1;
                self.returns.push_back(s.ret);
                if self.returns.len() > RETURN_WINDOW {
                    self.returns.pop_front();
                }
                out.push(self.begin_slot(i)?);
            }
        }
        Ok(())
    }

    /// The mean return of the last episodes (none before the first ends).
    pub fn mean_return(&self) -> Option<f64> {
        (!self.returns.is_empty()).then(|| self.returns.iter().sum::<f64>() / self.returns.len() as f64)
    }
}

fn newest_u8(env: &Env) -> Vec<u8> {
    let n = env.config().state_size * env.config().state_size;
    env.state()[env.state().len() - n..].iter().map(|&v| quantise_u8(v)).collect()
}
