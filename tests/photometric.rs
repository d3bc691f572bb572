use crate::fixture;
use imaging::synth::{choose_seed, synthesize};
use imaging::{Exposure, Image, Response};

/// The paper's formula written out independently: G from the 256 samples by linear
/// interpolation at v/65535, `G^-1` by bisection on the continuous polyline, in f64.
struct Formula {
    g: Vec<f64>,
}

impl Formula {
    fn g_at(&self, v: f64) -> f64 {
        let z = v / 65535.0 * 255.0;
        let k = (z.floor() as usize).min(254);
        self.g[k] + (z - k as f64) * (self.g[k + 1] - self.g[k])
    }
    fn synth(&self, v: u16, e0: f64, e1: f64) -> f64 {
        let y = self.g_at(v as f64) - e0.ln() + e1.ln();
        let (mut lo, mut hi) = (0.0f64, 65535.0f64);
        if y <= self.g_at(lo) {
            return 0.0;
        }
        if y >= self.g_at(hi) {
            return 65535.0;
        }
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if self.g_at(mid) < y {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }
}

#[test]
fn synthesis_matches_the_formula_within_one_level_with_the_papers_curve() {
    let resp = Response::from_g_func_yaml(&fixture::paper_crf()).unwrap();
    let formula = Formula { g: resp.samples().to_vec() };
    let lut = resp.lut();
    let values: Vec<u16> = (0..=65535u32).step_by(131).map(|v| v as u16).chain([0, 1, 65534, 65535]).collect();
    let seed = Image::from_vec(values.len(), 1, values.clone()).unwrap();
    let mut worst = 0.0f64;
    for e0 in [50.0, 198.0, 1008.0, 5007.0, 19994.0] {
        for e1 in [50.0, 120.0, 700.0, 1008.0, 3000.0, 2.0e4, 1.5e5, 2.0e6] {
            let out = synthesize(&lut, &seed, Exposure(e0), Exposure(e1));
            for (&v, &o) in values.iter().zip(&out.data) {
                let want = formula.synth(v, e0, e1);
                let d = (o as f64 - want).abs();
                worst = worst.max(d);
                assert!(d <= 1.0, "v {v} e0 {e0} e1 {e1}: got {o}, formula {want:.3}");
            }
        }
    }
    // Not just within one level: the interpolated inverse is far closer than that.
    assert!(worst < 0.75, "worst deviation {worst}");
}

#[test]
fn brightening_then_darkening_returns_the_image() {
    let resp = Response::from_g_func_yaml(&fixture::paper_crf()).unwrap();
    let lut = resp.lut();
    // Mid-tones survive a round trip 1 ms -> 2 ms -> 1 ms (no clipping on the way).
    let values: Vec<u16> = (8000..30000u16).step_by(97).collect();
    let img = Image::from_vec(values.len(), 1, values.clone()).unwrap();
    let up = synthesize(&lut, &img, Exposure(1000.0), Exposure(2000.0));
    assert!(up.data.iter().zip(&values).all(|(u, v)| u > v), "brighter exposure must brighten");
    let back = synthesize(&lut, &up, Exposure(2000.0), Exposure(1000.0));
    for (&b, &v) in back.data.iter().zip(&values) {
        assert!((b as i32 - v as i32).abs() <= 2, "{v} -> {b}");
    }
}

#[test]
fn clipping_saturates_at_both_ends() {
    let resp = Response::from_g_func_yaml(&fixture::paper_crf()).unwrap();
    let lut = resp.lut();
    let img = Image::from_vec(3, 1, vec![1000u16, 30000, 60000]).unwrap();
    assert_eq!(synthesize(&lut, &img, Exposure(50.0), Exposure(2.0e6)).data, vec![65535; 3]);
    assert_eq!(synthesize(&lut, &img, Exposure(2.0e6), Exposure(50.0)).data, vec![0; 3]);
}

#[test]
fn seed_choice_on_a_real_bracket() {
    let seq = imaging::dataset::Sequence::open(&fixture::boreal()).unwrap();
    let br = seq.load_bracket(0, Some((256, 192))).unwrap();
    let us: Vec<f64> = br.exposures.iter().map(|e| e.0).collect();
    assert_eq!(us, vec![1000.0, 2000.0, 4000.0, 8000.0, 16000.0, 32000.0]);
    assert_eq!(choose_seed(&br.exposures, Exposure(500.0)), 0, "below all: the shortest");
    assert_eq!(choose_seed(&br.exposures, Exposure(3999.0)), 1);
    assert_eq!(choose_seed(&br.exposures, Exposure(4000.0)), 2);
    assert_eq!(choose_seed(&br.exposures, Exposure(1.0e6)), 5);
}

#[test]
fn both_response_formats_load_the_papers_numbers() {
    let paper = Response::from_g_func_yaml(&fixture::paper_crf()).unwrap();
    assert_eq!(paper.samples().len(), 256);
    assert!((paper.samples()[0] - -5.075938397818337).abs() < 1e-12);
    assert!((paper.samples()[255] - 0.7483964399287376).abs() < 1e-12);
    let pcal = Response::from_pcalib(&fixture::boreal().join("pcalib.txt")).unwrap();
    assert!((pcal.samples()[0] - 0.172934534774103f64.ln()).abs() < 1e-12);
    // G(I) is ln of linear irradiance: doubling the exposure of a mid-grey pixel brightens it
    // by exactly the level whose irradiance is twice as large.
    let lut = pcal.lut();
    let mid = 128.0 * 257.0;
    let y = lut.g16(mid as u16) + 2f64.ln();
    let want = pcal.inverse(y) * 65535.0;
    let out = synthesize(&lut, &Image::from_vec(1, 1, vec![mid as u16]).unwrap(), Exposure(1.0), Exposure(2.0));
    assert!((out.data[0] as f64 - want).abs() <= 1.0);
}
