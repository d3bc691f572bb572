//! What a cluster is doing, seen from outside it: `monitor` (every node through liveliness and
//! its metrics: the live table, `--once --json`, `--serve`), `metrics_page` (every figure a node
//! publishes, with its Prometheus type, unit and help, as an OpenMetrics or Prometheus text
//! page) and `snapshot` (what the monitor saw, which the table and the page read). Above the
//! bus and the node crates' shared parts; the command line calls it.

pub mod metrics_page;
pub mod monitor;
pub mod snapshot;
