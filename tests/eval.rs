use crate::fixture::{self, expo};
use std::path::Path;

fn evo_python() -> String {
    std::env::var("EXPO_EVO_PYTHON")
        .ok()
        .or_else(|| option_env!("EXPO_EVO_PYTHON").map(String::from))
        .expect("EXPO_EVO_PYTHON is set by scripts/setup.sh (.cargo/config.toml)")
}

/// evo's own RPE (delta 1 frame, no alignment) on two TUM files: [trans rmse, trans max, rot rmse, rot max].
fn evo_rpe(gt: &Path, est: &Path) -> Vec<f64> {
    let script = r#"
import json, sys
from evo.tools import file_interface
from evo.core import metrics, sync
ref = file_interface.read_tum_trajectory_file(sys.argv[1])
est = file_interface.read_tum_trajectory_file(sys.argv[2])
ref, est = sync.associate_trajectories(ref, est)
out = []
for rel in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
    rpe = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
    rpe.process_data((ref, est))
    s = rpe.get_all_statistics()
    out += [s["rmse"], s["max"]]
print(json.dumps(out))
"#;
    let o = std::process::Command::new(evo_python()).arg("-c").arg(script).arg(gt).arg(est).output().expect("run evo");
    assert!(o.status.success(), "evo failed: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("evo's JSON")
}

#[test]
fn eval_writes_its_outputs_and_our_rpe_matches_evos() {
    let d = fixture::tempdir();
    let out = d.path().join("eval");
    let seq = fixture::scene("courtyard", 60);
    let args = launch::eval::EvalArgs {
        seq: Some(seq.into()),
        controller: Some("builtin".into()),
        speed: 2,
        reward: imaging::reward::RewardKind::Feat,
        out: Some(out.clone()),
        json: true,
        crf: None,
    };
    let run = launch::eval::eval_one(&args).unwrap();
    assert_eq!(run.summary.frames, 30, "speed 2 shows every other bracket");
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    for col in [
        "frame",
        "exposure",
        "time_us",
        "gain_db",
        "mean_intensity",
        "under_fraction",
        "over_fraction",
        "orb_detections",
        "inliers",
        "reward",
    ] {
        assert!(header.split(',').any(|c| c == col), "{col} in {header}");
    }
    assert_eq!(csv.lines().count(), 31);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for k in [
        "frames",
        "mean_intensity",
        "saturated_fraction",
        "mean_inliers",
        "mean_reward",
        "ms_per_frame",
        "reaction_frames",
    ] {
        assert!(summary.get(k).is_some(), "summary has {k}");
    }
    for png in ["exposure.png", "inliers.png"] {
        assert!(std::fs::metadata(out.join(png)).unwrap().len() > 5000, "{png} drawn");
    }
    let ours = run.summary.vo.as_ref().expect("the synthetic sequence has ground truth");
    assert!(ours.failures < 5, "VO failed on {} pairs", ours.failures);
    let theirs = evo_rpe(&out.join("groundtruth_tum.txt"), &out.join("vo_tum.txt"));
    let mine = [ours.rpe_trans_rmse, ours.rpe_trans_max, ours.rpe_rot_rmse_deg, ours.rpe_rot_max_deg];
    for (name, (a, b)) in ["trans rmse", "trans max", "rot rmse", "rot max"].iter().zip(mine.iter().zip(&theirs)) {
        assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "{name}: ours {a}, evo {b}");
    }
}

#[test]
fn compare_draws_shared_charts_a_table_and_a_strip() {
    let d = fixture::tempdir();
    let out = d.path().join("cmp");
    let seq = fixture::scene("switch", 160);
    expo(&[
        "eval",
        "compare",
        "--seq",
        seq.to_str().unwrap(),
        "--controllers",
        "builtin,fixed:3000",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("| builtin |") && md.contains("| fixed:3000 |"), "{md}");
    for f in [
        "exposure.png",
        "inliers.png",
        "mean_intensity.png",
        "strip.png",
        "builtin/frames.csv",
        "fixed_3000/summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let strip = imaging::imageio::read_u16(&out.join("strip.png")).err();
    assert!(strip.is_some(), "the strip is 8-bit");
}

#[test]
fn bad_controllers_and_missing_ground_truth_are_clear_errors() {
    let d = fixture::tempdir();
    let o = d.path().to_str().unwrap();
    let seq = fixture::corridor().to_str().unwrap();
    let e = expo(&["eval", "--seq", seq, "--controller", "autopilot", "--out", o]).unwrap_err();
    assert!(format!("{e:#}").contains("unknown controller `autopilot`"), "{e:#}");
    let e = expo(&["eval", "--seq", seq, "--controller", "fixed:x", "--out", o]).unwrap_err();
    assert!(format!("{e:#}").contains("fixed:<exposure in µs>"), "{e:#}");
    let e = expo(&["eval", "--seq", seq, "--controller", "builtin", "--reward", "joy", "--out", o]).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("'joy'") && e.contains("--reward") && e.contains("stat, feat, pose"), "{e}");
    let boreal = fixture::boreal();
    let e =
        expo(&["eval", "--seq", boreal.to_str().unwrap(), "--controller", "builtin", "--reward", "pose", "--out", o])
            .unwrap_err();
    assert!(format!("{e:#}").contains("groundtruth.txt"), "{e:#}");
    let e = expo(&["eval", "--controller", "builtin"]).unwrap_err();
    assert!(format!("{e:#}").contains("--seq, --out"), "{e:#}");
}
