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
//!
//! The three convolutions run here too, as direct convolutions in float32 (weights transposed so
//! the innermost loop runs over output channels, 16 at a time): at batch 1 libtorch spends more
//! on dispatch and layout than on the 8 M multiply-adds.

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

/// A float32 convolution (valid padding) with its weights as `[cin][k][k][cout]`.
struct Conv {
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    wt: Vec<f32>,
    b: Vec<f32>,
}

impl Conv {
    fn new(w: &Tensor, b: &Tensor, stride: usize) -> Self {
        let s = w.size();
        let (cout, cin, k) = (s[0] as usize, s[1] as usize, s[2] as usize);
        let wf = data(w);
        let mut wt = vec![0f32; wf.len()];
        for co in 0..cout {
            for ci in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        wt[((ci * k + ky) * k + kx) * cout + co] = wf[((co * cin + ci) * k + ky) * k + kx];
                    }
                }
            }
        }
        Conv { cin, cout, k, stride, wt, b: data(b) }
    }

    fn out_side(&self, side: usize) -> usize {
        (side - self.k) / self.stride + 1
    }
}

/// The actor's layers on the fast path: convolutions float32, l1 int8, l2 and mean float32.
pub struct FastHead {
    convs: Vec<Conv>,
    /// Activations after each convolution (channels, rows, columns).
    acts: Vec<Vec<f32>>,
    acc: Vec<f32>,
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
        let convs = vec![Conv::new(&t[0], &t[1], 4), Conv::new(&t[2], &t[3], 2), Conv::new(&t[4], &t[5], 1)];
        let l1 = Quant::new(&t[6], &t[7]);
        let l2 = Dense::new(&t[8], &t[9]);
        let mean = Dense::new(&t[10], &t[11]);
        let acc = vec![0.0; convs.iter().map(|c| c.cout).max().unwrap_or(0)];
        Some(FastHead {
            acts: vec![Vec::new(); convs.len()],
            convs,
            acc,
            qx: vec![0; l1.padded],
            h1: vec![0.0; l1.rows],
            h2: vec![0.0; l2.rows],
            l1,
            l2,
            mean,
        })
    }

    /// The action's pre-tanh mean for one stack (`frames x side x side`, oldest frame first);
    /// `None` when the stack's size does not fit the network.
    pub fn forward(&mut self, stack: &[f32], side: usize) -> Option<f32> {
        if self.convs.is_empty() || stack.len() != self.convs[0].cin * side * side {
            return None;
        }
        let mut side = side;
        for i in 0..self.convs.len() {
            let c = &self.convs[i];
            let os = c.out_side(side);
            let mut out = std::mem::take(&mut self.acts[i]);
            out.resize(c.cout * os * os, 0.0);
            let input: &[f32] = if i == 0 { stack } else { &self.acts[i - 1] };
            // SAFETY: `new` only succeeds where the CPU has AVX-512 (and FMA).
            unsafe { conv_relu(c, input, side, &mut self.acc, &mut out) };
            self.acts[i] = out;
            side = os;
        }
        let features = std::mem::take(&mut self.acts[self.convs.len() - 1]);
        let m = (features.len() == self.l1.cols).then(|| self.mean(&features));
        self.acts[self.convs.len() - 1] = features;
        m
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

/// One convolution and ReLU, `x` of `cin x side x side` into `out` of `cout x os x os`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn conv_relu(c: &Conv, x: &[f32], side: usize, acc: &mut [f32], out: &mut [f32]) {
    // Output channels as a compile-time width keep the accumulators in registers; four output
    // positions at a time reuse each weight vector four times.
    // SAFETY (all arms): the caller's CPU has the features enabled here.
    unsafe {
        match c.cout {
            16 => conv_rows::<16>(c, x, side, out),
            32 => conv_rows::<32>(c, x, side, out),
            64 => conv_rows::<64>(c, x, side, out),
            // (other widths)
            _ => conv_any(c, x, side, acc, out),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn conv_rows<const C: usize>(c: &Conv, x: &[f32], side: usize, out: &mut [f32]) {
    let os = c.out_side(side);
    for oy in 0..os {
        let mut ox = 0;
        // SAFETY: the caller's CPU has AVX-512; the blocks stay inside `x`, `wt` and `out`.
        unsafe {
            while ox + 4 <= os {
                match C {
                    16 => conv_block::<1, 4>(c, x, side, oy, ox, out, os),
                    32 => conv_block::<2, 4>(c, x, side, oy, ox, out, os),
                    _ => conv_block::<4, 4>(c, x, side, oy, ox, out, os),
                }
                ox += 4;
            }
            while ox < os {
                match C {
                    16 => conv_block::<1, 1>(c, x, side, oy, ox, out, os),
                    32 => conv_block::<2, 1>(c, x, side, oy, ox, out, os),
                    _ => conv_block::<4, 1>(c, x, side, oy, ox, out, os),
                }
                ox += 1;
            }
        }
    }
}

/// `P` output positions along a row, `16 * NV` output channels, accumulators in registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline]
unsafe fn conv_block<const NV: usize, const P: usize>(
    c: &Conv,
    x: &[f32],
    side: usize,
    oy: usize,
    ox0: usize,
    out: &mut [f32],
    os: usize,
) {
    use std::arch::x86_64::*;
    let cout = 16 * NV;
    debug_assert_eq!(cout, c.cout);
    let last = (c.cin - 1) * side * side + (oy * c.stride + c.k - 1) * side + (ox0 + P - 1) * c.stride + c.k;
    assert!(last <= x.len() && c.wt.len() == c.cin * c.k * c.k * cout && c.b.len() == cout);
    assert!((NV * 16 - 1) * os * os + oy * os + ox0 + P <= out.len());
    // SAFETY: every index below is within the bounds asserted above.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); NV]; P];
        for a in acc.iter_mut() {
            for (j, v) in a.iter_mut().enumerate() {
                *v = _mm512_loadu_ps(c.b.as_ptr().add(16 * j));
            }
        }
        let xp = x.as_ptr();
        let wp = c.wt.as_ptr();
        for ci in 0..c.cin {
            for ky in 0..c.k {
                let base = (ci * side + oy * c.stride + ky) * side + ox0 * c.stride;
                let wrow = wp.add((ci * c.k + ky) * c.k * cout);
                for kx in 0..c.k {
                    let mut w = [_mm512_setzero_ps(); NV];
                    for (j, wv) in w.iter_mut().enumerate() {
                        *wv = _mm512_loadu_ps(wrow.add(kx * cout + 16 * j));
                    }
                    for (p, a) in acc.iter_mut().enumerate() {
                        let v = _mm512_set1_ps(*xp.add(base + p * c.stride + kx));
                        for j in 0..NV {
                            a[j] = _mm512_fmadd_ps(w[j], v, a[j]);
                        }
                    }
                }
            }
        }
        let mut tmp = [0f32; 16];
        for (p, a) in acc.iter().enumerate() {
            for (j, v) in a.iter().enumerate() {
                _mm512_storeu_ps(tmp.as_mut_ptr(), _mm512_max_ps(*v, _mm512_setzero_ps()));
                for (l, &t) in tmp.iter().enumerate() {
                    *out.get_unchecked_mut((16 * j + l) * os * os + oy * os + ox0 + p) = t;
                }
            }
        }
    }
}

/// Any channel count (slower: accumulators in memory).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn conv_any(c: &Conv, x: &[f32], side: usize, acc: &mut [f32], out: &mut [f32]) {
    let os = c.out_side(side);
    let acc = &mut acc[..c.cout];
    for oy in 0..os {
        for ox in 0..os {
            acc.copy_from_slice(&c.b);
            for ci in 0..c.cin {
                for ky in 0..c.k {
                    let start = (ci * side + oy * c.stride + ky) * side + ox * c.stride;
                    let row = &x[start..start + c.k];
                    let wrow = &c.wt[(ci * c.k + ky) * c.k * c.cout..][..c.k * c.cout];
                    for (kx, &v) in row.iter().enumerate() {
                        let w = &wrow[kx * c.cout..(kx + 1) * c.cout];
                        for (a, &wv) in acc.iter_mut().zip(w) {
                            *a = wv.mul_add(v, *a);
                        }
                    }
                }
            }
            for (o, &a) in acc.iter().enumerate() {
                out[o * os * os + oy * os + ox] = a.max(0.0);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn conv_relu(_: &Conv, _: &[f32], _: usize, _: &mut [f32], _: &mut [f32]) {
    unreachable!("FastHead::new refuses CPUs without AVX-512 VNNI")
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
