//! Judging controllers, as library code `expo eval`, the benches and the tests call alike:
//!
//! - `eval`: one controller on one sequence (`run_one`), the table of every (sequence, speed,
//!   controller) cell with its cache and plan (`run_table`), side-by-side runs (`run_compare`),
//!   and the controller registry's command-line names (`controller`).
//! - `judge`: ORB-SLAM3, the paper's judge, run on a cell's frames and scored (RPE over every
//!   pair, maps fitted to ground truth); `vo`: the judge's vocabulary and expo's own VO as a
//!   deterministic second judge.
//! - `verdict`: the rule over worlds (the leading group, the paired comparison, the margin the
//!   judge resolves); `results`: the page a table's verdict is read from; `rewards`: how each
//!   reward ranks the runs the judge ranked.
//! - `plot`: the charts of training curves and evaluations; `ui`: progress bars and sizes.
//!
//! Above `scenes`, `sim`, `vision` and `agent`; below the command line. The robot never builds it.

pub mod eval;
pub mod judge;
pub mod plot;
pub mod results;
pub mod rewards;
pub mod ui;
pub mod verdict;
pub mod vo;
