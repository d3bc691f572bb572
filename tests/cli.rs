use crate::fixture::{self, expo};
use imaging::dataset::Sequence;

#[test]
fn generate_check_render_and_validate_from_the_command_line() {
    let d = fixture::tempdir();
    let seq = d.path().join("tunnel");
    let s = seq.to_str().unwrap();
    expo(&["dataset", "generate", "--scene", "tunnel", "--brackets", "10", "--seed", "2", "--out", s]).unwrap();
    assert!(seq.join("contact_sheet.png").is_file());
    expo(&["dataset", "check", s]).unwrap();

    let out = d.path().join("render");
    expo(&["sim", "render", "--seq", s, "--exposure-us", "3000", "--out", out.to_str().unwrap()]).unwrap();
    let sheet = imaging::imageio::read_u16(&out.join("contact_sheet.png"));
    assert!(sheet.is_err(), "the contact sheet is 8-bit for people to look at");
    let frames: Vec<_> =
        (0..10).map(|b| imaging::imageio::read_u16(&out.join(format!("{b:08}.png"))).unwrap()).collect();
    assert!(frames.iter().all(|f| (f.width, f.height) == (256, 192)));

    // Rendering longer exposures gives brighter frames.
    let out2 = d.path().join("render2");
    expo(&["sim", "render", "--seq", s, "--exposure-us", "12000", "--out", out2.to_str().unwrap()]).unwrap();
    let bright = imaging::imageio::read_u16(&out2.join("00000003.png")).unwrap();
    assert!(bright.mean_normalised() > 1.3 * frames[3].mean_normalised());

    let (v, src) =
        launch::crf::validate_cmd(&launch::crf::ValidateArgs { seq: seq.clone(), crf: None, json: true }).unwrap();
    assert!(src.ends_with("crf.yaml"));
    assert_eq!(v.pairs, 10 * 4);
    let cal = d.path().join("cal.yaml");
    expo(&["crf", "calibrate", "--seq", s, "--out", cal.to_str().unwrap()]).unwrap();
    expo(&["crf", "validate", "--seq", s, "--crf", cal.to_str().unwrap(), "--json"]).unwrap();
}

#[test]
fn unknown_scene_and_bad_exposure_are_clear_errors() {
    let d = fixture::tempdir();
    let e = expo(&["dataset", "generate", "--scene", "moon", "--out", d.path().to_str().unwrap()]).unwrap_err();
    assert!(
        e.to_string().contains("unknown scene `moon`; known: corridor, tunnel, switch, courtyard, parking, hallway"),
        "{e}"
    );
    let seq = fixture::hallway().to_str().unwrap();
    let e =
        expo(&["sim", "render", "--seq", seq, "--exposure-us=-5", "--out", d.path().to_str().unwrap()]).unwrap_err();
    assert!(e.to_string().contains("must be a positive number"), "{e}");
    let e = expo(&["dataset", "check", d.path().join("nowhere").to_str().unwrap()]).unwrap_err();
    assert!(format!("{e:#}").contains("nowhere/cam0.txt"), "{e:#}");
}

#[test]
fn bench_reports_the_synthesis_figure() {
    let v = bench::figures(50, None).unwrap();
    for k in
        ["synth_ms", "env_step_stat_ms", "env_step_feat_ms", "env_step_pose_ms", "builtin_ms", "shim_ms", "zhang_ms"]
    {
        let ms = v[k].as_f64().unwrap_or(f64::NAN);
        assert!(ms.is_finite() && ms > 0.0, "{k}: {v}");
    }
    // The feature reward's parts, measured on frames that have features to match.
    let feat = &v["feat_reward_ms"];
    for k in ["orb_detect_ms", "match_ms", "ransac_ms"] {
        let ms = feat[k].as_f64().unwrap_or(f64::NAN);
        assert!(ms.is_finite() && ms > 0.0, "feat_reward_ms.{k}: {feat}");
    }
    assert!(feat["features_per_frame"].as_f64().unwrap() > 50.0, "{feat}");
    assert!(feat["matches_per_pair"].as_f64().unwrap() > 10.0, "{feat}");
    assert_eq!(v["cpu_native_bf16"].as_bool(), Some(agent::cpu::native_bf16()), "{v}");
}

#[test]
fn check_counts_the_real_sample() {
    let r = launch::dataset::check(&fixture::boreal()).unwrap();
    assert_eq!((r.rows, r.brackets), (60, 9));
    assert_eq!(r.image_size, Some((480, 300)));
    assert!(r.problems.is_empty());
    assert!(Sequence::open(&fixture::boreal()).is_ok());
}

#[test]
fn train_locally_writes_its_outputs_and_resumes() {
    let d = fixture::tempdir();
    let out = d.path().join("train");
    let seq = fixture::hallway().to_str().unwrap().to_string();
    let args = |updates: &str| {
        vec![
            "train",
            "--local",
            "--seq",
            &seq,
            "--input",
            "42",
            "--channels",
            "4,8,8",
            "--hidden",
            "16",
            "--batch",
            "8",
            "--warmup",
            "40",
            "--episode-len",
            "10",
            "--replay-capacity",
            "500",
            "--updates",
            updates,
            "--out",
            out.to_str().unwrap(),
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>()
    };
    let run = |a: Vec<String>| expo(&a.iter().map(String::as_str).collect::<Vec<_>>());
    run(args("6")).unwrap();
    for f in ["returns.csv", "losses.csv", "training.png", "policy.safetensors", "config.toml", "checkpoints/LATEST"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    assert_eq!(launch::policy::inspect(&out.join("policy.safetensors")).unwrap()["version"], 6);
    let losses = std::fs::read_to_string(out.join("losses.csv")).unwrap();
    assert_eq!(losses.lines().count(), 7, "a header and one row per update");
    // Resuming continues the update count instead of starting over.
    let mut again = args("9");
    again.push("--resume".into());
    run(again).unwrap();
    assert_eq!(launch::policy::inspect(&out.join("policy.safetensors")).unwrap()["version"], 9);
    // The written configuration reads back.
    let cfg = out.join("config.toml");
    let mut from_file = args("9");
    from_file.extend(["--config".to_string(), cfg.to_str().unwrap().to_string(), "--print-config".to_string()]);
    run(from_file).unwrap();
    std::fs::write(&cfg, "updates = \"many\"\n").unwrap();
    let mut bad = args("9");
    bad.extend(["--config".to_string(), cfg.to_str().unwrap().to_string()]);
    let e = run(bad).unwrap_err();
    assert!(format!("{e:#}").contains("config.toml: not a valid training configuration"), "{e:#}");
    let e = expo(&["train", "--seq", &seq]).unwrap_err();
    assert!(e.to_string().contains("--local"), "{e}");
}

/// The help of every binary and subcommand that takes a controller names every controller of
/// the registry with its help line, and the camera node's also a policy file and the topic:
/// the lists are generated, so a controller added to the registry shows up everywhere.
#[test]
fn every_controller_of_the_registry_is_in_every_binarys_help() {
    use clap::CommandFactory;
    use imaging::registry::{LEARNED_USAGE, REGISTRY};
    fn help(cmd: &mut clap::Command, path: &[&str]) -> String {
        let mut c = cmd;
        for p in path {
            c = c.find_subcommand_mut(p).unwrap_or_else(|| panic!("no subcommand {p}"));
        }
        c.render_long_help().to_string()
    }
    let mut cam = camera_node::Args::command();
    let mut expo = launch::Cli::command();
    let cases = [
        ("camera_node --help", help(&mut cam, &[]), true),
        ("expo eval --help", help(&mut expo, &["eval"]), true),
        ("expo eval compare --help", help(&mut expo, &["eval", "compare"]), true),
        ("expo eval table --help", help(&mut expo, &["eval", "table"]), true),
        ("expo imitate --help", help(&mut expo, &["imitate"]), false),
    ];
    for (what, text, learned) in cases {
        for r in REGISTRY {
            assert!(text.contains(&r.usage()) && text.contains(r.help), "{what} lacks `{}`:\n{text}", r.usage());
        }
        if learned {
            for (usage, _) in LEARNED_USAGE {
                assert!(text.contains(usage), "{what} lacks `{usage}`");
            }
        }
    }
    // And what the help lists parses: every usage with its argument filled in.
    for r in REGISTRY {
        let spec = r.usage().replace("<us>", "2500");
        spec.parse::<imaging::registry::ControllerSpec>().unwrap_or_else(|e| panic!("{spec}: {e}"));
    }
}
