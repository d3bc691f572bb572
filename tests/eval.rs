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
    let args = evaluation::eval::EvalArgs {
        seq: Some(seq.into()),
        controller: Some("builtin".into()),
        speed: 2,
        reward: sim::reward::RewardKind::Feat,
        out: Some(out.clone()),
        json: true,
        crf: None,
        size: evaluation::eval::WORK_SIZE,
        judge: Default::default(),
    };
    let run = evaluation::eval::eval_one(&args).unwrap();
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
    // 60 brackets for the whole path, shown at x2: fast motion, and the VO tracks part of it.
    assert!(ours.pairs == 29 && ours.lost_pairs < ours.pairs, "VO lost {} of {} pairs", ours.lost_pairs, ours.pairs);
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
    let seq = fixture::hallway().to_str().unwrap();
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
    // Two columns of one name would also share the folder of their frames.
    let e =
        expo(&["eval", "table", "--seq", seq, "--judge", "expo", "--controllers", "builtin,zhang,builtin", "--out", o])
            .unwrap_err();
    assert!(format!("{e:#}").contains("two share the column name `builtin`"), "{e:#}");
}

#[test]
fn the_table_has_every_cell_for_every_method_and_marks_the_best_and_the_failures() {
    let d = fixture::tempdir();
    let out = d.path().join("table");
    let (a, b) = (fixture::scene("switch", 160), fixture::scene("corridor", 100));
    let methods = ["builtin", "zhang24", "kim", "fixed:30"];
    let args = evaluation::eval::TableArgs {
        seq: vec![a.to_path_buf(), b.to_path_buf()],
        speeds: vec![1, 2],
        controllers: methods.iter().map(|s| s.to_string()).collect(),
        out: out.clone(),
        json: true,
        size: (256, 192),
        no_cache: false,
        plan: false,
        judge: evaluation::eval::JudgeArgs { judge: Some(evaluation::judge::JudgeKind::Expo), ..Default::default() },
    };
    let (md, cells) = evaluation::eval::table(&args).unwrap();
    assert_eq!(cells.len(), 2 * 2 * methods.len(), "{cells:?}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(json["judge"], "expo");
    let rows = json["cells"].as_array().unwrap();
    for seq in [a, b] {
        let name = seq.file_name().unwrap().to_string_lossy().into_owned();
        for speed in [1, 2] {
            for m in methods {
                let c = rows
                    .iter()
                    .find(|c| c["seq"] == name.as_str() && c["speed"] == speed && c["controller"] == m)
                    .unwrap_or_else(|| panic!("no cell for {m} on {name} x{speed}"));
                for k in [
                    "rpe_trans_max",
                    "rpe_trans_rmse",
                    "relocalisations",
                    "lost_pairs",
                    "failed",
                    "reaction_frames",
                    "ms_per_frame",
                ] {
                    assert!(!c[k].is_null() || k.starts_with("rpe") && c["failed"] == true, "{k} missing: {c}");
                }
            }
        }
    }
    // 30 µs, held, is black on these scenes: its VO cannot track, and the table says so.
    let dark: Vec<&evaluation::eval::Cell> = cells.iter().filter(|c| c.controller == "fixed:30").collect();
    assert!(dark.iter().all(|c| c.failed), "{dark:?}");
    // One bold cell per row that has a cell that did not fail.
    for line in md.lines().filter(|l| l.contains(" | x")) {
        // The last column is the no-motion reference, never bold.
        let cols: Vec<&str> = line.split('|').collect();
        assert!(cols[cols.len() - 2].contains(" / ") && !cols[cols.len() - 2].contains("**"), "{line}");
        let cells_ok = cols[..cols.len() - 2].iter().filter(|c| c.contains(" / ")).count();
        assert!(cells_ok == 0 || line.matches("**").count() == 2, "{line}");
    }
    assert!(out.join("table.md").is_file() && out.join("reaction.png").is_file());
    // The switch scene's light steps give each method its reaction times.
    let sw = a.file_name().unwrap().to_string_lossy().into_owned();
    assert!(cells.iter().filter(|c| c.seq == sw && c.speed == 1).all(|c| !c.reaction_frames.is_empty()));
}

/// Built-in auto exposure except for frames `dark`, where it holds 30 µs (black on these scenes).
struct Blackout {
    inner: imaging::builtin::BuiltIn,
    dark: std::ops::Range<usize>,
    frame: usize,
}

impl imaging::control::Controller for Blackout {
    fn name(&self) -> String {
        "blackout".into()
    }
    fn reset(&mut self) {
        self.frame = 0;
    }
    fn next_exposure(&mut self, obs: &imaging::control::Observation, e: imaging::Exposure) -> imaging::Exposure {
        self.frame += 1;
        let next = self.inner.next_exposure(obs, e);
        if self.dark.contains(&self.frame) {
            imaging::Exposure(30.0)
        } else if self.dark.contains(&(self.frame - 1)) {
            // Back to where auto exposure was before the dark frames.
            imaging::Exposure(2000.0)
        } else {
            next
        }
    }
}

#[test]
fn the_vo_loses_track_on_black_frames_counts_it_and_tracks_again() {
    let seq = fixture::scene("hallway", 120);
    let data = std::sync::Arc::new(sim::env::SequenceData::load(seq, (256, 192), None).unwrap());
    let cfg = sim::eval::EvalConfig { reward: sim::reward::RewardKind::Stat, ..Default::default() };
    let mut bright = imaging::builtin::BuiltIn::default();
    let clean = sim::eval::evaluate(&data, &mut bright, &cfg).unwrap().summary.vo.unwrap();
    assert!(!clean.stays_lost && clean.lost_pairs < 30, "auto exposure over the hallway keeps track: {clean:?}");
    let mut dark = Blackout { inner: imaging::builtin::BuiltIn::default(), dark: 50..65, frame: 0 };
    let run = sim::eval::evaluate(&data, &mut dark, &cfg).unwrap();
    let means: Vec<f64> = run.records[50..65].iter().map(|r| r.mean_intensity).collect();
    assert!(means.iter().all(|&m| m < 0.02), "the dark frames are black: {means:?}");
    let vo = run.summary.vo.unwrap();
    assert!(vo.losses >= 1 && vo.relocalisations >= 1, "lost and made a new map: {vo:?}");
    // Every pair into, within and out of the black stretch is lost (15 frames: 16 pairs) on top
    // of what the clean run lost, and the VO initialises again once the light is back.
    assert!(vo.lost_pairs >= 16 && vo.lost_pairs >= clean.lost_pairs + 10, "{vo:?} vs {clean:?}");
    assert!(!vo.stays_lost, "{vo:?}");
    // Held black throughout, it never starts: a failure.
    let mut black = imaging::fixed::Fixed(imaging::Exposure(30.0));
    let vo = sim::eval::evaluate(&data, &mut black, &cfg).unwrap().summary.vo.unwrap();
    assert!(vo.stays_lost && vo.lost_pairs * 10 >= vo.pairs * 9, "{vo:?}");
}

#[test]
fn the_shipped_agents_load_and_beat_a_fixed_exposure_on_inliers_on_the_held_out_switch_scene() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let seq = fixture::scene("switch", 160);
    let data = std::sync::Arc::new(sim::env::SequenceData::load(seq, (256, 192), None).unwrap());
    let run = |spec: &str| {
        let (mut c, side) = evaluation::eval::controller(spec, &data).unwrap();
        let cfg = sim::eval::EvalConfig {
            reward: sim::reward::RewardKind::Feat,
            state_size: side,
            vo: false,
            ..Default::default()
        };
        sim::eval::evaluate(&data, c.as_mut(), &cfg).unwrap().summary
    };
    // The demo's fixed exposure: right for the lit office, far too dark when the lights go off.
    let fixed = run("fixed:3000");
    for agent in ["drl-stat", "drl-feat", "drl-pose"] {
        let file = models.join(format!("{agent}.safetensors"));
        assert!(file.is_file(), "{} is shipped", file.display());
        assert!(models.join(format!("{agent}.md")).is_file(), "{agent} has a model card");
        let s = run(&format!("policy:{}", file.display()));
        assert!(
            s.mean_inliers > 1.2 * fixed.mean_inliers,
            "{agent}: {:.1} inliers a frame, fixed:3000 {:.1}",
            s.mean_inliers,
            fixed.mean_inliers
        );
        // It reacts to the lights going off and on, timed back to the level it held before each
        // step (DRL-feat sits over mid-grey and DRL-pose may sit under it, so mid-grey cannot
        // time them); a held exposure does not get back to its level after the second.
        assert_eq!(s.settle_frames.len(), 2, "{agent}: {:?}", s.settle_frames);
        assert!(s.settle_frames.iter().all(|r| r.is_some_and(|f| f < 60)), "{agent}: {:?}", s.settle_frames);
    }
    assert!(fixed.settle_frames.iter().any(|r| r.is_none()), "{:?}", fixed.settle_frames);
}

/// Worlds, not only runs: two seeds of one scene, named `<scene>-s<seed>`, make one row over
/// worlds whose figures are the medians of the per-world cells (computed here from the cells,
/// not by the code under test), with the same verdict twice.
#[test]
fn sequences_of_one_scene_make_a_row_over_worlds_with_figures_from_their_cells() {
    let d = fixture::tempdir();
    let mut seqs = Vec::new();
    // Dev seeds (docs/seeds.md): the test seeds 11-13 are for the table alone.
    for seed in [3u64, 4] {
        let to = d.path().join(format!("switch-s{seed}"));
        fixture::copy_seq(fixture::scene_seeded("switch", 60, 60, seed), &to);
        seqs.push(to);
    }
    let methods = ["builtin", "zhang24", "fixed:100", "fixed:20000"];
    let args = |out: &str| evaluation::eval::TableArgs {
        seq: seqs.clone(),
        speeds: vec![2],
        controllers: methods.iter().map(|s| s.to_string()).collect(),
        out: d.path().join(out),
        json: true,
        size: (256, 192),
        no_cache: false,
        plan: false,
        judge: evaluation::eval::JudgeArgs { judge: Some(evaluation::judge::JudgeKind::Expo), ..Default::default() },
    };
    let (md, cells) = evaluation::eval::table(&args("a")).unwrap();
    assert!(md.contains("Over worlds"), "{md}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path().join("a/table.json")).unwrap()).unwrap();
    let worlds = json["worlds"].as_array().unwrap();
    assert_eq!(worlds.len(), 1, "{worlds:?}");
    assert_eq!(worlds[0]["scene"], "switch");
    assert_eq!(worlds[0]["worlds"], serde_json::json!(["switch-s3", "switch-s4"]));
    for (i, m) in methods.iter().enumerate() {
        // One run per cell (expo's VO): the row figure is the mean of the two worlds' RMSE,
        // a failure counting as the failure threshold.
        let per: Vec<f64> = ["switch-s3", "switch-s4"]
            .iter()
            .map(|w| {
                let c = cells.iter().find(|c| c.seq == *w && c.controller == *m).unwrap();
                if c.failed {
                    evaluation::eval::FAILURE_RMSE
                } else {
                    c.rpe_trans_rmse_all.unwrap().min(evaluation::eval::FAILURE_RMSE)
                }
            })
            .collect();
        let got = worlds[0]["cells"][i]["summary"]["median"].as_f64().unwrap();
        assert!((got - (per[0] + per[1]) / 2.0).abs() < 1e-9, "{m}: {got} against {per:?}");
        let failed = per.iter().filter(|&&p| p >= evaluation::eval::FAILURE_RMSE).count() as u64;
        assert_eq!(worlds[0]["cells"][i]["summary"]["worlds_failed"], failed, "{m}");
    }
    let best = worlds[0]["best"].as_str().map(String::from);
    assert!(best.is_none() || worlds[0]["leading"].as_array().unwrap().iter().any(|l| l.as_str() == best.as_deref()));
    // The same command, the same verdict over worlds.
    evaluation::eval::table(&args("b")).unwrap();
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path().join("b/table.json")).unwrap()).unwrap();
    assert_eq!(again["worlds"], json["worlds"]);
    // How each reward ranks what the judge ranked (`expo eval rewards`): every controller of
    // each world run again under each reward, beside the judge's median of that cell.
    let r = evaluation::rewards::RewardsArgs {
        table: vec![d.path().join("a/table.json")],
        data: d.path().to_path_buf(),
        scenes: Vec::new(),
        controllers: Vec::new(),
        rewards: Vec::new(),
        out: d.path().join("rewards"),
        measured: None,
    };
    let page = evaluation::rewards::measure(&r).unwrap();
    assert_eq!(page.rewards, ["stat", "feat", "pose", "track"]);
    assert_eq!(page.measured.len(), 2 * methods.len());
    for m in &page.measured {
        let c = cells.iter().find(|c| c.seq == m.world && c.controller == m.controller).unwrap();
        let want = if c.failed {
            evaluation::eval::FAILURE_RMSE
        } else {
            c.rpe_trans_rmse_all.unwrap().min(evaluation::eval::FAILURE_RMSE)
        };
        assert!(
            (m.judge_median - want).abs() < 1e-12,
            "{}: {} against the cell's {want}",
            m.controller,
            m.judge_median
        );
        assert_eq!(m.rewards.len(), 4);
        assert!(m.rewards.iter().all(|v| v.is_finite()), "{m:?}");
    }
    let at = |w: &str, c: &str| page.measured.iter().find(|m| m.world == w && m.controller == c).unwrap();
    for w in ["switch-s3", "switch-s4"] {
        // 100 us is near black on the switch scene: a mean far from mid-grey (stat), few
        // detections (feat), no pose (pose), no tracks (track), each below Built-in's. (20 ms
        // is not burnt out here: the switch's lamps are dim, and the judge keeps it.)
        let (b, dark) = (at(w, "builtin"), at(w, "fixed:100"));
        for k in 0..4 {
            assert!(b.rewards[k] > dark.rewards[k], "{w}, {}: {b:?} against {dark:?}", page.rewards[k]);
        }
        assert!(dark.rewards[3] < b.rewards[3] / 10.0, "{w}: near-black frames keep next to no track");
    }
    assert_eq!(page.agreement.len(), 4, "one row, four rewards");
    assert!(page.agreement.iter().all(|a| a.rho.len() == 2), "{:?}", page.agreement);
    // Two held exposures a world: too few for a ranking of their own.
    assert!(page.held.iter().all(|a| a.rho_mean.is_none()), "{:?}", page.held);
    let md = evaluation::rewards::page(&page);
    assert!(md.contains("| switch x2 |") && md.contains("rho"), "{md}");
    // The page again from its JSON, without running anything: the same page.
    evaluation::rewards::run(&r).unwrap();
    let again = evaluation::rewards::remake(&d.path().join("rewards/rewards.json")).unwrap();
    assert_eq!(evaluation::rewards::page(&again), md);
    // An unknown scene is an error naming it, not an empty page.
    let none = evaluation::rewards::RewardsArgs { scenes: vec!["attic".into()], ..r.clone() };
    let err = evaluation::rewards::measure(&none).err().expect("no row").to_string();
    assert!(err.contains("attic"), "{err}");
    // Folder names: only a trailing -s<digits> makes a world.
    assert_eq!(evaluation::eval::world_of("corridor-s11"), Some("corridor"));
    assert_eq!(evaluation::eval::world_of("hallway-seq"), None);
    assert_eq!(evaluation::eval::world_of("switch"), None);
    assert_eq!(evaluation::eval::world_of("-s3"), None);
}

/// The table keeps each judged cell in OUT/cells/: the same command again reads every cell back
/// (the same table.json), a run cut short resumes from the cells it finished, and the key moves
/// with anything that moves a verdict (weights, judge settings, size, speed, sequence).
#[test]
fn a_table_run_again_or_cut_short_picks_up_its_cells_and_their_key_moves_with_the_inputs() {
    let d = fixture::tempdir();
    let seq = fixture::scene("switch", 40);
    let args = evaluation::eval::TableArgs {
        seq: vec![seq.to_path_buf()],
        speeds: vec![1, 2],
        controllers: vec!["builtin".into(), "zhang24".into()],
        out: d.path().join("t"),
        json: true,
        size: (256, 192),
        no_cache: false,
        plan: false,
        judge: evaluation::eval::JudgeArgs { judge: Some(evaluation::judge::JudgeKind::Expo), ..Default::default() },
    };
    evaluation::eval::table(&args).unwrap();
    let cells_dir = d.path().join("t/cells");
    let files = |dir: &Path| {
        let mut v: Vec<(String, std::time::SystemTime)> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .map(|e| (e.file_name().to_string_lossy().into_owned(), e.metadata().unwrap().modified().unwrap()))
            .collect();
        v.sort();
        v
    };
    let first = files(&cells_dir);
    assert_eq!(first.len(), 4, "one file per cell: {first:?}");
    let json1 = std::fs::read_to_string(d.path().join("t/table.json")).unwrap();
    // Run again: every cell read back, nothing judged or written again, the same table.
    evaluation::eval::table(&args).unwrap();
    assert_eq!(files(&cells_dir), first);
    assert_eq!(std::fs::read_to_string(d.path().join("t/table.json")).unwrap(), json1);
    // Cut short: one cell never finished. The next run judges it alone.
    std::fs::remove_file(cells_dir.join(&first[2].0)).unwrap();
    evaluation::eval::table(&args).unwrap();
    let after = files(&cells_dir);
    assert_eq!(after.len(), 4);
    for (i, (a, b)) in first.iter().zip(&after).enumerate() {
        assert_eq!(a.0, b.0, "the same keys");
        assert_eq!(a.1 == b.1, i != 2, "only the missing cell was judged again");
    }
    // The key.
    let w1 = d.path().join("a.safetensors");
    let w2 = d.path().join("b.safetensors");
    std::fs::write(&w1, b"weights one").unwrap();
    std::fs::write(&w2, b"weights two").unwrap();
    let key =
        |spec: &str, size, speed, judge: &str| evaluation::eval::cell_key("seq", spec, size, speed, judge).unwrap();
    let base = key(&format!("policy:{}", w1.display()), (256, 192), 2, "expo repeats=1");
    std::fs::write(&w2, b"weights one").unwrap();
    let same_bytes = key(&format!("policy:{}", w2.display()), (256, 192), 2, "expo repeats=1");
    assert_ne!(base, same_bytes, "the controller's spec is in the key too");
    std::fs::write(&w1, b"weights one, retrained").unwrap();
    assert_ne!(key(&format!("policy:{}", w1.display()), (256, 192), 2, "expo repeats=1"), base, "weights");
    std::fs::write(&w1, b"weights one").unwrap();
    assert_eq!(key(&format!("policy:{}", w1.display()), (256, 192), 2, "expo repeats=1"), base, "stable");
    assert_ne!(key(&format!("policy:{}", w1.display()), (256, 192), 2, "expo repeats=3"), base, "judge settings");
    assert_ne!(key(&format!("policy:{}", w1.display()), (512, 384), 2, "expo repeats=1"), base, "size");
    assert_ne!(key(&format!("policy:{}", w1.display()), (256, 192), 1, "expo repeats=1"), base, "speed");
    assert_ne!(
        evaluation::eval::cell_key("other", "builtin", (256, 192), 2, "j").unwrap(),
        evaluation::eval::cell_key("seq", "builtin", (256, 192), 2, "j").unwrap()
    );
    // The sequence's digest moves with any byte of it.
    let copy = d.path().join("copy");
    fixture::copy_seq(seq, &copy);
    let before = evaluation::eval::dir_digest(&copy).unwrap();
    assert_eq!(before, evaluation::eval::dir_digest(seq).unwrap(), "the same bytes under another folder");
    let mut cam0 = std::fs::read_to_string(copy.join("cam0.txt")).unwrap();
    cam0.push('\n');
    std::fs::write(copy.join("cam0.txt"), cam0).unwrap();
    assert_ne!(evaluation::eval::dir_digest(&copy).unwrap(), before);
}

/// scripts/paper_table.sh killed part-way and started again picks up where it stopped: the
/// cells it had judged are read back (not judged again: the same bytes), the rest judged, and
/// it ends with its results page. expo's own VO as judge, two dev worlds a scene, 40 brackets.
#[test]
fn the_paper_table_script_resumes_after_a_kill() {
    use std::os::unix::process::CommandExt;
    let d = fixture::tempdir();
    let out = d.path().join("out");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let expo_bin = launcher::bin_dir().expect("expo built (cargo build --release --workspace)").join("expo");
    let data = d.path().join("worlds");
    let start = |log: &Path| {
        std::process::Command::new("bash")
            .arg(root.join("scripts/paper_table.sh"))
            .arg(&out)
            .envs([
                ("EXPO_SKIP_SETUP", "1"),
                ("EXPO_TEST_SEEDS", "3 4"),
                ("EXPO_REPEATS", "1"),
                ("EXPO_BRACKETS", "40"),
                ("EXPO_SIZE", "256x192"),
                ("EXPO_JUDGE", "expo"),
                ("EXPO_CONTROLLERS", "builtin,fixed:1000,fixed:20000"),
                ("EXPO_SCENES_X1", "switch"),
                ("EXPO_SCENES_X2", "corridor"),
            ])
            .env("EXPO_BIN", &expo_bin)
            .env("EXPO_TEST_DATA", &data)
            .stdout(std::fs::File::create(log.with_extension("out")).unwrap())
            .stderr(std::fs::File::create(log).unwrap())
            .process_group(0)
            .spawn()
            .unwrap()
    };
    let cells = |part: &str| -> std::collections::BTreeMap<String, Vec<u8>> {
        std::fs::read_dir(out.join(part).join("cells"))
            .map(|rd| {
                rd.flatten()
                    .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                    .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
                    .collect()
            })
            .unwrap_or_default()
    };
    let log1 = d.path().join("first.log");
    let mut first = start(&log1);
    let t0 = std::time::Instant::now();
    while cells("x1").len() < 2 {
        assert!(
            first.try_wait().unwrap().is_none(),
            "ended before it was killed: {}",
            std::fs::read_to_string(&log1).unwrap()
        );
        assert!(t0.elapsed().as_secs() < 300, "no cell kept in 5 min: {}", std::fs::read_to_string(&log1).unwrap());
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // The script and the expo it runs, at once.
    unsafe {
        libc::kill(-(first.id() as i32), libc::SIGKILL);
    }
    first.wait().unwrap();
    let kept = cells("x1");
    assert!((2..6).contains(&kept.len()), "killed part-way through x1's 6 cells: {} kept", kept.len());
    assert!(!out.join("results.md").exists());
    let log2 = d.path().join("second.log");
    let status = start(&log2).wait().unwrap();
    let second =
        std::fs::read_to_string(log2.with_extension("out")).unwrap() + &std::fs::read_to_string(&log2).unwrap();
    assert!(status.success(), "{second}");
    // It said what it would take, and what it read back, first.
    assert!(
        second.contains(&format!("6 cells (2 sequences x 1 speeds x 3 controllers), {} read back", kept.len())),
        "{second}"
    );
    assert!(
        second.contains(&format!("expo: {} of 6 cells judged before with the same inputs", kept.len())),
        "{second}"
    );
    let after = cells("x1");
    assert_eq!(after.len(), 6);
    for (k, v) in &kept {
        assert_eq!(after.get(k), Some(v), "cell {k} read back, not judged again");
    }
    assert_eq!(cells("x2").len(), 6);
    let page = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(page.contains("| switch x1 | 2 |") && page.contains("| corridor x2 | 2 |"), "{page}");
    assert!(page.contains("Held all the way: fixed:1000, fixed:20000."), "{page}");
}

/// docs/results.md and the README's results block are what `expo eval results` makes from the
/// committed tables (docs/results/*.table.json): the prose about the test table cannot drift
/// from it.
#[test]
fn the_committed_results_page_and_readme_block_are_what_the_committed_tables_say() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = root.join("docs/results");
    let t = |n: &str| dir.join(n).to_string_lossy().into_owned();
    let d = fixture::tempdir();
    let page = d.path().join("results.md");
    let readme = d.path().join("README.md");
    std::fs::copy(root.join("README.md"), &readme).unwrap();
    expo(&[
        "eval",
        "results",
        "--table",
        &t("x1.table.json"),
        "--table",
        &t("x2.table.json"),
        "--again",
        &t("again-x1.table.json"),
        "--again",
        &t("again-x2.table.json"),
        "--out",
        page.to_str().unwrap(),
        "--readme",
        readme.to_str().unwrap(),
    ])
    .unwrap();
    let committed = std::fs::read_to_string(root.join("docs/results.md")).unwrap();
    assert_eq!(
        std::fs::read_to_string(&page).unwrap(),
        committed,
        "docs/results.md: run the command in docs/results/README"
    );
    assert_eq!(
        std::fs::read_to_string(&readme).unwrap(),
        std::fs::read_to_string(root.join("README.md")).unwrap(),
        "README.md's results block: run the command in docs/results/README"
    );
}
