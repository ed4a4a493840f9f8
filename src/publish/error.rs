//! [`PublishError`]: the error type of the `publish` module.
//!
//! Every message is one line that names what it is about (the URL, the topic part, the outbox
//! file); causes are part of the message rather than a separate `source()`, so `{}` and
//! anyhow's `{:#}` print them exactly once.

use std::path::PathBuf;
use std::time::Duration;

/// Error of the MQTT publishing layer.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    /// The broker URL of the config cannot be used (`url` is shown without its user info).
    #[error("invalid MQTT broker URL {url:?}: {reason}")]
    BadUrl { url: String, reason: String },
    /// An id or prefix that becomes part of a topic is not allowed there.
    #[error("invalid {what} {value:?}: {reason}")]
    BadName { what: &'static str, value: String, reason: String },
    /// The plot summary cannot be made, parsed or written.
    #[error(transparent)]
    Summary(#[from] wheat3dgs_pipeline::summary::SummaryError),
    /// A client option is out of range.
    #[error("invalid MQTT option {key}: {reason}")]
    BadOption { key: &'static str, reason: String },
    /// A payload does not satisfy its schema (e.g. progress outside 0..1).
    #[error("invalid {what} payload: {reason}")]
    BadPayload { what: &'static str, reason: String },
    /// The outbox database cannot be opened, read or written.
    #[error("outbox {}: {msg}", path.display())]
    Outbox { path: PathBuf, msg: String },
    /// `summary.json` cannot be written.
    #[error(transparent)]
    Store(#[from] crate::store::error::StoreError),
    /// [`Publisher::start`](super::Publisher::start) was called outside a Tokio runtime.
    #[error("the MQTT publisher needs a Tokio runtime; start it from within one")]
    NoRuntime,
    /// The publisher task is gone (shut down or aborted).
    #[error("the MQTT publisher task has stopped")]
    Stopped,
    /// The broker did not acknowledge a message in time.
    #[error("broker did not acknowledge {what} within {timeout:?}")]
    NotAcknowledged { what: &'static str, timeout: Duration },
}

impl From<wheat3dgs_core::ids::IdError> for PublishError {
    fn from(e: wheat3dgs_core::ids::IdError) -> Self {
        Self::BadName { what: e.what, value: e.value, reason: e.reason }
    }
}

/// Result with [`PublishError`].
pub type Result<T, E = PublishError> = std::result::Result<T, E>;

impl PublishError {
    pub(crate) fn bad_url(url: &str, reason: impl Into<String>) -> Self {
        Self::BadUrl { url: super::broker::redact_userinfo(url), reason: reason.into() }
    }

    pub(crate) fn outbox(path: impl Into<PathBuf>, msg: impl std::fmt::Display) -> Self {
        Self::Outbox { path: path.into(), msg: msg.to_string() }
    }
}
