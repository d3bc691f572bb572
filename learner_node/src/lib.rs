//! learner_node: the SAC learner. It owns the replay buffer, takes transition batches from every
//! actor over Zenoh, updates under the samples-per-insert limiter, broadcasts the actor's
//! weights every N updates, answers queries for the newest weights, and checkpoints.
//!
//! Threads: Zenoh's own (the transitions callback decodes and validates, then hands batches to a
//! bounded queue, blocking when it is full, which is how a slow learner slows its actors down);
//! the learner thread (inserts, updates, publishes, checkpoints). Nothing an actor sends can stop
//! it: bad messages are counted and logged.

pub mod links;

use agent::checkpoint;
pub use agent::ingest::{Counters, EpisodeRecord, Ingest};
use agent::replay::{Limiter, ReplayBuffer};
use agent::sac::{LossRow, Sac, SacConfig, UpdateStats};
use anyhow::Context;
use bus::Bus;
use node::cluster::ClusterConfig;
use node::BusArgs;
use policy::signing::{self, Signer};
use policy::PolicyWeights;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How long the transitions callback waits for room in the queue before looking at `stop`.
pub(crate) const QUEUE_POLL: Duration = Duration::from_millis(100);
/// How long the learner thread waits for a batch when it has nothing else to do.
const IDLE_WAIT: Duration = Duration::from_millis(20);
/// Episode returns the reported mean runs over.
pub(crate) const RETURN_WINDOW: usize = 20;
/// Weights messages kept for pulls: a pull started on one finishes on it while newer ones go
/// out (8 broadcasts; a paper-size message is 7.8 MB, so 62 MB at most).
pub(crate) const SERVED_VERSIONS: usize = 8;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "learner_node", version, about = "SAC learner: replay buffer, updates, weight broadcast over Zenoh")]
pub struct Args {
    /// The bus (the launch file's [bus], [train] and [learner] sections apply; `--name`
    /// defaults to `learner`).
    #[command(flatten)]
    pub bus: BusArgs,
    /// Output folder: checkpoints/, policy.safetensors, returns.csv, losses.csv.
    #[arg(long, default_value = "out/learner")]
    pub out: PathBuf,
    /// Stop after this many updates (overrides train.updates).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Start afresh even when OUT/checkpoints holds a checkpoint.
    #[arg(long)]
    pub fresh: bool,
    /// Sign the weights with this ed25519 secret key (PKCS#8 PEM, `expo keys generate`;
    /// replaces the launch file's `learner.signing_key`).
    #[arg(long, value_name = "FILE.key")]
    pub signing_key: Option<PathBuf>,
}

/// State a checkpoint keeps besides the SAC learner.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Saved {
    inserted_before: u64,
    /// Episodes finished by earlier runs (absent from checkpoints made before it was kept).
    #[serde(default)]
    episodes_before: u64,
}

/// The learner's metrics (declared with how each is exported in `wire::metrics`).
pub use wire::metrics::LearnerMetrics;

pub struct Learner {
    pub cfg: ClusterConfig,
    pub name: String,
    pub out: PathBuf,
    pub sac: Sac,
    pub ingest: Ingest,
    pub limiter: Limiter,
    rng: ChaCha8Rng,
    /// Inserted by earlier runs of this learner (the replay restarts empty on resume).
    pub(crate) inserted_before: u64,
    /// Episodes finished and written to returns.csv, earlier runs included.
    pub(crate) episodes_written: u64,
    losses: Vec<(u64, UpdateStats)>,
    pub(crate) returns_window: VecDeque<f64>,
    pub published_version: u64,
    /// This run's id (its start, µs since the Unix epoch): receivers order weights by (run,
    /// version), so a restarted learner's weights are taken.
    pub run: u64,
    /// Signs each weights message (`learner.signing_key`); none: unsigned.
    signer: Option<Signer>,
}

impl Learner {
    /// A learner for `cfg`, resumed from `out/checkpoints` when a checkpoint is there (unless
    /// `fresh`).
    pub fn new(cfg: ClusterConfig, name: &str, out: &Path, fresh: bool) -> anyhow::Result<Self> {
        let t = &cfg.train;
        let mut sac = Sac::new(SacConfig { seed: t.seed, ..t.sac.clone() })?;
        let replay = ReplayBuffer::new(t.replay.clone())?;
        let limiter = Limiter { ratio: t.samples_per_insert, warmup: t.warmup, batch: t.sac.batch, sampled: 0 };
        let mut saved = Saved::default();
        let ckpt = out.join("checkpoints");
        if !fresh {
            if let Some(ck) =
                checkpoint::load_latest(&ckpt).with_context(|| format!("resuming from {}", ckpt.display()))?
            {
                anyhow::ensure!(
                    ck.sac.cfg.net == t.sac.net,
                    "{}: checkpoint network {:?} differs from the configured {:?}",
                    ck.dir.display(),
                    ck.sac.cfg.net,
                    t.sac.net
                );
                saved = serde_json::from_value(ck.trainer.get("learner").cloned().unwrap_or_default())
                    .with_context(|| format!("{}: learner state", ck.dir.display()))?;
                tracing::info!("resumed from {} at update {}", ck.dir.display(), ck.sac.updates);
                // What was written after this checkpoint belongs to updates that are lost: the
                // curves go on from the checkpoint, not from where the kill left them. A loss row
                // at the checkpoint's update is in it; an episode that ended at that update may
                // have ended after it was written (its frames are not counted in it), so returns
                // keep only what ended before.
                let u = ck.sac.updates;
                for (file, column, last) in
                    [("returns.csv", "updates", u.saturating_sub(1)), ("losses.csv", "update", u)]
                {
                    let path = out.join(file);
                    let dropped = trim_curve(&path, column, last)?;
                    if dropped > 0 {
                        tracing::info!("{}: {dropped} row(s) past update {} dropped", path.display(), ck.sac.updates);
                    }
                }
                sac = ck.sac;
                sac.attach_prior(t.sac.prior.clone(), false)?;
                // The replay is not in the checkpoint: it fills again from a fresh warm-up, and
                // the limiter (from the configuration) counts samples from zero.
            }
        }
        let rng = ChaCha8Rng::seed_from_u64(t.seed ^ 0x1ea2 ^ sac.updates);
        let run = signing::run_id_now();
        let signer = match &cfg.learner.signing_key {
            Some(k) => Some(
                Signer::read(k, &cfg.bus.prefix, run)
                    .with_context(|| format!("learner.signing_key {}", k.display()))?,
            ),
            None => {
                tracing::warn!(
                    "no learner.signing_key: weights go out unsigned (receivers that trust keys refuse them)"
                );
                None
            }
        };
        Ok(Learner {
            ingest: Ingest::new(replay, cfg.learner.max_lag),
            name: name.to_string(),
            out: out.to_path_buf(),
            sac,
            limiter,
            rng,
            inserted_before: saved.inserted_before,
            episodes_written: saved.episodes_before,
            losses: Vec::new(),
            returns_window: VecDeque::new(),
            published_version: 0,
            run,
            signer,
            cfg,
        })
    }

    pub fn version(&self) -> u64 {
        self.sac.updates
    }

    pub fn weights(&self) -> PolicyWeights {
        agent::policy_weights(&self.sac.cfg.net, &self.sac.actor, self.sac.updates)
    }

    /// The current actor as an encoded `Weights` message of this run, signed when the learner
    /// has a key.
    pub fn weights_message(&self) -> anyhow::Result<Vec<u8>> {
        let w = self.weights();
        let form = self.cfg.learner.weights_wire;
        Ok(match &self.signer {
            Some(s) => s.message_as(&w, form)?,
            None => signing::unsigned_message_as(&w, self.run, form)?,
        })
    }

    pub(crate) fn update(&mut self) -> anyhow::Result<UpdateStats> {
        let batch = self.ingest.replay.sample(self.sac.cfg.batch, &mut self.rng, self.sac.device)?;
        let s = self.sac.update(&batch)?;
        self.limiter.record_update();
        self.losses.push((self.sac.updates, s));
        Ok(s)
    }

    /// Writes a checkpoint, the curves first: a resumed run's curves then hold every update up
    /// to its checkpoint (written once a second otherwise, a kill would leave a gap).
    pub fn checkpoint(&mut self) -> anyhow::Result<PathBuf> {
        self.write_curves()?;
        let saved = Saved {
            inserted_before: self.inserted_before + self.ingest.replay.inserted(),
            episodes_before: self.episodes(),
        };
        let state = serde_json::json!({ "learner": saved, "config": self.cfg });
        Ok(checkpoint::save(&self.out.join("checkpoints"), &self.sac, self.sac.updates, &state, None)?)
    }

    /// Episodes finished, earlier runs included.
    pub fn episodes(&self) -> u64 {
        self.episodes_written + self.ingest.finished.len() as u64
    }

    /// returns.csv and losses.csv (appended across restarts; `expo train --launch` draws them).
    pub(crate) fn write_curves(&mut self) -> anyhow::Result<()> {
        // Frames count from the run's start, earlier runs of this learner included.
        let before = self.inserted_before;
        append_rows(
            &self.out.join("returns.csv"),
            self.ingest.finished.iter().map(|e| ReturnRow { inserted: before + e.inserted, ..ReturnRow::from(e) }),
        )?;
        append_rows(&self.out.join("losses.csv"), self.losses.iter().map(|(u, s)| LossRow::new(*u, s)))?;
        self.episodes_written += self.ingest.finished.len() as u64;
        self.ingest.finished.clear();
        self.losses.clear();
        Ok(())
    }
}

/// One row of the learner's returns.csv.
#[derive(Serialize)]
struct ReturnRow<'a> {
    actor: &'a str,
    episode: u64,
    inserted: u64,
    updates: u64,
    length: u64,
    #[serde(rename = "return")]
    ret: f64,
}

impl<'a> From<&'a EpisodeRecord> for ReturnRow<'a> {
    fn from(e: &'a EpisodeRecord) -> Self {
        ReturnRow {
            actor: &e.actor,
            episode: e.episode,
            inserted: e.inserted,
            updates: e.updates,
            length: e.length,
            ret: e.ret,
        }
    }
}

/// Drops the rows of a curve (a CSV file the learner appends to) whose `column` is past
/// `updates`, keeping the header and every other row as they were; returns how many went. A
/// file that is absent is left so; one whose header lacks `column` is an error naming it.
pub fn trim_curve(path: &Path, column: &str, updates: u64) -> anyhow::Result<usize> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Ok(0) };
    let at = header
        .split(',')
        .position(|h| h == column)
        .with_context(|| format!("{}: no `{column}` column in its header", path.display()))?;
    let fields = header.split(',').count();
    let rows: Vec<&str> = lines.collect();
    let (mut kept, mut dropped) = (format!("{header}\n"), 0);
    for (i, line) in rows.iter().enumerate() {
        // Rows are ours (numbers and actor names, no quoted commas). A kill mid-write leaves a
        // torn last line (no newline, or too few fields): it goes.
        let f: Vec<&str> = line.split(',').collect();
        if i + 1 == rows.len() && (!text.ends_with('\n') || f.len() != fields) {
            dropped += 1;
            continue;
        }
        anyhow::ensure!(
            f.len() == fields,
            "{}: line {}: {} fields, its header has {fields}",
            path.display(),
            i + 2,
            f.len()
        );
        let u: u64 = f[at].parse().with_context(|| format!("{}: line {}: `{column}`", path.display(), i + 2))?;
        if u <= updates {
            kept += line;
            kept.push('\n');
        } else {
            dropped += 1;
        }
    }
    if dropped > 0 {
        checkpoint::write_atomic(path, kept.as_bytes())?;
    }
    Ok(dropped)
}

/// Appends rows to a CSV file, with the header when the file is new.
fn append_rows<T: Serialize>(path: &Path, rows: impl Iterator<Item = T>) -> anyhow::Result<()> {
    let mut rows = rows.peekable();
    // The header goes with the first row (the csv writer derives it from the row type): a file
    // is only made once there is a row to write.
    if rows.peek().is_none() {
        return Ok(());
    }
    let fresh = !path.exists();
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let mut w = csv::WriterBuilder::new().has_headers(fresh).from_writer(f);
    for r in rows {
        w.serialize(r).with_context(|| format!("writing {}", path.display()))?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))
}

/// Runs the learner until its update budget is spent or `stop` is set; returns the learner.
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<Learner> {
    let cfg = args.bus.cluster()?;
    let bus = Bus::open(&cfg.bus)?;
    run_on(args, cfg, &bus, stop)
}

/// Runs the learner on `bus` (Zenoh, or a `MemoryHub` in tests) with the launch file `cfg`
/// (the arguments' overrides are applied here): take batches in under the samples-per-insert
/// limiter, update, broadcast, checkpoint, credit the actors, report.
pub fn run_on(args: Args, mut cfg: ClusterConfig, bus: &Bus, stop: Arc<AtomicBool>) -> anyhow::Result<Learner> {
    let name = args.bus.name_or("learner")?;
    if let Some(u) = args.updates {
        cfg.train.updates = u;
    }
    if let Some(k) = &args.signing_key {
        cfg.learner.signing_key = Some(k.clone());
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("launch.toml"), cfg.to_toml()).context("writing launch.toml")?;
    tch::set_num_threads(cfg.train.sac.threads as i32);
    let mut l = Learner::new(cfg.clone(), &name, &args.out, args.fresh)?;
    let (prefix, lcfg, budget) = (cfg.bus.prefix.clone(), cfg.learner.clone(), cfg.train.updates);
    let _alive = bus.alive(&prefix, &name)?;
    let inbox = links::Inbox::subscribe(bus, &prefix, lcfg.queue, &stop)?;
    let weights = links::Broadcast::open(bus, &prefix)?;
    if l.version() > 0 {
        // Resumed: actors carry on with the restored policy at once.
        weights.publish(&mut l)?;
    }
    let (mut credit, mut reporter) = (links::CreditOut::new(&prefix), links::Reporter::new(&prefix, &l));
    let mut ckpt_every = bus::Every::secs(lcfg.checkpoint_every_s);
    tracing::info!(
        "learner `{name}` up: prefix `{prefix}`, budget {budget} updates, device {:?}, version {}",
        l.sac.device,
        l.version()
    );
    while l.sac.updates < budget && !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        while l.limiter.can_insert(l.ingest.replay.inserted(), lcfg.insert_slack) {
            let Ok(b) = inbox.rx.try_recv() else { break };
            l.ingest.insert(&b, l.version(), l.sac.updates);
            (busy, credit.dirty) = (true, true);
        }
        if l.limiter.can_update(l.ingest.replay.inserted()) && !l.ingest.replay.is_empty() {
            reporter.last_stats = Some(l.update()?);
            busy = true;
            if l.sac.updates.is_multiple_of(lcfg.publish_every) {
                weights.publish(&mut l)?;
            }
            if cfg.train.checkpoint_every > 0 && l.sac.updates.is_multiple_of(cfg.train.checkpoint_every) {
                l.checkpoint()?;
            }
        }
        if !busy && l.limiter.can_insert(l.ingest.replay.inserted(), lcfg.insert_slack) {
            if let Ok(b) = inbox.rx.recv_timeout(IDLE_WAIT) {
                l.ingest.insert(&b, l.version(), l.sac.updates);
                credit.dirty = true;
            }
        }
        credit.maybe_send(bus, &l);
        reporter.maybe(bus, &mut l, &inbox)?;
        if ckpt_every.due().is_some() {
            l.checkpoint()?;
        }
    }
    // Budget spent or asked to stop: the final policy goes out, then to disk with a checkpoint.
    if l.sac.updates > l.published_version {
        weights.publish(&mut l)?;
    }
    let dir = l.checkpoint()?;
    let policy = args.out.join("policy.safetensors");
    l.weights().write(&policy)?;
    l.write_curves()?;
    tracing::info!("learner stopped at update {} ({}); policy {}", l.sac.updates, dir.display(), policy.display());
    drop(inbox);
    Ok(l)
}

#[cfg(test)]
mod tests {
    use super::trim_curve;

    fn file(name: &str, text: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("expo-trim-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("returns.csv");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_curve_keeps_its_rows_up_to_the_checkpoint_and_loses_a_torn_last_line() {
        let p = file(
            "keep",
            "actor,episode,updates,return\nactor-0,1,10,0.5\nactor-1,1,40,0.6\nactor-0,2,25,0.7\nactor-0,3,4",
        );
        // Rows at updates 40 (past the checkpoint at 30) and the torn one go; order is kept.
        assert_eq!(trim_curve(&p, "updates", 30).unwrap(), 2);
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "actor,episode,updates,return\nactor-0,1,10,0.5\nactor-0,2,25,0.7\n"
        );
        assert_eq!(trim_curve(&p, "updates", 30).unwrap(), 0, "nothing more to drop");
        assert_eq!(trim_curve(&p.with_file_name("absent.csv"), "updates", 1).unwrap(), 0);
    }

    #[test]
    fn a_curve_that_is_not_ours_is_an_error_naming_the_file_and_line() {
        let p = file("bad", "actor,episode,updates\nactor-0,1,ten\nactor-0,2,3\n");
        let e = format!("{:#}", trim_curve(&p, "updates", 5).unwrap_err());
        assert!(e.contains("returns.csv: line 2: `updates`"), "{e}");
        let e = format!("{:#}", trim_curve(&p, "update", 5).unwrap_err());
        assert!(e.contains("no `update` column"), "{e}");
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "actor,episode,updates\nactor-0,1,ten\nactor-0,2,3\n",
            "left as it was"
        );
    }
}
