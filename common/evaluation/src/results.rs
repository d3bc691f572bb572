//! `expo eval results`: the page a table's verdict is read from (`docs/results.md`), made from
//! its `table.json` files and nothing else, so that the prose about a table cannot drift from
//! it. Rows over worlds only (`verdict`'s rule); a table without worlds has nothing to say here.
//!
//! With `--again` (the `table.json` files of a second run of the same command) it says whether
//! the two runs contradict each other: a controller out of a row's leading group in one run that
//! is that row's best in the other. A rule that repeats has none.

use crate::eval::{label, TableJson, WorldRow};
use crate::{bail, ensure, Context, Result};
use clap::Args;
use std::fmt::Write as _;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ResultsArgs {
    /// A table's table.json (repeatable: the rows of each, in order).
    #[arg(long, required = true)]
    pub table: Vec<PathBuf>,
    /// The table.json files of a second run of the same command(s), in the same order.
    #[arg(long)]
    pub again: Vec<PathBuf>,
    /// Where the page goes (else stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `NEW=BASE` (controller labels, as the page's columns name them; repeatable): the two
    /// compared by the paired rule on every row, world by world and run by run, in a section
    /// of its own. How a lever is judged against the agent it changes.
    #[arg(long, value_name = "NEW=BASE")]
    pub versus: Vec<String>,
    /// A markdown file whose block between `<!-- results:begin -->` and `<!-- results:end -->`
    /// is replaced by the page's summary (the README's table).
    #[arg(long)]
    pub readme: Option<PathBuf>,
}

/// Where a page's summary goes in a README.
pub const BEGIN: &str = "<!-- results:begin -->";
pub const END: &str = "<!-- results:end -->";

pub fn run(a: &ResultsArgs) -> Result<()> {
    let tables = read(&a.table)?;
    let again = read(&a.again)?;
    ensure!(
        again.is_empty() || again.len() == tables.len(),
        "--again: {} tables for {} (one per --table, in the same order)",
        again.len(),
        tables.len()
    );
    // By folder and file name: the page is the same wherever the folder lies.
    let name = |p: &PathBuf| {
        let parts: Vec<String> =
            p.components().rev().take(2).map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
        parts.into_iter().rev().collect::<Vec<_>>().join("/")
    };
    let names: Vec<String> = a.table.iter().map(name).collect();
    let again_names: Vec<String> = a.again.iter().map(name).collect();
    let mut page = page(&tables, &names, &again, &again_names)?;
    if !a.versus.is_empty() {
        page += &versus(&tables, &a.versus)?;
    }
    match &a.out {
        Some(p) => std::fs::write(p, &page).with_context(|| format!("writing {}", p.display()))?,
        None => print!("{page}"),
    }
    if let Some(readme) = &a.readme {
        let text = std::fs::read_to_string(readme).with_context(|| format!("reading {}", readme.display()))?;
        let block = summary(&tables, &again)?;
        let new = replace_block(&text, &block).with_context(|| format!("{}", readme.display()))?;
        std::fs::write(readme, new).with_context(|| format!("writing {}", readme.display()))?;
    }
    Ok(())
}

fn read(paths: &[PathBuf]) -> Result<Vec<TableJson>> {
    paths
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_slice(&bytes)
                .with_context(|| format!("{}: not a table.json of expo eval table", p.display()))
        })
        .collect()
}

/// `text` with the block between [`BEGIN`] and [`END`] replaced by `block`.
pub fn replace_block(text: &str, block: &str) -> Result<String> {
    let b = text.find(BEGIN).with_context(|| format!("no `{BEGIN}` line"))?;
    let e = text[b..].find(END).map(|e| b + e).with_context(|| format!("no `{END}` after `{BEGIN}`"))?;
    Ok(format!("{}{BEGIN}\n{block}{}", &text[..b], &text[e..]))
}

/// Every row over worlds of the tables, in order, and the controllers' labels (the first
/// table's columns; every table must have the same).
fn rows(tables: &[TableJson]) -> Result<(Vec<&WorldRow>, Vec<String>)> {
    let mut out = Vec::new();
    let mut labels: Option<Vec<String>> = None;
    for (i, t) in tables.iter().enumerate() {
        for r in &t.worlds {
            let these: Vec<String> = r.cells.iter().map(|c| label(&c.controller)).collect();
            match &labels {
                None => labels = Some(these),
                Some(l) => ensure!(
                    *l == these,
                    "table {}: row {} x{} has the controllers {:?}, another row {:?} (one set of columns for the page)",
                    i + 1,
                    r.scene,
                    r.speed,
                    these,
                    l
                ),
            }
            out.push(r);
        }
    }
    ensure!(!out.is_empty(), "no rows over worlds (sequences named `<scene>-s<seed>`, two or more a scene)");
    Ok((out, labels.unwrap_or_default()))
}

/// Controllers held at one exposure (`fixed:<us>`): a row where one of them is in the leading
/// group is a row exposure control does not decide.
fn held(spec: &str) -> bool {
    spec.starts_with("fixed:")
}

/// The table of rows: per controller its figure over worlds, the best bold, the leading group
/// marked, failed worlds counted.
fn grid(rows: &[&WorldRow], labels: &[String]) -> String {
    let mut md = format!("| row | worlds | {} |\n|---|---|", labels.join(" | "));
    md += &"---|".repeat(labels.len());
    md.push('\n');
    for r in rows {
        let _ = write!(md, "| {} x{} | {} |", r.scene, r.speed, r.worlds.len());
        for c in &r.cells {
            let s = &c.summary;
            let failed =
                if s.worlds_failed > 0 { format!(" ({}/{} failed)", s.worlds_failed, s.worlds) } else { String::new() };
            let _ = write!(md, " {} |", r.marked(&c.controller, format!("{:.3}{failed}", s.median)));
        }
        md.push('\n');
    }
    md
}

/// The README's block: the grid and what it says, in a few lines; with `again` (a second run's
/// tables), whether the two agree.
pub fn summary(tables: &[TableJson], again: &[TableJson]) -> Result<String> {
    let (rows, labels) = rows(tables)?;
    let mut md = grid(&rows, &labels);
    md.push('\n');
    md += &record_lines(&rows, &labels);
    md.push('\n');
    md += &held_line(&rows, &labels);
    md.push('\n');
    md += &kinds_line(&rows);
    if !again.is_empty() {
        let (rows2, _) = self::rows(again)?;
        let r = repeatability(&rows, &rows2)?;
        md.push('\n');
        md += &repeat_line(&r, rows.len());
    }
    Ok(md)
}

/// What a second run said of the first.
fn repeat_line(r: &Repeatability, rows: usize) -> String {
    format!(
        "The same command run a second time, every cell judged again: {} of {rows} rows' leading groups came out identical; {} contradiction(s) (a controller out of a row's group in one run and that row's best in the other){}.\n",
        r.identical,
        r.contradictions,
        if r.contradictions == 0 { "" } else { ": this rule does not yet repeat" }
    )
}

/// Which rows exposure decides: those where every held exposure is out of the leading group.
fn held_line(rows: &[&WorldRow], labels: &[String]) -> String {
    let held_labels: Vec<&String> =
        rows[0].cells.iter().zip(labels).filter(|(c, _)| held(&c.controller)).map(|(_, l)| l).collect();
    if held_labels.is_empty() {
        return "No exposure held in this table.\n".to_string();
    }
    let (mut decides, mut not) = (Vec::new(), Vec::new());
    for r in rows {
        let inside: Vec<String> = r
            .cells
            .iter()
            .filter(|c| held(&c.controller) && r.leading.contains(&c.controller))
            .map(|c| label(&c.controller))
            .collect();
        if inside.is_empty() {
            decides.push(format!("{} x{}", r.scene, r.speed));
        } else {
            not.push(format!("{} x{} ({} in the group)", r.scene, r.speed, inside.join(", ")));
        }
    }
    let list = |v: &[String]| if v.is_empty() { "none".to_string() } else { v.join(", ") };
    format!(
        "Held all the way: {}. Rows where exposure decides (every held exposure out of the leading group): {}. Rows it does not decide: {}.\n",
        held_labels.iter().map(|l| l.as_str()).collect::<Vec<_>>().join(", "),
        list(&decides),
        list(&not)
    )
}

/// The learned columns (`policy:`) against the hand-made ones (the rest but the held): rows
/// each kind is best of, and rows where some controller of the kind is in the group.
fn kinds_line(rows: &[&WorldRow]) -> String {
    let learned = |c: &str| c.starts_with("policy:");
    let hand = |c: &str| !c.starts_with("policy:") && !held(c);
    let count = |kind: &dyn Fn(&str) -> bool| {
        let best = rows.iter().filter(|r| r.best.as_deref().is_some_and(kind)).count();
        let group = rows.iter().filter(|r| r.leading.iter().any(|c| kind(c))).count();
        (best, group)
    };
    let (lb, lg) = count(&learned);
    let (hb, hg) = count(&hand);
    let n = rows.len();
    format!(
        "Learned controllers (the policies) are the best of {lb} of {n} rows and in the leading group of {lg}; hand-made ones (the camera's AE and the published methods) the best of {hb} and in the group of {hg}.\n"
    )
}

/// Per controller: rows it is best of, rows it is in the group of, and world wins/ties/losses
/// against the first column over every row.
fn record_lines(rows: &[&WorldRow], labels: &[String]) -> String {
    let mut md = String::new();
    let first = labels.first().cloned().unwrap_or_default();
    let _ = writeln!(md, "| controller | best of rows | in the leading group | worlds won/tied/lost against {first} |");
    md += "|---|---|---|---|\n";
    for (i, l) in labels.iter().enumerate() {
        let (mut best, mut group, mut w, mut t, mut lo) = (0, 0, 0, 0, 0);
        for r in rows {
            let c = &r.cells[i];
            best += usize::from(r.best.as_deref() == Some(&c.controller));
            group += usize::from(r.leading.contains(&c.controller));
            w += c.against_first.world_wins;
            t += c.against_first.world_ties;
            lo += c.against_first.world_losses;
        }
        let vs = if i == 0 { "-".to_string() } else { format!("{w}/{t}/{lo}") };
        let _ = writeln!(md, "| {l} | {best} of {} | {group} of {} | {vs} |", rows.len(), rows.len());
    }
    md
}

/// The whole page.
pub fn page(tables: &[TableJson], names: &[String], again: &[TableJson], again_names: &[String]) -> Result<String> {
    let (rows, labels) = rows(tables)?;
    let t0 = &tables[0];
    let mut md = String::from("# Results\n\n");
    let _ = writeln!(
        md,
        "Made by `expo eval results` from {} (generated: do not edit by hand; `scripts/paper_table.sh` makes its tables and this page).\n",
        names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
    );
    let judge = match t0.judge {
        crate::judge::JudgeKind::Orbslam3 => format!(
            "ORB-SLAM3 monocular, {} run(s) a cell, a frame every {} ms, {} run(s) at a time",
            t0.repeats,
            t0.judge_period_ms.unwrap_or(0.0),
            t0.judge_jobs.unwrap_or(1)
        ),
        crate::judge::JudgeKind::Expo => "expo's own VO (deterministic, one run a cell)".to_string(),
    };
    let size = t0.frame_size.map_or(String::new(), |(w, h)| format!(", frames {w}x{h}"));
    let _ = writeln!(md, "Judge: {judge}{size}.\n");
    md += "## The rows over worlds\n\n";
    md += &grid(&rows, &labels);
    let _ = writeln!(
        md,
        "\nA figure: the median over a row's worlds of each world's median run, the translation RPE RMSE (m) over every consecutive pair, a failed run counted as {} (`common/evaluation/src/verdict.rs`). Bold: the row's best among controllers that failed in at most half the worlds; ≈: the leading group, every controller whose seeded bootstrap {:.0}% interval of the difference to the best (worlds and runs resampled {} times) reaches {:.0}% of the best's figure (the judge's resolution, measured on dev seeds).\n",
        crate::verdict::FAILURE_RMSE,
        crate::verdict::CONFIDENCE * 100.0,
        crate::verdict::RESAMPLES,
        crate::verdict::MARGIN * 100.0
    );
    md += "## Each controller's record\n\n";
    md += &record_lines(&rows, &labels);
    md += "\n## Spread: the world against the judge's threads\n\n";
    md += "| row | worlds | median world spread (highest - lowest world) | median thread spread (one world's runs) | wider |\n|---|---|---|---|---|\n";
    for r in &rows {
        let world: Vec<f64> = r.cells.iter().map(|c| c.summary.world_spread.1 - c.summary.world_spread.0).collect();
        let thread: Vec<f64> = r.cells.iter().map(|c| c.summary.thread_spread).collect();
        let (w, t) = (crate::verdict::median(&world), crate::verdict::median(&thread));
        let wider = if w > t { "the world" } else { "the threads" };
        let _ = writeln!(md, "| {} x{} | {} | {w:.3} | {t:.3} | {wider} |", r.scene, r.speed, r.worlds.len());
    }
    md += "\n## Held exposures\n\n";
    md += &held_line(&rows, &labels);
    md += "\n## Learned against hand-made\n\n";
    md += &kinds_line(&rows);
    if !again.is_empty() {
        let (rows2, labels2) = self::rows(again)?;
        ensure!(labels2 == labels, "--again: other controllers ({labels2:?} against {labels:?})");
        md += "\n## The same command again\n\n";
        let _ = writeln!(
            md,
            "A second run of the same command(s), every cell judged again: {}.\n",
            again_names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
        );
        let r = repeatability(&rows, &rows2)?;
        md += &r.md;
        md.push('\n');
        md += &repeat_line(&r, rows.len());
    }
    Ok(md)
}

/// The `--versus` section: each `NEW=BASE` pair on every row over worlds, by
/// `verdict::paired` (world wins/ties/losses by the per-world medians, the same for every pair
/// of runs within a world, the bootstrap interval of NEW's figure minus BASE's), and the
/// totals over rows.
pub fn versus(tables: &[TableJson], pairs: &[String]) -> Result<String> {
    let mut md = String::from("\n## Paired comparisons\n\n");
    md += "| new | base | row | new | base | worlds W/T/L | runs W/T/L | new - base, 95% |\n|---|---|---|---|---|---|---|---|\n";
    let mut totals = String::new();
    for pair in pairs {
        let (new, base) =
            pair.split_once('=').with_context(|| format!("--versus {pair}: NEW=BASE, two controllers' labels"))?;
        let (mut ww, mut wt, mut wl) = (0, 0, 0);
        for t in tables {
            let spec = |l: &str| t.cells.iter().map(|c| c.controller.as_str()).find(|c| label(c) == l);
            let (Some(n), Some(b)) = (spec(new), spec(base)) else {
                let known: std::collections::BTreeSet<String> = t.cells.iter().map(|c| label(&c.controller)).collect();
                bail!("--versus {pair}: a table without both (its controllers: {known:?})");
            };
            for r in &t.worlds {
                let (rn, rb) = (
                    crate::eval::runs_over(&t.cells, &r.worlds, r.speed, n),
                    crate::eval::runs_over(&t.cells, &r.worlds, r.speed, b),
                );
                let p = crate::verdict::paired(&rn, &rb, 0x7e25 ^ r.speed as u64);
                let (sn, sb) = (crate::verdict::summarise(&rn), crate::verdict::summarise(&rb));
                let _ = writeln!(
                    md,
                    "| {new} | {base} | {} x{} | {:.3} | {:.3} | {}/{}/{} | {}/{}/{} | [{:+.3}, {:+.3}] |",
                    r.scene,
                    r.speed,
                    sn.median,
                    sb.median,
                    p.world_wins,
                    p.world_ties,
                    p.world_losses,
                    p.wins,
                    p.ties,
                    p.losses,
                    p.interval.0,
                    p.interval.1
                );
                (ww, wt, wl) = (ww + p.world_wins, wt + p.world_ties, wl + p.world_losses);
            }
        }
        let _ = writeln!(
            totals,
            "- {new} against {base}: worlds {ww} won, {wt} tied, {wl} lost (sign test p = {:.2}).",
            crate::verdict::sign_test(ww, wl)
        );
    }
    let _ = writeln!(
        md,
        "\nWorld by world (the same seed, so the same world) by each world's median run, and over every pair of the two's runs within a world; a tie is within {:.0}%; the interval is the seeded bootstrap of the row figures' difference (negative: new is better).\n\n{totals}",
        crate::verdict::TIE * 100.0
    );
    Ok(md)
}

/// Two runs of the same rows compared.
pub struct Repeatability {
    pub identical: usize,
    pub contradictions: usize,
    pub md: String,
}

pub fn repeatability(a: &[&WorldRow], b: &[&WorldRow]) -> Result<Repeatability> {
    ensure!(a.len() == b.len(), "the second run has {} rows, the first {}", b.len(), a.len());
    let mut md =
        String::from("| row | best (first) | best (second) | groups | contradictions |\n|---|---|---|---|---|\n");
    let (mut identical, mut contradictions) = (0, 0);
    for (x, y) in a.iter().zip(b) {
        ensure!(
            x.scene == y.scene && x.speed == y.speed && x.worlds == y.worlds,
            "the second run's row {} x{} is not the first's {} x{} on the same worlds",
            y.scene,
            y.speed,
            x.scene,
            x.speed
        );
        // By column name: the runs may name a policy's file by other paths.
        let group = |r: &WorldRow| -> Vec<String> {
            let mut g: Vec<String> = r.leading.iter().map(|c| label(c)).collect();
            g.sort();
            g
        };
        let (ga, gb) = (group(x), group(y));
        let mut bad = Vec::new();
        for (run, best, other) in [("first", &y.best, &ga), ("second", &x.best, &gb)] {
            // One run's best, out of the other's group.
            if let Some(b) = best {
                if !other.contains(&label(b)) {
                    bad.push(format!("{} best in one, out of the {run}'s group", label(b)));
                }
            }
        }
        let same = ga == gb;
        identical += usize::from(same);
        contradictions += bad.len();
        let name = |b: &Option<String>| b.as_deref().map_or("-".to_string(), label);
        let groups = if same {
            "identical".to_string()
        } else {
            let only =
                |p: &[String], q: &[String]| -> Vec<String> { p.iter().filter(|c| !q.contains(c)).cloned().collect() };
            format!("first only: {:?}; second only: {:?}", only(&ga, &gb), only(&gb, &ga))
        };
        let _ = writeln!(
            md,
            "| {} x{} | {} | {} | {groups} | {} |",
            x.scene,
            x.speed,
            name(&x.best),
            name(&y.best),
            if bad.is_empty() { "none".to_string() } else { bad.join("; ") }
        );
    }
    Ok(Repeatability { identical, contradictions, md })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::verdict::Runs;

    /// Runs from per-world lists, NaN a failed run.
    fn runs(worlds: &[&[f64]]) -> Runs {
        Runs { worlds: worlds.iter().map(|w| w.iter().map(|&v| (!v.is_nan()).then_some(v)).collect()).collect() }
    }

    fn controllers() -> Vec<String> {
        ["builtin", "policy:/somewhere/drl-x.safetensors", "fixed:1000"].map(String::from).to_vec()
    }

    fn worlds(scene: &str) -> Vec<String> {
        (2..5).map(|s| format!("{scene}-s{s}")).collect()
    }

    /// A row where the held exposure is far worse in every world (exposure decides), the agent
    /// best and Built-in behind it in every world by more than the judge's resolution.
    fn decided() -> WorldRow {
        // Built-in 28% behind the agent in the first world, twice as far in the other two.
        let builtin = runs(&[&[0.065, 0.066], &[0.080, 0.082], &[0.090, 0.091]]);
        let agent = runs(&[&[0.051, 0.051], &[0.040, 0.040], &[0.045, 0.045]]);
        let held = runs(&[&[0.300, 0.300], &[0.320, 0.320], &[0.310, 0.310]]);
        crate::eval::world_row("corridor", 2, worlds("corridor"), &controllers(), &[builtin, agent, held])
    }

    /// A row where the agent is best over worlds but each of the others beats it in one world:
    /// the held exposure is in the group.
    fn undecided() -> WorldRow {
        let builtin = runs(&[&[0.059, 0.059], &[0.064, 0.064], &[0.061, 0.061]]);
        let agent = runs(&[&[0.060, 0.060], &[0.060, 0.060], &[0.060, 0.060]]);
        let held = runs(&[&[0.058, 0.058], &[0.063, 0.063], &[0.0605, 0.0605]]);
        crate::eval::world_row("parking", 2, worlds("parking"), &controllers(), &[builtin, agent, held])
    }

    #[test]
    fn the_made_up_rows_say_what_they_were_made_to() {
        let d = decided();
        assert_eq!(d.best.as_deref(), Some("policy:/somewhere/drl-x.safetensors"));
        assert_eq!(
            d.leading,
            vec!["policy:/somewhere/drl-x.safetensors".to_string()],
            "Built-in behind past the resolution in every world is out? {d:?}"
        );
        assert!(undecided().leading.contains(&"fixed:1000".to_string()));
    }

    #[test]
    fn the_page_counts_records_and_says_which_rows_exposure_decides() {
        let rows_ = [decided(), undecided()];
        let refs: Vec<&WorldRow> = rows_.iter().collect();
        let labels = vec!["builtin".to_string(), "drl-x".to_string(), "fixed:1000".to_string()];
        let rec = record_lines(&refs, &labels);
        // The agent: best of both rows, in both groups; against Built-in on corridor it won
        // every world.
        assert!(rec.contains("| drl-x | 2 of 2 | 2 of 2 |"), "{rec}");
        assert!(rec.contains("| fixed:1000 | 0 of 2 | 1 of 2 |"), "{rec}");
        let c = &d_cell(&rows_[0], 1).against_first;
        assert_eq!((c.world_wins, c.world_ties, c.world_losses), (3, 0, 0));
        let table = TableJson {
            judge: crate::judge::JudgeKind::Expo,
            repeats: 2,
            judge_period_ms: None,
            judge_jobs: None,
            vocabulary: None,
            frame_size: Some((256, 192)),
            cells: Vec::new(),
            no_motion: Vec::new(),
            agreement: Vec::new(),
            rows: Vec::new(),
            worlds: rows_.to_vec(),
        };
        let text = page(std::slice::from_ref(&table), &["t.json".into()], &[], &[]).unwrap();
        assert!(
            text.contains("Rows where exposure decides (every held exposure out of the leading group): corridor x2."),
            "{text}"
        );
        assert!(text.contains("Rows it does not decide: parking x2 (fixed:1000 in the group)."), "{text}");
        assert!(text.contains("| corridor x2 | 3 | 0.081 | **0.045** | 0.310 |"), "{text}");
        assert!(text.contains("Learned controllers (the policies) are the best of 2 of 2 rows and in the leading group of 2; hand-made ones (the camera's AE and the published methods) the best of 0 and in the group of 1."), "{text}");
        let block = summary(std::slice::from_ref(&table), &[]).unwrap();
        assert!(
            block.contains("| drl-x | 2 of 2 | 2 of 2 |") && block.contains("Rows it does not decide: parking x2"),
            "{block}"
        );
        // The same tables again: no contradiction, every group identical.
        let twice = page_again(&table, &table);
        assert!(twice.contains("2 of 2 rows' leading groups came out identical; 0 contradiction(s)"), "{twice}");
        assert!(!twice.contains("does not yet repeat"), "{twice}");
        // A second run where Built-in is corridor's best and the agent out of its group: two
        // contradictions (each run's best out of the other's group), parking still identical.
        let mut other = table.clone_rows();
        let builtin = runs(&[&[0.030, 0.031], &[0.030, 0.032], &[0.031, 0.030]]);
        let agent = runs(&[&[0.051, 0.051], &[0.040, 0.040], &[0.045, 0.045]]);
        let held = runs(&[&[0.300, 0.300], &[0.320, 0.320], &[0.310, 0.310]]);
        other.worlds[0] =
            crate::eval::world_row("corridor", 2, worlds("corridor"), &controllers(), &[builtin, agent, held]);
        let twice = page_again(&table, &other);
        assert!(twice.contains("1 of 2 rows' leading groups came out identical; 2 contradiction(s)"), "{twice}");
        assert!(twice.contains("builtin best in one, out of the first's group"), "{twice}");
        assert!(twice.contains("this rule does not yet repeat"), "{twice}");
        let block = summary(std::slice::from_ref(&table), std::slice::from_ref(&other)).unwrap();
        assert!(block.contains("1 of 2 rows' leading groups came out identical; 2 contradiction(s)"), "{block}");
        // Rows of other worlds are not the same command.
        let mut moved = table.clone_rows();
        moved.worlds[0].worlds[0] = "corridor-s9".into();
        assert!(page(std::slice::from_ref(&table), &["a".into()], &[moved], &["b".into()]).is_err());
    }

    #[test]
    fn versus_pairs_two_columns_world_by_world_and_swapping_them_swaps_wins_for_losses() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/x1.table.json");
        let t: TableJson = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let tables = std::slice::from_ref(&t);
        let line = |md: &str, row: &str| -> Vec<String> {
            let l = md.lines().find(|l| l.contains(&format!("| {row} |"))).unwrap_or_else(|| panic!("{row}: {md}"));
            l.split('|').map(|c| c.trim().to_string()).collect()
        };
        let ab = versus(tables, &["kim=zhang".into()]).unwrap();
        let ba = versus(tables, &["zhang=kim".into()]).unwrap();
        let rev = |w: &str| w.split('/').rev().collect::<Vec<_>>().join("/");
        for row in ["switch x1", "tunnel x1", "corridor x1"] {
            let (x, y) = (line(&ab, row), line(&ba, row));
            assert_eq!((&x[4], &x[5]), (&y[5], &y[4]), "the figures trade places: {row}");
            assert_eq!(x[6], rev(&y[6]), "world wins become losses: {row}");
            assert_eq!(x[7], rev(&y[7]), "run wins become losses: {row}");
        }
        // A column against itself ties every world and every pair of runs.
        let same = versus(tables, &["kim=kim".into()]).unwrap();
        let c = line(&same, "corridor x1");
        assert_eq!(c[6], "0/3/0", "{same}");
        assert_eq!(c[7], rev(&c[7]), "as many run wins as losses against itself: {same}");
        assert!(same.contains("worlds 0 won, 9 tied, 0 lost"), "{same}");
        // A label the table does not hold is named, with the ones it does.
        let e = versus(tables, &["drl-nope=kim".into()]).unwrap_err().to_string();
        assert!(e.contains("drl-nope") && e.contains("\"kim\""), "{e}");
        assert!(versus(tables, &["kim".into()]).is_err(), "NEW=BASE or an error");
    }

    fn d_cell(r: &WorldRow, i: usize) -> &crate::eval::WorldCell {
        &r.cells[i]
    }

    fn page_again(a: &TableJson, b: &TableJson) -> String {
        page(std::slice::from_ref(a), &["a".into()], std::slice::from_ref(b), &["b".into()]).unwrap()
    }

    impl TableJson {
        fn clone_rows(&self) -> TableJson {
            serde_json::from_value(serde_json::to_value(self).unwrap()).unwrap()
        }
    }

    #[test]
    fn the_readme_block_is_replaced_and_a_missing_marker_is_an_error() {
        let text = format!("# R\n\nbefore\n{BEGIN}\nold table\n{END}\nafter\n");
        let new = replace_block(&text, "new table\n").unwrap();
        assert_eq!(new, format!("# R\n\nbefore\n{BEGIN}\nnew table\n{END}\nafter\n"));
        assert_eq!(replace_block(&new, "new table\n").unwrap(), new, "again: the same");
        assert!(format!("{:#}", replace_block("no markers", "x").unwrap_err()).contains(BEGIN));
    }
}
