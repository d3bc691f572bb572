//! The table's judges: ORB-SLAM3 (the paper's) on our vocabulary and saved frames, expo's own
//! VO, and whether each can see exposure at all.

use crate::fixture::{self, expo};
use std::path::{Path, PathBuf};

/// A vocabulary from the short courtyard training scene, made once for the tests.
fn vocabulary() -> &'static Path {
    use std::sync::OnceLock;
    static VOC: OnceLock<PathBuf> = OnceLock::new();
    VOC.get_or_init(|| {
        let d = Box::leak(Box::new(fixture::tempdir()));
        let out = d.path().join("voc.txt");
        // Training scenes only (seed 1; the sequences judged below are other parts or scenes).
        let a = evaluation::vo::VocabularyArgs {
            seq: vec![
                fixture::scene_part("courtyard", 100, 300).to_path_buf(),
                fixture::scene("corridor", 200).to_path_buf(),
            ],
            out: out.clone(),
            k: 10,
            levels: 5,
            every: 2,
            max_descriptors: 100_000,
            seed: 1,
        };
        let r = evaluation::vo::vocabulary(&a).expect("vocabulary");
        assert!(r.words > 1000 && r.descriptors > 10_000, "{r:?}");
        out
    })
}

fn orbslam3(seq: &Path, controller: &str, speed: usize, repeats: usize, out: &Path) -> serde_json::Value {
    let (voc, sp, rp) = (vocabulary().to_str().unwrap(), speed.to_string(), repeats.to_string());
    let s = seq.to_str().unwrap();
    expo(&[
        "eval",
        "--seq",
        s,
        "--controller",
        controller,
        "--speed",
        &sp,
        "--judge",
        "orbslam3",
        "--vocab",
        voc,
        "--repeats",
        &rp,
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap();
    serde_json::from_str(&std::fs::read_to_string(out.join("orbslam3.json")).unwrap()).unwrap()
}

#[test]
fn the_vocabulary_loads_in_orbslam3_and_tracks_a_training_scene() {
    let text = std::fs::read_to_string(vocabulary()).unwrap();
    assert!(text.starts_with("10 5 0 0\n") && !text.ends_with('\n'));
    let d = fixture::tempdir();
    // (On the courtyard ORB-SLAM3 finds no initial map for its first 56 frames; on the corridor
    // at once.)
    let j = orbslam3(fixture::scene("corridor", 200), "builtin", 1, 1, d.path());
    let m = &j["median"];
    assert_eq!(m["crashed"], serde_json::Value::Null, "{j}");
    let (tracked, frames) = (m["tracked"].as_u64().unwrap(), m["frames"].as_u64().unwrap());
    assert_eq!(frames, 200);
    // ORB-SLAM3 initialises within the first frames and holds on the scene it learned words from.
    assert!(tracked >= 160, "ORB-SLAM3 tracked {tracked} of {frames}: {j}");
    assert!(m["rpe_trans_rmse"].as_f64().unwrap() < 0.2, "{j}");
    assert_eq!(m["failed"], false);
    // What ORB-SLAM3 said is kept beside the frames it saw.
    assert!(
        d.path().join("frames/orbslam3-run0.json").is_file() && d.path().join("frames/orbslam3-run0.log").is_file()
    );
}

#[test]
fn saved_frames_read_back_as_the_run_made_them() {
    let d = fixture::tempdir();
    let (out, frames) = (d.path().join("eval"), d.path().join("saved"));
    let seq = fixture::scene("switch", 40);
    expo(&[
        "eval",
        "--seq",
        seq.to_str().unwrap(),
        "--controller",
        "zhang",
        "--speed",
        "2",
        "--save-frames",
        frames.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let (saved, gt) = evaluation::judge::read_frames(&frames).unwrap();
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    let rows: Vec<Vec<String>> = csv.lines().skip(1).map(|l| l.split(',').map(String::from).collect()).collect();
    assert_eq!(saved.len(), rows.len());
    assert_eq!(saved.len(), 20, "40 brackets at x2");
    let gt = gt.expect("ground truth beside the frames");
    assert_eq!(gt.len(), saved.len());
    for (f, r) in saved.iter().zip(&rows) {
        // frames.csv: frame, bracket, exposure, time_us, gain_db, mean_intensity, ...
        let exposure: f64 = r[2].parse().unwrap();
        assert!((f.exposure_us - exposure).abs() <= 1e-9 * exposure, "{f:?} against {r:?}");
        let img = imaging::imageio::read_u8(&f.path).unwrap();
        assert_eq!((img.width, img.height), (256, 192));
        let mean = img.data.iter().map(|&v| f64::from(v)).sum::<f64>() / img.data.len() as f64 / 255.0;
        let csv_mean: f64 = r[5].parse().unwrap();
        assert!((mean - csv_mean).abs() < 0.01, "the saved frame is the one measured: {mean} against {csv_mean}");
    }
    // DSO's pinhole calibration: model and K in pixels, input size, no rectification, output size.
    let cam = std::fs::read_to_string(frames.join("camera.txt")).unwrap();
    let lines: Vec<Vec<&str>> = cam.lines().map(|l| l.split_whitespace().collect()).collect();
    assert_eq!(lines.len(), 4, "{cam}");
    assert_eq!((lines[0][0], lines[0].len(), lines[0][5]), ("Pinhole", 6, "0"), "{cam}");
    let k: Vec<f64> = lines[0][1..5].iter().map(|v| v.parse().unwrap()).collect();
    assert!(k.iter().all(|&v| v > 1.0) && (k[2] - 128.0).abs() < 16.0 && (k[3] - 96.0).abs() < 12.0, "{cam}");
    assert_eq!(
        (lines[1].clone(), lines[2].clone(), lines[3].clone()),
        (vec!["256", "192"], vec!["none"], vec!["256", "192"])
    );
    let yaml = std::fs::read_to_string(frames.join("orbslam3.yaml")).unwrap();
    assert!(yaml.contains("ORBextractor.nFeatures: 1000") && yaml.contains("Camera.fps: 2.000"), "{yaml}");
    // As ORB-SLAM3's mono_tum reads it: three lines skipped, then frame 0 first.
    let listing = std::fs::read_to_string(frames.join("rgb.txt")).unwrap();
    let lines: Vec<&str> = listing.lines().collect();
    assert!(lines[..3].iter().all(|l| l.starts_with('#')), "{listing}");
    assert!(lines[3].ends_with("frames/000000.png") && lines.len() == 3 + saved.len(), "{listing}");
    // TUM-mono's times.txt: id, seconds, exposure in ms.
    let times = std::fs::read_to_string(frames.join("times.txt")).unwrap();
    assert_eq!(times.lines().count(), saved.len());
    for (l, f) in times.lines().zip(&saved) {
        let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
        assert!((v[1] - f.timestamp).abs() < 1e-6 && (v[2] - f.time_us / 1000.0).abs() < 1e-6, "{l} against {f:?}");
    }
    // A listing that names a missing frame is an error naming the line.
    std::fs::write(frames.join("rgb.txt"), listing.replace("frames/000003.png", "frames/gone.png")).unwrap();
    let e = format!("{:#}", evaluation::judge::read_frames(&frames).unwrap_err());
    assert!(e.contains("rgb.txt:7") && e.contains("gone.png"), "{e}");
}

/// table.json without what the clock decides (the controllers' ms per frame, the judge's wall time).
fn without_timings(mut v: serde_json::Value) -> serde_json::Value {
    match &mut v {
        serde_json::Value::Object(m) => {
            m.remove("ms_per_frame");
            m.remove("wall_s");
            for (_, x) in m.iter_mut() {
                *x = without_timings(x.take());
            }
        }
        serde_json::Value::Array(a) => {
            for x in a.iter_mut() {
                *x = without_timings(x.take());
            }
        }
        _ => {}
    }
    v
}

#[test]
fn the_expo_judge_gives_the_same_table_twice() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let policy = format!("policy:{}", repo.join("models/drl-stat.safetensors").display());
    let seqs = vec![fixture::scene("switch", 60).to_path_buf(), fixture::scene("corridor", 80).to_path_buf()];
    let d = fixture::tempdir();
    let run = |name: &str| {
        let out = d.path().join(name);
        let args = evaluation::eval::TableArgs {
            seq: seqs.clone(),
            speeds: vec![1, 2],
            controllers: ["builtin", "shim", "zhang", "kim", "zhang24", policy.as_str()]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            out: out.clone(),
            json: true,
            size: (256, 192),
            // Both tables judged afresh (their folders differ anyway): the judge is what is compared.
            no_cache: true,
            plan: false,
            judge: evaluation::eval::JudgeArgs {
                judge: Some(evaluation::judge::JudgeKind::Expo),
                ..Default::default()
            },
        };
        evaluation::eval::table(&args).unwrap();
        let text = std::fs::read_to_string(out.join("table.json")).unwrap();
        without_timings(serde_json::from_str(&text).unwrap())
    };
    let (a, b) = (run("a"), run("b"));
    assert_eq!(a["cells"].as_array().unwrap().len(), 2 * 2 * 6);
    if a != b {
        let (ca, cb) = (a["cells"].as_array().unwrap(), b["cells"].as_array().unwrap());
        let differ: Vec<String> =
            ca.iter().zip(cb).filter(|(x, y)| x != y).map(|(x, y)| format!("{x}\n  against\n{y}")).collect();
        panic!("two runs of one table differ in {} cells:\n{}", differ.len(), differ.join("\n\n"));
    }
}

/// Built-in against an exposure held 3 EV under and 3 EV over the scene's first reference
/// exposure, on the corridor at x2 (dim lamps, then a sunlit alley 6.5 EV brighter): each judge must
/// find both held exposures worse (a failure, more losses or relocalisations, or an RMSE larger
/// by more than the repeats' spread). A judge that ties them is blind to what the table is for.
fn held_exposures_are_judged_worse(judge: &str, repeats: usize) {
    let seq = fixture::scene("corridor", 300);
    let data = fixture::data(seq);
    let e0 = data.expo_ref[0].0;
    let (dark, bright) = (format!("fixed:{:.0}", e0 / 8.0), format!("fixed:{:.0}", e0 * 8.0));
    let d = fixture::tempdir();
    let mut args = evaluation::eval::TableArgs {
        seq: vec![seq.to_path_buf()],
        speeds: vec![2],
        controllers: vec!["builtin".into(), dark.clone(), bright.clone()],
        out: d.path().join("table"),
        json: true,
        size: (256, 192),
        no_cache: false,
        plan: false,
        judge: evaluation::eval::JudgeArgs {
            judge: None,
            repeats: Some(repeats),
            vocab: Some(vocabulary().to_path_buf()),
            ..Default::default()
        },
    };
    args.judge.judge = Some(<evaluation::judge::JudgeKind as clap::ValueEnum>::from_str(judge, true).unwrap());
    let (md, cells) = evaluation::eval::table(&args).unwrap();
    let cell = |c: &str| cells.iter().find(|x| x.controller == c).unwrap();
    // The row's verdict in table.json: the best leads its group, and a controller every one of
    // whose runs failed is not in it.
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(args.out.join("table.json")).unwrap()).unwrap();
    let rows = doc["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 1, "{doc}");
    let leading: Vec<&str> = rows[0]["leading"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    if let Some(best) = rows[0]["best"].as_str() {
        assert!(leading.contains(&best), "{doc}");
    }
    for c in &cells {
        let never_tracked = c.failed && c.repeats.iter().all(|r| r.failed);
        assert!(
            !(never_tracked && leading.contains(&c.controller.as_str())),
            "{} failed every run:\n{md}",
            c.controller
        );
    }
    let b = cell("builtin");
    assert!(!b.failed, "Built-in keeps the corridor tracked: {md}");
    let (b_lo, b_hi) = b.rmse_spread.unwrap_or((b.rpe_trans_rmse_all.unwrap(), b.rpe_trans_rmse_all.unwrap()));
    for held in [&dark, &bright] {
        let h = cell(held);
        let losses = |c: &evaluation::eval::Cell| c.losses.unwrap_or(0) + c.relocalisations.unwrap_or(0);
        let worse_rmse = h.rmse_spread.map_or(h.rpe_trans_rmse_all.unwrap_or(f64::INFINITY), |s| s.0) > b_hi;
        assert!(
            h.failed || losses(h) > losses(b) || worse_rmse,
            "{judge}: {held} is not judged worse than Built-in (RMSE {:?} against {b_lo}-{b_hi}):\n{md}",
            h.rpe_trans_rmse_all
        );
    }
}

#[test]
fn orbslam3_judges_a_held_exposure_worse_than_auto_exposure() {
    held_exposures_are_judged_worse("orbslam3", 2);
}

#[test]
fn expos_vo_judges_a_held_exposure_worse_than_auto_exposure() {
    held_exposures_are_judged_worse("expo", 1);
}

/// Whether `h` is judged worse than `b`: it failed where `b` did not, lost track or relocalised
/// more often, or its all-pairs RMSE is above `b`'s by more than their repeats' spread.
fn judged_worse(h: &evaluation::eval::Cell, b: &evaluation::eval::Cell) -> bool {
    let losses = |c: &evaluation::eval::Cell| c.losses.unwrap_or(0) + c.relocalisations.unwrap_or(0);
    let rmse = |c: &evaluation::eval::Cell| c.rpe_trans_rmse_all.unwrap_or(f64::INFINITY);
    let (h_lo, b_hi) = (h.rmse_spread.map_or(rmse(h), |s| s.0), b.rmse_spread.map_or(rmse(b), |s| s.1));
    !b.failed && (h.failed || losses(h) > losses(b) || h_lo > b_hi)
}

/// Each shipped agent, on the held-out corridor at x2 (dim lamps, a door, a sunlit alley 6.5 EV
/// brighter), against the two exposures a user who sets the camera once would pick: right for
/// where the run starts (the corridor's first reference exposure), and right for where it ends
/// (the alley's last). ORB-SLAM3 must judge both held exposures worse than every agent. A held
/// exposure between the two (5 ms, the corridor 3.6 EV under) ties some agents on the demo's
/// corridor x2 (docs/judge.md, "The table"): ORB-SLAM3 forgives under-exposure; this test is about the
/// camera set for one half of the scene, which an agent must beat.
#[test]
fn orbslam3_judges_every_shipped_agent_better_than_an_exposure_held_for_either_half_of_the_corridor() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    // Seed 2: the held-out version (the agents trained on seed 1, as the vocabulary was made).
    let seq = fixture::scene_seeded("corridor", 300, 300, 2);
    let data = fixture::data(seq);
    let (start, end) = (data.expo_ref[0].0, data.expo_ref[data.len() - 1].0);
    assert!(start / end > 32.0, "the corridor is 5 EV or more darker than its alley: {start} against {end}");
    let held = [format!("fixed:{start:.0}"), format!("fixed:{end:.0}")];
    let agents: Vec<String> = ["drl-stat", "drl-feat", "drl-pose"]
        .iter()
        .map(|a| format!("policy:{}", repo.join(format!("models/{a}.safetensors")).display()))
        .collect();
    let d = fixture::tempdir();
    let args = evaluation::eval::TableArgs {
        seq: vec![seq.to_path_buf()],
        speeds: vec![2],
        controllers: agents.iter().chain(&held).cloned().collect(),
        out: d.path().join("table"),
        json: true,
        size: (256, 192),
        no_cache: false,
        plan: false,
        judge: evaluation::eval::JudgeArgs {
            judge: Some(evaluation::judge::JudgeKind::Orbslam3),
            repeats: Some(2),
            vocab: Some(vocabulary().to_path_buf()),
            ..Default::default()
        },
    };
    let (md, cells) = evaluation::eval::table(&args).unwrap();
    let cell = |c: &str| cells.iter().find(|x| x.controller == c).unwrap();
    for a in &agents {
        let agent = cell(a);
        assert!(!agent.failed, "{a} keeps the corridor tracked:\n{md}");
        for h in &held {
            assert!(judged_worse(cell(h), agent), "{h} is not judged worse than {a}:\n{md}");
        }
    }
}

/// No quiet change of judge: a table asked for without `--judge` is ORB-SLAM3's or an error that
/// names the set-up step (and says how to ask for expo's VO by name).
#[test]
fn a_table_without_orbslam3_installed_is_an_error_naming_the_setup_not_another_judge() {
    let d = fixture::tempdir();
    let seq = fixture::scene("switch", 40);
    let run = |env: &[(&str, &str)], extra: &[&str]| {
        let mut c = std::process::Command::new(launcher::bin_dir().unwrap().join("expo"));
        c.args(["eval", "table", "--seq", seq.to_str().unwrap(), "--controllers", "builtin", "--speeds", "1"])
            .args(["--out", d.path().join("t").to_str().unwrap()])
            .args(extra);
        for (k, v) in env {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    let o = run(&[("EXPO_ORBSLAM3_PYTHON", "/nonexistent/python")], &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a table without its judge ran: {err}");
    assert!(err.contains("scripts/setup.sh") && err.contains("--judge expo"), "{err}");
    assert!(!d.path().join("t/table.md").exists(), "nothing judged by another judge was written");
    // ORB-SLAM3 there, its vocabulary not: the error says how to make it.
    let missing = d.path().join("none.txt");
    let o = run(&[], &["--vocab", missing.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("expo vo vocabulary"), "{err}");
}
