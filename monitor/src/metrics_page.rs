//! What `expo monitor --serve` exports, by Prometheus's conventions: every figure a node
//! publishes has one row in [`figures`] (its type, base unit and a help line, declared with
//! the field in `wire::metrics`), counts are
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
use std::sync::OnceLock;

pub use wire::metrics::{BaseUnit, Figure, Type};

/// Every figure the nodes publish, one row a key, as `wire::metrics` declares them beside the
/// fields of `ActorMetrics`, `LearnerMetrics`, `CameraMetrics` and `StoreMetrics`: the page's
/// rows.
pub fn figures() -> &'static [Figure] {
    static ALL: OnceLock<Vec<Figure>> = OnceLock::new();
    ALL.get_or_init(wire::metrics::figures)
}

/// The nodes' figures left out of the page: rates, which PromQL derives from the counters.
pub fn rates() -> &'static [&'static str] {
    static ALL: OnceLock<Vec<&'static str>> = OnceLock::new();
    ALL.get_or_init(wire::metrics::rates)
}

/// The row describing a node's metrics key (`lag.actor-0` is `lag` with peer `actor-0`), or
/// `None` for a rate or a key no row describes.
pub fn describe(key: &str) -> Option<(&'static Figure, Option<&str>)> {
    row(key).map(|(i, peer)| (&figures()[i], peer))
}

/// `describe`'s row, as its index in `figures()`.
fn row(key: &str) -> Option<(usize, Option<&str>)> {
    let (base, peer) = match key.split_once('.') {
        Some((b, p)) => (b, Some(p)),
        None => (key, None),
    };
    figures().iter().position(|f| f.key == base).map(|i| (i, peer))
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
            by.entry(i).or_default().push((l, v * figures()[i].scale));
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
        let f = &figures()[i];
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
        let f = &figures()[i];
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
        for f in figures() {
            let s = f.sample();
            assert!(seen.insert(s.clone()), "two rows export {s}");
            assert!(s.starts_with("expo_") && s.chars().all(|c| c.is_ascii_lowercase() || c == '_'), "{s}");
            assert_eq!(f.kind == Type::Counter, s.ends_with("_total"), "{s}");
            for abbr in ["_s", "_ms", "_us", "_db", "_per_s"] {
                assert!(!f.family().ends_with(abbr), "{s}: an abbreviated unit");
            }
            assert!(f.help.len() > 10 && !f.help.contains("expo figure"), "{s}: a real help line");
        }
        for r in rates() {
            assert!(describe(r).is_none(), "{r} is a rate: PromQL's job");
        }
        assert_eq!(
            describe("lag.actor-0").map(|(f, p)| (f.name, p)),
            Some(("expo_policy_lag_versions", Some("actor-0")))
        );
    }
}
