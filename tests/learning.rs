use crate::fixture;
use agent::policy::Policy;
use agent::replay::ReplayConfig;
use agent::trainer::{TrainConfig, Trainer};
use agent::{Precision, SacConfig};
use imaging::control::{Controller, Observation};
use imaging::{Exposure, ExposureBounds};
use policy::NetConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::eval::{evaluate, EvalConfig};

/// Uniformly random actions.
struct RandomActions(ChaCha8Rng);

impl Controller for RandomActions {
    fn name(&self) -> String {
        "random".into()
    }
    fn next_exposure(&mut self, _: &Observation, e: Exposure) -> Exposure {
        ExposureBounds::default().step(e, self.0.gen_range(-1.0..1.0))
    }
}

/// Fraction of all frames within 0.1 of mid-grey on the held-out sequence.
fn on_target(c: &mut dyn Controller, data: &std::sync::Arc<sim::env::SequenceData>) -> f64 {
    let cfg = EvalConfig { vo: false, state_size: 42, ..EvalConfig::default() };
    let run = evaluate(data, c, &cfg).unwrap();
    run.records.iter().filter(|r| (r.mean_intensity - 0.5).abs() <= 0.1).count() as f64 / run.records.len() as f64
}

/// A trained run: its policy file, its untrained start, and the samples-per-insert achieved.
struct Trained {
    _dir: tempfile::TempDir,
    policy: std::path::PathBuf,
    untrained: std::path::PathBuf,
    achieved: f64,
}

fn train(precision: Precision) -> Trained {
    let train = [fixture::data(fixture::scene("corridor", 200)), fixture::data(fixture::scene("courtyard", 200))];
    let net = NetConfig { input: 42, frames: 4, channels: [16, 32, 32], hidden: 64 };
    let mut cfg = TrainConfig {
        sac: SacConfig {
            net: net.clone(),
            batch: 64,
            lr: 1e-3,
            precision,
            threads: 2,
            cuda: false,
            ..SacConfig::default()
        },
        replay: ReplayConfig { capacity: 20_000, side: 42, ..ReplayConfig::default() },
        warmup: 1_000,
        updates: 1_500,
        seed: 1,
        ..TrainConfig::default()
    };
    cfg.env.state_size = 42;
    cfg.env.episode_len = 100;
    let mut t = Trainer::new(&train, cfg).unwrap();
    let dir = fixture::tempdir();
    let untrained = dir.path().join("untrained.safetensors");
    t.weights().write(&untrained).unwrap();
    t.run(None, &mut |_| {}).unwrap();
    assert_eq!(t.sac.updates, 1_500);
    let policy = dir.path().join("policy.safetensors");
    t.weights().write(&policy).unwrap();
    Trained { achieved: t.limiter.achieved(t.replay.inserted()), policy, untrained, _dir: dir }
}

/// The small float32 policy, trained once per test run (the camera tests drive a camera with it).
pub fn small_policy() -> &'static std::path::Path {
    &trained_f32().policy
}

fn trained_f32() -> &'static Trained {
    static T: std::sync::OnceLock<Trained> = std::sync::OnceLock::new();
    T.get_or_init(|| train(Precision::F32))
}

fn learns(precision: Precision) {
    let held_out = fixture::data(fixture::scene("switch", 300));
    let bf16;
    let run = match precision {
        Precision::F32 => trained_f32(),
        _ => {
            bf16 = train(precision);
            &bf16
        }
    };
    let achieved = run.achieved;
    assert!((achieved - 5.12).abs() < 0.1, "samples per insert {achieved}");
    let weights = policy::PolicyWeights::read(&run.policy, None).unwrap();
    let mut untrained = Policy::load(&run.untrained).unwrap().into_controller();
    let mut trained = Policy::from_weights(&weights, "trained").unwrap().into_controller();
    let (p_trained, p_untrained) = (on_target(&mut trained, &held_out), on_target(&mut untrained, &held_out));
    let p_random = on_target(&mut RandomActions(ChaCha8Rng::seed_from_u64(3)), &held_out);
    // The camera's fast inference path (16-bit integer hidden layers) holds the target as well.
    let mut fast = Policy::from_weights(&weights, "trained, fast").unwrap();
    fast.set_inference(agent::policy::Inference::Fast);
    let p_fast = on_target(&mut fast.into_controller(), &held_out);
    assert!((p_fast - p_trained).abs() <= 0.05, "fast path on target {p_fast:.3} vs exact {p_trained:.3}");
    eprintln!("{precision:?}: on target {p_trained:.3} trained, {p_random:.3} random, {p_untrained:.3} untrained");
    assert!(
        p_trained > p_random + 0.25 && p_trained > p_untrained + 0.25,
        "{precision:?}: on target {p_trained:.2} trained, {p_random:.2} random, {p_untrained:.2} untrained"
    );
}

#[test]
fn a_small_policy_learns_to_hold_mid_grey_on_a_held_out_sequence() {
    learns(Precision::F32);
}

#[test]
fn bf16_mixed_precision_learns_too() {
    learns(Precision::Bf16);
}

/// `--precision auto` (the default) as the CPU allows: float32 unless the kernel lists
/// bfloat16 units, read here from /proc/cpuinfo rather than from the code under test. On this
/// project's AMD EPYC (AVX2, no AVX-512) emulated bf16 made an update 13-14 times slower.
#[test]
fn auto_precision_picks_float32_on_a_cpu_without_bfloat16_units() {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap();
    let flags: Vec<&str> = cpuinfo
        .lines()
        .find(|l| l.starts_with("flags"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let native = flags.contains(&"avx512_bf16") || flags.contains(&"amx_bf16");
    eprintln!(
        "auto_precision: this CPU ({}) {} bfloat16 units: expecting {}",
        agent::cpu::model(),
        if native { "has" } else { "has no" },
        if native { "bfloat16" } else { "float32" }
    );
    assert_eq!(SacConfig::default().precision, Precision::Auto, "auto is the default");
    let net = NetConfig { input: 42, channels: [16, 32, 32], hidden: 64, ..NetConfig::default() };
    let sac = agent::Sac::new(SacConfig { net, cuda: false, threads: 1, ..SacConfig::default() }).unwrap();
    assert_eq!(sac.cfg.precision, if native { Precision::Bf16 } else { Precision::F32 });
    // An explicit request is kept (with a warning where it is emulated).
    let net = NetConfig { input: 42, channels: [16, 32, 32], hidden: 64, ..NetConfig::default() };
    let sac =
        agent::Sac::new(SacConfig { net, precision: Precision::Bf16, cuda: false, threads: 1, ..SacConfig::default() })
            .unwrap();
    assert_eq!(sac.cfg.precision, Precision::Bf16);
}

/// `expo imitate`: a network copies Built-in from its stacked frames alone. Its held-back action
/// error falls well under that of holding still, and the copy controls: from 3 EV under on the
/// switch scene, which it never saw, it brings the frames to mid-grey as Built-in does, where
/// holding the start exposure stays dark.
#[test]
fn imitation_copies_a_classical_controller_into_a_policy_that_controls() {
    let d = fixture::tempdir();
    let a = launch::imitate::ImitateArgs {
        teacher: "builtin".into(),
        seq: vec![fixture::scene("corridor", 200).to_path_buf(), fixture::scene("courtyard", 200).to_path_buf()],
        samples: 4_000,
        steps: 1_500,
        batch: 64,
        lr: 1e-3,
        explore: 0.3,
        input: 42,
        channels: vec![16, 32, 32],
        hidden: 64,
        episode_len: 100,
        seed: 1,
        threads: 2,
        out: d.path().to_path_buf(),
    };
    launch::imitate::run(a).unwrap();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path().join("imitate.json")).unwrap()).unwrap();
    let (mse, still) = (report["held_mse"].as_f64().unwrap(), report["held_mse_of_no_change"].as_f64().unwrap());
    assert!(mse < 0.3 * still, "held-back MSE {mse} against holding still {still}");
    assert!(d.path().join("training.png").is_file() && d.path().join("losses.csv").is_file());

    let held_out = fixture::data(fixture::scene("switch", 300));
    let start = Exposure(held_out.expo_ref[0].0 / 8.0);
    let cfg = EvalConfig { vo: false, state_size: 42, initial: Some(start), ..EvalConfig::default() };
    let mut copy = Policy::load(&d.path().join("policy.safetensors")).unwrap().into_controller();
    let c = evaluate(&held_out, &mut copy, &cfg).unwrap().summary;
    let mut teacher = imaging::builtin::BuiltIn::default();
    let t = evaluate(&held_out, &mut teacher, &cfg).unwrap().summary;
    let mut still = imaging::fixed::Fixed(start);
    let s = evaluate(&held_out, &mut still, &cfg).unwrap().summary;
    eprintln!(
        "on target: copy {:.2}, Built-in {:.2}, held {:.2}",
        c.on_target_fraction, t.on_target_fraction, s.on_target_fraction
    );
    assert!(c.on_target_fraction >= 0.6 && s.on_target_fraction < 0.2, "{c:?}\n{s:?}");
    assert!(
        (c.mean_intensity - t.mean_intensity).abs() < 0.1,
        "copy {} against Built-in {}",
        c.mean_intensity,
        t.mean_intensity
    );
}
