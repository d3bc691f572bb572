use crate::fixture;
use imaging::{
    control::{Allocation, Controller},
    registry::classical,
};
use sim::eval::{evaluate, EvalConfig};

fn data_for(scene: &'static str) -> std::sync::Arc<sim::env::SequenceData> {
    // The switch scene needs length for its lights-off stretch to outlast a reaction.
    fixture::data(fixture::scene(scene, if scene == "switch" { 300 } else { 160 }))
}

/// `spec` over `scene` from an initial exposure `ev` stops off the sequence's reference.
fn run_from(scene: &'static str, spec: &str, ev: f64) -> sim::eval::EvalRun {
    let data = data_for(scene);
    let initial = imaging::Exposure(data.expo_ref[0].0 * 2f64.powf(ev));
    let mut c: Box<dyn Controller> = classical(spec, &data.response).unwrap();
    evaluate(&data, c.as_mut(), &EvalConfig { vo: false, initial: Some(initial), ..EvalConfig::default() }).unwrap()
}

fn run(scene: &'static str, spec: &str) -> sim::eval::EvalRun {
    run_from(scene, spec, 0.0)
}

#[test]
fn builtin_holds_the_target_from_a_bad_start_where_a_fixed_exposure_does_not() {
    for scene in ["switch", "hallway"] {
        let data = data_for(scene);
        for ev in [-4.0, 4.0] {
            let r = run_from(scene, "builtin", ev);
            let s = &r.summary;
            assert!(
                s.on_target_fraction >= 0.75,
                "{scene} from {ev:+} EV: on target on {:.0}% of settled frames",
                100.0 * s.on_target_fraction
            );
            if scene == "switch" {
                // Lights off, lights on: two steps, each recovered from within the run.
                assert_eq!(s.reaction_frames.len(), 2, "{:?}", s.reaction_frames);
                assert!(
                    s.reaction_frames.iter().all(|f| f.is_some_and(|f| f > 0 && f < 60)),
                    "{:?}",
                    s.reaction_frames
                );
            }
            // The same criterion fails an exposure held where the run started.
            let held = format!("fixed:{}", data.expo_ref[0].0 * 2f64.powf(ev));
            let f = run_from(scene, &held, ev).summary.on_target_fraction;
            assert!(f < 0.75, "{scene}: a fixed exposure {ev:+} EV off passes the test ({:.0}%)", 100.0 * f);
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
    let (t, g) = Allocation::default().split(imaging::Exposure(30000.0));
    assert_eq!(t, 20000.0);
    assert!((g - 20.0 * 1.5f64.log10()).abs() < 1e-12);
    assert!(r.records[1..].iter().all(|f| f.time_us == 20000.0 && (f.gain_db - g).abs() < 1e-9));
}

#[test]
fn zhang24_jumps_to_a_good_exposure_from_its_bracket_and_reacts_to_each_light_step_first() {
    for ev in [-4.0, 4.0] {
        let r = run_from("switch", "zhang24", ev);
        let s = &r.summary;
        // From a bad start, one bracket decision: a sensibly exposed frame straight away.
        let second = r.records[1].mean_intensity;
        assert!((0.2..=0.8).contains(&second), "from {ev:+} EV the first decision gave mean {second:.2}");
        assert!(s.on_target_fraction >= 0.75, "from {ev:+} EV: on target on {:.0}%", 100.0 * s.on_target_fraction);
        assert_eq!(s.reaction_frames.len(), 2, "{:?}", s.reaction_frames);
        let b = run_from("switch", "builtin", ev).summary.reaction_frames;
        for (z, b) in s.reaction_frames.iter().zip(&b) {
            let (z, b) = (z.expect("zhang24 recovered"), b.expect("builtin recovered"));
            assert!(z <= 3, "zhang24 took {z} frames to react to a light step");
            assert!(z < b, "zhang24 ({z} frames) not faster than Built-in ({b})");
        }
    }
    // Without a bracket (a camera that cannot capture one) it still holds mid-grey.
    let data = data_for("corridor");
    let mut c = imaging::zhang24::Zhang24::new(&data.response);
    let frame = &data.brackets[0].images[2];
    let obs = imaging::control::Observation { frame, stack: &[], bracket: None };
    let e = imaging::Exposure(1000.0);
    let m = frame.mean_normalised();
    let next = Controller::next_exposure(&mut c, &obs, e).0;
    assert!((m < 0.5) == (next > 1000.0), "mean {m:.2}: moved to {next} the wrong way");
}

#[test]
fn kim_reaches_the_target_range_and_reacts_to_each_light_step() {
    for ev in [-4.0, 4.0] {
        let r = run_from("switch", "kim", ev);
        let s = &r.summary;
        let settled = r.records[30..].iter().filter(|f| (0.25..=0.75).contains(&f.mean_intensity)).count();
        assert!(
            settled as f64 >= 0.8 * (r.records.len() - 30) as f64,
            "kim from {ev:+} EV: {settled} of {} settled frames in range",
            r.records.len() - 30
        );
        assert_eq!(s.reaction_frames.len(), 2, "{:?}", s.reaction_frames);
        assert!(s.reaction_frames.iter().all(|f| f.is_some_and(|f| f < 60)), "{:?}", s.reaction_frames);
        // A held exposure fails the same range test.
        let data = data_for("switch");
        let held = format!("fixed:{}", data.expo_ref[0].0 * 2f64.powf(ev));
        let h = run_from("switch", &held, ev);
        let ok = h.records[30..].iter().filter(|f| (0.25..=0.75).contains(&f.mean_intensity)).count();
        assert!((ok as f64) < 0.8 * (h.records.len() - 30) as f64, "a fixed exposure passes the range test");
    }
}

/// A controller that aims low (Built-in at 0.2, as DRL-pose may aim) never comes back within
/// 0.1 of mid-grey, so its reaction to the switch's steps is measured back to within 20% of its
/// own level (`settle_frames`; the switch's steps are about 1.1 EV, so a fixed ±0.1 band around
/// 0.2 would hold the darkened frames too): it gets there within 60 frames of each step; a held exposure gets back to
/// its level only when the light itself comes back (75 frames after the first step here), or
/// never.
#[test]
fn a_controller_aiming_low_is_timed_back_to_its_own_level_and_a_held_exposure_never_gets_there() {
    let data = data_for("switch");
    let cfg = EvalConfig { vo: false, ..EvalConfig::default() };
    let mut low = imaging::builtin::BuiltIn { target: 0.2, ..Default::default() };
    let s = evaluate(&data, &mut low, &cfg).unwrap().summary;
    assert_eq!(s.settle_frames.len(), 2, "{s:?}");
    assert!(s.mean_intensity < 0.35, "it aims low: {}", s.mean_intensity);
    assert!(s.settle_frames.iter().all(|f| f.is_some_and(|f| f > 0 && f < 60)), "{:?}", s.settle_frames);
    // Mid-grey is not its target: the mid-grey reaction cannot time it.
    assert!(s.on_target_fraction < 0.5, "{s:?}");
    let mut held = imaging::fixed::Fixed(imaging::Exposure(data.expo_ref[0].0));
    let h = evaluate(&data, &mut held, &cfg).unwrap().summary;
    assert!(h.settle_frames.iter().all(|f| f.is_none_or(|f| f >= 60)), "{:?}", h.settle_frames);
    assert!(h.settle_frames.iter().any(|f| f.is_none()), "{:?}", h.settle_frames);
    // Built-in at mid-grey: both measures agree within a few frames.
    let b = run("switch", "builtin").summary;
    for (r, s) in b.reaction_frames.iter().zip(&b.settle_frames) {
        let (r, s) = (r.unwrap(), s.unwrap());
        assert!(r.abs_diff(s) <= 5, "{:?} against {:?}", b.reaction_frames, b.settle_frames);
    }
}
