use crate::fixture;
use common::control::{classical, Allocation, Controller};
use common::eval::{evaluate, EvalConfig};

fn run(scene: &'static str, spec: &str) -> common::eval::EvalRun {
    // The switch scene needs length for its lights-off stretch to outlast a reaction.
    let data = fixture::data(fixture::scene(scene, if scene == "switch" { 300 } else { 160 }));
    let mut c: Box<dyn Controller> = classical(spec, &data.response).unwrap();
    evaluate(&data, c.as_mut(), &EvalConfig { vo: false, ..EvalConfig::default() }).unwrap()
}

#[test]
fn builtin_holds_the_target_on_switch_and_corridor_and_reports_reaction_time() {
    for scene in ["switch", "corridor"] {
        let r = run(scene, "builtin");
        let s = &r.summary;
        assert!(
            s.on_target_fraction >= 0.75,
            "{scene}: on target on {:.0}% of settled frames",
            100.0 * s.on_target_fraction
        );
        if scene == "switch" {
            // Lights off, lights on: two steps, each recovered from within the run.
            assert_eq!(s.reaction_frames.len(), 2, "{:?}", s.reaction_frames);
            assert!(s.reaction_frames.iter().all(|f| f.is_some_and(|f| f > 0 && f < 60)), "{:?}", s.reaction_frames);
        }
    }
}

#[test]
fn shim_and_zhang_choose_sensible_bounded_exposures() {
    for spec in ["shim", "zhang"] {
        for scene in ["corridor", "courtyard"] {
            let r = run(scene, spec);
            assert!(r.records.iter().all(|f| f.exposure.is_finite() && (50.0..=2.0e6).contains(&f.exposure)));
            let ok = r.records.iter().filter(|f| (0.2..=0.85).contains(&f.mean_intensity)).count();
            assert!(
                ok as f64 >= 0.7 * r.records.len() as f64,
                "{spec} on {scene}: only {ok} of {} frames reasonably exposed",
                r.records.len()
            );
            assert!(r.summary.mean_inliers > 50.0, "{spec} on {scene}: {} inliers", r.summary.mean_inliers);
        }
    }
}

#[test]
fn fixed_exposure_stays_fixed_and_allocation_splits_it() {
    let r = run("corridor", "fixed:30000");
    assert!(r.records[1..].iter().all(|f| f.exposure == 30000.0));
    let (t, g) = Allocation::default().split(common::Exposure(30000.0));
    assert_eq!(t, 20000.0);
    assert!((g - 20.0 * 1.5f64.log10()).abs() < 1e-12);
    assert!(r.records[1..].iter().all(|f| f.time_us == 20000.0 && (f.gain_db - g).abs() < 1e-9));
}
