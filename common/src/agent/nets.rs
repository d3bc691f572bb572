//! Networks of the paper (Sect. IV-B), named as the reference names them so its released actors
//! load here and ours load there:
//!
//! ```text
//! encoder: conv1 8x8/4 (32) - conv2 4x4/2 (64) - conv3 3x3/1 (64), ReLU, flatten (3136 at 84x84)
//! actor:   cnn.* ; l1 3136->512 ; l2 512->512 ; mean_layer, log_std_layer 512->1
//! critic:  cnn_1.*, l1_1 (3136+1)->512, l1_2, l1_3 512->512, l1_4 512->1 ; the same as cnn_2, l2_*
//! ```

use crate::{Error, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Architecture sizes; the paper's are the defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetConfig {
    /// Side of the square input frames, pixels.
    pub input: usize,
    /// Frames stacked as input channels.
    pub frames: usize,
    /// Output channels of the three convolutions.
    pub channels: [usize; 3],
    /// Width of the hidden fully connected layers.
    pub hidden: usize,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig { input: 84, frames: 4, channels: [32, 64, 64], hidden: 512 }
    }
}

impl NetConfig {
    /// Flattened encoder output size (3136 for the paper's sizes).
    pub fn feature_size(&self) -> Result<usize> {
        let after = |n: usize, k: usize, s: usize| if n >= k { Some((n - k) / s + 1) } else { None };
        let side =
            after(self.input, 8, 4).and_then(|n| after(n, 4, 2)).and_then(|n| after(n, 3, 1)).ok_or_else(|| {
                Error::invalid(
                    "net.input",
                    format!("{} px is too small for the 8/4, 4/2, 3/1 convolutions (at least 36)", self.input),
                )
            })?;
        Ok(self.channels[2] * side * side)
    }

    pub fn validate(&self) -> Result<()> {
        self.feature_size()?;
        if self.frames == 0 || self.hidden == 0 || self.channels.contains(&0) {
            return Err(Error::invalid("net", "frames, channels and hidden must be positive"));
        }
        Ok(())
    }

    /// Names and shapes of the actor's parameters, in a fixed order.
    pub fn actor_shapes(&self) -> Result<Vec<(String, Vec<i64>)>> {
        let mut v = encoder_shapes(self, "cnn");
        let f = self.feature_size()? as i64;
        let h = self.hidden as i64;
        linear_shapes(&mut v, "l1", f, h);
        linear_shapes(&mut v, "l2", h, h);
        linear_shapes(&mut v, "mean_layer", h, 1);
        linear_shapes(&mut v, "log_std_layer", h, 1);
        Ok(v)
    }

    /// Names and shapes of the twin critic's parameters, in a fixed order.
    pub fn critic_shapes(&self) -> Result<Vec<(String, Vec<i64>)>> {
        let f = self.feature_size()? as i64;
        let h = self.hidden as i64;
        let mut v = Vec::new();
        for q in 1..=2 {
            v.extend(encoder_shapes(self, &format!("cnn_{q}")));
            linear_shapes(&mut v, &format!("l{q}_1"), f + 1, h);
            linear_shapes(&mut v, &format!("l{q}_2"), h, h);
            linear_shapes(&mut v, &format!("l{q}_3"), h, h);
            linear_shapes(&mut v, &format!("l{q}_4"), h, 1);
        }
        Ok(v)
    }
}

fn encoder_shapes(c: &NetConfig, prefix: &str) -> Vec<(String, Vec<i64>)> {
    let [c1, c2, c3] = c.channels.map(|x| x as i64);
    let f = c.frames as i64;
    vec![
        (format!("{prefix}.conv1.weight"), vec![c1, f, 8, 8]),
        (format!("{prefix}.conv1.bias"), vec![c1]),
        (format!("{prefix}.conv2.weight"), vec![c2, c1, 4, 4]),
        (format!("{prefix}.conv2.bias"), vec![c2]),
        (format!("{prefix}.conv3.weight"), vec![c3, c2, 3, 3]),
        (format!("{prefix}.conv3.bias"), vec![c3]),
    ]
}

fn linear_shapes(v: &mut Vec<(String, Vec<i64>)>, name: &str, fan_in: i64, out: i64) {
    v.push((format!("{name}.weight"), vec![out, fan_in]));
    v.push((format!("{name}.bias"), vec![out]));
}

/// A tensor's values as float32, on the CPU, in row-major order.
pub fn tensor_values(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
    let n = t.numel();
    let mut v = vec![0f32; n];
    t.copy_data(&mut v, n);
    v
}

/// A set of named parameters (leaf tensors that require grad).
pub struct Params {
    pub names: Vec<String>,
    pub tensors: Vec<Tensor>,
}

impl Params {
    /// PyTorch's default initialisation for Conv2d and Linear: weights and biases uniform in
    /// `±1/sqrt(fan_in)`, drawn from `rng` so a seed fixes them.
    pub fn init(shapes: &[(String, Vec<i64>)], rng: &mut ChaCha8Rng, device: Device) -> Self {
        let mut names = Vec::new();
        let mut tensors = Vec::new();
        let mut fan_in = 1i64;
        for (name, shape) in shapes {
            if name.ends_with(".weight") {
                fan_in = shape[1..].iter().product();
            }
            let bound = 1.0 / (fan_in as f32).sqrt();
            let n: i64 = shape.iter().product();
            let data: Vec<f32> = (0..n).map(|_| rng.gen_range(-bound..bound)).collect();
            let t = Tensor::from_slice(&data).view(shape.as_slice()).to_device(device).set_requires_grad(true);
            names.push(name.clone());
            tensors.push(t);
        }
        Params { names, tensors }
    }

    /// A detached deep copy (target networks).
    pub fn copy(&self, requires_grad: bool) -> Self {
        let tensors = self.tensors.iter().map(|t| t.detach().copy().set_requires_grad(requires_grad)).collect();
        Params { names: self.names.clone(), tensors }
    }

    pub fn set_requires_grad(&self, r: bool) {
        for t in &self.tensors {
            let _ = t.set_requires_grad(r);
        }
    }

    pub fn zero_grad(&mut self) {
        for t in &mut self.tensors {
            t.zero_grad();
        }
    }

    /// Overwrites values in place (no autograd), from tensors of the same shapes.
    pub fn load_from(&mut self, src: &[Tensor]) {
        tch::no_grad(|| {
            for (d, s) in self.tensors.iter_mut().zip(src) {
                d.copy_(&s.to_device(d.device()).to_kind(d.kind()));
            }
        });
    }

    pub fn count(&self) -> i64 {
        self.tensors.iter().map(|t| t.numel() as i64).sum()
    }
}

/// Casts a parameter for a forward pass in `kind` (a no-op for float32). The cast is part of the
/// autograd graph, so gradients reach the float32 master weights.
fn k(t: &Tensor, kind: Kind) -> Tensor {
    if t.kind() == kind {
        t.shallow_clone()
    } else {
        t.to_kind(kind)
    }
}

/// The same logical NCHW tensor with channels-last strides. libtorch picks its NHWC convolution
/// kernels from the strides (1.5x faster for training batches here); tch has no memory-format
/// call, so this is the permute-copy-permute that produces them.
pub fn channels_last(t: &Tensor) -> Tensor {
    t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Batches at least this large run their convolutions channels-last (single frames do not gain).
const CHANNELS_LAST_MIN_BATCH: i64 = 16;

/// Encoder over `p[i..i+6]`.
fn encode(p: &[Tensor], x: &Tensor, kind: Kind) -> Tensor {
    let nhwc = x.size()[0] >= CHANNELS_LAST_MIN_BATCH;
    let x = &if nhwc { channels_last(x) } else { x.shallow_clone() };
    let weight = |w: &Tensor| if nhwc { channels_last(&k(w, kind)) } else { k(w, kind) };
    let conv = |x: &Tensor, w: &Tensor, b: &Tensor, s: i64| {
        x.conv2d(&weight(w), Some(k(b, kind)), [s, s], [0, 0], [1, 1], 1).relu()
    };
    let x = conv(x, &p[0], &p[1], 4);
    let x = conv(&x, &p[2], &p[3], 2);
    let x = conv(&x, &p[4], &p[5], 1);
    x.flatten(1, -1)
}

fn lin(x: &Tensor, w: &Tensor, b: &Tensor, kind: Kind) -> Tensor {
    x.linear(&k(w, kind), Some(k(b, kind)))
}

/// Actor forward: `(mean, log_std)` in float32, log_std clamped to [-20, 2].
pub fn actor_forward(p: &Params, s: &Tensor, kind: Kind) -> (Tensor, Tensor) {
    let t = &p.tensors;
    let x = encode(&t[0..6], &k(s, kind), kind);
    let x = lin(&x, &t[6], &t[7], kind).relu();
    let x = lin(&x, &t[8], &t[9], kind).relu();
    let mean = lin(&x, &t[10], &t[11], kind).to_kind(Kind::Float);
    let log_std = lin(&x, &t[12], &t[13], kind).to_kind(Kind::Float).clamp(-20.0, 2.0);
    (mean, log_std)
}

/// Reparameterised sample with tanh squashing: `a = tanh(mean + std * noise)` and its log
/// probability with the change-of-variables correction `2 (ln 2 - u - softplus(-2u))`.
pub fn squash(mean: &Tensor, log_std: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
    let u = mean + log_std.exp() * noise;
    let normal = (noise * noise * -0.5) - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let correction = (std::f64::consts::LN_2 - &u - (&u * -2.0).softplus()) * 2.0;
    let log_pi = (normal - correction).sum_dim_intlist(1, true, Kind::Float);
    (u.tanh(), log_pi)
}

/// Twin critic forward: `(q1, q2)` in float32.
pub fn critic_forward(p: &Params, s: &Tensor, a: &Tensor, kind: Kind) -> (Tensor, Tensor) {
    let t = &p.tensors;
    let sk = k(s, kind);
    let ak = k(a, kind);
    let head = |o: usize| {
        let f = encode(&t[o..o + 6], &sk, kind);
        let x = Tensor::cat(&[f, ak.shallow_clone()], 1);
        let x = lin(&x, &t[o + 6], &t[o + 7], kind).relu();
        let x = lin(&x, &t[o + 8], &t[o + 9], kind).relu();
        let x = lin(&x, &t[o + 10], &t[o + 11], kind).relu();
        lin(&x, &t[o + 12], &t[o + 13], kind).to_kind(Kind::Float)
    };
    (head(0), head(14))
}
