//! One-stack inference on plain `f32` slices, for the camera node and wherever one frame waits
//! for one action: no libtorch, run-time SIMD dispatch.
//!
//! At batch 1 the first fully connected layer (3136 x 512 float32 weights, 6.4 MB) is bound by
//! memory bandwidth. Quantised to 16-bit integers per output row (3.2 MB, half the bytes; see
//! `Q`), with the ReLU features quantised per stack the same way, it is integer dot products
//! (VNNI `vpdpwssd` where the CPU has it). This is PyTorch's "dynamic quantisation" of Linear
//! layers, written out, at 14 bits rather than 8: at 8 bits a policy at a trained weight scale
//! moved by 5e-3; at 14 by about 1e-4 (the tests bound every kernel at 1e-3). l2 is quantised
//! the same way (half its 1 MB); the convolutions and the mean layer stay float32.
//! The three convolutions run as direct convolutions (weights transposed so the innermost loop
//! runs over output channels): at batch 1 libtorch spends more on dispatch than on the 8 M
//! multiply-adds.
//!
//! Kernels (`Kernel`), chosen at run time, best first, or forced with `EXPO_SIMD`:
//! - `avx512`: AVX-512F/BW/VNNI, 16-lane convolutions, 32-pair VNNI dot products (`avx512.rs`);
//! - `avx2`: AVX2 + FMA, 8-lane convolutions; the quantised layer with AVX-VNNI where present (the
//!   paper's i3-N305 has it), else widened 16-bit multiply-adds (`avx2.rs`);
//! - `scalar`: portable Rust, any CPU (below).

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

/// Largest magnitude of a quantised weight or feature. Products of two are at most `Q^2`, and
/// the SIMD kernels add 16 of them per 32-bit lane before moving the sum to float32:
/// `16 * 11585^2 = 2 147 395 600 < 2^31`, so no sum can overflow whatever the input.
pub(crate) const Q: i32 = 11585;
/// Column blocks (of 32 values) a kernel accumulates in 32-bit integers before a flush.
pub(crate) const FLUSH_BLOCKS: usize = 8;
/// Columns per block (one 512-bit vector of 16-bit values).
pub(crate) const BLOCK: usize = 32;

/// A quantised layer: `y_r = s_x * s_r * sum_c q_x[c] q_w[r, c] + b_r` with 16-bit integers in
/// [-Q, Q] (about 14 bits each; at a trained scale the action moves by about 1e-4, where 8-bit
/// weights and features moved it by 5e-3), columns padded to `BLOCK`.
pub(crate) struct Quant {
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) padded: usize,
    pub(crate) q: Vec<i16>,
    pub(crate) scale: Vec<f32>,
    pub(crate) b: Vec<f32>,
}

impl Quant {
    fn new(w: &Named, b: &Named) -> Self {
        let (rows, cols) = (w.1[0] as usize, w.1[1] as usize);
        let padded = cols.div_ceil(BLOCK) * BLOCK;
        let wf = &w.2;
        let mut q = vec![0i16; rows * padded];
        let mut scale = vec![0f32; rows];
        for r in 0..rows {
            let row = &wf[r * cols..(r + 1) * cols];
            let m = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let sc = if m > 0.0 { m / Q as f32 } else { 1.0 };
            scale[r] = sc;
            for (d, &v) in q[r * padded..r * padded + cols].iter_mut().zip(row) {
                *d = (v / sc).round().clamp(-Q as f32, Q as f32) as i16;
            }
        }
        Quant { rows, cols, padded, q, scale, b: b.2.clone() }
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
    /// AVX-512F, AVX-512BW, AVX-512 VNNI (with AVX2 and FMA).
    Avx512,
    /// AVX2 and FMA; AVX-VNNI for the quantised layer where the CPU has it.
    Avx2,
    /// The AVX2 kernel without AVX-VNNI even where the CPU has it (what an AVX2 CPU without
    /// VNNI runs; there so that path is tested and timed on any AVX2 machine).
    Avx2NoVnni,
    /// Portable code for any CPU.
    Scalar,
}

/// The environment variable that forces a kernel: `avx512`, `avx2`, `avx2-novnni` or `scalar`.
pub const SIMD_ENV: &str = "EXPO_SIMD";

impl Kernel {
    /// Best first.
    pub const ALL: [Kernel; 4] = [Kernel::Avx512, Kernel::Avx2, Kernel::Avx2NoVnni, Kernel::Scalar];

    /// The name `EXPO_SIMD` takes.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
            Kernel::Avx2NoVnni => "avx2-novnni",
            Kernel::Scalar => "scalar",
        }
    }

    /// What runs, in words: the name, plus `+avx-vnni` when the AVX2 kernel's quantised layer uses it.
    pub fn describe(self) -> &'static str {
        match self {
            Kernel::Avx2 if has_avx_vnni() => "avx2+avx-vnni",
            k => k.name(),
        }
    }

    pub fn parse(s: &str) -> Result<Kernel, String> {
        Kernel::ALL
            .into_iter()
            .find(|k| k.name() == s.trim())
            .ok_or_else(|| format!("`{s}`: expected one of avx512, avx2, avx2-novnni, scalar"))
    }

    /// Whether this CPU can run the kernel.
    pub fn available(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Kernel::Avx512 => {
                    has!("avx512f") && has!("avx512bw") && has!("avx512vnni") && has!("avx2") && has!("fma")
                }
                Kernel::Avx2 | Kernel::Avx2NoVnni => has!("avx2") && has!("fma"),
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

fn has_avx_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avxvnni") && std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The actor's layers on the fast path: convolutions float32, l1 and l2 in 16-bit integers, the
/// mean float32.
pub struct FastHead {
    kernel: Kernel,
    vnni: bool,
    convs: Vec<Conv>,
    /// Activations after each convolution (channels, rows, columns).
    acts: Vec<Vec<f32>>,
    acc: Vec<f32>,
    l1: Quant,
    l2: Quant,
    mean: Dense,
    qx: Vec<i16>,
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
            vnni: kernel == Kernel::Avx2 && has_avx_vnni(),
            acts: vec![Vec::new(); convs.len()],
            convs,
            acc,
            qx: vec![0; l1.padded.max(l2.padded)],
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

    /// What runs, in words (`avx512`, `avx2+avx-vnni`, `avx2`, `scalar`).
    pub fn describe(&self) -> &'static str {
        match (self.kernel, self.vnni) {
            (Kernel::Avx2, true) => "avx2+avx-vnni",
            (k, _) => k.name(),
        }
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
                Kernel::Avx2 | Kernel::Avx2NoVnni => unsafe {
                    avx2::conv_relu(c, input, side, &mut self.acc, &mut out)
                },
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
        let mut q = std::mem::take(&mut self.qx);
        let mut h1 = std::mem::take(&mut self.h1);
        let mut h2 = std::mem::take(&mut self.h2);
        let sx = quantise(features, &mut q);
        self.quant_layer(&self.l1, &q, sx, &mut h1);
        // l2 takes l1's ReLU output, non-negative too: quantised the same way (half the bytes).
        let sh = quantise(&h1, &mut q);
        self.quant_layer(&self.l2, &q, sh, &mut h2);
        let mut out = [0f32; 1];
        match self.kernel {
            // SAFETY: `new` checked that this CPU has the kernel's features.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 | Kernel::Avx2 | Kernel::Avx2NoVnni => unsafe {
                avx2::dense_layer(&self.mean, &h2, &mut out, false)
            },
            _ => scalar::dense_layer(&self.mean, &h2, &mut out, false),
        }
        (self.qx, self.h1, self.h2) = (q, h1, h2);
        out[0]
    }

    /// One quantised layer and ReLU on this head's kernel.
    fn quant_layer(&self, l: &Quant, q: &[i16], sx: f32, out: &mut [f32]) {
        match (self.kernel, self.vnni) {
            // SAFETY (all x86 arms): `new` checked that this CPU has the kernel's features.
            #[cfg(target_arch = "x86_64")]
            (Kernel::Avx512, _) => unsafe { avx512::quant_layer(l, q, sx, out) },
            #[cfg(target_arch = "x86_64")]
            (Kernel::Avx2 | Kernel::Avx2NoVnni, true) => unsafe { avx2::quant_layer_vnni(l, q, sx, out) },
            #[cfg(target_arch = "x86_64")]
            (Kernel::Avx2 | Kernel::Avx2NoVnni, false) => unsafe { avx2::quant_layer(l, q, sx, out) },
            _ => scalar::quant_layer(l, q, sx, out),
        }
    }
}

/// Quantises non-negative values (a ReLU's output) to [0, Q] with one scale into `q` (zero
/// beyond `v`'s length, the padding); returns the scale.
fn quantise(v: &[f32], q: &mut [i16]) -> f32 {
    let m = v.iter().fold(0f32, |m, &x| m.max(x));
    let s = if m > 0.0 { m / Q as f32 } else { 1.0 };
    for (d, &x) in q.iter_mut().zip(v) {
        *d = (x / s).round().clamp(0.0, Q as f32) as i16;
    }
    let n = v.len().min(q.len());
    q[n..].fill(0);
    s
}

/// Portable kernels: plain loops (the compiler vectorises what the baseline target allows).
mod scalar {
    use super::{Conv, Dense, Quant};

    pub(super) fn quant_layer(l: &Quant, qx: &[i16], sx: f32, out: &mut [f32]) {
        for (r, o) in out.iter_mut().enumerate().take(l.rows) {
            let row = &l.q[r * l.padded..(r + 1) * l.padded];
            let acc: i64 = row.iter().zip(qx).map(|(&w, &x)| w as i64 * x as i64).sum();
            *o = (acc as f32 * sx * l.scale[r] + l.b[r]).max(0.0);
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
                    eprintln!("!!! NOT CHECKED: this CPU cannot run the {} kernel", k.name());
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

    #[test]
    fn kernels_parse_and_refuse_what_they_cannot_run() {
        assert_eq!(Kernel::parse("avx2"), Ok(Kernel::Avx2));
        assert!(Kernel::parse("sse9").unwrap_err().contains("avx512, avx2, avx2-novnni, scalar"));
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
