use crate::fixture;
use imaging::dataset::Sequence;
use imaging::Response;
use scenes::calibrate::{calibrate, CalibrateConfig};
use scenes::validate::{validate, ValidateConfig};

#[test]
fn the_datasets_own_pcalib_predicts_real_brackets() {
    let seq = Sequence::open(&fixture::boreal()).unwrap();
    let resp = Response::from_pcalib(&fixture::boreal().join("pcalib.txt")).unwrap();
    let v = validate(&seq, &resp, &ValidateConfig::default()).unwrap();
    assert_eq!(v.pairs, 9 * 5, "every frame from its next-shorter one, 9 brackets of 6");
    assert!(v.mae8 <= 4.5, "mae8 {} with pcalib", v.mae8);
    // The curve is what makes it work: plain linear scaling is nowhere near.
    let lin = validate(&seq, &Response::linear(), &ValidateConfig::default()).unwrap();
    assert!(lin.mae8 > 20.0, "linear mae8 {}", lin.mae8);
}

#[test]
fn a_response_calibrated_from_the_sample_predicts_it() {
    let seq = Sequence::open(&fixture::boreal()).unwrap();
    let cal = calibrate(&seq, &CalibrateConfig::default()).unwrap();
    let v = validate(&seq, &cal.response, &ValidateConfig::default()).unwrap();
    assert!(v.mae8 <= 5.0, "mae8 {} with the calibrated response", v.mae8);
    // Written and read back through the g_func format, it is the same curve.
    let dir = fixture::tempdir();
    let p = dir.path().join("crf.yaml");
    std::fs::write(&p, cal.response.to_g_func_yaml()).unwrap();
    let back = Response::from_g_func_yaml(&p).unwrap();
    for (a, b) in back.samples().iter().zip(cal.response.samples()) {
        assert!((a - b).abs() < 1e-9);
    }
}

#[test]
fn calibration_recovers_the_synthetic_cameras_curve() {
    let dir = fixture::hallway();
    let seq = Sequence::open(dir).unwrap();
    let truth = Response::from_g_func_yaml(&dir.join("crf.yaml")).unwrap();
    let cal = calibrate(&seq, &CalibrateConfig::default()).unwrap();
    // Offsets are free (g(128) = 0 vs the truth's own); compare shapes over the levels this
    // scene shows often (its bright end is mostly a clipped window, so little data up there).
    let (t, c) = (truth.samples(), cal.response.samples());
    let off = t[128] - c[128];
    for z in (30..=195).step_by(5) {
        assert!((c[z] + off - t[z]).abs() < 0.1, "level {z}: {} vs {}", c[z] + off, t[z]);
    }
    let v_truth = validate(&seq, &truth, &ValidateConfig::default()).unwrap();
    let v_cal = validate(&seq, &cal.response, &ValidateConfig::default()).unwrap();
    assert!(v_truth.mae8 < 2.0, "the generator's own curve predicts its brackets: {}", v_truth.mae8);
    assert!(v_cal.mae8 < v_truth.mae8 + 1.0, "calibrated {} vs truth {}", v_cal.mae8, v_truth.mae8);
}
