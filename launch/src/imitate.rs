//! `expo imitate`: a policy that copies a classical controller from single frames (behaviour
//! cloning), in the agents' own network and weights format.
//!
//! Zhang 2024 sets exposure from a bracket of the moment, which a live camera pays for with
//! extra frames; a network that chooses as it does from the stacked frames alone is worth having,
//! and it is the warm start issue 22 names. The rollouts that collect the data run in the
//! training environment (augmentations, random initial exposures) and follow the teacher, except
//! that with probability `explore` a step takes a random action instead: the data then holds
//! the states a policy's own mistakes lead to, each labelled with the teacher's way back (as
//! noise injection does for imitation, so the copy does not drift off the teacher's states).
//! A label is the teacher's exposure as an action, `log2(e' / e) / 2` clamped to [-1, 1] (the
//! environment's ±2 EV a step). The network is trained on `tanh(mean)` against the label by
//! mean squared error; a tenth of the episodes is held back and scored.

use agent::nets::actor_forward;
use agent::{NetConfig, Precision, Sac, SacConfig};
use anyhow::Context;
use clap::Args;
use evaluation::plot::{line_chart, Series};
use imaging::control::Observation;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::env::{Env, EnvConfig, SequenceData};
use std::path::PathBuf;
use std::sync::Arc;
use tch::{Kind, Tensor};

#[derive(Args, Debug, Clone)]
pub struct ImitateArgs {
    /// The classical controller to copy (`--help` lists them)
    #[arg(long, default_value = "zhang24", long_help = imaging::registry::help_text("The classical controller to copy, one of:"))]
    pub teacher: String,
    /// Training sequences; episodes take them in turn.
    #[arg(long, required = true)]
    pub seq: Vec<PathBuf>,
    /// Labelled states to collect (each a stack of frames at the network's input side).
    #[arg(long, default_value_t = 40_000)]
    pub samples: usize,
    /// Gradient steps.
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Probability that a collecting step takes a random action instead of the teacher's.
    #[arg(long, default_value_t = 0.3)]
    pub explore: f64,
    /// Network input side (pixels).
    #[arg(long, default_value_t = 42)]
    pub input: usize,
    /// Convolution channels.
    #[arg(long, value_delimiter = ',', default_value = "16,32,32")]
    pub channels: Vec<usize>,
    /// Hidden width of the fully connected layers.
    #[arg(long, default_value_t = 64)]
    pub hidden: usize,
    #[arg(long, default_value_t = 100)]
    pub episode_len: usize,
    /// Seeds the rollouts, the initial weights and the minibatches.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Output folder: policy.safetensors, losses.csv, training.png, imitate.json.
    #[arg(long, default_value = "out/imitate")]
    pub out: PathBuf,
}

/// The collected data: stacks back to back and the teacher's action for each.
struct Labelled {
    per: usize,
    states: Vec<f32>,
    actions: Vec<f32>,
}

impl Labelled {
    fn len(&self) -> usize {
        self.actions.len()
    }
    fn batch(&self, idx: &[usize], side: usize, frames: usize) -> (Tensor, Tensor) {
        let mut s = Vec::with_capacity(idx.len() * self.per);
        for &i in idx {
            s.extend_from_slice(&self.states[i * self.per..(i + 1) * self.per]);
        }
        let a: Vec<f32> = idx.iter().map(|&i| self.actions[i]).collect();
        let n = idx.len() as i64;
        (Tensor::from_slice(&s).view([n, frames as i64, side as i64, side as i64]), Tensor::from_slice(&a).view([n, 1]))
    }
}

/// The teacher's exposure `next` from `e` as the environment's action.
pub fn action_of(e: imaging::Exposure, next: imaging::Exposure) -> f32 {
    let a = (next.0 / e.0).log2() / 2.0;
    if a.is_finite() {
        a.clamp(-1.0, 1.0) as f32
    } else {
        0.0
    }
}

/// Rolls the teacher through the environments until `n` labelled states (a held-back tenth of
/// the episodes goes to the second set).
fn collect(a: &ImitateArgs, data: &[Arc<SequenceData>], net: &NetConfig) -> anyhow::Result<(Labelled, Labelled)> {
    let cfg =
        EnvConfig { episode_len: a.episode_len, state_size: net.input, frame_stack: net.frames, ..Default::default() };
    let mut envs = Vec::new();
    let mut teachers = Vec::new();
    for (k, d) in data.iter().enumerate() {
        envs.push(Env::new(d.clone(), cfg.clone(), a.seed.wrapping_mul(1000) + k as u64)?);
        teachers
            .push(evaluation::eval::controller(&a.teacher, d).with_context(|| format!("teacher `{}`", a.teacher))?.0);
    }
    if teachers[0].name().starts_with("policy:") {
        anyhow::bail!("teacher `{}`: imitate copies a classical controller, not a policy", a.teacher);
    }
    let per = net.stack_len();
    let empty = || Labelled { per, states: Vec::new(), actions: Vec::new() };
    let (mut train, mut held) = (empty(), empty());
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed ^ 0x0141_7a7e);
    let pb = evaluation::ui::progress(a.samples, "collecting");
    let mut episode = 0usize;
    let mut total = 0usize;
    while total < a.samples {
        let k = episode % envs.len();
        let into = if episode % 10 == 9 { &mut held } else { &mut train };
        episode += 1;
        let (env, teacher) = (&mut envs[k], &mut teachers[k]);
        env.reset()?;
        teacher.reset();
        loop {
            let e = env.exposure();
            let next = {
                let obs = Observation { frame: env.frame_image(), stack: env.state(), bracket: Some(env.bracket()) };
                teacher.next_exposure(&obs, e)
            };
            let label = action_of(e, next);
            into.states.extend_from_slice(env.state());
            into.actions.push(label);
            total += 1;
            let act = if rng.gen_bool(a.explore.clamp(0.0, 1.0)) { rng.gen_range(-1.0f32..1.0) } else { label };
            let r = env.step(act as f64)?;
            if r.done || total >= a.samples {
                break;
            }
        }
        pb.set_position(total as u64);
    }
    pb.finish_and_clear();
    Ok((train, held))
}

/// One row of losses.csv.
#[derive(serde::Serialize)]
struct Row {
    step: u64,
    train_mse: f64,
    held_mse: f64,
}

pub fn run(a: ImitateArgs) -> anyhow::Result<()> {
    let channels: [usize; 3] = a
        .channels
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("--channels takes three numbers, e.g. 16,32,32"))?;
    if a.batch == 0 || a.samples < 20 || !(a.lr.is_finite() && a.lr > 0.0) {
        anyhow::bail!("--batch must be positive, --samples at least 20, --lr a positive number");
    }
    let net = NetConfig { input: a.input, channels, hidden: a.hidden, ..NetConfig::default() };
    let data = crate::train::load_sequences(&a.seq)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let t0 = std::time::Instant::now();
    let (train, held) = collect(&a, &data, &net)?;
    let collect_s = t0.elapsed().as_secs_f64();
    if train.len() < a.batch || held.len() == 0 {
        anyhow::bail!("{} training and {} held-back states: collect more (--samples)", train.len(), held.len());
    }
    tracing::info!("{} states labelled by {} ({} held back) in {collect_s:.0} s", train.len(), a.teacher, held.len());

    let mut sac = Sac::new(SacConfig {
        net: net.clone(),
        lr: a.lr,
        batch: a.batch,
        precision: Precision::F32,
        threads: a.threads,
        cuda: false,
        seed: a.seed,
        ..SacConfig::default()
    })?;
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed ^ 0xbc);
    let held_mse = |sac: &Sac| -> f64 {
        let mut sum = 0.0;
        for chunk in (0..held.len()).collect::<Vec<_>>().chunks(256) {
            let (s, y) = held.batch(chunk, net.input, net.frames);
            let m = tch::no_grad(|| actor_forward(&sac.actor, &s, Kind::Float).0.tanh());
            sum += (m - y).square().sum(Kind::Float).double_value(&[]);
        }
        sum / held.len() as f64
    };
    let mut rows = Vec::new();
    let mut running = 0.0;
    let every = (a.steps / 50).max(1);
    let pb = evaluation::ui::progress(a.steps as usize, "imitating");
    let t1 = std::time::Instant::now();
    for step in 1..=a.steps {
        let idx: Vec<usize> = (0..a.batch).map(|_| rng.gen_range(0..train.len())).collect();
        let (s, y) = train.batch(&idx, net.input, net.frames);
        let (m, _) = actor_forward(&sac.actor, &s, Kind::Float);
        let loss = m.tanh().mse_loss(&y, tch::Reduction::Mean);
        sac.actor.zero_grad();
        loss.backward();
        sac.opt_actor.step(&mut sac.actor.tensors);
        let l = loss.double_value(&[]);
        if !l.is_finite() {
            anyhow::bail!("non-finite loss at step {step}");
        }
        running += l;
        if step % every == 0 || step == a.steps {
            let n = if step % every == 0 { every } else { step % every };
            let row = Row { step, train_mse: running / n as f64, held_mse: held_mse(&sac) };
            running = 0.0;
            pb.set_message(format!("held-back MSE {:.4}", row.held_mse));
            rows.push(row);
        }
        pb.set_position(step);
    }
    pb.finish_and_clear();
    let train_s = t1.elapsed().as_secs_f64();

    let mut w = csv::Writer::from_path(a.out.join("losses.csv")).context("writing losses.csv")?;
    for r in &rows {
        w.serialize(r)?;
    }
    w.flush()?;
    let series = |name: &str, f: &dyn Fn(&Row) -> f64| Series {
        name: name.into(),
        points: rows.iter().map(|r| (r.step as f64, f(r))).collect(),
    };
    line_chart(
        &a.out.join("training.png"),
        &format!("imitating {}", a.teacher),
        "gradient step",
        "mean squared action error",
        &[series("training", &|r| r.train_mse), series("held back", &|r| r.held_mse)],
        true,
    )?;
    let weights = agent::policy_weights(&net, &sac.actor, a.steps);
    weights.write(&a.out.join("policy.safetensors"))?;
    // What a held-back action error of this size means in EV (an action is half an EV change).
    let last = rows.last().expect("at least one row");
    let zero = held.actions.iter().map(|&y| (y as f64).powi(2)).sum::<f64>() / held.len() as f64;
    let report = serde_json::json!({
        "teacher": a.teacher,
        "sequences": a.seq,
        "samples": train.len(),
        "held_back": held.len(),
        "steps": a.steps,
        "collect_s": collect_s,
        "train_s": train_s,
        "held_mse": last.held_mse,
        "held_rms_ev": 2.0 * last.held_mse.sqrt(),
        "held_mse_of_no_change": zero,
        "explore": a.explore,
        "seed": a.seed,
        "net": net,
    });
    std::fs::write(a.out.join("imitate.json"), serde_json::to_string_pretty(&report)?)
        .context("writing imitate.json")?;
    println!(
        "{} states of {} in {collect_s:.0} s, {} steps in {train_s:.0} s: held-back MSE {:.4} ({:.2} EV RMS; holding still: {zero:.4}); policy {}",
        train.len(),
        a.teacher,
        a.steps,
        last.held_mse,
        2.0 * last.held_mse.sqrt(),
        a.out.join("policy.safetensors").display()
    );
    Ok(())
}
