//! What the learner does with a decoded transition batch: per actor and episode a replay
//! cursor, so each step's frame links to its predecessor; steps without their episode's start
//! (orphans) and steps acted by a policy more than `max_lag` versions old are counted and
//! skipped (the latter still link the episode); finished episodes are recorded. Plain code on
//! plain data, shared by the learner node and `expo bench`.

use crate::replay::{Cursor, ReplayBuffer};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use wire::TransitionBatch;

/// Episodes in flight per actor beyond which the least recently seen half is forgotten.
const MAX_OPEN_EPISODES: usize = 256;

/// One episode in flight from one actor.
struct EpisodeState {
    cursor: Cursor,
    next_step: u32,
    ret: f64,
    len: u64,
    seen: u64,
}

#[derive(Default)]
struct ActorStats {
    episodes: HashMap<u64, EpisodeState>,
    received: u64,
    lag_sum: u64,
    lag_n: u64,
    last_lag: f64,
}

/// A finished episode as the learner saw it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub actor: String,
    pub episode: u64,
    pub inserted: u64,
    pub updates: u64,
    pub length: u64,
    pub ret: f64,
}

/// Counters the learner reports (and the ingest benchmark reads).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Counters {
    pub batches: u64,
    pub transitions: u64,
    /// Steps of episodes the learner has no start for (begun before a restart, or after a
    /// gap the actor dropped), and steps that did not follow their predecessor.
    pub orphans: u64,
    /// Transitions older than `max_lag` versions (their frames still link the episode).
    pub dropped_lag: u64,
}

/// Replay, per-actor episode cursors and counters: what happens to a decoded batch.
pub struct Ingest {
    pub replay: ReplayBuffer,
    actors: HashMap<String, ActorStats>,
    pub counters: Counters,
    pub max_lag: u64,
    pub finished: Vec<EpisodeRecord>,
}

impl Ingest {
    pub fn new(replay: ReplayBuffer, max_lag: u64) -> Self {
        Ingest { replay, actors: HashMap::new(), counters: Counters::default(), max_lag, finished: Vec::new() }
    }

    /// Inserts one batch; `version` is the learner's current policy version (for lag).
    pub fn insert(&mut self, b: &TransitionBatch, version: u64, updates: u64) {
        if b.side as usize != self.replay.config().side {
            self.counters.orphans += b.steps.len() as u64;
            tracing::warn!("{}: frames of side {} (the replay holds {})", b.actor, b.side, self.replay.config().side);
            return;
        }
        self.counters.batches += 1;
        let a = self.actors.entry(b.actor.clone()).or_default();
        for st in &b.steps {
            a.received += 1;
            let stamp = self.counters.transitions + self.counters.orphans;
            if st.step == 0 {
                match self.replay.start_episode_u8(&st.frame) {
                    Ok(cursor) => {
                        a.episodes
                            .insert(st.episode, EpisodeState { cursor, next_step: 1, ret: 0.0, len: 0, seen: stamp });
                    }
                    Err(e) => tracing::warn!("{}: episode {}: {e}", b.actor, st.episode),
                }
                continue;
            }
            let lag = version.saturating_sub(st.policy_version);
            let Some(ep) = a.episodes.get_mut(&st.episode) else {
                self.counters.orphans += 1;
                continue;
            };
            if st.step != ep.next_step {
                self.counters.orphans += 1;
                a.episodes.remove(&st.episode);
                continue;
            }
            ep.seen = stamp;
            ep.next_step += 1;
            let res = if self.max_lag > 0 && st.policy_version > 0 && lag > self.max_lag {
                self.counters.dropped_lag += 1;
                self.replay.skip_u8(&mut ep.cursor, &st.frame)
            } else {
                // Random warm-up actions (version 0) have no lag to speak of.
                if st.policy_version > 0 {
                    a.lag_sum += lag;
                    a.lag_n += 1;
                }
                self.counters.transitions += 1;
                ep.ret += st.reward as f64;
                ep.len += 1;
                self.replay.push_u8(&mut ep.cursor, &st.frame, st.action, st.reward, st.done)
            };
            if let Err(e) = res {
                // The episode's frames left the buffer (an actor idle for a very long time).
                tracing::warn!("{}: episode {}: {e}", b.actor, st.episode);
                a.episodes.remove(&st.episode);
                continue;
            }
            if st.done {
                let ep = a.episodes.remove(&st.episode).expect("present above");
                self.finished.push(EpisodeRecord {
                    actor: b.actor.clone(),
                    episode: st.episode,
                    inserted: self.replay.inserted(),
                    updates,
                    length: ep.len,
                    ret: ep.ret,
                });
            }
        }
        // Episodes an actor abandoned (it restarted, or dropped their end) are forgotten after
        // a while rather than kept forever.
        if a.episodes.len() > MAX_OPEN_EPISODES {
            let mut seen: Vec<u64> = a.episodes.values().map(|e| e.seen).collect();
            seen.sort_unstable();
            let cut = seen[seen.len() - MAX_OPEN_EPISODES / 2];
            a.episodes.retain(|_, e| e.seen >= cut);
        }
    }

    /// Steps received per actor (flow-control credit).
    pub fn received(&self) -> Vec<(String, u64)> {
        self.actors.iter().map(|(n, a)| (n.clone(), a.received)).collect()
    }

    /// Per actor: mean policy lag since the last call, and steps received in all.
    pub fn take_lags(&mut self) -> BTreeMap<String, (f64, u64)> {
        let mut out = BTreeMap::new();
        for (name, a) in &mut self.actors {
            if a.lag_n > 0 {
                a.last_lag = a.lag_sum as f64 / a.lag_n as f64;
            }
            a.lag_sum = 0;
            a.lag_n = 0;
            out.insert(name.clone(), (a.last_lag, a.received));
        }
        out
    }
}
