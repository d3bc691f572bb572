//! Soft actor-critic (Haarnoja et al.) as the paper trains it: twin Q with target networks,
//! adaptive temperature, Adam everywhere, one gradient step per call.
//!
//! Order within an update is the reference's (critic step, then the actor against the updated
//! critic, then alpha, then the soft target update), so the maths is the same. What is not done
//! again: no float64 anywhere, the target is computed without a graph, and the critic's
//! parameters are frozen while the actor loss backpropagates, so no critic gradients are formed
//! only to be thrown away.

use crate::adam::Adam;
use crate::nets::{actor_forward, channels_last, critic_forward, squash, Params};
use imaging::{Error, Result};
use policy::PolicyWeights;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
pub use settings::train::{Precision, PriorConfig, SacConfig};
use tch::{Device, Kind, Tensor};

/// The tch kind of a compute precision (`Auto` unresolved: float32; `Sac::new` resolves it).
pub fn kind(p: Precision) -> Kind {
    match p {
        Precision::F32 | Precision::Auto => Kind::Float,
        Precision::Bf16 => Kind::BFloat16,
    }
}

/// A sampled minibatch on the agent's device: states `[B, frames, n, n]` in [0, 1], actions,
/// rewards and done flags `[B, 1]`.
pub struct Batch {
    pub s: Tensor,
    pub a: Tensor,
    pub r: Tensor,
    pub s2: Tensor,
    pub done: Tensor,
}

/// One row of losses.csv: the update's number and its statistics.
#[derive(Clone, Copy, Debug, Serialize, serde::Deserialize)]
pub struct LossRow {
    pub update: u64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha_loss: f64,
    pub alpha: f64,
    pub q_mean: f64,
    pub entropy: f64,
}

impl LossRow {
    pub fn new(update: u64, s: &UpdateStats) -> Self {
        LossRow {
            update,
            critic_loss: s.critic_loss,
            actor_loss: s.actor_loss,
            alpha_loss: s.alpha_loss,
            alpha: s.alpha,
            q_mean: s.q_mean,
            entropy: s.entropy,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct UpdateStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha_loss: f64,
    pub alpha: f64,
    pub q_mean: f64,
    pub entropy: f64,
}

pub struct Sac {
    pub cfg: SacConfig,
    pub device: Device,
    pub actor: Params,
    pub critic: Params,
    pub target: Params,
    pub log_alpha: Tensor,
    pub opt_actor: Adam,
    pub opt_critic: Adam,
    pub opt_alpha: Adam,
    /// Policy noise for the updates (its state is checkpointed).
    pub rng: ChaCha8Rng,
    pub updates: u64,
    /// The warm start's policy, frozen (`cfg.prior.actor`); none: pure SAC.
    prior: Option<Params>,
}

/// Standard normal samples from `rng` (Box-Muller), as a `[n, 1]` tensor.
pub fn gaussian(rng: &mut ChaCha8Rng, n: usize, device: Device) -> Tensor {
    let v: Vec<f32> = (0..n)
        .map(|_| {
            let u1: f64 = rng.gen::<f64>().max(1e-12);
            let u2: f64 = rng.gen();
            ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect();
    Tensor::from_slice(&v).view([n as i64, 1]).to_device(device)
}

impl Sac {
    /// A fresh learner; `cfg.precision` comes back resolved for this machine (`cpu::resolve`).
    pub fn new(mut cfg: SacConfig) -> Result<Self> {
        cfg.net.validate()?;
        if cfg.batch == 0 || !(0.0..=1.0).contains(&cfg.tau) || !(0.0..=1.0).contains(&cfg.gamma) {
            return Err(Error::invalid("sac", "batch must be positive, tau and gamma in [0, 1]"));
        }
        if cfg.threads > 0 {
            tch::set_num_threads(cfg.threads as i32);
        }
        let device = if cfg.cuda { Device::cuda_if_available() } else { Device::Cpu };
        cfg.precision = crate::cpu::resolve(cfg.precision, device.is_cuda());
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let actor = Params::init(&cfg.net.actor_shapes()?, &mut rng, device);
        let critic = Params::init(&cfg.net.critic_shapes()?, &mut rng, device);
        let target = critic.copy(false);
        let log_alpha = Tensor::from_slice(&[cfg.log_alpha_init as f32]).to_device(device).set_requires_grad(true);
        let opt_actor = Adam::new(&actor.tensors, cfg.lr);
        let opt_critic = Adam::new(&critic.tensors, cfg.lr);
        let opt_alpha = Adam::new(std::slice::from_ref(&log_alpha), cfg.alpha_lr);
        let prior_cfg = std::mem::take(&mut cfg.prior);
        let mut sac = Sac {
            cfg,
            device,
            actor,
            critic,
            target,
            log_alpha,
            opt_actor,
            opt_critic,
            opt_alpha,
            rng,
            updates: 0,
            prior: None,
        };
        sac.attach_prior(prior_cfg, true)?;
        Ok(sac)
    }

    /// Loads the warm start's policy (`prior.actor`) as the frozen prior; `start`: the actor
    /// begins as it too (a fresh run; a resumed one keeps its checkpointed actor). Errors name
    /// the file; on error nothing is changed.
    pub fn attach_prior(&mut self, prior: PriorConfig, start: bool) -> Result<()> {
        let Some(path) = prior.actor.as_deref() else {
            self.cfg.prior = prior;
            self.prior = None;
            return Ok(());
        };
        let w = PolicyWeights::read(path, Some(&self.cfg.net))
            .map_err(|e| Error::Weights { origin: "train.sac.prior.actor".into(), msg: e.to_string() })?;
        let mut frozen = self.actor.copy(false);
        frozen.load_from(&crate::nets::to_tensors(&w, self.device));
        if start {
            self.actor.load_from(&frozen.tensors);
            if let Some(v) = prior.log_std {
                // The log-std head: zero weights, the constant as its bias.
                let n = self.actor.tensors.len();
                tch::no_grad(|| {
                    let _ = self.actor.tensors[n - 2].zero_();
                    let _ = self.actor.tensors[n - 1].fill_(v);
                });
            }
        }
        self.prior = Some(frozen);
        self.cfg.prior = prior;
        Ok(())
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.double_value(&[0]).exp()
    }

    /// One gradient step on `b`.
    pub fn update(&mut self, b: &Batch) -> Result<UpdateStats> {
        let kind = kind(self.cfg.precision);
        let n = b.s.size()[0] as usize;
        // Inputs converted once (layout and precision) for the five encoder passes below.
        let prep = |t: &Tensor| {
            let t = if t.size()[0] >= 16 { channels_last(t) } else { t.shallow_clone() };
            if kind == Kind::Float {
                t
            } else {
                t.to_kind(kind)
            }
        };
        let (s, s2) = (prep(&b.s), prep(&b.s2));
        let alpha = self.alpha();
        let (gamma, tau) = (self.cfg.gamma, self.cfg.tau);

        // Target: r + gamma (1 - done) (min Q'(s', a') - alpha log pi(a'|s')), no graph.
        let noise_next = gaussian(&mut self.rng, n, self.device);
        let target_q = tch::no_grad(|| {
            let (m, ls) = actor_forward(&self.actor, &s2, kind);
            let (a2, logp2) = squash(&m, &ls, &noise_next);
            let (q1, q2) = critic_forward(&self.target, &s2, &a2, kind);
            &b.r + (1.0 - &b.done) * gamma * (q1.minimum(&q2) - logp2 * alpha)
        });

        let (q1, q2) = critic_forward(&self.critic, &s, &b.a, kind);
        let critic_loss = q1.mse_loss(&target_q, tch::Reduction::Mean) + q2.mse_loss(&target_q, tch::Reduction::Mean);
        self.critic.zero_grad();
        critic_loss.backward();
        self.opt_critic.step(&mut self.critic.tensors);

        // Actor against the updated critic, whose parameters take no gradient here. A warm
        // start's first updates move the critics alone (the actor's loss is still reported).
        let noise = gaussian(&mut self.rng, n, self.device);
        let critic_only = self.cfg.prior.critic_only(self.updates);
        let bc = self.cfg.prior.bc_weight_at(self.updates);
        self.critic.set_requires_grad(false);
        if critic_only {
            self.actor.set_requires_grad(false);
        }
        let (m, ls) = actor_forward(&self.actor, &s, kind);
        let (a, logp) = squash(&m, &ls, &noise);
        let (pq1, pq2) = critic_forward(&self.critic, &s, &a, kind);
        let q = pq1.minimum(&pq2);
        let mut actor_loss = (&logp * alpha - &q).mean(Kind::Float);
        if let (Some(prior), true) = (&self.prior, bc > 0.0) {
            // TD3+BC's normalisation: the pull is weighed against the batch's mean |Q|.
            let target = tch::no_grad(|| actor_forward(prior, &s, kind).0.tanh());
            let scale = q.abs().mean(Kind::Float).detach();
            let gap = m.tanh().mse_loss(&target, tch::Reduction::Mean);
            actor_loss += gap * scale * bc;
        }
        if critic_only {
            self.actor.set_requires_grad(true);
        } else {
            self.actor.zero_grad();
            actor_loss.backward();
        }
        self.critic.set_requires_grad(true);
        if !critic_only {
            self.opt_actor.step(&mut self.actor.tensors);
        }

        let logp_d = logp.detach();
        let alpha_loss = -(self.log_alpha.exp() * (&logp_d + self.cfg.target_entropy)).mean(Kind::Float);
        if !critic_only {
            self.log_alpha.zero_grad();
            alpha_loss.backward();
            self.opt_alpha.step(std::slice::from_mut(&mut self.log_alpha));
        }

        tch::no_grad(|| {
            for (t, p) in self.target.tensors.iter_mut().zip(&self.critic.tensors) {
                let _ = t.g_mul_scalar_(1.0 - tau).g_add_(&(p * tau));
            }
        });
        self.updates += 1;
        let stats = UpdateStats {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha_loss: alpha_loss.double_value(&[]),
            alpha: self.alpha(),
            q_mean: q.mean(Kind::Float).double_value(&[]),
            entropy: -logp_d.mean(Kind::Float).double_value(&[]),
        };
        if !(stats.critic_loss.is_finite() && stats.actor_loss.is_finite()) {
            return Err(Error::invalid(
                "sac update",
                format!("non-finite loss after update {}: {stats:?}", self.updates),
            ));
        }
        Ok(stats)
    }

    /// Actions for a batch of states (`n` stacks, row-major `[n, frames, side, side]`):
    /// deterministic (`tanh(mean)`) or sampled with noise from `rng`.
    pub fn act(&self, states: &[f32], n: usize, rng: Option<&mut ChaCha8Rng>) -> Result<Vec<f32>> {
        let c = &self.cfg.net;
        let per = c.frames * c.input * c.input;
        if states.len() != n * per {
            return Err(Error::invalid("states", format!("{} values for {n} stacks of {per}", states.len())));
        }
        let s = Tensor::from_slice(states)
            .view([n as i64, c.frames as i64, c.input as i64, c.input as i64])
            .to_device(self.device);
        let a = tch::no_grad(|| {
            let (m, ls) = actor_forward(&self.actor, &s, Kind::Float);
            match rng {
                Some(rng) => squash(&m, &ls, &gaussian(rng, n, self.device)).0,
                None => m.tanh(),
            }
        });
        let mut out = vec![0f32; n];
        a.to_device(Device::Cpu).to_kind(Kind::Float).copy_data(&mut out, n);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::NetConfig;

    fn small() -> SacConfig {
        SacConfig {
            net: NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 },
            batch: 16,
            lr: 1e-3,
            threads: 1,
            cuda: false,
            precision: Precision::F32,
            ..SacConfig::default()
        }
    }

    /// A seeded batch whose reward pays for pushing exposure up (action +1), so an unchecked
    /// actor drifts away from any prior that says otherwise.
    fn batch(seed: u64) -> Batch {
        tch::manual_seed(seed as i64);
        let s = Tensor::rand([16, 4, 42, 42], (Kind::Float, Device::Cpu));
        let a = Tensor::rand([16, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let r = a.shallow_clone() * 5.0;
        let s2 = Tensor::rand([16, 4, 42, 42], (Kind::Float, Device::Cpu));
        let done = Tensor::zeros([16, 1], (Kind::Float, Device::Cpu));
        Batch { s, a, r, s2, done }
    }

    fn gap(a: &Sac, b: &Sac, states: &[f32], n: usize) -> f32 {
        let (x, y) = (a.act(states, n, None).unwrap(), b.act(states, n, None).unwrap());
        x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn a_warm_start_begins_as_its_prior_holds_it_while_the_critic_learns_and_is_pulled_back_to_it() {
        let dir = tempfile::tempdir().unwrap();
        // The prior: another seed's actor, written as a policy file.
        let teacher = Sac::new(SacConfig { seed: 7, ..small() }).unwrap();
        let file = dir.path().join("prior.safetensors");
        crate::policy_weights(&teacher.cfg.net, &teacher.actor, 0).write(&file).unwrap();
        let states: Vec<f32> = (0..8 * 4 * 42 * 42).map(|i| ((i * 37) % 101) as f32 / 100.0).collect();

        let prior = |bc_weight: f64| PriorConfig {
            actor: Some(file.clone()),
            critic_updates: 5,
            bc_weight,
            bc_updates: 0,
            log_std: Some(-1.0),
        };
        let mut pulled = Sac::new(SacConfig { prior: prior(5.0), ..small() }).unwrap();
        let mut free = Sac::new(SacConfig { prior: prior(0.0), ..small() }).unwrap();
        let plain = Sac::new(small()).unwrap();
        assert_eq!(gap(&pulled, &teacher, &states, 8), 0.0, "the actor starts as the prior");
        assert!(gap(&plain, &teacher, &states, 8) > 1e-3, "without a prior it does not");
        let alpha = pulled.alpha();
        for i in 0..5 {
            pulled.update(&batch(i)).unwrap();
        }
        assert_eq!(gap(&pulled, &teacher, &states, 8), 0.0, "critic-only updates leave the actor");
        assert_eq!(pulled.alpha(), alpha, "and the temperature");
        for i in 0..60 {
            pulled.update(&batch(i)).unwrap();
            free.update(&batch(i)).unwrap();
        }
        let (near, far) = (gap(&pulled, &teacher, &states, 8), gap(&free, &teacher, &states, 8));
        assert!(far > 0.05, "the reward moves an unchecked actor off its prior ({far})");
        assert!(near < far / 2.0, "the cloning term holds it near ({near} against {far})");
    }

    #[test]
    fn a_prior_of_another_network_is_refused_naming_the_setting() {
        let dir = tempfile::tempdir().unwrap();
        let other = Sac::new(SacConfig {
            net: NetConfig { input: 42, frames: 4, channels: [8, 16, 16], hidden: 32 },
            ..small()
        })
        .unwrap();
        let file = dir.path().join("other.safetensors");
        crate::policy_weights(&other.cfg.net, &other.actor, 0).write(&file).unwrap();
        let cfg = SacConfig { prior: PriorConfig { actor: Some(file), ..PriorConfig::default() }, ..small() };
        let e = Sac::new(cfg).err().expect("a mismatched prior is an error").to_string();
        assert!(e.contains("train.sac.prior.actor") && e.contains("other.safetensors"), "{e}");
    }

    #[test]
    fn the_cloning_weight_waits_for_the_critic_then_falls_to_zero() {
        let p = PriorConfig {
            actor: Some("p".into()),
            critic_updates: 100,
            bc_weight: 2.0,
            bc_updates: 1000,
            log_std: None,
        };
        assert!(p.critic_only(99) && !p.critic_only(100));
        assert_eq!(p.bc_weight_at(50), 0.0);
        assert_eq!(p.bc_weight_at(100), 2.0);
        assert_eq!(p.bc_weight_at(600), 1.0);
        assert_eq!(p.bc_weight_at(5000), 0.0);
        assert_eq!(PriorConfig::default().bc_weight_at(500), 0.0, "no prior, no term");
    }
}
