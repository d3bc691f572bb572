//! `expo policy act | export | inspect`.

use agent::policy::Policy;
use anyhow::Context;
use clap::{Args, Subcommand};
use policy::PolicyWeights;
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum PolicyCmd {
    /// Deterministic actions of a policy for recorded stacks (.npy float32, (4,H,W) or (N,4,H,W)).
    Act(ActArgs),
    /// Write a checkpoint's actor as a policy file.
    Export(ExportArgs),
    /// Names, shapes, version and parameter count of a policy file.
    Inspect(InspectArgs),
    /// Push a policy file to running camera nodes (deploying a policy without a learner):
    /// signed, as a new run, so receivers that trust the key take it over older weights.
    Publish(PublishArgs),
}

#[derive(Args, Debug)]
pub struct PublishArgs {
    #[arg(long)]
    pub weights: PathBuf,
    /// The secret key to sign with (PKCS#8 PEM, `expo keys generate`).
    #[arg(long)]
    pub key: PathBuf,
    /// Endpoints of the bus (a camera node's `--listen`, a router, the learner's), repeatable.
    #[arg(long, required = true)]
    pub connect: Vec<String>,
    #[arg(long, default_value = wire::keys::DEFAULT_PREFIX)]
    pub prefix: String,
    /// A Zenoh JSON5 configuration (TLS, access control; see configs/zenoh/).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Seconds to wait for a subscriber, then to keep answering queries for the weights (late
    /// joiners, and robots that pull them in pieces: `camera_node --weights-pull`).
    #[arg(long, default_value_t = 5.0)]
    pub wait_s: f64,
}

#[derive(Args, Debug)]
pub struct ActArgs {
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long)]
    pub stack: PathBuf,
    /// `exact`: libtorch, float32 as trained (batches in one forward). `fast`: the policy
    /// runtime one stack at a time, on the kernel `EXPO_SIMD` names (avx512, avx2,
    /// scalar), else the best this CPU runs.
    #[arg(long, value_enum, default_value_t = ActInference::Exact)]
    pub inference: ActInference,
    #[arg(long)]
    pub json: bool,
}

/// How `expo policy act` computes actions.
#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ActInference {
    #[default]
    Exact,
    Fast,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// A checkpoint folder (`ckpt-*`) or a folder of checkpoints (its newest is used).
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct InspectArgs {
    pub file: PathBuf,
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: PolicyCmd) -> anyhow::Result<()> {
    match cmd {
        PolicyCmd::Act(a) => {
            let (actions, kernel) = act_on_kernel(&a)?;
            let ev: Vec<f32> = actions.iter().map(|x| 2.0 * x).collect();
            if a.json {
                println!("{}", serde_json::json!({ "action": actions, "ev": ev, "kernel": kernel }));
            } else {
                println!("inference: {kernel}");
                for (i, (x, e)) in actions.iter().zip(&ev).enumerate() {
                    println!("stack {i}: action {x:+.4}  EV {e:+.4}");
                }
            }
            Ok(())
        }
        PolicyCmd::Export(a) => {
            let w = export(&a)?;
            println!("{}: policy version {} ({} tensors)", a.out.display(), w.version, w.tensors.len());
            Ok(())
        }
        PolicyCmd::Publish(a) => {
            let p = publish(&a)?;
            println!(
                "published {} as run {} version {} on {} ({} subscriber{} matched)",
                a.weights.display(),
                p.run,
                p.version,
                wire::keys::weights(&a.prefix),
                if p.matched { "a" } else { "no" },
                if p.matched { "" } else { "s" }
            );
            Ok(())
        }
        PolicyCmd::Inspect(a) => {
            let v = inspect(&a.file)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "{}: version {}, {} parameters, net {}",
                    a.file.display(),
                    v["version"],
                    v["parameters"],
                    v["net"]
                );
                for t in v["tensors"].as_array().into_iter().flatten() {
                    println!("  {:<24} {}", t["name"].as_str().unwrap_or(""), t["shape"]);
                }
            }
            Ok(())
        }
    }
}

/// The deterministic actions for the stacks in `a.stack`.
pub fn act(a: &ActArgs) -> anyhow::Result<Vec<f32>> {
    Ok(act_on_kernel(a)?.0)
}

/// `act`, and what computed the actions (`exact`, or the fast kernel).
pub fn act_on_kernel(a: &ActArgs) -> anyhow::Result<(Vec<f32>, &'static str)> {
    tch::set_num_threads(1);
    let mut p = Policy::load(&a.weights)?;
    let (shape, data) = policy::npy::read_f32(&a.stack)?;
    let (f, n) = (p.net.frames, p.net.input);
    let stacks = match shape.as_slice() {
        [c, h, w] if (*c, *h, *w) == (f, n, n) => 1,
        [b, c, h, w] if (*c, *h, *w) == (f, n, n) => *b,
        _ => anyhow::bail!(
            "{}: shape {shape:?}; this policy takes ({f}, {n}, {n}) or (N, {f}, {n}, {n})",
            a.stack.display()
        ),
    };
    if let Some(bad) = data.iter().find(|v| !v.is_finite()) {
        anyhow::bail!("{}: non-finite value {bad} in the stack", a.stack.display());
    }
    if a.inference == ActInference::Fast {
        let w = PolicyWeights::read(&a.weights, None)?;
        let mut fast = policy::PolicyController::fast(&w, "act")?;
        let per = data.len() / stacks;
        let actions = data.chunks_exact(per).map(|s| fast.action(s)).collect::<imaging::Result<Vec<f32>>>()?;
        return Ok((actions, fast.describe()));
    }
    if stacks == 1 {
        Ok((vec![p.action(&data)?], "exact"))
    } else {
        Ok((p.actions(&data, stacks)?, "exact"))
    }
}

pub fn export(a: &ExportArgs) -> anyhow::Result<PolicyWeights> {
    let ck = if a.checkpoint.join("state.json").is_file() {
        agent::checkpoint::load(&a.checkpoint)?
    } else {
        agent::checkpoint::load_latest(&a.checkpoint)?
            .with_context(|| format!("{}: no checkpoint (no LATEST, no state.json)", a.checkpoint.display()))?
    };
    let w = agent::policy_weights(&ck.sac.cfg.net, &ck.sac.actor, ck.version);
    w.write(&a.out)?;
    Ok(w)
}

pub fn inspect(file: &std::path::Path) -> anyhow::Result<serde_json::Value> {
    let w = PolicyWeights::read(file, None)?;
    let params: usize = w.tensors.iter().map(|(_, _, d)| d.len()).sum();
    let tensors: Vec<_> = w.tensors.iter().map(|(n, s, _)| serde_json::json!({ "name": n, "shape": s })).collect();
    Ok(serde_json::json!({
        "version": w.version,
        "parameters": params,
        "checksum": format!("{:016x}", w.checksum),
        "net": w.net,
        "tensors": tensors,
    }))
}

/// What `publish` sent.
pub struct Published {
    pub run: u64,
    pub version: u64,
    /// Whether a subscriber matched the weights key before the message went out.
    pub matched: bool,
}

/// Signs `a.weights` as a new run and puts it on the weights key; answers weights queries
/// for `a.wait_s` more (a node that joins late asks for the current weights).
pub fn publish(a: &PublishArgs) -> anyhow::Result<Published> {
    wire::keys::check_prefix(&a.prefix).map_err(|m| anyhow::anyhow!("--prefix: {m}"))?;
    node::cluster::check_seconds("--wait-s", a.wait_s, 0.0)?;
    let w = PolicyWeights::read(&a.weights, None)?;
    let run = policy::signing::run_id_now();
    let signer = policy::signing::Signer::read(&a.key, &a.prefix, run)?;
    let msg = std::sync::Arc::new(signer.message(&w)?);
    let bus = bus::Bus::open(&bus::BusConfig {
        prefix: a.prefix.clone(),
        connect: a.connect.clone(),
        zenoh_config: a.zenoh_config.clone(),
        ..bus::BusConfig::default()
    })?;
    let key = wire::keys::weights(&a.prefix);
    let latest = bus.serve_latest(&key)?;
    latest.set(msg.clone());
    // Robots on slow links (`camera_node --weights-pull`) fetch it in pieces meanwhile, as they
    // would from a learner.
    let pieces = bus.serve_pieces(&wire::keys::weights_pieces(&a.prefix), 1)?;
    pieces.set(&format!("{run}-{}", w.version), msg.clone());
    let publisher = bus.publisher(&key)?;
    let wait = std::time::Duration::from_secs_f64(a.wait_s);
    let matched = bus::wait_until(wait, || publisher.has_subscribers());
    publisher.put_bytes(msg.as_slice()).context("publishing the weights")?;
    std::thread::sleep(wait);
    Ok(Published { run, version: w.version, matched })
}
