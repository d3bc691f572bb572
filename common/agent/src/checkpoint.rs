//! Learner checkpoints: everything an update depends on, so a resumed run continues bit for bit.
//!
//! ```text
//! ROOT/LATEST                 name of the newest complete checkpoint (replaced atomically)
//! ROOT/ckpt-<updates>/model.safetensors   actor, critic, target, Adam moments, log alpha
//! ROOT/ckpt-<updates>/state.json          config, counters, Adam steps, RNG state, trainer state
//! ROOT/ckpt-<updates>/replay.bin          optional replay contents (bincode)
//! ```
//!
//! A checkpoint is written into a temporary folder and renamed into place before LATEST names it,
//! so a process killed mid-write leaves the previous checkpoint as the newest complete one.

use crate::adam::Adam;
use crate::nets::{tensor_values, Params};
use crate::replay::ReplayBuffer;
use crate::sac::{PriorConfig, Sac, SacConfig};
use imaging::{Error, Result};
pub use policy::weights::write_atomic;
use policy::weights::{f32_values, serialize_f32};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::Tensor;

/// Checkpoints kept besides the newest.
const KEEP_PREVIOUS: usize = 1;

#[derive(Serialize, Deserialize)]
struct State {
    sac: SacConfig,
    updates: u64,
    version: u64,
    adam_steps: [u64; 3],
    rng: ChaCha8Rng,
    trainer: serde_json::Value,
    has_replay: bool,
}

/// A loaded checkpoint.
pub struct Checkpoint {
    pub sac: Sac,
    pub version: u64,
    pub trainer: serde_json::Value,
    pub replay: Option<ReplayBuffer>,
    pub dir: PathBuf,
}

fn add<'a>(out: &mut Vec<(String, &'a Tensor)>, prefix: &str, p: &'a Params) {
    for (n, t) in p.names.iter().zip(&p.tensors) {
        out.push((format!("{prefix}.{n}"), t));
    }
}

fn named_tensors(sac: &Sac) -> Vec<(String, &Tensor)> {
    let mut out: Vec<(String, &Tensor)> = Vec::new();
    add(&mut out, "actor", &sac.actor);
    add(&mut out, "critic", &sac.critic);
    add(&mut out, "target", &sac.target);
    for (tag, opt, names) in
        [("adam_actor", &sac.opt_actor, &sac.actor.names), ("adam_critic", &sac.opt_critic, &sac.critic.names)]
    {
        for ((n, m), v) in names.iter().zip(&opt.m).zip(&opt.v) {
            out.push((format!("{tag}.m.{n}"), m));
            out.push((format!("{tag}.v.{n}"), v));
        }
    }
    out.push(("log_alpha".into(), &sac.log_alpha));
    out.push(("adam_alpha.m".into(), &sac.opt_alpha.m[0]));
    out.push(("adam_alpha.v".into(), &sac.opt_alpha.v[0]));
    out
}

/// Saves a checkpoint under `root`; returns its folder.
pub fn save(
    root: &Path,
    sac: &Sac,
    version: u64,
    trainer: &serde_json::Value,
    replay: Option<&ReplayBuffer>,
) -> Result<PathBuf> {
    let name = format!("ckpt-{:010}", sac.updates);
    let dir = root.join(&name);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let named: Vec<(String, Vec<i64>, Vec<f32>)> =
        named_tensors(sac).into_iter().map(|(n, t)| (n, t.size(), tensor_values(t))).collect();
    let bytes = serialize_f32(&named, None, &tmp.display().to_string())?;
    write_atomic(&tmp.join("model.safetensors"), &bytes)?;
    let state = State {
        sac: sac.cfg.clone(),
        updates: sac.updates,
        version,
        adam_steps: [sac.opt_actor.step, sac.opt_critic.step, sac.opt_alpha.step],
        rng: sac.rng.clone(),
        trainer: trainer.clone(),
        has_replay: replay.is_some(),
    };
    write_atomic(&tmp.join("state.json"), serde_json::to_string_pretty(&state).expect("state serialises").as_bytes())?;
    if let Some(r) = replay {
        let b = bincode::serde::encode_to_vec(r, bincode::config::standard())
            .map_err(|e| Error::Weights { origin: tmp.join("replay.bin").display().to_string(), msg: e.to_string() })?;
        write_atomic(&tmp.join("replay.bin"), &b)?;
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    }
    std::fs::rename(&tmp, &dir).map_err(|e| Error::io(&dir, e))?;
    write_atomic(&root.join("LATEST"), name.as_bytes())?;
    // Keep the newest and a previous one; older go.
    let mut all: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| Error::io(root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("ckpt-")))
        .collect();
    all.sort();
    if all.len() > KEEP_PREVIOUS + 1 {
        for old in &all[..all.len() - KEEP_PREVIOUS - 1] {
            let _ = std::fs::remove_dir_all(old);
        }
    }
    Ok(dir)
}

/// The update count of the newest complete checkpoint under `root` (from `LATEST`, without
/// loading it), if any.
pub fn latest_updates(root: &Path) -> Result<Option<u64>> {
    let latest = root.join("LATEST");
    if !latest.is_file() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&latest).map_err(|e| Error::io(&latest, e))?;
    let name = name.trim();
    match name.strip_prefix("ckpt-").and_then(|n| n.parse::<u64>().ok()) {
        Some(u) => Ok(Some(u)),
        None => Err(Error::Weights {
            origin: latest.display().to_string(),
            msg: format!("`{name}` is not a checkpoint's name"),
        }),
    }
}

/// The newest complete checkpoint under `root`, if any.
pub fn load_latest(root: &Path) -> Result<Option<Checkpoint>> {
    let latest = root.join("LATEST");
    if !latest.is_file() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&latest).map_err(|e| Error::io(&latest, e))?;
    load(&root.join(name.trim())).map(Some)
}

/// Loads one checkpoint folder into a new `Sac` (nothing of the caller's is touched on error).
pub fn load(dir: &Path) -> Result<Checkpoint> {
    let sp = dir.join("state.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| Error::io(&sp, e))?;
    let state: State = serde_json::from_str(&text)
        .map_err(|e| Error::Weights { origin: sp.display().to_string(), msg: e.to_string() })?;
    let mp = dir.join("model.safetensors");
    let bytes = std::fs::read(&mp).map_err(|e| Error::io(&mp, e))?;
    let origin = mp.display().to_string();
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::Weights { origin: origin.clone(), msg: format!("truncated or corrupt: {e:?}") })?;
    // The warm start's prior is not in a checkpoint: whoever resumes attaches it again from
    // their configuration (`Sac::attach_prior`), so a run moved elsewhere finds its file there.
    let mut sac = Sac::new(SacConfig { prior: PriorConfig::default(), ..state.sac.clone() })?;
    let device = sac.device;
    let mut loaded: HashMap<String, Tensor> = HashMap::new();
    for (name, t) in named_tensors(&sac) {
        let view = st
            .tensor(&name)
            .map_err(|_| Error::Weights { origin: origin.clone(), msg: format!("missing tensor `{name}`") })?;
        let want: Vec<usize> = t.size().iter().map(|&x| x as usize).collect();
        if view.shape() != want.as_slice() || view.dtype() != Dtype::F32 {
            return Err(Error::Weights {
                origin: origin.clone(),
                msg: format!("`{name}`: {:?} {:?}, expected F32 {want:?}", view.dtype(), view.shape()),
            });
        }
        let data = f32_values(&view);
        if data.iter().any(|v| !v.is_finite()) {
            return Err(Error::Weights { origin: origin.clone(), msg: format!("`{name}` holds non-finite values") });
        }
        let shape: Vec<i64> = want.iter().map(|&x| x as i64).collect();
        loaded.insert(name, Tensor::from_slice(&data).view(shape.as_slice()).to_device(device));
    }
    let take = |p: &str, names: &[String], loaded: &mut HashMap<String, Tensor>| -> Vec<Tensor> {
        names.iter().map(|n| loaded.remove(&format!("{p}{n}")).expect("checked above")).collect()
    };
    let (an, cn) = (sac.actor.names.clone(), sac.critic.names.clone());
    sac.actor.load_from(&take("actor.", &an, &mut loaded));
    sac.critic.load_from(&take("critic.", &cn, &mut loaded));
    sac.target.load_from(&take("target.", &cn, &mut loaded));
    let restore = |opt: &mut Adam, tag: &str, names: &[String], step: u64, loaded: &mut HashMap<String, Tensor>| {
        opt.m = names.iter().map(|n| loaded.remove(&format!("{tag}.m.{n}")).expect("checked above")).collect();
        opt.v = names.iter().map(|n| loaded.remove(&format!("{tag}.v.{n}")).expect("checked above")).collect();
        opt.step = step;
    };
    restore(&mut sac.opt_actor, "adam_actor", &an, state.adam_steps[0], &mut loaded);
    restore(&mut sac.opt_critic, "adam_critic", &cn, state.adam_steps[1], &mut loaded);
    tch::no_grad(|| sac.log_alpha.copy_(&loaded["log_alpha"]));
    sac.opt_alpha.m = vec![loaded.remove("adam_alpha.m").expect("checked")];
    sac.opt_alpha.v = vec![loaded.remove("adam_alpha.v").expect("checked")];
    sac.opt_alpha.step = state.adam_steps[2];
    sac.rng = state.rng;
    sac.updates = state.updates;
    let replay = if state.has_replay {
        let rp = dir.join("replay.bin");
        let b = std::fs::read(&rp).map_err(|e| Error::io(&rp, e))?;
        let (r, _): (ReplayBuffer, usize) = bincode::serde::decode_from_slice(&b, bincode::config::standard())
            .map_err(|e| Error::Weights {
                origin: rp.display().to_string(),
                msg: format!("truncated or corrupt: {e}"),
            })?;
        r.validate().map_err(|e| Error::Weights { origin: rp.display().to_string(), msg: e.to_string() })?;
        Some(r)
    } else {
        None
    };
    Ok(Checkpoint { sac, version: state.version, trainer: state.trainer, replay, dir: dir.into() })
}
