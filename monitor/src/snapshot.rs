//! What `expo monitor` has seen at one moment: every node, alive or not, with its newest
//! metrics. The live table (`monitor`) and the exported page (`metrics_page`) both read it.

use serde::Serialize;
use std::collections::BTreeMap;

/// One node as the monitor saw it.
#[derive(Clone, Debug, Serialize)]
pub struct NodeView {
    pub name: String,
    pub role: String,
    pub alive: bool,
    /// Seconds since its last metrics (absent: none seen).
    pub age_s: Option<f64>,
    pub values: BTreeMap<String, f64>,
}

/// Every node under a prefix, and the newest sequence a store announced.
#[derive(Clone, Debug, Serialize)]
pub struct Snapshot {
    pub prefix: String,
    pub nodes: Vec<NodeView>,
    /// The newest sequence a dataset store announced while the monitor watched.
    pub newest_sequence: Option<wire::DatasetEntry>,
}
