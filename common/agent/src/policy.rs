//! A loaded actor in libtorch: deterministic action `tanh(mean)` on the stacked frames (one, or a
//! batch), exploration actions for the actors, and a `Controller` (`e' = e * 2^(2a)` within the
//! bounds). `Inference::Fast` runs single stacks through `policy::fast` instead. As a
//! `policy::OneStack` it is the exact backend of a `policy::PolicyController`.

use crate::nets::{actor_forward, squash, NetConfig, Params};
use crate::sac::gaussian;
use imaging::{Error, ExposureBounds, Result};
use policy::fast::FastHead;
use policy::PolicyWeights;
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// How a policy computes one action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Inference {
    /// Float32 throughout, as trained.
    Exact,
    /// Convolutions in float32, the hidden layers in 16-bit integers (see `policy::fast`),
    /// on the best kernel this CPU runs (or `EXPO_SIMD`'s).
    Fast,
}

pub struct Policy {
    pub net: NetConfig,
    pub version: u64,
    params: Params,
    pub bounds: ExposureBounds,
    name: String,
    input: Tensor,
    fast: Option<FastHead>,
}

impl Policy {
    pub fn from_weights(w: &PolicyWeights, name: &str) -> Result<Self> {
        let shapes = w.net.actor_shapes()?;
        let tensors = crate::nets::to_tensors(w, Device::Cpu);
        let params = Params { names: shapes.into_iter().map(|(n, _)| n).collect(), tensors };
        let n = w.net.input as i64;
        Ok(Policy {
            net: w.net.clone(),
            version: w.version,
            params,
            bounds: ExposureBounds::default(),
            name: name.to_string(),
            input: Tensor::zeros([1, w.net.frames as i64, n, n], (Kind::Float, Device::Cpu)),
            fast: None,
        })
    }

    /// Chooses the one-stack inference path; returns the one in use (`Fast` falls back to
    /// `Exact`, with a warning, when `EXPO_SIMD` names a kernel this CPU cannot run).
    pub fn set_inference(&mut self, mode: Inference) -> Inference {
        self.fast = match mode {
            Inference::Exact => None,
            Inference::Fast => match FastHead::best(&crate::nets::named_values(&self.params)) {
                Ok(h) => Some(h),
                Err(e) => {
                    tracing::warn!("{}: fast inference unavailable ({e}); using the exact path", self.name);
                    None
                }
            },
        };
        if self.fast.is_some() {
            Inference::Fast
        } else {
            Inference::Exact
        }
    }

    pub fn load(path: &Path) -> Result<Self> {
        let w = PolicyWeights::read(path, None)?;
        Self::from_weights(&w, &format!("policy:{}", path.display()))
    }

    /// This policy as a `Controller` (`policy::PolicyController`, the one controller over any
    /// backend that computes a stack's action).
    pub fn into_controller(self) -> policy::PolicyController {
        let (net, version, name) = (self.net.clone(), self.version, self.name.clone());
        policy::PolicyController::with_backend(&net, version, &name, Box::new(self))
    }

    /// What computes one-stack actions, in words (`exact`, or the fast kernel).
    pub fn describe(&self) -> &'static str {
        self.fast.as_ref().map_or("exact", |f| f.describe())
    }

    /// The deterministic action for one stack (`frames * input^2` values, oldest frame first).
    pub fn action(&mut self, stack: &[f32]) -> Result<f32> {
        self.one(stack, true)
    }

    /// The pre-tanh mean action for one stack.
    pub fn mean(&mut self, stack: &[f32]) -> Result<f32> {
        self.one(stack, false)
    }

    /// One stack through the fast head or libtorch; `squash`: the tanh (in libtorch on the exact
    /// path, so a single stack gives bit for bit the batch path's action).
    fn one(&mut self, stack: &[f32], squash: bool) -> Result<f32> {
        let per = self.net.stack_len();
        self.net.check_stack(stack.len())?;
        if let Some(head) = self.fast.as_mut() {
            if let Some(m) = head.forward(stack, self.net.input) {
                return Ok(if squash { m.tanh() } else { m });
            }
        }
        // SAFETY: `input` is a contiguous float32 CPU tensor of exactly `per` elements, owned by
        // this policy and not shared; writing its storage in place saves an allocation per frame.
        unsafe {
            std::slice::from_raw_parts_mut(self.input.data_ptr() as *mut f32, per).copy_from_slice(stack);
        }
        tch::no_grad(|| {
            let (m, _) = actor_forward(&self.params, &self.input, Kind::Float);
            let m = if squash { m.tanh() } else { m };
            Ok(m.double_value(&[0, 0]) as f32)
        })
    }

    /// Actions for `n` stacks at once.
    pub fn actions(&self, stacks: &[f32], n: usize) -> Result<Vec<f32>> {
        let c = &self.net;
        let per = c.frames * c.input * c.input;
        if stacks.len() != n * per || n == 0 {
            return Err(Error::invalid("stacks", format!("{} values for {n} stacks of {per}", stacks.len())));
        }
        let s = Tensor::from_slice(stacks).view([n as i64, c.frames as i64, c.input as i64, c.input as i64]);
        let a = tch::no_grad(|| actor_forward(&self.params, &s, Kind::Float).0.tanh());
        let mut out = vec![0f32; n];
        a.copy_data(&mut out, n);
        Ok(out)
    }
}

impl Policy {
    /// Exploration actions for `n` stacks: `tanh(mean + std * noise)`, noise from `rng` (what
    /// the actors act with while training).
    pub fn sample_actions(&self, stacks: &[f32], n: usize, rng: &mut rand_chacha::ChaCha8Rng) -> Result<Vec<f32>> {
        let c = &self.net;
        let per = c.frames * c.input * c.input;
        if stacks.len() != n * per || n == 0 {
            return Err(Error::invalid("stacks", format!("{} values for {n} stacks of {per}", stacks.len())));
        }
        let s = Tensor::from_slice(stacks).view([n as i64, c.frames as i64, c.input as i64, c.input as i64]);
        let a = tch::no_grad(|| {
            let (m, ls) = actor_forward(&self.params, &s, Kind::Float);
            squash(&m, &ls, &gaussian(rng, n, Device::Cpu)).0
        });
        let mut out = vec![0f32; n];
        a.copy_data(&mut out, n);
        Ok(out)
    }
}

impl policy::OneStack for Policy {
    fn mean(&mut self, stack: &[f32]) -> Result<f32> {
        Policy::mean(self, stack)
    }
    fn describe(&self) -> &'static str {
        Policy::describe(self)
    }
}
