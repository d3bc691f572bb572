//! Built-in: the camera's own auto exposure, FLIR-like.

use crate::control::{Controller, Observation};
use crate::Exposure;

/// FLIR-like auto exposure: drive the mean intensity to `target` with a damped multiplicative
/// update, `e' = e * (1 + damping * (target / mean - 1))`.
pub struct BuiltIn {
    pub target: f64,
    pub damping: f64,
}

impl Default for BuiltIn {
    fn default() -> Self {
        BuiltIn { target: 0.5, damping: 0.2 }
    }
}

impl Controller for BuiltIn {
    fn name(&self) -> String {
        "builtin".into()
    }
    fn next_exposure(&mut self, obs: &Observation, e: Exposure) -> Exposure {
        // A black frame would ask for an infinite step: one 8-bit level is the floor.
        let m = obs.frame.mean_normalised().max(1.0 / 255.0);
        Exposure(e.0 * (1.0 + self.damping * (self.target / m - 1.0)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Image;

    #[test]
    fn builtin_moves_toward_the_target() {
        let mut c = BuiltIn::default();
        let dark = Image::from_vec(4, 4, vec![10_000u16; 16]).unwrap();
        let bright = Image::from_vec(4, 4, vec![60_000u16; 16]).unwrap();
        let e = Exposure(1000.0);
        assert!(c.next_exposure(&Observation { frame: &dark, stack: &[], bracket: None }, e).0 > 1000.0);
        assert!(c.next_exposure(&Observation { frame: &bright, stack: &[], bracket: None }, e).0 < 1000.0);
    }
}
