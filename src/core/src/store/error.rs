//! [`StoreError`]: the one error type of every file format in `store` and `geometry`.
//!
//! Every variant names the file it is about, and its message is one line: the cause (an
//! `io::Error`, a JSON or image decoding error) is part of the message rather than a separate
//! `source()`, so `{}` and anyhow's `{:#}` print it exactly once.

use std::fmt;
use std::path::{Path, PathBuf};

/// Error reading or writing a file of a dataset or result folder.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The operating system refused an operation on `path`.
    #[error("{}: {op}: {err}", path.display())]
    Io { path: PathBuf, op: &'static str, err: std::io::Error },
    /// A line of a text file is malformed (`line` is 1-based).
    #[error("{} line {line}: {msg}", path.display())]
    Line { path: PathBuf, line: usize, msg: String },
    /// A file (or folder) is malformed or inconsistent as a whole.
    #[error("{}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
    /// A JSON file does not parse or does not match its schema.
    #[error("{}: malformed JSON: {err}", path.display())]
    Json { path: PathBuf, err: serde_json::Error },
    /// An image file cannot be decoded or encoded.
    /// (The decoder's message on one line: some end in or hold a newline.)
    #[error("{}: cannot decode image: {}", path.display(), one_line(&err.to_string()))]
    Image { path: PathBuf, err: image::ImageError },
}

/// `s` trimmed, its inner line breaks as spaces.
fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Result with [`StoreError`].
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

impl StoreError {
    pub fn io(path: impl AsRef<Path>, op: &'static str, err: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().to_path_buf(), op, err }
    }

    pub fn line(path: impl AsRef<Path>, line: usize, msg: impl fmt::Display) -> Self {
        Self::Line { path: path.as_ref().to_path_buf(), line, msg: msg.to_string() }
    }

    pub fn invalid(path: impl AsRef<Path>, msg: impl fmt::Display) -> Self {
        Self::Invalid { path: path.as_ref().to_path_buf(), msg: msg.to_string() }
    }

    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            Self::Io { path, .. }
            | Self::Line { path, .. }
            | Self::Invalid { path, .. }
            | Self::Json { path, .. }
            | Self::Image { path, .. } => path,
        }
    }
}
