//! A fast one-stack inference path for the actor's fully connected layers, for the camera and
//! the actors, where every frame waits for it.
//!
//! At batch 1 the first layer (3136 x 512 float32 weights, 6.4 MB) is bound by memory bandwidth:
//! it cannot stay in a 2 MB L2 cache and reading it from L3 takes about 0.27 ms here, more than
//! half the per-frame budget. Quantised to int8 per output row (1.6 MB, it stays in L2) with the
//! ReLU features quantised to u8 per stack, it runs as AVX-512 VNNI dot products in a few
//! microseconds. The other layers stay float32. This is PyTorch's "dynamic quantisation" of
//! Linear layers, written out; the actions differ from the exact float32 path by rounding only
//! (the tests bound it). CPUs without AVX-512 VNNI use the exact path.

use super::nets::{tensor_values as data, Params};
use tch::Tensor;

/// A float32 layer `y = W x + b`, rows contiguous.
struct Dense {
    rows: usize,
    cols: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Dense {
    fn new(w: &Tensor, b: &Tensor) -> Self {
        let s = w.size();
        Dense { rows: s[0] as usize, cols: s[1] as usize, w: data(w), b: data(b) }
    }
}

/// An int8 layer: `y_r = s_x * s_r * sum_c q_x[c] q_w[r, c] + b_r`, columns padded to 64.
struct Quant {
    rows: usize,
    cols: usize,
    padded: usize,
    q: Vec<i8>,
    scale: Vec<f32>,
    b: Vec<f32>,
}

impl Quant {
    fn new(w: &Tensor, b: &Tensor) -> Self {
        let s = w.size();
        let (rows, cols) = (s[0] as usize, s[1] as usize);
        let padded = cols.div_ceil(64) * 64;
        let wf = data(w);
        let mut q = vec![0i8; rows * padded];
        let mut scale = vec![0f32; rows];
        for r in 0..rows {
            let row = &wf[r * cols..(r + 1) * cols];
            let m = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let sc = if m > 0.0 { m / 127.0 } else { 1.0 };
            scale[r] = sc;
            for (d, &v) in q[r * padded..r * padded + cols].iter_mut().zip(row) {
                *d = (v / sc).round().clamp(-127.0, 127.0) as i8;
            }
        }
        Quant { rows, cols, padded, q, scale, b: data(b) }
    }
}

/// The actor's fully connected head on the fast path: l1 int8, l2 and the mean layer float32.
pub struct FastHead {
    l1: Quant,
    l2: Dense,
    mean: Dense,
    qx: Vec<u8>,
    h1: Vec<f32>,
    h2: Vec<f32>,
}

/// Whether this CPU runs the fast path.
pub fn supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vnni")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl FastHead {
    /// Built from an actor's parameters (order of `NetConfig::actor_shapes`); `None` when the
    /// CPU lacks AVX-512 VNNI.
    pub fn new(actor: &Params) -> Option<Self> {
        if !supported() {
            return None;
        }
        let t = &actor.tensors;
        let l1 = Quant::new(&t[6], &t[7]);
        let l2 = Dense::new(&t[8], &t[9]);
        let mean = Dense::new(&t[10], &t[11]);
        Some(FastHead { qx: vec![0; l1.padded], h1: vec![0.0; l1.rows], h2: vec![0.0; l2.rows], l1, l2, mean })
    }

    /// The action's pre-tanh mean from the encoder's flattened features.
    pub fn mean(&mut self, features: &[f32]) -> f32 {
        assert_eq!(features.len(), self.l1.cols, "feature size fixed at construction");
        // Features come out of a ReLU: non-negative, quantised to u8 with one scale.
        let m = features.iter().fold(0f32, |m, &v| m.max(v));
        let sx = if m > 0.0 { m / 255.0 } else { 1.0 };
        for (d, &v) in self.qx.iter_mut().zip(features) {
            *d = (v / sx).round().clamp(0.0, 255.0) as u8;
        }
        // SAFETY: `new` only succeeds where the CPU has the features these functions enable.
        unsafe {
            quant_layer(&self.l1, &self.qx, sx, &mut self.h1);
            dense_layer(&self.l2, &self.h1, &mut self.h2, true);
            let mut out = [0f32; 1];
            dense_layer(&self.mean, &self.h2, &mut out, false);
            out[0]
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn quant_layer(l: &Quant, qx: &[u8], sx: f32, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let chunks = l.padded / 64;
    for (r, o) in out.iter_mut().enumerate().take(l.rows) {
        let row = &l.q[r * l.padded..(r + 1) * l.padded];
        // SAFETY: both slices hold `padded` = 64 * chunks bytes.
        let acc = unsafe {
            let mut acc = _mm512_setzero_si512();
            for c in 0..chunks {
                let a = _mm512_loadu_si512(qx.as_ptr().add(64 * c) as *const __m512i);
                let w = _mm512_loadu_si512(row.as_ptr().add(64 * c) as *const __m512i);
                acc = _mm512_dpbusd_epi32(acc, a, w);
            }
            _mm512_reduce_add_epi32(acc)
        };
        *o = (acc as f32 * sx * l.scale[r] + l.b[r]).max(0.0);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dense_layer(l: &Dense, x: &[f32], out: &mut [f32], relu: bool) {
    for (r, o) in out.iter_mut().enumerate().take(l.rows) {
        let row = &l.w[r * l.cols..(r + 1) * l.cols];
        // Eight partial sums let the compiler vectorise the dot product.
        let mut acc = [0f32; 8];
        for (w8, x8) in row.chunks_exact(8).zip(x.chunks_exact(8)) {
            for k in 0..8 {
                acc[k] = w8[k].mul_add(x8[k], acc[k]);
            }
        }
        let tail: f32 =
            row.chunks_exact(8).remainder().iter().zip(x.chunks_exact(8).remainder()).map(|(a, b)| a * b).sum();
        let y = acc.iter().sum::<f32>() + tail + l.b[r];
        *o = if relu { y.max(0.0) } else { y };
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn quant_layer(_: &Quant, _: &[u8], _: f32, _: &mut [f32]) {
    unreachable!("FastHead::new refuses CPUs without AVX-512 VNNI")
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn dense_layer(_: &Dense, _: &[f32], _: &mut [f32], _: bool) {
    unreachable!("FastHead::new refuses CPUs without AVX-512 VNNI")
}
