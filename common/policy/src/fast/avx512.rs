//! The AVX-512 kernels (AVX-512F, with AVX2 and FMA): 16-lane direct convolutions with the
//! output channels in registers, and the quantised layers' column sums 16 outputs per
//! instruction. Every function here requires those features; `Kernel::available` checks them.

use super::{Conv, Quant};

column_sums!("avx512f", 16);

/// Outputs `o..o + 16 * NV` of `quant_sums` for a group of columns.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn sum_block<const NV: usize>(l: &Quant, cols: &[u32], vals: &[f32], sums: *mut f32, o: usize) {
    use std::arch::x86_64::*;
    // SAFETY: the caller checked the bounds.
    unsafe {
        let mut acc: [__m512; NV] = std::array::from_fn(|j| _mm512_loadu_ps(sums.add(16 * j)));
        for (&c, &v) in cols.iter().zip(vals) {
            let vb = _mm512_set1_ps(v);
            let p = l.q.as_ptr().add(c as usize * l.prow + o);
            for (j, a) in acc.iter_mut().enumerate() {
                let w = _mm512_cvtepi32_ps(_mm512_cvtepi16_epi32(_mm256_loadu_si256(p.add(16 * j) as *const __m256i)));
                *a = _mm512_fmadd_ps(w, vb, *a);
            }
        }
        for (j, a) in acc.iter().enumerate() {
            _mm512_storeu_ps(sums.add(16 * j), *a);
        }
    }
}

/// One convolution and ReLU, `x` of `cin x side x side` into `out` of `cout x os x os`.
#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) unsafe fn conv_relu(c: &Conv, x: &[f32], side: usize, acc: &mut [f32], out: &mut [f32]) {
    // Output channels as a compile-time width keep the accumulators in registers; four output
    // positions at a time reuse each weight vector four times. The paper's kernel sizes and
    // strides are compile-time too (the kernel-column loop unrolled: 20-30% faster here).
    // SAFETY (all arms): the caller's CPU has the features enabled here.
    unsafe {
        match c.cout {
            16 => conv_rows::<1>(c, x, side, out),
            32 => conv_rows::<2>(c, x, side, out),
            64 => conv_rows::<4>(c, x, side, out),
            // (other widths)
            _ => super::scalar::conv_relu(c, x, side, acc, out),
        }
    }
}

#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn conv_rows<const NV: usize>(c: &Conv, x: &[f32], side: usize, out: &mut [f32]) {
    let os = c.out_side(side);
    for oy in 0..os {
        let mut ox = 0;
        // SAFETY: the caller's CPU has AVX-512; `conv_block` checks its bounds.
        unsafe {
            while ox + 4 <= os {
                match (c.k, c.stride) {
                    (8, 4) => conv_block::<NV, 4, 8, 4>(c, x, side, oy, ox, out, os),
                    (4, 2) => conv_block::<NV, 4, 4, 2>(c, x, side, oy, ox, out, os),
                    (3, 1) => conv_block::<NV, 4, 3, 1>(c, x, side, oy, ox, out, os),
                    _ => conv_block::<NV, 4, 0, 0>(c, x, side, oy, ox, out, os),
                }
                ox += 4;
            }
            while ox < os {
                conv_block::<NV, 1, 0, 0>(c, x, side, oy, ox, out, os);
                ox += 1;
            }
        }
    }
}

/// `P` output positions along a row, `16 * NV` output channels, accumulators in registers;
/// kernel size `K` and stride `S` fixed at compile time (`K = 0`: the layer's own).
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline]
unsafe fn conv_block<const NV: usize, const P: usize, const K: usize, const S: usize>(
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
    let (k, stride) = if K > 0 { (K, S) } else { (c.k, c.stride) };
    assert!(cout == c.cout && k == c.k && stride == c.stride);
    let last = (c.cin - 1) * side * side + (oy * stride + k - 1) * side + (ox0 + P - 1) * stride + k;
    assert!(last <= x.len() && c.wt.len() == c.cin * k * k * cout && c.b.len() == cout);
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
            for ky in 0..k {
                let base = (ci * side + oy * stride + ky) * side + ox0 * stride;
                let wrow = wp.add((ci * k + ky) * k * cout);
                for kx in 0..k {
                    let mut w = [_mm512_setzero_ps(); NV];
                    for (j, wv) in w.iter_mut().enumerate() {
                        *wv = _mm512_loadu_ps(wrow.add(kx * cout + 16 * j));
                    }
                    for (p, a) in acc.iter_mut().enumerate() {
                        let v = _mm512_set1_ps(*xp.add(base + p * stride + kx));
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
