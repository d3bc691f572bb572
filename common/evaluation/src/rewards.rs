//! `expo eval rewards`: how each reward ranks the runs the judge ranked. A reward worth training
//! on scores the runs ORB-SLAM3 tracks well above the runs it tracks badly; one that pays for
//! what the judge does not need (detections in glare, a mid-grey mean) teaches that instead.
//!
//! For every world of a judged table (`expo eval table`'s table.json), each controller of that
//! world is run again at the working size the agents train at (256x192: the reward as training
//! computes it, not the judge's frames; the controllers are deterministic, their exposures at
//! this size close to the judged ones) once per reward kind, and its mean reward per step is set
//! beside the judge's median run (translation RMSE, a failed run as `verdict::FAILURE_RMSE`).
//! Per world: Spearman's rho between the reward and minus the judge's score (1: the reward
//! orders the controllers as the judge does), and over the pairs of a run the judge kept and
//! one it rejected (failed), the fraction the reward orders the same way ("rejects": ties
//! count a half). Per row (a scene at a speed over its worlds): the mean rho, its range, and the
//! pooled fraction. Nothing random: the same tables give the same page.

use crate::eval::{controller, runs_over, TableJson, WORK_SIZE};
use crate::verdict::FAILURE_RMSE;
use crate::{ensure, Context, Result};
use clap::Args;
use imaging::sequence::SequenceData;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::eval::{evaluate, EvalConfig};
use sim::reward::RewardKind;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Args, Debug, Clone)]
pub struct RewardsArgs {
    /// A judged table (`expo eval table`'s OUT/table.json); repeatable.
    #[arg(long, required_unless_present = "measured")]
    pub table: Vec<PathBuf>,
    /// The folder holding the tables' worlds, by the name the table gives each
    /// (data/test-512x384 for scripts/paper_table.sh's).
    #[arg(long, default_value = "data/test-512x384")]
    pub data: PathBuf,
    /// Only these scenes (default: every scene of the tables with two worlds or more).
    #[arg(long, value_delimiter = ',')]
    pub scenes: Vec<String>,
    /// Only these controllers, by the table's names (default: every one).
    #[arg(long, value_delimiter = ',')]
    pub controllers: Vec<String>,
    /// The rewards measured (default: all).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub rewards: Vec<RewardKind>,
    /// Where the page (rewards.md) and the figures (rewards.json) go.
    #[arg(long)]
    pub out: PathBuf,
    /// The page again from a rewards.json made before (its measured runs; nothing is run, the
    /// tables are not read).
    #[arg(long, conflicts_with = "table")]
    pub measured: Option<PathBuf>,
}

/// One controller on one world: the judge's median and each reward's mean.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Measured {
    pub world: String,
    pub speed: usize,
    pub controller: String,
    pub judge_median: f64,
    pub judge_failed: bool,
    /// Mean reward per step, in the order of `RewardsPage::rewards`.
    pub rewards: Vec<f64>,
}

/// One row's agreement for one reward.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Agreement {
    pub scene: String,
    pub speed: usize,
    pub reward: String,
    /// Per world, Spearman's rho with the judge (`None` where either ranks all alike).
    pub rho: Vec<Option<f64>>,
    pub rho_mean: Option<f64>,
    /// Kept-vs-rejected pairs the reward orders as the judge does, and how many there were.
    pub rejects_agree: Option<f64>,
    pub rejects_pairs: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RewardsPage {
    pub rewards: Vec<String>,
    pub size: (usize, usize),
    pub measured: Vec<Measured>,
    /// Over every controller of a world.
    pub agreement: Vec<Agreement>,
    /// Over the held exposures (`fixed:<us>`) alone: how a reward orders exposures the judge
    /// tells apart by exposure only.
    #[serde(default)]
    pub held: Vec<Agreement>,
}

/// The fraction of (kept, rejected) pairs whose reward the kept one wins (ties a half).
pub fn rejects_agreement(reward: &[f64], failed: &[bool]) -> (f64, usize) {
    let (mut agree, mut n) = (0.0, 0usize);
    for (i, &fi) in failed.iter().enumerate() {
        for (j, &fj) in failed.iter().enumerate() {
            if !fi && fj {
                n += 1;
                agree += match reward[i].total_cmp(&reward[j]) {
                    std::cmp::Ordering::Greater => 1.0,
                    std::cmp::Ordering::Equal => 0.5,
                    std::cmp::Ordering::Less => 0.0,
                };
            }
        }
    }
    (agree, n)
}

fn load(dir: &Path) -> Result<Arc<SequenceData>> {
    Ok(Arc::new(SequenceData::load(dir, WORK_SIZE, None).with_context(|| format!("loading {}", dir.display()))?))
}

/// The mean reward per step of `spec` on the world `data` (named `world`) under each of `kinds`.
fn rewards_of(
    data: &Arc<SequenceData>,
    world: &str,
    spec: &str,
    speed: usize,
    kinds: &[RewardKind],
) -> Result<Vec<f64>> {
    kinds
        .iter()
        .map(|&kind| {
            let (mut c, side) = controller(spec, data)?;
            let cfg = EvalConfig { speed, reward: kind, vo: false, state_size: side, ..EvalConfig::default() };
            let run = evaluate(data, c.as_mut(), &cfg)
                .with_context(|| format!("{spec} on {world} with the {} reward", kind.name()))?;
            Ok(run.summary.mean_reward)
        })
        .collect()
}

/// Measures every (world, controller) of the tables and the agreement per row.
pub fn measure(a: &RewardsArgs) -> Result<RewardsPage> {
    let kinds: Vec<RewardKind> = if a.rewards.is_empty() {
        vec![RewardKind::Stat, RewardKind::Feat, RewardKind::Pose, RewardKind::Track]
    } else {
        a.rewards.clone()
    };
    let mut jobs = Vec::new();
    let mut rows = Vec::new();
    for path in &a.table {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let t: TableJson =
            serde_json::from_str(&text).with_context(|| format!("{}: not a table.json", path.display()))?;
        for row in &t.worlds {
            if !a.scenes.is_empty() && !a.scenes.contains(&row.scene) {
                continue;
            }
            let names: Vec<String> = row
                .cells
                .iter()
                .map(|c| c.controller.clone())
                .filter(|c| a.controllers.is_empty() || a.controllers.contains(c))
                .collect();
            ensure!(
                names.len() >= 3,
                "{}: row {} x{} has {} of the controllers asked for; a ranking needs 3",
                path.display(),
                row.scene,
                row.speed,
                names.len()
            );
            for (w, world) in row.worlds.iter().enumerate() {
                for name in &names {
                    let m = runs_over(&t.cells, &row.worlds, row.speed, name).world_median(w);
                    jobs.push((world.clone(), row.speed, name.clone(), m));
                }
            }
            rows.push((row.scene.clone(), row.speed, row.worlds.clone()));
        }
    }
    ensure!(!rows.is_empty(), "no row of the tables has the scenes asked for ({:?})", a.scenes);
    // Each world loaded once, whichever controllers run on it.
    let mut names: Vec<&String> = jobs.iter().map(|j| &j.0).collect();
    names.sort();
    names.dedup();
    let worlds: std::collections::HashMap<&String, Arc<SequenceData>> =
        names.par_iter().map(|w| Ok((*w, load(&a.data.join(w))?))).collect::<Result<_>>()?;
    let bar = crate::ui::progress(jobs.len(), "rewards");
    let measured: Vec<Measured> = jobs
        .par_iter()
        .map(|(world, speed, name, m)| {
            let rewards = rewards_of(&worlds[world], world, name, *speed, &kinds)?;
            bar.inc(1);
            Ok(Measured {
                world: world.clone(),
                speed: *speed,
                controller: name.clone(),
                judge_median: *m,
                judge_failed: *m >= FAILURE_RMSE,
                rewards,
            })
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    Ok(assemble(kinds.iter().map(|k| k.name().to_string()).collect(), measured, &rows))
}

/// The page of `measured` runs over `rows` (scene, speed, worlds).
fn assemble(rewards: Vec<String>, measured: Vec<Measured>, rows: &[(String, usize, Vec<String>)]) -> RewardsPage {
    let agreement = agree(&measured, rows, &rewards, &|_| true);
    let held = agree(&measured, rows, &rewards, &|m| m.controller.starts_with("fixed:"));
    RewardsPage { rewards, size: WORK_SIZE, measured, agreement, held }
}

/// The page again from a rewards.json's measured runs: rows by scene (`<scene>-s<seed>`
/// worlds) and speed, in the order the runs were measured.
pub fn remake(json: &Path) -> Result<RewardsPage> {
    let text = std::fs::read_to_string(json).with_context(|| format!("reading {}", json.display()))?;
    let old: RewardsPage =
        serde_json::from_str(&text).with_context(|| format!("{}: not a rewards.json", json.display()))?;
    let mut rows: Vec<(String, usize, Vec<String>)> = Vec::new();
    for m in &old.measured {
        ensure!(
            m.rewards.len() == old.rewards.len(),
            "{}: {} on {} has {} rewards for {} kinds",
            json.display(),
            m.controller,
            m.world,
            m.rewards.len(),
            old.rewards.len()
        );
        let scene = crate::eval::world_of(&m.world).unwrap_or(&m.world).to_string();
        match rows.iter_mut().find(|r| r.0 == scene && r.1 == m.speed) {
            Some(r) if !r.2.contains(&m.world) => r.2.push(m.world.clone()),
            Some(_) => {}
            None => rows.push((scene, m.speed, vec![m.world.clone()])),
        }
    }
    Ok(assemble(old.rewards, old.measured, &rows))
}

/// Per row and reward, the agreement over the runs `keep` chooses (a world with fewer than 3
/// such runs has no rho).
fn agree(
    measured: &[Measured],
    rows: &[(String, usize, Vec<String>)],
    rewards: &[String],
    keep: &dyn Fn(&Measured) -> bool,
) -> Vec<Agreement> {
    let mut agreement = Vec::new();
    for (scene, speed, worlds) in rows {
        for (k, name) in rewards.iter().enumerate() {
            let (mut rho, mut agree, mut pairs) = (Vec::new(), 0.0, 0);
            for world in worlds {
                let here: Vec<&Measured> =
                    measured.iter().filter(|m| &m.world == world && m.speed == *speed && keep(m)).collect();
                let reward: Vec<f64> = here.iter().map(|m| m.rewards[k]).collect();
                let judge: Vec<f64> = here.iter().map(|m| -m.judge_median).collect();
                rho.push(if here.len() >= 3 { crate::eval::spearman(&reward, &judge) } else { None });
                let failed: Vec<bool> = here.iter().map(|m| m.judge_failed).collect();
                let (a, n) = rejects_agreement(&reward, &failed);
                agree += a;
                pairs += n;
            }
            let known: Vec<f64> = rho.iter().flatten().copied().collect();
            agreement.push(Agreement {
                scene: scene.clone(),
                speed: *speed,
                reward: name.clone(),
                rho_mean: (!known.is_empty()).then(|| known.iter().sum::<f64>() / known.len() as f64),
                rho,
                rejects_agree: (pairs > 0).then(|| agree / pairs as f64),
                rejects_pairs: pairs,
            });
        }
    }
    agreement
}

/// The page: per row and reward, rho's mean and range over worlds, and the rejects' agreement.
pub fn page(p: &RewardsPage) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "How each reward ranks what the judge ranked ({} controllers' runs again at {}x{}, the agents' training size).\n\
         rho: Spearman between the reward's mean per step and minus the judge's median RMSE, per world, mean [lowest, highest];\n\
         rejects: of the pairs (a run ORB-SLAM3 kept, one it failed) in a world, the share the reward orders the same way (pairs).\n",
        p.measured.iter().map(|m| &m.controller).collect::<std::collections::BTreeSet<_>>().len(),
        p.size.0,
        p.size.1
    );
    table(&mut s, &p.rewards, &p.agreement);
    if p.held.iter().any(|a| a.rho_mean.is_some()) {
        let _ = writeln!(s, "\nThe held exposures alone (`fixed:<us>`, three or more in a world):\n");
        table(&mut s, &p.rewards, &p.held);
    }
    s
}

fn table(s: &mut String, rewards: &[String], agreement: &[Agreement]) {
    let _ = writeln!(s, "| row | {} |", rewards.join(" | "));
    let _ = writeln!(s, "|---|{}", "---|".repeat(rewards.len()));
    let mut seen = Vec::new();
    for a in agreement {
        if seen.contains(&(&a.scene, a.speed)) {
            continue;
        }
        seen.push((&a.scene, a.speed));
        let mut line = format!("| {} x{} |", a.scene, a.speed);
        for b in agreement.iter().filter(|b| b.scene == a.scene && b.speed == a.speed) {
            let known: Vec<f64> = b.rho.iter().flatten().copied().collect();
            let rho = match b.rho_mean {
                Some(m) => format!(
                    "rho {m:+.2} [{:+.2}, {:+.2}]",
                    known.iter().copied().fold(f64::INFINITY, f64::min),
                    known.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                ),
                None => "rho -".into(),
            };
            let rej = match b.rejects_agree {
                Some(f) => format!("rejects {:.0}% ({})", 100.0 * f, b.rejects_pairs),
                None => "rejects - (none failed)".into(),
            };
            let _ = write!(line, " {rho}, {rej} |");
        }
        let _ = writeln!(s, "{line}");
    }
}

/// `expo eval rewards`: measures, writes OUT/rewards.md and OUT/rewards.json, prints the page.
pub fn run(a: &RewardsArgs) -> Result<()> {
    let p = match &a.measured {
        Some(json) => remake(json)?,
        None => measure(a)?,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let md = page(&p);
    std::fs::write(a.out.join("rewards.md"), &md).context("writing rewards.md")?;
    std::fs::write(a.out.join("rewards.json"), serde_json::to_string_pretty(&p)?).context("writing rewards.json")?;
    print!("{md}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_count_only_kept_against_failed_pairs() {
        // Runs 0 and 1 kept, 2 failed: pairs (0,2) and (1,2).
        assert_eq!(rejects_agreement(&[3.0, 1.0, 2.0], &[false, false, true]), (1.0, 2));
        assert_eq!(rejects_agreement(&[2.0, 2.0, 2.0], &[false, false, true]), (1.0, 2), "ties a half each");
        assert_eq!(rejects_agreement(&[1.0, 2.0], &[false, false]), (0.0, 0), "nothing failed, nothing to order");
    }
}
