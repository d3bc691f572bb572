use crate::fixture;
use imaging::Exposure;
use sim::env::{Augment, Env, EnvConfig, Episode, Schedule};
use sim::reward::{RewardConfig, RewardKind};

fn env(dir: &std::path::Path, kind: RewardKind, augment: Augment, seed: u64) -> Env {
    let cfg = EnvConfig { augment, reward: RewardConfig::with_kind(kind), ..EnvConfig::default() };
    Env::new(fixture::data(dir), cfg, seed).unwrap()
}

#[test]
fn reversed_and_flipped_playback_shows_mirrored_frames_in_reverse_order() {
    let dir = fixture::hallway();
    let mut e = env(dir, RewardKind::Stat, Augment::none(), 0);
    let n = e.data().len();
    let at = Exposure(3000.0);
    let run = |e: &mut Env, ep: Episode| {
        e.reset_with(ep).unwrap();
        let mut frames = vec![(e.frame_index(), e.frame_image().clone(), e.state().to_vec())];
        loop {
            let r = e.step_to(at).unwrap();
            frames.push((r.frame, e.frame_image().clone(), e.state().to_vec()));
            if r.done {
                break;
            }
        }
        frames
    };
    let fwd = run(&mut e, Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: at });
    let back = run(&mut e, Episode { start: n - 1, hflip: true, vflip: true, reverse: true, speed: 1, initial: at });
    assert_eq!(fwd.len(), n);
    assert_eq!(back.len(), n);
    for (k, (b, img, _)) in back.iter().enumerate() {
        let (f, fimg, _) = &fwd[n - 1 - k];
        assert_eq!(b, f, "bracket order is reversed");
        let mut mirrored = fimg.clone();
        mirrored.flip_horizontal();
        mirrored.flip_vertical();
        assert_eq!(img, &mirrored, "step {k}: the frame is the forward frame mirrored both ways");
    }
    // The network input is mirrored too (84x84, newest frame last).
    let s = 84;
    let newest_back = &back[3].2[3 * s * s..];
    let newest_fwd = &fwd[n - 4].2[3 * s * s..];
    let mut diff = 0.0f32;
    for y in 0..s {
        for x in 0..s {
            diff = diff.max((newest_back[y * s + x] - newest_fwd[(s - 1 - y) * s + (s - 1 - x)]).abs());
        }
    }
    assert!(diff < 2e-3, "mirrored state differs by {diff}");
}

#[test]
fn reset_stacks_the_first_frame_and_steps_push_new_ones() {
    let mut e = env(fixture::hallway(), RewardKind::Stat, Augment::none(), 0);
    let init = Exposure(2000.0);
    let s0 = e
        .reset_with(Episode { start: 2, hflip: false, vflip: false, reverse: false, speed: 2, initial: init })
        .unwrap()
        .to_vec();
    let f = 84 * 84;
    assert_eq!(s0.len(), 4 * f);
    assert!(s0.iter().all(|v| (0.0..=1.0).contains(v)));
    for k in 1..4 {
        assert_eq!(s0[..f], s0[k * f..(k + 1) * f], "reset repeats the first frame");
    }
    let r = e.step(1.0).unwrap();
    assert_eq!(r.frame, 4, "speed 2 skips a bracket");
    assert_eq!(r.exposure.0, 8000.0, "a = 1 means +2 EV");
    let s1 = e.state();
    assert_eq!(s1[..3 * f], s0[f..], "older frames shift toward the front");
    assert_ne!(s1[3 * f..], s0[..f], "the newest frame is the new, brighter one");
    let r = e.step(-1.0).unwrap();
    assert_eq!(r.exposure.0, 2000.0);
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: Exposure(100.0) })
        .unwrap();
    assert_eq!(e.step(-1.0).unwrap().exposure.0, 50.0, "clamped at the lower bound");
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: Exposure(1.5e6) })
        .unwrap();
    assert_eq!(e.step(1.0).unwrap().exposure.0, 2.0e6, "clamped at the upper bound");
}

#[test]
fn episodes_end_at_their_length_or_the_sequence_end() {
    let dir = fixture::hallway();
    let cfg = EnvConfig { episode_len: 5, augment: Augment::none(), ..EnvConfig::default() };
    let mut e = Env::new(fixture::data(dir), cfg, 0).unwrap();
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: Exposure(1000.0) })
        .unwrap();
    let dones: Vec<bool> = (0..5).map(|_| e.step(0.0).unwrap().done).collect();
    assert_eq!(dones, vec![false, false, false, false, true]);
    let n = e.data().len();
    e.reset_with(Episode {
        start: n - 3,
        hflip: false,
        vflip: false,
        reverse: false,
        speed: 1,
        initial: Exposure(1000.0),
    })
    .unwrap();
    assert!(!e.step(0.0).unwrap().done);
    assert!(e.step(0.0).unwrap().done, "the last bracket ends the episode");
    assert!(e.step(0.0).is_err(), "stepping past the end is an error, not a panic");
}

/// A robot's burst may be two brackets: every drawn episode (any speed, reversed or not) has
/// a step to make, where a speed past the sequence's end once made an episode with none.
#[test]
fn a_two_bracket_sequence_plays_episodes_at_any_drawn_speed() {
    let d = fixture::tempdir();
    fixture::copy_seq(fixture::hallway(), d.path());
    let text = std::fs::read_to_string(d.path().join("cam0.txt")).unwrap();
    let per = imaging::dataset::Sequence::open(fixture::hallway()).unwrap().load_bracket(0, None).unwrap().images.len();
    let rows: Vec<&str> = text.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()).take(2 * per).collect();
    std::fs::write(d.path().join("cam0.txt"), rows.join("\n") + "\n").unwrap();
    let _ = std::fs::remove_file(d.path().join("groundtruth.txt"));
    let _ = std::fs::remove_file(d.path().join("expo_ref.txt"));
    let cfg = EnvConfig { episode_len: 20, augment: Augment::paper(), ..EnvConfig::default() };
    let mut e = Env::new(fixture::data(d.path()), cfg, 3).unwrap();
    assert_eq!(e.data().len(), 2);
    for k in 0..200 {
        e.reset().unwrap();
        let r = e.step(0.1).unwrap_or_else(|err| panic!("episode {k}: {err}"));
        assert!(r.done, "one step across two brackets ends it");
    }
}

#[test]
fn episodes_are_deterministic_from_the_seed_and_augmented() {
    let dir = fixture::scene("corridor", 60);
    let draws = |seed| {
        let mut e = env(dir, RewardKind::Stat, Augment::paper(), seed);
        (0..40).map(|_| e.sample_episode()).collect::<Vec<_>>()
    };
    let (a, b, c) = (draws(9), draws(9), draws(10));
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert!(a.iter().any(|ep| ep.hflip) && a.iter().any(|ep| !ep.hflip));
    assert!(a.iter().any(|ep| ep.vflip) && a.iter().any(|ep| ep.reverse));
    for s in [1, 2, 3] {
        assert!(a.iter().any(|ep| ep.speed == s), "speed {s} drawn");
    }
    // Initial exposures spread log-uniformly around the reference, never pinned to the bound.
    let mut e = env(dir, RewardKind::Stat, Augment::paper(), 5);
    let refs = e.data().expo_ref.clone();
    let ev: Vec<f64> = (0..400)
        .map(|_| {
            let ep = e.sample_episode();
            (ep.initial.0 / refs[ep.start].0).log2()
        })
        .collect();
    let mean = ev.iter().sum::<f64>() / ev.len() as f64;
    assert!(mean.abs() < 0.35, "log-uniform around the reference: mean {mean} EV");
    assert!(ev.iter().all(|v| v.abs() <= 3.0 + 1e-9));
    assert!(ev.iter().filter(|v| **v < -1.5).count() > 50 && ev.iter().filter(|v| **v > 1.5).count() > 50);
    // Same seed, same actions: same rewards.
    let rollout = |seed| {
        let mut e = env(dir, RewardKind::Stat, Augment::paper(), seed);
        e.reset().unwrap();
        (0..40)
            .map(|k| {
                let r = e.step(((k as f64) * 0.37).sin()).unwrap();
                if r.done {
                    e.reset().unwrap();
                }
                (r.reward, r.frame, e.episode().clone())
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(rollout(4), rollout(4));
}

#[test]
fn a_difficulty_schedule_starts_slow_and_near_the_reference_and_reaches_the_full_draw() {
    let dir = fixture::scene("corridor", 60);
    let schedule = Schedule { ramp_episodes: 100, start_spread_ev: 0.5 };
    let cfg = EnvConfig {
        augment: Augment::paper(),
        reward: RewardConfig::with_kind(RewardKind::Stat),
        schedule,
        ..EnvConfig::default()
    };
    let mut e = Env::new(fixture::data(dir), cfg, 3).unwrap();
    let refs = e.data().expo_ref.clone();
    let ev = |ep: &Episode| (ep.initial.0 / refs[ep.start].0).log2().abs();
    assert_eq!(e.difficulty(), 0.0);
    let draws: Vec<Episode> = (0..400).map(|_| e.sample_episode()).collect();
    assert_eq!(e.difficulty(), 1.0);
    // The first half of the ramp: speed 1 only, starts within the easy spread and a little more.
    for (k, ep) in draws[..50].iter().enumerate() {
        assert_eq!(ep.speed, 1, "episode {k} drawn at speed {} before difficulty 0.5", ep.speed);
        let limit = 0.5 + (k as f64 / 100.0) * 2.5 + 1e-9;
        assert!(ev(ep) <= limit, "episode {k}: {} EV from the reference, over {limit}", ev(ep));
    }
    // Speed 2 joins at difficulty 0.5, speed 3 only at the top.
    assert!(draws[50..100].iter().any(|ep| ep.speed == 2) && draws[50..99].iter().all(|ep| ep.speed < 3));
    let full = &draws[100..];
    for s in [1, 2, 3] {
        assert!(full.iter().any(|ep| ep.speed == s), "speed {s} drawn once the ramp is done");
    }
    assert!(full.iter().filter(|ep| ev(ep) > 2.0).count() > 30, "the full 3 EV spread after the ramp");
    // Off by default: the full speeds and spread from the first episode.
    let mut plain = env(dir, RewardKind::Stat, Augment::paper(), 3);
    let first: Vec<Episode> = (0..60).map(|_| plain.sample_episode()).collect();
    assert!(first.iter().any(|ep| ep.speed == 3) && first.iter().any(|ep| ev(ep) > 2.0));
}

#[test]
fn stat_reward_is_the_papers_formula() {
    let mut e = env(fixture::hallway(), RewardKind::Stat, Augment::none(), 0);
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: Exposure(1500.0) })
        .unwrap();
    let m0 = e.frame_image().mean_normalised();
    let r = e.step(0.5).unwrap();
    let m1 = e.frame_image().mean_normalised();
    let want = -(m1 - 0.5).abs().sqrt() - 0.2 * (m1 - m0).abs().sqrt();
    assert!((r.reward - want).abs() < 1e-12, "{} vs {want}", r.reward);
}

/// The over-exposure term (`w_over`, beyond the paper): the stat reward less `w_over` times the
/// square root of the fraction of pixels above 98%, counted here from the frame itself; nothing
/// taken off a frame with no burnt-out pixel.
#[test]
fn the_over_exposure_term_prices_burnt_out_pixels_only() {
    let data = fixture::data(fixture::hallway());
    let reward = RewardConfig { w_over: 0.5, ..RewardConfig::with_kind(RewardKind::Stat) };
    let cfg = EnvConfig { augment: Augment::none(), reward, ..EnvConfig::default() };
    let mut e = Env::new(data, cfg, 0).unwrap();
    let mut seen = (false, false);
    for initial in [300.0, 1500.0, 40_000.0, 200_000.0] {
        e.reset_with(Episode {
            start: 0,
            hflip: false,
            vflip: false,
            reverse: false,
            speed: 1,
            initial: Exposure(initial),
        })
        .unwrap();
        let m0 = e.frame_image().mean_normalised();
        let r = e.step(0.0).unwrap();
        let img = e.frame_image();
        let m1 = img.mean_normalised();
        let over = img.data.iter().filter(|&&v| v as f64 > 0.98 * 65535.0).count() as f64 / img.data.len() as f64;
        let paper = -(m1 - 0.5).abs().sqrt() - 0.2 * (m1 - m0).abs().sqrt();
        let want = paper - 0.5 * over.sqrt();
        assert!((r.reward - want).abs() < 1e-12, "at {initial}: {} vs {want}", r.reward);
        assert!((r.info.over.unwrap() - over).abs() < 1e-12);
        if over == 0.0 {
            seen.0 = true;
            assert_eq!(r.reward, paper);
        } else if over > 0.2 {
            seen.1 = true;
            assert!(r.reward < paper - 0.2, "{} against {paper}", r.reward);
        }
    }
    assert!(seen.0 && seen.1, "one frame with no burnt-out pixel and one with many: {seen:?}");
}

#[test]
fn feat_reward_describes_each_frame_once() {
    let mut e = env(fixture::hallway(), RewardKind::Feat, Augment::none(), 0);
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: Exposure(4000.0) })
        .unwrap();
    let mut rewards = Vec::new();
    for _ in 0..6 {
        let r = e.step(0.0).unwrap();
        assert!(r.info.n_detect > 100 && r.info.n_inliers > 30, "{:?}", r.info);
        let want = 0.005 * r.info.n_detect as f64 + 0.005 * r.info.n_inliers as f64;
        assert!((r.reward - want).abs() < 1e-12);
        rewards.push(r.reward);
    }
    assert_eq!(e.reward_state().frames_described(), 7, "reset + 6 steps, no frame described twice");
    // Four EV darker, much of the hallway sinks into noise: fewer features, still a number.
    e.step(-1.0).unwrap();
    let r = e.step(-1.0).unwrap();
    assert!(r.reward.is_finite() && r.info.n_detect < (rewards[0] / 0.005) as usize, "{:?}", r.info);
}

#[test]
fn pose_reward_tracks_ground_truth_and_has_a_documented_failure_value() {
    let mut e = env(fixture::hallway(), RewardKind::Pose, Augment::none(), 0);
    let data = e.data().clone();
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: data.expo_ref[0] })
        .unwrap();
    let mut rot = Vec::new();
    for k in 1..data.len() {
        let r = e.step_to(data.expo_ref[k]).unwrap();
        assert!(r.reward.is_finite());
        if let Some(err) = r.info.rot_err {
            rot.push(err);
        }
    }
    rot.sort_by(f64::total_cmp);
    assert!(rot.len() >= 8, "poses recovered on {} of {} pairs", rot.len(), data.len() - 1);
    assert!(rot[rot.len() / 2] < 0.05, "median rotation error {} rad", rot[rot.len() / 2]);
    // Featureless frames give no pose: the documented penalty, not a NaN.
    let k = data.intrinsics.unwrap();
    let mut reward = sim::reward::Reward::new(RewardConfig::with_kind(RewardKind::Pose), Some(k)).unwrap();
    let flat = imaging::Image::from_vec(256, 192, vec![20_000u16; 256 * 192]).unwrap();
    reward.begin(&flat).unwrap();
    let gt = nalgebra::Isometry3::translation(0.0, 0.0, 0.1);
    let info = reward.step(&flat, Some(&gt)).unwrap();
    let failure = RewardConfig::with_kind(RewardKind::Pose).pose_failure();
    assert_eq!(failure, -12.0);
    assert_eq!(info.reward, failure, "{info:?}");
}

#[test]
fn the_track_reward_pays_only_for_features_kept_through_its_window() {
    // A held exposure on the corridor: no feature has a 3-frame track (the default window)
    // after one step, many after two, and the reward is `w_track` per track. Then one burnt-out
    // frame (64x the exposure) breaks the tracks: the step after it has few again.
    let reward = RewardConfig { kind: RewardKind::Track, ..RewardConfig::default() };
    assert_eq!(reward.track_frames, 3);
    let cfg = EnvConfig { augment: Augment::none(), reward, ..EnvConfig::default() };
    let mut e = Env::new(fixture::data(fixture::scene("corridor", 60)), cfg, 0).unwrap();
    let data = e.data().clone();
    let at = data.expo_ref[0];
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: at }).unwrap();
    let first = e.step_to(at).unwrap();
    assert!(first.info.n_inliers > 30, "the first link is verified: {:?}", first.info);
    assert_eq!(first.info.n_tracks, 0, "a track of two frames is not one of three: {:?}", first.info);
    assert_eq!(first.reward, 0.0);
    let second = e.step_to(at).unwrap();
    assert!(second.info.n_tracks > 20, "{:?}", second.info);
    assert!(second.info.n_tracks <= first.info.n_inliers, "a 3-frame track has a verified first link");
    assert!((second.reward - 0.02 * second.info.n_tracks as f64).abs() < 1e-12);
    let held = e.step_to(at).unwrap();
    assert!(held.info.n_tracks > 20, "{:?}", held.info);
    let burnt = e.step_to(Exposure(at.0 * 64.0)).unwrap();
    assert!(burnt.info.n_tracks < held.info.n_tracks / 4, "glare keeps {:?} of {:?}", burnt.info, held.info);
    let after = e.step_to(at).unwrap();
    assert!(
        after.info.n_tracks < held.info.n_tracks / 4,
        "tracks through the burnt frame broke and have not regrown: {:?}",
        after.info
    );
    // Too short a window is refused, naming the field.
    let bad = RewardConfig { kind: RewardKind::Track, track_frames: 1, ..RewardConfig::default() };
    let err = sim::reward::Reward::new(bad, None).err().expect("refused").to_string();
    assert!(err.contains("reward.track_frames"), "{err}");
}

#[test]
fn a_lost_pose_can_pay_for_the_links_it_kept() {
    // The same frame twice: no motion, so no pose is recovered (no baseline), while every
    // feature matches itself. The paper's reward is the flat failure value; with
    // `w_fail_links` it is that plus w per verified link, never less.
    let mut e = env(fixture::hallway(), RewardKind::Pose, Augment::none(), 0);
    let data = e.data().clone();
    let k = data.intrinsics.unwrap();
    e.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: 1, initial: data.expo_ref[0] })
        .unwrap();
    let frame = e.frame_image().clone();
    let gt = nalgebra::Isometry3::translation(0.0, 0.0, 0.1);
    let paper = RewardConfig::with_kind(RewardKind::Pose);
    let mut flat = sim::reward::Reward::new(paper.clone(), Some(k)).unwrap();
    flat.begin(&frame).unwrap();
    let a = flat.step(&frame, Some(&gt)).unwrap();
    assert!(a.rot_err.is_none(), "no baseline, no pose: {a:?}");
    assert_eq!(a.reward, paper.pose_failure());
    let links = RewardConfig { w_fail_links: 0.02, ..paper.clone() };
    let mut r = sim::reward::Reward::new(links.clone(), Some(k)).unwrap();
    r.begin(&frame).unwrap();
    let b = r.step(&frame, Some(&gt)).unwrap();
    eprintln!("LINKS {b:?}");
    assert!(b.n_inliers > 30, "the frame's features verified against themselves: {b:?}");
    assert!((b.reward - (paper.pose_failure() + 0.02 * b.n_inliers as f64)).abs() < 1e-12, "{b:?}");
    let bad = RewardConfig { w_fail_links: -1.0, ..paper };
    let err = sim::reward::Reward::new(bad, Some(k)).err().expect("refused").to_string();
    assert!(err.contains("reward.w_fail_links"), "{err}");
}

#[test]
fn the_pose_reward_needs_ground_truth() {
    let data = fixture::data(&fixture::boreal());
    let cfg = EnvConfig { reward: RewardConfig::with_kind(RewardKind::Pose), ..EnvConfig::default() };
    let e = Env::new(data, cfg, 0).err().expect("no ground truth").to_string();
    assert!(e.contains("groundtruth.txt") && e.contains("needs ground-truth poses"), "{e}");
}

#[test]
fn environments_run_side_by_side_on_threads() {
    let data = fixture::data(fixture::scene("corridor", 60));
    let rollout = |seed: u64| {
        let cfg = EnvConfig { reward: RewardConfig::with_kind(RewardKind::Feat), ..EnvConfig::default() };
        let mut e = Env::new(data.clone(), cfg, seed).unwrap();
        e.reset().unwrap();
        (0..30)
            .map(|k| {
                let r = e.step(((k as f64) * 0.7).cos()).unwrap();
                if r.done {
                    e.reset().unwrap();
                }
                r.reward
            })
            .collect::<Vec<f64>>()
    };
    let sequential: Vec<Vec<f64>> = (0..4).map(rollout).collect();
    let parallel: Vec<Vec<f64>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4).map(|seed| s.spawn(move || rollout(seed))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(sequential, parallel, "environments share the sequence read-only and nothing else");
}

#[test]
fn broken_environment_settings_are_errors_not_panics() {
    let data = fixture::data(fixture::hallway());
    let bad = [
        EnvConfig { bounds: imaging::ExposureBounds { min: 5000.0, max: 50.0 }, ..EnvConfig::default() },
        EnvConfig { bounds: imaging::ExposureBounds { min: f64::NAN, max: 50.0 }, ..EnvConfig::default() },
        EnvConfig { init_spread_ev: -1.0, ..EnvConfig::default() },
        EnvConfig { episode_len: 0, ..EnvConfig::default() },
        EnvConfig { augment: Augment { speeds: vec![], ..Augment::paper() }, ..EnvConfig::default() },
        EnvConfig { reward: RewardConfig { w_over: -1.0, ..RewardConfig::default() }, ..EnvConfig::default() },
        EnvConfig { reward: RewardConfig { mean_target: 1.5, ..RewardConfig::default() }, ..EnvConfig::default() },
        EnvConfig { reward: RewardConfig { w_flicker: f64::NAN, ..RewardConfig::default() }, ..EnvConfig::default() },
        EnvConfig { schedule: Schedule { ramp_episodes: 10, start_spread_ev: -0.5 }, ..EnvConfig::default() },
    ];
    for cfg in bad {
        let e = Env::new(data.clone(), cfg, 0).err().expect("refused").to_string();
        assert!(e.starts_with("invalid argument"), "{e}");
    }
}
