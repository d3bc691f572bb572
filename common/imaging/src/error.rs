//! The library's one error type: every variant says which file (and line or field) was wrong.

use std::path::PathBuf;

/// Errors from the core crates (imaging, policy, settings, agent). Binaries wrap them with `anyhow` context; nothing here panics on input.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A text file (cam0.txt, pcalib.txt, expo_ref.txt, TUM trajectory) has a bad line.
    #[error("{path}:{line}: {msg}")]
    Parse { path: PathBuf, line: usize, msg: String },
    /// A structured file (YAML response) has a bad field.
    #[error("{path}: field `{field}`: {msg}")]
    Field { path: PathBuf, field: String, msg: String },
    /// A response curve that is not strictly increasing cannot be inverted.
    #[error("{path}: response is not strictly increasing at sample {index} ({prev} then {value})")]
    NonMonotone { path: PathBuf, index: usize, prev: f64, value: f64 },
    #[error("{path}: image missing (listed in {listed_in}:{line})")]
    MissingImage { path: PathBuf, listed_in: PathBuf, line: usize },
    #[error("{path}: expected a {expected} image, got {got}")]
    ImageFormat { path: PathBuf, expected: String, got: String },
    /// A bracket lacks an exposure state or repeats one.
    #[error("{path}:{line}: {msg}")]
    Bracket { path: PathBuf, line: usize, msg: String },
    #[error("{path}: {msg}")]
    Dataset { path: PathBuf, msg: String },
    #[error("invalid argument `{name}`: {msg}")]
    Invalid { name: String, msg: String },
    /// Policy weights or a checkpoint that cannot be used; `origin` names the file or message.
    #[error("{origin}: {msg}")]
    Weights { origin: String, msg: String },
    #[error("OpenCV: {context}: {source}")]
    OpenCv {
        context: String,
        #[source]
        source: opencv::Error,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub fn invalid(name: &str, msg: impl Into<String>) -> Self {
        Error::Invalid { name: name.to_string(), msg: msg.into() }
    }
    pub fn cv(context: impl Into<String>) -> impl FnOnce(opencv::Error) -> Self {
        let context = context.into();
        move |source| Error::OpenCv { context, source }
    }
}
