//! The one error type of dataset I/O. Every variant names the file, and the line where there is
//! one, because the person reading it has to go and fix that file.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        path: PathBuf,
        line: u64,
        msg: String,
    },
    #[error("{}: {msg}", path.display())]
    Layout { path: PathBuf, msg: String },
    #[error("{}: key `{key}`: {msg}", path.display())]
    Yaml {
        path: PathBuf,
        key: String,
        msg: String,
    },
    #[error("{}: cannot decode image: {msg}", path.display())]
    Image { path: PathBuf, msg: String },
}

impl DatasetError {
    pub(crate) fn io(path: impl Into<PathBuf>, err: std::io::Error) -> Self {
        DatasetError::Io {
            path: path.into(),
            err,
        }
    }

    pub(crate) fn parse(path: impl Into<PathBuf>, line: u64, msg: impl Into<String>) -> Self {
        DatasetError::Parse {
            path: path.into(),
            line,
            msg: msg.into(),
        }
    }

    pub(crate) fn layout(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        DatasetError::Layout {
            path: path.into(),
            msg: msg.into(),
        }
    }

    pub(crate) fn yaml(path: impl Into<PathBuf>, key: &str, msg: impl Into<String>) -> Self {
        DatasetError::Yaml {
            path: path.into(),
            key: key.to_string(),
            msg: msg.into(),
        }
    }
}
