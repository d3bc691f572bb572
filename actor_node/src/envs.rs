//! The actor's environments: K slots, each holding one environment per training sequence and
//! playing one episode at a time on a sequence drawn at random. Stepping them makes the steps
//! that go to the learner; each new frame goes out once.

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

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Every slot starts an episode: their first frames, as step 0 each.
    pub fn begin(&mut self) -> imaging::Result<Vec<Step>> {
        (0..self.slots.len()).map(|i| self.begin_slot(i)).collect()
    }

    fn begin_slot(&mut self, i: usize) -> imaging::Result<Step> {
        let s = &mut self.slots[i];
        s.cur = self.rng.gen_range(0..s.envs.len());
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
