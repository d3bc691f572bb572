//! Camera response: the inverse response `G(I) = ln e + ln E` sampled at the 256 pixel levels
//! (I = z/255), its 65536-entry 16-bit lookup, and the inverse lookup synthesis uses.
//!
//! Interpolation (documented because results depend on it): `G` between the 256 samples is
//! *piecewise linear* in the normalised pixel value, so the 16-bit lookup `g16[v]` is that line
//! evaluated at `z = v * 255 / 65535`. (The reference fits a smoothing quintic spline instead; a
//! spline need not be monotone, a polyline through strictly increasing samples always is.) The
//! inverse of a strictly increasing polyline is again a polyline; [`ResponseLut`] samples it at
//! 65537 points evenly spaced in `G` and interpolates linearly between them, which is exact inside
//! each segment and within a small fraction of a 16-bit level next to the 255 kinks.

use crate::{Error, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Number of pixel levels a response file samples.
pub const LEVELS: usize = 256;
/// Number of entries in the forward 16-bit lookup.
pub const LUT_SIZE: usize = 65536;
/// Number of samples of the inverse (one more than the forward lookup, so both ends are hit).
const INV_SIZE: usize = LUT_SIZE + 1;
const INV_TOP: f32 = (INV_SIZE - 1) as f32;

/// The narrowest span `g[255] - g[0]` accepted (log irradiance: a factor of 1.001).
pub const MIN_SPAN: f64 = 1e-3;
/// The widest span accepted (real cameras span about 5 to 15).
pub const MAX_SPAN: f64 = 1e3;

/// A strictly increasing inverse response: `g[z] = ln(e * E)` for 8-bit level z.
#[derive(Clone, Debug, PartialEq)]
pub struct Response {
    g: Vec<f64>,
}

#[derive(Deserialize)]
struct GFuncFile {
    g_func: Vec<f64>,
}

/// The largest response file read (bytes).
pub const MAX_RESPONSE_FILE: u64 = 1 << 20;

impl Response {
    /// Checks 256 finite, strictly increasing samples. `origin` names the file in errors.
    pub fn from_samples(g: Vec<f64>, origin: &Path) -> Result<Self> {
        if g.len() != LEVELS {
            return Err(Error::Field {
                path: origin.into(),
                field: "g_func".into(),
                msg: format!("expected {LEVELS} values, got {}", g.len()),
            });
        }
        if let Some(i) = g.iter().position(|v| !v.is_finite()) {
            return Err(Error::Field {
                path: origin.into(),
                field: format!("g_func[{i}]"),
                msg: format!("{} is not finite", g[i]),
            });
        }
        for i in 1..LEVELS {
            if g[i] <= g[i - 1] {
                return Err(Error::NonMonotone { path: origin.into(), index: i, prev: g[i - 1], value: g[i] });
            }
        }
        // The lookup tables divide by the span: it must be neither tiny nor huge.
        let span = g[LEVELS - 1] - g[0];
        if !(span.is_finite() && (MIN_SPAN..=MAX_SPAN).contains(&span)) {
            return Err(Error::Field {
                path: origin.into(),
                field: "g_func".into(),
                msg: format!(
                    "spans {span} in log irradiance from level 0 to 255; a response spans {MIN_SPAN} to {MAX_SPAN}"
                ),
            });
        }
        Ok(Response { g })
    }

    /// Reads the paper's `g_func` YAML (`g_func: [256 values]`).
    pub fn from_g_func_yaml(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse_g_func_yaml(&text, path)
    }

    pub fn parse_g_func_yaml(text: &str, origin: &Path) -> Result<Self> {
        // OpenCV FileStorage writes a `%YAML:1.0` directive serde_yaml rejects; skip it.
        let body: String = text.lines().filter(|l| !l.trim_start().starts_with("%YAML")).collect::<Vec<_>>().join("\n");
        let file: GFuncFile = serde_yaml::from_str(&body).map_err(|e| Error::Field {
            path: origin.into(),
            field: "g_func".into(),
            msg: match e.location() {
                Some(l) => format!("line {}: {e}", l.line()),
                None => e.to_string(),
            },
        })?;
        Self::from_samples(file.g_func, origin)
    }

    /// Reads a DSO-style `pcalib.txt`: 256 linear irradiance values (whitespace separated), one
    /// per 8-bit level; `G = ln(value)`. A zero first value (DSO's usual black level) is taken as
    /// half the second, so its logarithm stays finite.
    pub fn from_pcalib(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse_pcalib(&text, path)
    }

    pub fn parse_pcalib(text: &str, origin: &Path) -> Result<Self> {
        let mut values = Vec::with_capacity(LEVELS);
        for (lineno, line) in text.lines().enumerate() {
            for tok in line.split_whitespace() {
                // Bounded by count before anything is kept: a file of a million tokens (a
                // robot's upload, a peer's file) is refused at the first one past the curve.
                if values.len() == LEVELS {
                    return Err(Error::Field {
                        path: origin.into(),
                        field: "pcalib".into(),
                        msg: format!("more than the {LEVELS} values a curve has (line {})", lineno + 1),
                    });
                }
                let v: f64 = tok.parse().map_err(|_| Error::Parse {
                    path: origin.into(),
                    line: lineno + 1,
                    msg: format!("value {} `{tok}` is not a number", values.len()),
                })?;
                values.push((v, lineno + 1));
            }
        }
        if values.len() != LEVELS {
            return Err(Error::Field {
                path: origin.into(),
                field: "pcalib".into(),
                msg: format!("expected {LEVELS} values, got {}", values.len()),
            });
        }
        if values[0].0 == 0.0 && values[1].0 > 0.0 {
            values[0].0 = values[1].0 / 2.0;
        }
        if let Some(&(v, line)) = values.iter().find(|(v, _)| !(*v > 0.0 && v.is_finite())) {
            return Err(Error::Parse {
                path: origin.into(),
                line,
                msg: format!("irradiance {v} must be positive and finite"),
            });
        }
        Self::from_samples(values.iter().map(|(v, _)| v.ln()).collect(), origin)
    }

    /// Reads either format: a `.yaml`/`.yml` g_func file, anything else as a pcalib file.
    pub fn from_file(path: &Path) -> Result<Self> {
        // A curve is 256 numbers: a file of more than a MiB is no curve, and is not read.
        let len = std::fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
        if len > MAX_RESPONSE_FILE {
            return Err(Error::Field {
                path: path.into(),
                field: "size".into(),
                msg: format!("{len} bytes: a response file is at most {MAX_RESPONSE_FILE}"),
            });
        }
        match path.extension().and_then(|e| e.to_str()) {
            Some("yaml" | "yml") => Self::from_g_func_yaml(path),
            _ => Self::from_pcalib(path),
        }
    }

    /// The response a sequence ships: `pcalib.txt` or `crf.yaml` beside `cam0.txt`.
    pub fn find_beside(seq_dir: &Path) -> Option<PathBuf> {
        ["pcalib.txt", "crf.yaml"].iter().map(|n| seq_dir.join(n)).find(|p| p.is_file())
    }

    /// Linear response `G = ln(I)` (with the same black-level rule as pcalib): the naive baseline
    /// that ignores the camera's curve.
    pub fn linear() -> Self {
        let mut g: Vec<f64> = (0..LEVELS).map(|z| (z as f64 / 255.0).ln()).collect();
        g[0] = (0.5f64 / 255.0).ln();
        Response { g }
    }

    pub fn samples(&self) -> &[f64] {
        &self.g
    }

    /// `G` at normalised pixel value `i` in [0, 1] (piecewise linear between samples).
    pub fn g(&self, i: f64) -> f64 {
        let z = (i.clamp(0.0, 1.0)) * 255.0;
        let k = (z.floor() as usize).min(LEVELS - 2);
        let f = z - k as f64;
        self.g[k] + f * (self.g[k + 1] - self.g[k])
    }

    /// Exact inverse of [`Response::g`]: the normalised pixel value whose log irradiance is `y`,
    /// clipped to [0, 1] outside the response's range.
    pub fn inverse(&self, y: f64) -> f64 {
        if y <= self.g[0] {
            return 0.0;
        }
        if y >= self.g[LEVELS - 1] {
            return 1.0;
        }
        // Largest k with g[k] <= y.
        let k = self.g.partition_point(|&v| v <= y) - 1;
        let k = k.min(LEVELS - 2);
        let f = (y - self.g[k]) / (self.g[k + 1] - self.g[k]);
        (k as f64 + f) / 255.0
    }

    /// The paper's file format.
    pub fn to_g_func_yaml(&self) -> String {
        let vals: Vec<String> = self.g.iter().map(|v| format!("{v:.15}")).collect();
        format!("g_func: [{}]\n", vals.join(", "))
    }

    pub fn lut(&self) -> ResponseLut {
        ResponseLut::new(self)
    }
}

/// The 16-bit lookups of a [`Response`], pre-scaled so that synthesis is one add per pixel in
/// "inverse-table index" space: `u = (G(v) - G(0)) * scale`.
#[derive(Clone, Debug)]
pub struct ResponseLut {
    /// `G(v)` in inverse-index units, for every 16-bit value v (fixed size: a u16 index needs
    /// no bounds check).
    g16_index: Box<[f32; LUT_SIZE]>,
    /// Inverse samples as (16-bit level, slope to the next sample) at `G = G(0) + k / scale`,
    /// k = 0..=65536; one load per pixel gets both.
    inv: Box<[[f32; 2]; INV_SIZE]>,
    /// Index units per unit of log irradiance.
    scale: f64,
    g_lo: f64,
}

impl ResponseLut {
    pub fn new(r: &Response) -> Self {
        let g_lo = r.g[0];
        let g_hi = r.g[LEVELS - 1];
        let scale = (INV_SIZE - 1) as f64 / (g_hi - g_lo);
        let mut g16_index: Box<[f32; LUT_SIZE]> = vec![0.0; LUT_SIZE].into_boxed_slice().try_into().expect("size");
        for (v, out) in g16_index.iter_mut().enumerate() {
            *out = ((r.g(v as f64 / 65535.0) - g_lo) * scale) as f32;
        }
        let mut levels = Vec::with_capacity(INV_SIZE);
        let mut k = 0usize;
        for j in 0..INV_SIZE {
            let y = g_lo + j as f64 / scale;
            while k < LEVELS - 2 && r.g[k + 1] <= y {
                k += 1;
            }
            let f = ((y - r.g[k]) / (r.g[k + 1] - r.g[k])).clamp(0.0, 1.0);
            levels.push((k as f64 + f) / 255.0 * 65535.0);
        }
        let mut inv: Box<[[f32; 2]; INV_SIZE]> = vec![[0.0; 2]; INV_SIZE].into_boxed_slice().try_into().expect("size");
        for (j, out) in inv.iter_mut().enumerate() {
            let next = levels[(j + 1).min(INV_SIZE - 1)];
            *out = [levels[j] as f32, (next - levels[j]) as f32];
        }
        ResponseLut { g16_index, inv, scale, g_lo }
    }

    /// `G(v)` for a 16-bit pixel value, in log irradiance.
    pub fn g16(&self, v: u16) -> f64 {
        self.g_lo + self.g16_index[v as usize] as f64 / self.scale
    }

    /// `log(e1/e0)` expressed as a shift in inverse-index units.
    #[inline]
    pub(crate) fn index_shift(&self, dlog: f64) -> f32 {
        Self::clamp_shift((dlog * self.scale) as f32)
    }

    /// One pixel of synthesis: the 16-bit value whose `G` is `G(v) + shift` (clipped); `shift`
    /// comes from `clamp_shift` (finite, bounded).
    #[inline(always)]
    pub(crate) fn map(&self, v: u16, shift: f32) -> u16 {
        let u = (self.g16_index[v as usize] + shift).clamp(0.0, INV_TOP);
        // Saturating conversions: a NaN (impossible with a checked response and a clamped
        // shift) would give 0, never undefined behaviour.
        let i = u as u32 as usize;
        let [level, slope] = self.inv[i.min(INV_SIZE - 1)];
        let out = level + (u - i as f32) * slope + 0.5;
        (out as u32).min(65535) as u16
    }

    /// Synthesis of a whole buffer: `dst[k] = map(src[k], shift)`, eight pixels at a time with
    /// AVX2 gathers where the CPU has them (checked at run time), one at a time otherwise. The
    /// two paths round `level + f * slope + 0.5` with and without a fused multiply-add, so they
    /// can differ by one 16-bit level on exact ties.
    pub(crate) fn map_slice(&self, src: &[u16], dst: &mut [u16], shift: f32) {
        let shift = Self::clamp_shift(shift);
        let n = src.len().min(dst.len());
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above).
            unsafe { self.map_avx2(&src[..n], &mut dst[..n], shift) };
            return;
        }
        for (o, &v) in dst[..n].iter_mut().zip(&src[..n]) {
            *o = self.map(v, shift);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn map_avx2(&self, src: &[u16], dst: &mut [u16], shift: f32) {
        use std::arch::x86_64::*;
        let n8 = src.len() / 8 * 8;
        let g16 = self.g16_index.as_ptr();
        let inv = self.inv.as_ptr() as *const f32;
        let vshift = _mm256_set1_ps(shift);
        let zero = _mm256_setzero_ps();
        let top = _mm256_set1_ps(INV_TOP);
        let half = _mm256_set1_ps(0.5);
        let last = _mm256_set1_epi32(INV_SIZE as i32 - 1);
        let mut k = 0;
        while k < n8 {
            // SAFETY: k + 8 <= len for both slices; gather indices are u16 values (< LUT_SIZE)
            // into g16_index and 2 * i (+1) with i <= INV_SIZE - 1 into the interleaved `inv`.
            unsafe {
                let v = _mm256_cvtepu16_epi32(_mm_loadu_si128(src.as_ptr().add(k) as *const __m128i));
                let g = _mm256_i32gather_ps::<4>(g16, v);
                let u = _mm256_min_ps(_mm256_max_ps(_mm256_add_ps(g, vshift), zero), top);
                let i = _mm256_min_epi32(_mm256_cvttps_epi32(u), last);
                let f = _mm256_sub_ps(u, _mm256_cvtepi32_ps(i));
                let pair = _mm256_slli_epi32::<1>(i);
                let level = _mm256_i32gather_ps::<4>(inv, pair);
                let slope = _mm256_i32gather_ps::<4>(inv.add(1), pair);
                let out = _mm256_fmadd_ps(f, slope, _mm256_add_ps(level, half));
                let oi = _mm256_cvttps_epi32(_mm256_max_ps(out, zero));
                // Saturating pack to u16 works per 128-bit lane; gather the two low halves.
                let packed = _mm256_permute4x64_epi64::<0b1000>(_mm256_packus_epi32(oi, oi));
                _mm_storeu_si128(dst.as_mut_ptr().add(k) as *mut __m128i, _mm256_castsi256_si128(packed));
            }
            k += 8;
        }
        for (o, &v) in dst[n8..].iter_mut().zip(&src[n8..]) {
            *o = self.map(v, shift);
        }
    }

    /// A shift that keeps every pixel finite: NaN becomes 0, huge values saturate.
    #[inline]
    pub(crate) fn clamp_shift(shift: f32) -> f32 {
        if shift.is_nan() {
            0.0
        } else {
            shift.clamp(-2.0 * INV_TOP, 2.0 * INV_TOP)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo() -> Response {
        Response::from_samples((0..256).map(|z| ((z as f64 + 1.0) / 256.0).ln()).collect(), Path::new("t")).unwrap()
    }

    #[test]
    fn a_response_too_narrow_or_too_wide_for_the_tables_is_refused() {
        for span in [1e-9, 1e-300, 1e6, 1e300] {
            let g: Vec<f64> = (0..256).map(|z| z as f64 * span / 255.0).collect();
            let e = Response::from_samples(g, Path::new("g.yaml")).unwrap_err().to_string();
            assert!(e.contains("g.yaml") && e.contains("spans"), "{span}: {e}");
        }
        // A NaN or infinite shift maps every pixel to a valid level (no undefined behaviour).
        let lut = demo().lut();
        let src: Vec<u16> = (0..=65535u16).step_by(97).collect();
        for shift in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30] {
            let mut dst = vec![0u16; src.len()];
            lut.map_slice(&src, &mut dst, shift);
            let one: Vec<u16> = src.iter().map(|&v| lut.map(v, ResponseLut::clamp_shift(shift))).collect();
            assert_eq!(dst, one, "{shift}");
        }
    }

    #[test]
    fn inverse_undoes_g() {
        let r = demo();
        for i in [0.0, 0.001, 0.1, 0.5, 0.77, 0.999, 1.0] {
            assert!((r.inverse(r.g(i)) - i).abs() < 1e-12, "{i}");
        }
    }

    #[test]
    fn identity_shift_is_identity() {
        let lut = demo().lut();
        for v in (0..=65535u32).step_by(97) {
            let out = lut.map(v as u16, 0.0);
            assert!((out as i32 - v as i32).abs() <= 1, "{v} -> {out}");
        }
    }

    #[test]
    fn vector_path_matches_scalar_path() {
        let lut = demo().lut();
        let src: Vec<u16> = (0..=65535u16).collect();
        let mut dst = vec![0u16; src.len()];
        for dlog in [-6.0, -1.3, -0.01, 0.0, 0.4, 2.0, 5.5, f64::NAN] {
            let shift = lut.index_shift(dlog);
            lut.map_slice(&src, &mut dst, shift);
            for (&v, &o) in src.iter().zip(&dst) {
                let s = lut.map(v, ResponseLut::clamp_shift(shift));
                assert!((s as i32 - o as i32).abs() <= 1, "dlog {dlog} v {v}: {s} vs {o}");
            }
        }
    }

    #[test]
    fn yaml_round_trip() {
        let r = demo();
        let back = Response::parse_g_func_yaml(&r.to_g_func_yaml(), Path::new("t.yaml")).unwrap();
        for (a, b) in r.samples().iter().zip(back.samples()) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}
