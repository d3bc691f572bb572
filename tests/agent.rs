use crate::fixture::{self, expo};
use agent::policy::Policy;
use agent::replay::{Limiter, Quant, ReplayBuffer, ReplayConfig};
use agent::{checkpoint, Sac, SacConfig};
use policy::NetConfig;
use policy::PolicyWeights;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn small_net() -> NetConfig {
    NetConfig { input: 42, frames: 4, channels: [8, 16, 16], hidden: 32 }
}

fn small_sac(seed: u64) -> Sac {
    Sac::new(SacConfig { net: small_net(), batch: 16, threads: 2, cuda: false, seed, ..SacConfig::default() }).unwrap()
}

fn quantise(v: f32, q: Quant) -> f32 {
    match q {
        Quant::U8 => ((v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8) as f32 * (1.0 / 255.0),
        Quant::U16 => ((v.clamp(0.0, 1.0) * 65535.0 + 0.5) as u16) as f32 * (1.0 / 65535.0),
    }
}

/// Several actors' episodes interleaved, through the compact buffer and through a naive buffer
/// of whole stacks built the way the environment builds its state.
#[test]
fn sampled_stacks_equal_a_naive_whole_stack_buffer() {
    for quant in [Quant::U8, Quant::U16] {
        let (side, frames, cap) = (6, 4, 40);
        let len = side * side;
        let mut buf = ReplayBuffer::new(ReplayConfig { capacity: cap, side, frames, quant }).unwrap();
        let mut naive: std::collections::VecDeque<agent::replay::Decoded> = Default::default();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Per actor: buffer cursor and its own stack of quantised frames.
        let mut actors: Vec<Option<(agent::replay::Cursor, Vec<f32>)>> = vec![None, None, None];
        for _ in 0..400 {
            let k = rng.gen_range(0..actors.len());
            let frame: Vec<f32> = (0..len).map(|_| rng.gen()).collect();
            let q: Vec<f32> = frame.iter().map(|&v| quantise(v, quant)).collect();
            match actors[k].as_mut() {
                None => {
                    let c = buf.start_episode(&frame).unwrap();
                    actors[k] = Some((c, q.repeat(frames)));
                }
                Some((cursor, stack)) => {
                    let s = stack.clone();
                    stack.drain(..len);
                    stack.extend_from_slice(&q);
                    let (a, r, done) = (rng.gen_range(-1.0..1.0), rng.gen(), rng.gen_bool(0.1));
                    buf.push(cursor, &frame, a, r, done).unwrap();
                    if naive.len() == cap {
                        naive.pop_front();
                    }
                    naive.push_back((s, a, r, stack.clone(), done));
                    if done {
                        actors[k] = None;
                    }
                }
            }
        }
        assert!(buf.len() > cap / 2, "{:?}: the buffer keeps transitions ({})", quant, buf.len());
        // The compact buffer may have dropped a few of the oldest early (their frames left its
        // ring); what it holds is the newest `len` transitions, equal to the naive ones.
        let off = naive.len() - buf.slots();
        let mut checked = 0;
        for i in 0..buf.slots() {
            let Some((s, a, r, s2, d)) = buf.get(i) else { continue };
            checked += 1;
            let n = &naive[off + i];
            assert_eq!((a, r, d), (n.1, n.2, n.4), "{quant:?} transition {i}");
            assert!(s == n.0, "{quant:?} transition {i}: s differs");
            assert!(s2 == n.3, "{quant:?} transition {i}: s' differs");
        }
        assert_eq!(checked, buf.len());
    }
}

#[test]
fn replay_memory_per_transition_is_small() {
    let u8b = ReplayBuffer::new(ReplayConfig::default()).unwrap().bytes_per_transition();
    let u16b = ReplayBuffer::new(ReplayConfig { quant: Quant::U16, ..ReplayConfig::default() })
        .unwrap()
        .bytes_per_transition();
    assert!(u8b <= 15_000.0 && u16b <= 15_000.0, "{u8b} / {u16b} bytes per transition");
    assert!(u8b < 7_300.0, "{u8b}");
}

#[test]
fn the_limiter_holds_the_papers_ratio() {
    let mut l = Limiter::paper(256);
    assert!(!l.can_update(4_999), "no update during warm-up");
    let mut inserted = 5_000;
    for _ in 0..20_000 {
        inserted += 1;
        while l.can_update(inserted) {
            l.record_update();
        }
    }
    let r = l.achieved(inserted);
    assert!((r - 5.12).abs() < 0.05, "achieved {r} samples per insert");
}

/// Writes the tensors as plain safetensors, no metadata: what converting the reference's
/// PyTorch state_dict with the safetensors library gives.
fn write_bare(path: &std::path::Path, w: &PolicyWeights) {
    let raw: Vec<(String, Vec<usize>, Vec<u8>)> = w
        .tensors
        .iter()
        .map(|(n, s, v)| {
            (n.clone(), s.iter().map(|&x| x as usize).collect(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = raw
        .iter()
        .map(|(n, s, b)| {
            (n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap())
        })
        .collect();
    std::fs::write(path, safetensors::tensor::serialize(views, &None).unwrap()).unwrap();
}

#[test]
fn exported_weights_give_identical_actions() {
    let sac = small_sac(3);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let n = 5;
    let per = 4 * 42 * 42;
    let stacks: Vec<f32> = (0..n * per).map(|_| rng.gen()).collect();
    let direct = sac.act(&stacks, n, None).unwrap();
    let w = agent::policy_weights(&sac.cfg.net, &sac.actor, 17);
    let bytes = w.to_bytes().unwrap();
    let back = PolicyWeights::from_bytes(&bytes, "wire", Some(&small_net())).unwrap();
    assert_eq!(back.version, 17);
    let mut p = Policy::from_weights(&back, "p").unwrap();
    assert_eq!(p.actions(&stacks, n).unwrap(), direct, "same weights, same actions");
    // One stack at a time runs other kernels: equal to rounding.
    for (k, &a) in direct.iter().enumerate() {
        assert!((p.action(&stacks[k * per..(k + 1) * per]).unwrap() - a).abs() < 1e-5);
    }
    // The fast one-stack path (16-bit integer hidden layers) agrees with the exact one to rounding.
    let exact: Vec<f32> = (0..n).map(|k| p.action(&stacks[k * per..(k + 1) * per]).unwrap()).collect();
    let mode = p.set_inference(agent::policy::Inference::Fast);
    for (k, e) in exact.iter().enumerate() {
        let f = p.action(&stacks[k * per..(k + 1) * per]).unwrap();
        assert!((f - e).abs() < 1e-2, "{mode:?}: {f} vs exact {e}");
    }
    // A file without our metadata, as converted from the reference's state_dict, loads too.
    let d = fixture::tempdir();
    let bare = d.path().join("bare.safetensors");
    write_bare(&bare, &w);
    let inferred = PolicyWeights::read(&bare, Some(&small_net())).unwrap();
    assert_eq!(inferred.tensors, w.tensors, "a bare file loads against the caller's architecture");
    let wrong = NetConfig { hidden: 64, ..small_net() };
    let e = PolicyWeights::read(&bare, Some(&wrong)).err().unwrap().to_string();
    assert!(e.contains("`l1.weight` has shape [32, 16], expected [64, 16]"), "{e}");
    // The paper's sizes are inferred the same way.
    let full = Sac::new(SacConfig { cuda: false, ..SacConfig::default() }).unwrap();
    let fw = agent::policy_weights(&full.cfg.net, &full.actor, 0);
    let names: Vec<&str> = fw.tensors.iter().map(|(n, _, _)| n.as_str()).collect();
    assert_eq!(&names[..2], &["cnn.conv1.weight", "cnn.conv1.bias"]);
    assert!(
        names.contains(&"l1.weight") && names.contains(&"mean_layer.bias") && names.contains(&"log_std_layer.weight")
    );
    assert_eq!(fw.tensors.iter().find(|t| t.0 == "l1.weight").unwrap().1, vec![512, 3136]);
    let full_bare = d.path().join("full_bare.safetensors");
    write_bare(&full_bare, &fw);
    assert_eq!(
        PolicyWeights::read(&full_bare, None).unwrap().net,
        NetConfig::default(),
        "the paper's actor is recognised by its shapes"
    );
}

fn fill(buf: &mut ReplayBuffer, rng: &mut ChaCha8Rng, n: usize) {
    let len = buf.config().side * buf.config().side;
    let mut cursor = None;
    for k in 0..n {
        let frame: Vec<f32> = (0..len).map(|_| rng.gen()).collect();
        match cursor.as_mut() {
            None => cursor = Some(buf.start_episode(&frame).unwrap()),
            Some(c) => buf.push(c, &frame, rng.gen_range(-1.0..1.0), rng.gen(), k % 37 == 0).unwrap(),
        }
        if k % 37 == 0 {
            cursor = None;
        }
    }
}

/// The actor's parameters as bit patterns (exact comparison).
fn actor_bytes(sac: &Sac) -> Vec<u32> {
    agent::policy_weights(&sac.cfg.net, &sac.actor, 0)
        .tensors
        .iter()
        .flat_map(|(_, _, d)| d.iter().map(|v| v.to_bits()))
        .collect()
}

#[test]
fn a_resumed_checkpoint_gives_the_same_next_updates() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut buf = ReplayBuffer::new(ReplayConfig { capacity: 500, side: 42, ..ReplayConfig::default() }).unwrap();
    fill(&mut buf, &mut rng, 300);
    let mut sac = small_sac(9);
    let mut sample_rng = ChaCha8Rng::seed_from_u64(6);
    for _ in 0..3 {
        let b = buf.sample(16, &mut sample_rng, sac.device).unwrap();
        sac.update(&b).unwrap();
    }
    let d = fixture::tempdir();
    let trainer = serde_json::json!({ "sample_rng": sample_rng });
    checkpoint::save(d.path(), &sac, 3, &trainer, Some(&buf)).unwrap();
    // Uninterrupted.
    let mut stats_a = Vec::new();
    for _ in 0..3 {
        let b = buf.sample(16, &mut sample_rng, sac.device).unwrap();
        stats_a.push(sac.update(&b).unwrap().critic_loss);
    }
    // Resumed in a fresh learner.
    let ck = checkpoint::load_latest(d.path()).unwrap().expect("a checkpoint");
    let (mut sac2, buf2) = (ck.sac, ck.replay.expect("replay saved"));
    let mut rng2: ChaCha8Rng = serde_json::from_value(ck.trainer["sample_rng"].clone()).unwrap();
    assert_eq!((ck.version, sac2.updates), (3, 3));
    let mut stats_b = Vec::new();
    for _ in 0..3 {
        let b = buf2.sample(16, &mut rng2, sac2.device).unwrap();
        stats_b.push(sac2.update(&b).unwrap().critic_loss);
    }
    assert_eq!(stats_a, stats_b, "the same losses, bit for bit");
    assert!(actor_bytes(&sac) == actor_bytes(&sac2), "the same weights, bit for bit");
}

#[test]
fn broken_checkpoints_and_weights_are_refused_and_the_old_state_kept() {
    let d = fixture::tempdir();
    let sac = small_sac(1);
    let dir = checkpoint::save(d.path(), &sac, 1, &serde_json::json!({}), None).unwrap();
    // Truncated model file.
    let model = dir.join("model.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let e = checkpoint::load_latest(d.path()).err().expect("truncated").to_string();
    assert!(e.contains("model.safetensors") && e.contains("truncated or corrupt"), "{e}");
    // The trainer that fails to resume keeps what it had.
    let seq = fixture::hallway();
    let data = fixture::data(seq);
    let mut cfg = agent::trainer::TrainConfig {
        sac: SacConfig { net: small_net(), batch: 16, cuda: false, ..SacConfig::default() },
        replay: ReplayConfig { capacity: 100, side: 42, ..ReplayConfig::default() },
        ..Default::default()
    };
    cfg.env.state_size = 42;
    let mut t = agent::trainer::Trainer::new(&[data], cfg).unwrap();
    let before = actor_bytes(&t.sac);
    assert!(t.resume(d.path()).is_err());
    assert!(actor_bytes(&t.sac) == before, "a failed resume changes nothing");

    // Weights of the wrong architecture, a wrongly shaped tensor, NaN.
    let w = agent::policy_weights(&sac.cfg.net, &sac.actor, 4);
    let e = PolicyWeights::from_bytes(&w.to_bytes().unwrap(), "w.safetensors", Some(&NetConfig::default()))
        .err()
        .unwrap()
        .to_string();
    assert!(e.starts_with("w.safetensors: architecture"), "{e}");
    let mut bad = PolicyWeights { net: w.net.clone(), version: 4, checksum: 0, tensors: w.tensors.clone() };
    bad.tensors[6].1 = vec![32, 100];
    bad.tensors[6].2 = vec![0.1; 3200];
    let e = PolicyWeights::from_bytes(&bad.to_bytes().unwrap(), "shape.safetensors", None).err().unwrap().to_string();
    assert!(e.contains("`l1.weight` has shape [32, 100], expected [32, 16]"), "{e}");
    let mut nan = PolicyWeights { net: w.net.clone(), version: 4, checksum: 0, tensors: w.tensors.clone() };
    nan.tensors[2].2[5] = f32::NAN;
    let e = PolicyWeights::from_bytes(&nan.to_bytes().unwrap(), "nan.safetensors", None).err().unwrap().to_string();
    assert!(e.contains("`cnn.conv2.weight` holds a non-finite value (NaN) at element 5"), "{e}");
    let mut tampered = w.to_bytes().unwrap();
    let at = tampered.len() - 3;
    tampered[at] ^= 0x40;
    let e = PolicyWeights::from_bytes(&tampered, "tampered", None).err().unwrap().to_string();
    assert!(e.contains("checksum"), "{e}");
    let e = PolicyWeights::from_bytes(b"garbage", "garbage", None).err().unwrap().to_string();
    assert!(e.contains("not a safetensors file"), "{e}");
    // The eval harness says so too.
    let p = d.path().join("nan.safetensors");
    std::fs::write(&p, nan.to_bytes().unwrap()).unwrap();
    let spec = format!("policy:{}", p.display());
    let err = expo(&[
        "eval",
        "--seq",
        seq.to_str().unwrap(),
        "--controller",
        &spec,
        "--out",
        d.path().join("o").to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(format!("{err:#}").contains("non-finite"), "{err:#}");
}

#[test]
fn policy_tools_act_export_and_inspect() {
    let d = fixture::tempdir();
    let sac = small_sac(2);
    checkpoint::save(&d.path().join("ck"), &sac, 12, &serde_json::json!({}), None).unwrap();
    let pol = d.path().join("policy.safetensors");
    expo(&["policy", "export", "--checkpoint", d.path().join("ck").to_str().unwrap(), "--out", pol.to_str().unwrap()])
        .unwrap();
    let info = launch::policy::inspect(&pol).unwrap();
    assert_eq!(info["version"], 12);
    assert_eq!(info["parameters"].as_u64().unwrap() as i64, sac.actor.count());
    assert_eq!(info["tensors"][0]["name"], "cnn.conv1.weight");
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let stacks: Vec<f32> = (0..3 * 4 * 42 * 42).map(|_| rng.gen()).collect();
    let npy = d.path().join("stacks.npy");
    policy::npy::write_f32(&npy, &[3, 4, 42, 42], &stacks).unwrap();
    let args =
        launch::policy::ActArgs { weights: pol.clone(), stack: npy.clone(), inference: Default::default(), json: true };
    let acts = launch::policy::act(&args).unwrap();
    assert_eq!(acts, sac.act(&stacks, 3, None).unwrap());
    let one = d.path().join("one.npy");
    policy::npy::write_f32(&one, &[4, 42, 42], &stacks[..4 * 42 * 42]).unwrap();
    let a1 = launch::policy::act(&launch::policy::ActArgs {
        weights: pol.clone(),
        stack: one,
        inference: Default::default(),
        json: true,
    })
    .unwrap();
    assert_eq!(a1, vec![acts[0]]);
    let wrong = d.path().join("wrong.npy");
    policy::npy::write_f32(&wrong, &[4, 84, 84], &vec![0.5; 4 * 84 * 84]).unwrap();
    let e = launch::policy::act(&launch::policy::ActArgs {
        weights: pol.clone(),
        stack: wrong,
        inference: Default::default(),
        json: true,
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("shape [4, 84, 84]; this policy takes (4, 42, 42)"), "{e}");
    // The fast path from the command line, each kernel chosen by EXPO_SIMD (in a child process,
    // so the variable touches no other test).
    let expo_bin = launcher::bin_dir().unwrap().join("expo");
    let run = |simd: &str| {
        std::process::Command::new(&expo_bin)
            .args(["policy", "act", "--weights", pol.to_str().unwrap(), "--stack", npy.to_str().unwrap()])
            .args(["--inference", "fast", "--json"])
            .env("EXPO_SIMD", simd)
            .output()
            .unwrap()
    };
    for k in policy::fast::Kernel::ALL.into_iter().filter(|k| k.available()) {
        let out = run(k.name());
        assert!(out.status.success(), "{}: {}", k.name(), String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["kernel"], k.name(), "EXPO_SIMD={} ran {}", k.name(), v["kernel"]);
        let got: Vec<f64> = v["action"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        for (g, e) in got.iter().zip(&acts) {
            assert!((g - *e as f64).abs() <= 1e-3, "{}: {g} vs exact {e}", k.name());
        }
    }
    let out = run("sse9");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("EXPO_SIMD"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_checkpoint_interrupted_mid_write_leaves_the_last_good_one() {
    let d = fixture::tempdir();
    let sac = small_sac(4);
    checkpoint::save(d.path(), &sac, 7, &serde_json::json!({ "note": "good" }), None).unwrap();
    // A writer killed half-way leaves its temporary folder, never a half-written ckpt-*.
    let stale = d.path().join(".ckpt-0000000099.tmp-4242");
    std::fs::create_dir_all(&stale).unwrap();
    std::fs::write(stale.join("model.safetensors"), b"half a file").unwrap();
    let ck = checkpoint::load_latest(d.path()).unwrap().expect("the good checkpoint");
    assert_eq!((ck.version, ck.trainer["note"].as_str()), (7, Some("good")));
    assert!(actor_bytes(&ck.sac) == actor_bytes(&sac));
    // Saving again replaces the stale folder and moves LATEST on.
    let mut sac2 = small_sac(4);
    sac2.updates = 99;
    checkpoint::save(d.path(), &sac2, 8, &serde_json::json!({}), None).unwrap();
    assert_eq!(checkpoint::load_latest(d.path()).unwrap().unwrap().version, 8);
}

/// The paper's actor with its weights at a trained scale: a fresh initialisation's means are
/// near zero (each layer shrinks its input), which any rounding passes; scaled by `gain`, the
/// edge stacks' actions spread across [-1, 1] as a trained policy's do.
fn paper_policy_at_trained_scale(gain: f32) -> PolicyWeights {
    let sac = Sac::new(SacConfig { cuda: false, threads: 2, seed: 5, ..SacConfig::default() }).unwrap();
    let mut w = agent::policy_weights(&sac.cfg.net, &sac.actor, 1);
    for (name, _, d) in &mut w.tensors {
        if name.ends_with(".weight") {
            d.iter_mut().for_each(|v| *v *= gain);
        }
    }
    w.checksum = policy::weights::checksum(&w.tensors);
    w
}

/// Edge stacks (all black, all white), noise, and smooth ramps at several brightnesses.
fn edge_stacks(per: usize, side: usize) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut stacks = vec![vec![0.0; per], vec![1.0; per]];
    for _ in 0..4 {
        stacks.push((0..per).map(|_| rng.gen()).collect());
    }
    for k in 0..6 {
        let base = k as f32 * 0.15;
        stacks.push((0..per).map(|i| (base + (i % side) as f32 / side as f32 * 0.4).min(1.0)).collect());
    }
    stacks
}

#[test]
fn every_fast_kernel_matches_the_exact_path_on_the_paper_network() {
    use policy::fast::Kernel;
    let w = paper_policy_at_trained_scale(2.6);
    let (side, per) = (84, 4 * 84 * 84);
    let stacks = edge_stacks(per, side);
    let mut exact = Policy::from_weights(&w, "exact").unwrap();
    let want: Vec<f32> = stacks.iter().map(|s| exact.action(s).unwrap()).collect();
    let (lo, hi) = want.iter().fold((1f32, -1f32), |(l, h), &a| (l.min(a), h.max(a)));
    assert!(hi - lo > 0.6 && want.iter().all(|a| a.abs() < 0.995), "not a trained scale: actions {want:?}");
    let mut ran = Vec::new();
    for kernel in Kernel::ALL {
        if !kernel.available() {
            fixture::shout(&format!(
                "this CPU cannot run the {} kernel; its parity with the exact path is untested here",
                kernel.name()
            ));
            continue;
        }
        let mut fast = policy::PolicyController::fast_with(&w, "fast", kernel).unwrap();
        let mut worst = 0f32;
        for (s, e) in stacks.iter().zip(&want) {
            worst = worst.max((fast.action(s).unwrap() - e).abs());
        }
        eprintln!("{}: max action deviation {worst:.2e} over {} stacks", fast.describe(), stacks.len());
        assert!(worst <= 1e-3, "{}: max deviation {worst} > 1e-3", fast.describe());
        ran.push(fast.describe());
    }
    assert!(ran.contains(&"scalar"), "the portable kernel runs everywhere");
    if !ran.iter().any(|k| k.starts_with("avx")) {
        fixture::shout("no SIMD kernel runs on this CPU; only the portable one was compared");
    }
}

#[test]
fn our_adam_takes_the_same_steps_as_libtorchs() {
    use tch::nn::{self, OptimizerConfig};
    use tch::{Device, Kind, Tensor};
    tch::manual_seed(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let w = vs.root().randn("w", &[16, 8], 0.0, 1.0);
    let b = vs.root().randn("b", &[8], 0.0, 1.0);
    let mut theirs = nn::Adam::default().build(&vs, 1e-2).unwrap();
    let mut ours = vec![w.detach().copy().set_requires_grad(true), b.detach().copy().set_requires_grad(true)];
    let mut adam = agent::adam::Adam::new(&ours, 1e-2);
    let x = Tensor::randn([32, 16], (Kind::Float, Device::Cpu));
    let y = Tensor::randn([32, 8], (Kind::Float, Device::Cpu));
    // A loss whose gradients change sign and scale over the steps (the moments matter).
    let loss = |w: &Tensor, b: &Tensor| {
        (x.matmul(w) + b - &y).pow_tensor_scalar(2).mean(Kind::Float) + w.abs().sum(Kind::Float) * 1e-2
    };
    let max_diff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]);
    let w0 = w.detach().copy();
    for step in 1..=60 {
        theirs.backward_step(&loss(&w, &b));
        for p in ours.iter_mut() {
            p.zero_grad();
        }
        loss(&ours[0], &ours[1]).backward();
        adam.step(&mut ours);
        let d = max_diff(&w, &ours[0]).max(max_diff(&b, &ours[1]));
        assert!(d < 1e-5, "step {step}: parameters differ by {d}");
    }
    assert!(max_diff(&w, &w0) > 0.1, "the parameters moved");
}

#[test]
fn q16_weights_travel_in_little_more_than_half_the_bytes_and_act_within_1e_3_of_float32() {
    use policy::weights::WireForm;
    let w = paper_policy_at_trained_scale(2.6);
    let key = ed25519_dalek::SigningKey::from_bytes(&[3; 32]);
    let signer = policy::signing::Signer::new(key.clone(), "t-q16", 1);
    let (full, small) = (signer.message(&w).unwrap(), signer.message_as(&w, WireForm::Q16).unwrap());
    eprintln!("weights message: {} bytes as f32, {} as q16", full.len(), small.len());
    assert!((small.len() as f64) < 0.56 * full.len() as f64, "q16 {} bytes, f32 {}", small.len(), full.len());
    // The receiver's path: decode, verify the signature, validate against its architecture.
    let m = wire::decode_weights(&small).unwrap();
    let trust = policy::signing::Trust::from_keys(vec![("t".into(), key.verifying_key())]);
    trust.verify("t-q16", &m).expect("a q16 message verifies");
    let got = PolicyWeights::from_message(m.version, m.checksum, m.safetensors, "q16", Some(&w.net)).unwrap();
    // Acting: libtorch's exact path on the received weights against float32's.
    let (side, per) = (84, 4 * 84 * 84);
    let stacks = edge_stacks(per, side);
    let mut exact = Policy::from_weights(&w, "f32").unwrap();
    let mut received = Policy::from_weights(&got, "q16").unwrap();
    let mut worst = 0f32;
    for s in &stacks {
        worst = worst.max((exact.action(s).unwrap() - received.action(s).unwrap()).abs());
    }
    eprintln!("q16 wire form: max action deviation {worst:.2e} over {} stacks", stacks.len());
    assert!(worst > 0.0, "quantising changed no action: the comparison compares nothing");
    assert!(worst <= 1e-3, "q16 weights act {worst} away from float32's");
    // The fast path on the received weights stays within the same bar.
    let mut fast = policy::PolicyController::fast(&got, "q16").unwrap();
    let mut fworst = 0f32;
    for s in &stacks {
        fworst = fworst.max((exact.action(s).unwrap() - fast.action(s).unwrap()).abs());
    }
    assert!(fworst <= 1e-3, "the fast path on q16 weights acts {fworst} away from float32's");
}
