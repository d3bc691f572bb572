//! What each node publishes as its metrics (`Metrics`, about once a second on
//! `<prefix>/metrics/<name>`), declared once: every field of `ActorMetrics`, `LearnerMetrics`,
//! `CameraMetrics` (with its `CollectFigures`) and `StoreMetrics` carries the figure it is
//! exported as (`[count("expo_steps", "help")]` before the field: its Prometheus family, type,
//! unit and help line), or says it is a rate PromQL derives (`[rate]`), a figure every node
//! shares (`[common]`, one row of [`COMMON`]), a struct of figures of its own (`[nested]`) or
//! keyed per peer (`[peers(..)]`, `lag.<actor>`). The monitor's page and the tests read
//! [`figures`]; a field cannot be added without saying how it is exported.
//!
//! The nodes fill these structs and `bus::metrics_message` turns them into `Metrics` (every
//! number field under its name), so a figure's key is its field's name.

use serde::Serialize;
use std::collections::BTreeMap;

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
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Figure {
    /// The key in the node's metrics: the field's name (`blocked_s`; `lag` for the per-actor
    /// `lag.<actor>`).
    pub key: &'static str,
    /// The exported family without unit or `_total` (`expo_blocked`).
    pub name: &'static str,
    pub kind: Type,
    pub unit: Option<BaseUnit>,
    /// Multiplies the node's figure into the base unit (milliseconds to seconds: 1e-3).
    pub scale: f64,
    pub help: &'static str,
}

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

/// A count (`_total`).
pub const fn count(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Counter, unit: None, scale: 1.0, help }
}
/// A value that goes up and down.
pub const fn gauge(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Gauge, unit: None, scale: 1.0, help }
}
/// A size in bytes, up and down.
pub const fn bytes(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Gauge, unit: Some(BaseUnit::Bytes), scale: 1.0, help }
}
/// Bytes counted (`_bytes_total`).
pub const fn counted_bytes(key: &'static str, name: &'static str, help: &'static str) -> Figure {
    Figure { key, name, kind: Type::Counter, unit: Some(BaseUnit::Bytes), scale: 1.0, help }
}
/// A time, `scale` from the node's unit to seconds.
pub const fn seconds(key: &'static str, name: &'static str, kind: Type, scale: f64, help: &'static str) -> Figure {
    Figure { key, name, kind, unit: Some(BaseUnit::Seconds), scale, help }
}

/// The figures more than one node publishes (`[common]` fields), one row each.
pub const COMMON: &[Figure] = &[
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
    count(
        "episodes",
        "expo_episodes",
        "Episodes finished: an actor's own; the learner's, every actor's it received, earlier runs included",
    ),
];

/// `COMMON`'s row for `key` (a `[common]` field without one is a mistake the tests catch).
pub fn common(key: &'static str) -> Figure {
    COMMON
        .iter()
        .find(|f| f.key == key)
        .copied()
        .unwrap_or_else(|| panic!("`{key}` is marked [common] but has no row in wire::metrics::COMMON"))
}

/// A metrics struct whose every field says how it is exported.
pub trait Figures {
    /// The figures of its fields (nested structs' included), in field order.
    fn figures() -> Vec<Figure>;
    /// The fields that are rates (left to PromQL, not exported).
    fn rates() -> Vec<&'static str>;
}

/// A metrics struct: the struct as written, each field's `[spec]` taken out into its
/// `Figures` impl (see the module's help).
macro_rules! figures {
    (
        $(#[$attr:meta])*
        pub struct $name:ident {
            $(
                $(#[$fattr:meta])*
                [$($spec:tt)*]
                pub $field:ident: $ty:ty,
            )*
        }
    ) => {
        $(#[$attr])*
        pub struct $name {
            $(
                $(#[$fattr])*
                pub $field: $ty,
            )*
        }
        impl Figures for $name {
            fn figures() -> Vec<Figure> {
                let mut v = Vec::new();
                $( figure!(v, $field, $ty, $($spec)*); )*
                v
            }
            #[allow(unused_mut)] // a struct without rates or nested figures
            fn rates() -> Vec<&'static str> {
                let mut v: Vec<&'static str> = Vec::new();
                $( rate!(v, $field, $ty, $($spec)*); )*
                v
            }
        }
    };
}

/// One field's figures, by its spec.
macro_rules! figure {
    ($v:ident, $field:ident, $ty:ty, rate) => {};
    ($v:ident, $field:ident, $ty:ty, common) => {
        $v.push(common(stringify!($field)))
    };
    ($v:ident, $field:ident, $ty:ty, nested) => {
        $v.extend(<$ty as Figures>::figures())
    };
    ($v:ident, $field:ident, $ty:ty, peers($($e:expr),+ $(,)?)) => {
        $v.extend([$($e),+])
    };
    ($v:ident, $field:ident, $ty:ty, $ctor:ident($($arg:expr),+ $(,)?)) => {
        $v.push($ctor(stringify!($field), $($arg),+))
    };
}

/// One field's rates, by its spec.
macro_rules! rate {
    ($v:ident, $field:ident, $ty:ty, rate) => {
        $v.push(stringify!($field))
    };
    ($v:ident, $field:ident, $ty:ty, nested) => {
        $v.extend(<$ty as Figures>::rates())
    };
    ($v:ident, $field:ident, $ty:ty, $($other:tt)*) => {};
}

/// Each node's metrics struct's figures and rates, in the order the page lists them.
fn by_struct() -> [(Vec<Figure>, Vec<&'static str>); 4] {
    fn of<T: Figures>() -> (Vec<Figure>, Vec<&'static str>) {
        (T::figures(), T::rates())
    }
    [of::<ActorMetrics>(), of::<LearnerMetrics>(), of::<CameraMetrics>(), of::<StoreMetrics>()]
}

/// Every figure any node publishes, one row a key (a key two structs share is `[common]`, or
/// the same figure: a test checks), in the order the structs declare them: the monitor's page.
pub fn figures() -> Vec<Figure> {
    let mut all: Vec<Figure> = Vec::new();
    for f in by_struct().into_iter().flat_map(|(f, _)| f) {
        if !all.iter().any(|g| g.key == f.key) {
            all.push(f);
        }
    }
    all
}

/// Every rate any node publishes (not exported: PromQL's `rate(...)` of the counters).
pub fn rates() -> Vec<&'static str> {
    let mut all: Vec<&'static str> = by_struct().into_iter().flat_map(|(_, r)| r).collect();
    all.sort_unstable();
    all.dedup();
    all
}

figures! {
/// The actor's metrics, about once a second on `<prefix>/metrics/<name>`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ActorMetrics {
    [count("expo_steps", "Environment steps the actor made")]
    pub steps: u64,
    [rate]
    pub steps_per_s: f64,
    [common]
    pub episodes: u64,
    /// The version of the weights the actor acts with; absent while it has none (random
    /// actions), so that no figure stands for both "none" and a policy of version 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    [common]
    pub policy_version: Option<u64>,
    /// Transitions dropped by `drop-oldest`.
    [count("expo_dropped_transitions", "Transitions the actor dropped from a full outbox (drop-oldest)")]
    pub dropped: u64,
    /// Seconds spent waiting for credit or for room in the outbox.
    [seconds("expo_blocked", Type::Counter, 1.0, "Time the actor waited for credit or for room in its outbox")]
    pub blocked_s: f64,
    /// Batches waiting in the outbox.
    [gauge("expo_outbox_batches", "Batches waiting in the actor's outbox")]
    pub outbox: usize,
    /// Transitions put on the bus.
    [count("expo_sent_transitions", "Transitions the actor put on the bus")]
    pub sent: u64,
    [common]
    pub weights_rejected: u64,
    /// Messages on the weights key that did not decode.
    [common]
    pub bad_messages: u64,
    /// Mean return of the last episodes (absent before the first ends).
    #[serde(skip_serializing_if = "Option::is_none")]
    [common]
    pub mean_return: Option<f64>,
    /// Sequences taken in from the dataset store while running, those that could not be
    /// (fetch or load failed), bytes fetched, and the newest one's collection time.
    [gauge("expo_new_sequences", "Sequences the actor took in from the dataset store while running")]
    pub new_sequences: u64,
    [count("expo_new_sequences_failed", "Sequences from the dataset store the actor could not use")]
    pub new_sequences_failed: u64,
    [counted_bytes("expo_new_fetched", "Bytes of new sequences the actor fetched from the dataset store")]
    pub new_fetched_bytes: u64,
    [seconds("expo_new_newest_collected_timestamp", Type::Gauge, 1e-3, "When the newest sequence the actor took in was collected, since the Unix epoch")]
    pub new_newest_collected_unix_ms: u64,
    /// The share of episodes begun on them since the first came (`actors.new_data_share` is
    /// the share asked for).
    [gauge("expo_new_data_share_ratio", "Share of the actor's episodes on new sequences since the first came")]
    pub new_data_share: f64,
    /// Dataset entries not signed by the trusted store, and file replies that did not match
    /// the manifest it signed: other peers' words, ignored.
    [count("expo_new_rogue_entries", "Dataset entries the actor ignored: not signed by the store it trusts")]
    pub new_rogue_entries: u64,
    [count("expo_new_rogue_files", "Fetched file replies the actor ignored: not the bytes the store's manifest names")]
    pub new_rogue_files: u64,
}
}

figures! {
/// The learner's metrics, about once a second on `<prefix>/metrics/<name>`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LearnerMetrics {
    [count("expo_updates", "SAC updates the learner made")]
    pub updates: u64,
    [rate]
    pub updates_per_s: f64,
    /// Transitions inserted, earlier runs of this learner included.
    [count("expo_inserted_transitions", "Transitions inserted into the replay, earlier runs of the learner included")]
    pub inserted: u64,
    /// Episodes finished, earlier runs included.
    [common]
    pub episodes: u64,
    [rate]
    pub frames_per_s: f64,
    [gauge("expo_replay_transitions", "Transitions held in the replay")]
    pub replay_len: usize,
    [gauge("expo_replay_fill_ratio", "The replay's fill, 0 to 1")]
    pub replay_fill: f64,
    /// The newest version broadcast.
    [gauge("expo_published_version", "The newest policy version the learner broadcast")]
    pub version: u64,
    /// Messages that did not decode, or came on the wrong key.
    [common]
    pub bad_messages: u64,
    [count("expo_orphan_steps", "Steps taken in whose episode start never came")]
    pub orphans: u64,
    [count("expo_stale_steps_dropped", "Steps dropped for a policy lag over the learner's limit")]
    pub dropped_lag: u64,
    /// Batches waiting in the queue.
    [gauge("expo_queue_batches", "Batches waiting in the learner's queue")]
    pub queue: usize,
    [gauge("expo_update_budget", "The update count the learner stops at")]
    pub budget_updates: u64,
    [gauge("expo_samples_per_insert", "Samples drawn per inserted transition, as achieved")]
    pub samples_per_insert: f64,
    [common]
    pub uptime_s: f64,
    [gauge("expo_run_id", "The learner run's id: its start, microseconds since the Unix epoch")]
    pub run: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    [common]
    pub mean_return: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    [gauge("expo_critic_loss", "The critic's loss at the last update")]
    pub critic_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    [gauge("expo_entropy_alpha", "SAC's entropy temperature at the last update")]
    pub alpha: Option<f64>,
    /// `lag.<actor>` (mean policy lag, versions) and `received.<actor>` (steps) per actor.
    #[serde(flatten)]
    [peers(gauge("lag", "expo_policy_lag_versions", "Mean policy lag of an actor's steps since the last report, versions"), count("received", "expo_received_steps", "Steps taken in from an actor (the flow-control credit)"))]
    pub per_actor: BTreeMap<String, f64>,
}
}

figures! {
/// The camera node's metrics, about once a second on `<prefix>/metrics/<name>`.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct CameraMetrics {
    [count("expo_frames", "Frames the camera node controlled")]
    pub frames: u64,
    [rate]
    pub fps: f64,
    /// Frames that came while a step ran (the loop takes the newest).
    [count("expo_skipped_frames", "Frames that came while a step ran (the loop takes the newest)")]
    pub skipped: u64,
    /// Frames that never became complete (packets lost past the resends).
    [count("expo_incomplete_frames", "Frames that never became complete (packets lost past the resends)")]
    pub incomplete: u64,
    /// Frames from an exposure command to the first frame taken with it.
    [gauge("expo_command_latency_frames", "Frames from an exposure command to the first frame taken with it")]
    pub command_latency_frames: u64,
    /// Frames put on `<prefix>/image/<name>`.
    [count("expo_published_frames", "Frames put on the image key")]
    pub published: u64,
    /// Network publishes (frames, ROS 2, telemetry, preview, metrics) that failed.
    [count("expo_publish_failures", "Network publishes of the camera node (frames, ROS 2, telemetry, preview, metrics) that failed")]
    pub publish_failures: u64,
    /// Frames a recording (`--record`, `--record-mcap`, `--telemetry-csv`) missed after a
    /// failed write stopped it.
    [count("expo_unrecorded_frames", "Frames a recording missed after a failed write stopped it (the run ends with an error)")]
    pub frames_unrecorded: u64,
    [common]
    pub weights_rejected: u64,
    /// Of those: unsigned (while keys are trusted), signed by no trusted key, not newer than
    /// the running weights (replays, older runs), malformed or of another architecture.
    [count("expo_weights_unsigned", "Weights refused for want of a signature while keys are trusted")]
    pub weights_unsigned: u64,
    [count("expo_weights_untrusted", "Weights refused: signed by no trusted key")]
    pub weights_untrusted: u64,
    [count("expo_weights_stale", "Weights refused: not newer than the running ones")]
    pub weights_stale: u64,
    [count("expo_weights_invalid", "Weights refused: malformed, or of another architecture")]
    pub weights_invalid: u64,
    /// `--weights-pull`: weights pulled whole, pulls that failed, the last one's seconds and
    /// bytes.
    [count("expo_weights_pulls", "Weights pulled whole a piece at a time (--weights-pull)")]
    pub weights_pulls: u64,
    [count("expo_weights_pull_failures", "Weights pulls that failed (tried again)")]
    pub weights_pull_failed: u64,
    [seconds("expo_weights_last_pull", Type::Gauge, 1.0, "Duration of the last whole weights pull")]
    pub weights_pull_s: f64,
    [bytes("expo_weights_last_pull", "Size of the last whole weights pull")]
    pub weights_pull_bytes: u64,
    /// The learner run of the running weights (0: none from the topic yet).
    [gauge("expo_policy_run_id", "The learner run of the running weights (0: none from the topic yet)")]
    pub policy_run: u64,
    /// The version of the policy that steers the camera; absent while none does (Built-in,
    /// a classical controller, or the topic before valid weights came), so that no figure
    /// stands for both "none" and a policy of version 0 (`expo policy publish` of a file at
    /// version 0 runs as `policy_run` = the publish's run, version 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    [common]
    pub policy_version: Option<u64>,
    [seconds("expo_frame_handling", Type::Gauge, 1e-3, "The last frame's time from arrival to its exposure command sent")]
    pub latency_ms: f64,
    [gauge("expo_mean_intensity", "The last frame's mean intensity, 0 to 1")]
    pub mean_intensity: f64,
    [seconds("expo_exposure", Type::Gauge, 1e-6, "The exposure time commanded")]
    pub exposure_us: f64,
    [gauge("expo_gain_decibels", "The analog gain commanded")]
    pub gain_db: f64,
    [count("expo_reconnects", "Times the camera was opened again after it was lost")]
    pub reconnects: u64,
    [count("expo_outages", "Times the camera stopped sending frames")]
    pub outages: u64,
    /// What the camera reports it runs at, when it can say.
    #[serde(skip_serializing_if = "Option::is_none")]
    [seconds("expo_exposure_readback", Type::Gauge, 1e-6, "The exposure time the camera reports it runs")]
    pub exposure_readback_us: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    [gauge("expo_gain_readback_decibels", "The analog gain the camera reports it runs")]
    pub gain_readback_db: Option<f64>,
    /// `--collect`, the spool and the upload.
    #[serde(flatten)]
    [nested]
    pub collect: CollectFigures,
    /// The share of controlled frames (a burst's not counted) since the last report whose mean
    /// intensity is within `sinks::ON_TARGET` (0.2) of mid-grey; absent when none came.
    #[serde(skip_serializing_if = "Option::is_none")]
    [gauge("expo_on_target_ratio", "Share of controlled frames since the last report within 0.2 of mid-grey")]
    pub on_target_share: Option<f64>,
}
}

figures! {
/// The collection's figures in the camera node's metrics (all 0 without `--collect`/`--spool`).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct CollectFigures {
    /// Bursts begun, written whole into the spool, given up.
    [count("expo_collect_bursts", "Bursts of brackets begun for the learner")]
    pub collect_bursts: u64,
    [count("expo_collect_bursts_written", "Bursts written whole into the spool")]
    pub collect_bursts_written: u64,
    [count("expo_collect_bursts_abandoned", "Bursts given up (the camera, the disk)")]
    pub collect_bursts_abandoned: u64,
    /// Frames taken for collection: off the controller's target (a burst's cost).
    [count("expo_collect_frames", "Frames taken for collection: off the controller's target")]
    pub collect_frames: u64,
    /// Frames off target per burst kept whole, its command-latency tail included.
    [gauge("expo_collect_frames_per_burst", "Frames off target per burst kept whole, its command-latency tail included")]
    pub collect_frames_per_burst: f64,
    [count("expo_collect_brackets", "Brackets kept for collection")]
    pub collect_brackets: u64,
    /// PNG bytes per kept bracket, and PNG bytes over raw 16-bit bytes (the compression).
    [bytes("expo_collect_bracket", "PNG bytes per collected bracket")]
    pub collect_bytes_per_bracket: f64,
    [gauge("expo_collect_png_ratio", "PNG bytes over the raw 16-bit frames' bytes")]
    pub collect_png_ratio: f64,
    /// Bytes in the spool now, and sequences dropped from it (oldest first) for its limit.
    [bytes("expo_spool", "Bytes in the robot's spool of collected sequences")]
    pub spool_bytes: u64,
    [count("expo_spool_dropped_sequences", "Sequences dropped from the full spool, oldest first")]
    pub spool_dropped: u64,
    /// Sequences the dataset store took, chunks and bytes sent, chunks refused (bad digest,
    /// sent again), attempts lost on the link (resumed), sequences refused for good.
    [count("expo_upload_sequences", "Sequences the dataset store took from this robot")]
    pub upload_sequences: u64,
    [count("expo_upload_chunks", "Chunks the robot sent")]
    pub upload_chunks: u64,
    [counted_bytes("expo_upload", "Bytes of chunks the robot sent")]
    pub upload_bytes: u64,
    [count("expo_upload_chunks_refused", "Chunks the store refused for their digest (sent again)")]
    pub upload_chunks_refused: u64,
    [count("expo_upload_link_failures", "Upload attempts lost on the link (resumed)")]
    pub upload_link_failures: u64,
    [count("expo_upload_refused_sequences", "Sequences the store refused for good")]
    pub upload_refused: u64,
    /// 1 while an upload is under way.
    [gauge("expo_upload_active", "1 while an upload is under way")]
    pub upload_active: u64,
    /// Answers to the robot's requests that the store did not sign for them (another peer
    /// answering: ignored), and sequences the spool dropped while they were uploaded.
    [count("expo_upload_rogue_answers", "Answers to the robot's uploads not signed by its store for that request (ignored)")]
    pub upload_rogue_answers: u64,
    [count("expo_upload_dropped_mid_upload", "Sequences the spool dropped while they were uploaded")]
    pub upload_dropped_mid_upload: u64,
}
}

figures! {
/// The store's figures, published as its metrics (role `store`) for the monitor.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct StoreMetrics {
    /// Sequences held, their bytes and brackets.
    [gauge("expo_dataset_sequences", "Sequences the dataset store holds")]
    pub dataset_sequences: u64,
    [bytes("expo_dataset", "Bytes of the sequences the dataset store holds")]
    pub dataset_bytes: u64,
    [gauge("expo_dataset_brackets", "Brackets in the dataset store's sequences")]
    pub dataset_brackets: u64,
    /// The newest sequence's arrival and collection (ms since the Unix epoch; 0: none yet).
    [seconds("expo_dataset_newest_stored_timestamp", Type::Gauge, 1e-3, "When the newest sequence arrived, since the Unix epoch")]
    pub dataset_newest_stored_unix_ms: u64,
    [seconds("expo_dataset_newest_collected_timestamp", Type::Gauge, 1e-3, "When the newest sequence was collected, since the Unix epoch")]
    pub dataset_newest_collected_unix_ms: u64,
    [count("expo_store_offers", "Upload offers the store was sent")]
    pub store_offers: u64,
    [count("expo_store_offers_refused", "Offers refused: untrusted robot, bad signature, expired, replayed, too large")]
    pub store_offers_refused: u64,
    [count("expo_store_offers_expired", "Offers forgotten past their expiry")]
    pub store_offers_expired: u64,
    [count("expo_store_offers_evicted", "A robot's oldest offers forgotten for its newest (count or staging quota)")]
    pub store_offers_evicted: u64,
    [gauge("expo_store_open_offers", "Offers whose chunks are still coming")]
    pub store_open_offers: u64,
    [count("expo_store_chunks_stored", "Chunks the store kept")]
    pub store_chunks_stored: u64,
    [count("expo_store_chunks_refused", "Chunks refused: their bytes do not hash to their address")]
    pub store_chunks_refused: u64,
    [count("expo_store_duplicate_chunks", "Chunks sent although the store held them")]
    pub store_duplicate_chunks: u64,
    [count("expo_store_chunks_collected", "Staged chunks removed once no open offer named them")]
    pub store_chunks_collected: u64,
    [count("expo_store_sequences_refused", "Sequences whose files failed the dataset's checks")]
    pub store_sequences_refused: u64,
    [count("expo_store_commit_faults", "Commits that failed on the store's side (I/O, a full disk); the robot keeps its copy")]
    pub store_commit_faults: u64,
    [count("expo_store_requests_malformed", "Upload requests that did not decode (unanswered)")]
    pub store_requests_malformed: u64,
    /// Robots whose keys the store trusts.
    [gauge("expo_store_robots", "Robots whose keys the store trusts")]
    pub store_robots: u64,
}
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The keys a struct's metrics message carries: every number field, options filled.
    fn keys(v: serde_json::Value) -> Vec<String> {
        v.as_object().unwrap().iter().filter(|(_, v)| v.is_number()).map(|(k, _)| k.clone()).collect()
    }

    #[test]
    fn every_field_a_node_publishes_is_a_figure_or_a_rate_and_nothing_else_is() {
        let actor = ActorMetrics { policy_version: Some(1), mean_return: Some(1.0), ..Default::default() };
        let mut per_actor = BTreeMap::new();
        per_actor.insert("lag".to_string(), 1.0);
        per_actor.insert("received".to_string(), 1.0);
        let learner = LearnerMetrics {
            mean_return: Some(1.0),
            critic_loss: Some(1.0),
            alpha: Some(1.0),
            per_actor,
            ..Default::default()
        };
        let camera = CameraMetrics {
            policy_version: Some(1),
            exposure_readback_us: Some(1.0),
            gain_readback_db: Some(1.0),
            on_target_share: Some(1.0),
            ..Default::default()
        };
        let cases: [(Vec<String>, Vec<Figure>, Vec<&str>); 4] = [
            (keys(serde_json::to_value(&actor).unwrap()), ActorMetrics::figures(), ActorMetrics::rates()),
            (keys(serde_json::to_value(&learner).unwrap()), LearnerMetrics::figures(), LearnerMetrics::rates()),
            (keys(serde_json::to_value(&camera).unwrap()), CameraMetrics::figures(), CameraMetrics::rates()),
            (
                keys(serde_json::to_value(StoreMetrics::default()).unwrap()),
                StoreMetrics::figures(),
                StoreMetrics::rates(),
            ),
        ];
        for (keys, figures, rates) in cases {
            let mut declared: Vec<String> =
                figures.iter().map(|f| f.key.to_string()).chain(rates.iter().map(|r| r.to_string())).collect();
            let mut keys = keys;
            keys.sort();
            declared.sort();
            assert_eq!(keys, declared, "the fields a node publishes against the figures and rates its struct declares");
        }
    }

    #[test]
    fn a_key_two_nodes_publish_is_one_figure() {
        let all: Vec<Figure> = by_struct().into_iter().flat_map(|(f, _)| f).collect();
        for f in &all {
            for g in all.iter().filter(|g| g.key == f.key) {
                assert_eq!(f, g, "`{}` is exported two ways", f.key);
            }
        }
        for c in COMMON {
            assert!(all.iter().any(|f| f.key == c.key), "COMMON's `{}` is no node's field", c.key);
        }
        assert!(figures().iter().all(|f| !rates().contains(&f.key)));
    }
}
