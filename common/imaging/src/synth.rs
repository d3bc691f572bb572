//! Exposure synthesis: `I1 = clip(G^-1(G(I0) - ln e0 + ln e1), 0, 1)`, applied to a whole image,
//! and the choice of seed image within a bracket.

use crate::exposure::Exposure;
use crate::image::{resize_into, Image, Interpolation};
use crate::response::ResponseLut;
use crate::Result;

/// Renders `seed` (taken at `e0`) as if taken at `e1`, into `out` (resized to match if needed).
pub fn synthesize_into(lut: &ResponseLut, seed: &Image<u16>, e0: Exposure, e1: Exposure, out: &mut Image<u16>) {
    out.width = seed.width;
    out.height = seed.height;
    out.data.resize(seed.data.len(), 0);
    lut.map_slice(&seed.data, &mut out.data, lut.index_shift(e1.ln() - e0.ln()));
}

pub fn synthesize(lut: &ResponseLut, seed: &Image<u16>, e0: Exposure, e1: Exposure) -> Image<u16> {
    let mut out = Image::new(seed.width, seed.height);
    synthesize_into(lut, seed, e0, e1, &mut out);
    out
}

/// Index of the seed for `target` among a bracket's exposures: the largest exposure `<= target`,
/// or the shortest one when all are longer. Synthesis then mostly brightens, which keeps the
/// shadows' real noise and never invents detail in clipped highlights.
pub fn choose_seed(exposures: &[Exposure], target: Exposure) -> usize {
    let mut best: Option<usize> = None;
    let mut shortest = 0;
    for (i, e) in exposures.iter().enumerate() {
        if e.0 < exposures[shortest].0 {
            shortest = i;
        }
        if e.0 <= target.0 && best.is_none_or(|b| e.0 > exposures[b].0) {
            best = Some(i);
        }
    }
    best.unwrap_or(shortest)
}

/// Reusable buffers for the per-step render: full-size synthesised image, then the small
/// network input (what the environment does every step).
#[derive(Debug, Default)]
pub struct Renderer {
    pub full: Image<u16>,
    small16: Image<u16>,
}

impl Renderer {
    /// Synthesises `seed` from `e0` to `e1` at full size into `self.full`, mirrors it when
    /// `flips` (horizontal, vertical) say so, then resizes it bilinearly (as the reference's
    /// cv2.resize) to `small` and normalises to [0, 1].
    pub fn render(
        &mut self,
        lut: &ResponseLut,
        seed: &Image<u16>,
        e0: Exposure,
        e1: Exposure,
        flips: (bool, bool),
        small: &mut Image<f32>,
    ) -> Result<()> {
        synthesize_into(lut, seed, e0, e1, &mut self.full);
        if flips.0 {
            self.full.flip_horizontal();
        }
        if flips.1 {
            self.full.flip_vertical();
        }
        self.small16.width = small.width;
        self.small16.height = small.height;
        resize_into(&self.full, &mut self.small16, Interpolation::Linear)?;
        small.data.resize(small.width * small.height, 0.0);
        for (d, &s) in small.data.iter_mut().zip(&self.small16.data) {
            *d = s as f32 * (1.0 / 65535.0);
        }
        Ok(())
    }
}

/// The exposure at which `bracket` renders with mean intensity `target` (bisection in log
/// exposure over `bounds`, on every 4th pixel of the seed chosen at each trial).
pub fn reference_exposure(
    lut: &ResponseLut,
    bracket: &crate::dataset::Bracket,
    target: f64,
    bounds: &crate::ExposureBounds,
) -> Exposure {
    let sub: Vec<Image<u16>> = bracket
        .images
        .iter()
        .map(|im| Image {
            width: im.data.len().div_ceil(4),
            height: 1,
            data: im.data.iter().step_by(4).copied().collect(),
        })
        .collect();
    let mut out = Image::default();
    let mean_at = |e: Exposure, out: &mut Image<u16>| {
        let k = choose_seed(&bracket.exposures, e);
        synthesize_into(lut, &sub[k], bracket.exposures[k], e, out);
        out.mean_normalised()
    };
    let (mut lo, mut hi) = (bounds.min.ln(), bounds.max.ln());
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if mean_at(Exposure(mid.exp()), &mut out) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Exposure((0.5 * (lo + hi)).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_is_largest_not_above_target() {
        let ex: Vec<Exposure> = [50.0, 200.0, 1000.0, 5000.0, 20000.0].map(Exposure).to_vec();
        assert_eq!(choose_seed(&ex, Exposure(10.0)), 0);
        assert_eq!(choose_seed(&ex, Exposure(50.0)), 0);
        assert_eq!(choose_seed(&ex, Exposure(999.0)), 1);
        assert_eq!(choose_seed(&ex, Exposure(1000.0)), 2);
        assert_eq!(choose_seed(&ex, Exposure(1e6)), 4);
        let shuffled: Vec<Exposure> = [5000.0, 50.0, 20000.0].map(Exposure).to_vec();
        assert_eq!(choose_seed(&shuffled, Exposure(6000.0)), 0);
        assert_eq!(choose_seed(&shuffled, Exposure(1.0)), 1);
    }
}
