//! Networks of the paper (Sect. IV-B), named as the reference names them so its released actors
//! load here and ours load there:
//!
//! ```text
//! encoder: conv1 8x8/4 (32) - conv2 4x4/2 (64) - conv3 3x3/1 (64), ReLU, flatten (3136 at 84x84)
//! actor:   cnn.* ; l1 3136->512 ; l2 512->512 ; mean_layer, log_std_layer 512->1
//! critic:  cnn_1.*, l1_1 (3136+1)->512, l1_2, l1_3 512->512, l1_4 512->1 ; the same as cnn_2, l2_*
//! ```

use policy::weights::NamedTensors;
pub use policy::NetConfig;
use policy::PolicyWeights;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// The weights of an actor, in `NetConfig::actor_shapes` order, at `version`.
pub fn policy_weights(net: &NetConfig, actor: &Params, version: u64) -> PolicyWeights {
    PolicyWeights::new(net, named_values(actor), version)
}

/// Every parameter's name, shape and float32 values.
pub fn named_values(p: &Params) -> NamedTensors {
    p.names.iter().zip(&p.tensors).map(|(n, t)| (n.clone(), t.size(), tensor_values(t))).collect()
}

/// A policy's tensors in parameter order, on `device`.
pub fn to_tensors(w: &PolicyWeights, device: Device) -> Vec<Tensor> {
    w.tensors.iter().map(|(_, s, d)| Tensor::from_slice(d).view(s.as_slice()).to_device(device)).collect()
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
