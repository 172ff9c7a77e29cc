//! Errors of the model crate: every checkpoint problem names the file and the tensor.

use std::path::PathBuf;

/// A problem with one tensor of a checkpoint, found while matching it to the network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TensorProblem {
    Missing {
        name: String,
        expected: Vec<usize>,
    },
    Unexpected {
        name: String,
        found: Vec<usize>,
    },
    Mismatched {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    NotF32 {
        name: String,
        dtype: String,
    },
}

impl std::fmt::Display for TensorProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Missing { name, expected } => {
                write!(f, "missing tensor {name} (expected shape {expected:?})")
            }
            Self::Unexpected { name, found } => {
                write!(f, "unexpected tensor {name} (shape {found:?})")
            }
            Self::Mismatched {
                name,
                expected,
                found,
            } => {
                write!(
                    f,
                    "tensor {name} has shape {found:?}, expected {expected:?}"
                )
            }
            Self::NotF32 { name, dtype } => write!(f, "tensor {name} is {dtype}, expected f32"),
        }
    }
}

fn join_problems(problems: &[TensorProblem]) -> String {
    let shown: Vec<String> = problems.iter().take(8).map(ToString::to_string).collect();
    let more = problems.len().saturating_sub(8);
    if more > 0 {
        format!("{}; and {more} more", shown.join("; "))
    } else {
        shown.join("; ")
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable safetensors file: {reason}")]
    CorruptTensors { path: PathBuf, reason: String },
    #[error("{path}: {}", join_problems(.problems))]
    TensorMismatch {
        path: PathBuf,
        problems: Vec<TensorProblem>,
    },
    #[error("{path}: {reason}")]
    BadConfigFile { path: PathBuf, reason: String },
    #[error("invalid model configuration: {0}")]
    InvalidConfig(String),
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("the model produced non-finite values in {0}")]
    NonFinite(&'static str),
    #[error("{path}: {reason}")]
    Image { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
}

impl ModelError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}

pub type Result<T> = std::result::Result<T, ModelError>;
