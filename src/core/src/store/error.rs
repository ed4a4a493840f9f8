//! [`StoreError`]: the one error type of every file format in `store` and `geometry`.
//!
//! Every variant names the file it is about, and its message is one line (control characters
//! of what it quotes escaped): the cause (an
//! `io::Error`, a JSON or image decoding error) is part of the message rather than a separate
//! `source()`, so `{}` and anyhow's `{:#}` print it exactly once.

use std::fmt;
use std::path::{Path, PathBuf};

/// Error reading or writing a file of a dataset or result folder.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The operating system refused an operation on `path`.
    #[error("{}: {op}: {}", p(path), clean(err))]
    Io { path: PathBuf, op: &'static str, err: std::io::Error },
    /// A line of a text file is malformed (`line` is 1-based).
    #[error("{} line {line}: {}", p(path), clean(msg))]
    Line { path: PathBuf, line: usize, msg: String },
    /// A file (or folder) is malformed or inconsistent as a whole.
    #[error("{}: {}", p(path), clean(msg))]
    Invalid { path: PathBuf, msg: String },
    /// A JSON file does not parse or does not match its schema.
    #[error("{}: malformed JSON: {}", p(path), clean(err))]
    Json { path: PathBuf, err: serde_json::Error },
    /// An image file cannot be decoded or encoded.
    #[error("{}: cannot decode image: {}", p(path), clean(err))]
    Image { path: PathBuf, err: image::ImageError },
}

/// A cause's message on one line: trailing whitespace dropped (some decoders end theirs in
/// `\n`), other control characters escaped (a JSON error quotes the file's own text).
fn clean(e: &impl fmt::Display) -> String {
    crate::text::escape_controls(e.to_string().trim_end())
}

fn p(path: &Path) -> String {
    crate::text::escape_controls(&path.display().to_string())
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Found by `cargo fuzz run plot_json`: serde quotes an unknown key as the file spells it,
    /// line breaks included; every message stays one line.
    #[test]
    fn messages_quoting_the_file_stay_one_line() {
        let err = serde_json::from_str::<crate::store::plot::PlotInfo>("{\"pl\\nge\": 1}").unwrap_err();
        let cases = [
            StoreError::Json { path: "plot.json".into(), err },
            StoreError::invalid("a\nb.ply", "found \"x\ny\"\n"),
            StoreError::line("h.csv", 2, "cell \r\0"),
        ];
        for e in cases {
            let m = e.to_string();
            assert!(!m.contains('\n') && !m.contains('\r') && !m.contains('\0'), "{m:?}");
        }
        let m = StoreError::invalid("a\nb.ply", "found x\ny").to_string();
        assert_eq!(m, "a\\nb.ply: found x\\ny");
    }
}
