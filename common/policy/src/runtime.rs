//! A policy as an exposure controller without libtorch: `PolicyController` runs one stack at a
//! time through a `OneStack` backend (the fast path here, or libtorch's exact path from the
//! `agent` crate) and steps the exposure by `e * 2^(2a)` within the bounds.

use crate::fast::{FastHead, Kernel};
use crate::{NetConfig, PolicyWeights};
use imaging::control::{Controller, Observation};
use imaging::{Error, Exposure, ExposureBounds, Result};

/// Something that computes an actor's pre-tanh mean action for one stack of frames.
pub trait OneStack: Send {
    /// The mean for `stack` (`frames * input^2` values, oldest frame first; the caller checked
    /// the size).
    fn mean(&mut self, stack: &[f32]) -> Result<f32>;
    /// What computes it, in words (`exact`, `avx512`, `avx2`, `scalar`).
    fn describe(&self) -> &'static str;
}

/// The fast path as a backend.
struct Fast {
    head: FastHead,
    input: usize,
}

impl OneStack for Fast {
    fn mean(&mut self, stack: &[f32]) -> Result<f32> {
        self.head
            .forward(stack, self.input)
            .ok_or_else(|| Error::invalid("stack", format!("{} values do not fit the network", stack.len())))
    }
    fn describe(&self) -> &'static str {
        self.head.describe()
    }
}

/// A loaded actor as a `Controller`: deterministic action `tanh(mean)`.
pub struct PolicyController {
    pub net: NetConfig,
    pub version: u64,
    pub bounds: ExposureBounds,
    name: String,
    backend: Box<dyn OneStack>,
}

impl PolicyController {
    /// Runs a network of shape `net` (at `version`) on `backend`.
    pub fn with_backend(net: &NetConfig, version: u64, name: &str, backend: Box<dyn OneStack>) -> Self {
        PolicyController {
            net: net.clone(),
            version,
            bounds: ExposureBounds::default(),
            name: name.to_string(),
            backend,
        }
    }

    /// Runs `w` on the fast path with `kernel`.
    pub fn fast_with(w: &PolicyWeights, name: &str, kernel: Kernel) -> Result<Self> {
        let head = FastHead::new(&w.tensors, kernel).map_err(|msg| Error::Weights { origin: name.to_string(), msg })?;
        Ok(Self::with_backend(&w.net, w.version, name, Box::new(Fast { head, input: w.net.input })))
    }

    /// Runs `w` on the fast path with the kernel `EXPO_SIMD` names, else the best this CPU runs.
    pub fn fast(w: &PolicyWeights, name: &str) -> Result<Self> {
        let kernel = Kernel::from_env().map_err(|m| Error::invalid("EXPO_SIMD", m))?;
        Self::fast_with(w, name, kernel)
    }

    /// Values in one stack.
    pub fn stack_len(&self) -> usize {
        self.net.stack_len()
    }

    /// What computes the actions, in words.
    pub fn describe(&self) -> &'static str {
        self.backend.describe()
    }

    /// The deterministic action for one stack (`frames * input^2` values, oldest frame first).
    pub fn action(&mut self, stack: &[f32]) -> Result<f32> {
        self.net.check_stack(stack.len())?;
        Ok(self.backend.mean(stack)?.tanh())
    }
}

impl Controller for PolicyController {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        match self.action(obs.stack) {
            Ok(a) => self.bounds.step(e, a as f64),
            // A stack of the wrong size was refused when the controller was built; keep exposure.
            Err(_) => e,
        }
    }
}
