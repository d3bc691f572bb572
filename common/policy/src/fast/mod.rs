//! One-stack inference on plain `f32` slices, for the camera node and wherever one frame waits
//! for one action: no libtorch, run-time SIMD dispatch.
//!
//! At batch 1 the first fully connected layer (3136 x 512 float32 weights, 6.4 MB) is bound by
//! the bytes it reads. Two things cut them:
//! - its weights are 16-bit integers with one scale per output row (`Q`: 15 bits; 3.2 MB). At 8
//!   bits a policy at a trained weight scale moved by 5e-3; at 15 by about 3e-5 (the tests bound
//!   every kernel at 1e-3 against libtorch);
//! - it is stored by column and only the columns of non-zero inputs are read: the features are a
//!   ReLU's output, and about half of them are zero (`Quant`). The inputs stay float32, each
//!   column's weights are widened to float32 and summed with fused multiply-adds, so nothing is
//!   rounded but the weights. With all inputs non-zero it reads what a dense layer reads.
//!
//! Integer dot products over every column (an earlier form, with 14-bit features and VNNI
//! `vpdpwssd`) read twice the bytes at half sparsity: 0.14 ms against 0.085 on this machine's
//! AVX2 kernel, so no kernel needs VNNI now. l2 (512 x 512) is quantised the same way; the
//! convolutions and the mean layer stay float32. The three convolutions run as direct
//! convolutions (weights transposed so the innermost loop runs over output channels): at batch 1
//! libtorch spends more on dispatch than on the 8 M multiply-adds.
//!
//! Kernels (`Kernel`), chosen at run time, best first, or forced with `EXPO_SIMD`:
//! - `avx512`: AVX-512F, 16-lane convolutions and column sums (`avx512.rs`);
//! - `avx2`: AVX2 + FMA, 8-lane (`avx2.rs`): what the paper's robot CPU (Intel i3-N305, no
//!   AVX-512) runs;
//! - `scalar`: portable Rust, any CPU (below).

/// The quantised layers' column sums for a SIMD kernel of `$lanes` float32 lanes whose module
/// defines `sum_block::<NV>` (outputs `o..o + NV * $lanes` for a group of columns):
/// `sums[r] += val[k] * q[idx[k]][r]` over the listed columns, in their order, `GROUP` columns
/// per pass over the outputs, 8 vectors of outputs in registers at a time.
#[cfg(target_arch = "x86_64")]
macro_rules! column_sums {
    ($feature:literal, $lanes:literal) => {
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn quant_sums(l: &Quant, idx: &[u32], val: &[f32], sums: &mut [f32]) {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            const CHUNK: usize = 8 * $lanes;
            assert!(idx.len() == val.len() && sums.len() >= l.prow && l.prow.is_multiple_of($lanes));
            assert!(l.q.len() >= l.cols * l.prow && idx.iter().all(|&c| (c as usize) < l.cols));
            for (g, (cols, vals)) in idx.chunks(super::GROUP).zip(val.chunks(super::GROUP)).enumerate() {
                // The next group's columns, fetched while this one is summed (measured: 20%
                // faster than leaving it to the hardware prefetcher, which sees a new short
                // stream per column).
                let next = idx.get((g + 1) * super::GROUP..).map_or(&[][..], |r| &r[..r.len().min(super::GROUP)]);
                let mut o = 0;
                // SAFETY: every listed column exists and holds `prow` values, `sums` holds
                // `prow` and `o + NV * lanes <= prow` below; the caller has the features.
                unsafe {
                    while o + CHUNK <= l.prow {
                        for &c in next {
                            let p = l.q.as_ptr().add(c as usize * l.prow + o) as *const i8;
                            for line in 0..CHUNK * 2 / 64 {
                                _mm_prefetch::<_MM_HINT_T0>(p.add(64 * line));
                            }
                        }
                        sum_block::<8>(l, cols, vals, sums.as_mut_ptr().add(o), o);
                        o += CHUNK;
                    }
                    while o < l.prow {
                        sum_block::<1>(l, cols, vals, sums.as_mut_ptr().add(o), o);
                        o += $lanes;
                    }
                }
            }
        }
    };
}

/// Columns summed per pass over the outputs: each pass reads the next stretch of these columns
/// (measured here: 4 columns 0.084 ms for the paper's l1 at half its inputs zero, 8 0.096, 16
/// 0.10; 2 and 3 slower again).
#[cfg(target_arch = "x86_64")]
const GROUP: usize = 4;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

/// One named tensor: name, shape, row-major values (a `PolicyWeights` entry).
type Named = (String, Vec<i64>, Vec<f32>);

/// A float32 layer `y = W x + b`, rows contiguous.
pub(crate) struct Dense {
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) w: Vec<f32>,
    pub(crate) b: Vec<f32>,
}

impl Dense {
    fn new(w: &Named, b: &Named) -> Self {
        Dense { rows: w.1[0] as usize, cols: w.1[1] as usize, w: w.2.clone(), b: b.2.clone() }
    }
}

/// Largest magnitude of a quantised weight: 15 bits (the weights are the layer's bytes; at 8
/// bits a policy at a trained weight scale moved by 5e-3).
pub(crate) const Q: i32 = 32767;
/// Outputs are padded to a multiple of this (one 512-bit vector of float32).
pub(crate) const LANES: usize = 16;

/// A quantised layer stored by column: `y_r = relu(s_r * sum_c x_c q[c][r] + b_r)` with `q`
/// 16-bit integers in [-Q, Q] and one scale per output row. Features stay float32; only the
/// columns of non-zero features (a ReLU's output is mostly zeros) are read, so the bytes read
/// per stack are the non-zero features' columns, not the whole matrix.
pub(crate) struct Quant {
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    /// `rows` rounded up to `LANES`: the length of one stored column.
    pub(crate) prow: usize,
    /// Column-major: column `c` is `q[c * prow..(c + 1) * prow]` (padding rows zero).
    pub(crate) q: Vec<i16>,
    pub(crate) scale: Vec<f32>,
    pub(crate) b: Vec<f32>,
}

impl Quant {
    fn new(w: &Named, b: &Named) -> Self {
        let (rows, cols) = (w.1[0] as usize, w.1[1] as usize);
        let prow = rows.div_ceil(LANES) * LANES;
        let wf = &w.2;
        let mut q = vec![0i16; cols * prow];
        let mut scale = vec![0f32; rows];
        for r in 0..rows {
            let row = &wf[r * cols..(r + 1) * cols];
            let m = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let sc = if m > 0.0 { m / Q as f32 } else { 1.0 };
            scale[r] = sc;
            for (c, &v) in row.iter().enumerate() {
                q[c * prow + r] = (v / sc).round().clamp(-Q as f32, Q as f32) as i16;
            }
        }
        Quant { rows, cols, prow, q, scale, b: b.2.clone() }
    }

    /// `out = relu(scale * acc + b)` for the accumulated sums.
    fn finish(&self, acc: &[f32], out: &mut [f32]) {
        for (r, o) in out.iter_mut().enumerate().take(self.rows) {
            *o = (acc[r] * self.scale[r] + self.b[r]).max(0.0);
        }
    }
}

/// A float32 convolution (valid padding) with its weights as `[cin][k][k][cout]`.
pub(crate) struct Conv {
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    pub(crate) k: usize,
    pub(crate) stride: usize,
    pub(crate) wt: Vec<f32>,
    pub(crate) b: Vec<f32>,
}

impl Conv {
    fn new(w: &Named, b: &Named, stride: usize) -> Self {
        let (cout, cin, k) = (w.1[0] as usize, w.1[1] as usize, w.1[2] as usize);
        let wf = &w.2;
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
        Conv { cin, cout, k, stride, wt, b: b.2.clone() }
    }

    pub(crate) fn out_side(&self, side: usize) -> usize {
        (side - self.k) / self.stride + 1
    }
}

/// Which SIMD code runs the one-stack inference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// AVX-512F (with AVX2 and FMA).
    Avx512,
    /// AVX2 and FMA.
    Avx2,
    /// Portable code for any CPU.
    Scalar,
}

/// The environment variable that forces a kernel: `avx512`, `avx2` or `scalar`.
pub const SIMD_ENV: &str = "EXPO_SIMD";

impl Kernel {
    /// Best first.
    pub const ALL: [Kernel; 3] = [Kernel::Avx512, Kernel::Avx2, Kernel::Scalar];

    /// The name `EXPO_SIMD` takes.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
            Kernel::Scalar => "scalar",
        }
    }

    pub fn parse(s: &str) -> Result<Kernel, String> {
        Kernel::ALL
            .into_iter()
            .find(|k| k.name() == s.trim())
            .ok_or_else(|| format!("`{s}`: expected one of avx512, avx2, scalar"))
    }

    /// Whether this CPU can run the kernel.
    pub fn available(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Kernel::Avx512 => has!("avx512f") && has!("avx2") && has!("fma"),
                Kernel::Avx2 => has!("avx2") && has!("fma"),
                Kernel::Scalar => true,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Kernel::Scalar
        }
    }

    /// The best kernel this CPU runs.
    pub fn best() -> Kernel {
        Kernel::ALL.into_iter().find(|k| k.available()).unwrap_or(Kernel::Scalar)
    }

    /// `EXPO_SIMD` when set (an error when it names a kernel this CPU cannot run, or none), else
    /// the best.
    pub fn from_env() -> Result<Kernel, String> {
        match std::env::var(SIMD_ENV) {
            Ok(v) if !v.trim().is_empty() => {
                let k = Kernel::parse(&v).map_err(|e| format!("{SIMD_ENV}={e}"))?;
                if !k.available() {
                    return Err(format!("{SIMD_ENV}={v}: this CPU cannot run the {} kernel", k.name()));
                }
                Ok(k)
            }
            _ => Ok(Kernel::best()),
        }
    }
}

/// The actor's layers on the fast path: convolutions float32, l1 and l2 with 16-bit integer
/// weights over their non-zero float32 inputs, the mean float32.
pub struct FastHead {
    kernel: Kernel,
    convs: Vec<Conv>,
    /// Activations after each convolution (channels, rows, columns).
    acts: Vec<Vec<f32>>,
    acc: Vec<f32>,
    l1: Quant,
    l2: Quant,
    mean: Dense,
    /// The non-zero inputs of a quantised layer (indices, values) and its sums.
    nz_idx: Vec<u32>,
    nz_val: Vec<f32>,
    sums: Vec<f32>,
    l1_nz: usize,
    h1: Vec<f32>,
    h2: Vec<f32>,
}

/// Checks that `t` has `dims` dimensions and a bias of its first dimension beside it.
fn check_layer(w: &Named, b: &Named, dims: usize) -> Result<(), String> {
    let numel: i64 = w.1.iter().product();
    if w.1.len() != dims || w.1.iter().any(|&d| d <= 0) || numel as usize != w.2.len() {
        return Err(format!("`{}`: shape {:?} for {} values, expected {dims}-D", w.0, w.1, w.2.len()));
    }
    if b.1 != [w.1[0]] || b.2.len() != w.1[0] as usize {
        return Err(format!("`{}`: shape {:?}, expected [{}]", b.0, b.1, w.1[0]));
    }
    Ok(())
}

impl FastHead {
    /// Built from an actor's parameters (order of `NetConfig::actor_shapes`, e.g. a
    /// `PolicyWeights`'s tensors) to run on `kernel`; an error when the CPU cannot run it or the
    /// tensors do not chain into an actor.
    pub fn new(actor: &[(String, Vec<i64>, Vec<f32>)], kernel: Kernel) -> Result<Self, String> {
        if !kernel.available() {
            return Err(format!("this CPU cannot run the {} kernel", kernel.name()));
        }
        if actor.len() < 12 {
            return Err(format!("{} tensors, an actor has at least 12", actor.len()));
        }
        let t = actor;
        for (i, dims) in [(0, 4), (2, 4), (4, 4), (6, 2), (8, 2), (10, 2)] {
            check_layer(&t[i], &t[i + 1], dims)?;
        }
        for i in [2, 4] {
            if t[i].1[1] != t[i - 2].1[0] || t[i].1[2] != t[i].1[3] {
                return Err(format!("`{}`: shape {:?} does not follow `{}`", t[i].0, t[i].1, t[i - 2].0));
            }
        }
        if t[0].1[2] != t[0].1[3] || t[8].1[1] != t[6].1[0] || t[10].1[1] != t[8].1[0] || t[10].1[0] != 1 {
            return Err("the fully connected layers do not chain into one output".into());
        }
        let convs = vec![Conv::new(&t[0], &t[1], 4), Conv::new(&t[2], &t[3], 2), Conv::new(&t[4], &t[5], 1)];
        let l1 = Quant::new(&t[6], &t[7]);
        let l2 = Quant::new(&t[8], &t[9]);
        let mean = Dense::new(&t[10], &t[11]);
        let acc = vec![0.0; convs.iter().map(|c| c.cout).max().unwrap_or(0)];
        Ok(FastHead {
            kernel,
            acts: vec![Vec::new(); convs.len()],
            convs,
            acc,
            nz_idx: Vec::with_capacity(l1.cols.max(l2.cols)),
            nz_val: Vec::with_capacity(l1.cols.max(l2.cols)),
            sums: vec![0.0; l1.prow.max(l2.prow)],
            l1_nz: 0,
            h1: vec![0.0; l1.rows],
            h2: vec![0.0; l2.rows],
            l1,
            l2,
            mean,
        })
    }

    /// `new` with `Kernel::from_env()`: `EXPO_SIMD`, else the best this CPU runs.
    pub fn best(actor: &[(String, Vec<i64>, Vec<f32>)]) -> Result<Self, String> {
        Self::new(actor, Kernel::from_env()?)
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// How many of the first fully connected layer's inputs were non-zero in the last
    /// `forward` or `mean`, and how many it has: the share of its weights that were read.
    pub fn l1_nonzero(&self) -> (usize, usize) {
        (self.l1_nz, self.l1.cols)
    }

    /// What runs, in words (the kernel's name).
    pub fn describe(&self) -> &'static str {
        self.kernel.name()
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
            if side < c.k {
                return None;
            }
            let os = c.out_side(side);
            let mut out = std::mem::take(&mut self.acts[i]);
            out.resize(c.cout * os * os, 0.0);
            let input: &[f32] = if i == 0 { stack } else { &self.acts[i - 1] };
            match self.kernel {
                // SAFETY: `new` checked that this CPU has the kernel's features.
                #[cfg(target_arch = "x86_64")]
                Kernel::Avx512 => unsafe { avx512::conv_relu(c, input, side, &mut self.acc, &mut out) },
                // SAFETY: as above.
                #[cfg(target_arch = "x86_64")]
                Kernel::Avx2 => unsafe { avx2::conv_relu(c, input, side, &mut self.acc, &mut out) },
                _ => scalar::conv_relu(c, input, side, &mut self.acc, &mut out),
            }
            self.acts[i] = out;
            side = os;
        }
        let features = std::mem::take(&mut self.acts[self.convs.len() - 1]);
        let m = (features.len() == self.l1.cols).then(|| self.mean(&features));
        self.acts[self.convs.len() - 1] = features;
        m
    }

    /// The action's pre-tanh mean from the encoder's flattened features (as many as the
    /// network takes; `forward` checks that).
    pub fn mean(&mut self, features: &[f32]) -> f32 {
        assert_eq!(features.len(), self.l1.cols, "feature size fixed at construction");
        let mut h1 = std::mem::take(&mut self.h1);
        let mut h2 = std::mem::take(&mut self.h2);
        self.quant_layer(true, features, &mut h1);
        self.quant_layer(false, &h1, &mut h2);
        let mut out = [0f32; 1];
        match self.kernel {
            // SAFETY: `new` checked that this CPU has the kernel's features.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 | Kernel::Avx2 => unsafe { avx2::dense_layer(&self.mean, &h2, &mut out, false) },
            _ => scalar::dense_layer(&self.mean, &h2, &mut out, false),
        }
        (self.h1, self.h2) = (h1, h2);
        out[0]
    }

    /// One quantised layer (`l1` when `first`, else `l2`) and ReLU on this head's kernel: the
    /// non-zero inputs listed, their columns summed, the scales and biases applied.
    fn quant_layer(&mut self, first: bool, x: &[f32], out: &mut [f32]) {
        let l = if first { &self.l1 } else { &self.l2 };
        let (idx, val, sums) = (&mut self.nz_idx, &mut self.nz_val, &mut self.sums[..l.prow]);
        idx.clear();
        val.clear();
        for (c, &v) in x.iter().enumerate().take(l.cols) {
            if v != 0.0 {
                idx.push(c as u32);
                val.push(v);
            }
        }
        if first {
            self.l1_nz = idx.len();
        }
        sums.fill(0.0);
        match self.kernel {
            // SAFETY (x86 arms): `new` checked that this CPU has the kernel's features.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { avx512::quant_sums(l, idx, val, sums) },
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { avx2::quant_sums(l, idx, val, sums) },
            _ => scalar::quant_sums(l, idx, val, sums),
        }
        l.finish(sums, out);
    }
}

/// Portable kernels: plain loops (the compiler vectorises what the baseline target allows).
mod scalar {
    use super::{Conv, Dense, Quant};

    /// `sums[r] += val[k] * q[idx[k]][r]` over the listed columns, in their order.
    pub(super) fn quant_sums(l: &Quant, idx: &[u32], val: &[f32], sums: &mut [f32]) {
        for (&c, &v) in idx.iter().zip(val) {
            let col = &l.q[c as usize * l.prow..][..l.prow];
            for (s, &q) in sums.iter_mut().zip(col) {
                *s += v * q as f32;
            }
        }
    }

    pub(super) fn dense_layer(l: &Dense, x: &[f32], out: &mut [f32], relu: bool) {
        for (r, o) in out.iter_mut().enumerate().take(l.rows) {
            let row = &l.w[r * l.cols..(r + 1) * l.cols];
            // Eight partial sums (no fused multiply-add: without FMA hardware it is a libm call).
            let mut acc = [0f32; 8];
            for (w8, x8) in row.chunks_exact(8).zip(x.chunks_exact(8)) {
                for k in 0..8 {
                    acc[k] += w8[k] * x8[k];
                }
            }
            let tail: f32 =
                row.chunks_exact(8).remainder().iter().zip(x.chunks_exact(8).remainder()).map(|(a, b)| a * b).sum();
            let y = acc.iter().sum::<f32>() + tail + l.b[r];
            *o = if relu { y.max(0.0) } else { y };
        }
    }

    /// Any channel count; accumulators over the output channels in `acc`.
    pub(super) fn conv_relu(c: &Conv, x: &[f32], side: usize, acc: &mut [f32], out: &mut [f32]) {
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
                                *a += wv * v;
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
}

#[cfg(test)]
mod tests {
    use super::{FastHead, Kernel};
    use crate::NetConfig;
    use rand::{Rng, SeedableRng};
    use std::io::Write;

    /// Straight to the process's stderr: `eprintln!` in a passing test is captured and never
    /// shown, so a kernel this CPU cannot check would pass silently.
    fn not_checked(k: Kernel) {
        let _ = writeln!(std::io::stderr(), "!!! NOT CHECKED: this CPU cannot run the {} kernel", k.name());
    }

    /// An actor of `net`'s shapes with weights uniform in +-`scale` / sqrt(fan-in).
    fn actor(net: &NetConfig, seed: u64) -> Vec<(String, Vec<i64>, Vec<f32>)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        net.actor_shapes()
            .unwrap()
            .into_iter()
            .map(|(n, s)| {
                let fan_in: i64 = if s.len() > 1 { s[1..].iter().product() } else { 16 };
                let b = 2.5 / (fan_in as f32).sqrt();
                let len = s.iter().product::<i64>() as usize;
                (n, s, (0..len).map(|_| rng.gen_range(-b..b)).collect())
            })
            .collect()
    }

    #[test]
    fn every_kernel_agrees_with_the_portable_one_on_odd_sizes() {
        // Channel counts that take every conv path (8, 16, a multiple of 32, other), hidden
        // sizes that leave padding.
        for (channels, hidden) in [([8, 16, 32], 20), ([24, 40, 64], 37), ([16, 32, 48], 33)] {
            let net = NetConfig { input: 44, frames: 3, channels, hidden };
            let t = actor(&net, 7);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
            let stacks: Vec<Vec<f32>> = (0..4).map(|_| (0..3 * 44 * 44).map(|_| rng.gen::<f32>()).collect()).collect();
            let mut scalar = FastHead::new(&t, Kernel::Scalar).unwrap();
            let want: Vec<f32> = stacks.iter().map(|s| scalar.forward(s, 44).unwrap()).collect();
            for k in Kernel::ALL.into_iter().filter(|k| *k != Kernel::Scalar) {
                if !k.available() {
                    not_checked(k);
                    continue;
                }
                let mut h = FastHead::new(&t, k).unwrap();
                for (s, w) in stacks.iter().zip(&want) {
                    let got = h.forward(s, 44).unwrap();
                    assert!((got - w).abs() <= 1e-4 * w.abs().max(1.0), "{}: {got} vs {w} ({channels:?})", k.name());
                }
            }
            // A stack of the wrong size is refused, not read out of bounds.
            assert_eq!(scalar.forward(&stacks[0][1..], 44), None);
        }
    }

    /// The fully connected part in float64 from the unquantised tensors: relu(l1), relu(l2), mean.
    fn dense_reference(t: &[(String, Vec<i64>, Vec<f32>)], x: &[f32]) -> f64 {
        let layer = |w: &(String, Vec<i64>, Vec<f32>), b: &(String, Vec<i64>, Vec<f32>), x: &[f64], relu: bool| {
            let (rows, cols) = (w.1[0] as usize, w.1[1] as usize);
            (0..rows)
                .map(|r| {
                    let y = b.2[r] as f64 + (0..cols).map(|c| w.2[r * cols + c] as f64 * x[c]).sum::<f64>();
                    if relu {
                        y.max(0.0)
                    } else {
                        y
                    }
                })
                .collect::<Vec<f64>>()
        };
        let x: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let h1 = layer(&t[6], &t[7], &x, true);
        let h2 = layer(&t[8], &t[9], &h1, true);
        layer(&t[10], &t[11], &h2, false)[0]
    }

    #[test]
    fn the_column_sums_read_only_non_zero_inputs_and_match_a_dense_float64_layer() {
        // Features as a ReLU leaves them: none, some (half, and one) or all non-zero. Sizes
        // that leave padding rows (hidden 37).
        let net = NetConfig { input: 44, frames: 3, channels: [8, 16, 32], hidden: 37 };
        let t = actor(&net, 3);
        let cols = t[6].1[1] as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut one = vec![0f32; cols];
        one[cols / 3] = 2.0;
        let cases = [
            ("all zero", vec![0f32; cols], 0),
            ("one", one, 1),
            (
                "half",
                (0..cols).map(|c| if c % 2 == 0 { rng.gen_range(0.1..2.0) } else { 0.0 }).collect(),
                cols.div_ceil(2),
            ),
            ("all", (0..cols).map(|_| rng.gen_range(0.1..2.0)).collect(), cols),
        ];
        for k in Kernel::ALL {
            if !k.available() {
                not_checked(k);
                continue;
            }
            let mut h = FastHead::new(&t, k).unwrap();
            for (what, x, nz) in &cases {
                let got = h.mean(x) as f64;
                let want = dense_reference(&t, x);
                assert!((got - want).abs() <= 1e-4 * want.abs().max(1.0), "{} {what}: {got} vs {want}", k.name());
                assert_eq!(h.l1_nonzero(), (*nz, cols), "{} {what}", k.name());
            }
        }
    }

    #[test]
    fn kernels_parse_and_refuse_what_they_cannot_run() {
        assert_eq!(Kernel::parse("avx2"), Ok(Kernel::Avx2));
        assert!(Kernel::parse("sse9").unwrap_err().contains("avx512, avx2, scalar"));
        assert!(Kernel::Scalar.available());
        let net = NetConfig { input: 44, frames: 3, channels: [8, 16, 16], hidden: 8 };
        let t = actor(&net, 1);
        for k in Kernel::ALL.into_iter().filter(|k| !k.available()) {
            assert!(FastHead::new(&t, k).is_err());
        }
        // Tensors that do not chain into an actor are an error, not a panic.
        let mut bad = t.clone();
        bad[8].1 = vec![8, 9];
        assert!(FastHead::new(&bad, Kernel::Scalar).is_err());
        assert!(FastHead::new(&t[..5], Kernel::Scalar).is_err());
    }
}
