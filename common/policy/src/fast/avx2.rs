//! The AVX2 kernels (AVX2 and FMA: what the paper's Intel i3-N305 runs): 8-lane direct
//! convolutions with the output channels in registers, and the quantised layers' column sums
//! (16-bit weights widened to float32, fused multiply-adds). Every function here requires AVX2
//! and FMA; `Kernel::available` checks them.

use super::{Conv, Dense, Quant};
use std::arch::x86_64::*;

column_sums!("avx2,fma", 8);

/// Outputs `o..o + 8 * NV` of `quant_sums` for a group of columns.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn sum_block<const NV: usize>(l: &Quant, cols: &[u32], vals: &[f32], sums: *mut f32, o: usize) {
    // SAFETY: the caller checked the bounds.
    unsafe {
        let mut acc: [__m256; NV] = std::array::from_fn(|j| _mm256_loadu_ps(sums.add(8 * j)));
        for (&c, &v) in cols.iter().zip(vals) {
            let vb = _mm256_set1_ps(v);
            let p = l.q.as_ptr().add(c as usize * l.prow + o);
            for (j, a) in acc.iter_mut().enumerate() {
                let w = _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(_mm_loadu_si128(p.add(8 * j) as *const __m128i)));
                *a = _mm256_fmadd_ps(w, vb, *a);
            }
        }
        for (j, a) in acc.iter().enumerate() {
            _mm256_storeu_ps(sums.add(8 * j), *a);
        }
    }
}

/// A float32 layer; eight partial sums let the compiler vectorise the dot product with FMAs.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dense_layer(l: &Dense, x: &[f32], out: &mut [f32], relu: bool) {
    for (r, o) in out.iter_mut().enumerate().take(l.rows) {
        let row = &l.w[r * l.cols..(r + 1) * l.cols];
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

/// One convolution and ReLU, `x` of `cin x side x side` into `out` of `cout x os x os`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn conv_relu(c: &Conv, x: &[f32], side: usize, acc: &mut [f32], out: &mut [f32]) {
    // Output channels as a compile-time width keep the accumulators in registers (16 ymm
    // registers): 16 channels (2 registers) for five positions along a row, 10 accumulators, a
    // wider layer in 16-channel passes. Measured here on the paper's actor (forward, one stack):
    // 16 x 5 0.29-0.30 ms, 16 x 6 0.31, 32 x 2 0.33 (the previous choice), 32 x 3 0.38, 8 x 12
    // 0.64; 5 positions for every layer beat 3 or 6 for the 9- and 7-wide ones. A row's last
    // positions go two and one at a time, with the kernel size still compile-time. Positions
    // spanning rows (one start per position) measured 20% slower. The paper's kernel sizes and
    // strides are compile-time (the kernel-column loop unrolled): 25-30% faster here. (Input
    // channels in passes whose weights stay in L1, partial sums kept between them, measured no
    // faster.)
    // SAFETY (all arms): the caller's CPU has the features enabled here.
    unsafe {
        match c.cout {
            8 => conv_rows::<1, 4>(c, x, side, out),
            n if n % 16 == 0 => conv_rows::<2, 5>(c, x, side, out),
            _ => super::scalar::conv_relu(c, x, side, acc, out),
        }
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn conv_rows<const NV: usize, const P: usize>(c: &Conv, x: &[f32], side: usize, out: &mut [f32]) {
    let os = c.out_side(side);
    for co in (0..c.cout).step_by(8 * NV) {
        for oy in 0..os {
            let mut ox = 0;
            // SAFETY: the caller's CPU has AVX2 and FMA; `conv_block` checks its bounds.
            unsafe {
                while ox + P <= os {
                    conv_at::<NV, P>(c, x, side, oy, ox, co, out, os);
                    ox += P;
                }
                // The rest of the row two and one positions at a time.
                while ox + 2 <= os {
                    conv_at::<NV, 2>(c, x, side, oy, ox, co, out, os);
                    ox += 2;
                }
                if ox < os {
                    conv_at::<NV, 1>(c, x, side, oy, ox, co, out, os);
                }
            }
        }
    }
}

/// `conv_block` with the paper's kernel sizes and strides at compile time.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn conv_at<const NV: usize, const P: usize>(
    c: &Conv,
    x: &[f32],
    side: usize,
    oy: usize,
    ox: usize,
    co: usize,
    out: &mut [f32],
    os: usize,
) {
    // SAFETY: as the caller's; `conv_block` checks its bounds.
    unsafe {
        match (c.k, c.stride) {
            (8, 4) => conv_block::<NV, P, 8, 4>(c, x, side, oy, ox, co, out, os),
            (4, 2) => conv_block::<NV, P, 4, 2>(c, x, side, oy, ox, co, out, os),
            (3, 1) => conv_block::<NV, P, 3, 1>(c, x, side, oy, ox, co, out, os),
            _ => conv_block::<NV, P, 0, 0>(c, x, side, oy, ox, co, out, os),
        }
    }
}

/// `P` output positions along a row, output channels `co..co + 8 * NV`, accumulators in
/// registers; kernel size `K` and stride `S` fixed at compile time (`K = 0`: the layer's own).
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn conv_block<const NV: usize, const P: usize, const K: usize, const S: usize>(
    c: &Conv,
    x: &[f32],
    side: usize,
    oy: usize,
    ox0: usize,
    co: usize,
    out: &mut [f32],
    os: usize,
) {
    let width = 8 * NV;
    let cout = c.cout;
    let (k, stride) = if K > 0 { (K, S) } else { (c.k, c.stride) };
    assert!(k == c.k && stride == c.stride);
    let last = (c.cin - 1) * side * side + (oy * stride + k - 1) * side + (ox0 + P - 1) * stride + k;
    assert!(co + width <= cout && last <= x.len() && c.wt.len() == c.cin * k * k * cout && c.b.len() == cout);
    assert!((co + width - 1) * os * os + oy * os + ox0 + P <= out.len());
    // SAFETY: every index below is within the bounds asserted above.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); NV]; P];
        for a in acc.iter_mut() {
            for (j, v) in a.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(c.b.as_ptr().add(co + 8 * j));
            }
        }
        let xp = x.as_ptr();
        let wp = c.wt.as_ptr().add(co);
        for ci in 0..c.cin {
            for ky in 0..k {
                let base = (ci * side + oy * stride + ky) * side + ox0 * stride;
                let wrow = wp.add((ci * k + ky) * k * cout);
                for kx in 0..k {
                    let wk = wrow.add(kx * cout);
                    for (p, a) in acc.iter_mut().enumerate() {
                        let v = _mm256_set1_ps(*xp.add(base + p * stride + kx));
                        for (j, aj) in a.iter_mut().enumerate() {
                            *aj = _mm256_fmadd_ps(_mm256_loadu_ps(wk.add(8 * j)), v, *aj);
                        }
                    }
                }
            }
        }
        let mut tmp = [0f32; 8];
        for (p, a) in acc.iter().enumerate() {
            for (j, v) in a.iter().enumerate() {
                _mm256_storeu_ps(tmp.as_mut_ptr(), _mm256_max_ps(*v, _mm256_setzero_ps()));
                for (l, &t) in tmp.iter().enumerate() {
                    *out.get_unchecked_mut((co + 8 * j + l) * os * os + oy * os + ox0 + p) = t;
                }
            }
        }
    }
}
