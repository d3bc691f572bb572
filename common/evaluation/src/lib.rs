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

/// What failed while judging: each variant names what, the sources kept (`#[source]`), so the
/// command line prints the whole chain ("reading x" caused by "No such file").
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A step that failed, with what it was doing (the file, the cell, the controller).
    #[error("{what}")]
    Context {
        what: String,
        #[source]
        source: Box<Error>,
    },
    /// A file or folder operation.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A sequence, frame, controller or policy the lower crates refused.
    #[error(transparent)]
    Imaging(#[from] imaging::Error),
    /// A JSON document that did not read or write.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A CSV file that did not read or write.
    #[error(transparent)]
    Csv(#[from] csv::Error),
    /// A chart plotters could not draw, or its font.
    #[error("{0}")]
    Plot(String),
    /// ORB-SLAM3 (the judge) would not start, failed, or ran past its time.
    #[error("{0}")]
    Judge(String),
    /// Something given (a flag, a file's contents) that is not what it must be: named, with why.
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What a step was doing, added to its error (the shape of anyhow's, on this crate's error); on
/// an `Option`, a `None` becomes `Error::Invalid` saying what was missing.
pub trait Context<T> {
    fn with_context(self, what: impl FnOnce() -> String) -> Result<T>;
    fn context(self, what: &str) -> Result<T>
    where
        Self: Sized,
    {
        self.with_context(|| what.to_string())
    }
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn with_context(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|e| Error::Context { what: what(), source: Box::new(e.into()) })
    }
}

impl<T> Context<T> for Option<T> {
    fn with_context(self, what: impl FnOnce() -> String) -> Result<T> {
        self.ok_or_else(|| Error::Invalid(what()))
    }
}

/// `Err(Error::Invalid(..))` unless the condition holds.
macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        if !$cond {
            return Err($crate::Error::Invalid(format!($($fmt)+)));
        }
    };
}

/// Returns `Err(Error::Invalid(..))`.
macro_rules! bail {
    ($($fmt:tt)+) => {
        return Err($crate::Error::Invalid(format!($($fmt)+)))
    };
}
pub(crate) use {bail, ensure};
