//! What `expo monitor --serve` exports, by Prometheus's conventions: every figure a node
//! publishes has one row in [`FIGURES`] (its type, base unit and a help line), counts are
//! counters (`_total`), times are seconds, and rates are left to PromQL (`rate(...)`): the
//! nodes' `_per_s` figures, which the live table shows, are not exported.
//!
//! The page is OpenMetrics (prometheus-client's encoder) for a scraper that asks for it, as
//! Prometheus does, and the Prometheus text format (0.0.4) otherwise: what `promtool check
//! metrics` and `curl` read.

use crate::snapshot::Snapshot;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::{Registry, Unit};
use std::collections::BTreeMap;
use std::sync::atomic::AtomicU64;

/// A figure's Prometheus type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Type {
    /// A count that only grows while the node runs.
    Counter,
    /// A value that goes up and down.
    Gauge,
}

/// The base unit of a figure, where it has one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BaseUnit {
    Seconds,
    Bytes,
}

/// How one figure of a node's metrics is exported.
#[derive(Clone, Copy, Debug)]
pub struct Figure {
    /// The key in the node's metrics (`blocked_s`; `lag` for the per-actor `lag.<actor>`).
    pub key: &'static str,
    /// The exported family without unit or `_total` (`expo_blocked`).
    pub name: &'static str,
    pub kind: Type,
    pub unit: Option<BaseUnit>,
    /// Multiplies the node's figure into the base unit (milliseconds to seconds: 1e-3).
    pub scale: f64,
    pub help: &'static str,
}

const fn count(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Counter, unit: None, scale: 1.0, help }
}
const fn gauge(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Gauge, unit: None, scale: 1.0, help }
}
const fn bytes(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Gauge, unit: Some(BaseUnit::Bytes), scale: 1.0, help }
}
const fn seconds(key: &'static str, name: &'static str, kind: Type, scale: f64, help: &'static str) -> Figure {
    Figure { key, name, kind, unit: Some(BaseUnit::Seconds), scale, help }
}

/// The nodes' figures left out of the page: rates, which PromQL derives from the counters.
pub const RATES: [&str; 4] = ["steps_per_s", "updates_per_s", "frames_per_s", "fps"];

/// Every figure the actor, learner, camera node and dataset store publish (`ActorMetrics`,
/// `LearnerMetrics`, `CameraMetrics`, `StoreMetrics`; `tests/distributed.rs` checks that none
/// is missing), but `RATES`.
pub const FIGURES: &[Figure] = &[
    // Any node.
    gauge(
        "policy_version",
        "expo_policy_version",
        "Version of the policy the node runs (its run in expo_policy_run_id)",
    ),
    count("bad_messages", "expo_bad_messages", "Messages that did not decode or came on the wrong key"),
    count(
        "weights_rejected",
        "expo_weights_rejected",
        "Weights messages refused: unsigned, untrusted, stale or invalid",
    ),
    gauge("mean_return", "expo_mean_return", "Mean return of the last episodes"),
    seconds("uptime_s", "expo_uptime", Type::Gauge, 1.0, "Time since the node started"),
    // The actor.
    count("steps", "expo_steps", "Environment steps the actor made"),
    count(
        "episodes",
        "expo_episodes",
        "Episodes finished: an actor's own; the learner's, every actor's it received, earlier runs included",
    ),
    count("dropped", "expo_dropped_transitions", "Transitions the actor dropped from a full outbox (drop-oldest)"),
    seconds(
        "blocked_s",
        "expo_blocked",
        Type::Counter,
        1.0,
        "Time the actor waited for credit or for room in its outbox",
    ),
    gauge("outbox", "expo_outbox_batches", "Batches waiting in the actor's outbox"),
    count("sent", "expo_sent_transitions", "Transitions the actor put on the bus"),
    gauge("new_sequences", "expo_new_sequences", "Sequences the actor took in from the dataset store while running"),
    count(
        "new_sequences_failed",
        "expo_new_sequences_failed",
        "Sequences from the dataset store the actor could not use",
    ),
    Figure {
        key: "new_fetched_bytes",
        name: "expo_new_fetched",
        kind: Type::Counter,
        unit: Some(BaseUnit::Bytes),
        scale: 1.0,
        help: "Bytes of new sequences the actor fetched from the dataset store",
    },
    seconds(
        "new_newest_collected_unix_ms",
        "expo_new_newest_collected_timestamp",
        Type::Gauge,
        1e-3,
        "When the newest sequence the actor took in was collected, since the Unix epoch",
    ),
    gauge(
        "new_data_share",
        "expo_new_data_share_ratio",
        "Share of the actor's episodes on new sequences since the first came",
    ),
    count(
        "new_rogue_entries",
        "expo_new_rogue_entries",
        "Dataset entries the actor ignored: not signed by the store it trusts",
    ),
    count(
        "new_rogue_files",
        "expo_new_rogue_files",
        "Fetched file replies the actor ignored: not the bytes the store's manifest names",
    ),
    // The learner.
    count("updates", "expo_updates", "SAC updates the learner made"),
    count(
        "inserted",
        "expo_inserted_transitions",
        "Transitions inserted into the replay, earlier runs of the learner included",
    ),
    gauge("replay_len", "expo_replay_transitions", "Transitions held in the replay"),
    gauge("replay_fill", "expo_replay_fill_ratio", "The replay's fill, 0 to 1"),
    gauge("version", "expo_published_version", "The newest policy version the learner broadcast"),
    count("orphans", "expo_orphan_steps", "Steps taken in whose episode start never came"),
    count("dropped_lag", "expo_stale_steps_dropped", "Steps dropped for a policy lag over the learner's limit"),
    gauge("queue", "expo_queue_batches", "Batches waiting in the learner's queue"),
    gauge("budget_updates", "expo_update_budget", "The update count the learner stops at"),
    gauge("samples_per_insert", "expo_samples_per_insert", "Samples drawn per inserted transition, as achieved"),
    gauge("run", "expo_run_id", "The learner run's id: its start, microseconds since the Unix epoch"),
    gauge("critic_loss", "expo_critic_loss", "The critic's loss at the last update"),
    gauge("alpha", "expo_entropy_alpha", "SAC's entropy temperature at the last update"),
    gauge("lag", "expo_policy_lag_versions", "Mean policy lag of an actor's steps since the last report, versions"),
    count("received", "expo_received_steps", "Steps taken in from an actor (the flow-control credit)"),
    // The camera node.
    count("frames", "expo_frames", "Frames the camera node controlled"),
    count("skipped", "expo_skipped_frames", "Frames that came while a step ran (the loop takes the newest)"),
    count("incomplete", "expo_incomplete_frames", "Frames that never became complete (packets lost past the resends)"),
    gauge(
        "command_latency_frames",
        "expo_command_latency_frames",
        "Frames from an exposure command to the first frame taken with it",
    ),
    count("published", "expo_published_frames", "Frames put on the image key"),
    count(
        "publish_failures",
        "expo_publish_failures",
        "Network publishes of the camera node (frames, ROS 2, telemetry, preview, metrics) that failed",
    ),
    count(
        "frames_unrecorded",
        "expo_unrecorded_frames",
        "Frames a recording missed after a failed write stopped it (the run ends with an error)",
    ),
    count(
        "weights_unsigned",
        "expo_weights_unsigned",
        "Weights refused for want of a signature while keys are trusted",
    ),
    count("weights_untrusted", "expo_weights_untrusted", "Weights refused: signed by no trusted key"),
    count("weights_stale", "expo_weights_stale", "Weights refused: not newer than the running ones"),
    count("weights_invalid", "expo_weights_invalid", "Weights refused: malformed, or of another architecture"),
    count("weights_pulls", "expo_weights_pulls", "Weights pulled whole a piece at a time (--weights-pull)"),
    count("weights_pull_failed", "expo_weights_pull_failures", "Weights pulls that failed (tried again)"),
    seconds("weights_pull_s", "expo_weights_last_pull", Type::Gauge, 1.0, "Duration of the last whole weights pull"),
    Figure {
        key: "weights_pull_bytes",
        name: "expo_weights_last_pull",
        kind: Type::Gauge,
        unit: Some(BaseUnit::Bytes),
        scale: 1.0,
        help: "Size of the last whole weights pull",
    },
    gauge("policy_run", "expo_policy_run_id", "The learner run of the running weights (0: none from the topic yet)"),
    seconds(
        "latency_ms",
        "expo_frame_handling",
        Type::Gauge,
        1e-3,
        "The last frame's time from arrival to its exposure command sent",
    ),
    gauge("mean_intensity", "expo_mean_intensity", "The last frame's mean intensity, 0 to 1"),
    seconds("exposure_us", "expo_exposure", Type::Gauge, 1e-6, "The exposure time commanded"),
    gauge("gain_db", "expo_gain_decibels", "The analog gain commanded"),
    count("reconnects", "expo_reconnects", "Times the camera was opened again after it was lost"),
    count("outages", "expo_outages", "Times the camera stopped sending frames"),
    seconds(
        "exposure_readback_us",
        "expo_exposure_readback",
        Type::Gauge,
        1e-6,
        "The exposure time the camera reports it runs",
    ),
    gauge("gain_readback_db", "expo_gain_readback_decibels", "The analog gain the camera reports it runs"),
    gauge(
        "on_target_share",
        "expo_on_target_ratio",
        "Share of controlled frames since the last report within 0.2 of mid-grey",
    ),
    // The camera node's data collection (--collect, --spool, --robot-key).
    count("collect_bursts", "expo_collect_bursts", "Bursts of brackets begun for the learner"),
    count("collect_bursts_written", "expo_collect_bursts_written", "Bursts written whole into the spool"),
    count("collect_bursts_abandoned", "expo_collect_bursts_abandoned", "Bursts given up (the camera, the disk)"),
    count("collect_frames", "expo_collect_frames", "Frames taken for collection: off the controller's target"),
    count("collect_brackets", "expo_collect_brackets", "Brackets kept for collection"),
    gauge(
        "collect_frames_per_burst",
        "expo_collect_frames_per_burst",
        "Frames off target per burst kept whole, its command-latency tail included",
    ),
    bytes("collect_bytes_per_bracket", "expo_collect_bracket", "PNG bytes per collected bracket"),
    gauge("collect_png_ratio", "expo_collect_png_ratio", "PNG bytes over the raw 16-bit frames' bytes"),
    bytes("spool_bytes", "expo_spool", "Bytes in the robot's spool of collected sequences"),
    count("spool_dropped", "expo_spool_dropped_sequences", "Sequences dropped from the full spool, oldest first"),
    count("upload_sequences", "expo_upload_sequences", "Sequences the dataset store took from this robot"),
    count("upload_chunks", "expo_upload_chunks", "Chunks the robot sent"),
    Figure {
        key: "upload_bytes",
        name: "expo_upload",
        kind: Type::Counter,
        unit: Some(BaseUnit::Bytes),
        scale: 1.0,
        help: "Bytes of chunks the robot sent",
    },
    count(
        "upload_chunks_refused",
        "expo_upload_chunks_refused",
        "Chunks the store refused for their digest (sent again)",
    ),
    count("upload_link_failures", "expo_upload_link_failures", "Upload attempts lost on the link (resumed)"),
    count("upload_refused", "expo_upload_refused_sequences", "Sequences the store refused for good"),
    gauge("upload_active", "expo_upload_active", "1 while an upload is under way"),
    count(
        "upload_rogue_answers",
        "expo_upload_rogue_answers",
        "Answers to the robot's uploads not signed by its store for that request (ignored)",
    ),
    count(
        "upload_dropped_mid_upload",
        "expo_upload_dropped_mid_upload",
        "Sequences the spool dropped while they were uploaded",
    ),
    // The dataset store (expo dataset serve).
    gauge("dataset_sequences", "expo_dataset_sequences", "Sequences the dataset store holds"),
    bytes("dataset_bytes", "expo_dataset", "Bytes of the sequences the dataset store holds"),
    gauge("dataset_brackets", "expo_dataset_brackets", "Brackets in the dataset store's sequences"),
    seconds(
        "dataset_newest_stored_unix_ms",
        "expo_dataset_newest_stored_timestamp",
        Type::Gauge,
        1e-3,
        "When the newest sequence arrived, since the Unix epoch",
    ),
    seconds(
        "dataset_newest_collected_unix_ms",
        "expo_dataset_newest_collected_timestamp",
        Type::Gauge,
        1e-3,
        "When the newest sequence was collected, since the Unix epoch",
    ),
    count("store_offers", "expo_store_offers", "Upload offers the store was sent"),
    count(
        "store_offers_refused",
        "expo_store_offers_refused",
        "Offers refused: untrusted robot, bad signature, expired, replayed, too large",
    ),
    count("store_offers_expired", "expo_store_offers_expired", "Offers forgotten past their expiry"),
    count(
        "store_offers_evicted",
        "expo_store_offers_evicted",
        "A robot's oldest offers forgotten for its newest (count or staging quota)",
    ),
    count(
        "store_chunks_collected",
        "expo_store_chunks_collected",
        "Staged chunks removed once no open offer named them",
    ),
    count(
        "store_commit_faults",
        "expo_store_commit_faults",
        "Commits that failed on the store's side (I/O, a full disk); the robot keeps its copy",
    ),
    count(
        "store_requests_malformed",
        "expo_store_requests_malformed",
        "Upload requests that did not decode (unanswered)",
    ),
    gauge("store_open_offers", "expo_store_open_offers", "Offers whose chunks are still coming"),
    count("store_chunks_stored", "expo_store_chunks_stored", "Chunks the store kept"),
    count(
        "store_chunks_refused",
        "expo_store_chunks_refused",
        "Chunks refused: their bytes do not hash to their address",
    ),
    count("store_duplicate_chunks", "expo_store_duplicate_chunks", "Chunks sent although the store held them"),
    count(
        "store_sequences_refused",
        "expo_store_sequences_refused",
        "Sequences whose files failed the dataset's checks",
    ),
    gauge("store_robots", "expo_store_robots", "Robots whose keys the store trusts"),
];

impl Figure {
    /// The family's name with its unit (`expo_blocked_seconds`), as OpenMetrics names it.
    pub fn family(&self) -> String {
        match self.unit {
            Some(BaseUnit::Seconds) => format!("{}_seconds", self.name),
            Some(BaseUnit::Bytes) => format!("{}_bytes", self.name),
            None => self.name.to_string(),
        }
    }

    /// The sample's name (a counter's ends in `_total`).
    pub fn sample(&self) -> String {
        match self.kind {
            Type::Counter => format!("{}_total", self.family()),
            Type::Gauge => self.family(),
        }
    }
}

/// The row describing a node's metrics key (`lag.actor-0` is `lag` with peer `actor-0`), or
/// `None` for a rate or a key no row describes.
pub fn describe(key: &str) -> Option<(&'static Figure, Option<&str>)> {
    row(key).map(|(i, peer)| (&FIGURES[i], peer))
}

/// `describe`'s row, as its index in `FIGURES`.
fn row(key: &str) -> Option<(usize, Option<&str>)> {
    let (base, peer) = match key.split_once('.') {
        Some((b, p)) => (b, Some(p)),
        None => (key, None),
    };
    FIGURES.iter().position(|f| f.key == base).map(|i| (i, peer))
}

type Labels = Vec<(String, String)>;
type Series = Vec<(Labels, f64)>;

/// The snapshot's series, by figure: `expo_up` first, then every described figure.
fn series(s: &Snapshot) -> (Series, BTreeMap<usize, Series>) {
    let mut up = Vec::new();
    let mut by: BTreeMap<usize, Series> = BTreeMap::new();
    for n in &s.nodes {
        let labels = vec![("node".to_string(), n.name.clone()), ("role".to_string(), n.role.clone())];
        up.push((labels.clone(), if n.alive { 1.0 } else { 0.0 }));
        for (k, v) in &n.values {
            let Some((i, peer)) = row(k) else { continue };
            let mut l = labels.clone();
            if let Some(p) = peer {
                l.push(("peer".to_string(), p.to_string()));
            }
            by.entry(i).or_default().push((l, v * FIGURES[i].scale));
        }
    }
    (up, by)
}

const UP_HELP: &str = "1 while the node's liveliness token is seen";

/// OpenMetrics text (prometheus-client's encoder), ending `# EOF`.
pub fn openmetrics(s: &Snapshot) -> anyhow::Result<String> {
    let mut reg = Registry::default();
    let (up, by) = series(s);
    let fam: Family<Labels, Gauge<f64, AtomicU64>> = Family::default();
    for (l, v) in &up {
        fam.get_or_create(l).set(*v);
    }
    reg.register("expo_up", UP_HELP, fam);
    for (i, samples) in by {
        let f = &FIGURES[i];
        match f.kind {
            Type::Counter => {
                let c: Family<Labels, Counter<f64, AtomicU64>> = Family::default();
                for (l, v) in &samples {
                    c.get_or_create(l).inc_by(v.max(0.0));
                }
                register(&mut reg, f, c);
            }
            Type::Gauge => {
                let g: Family<Labels, Gauge<f64, AtomicU64>> = Family::default();
                for (l, v) in &samples {
                    g.get_or_create(l).set(*v);
                }
                register(&mut reg, f, g);
            }
        }
    }
    let mut out = String::new();
    prometheus_client::encoding::text::encode(&mut out, &reg).map_err(|e| anyhow::anyhow!("OpenMetrics: {e}"))?;
    Ok(out)
}

/// Registers `metric` as `f`'s family, with its unit where it has one.
fn register(reg: &mut Registry, f: &Figure, metric: impl prometheus_client::registry::Metric) {
    match f.unit {
        Some(BaseUnit::Seconds) => reg.register_with_unit(f.name, f.help, Unit::Seconds, metric),
        Some(BaseUnit::Bytes) => reg.register_with_unit(f.name, f.help, Unit::Bytes, metric),
        None => reg.register(f.name, f.help, metric),
    }
}

/// A label value escaped for the text formats (backslash, quote, newline).
fn escape(v: &str) -> String {
    v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// The Prometheus text format 0.0.4: `# HELP` and `# TYPE` per family, a counter's family
/// named by its `_total` sample.
pub fn text(s: &Snapshot) -> String {
    let (up, by) = series(s);
    let mut out = String::new();
    let mut family = |name: &str, kind: &str, help: &str, samples: &[(Labels, f64)]| {
        out.push_str(&format!("# HELP {name} {help}.\n# TYPE {name} {kind}\n"));
        for (l, v) in samples {
            let labels: Vec<String> = l.iter().map(|(k, v)| format!("{k}=\"{}\"", escape(v))).collect();
            out.push_str(&format!("{name}{{{}}} {v}\n", labels.join(",")));
        }
    };
    family("expo_up", "gauge", UP_HELP, &up);
    for (i, samples) in by {
        let f = &FIGURES[i];
        let kind = match f.kind {
            Type::Counter => "counter",
            Type::Gauge => "gauge",
        };
        family(&f.sample(), kind, f.help, &samples);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn families_follow_the_naming_conventions_and_are_told_apart() {
        let mut seen = std::collections::BTreeSet::new();
        for f in FIGURES {
            let s = f.sample();
            assert!(seen.insert(s.clone()), "two rows export {s}");
            assert!(s.starts_with("expo_") && s.chars().all(|c| c.is_ascii_lowercase() || c == '_'), "{s}");
            assert_eq!(f.kind == Type::Counter, s.ends_with("_total"), "{s}");
            for abbr in ["_s", "_ms", "_us", "_db", "_per_s"] {
                assert!(!f.family().ends_with(abbr), "{s}: an abbreviated unit");
            }
            assert!(f.help.len() > 10 && !f.help.contains("expo figure"), "{s}: a real help line");
        }
        for r in RATES {
            assert!(describe(r).is_none(), "{r} is a rate: PromQL's job");
        }
        assert_eq!(
            describe("lag.actor-0").map(|(f, p)| (f.name, p)),
            Some(("expo_policy_lag_versions", Some("actor-0")))
        );
    }
}
