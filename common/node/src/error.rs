//! What reading a launch file or a node's flags can fail at. Each variant names the file and
//! field, or the flag or setting, that was wrong; an I/O error is held as its source.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The launch file could not be read.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The launch file's TOML, or one of its fields, is wrong.
    #[error("{path}: field `{field}`: {msg}")]
    Field { path: PathBuf, field: String, msg: String },
    /// A setting or a flag, outside any file, is wrong.
    #[error("invalid argument `{field}`: {msg}")]
    Invalid { field: String, msg: String },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn invalid(field: &str, msg: impl Into<String>) -> Self {
        Error::Invalid { field: field.to_string(), msg: msg.into() }
    }

    /// A setting's error as the field of the launch file at `path`.
    pub fn in_file(self, path: &Path) -> Self {
        match self {
            Error::Invalid { field, msg } => Error::Field { path: path.to_path_buf(), field, msg },
            other => other,
        }
    }

    /// What was wrong, without the field's name (for a flag parser that names the flag).
    pub fn message(&self) -> String {
        match self {
            Error::Invalid { msg, .. } | Error::Field { msg, .. } => msg.clone(),
            other => other.to_string(),
        }
    }
}
