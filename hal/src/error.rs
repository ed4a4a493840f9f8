//! Errors of the hardware layer: one [`HalError`] type whose [`ErrorKind`] callers match on
//! (embedded-hal style), and [`ConfigIssue`], one problem found by a config `validate()`.
//!
//! Every backend maps its native failures onto the same small set of kinds so the daemon's
//! retry policy can be written once: `Timeout` and `Incomplete` are worth retrying at once,
//! `Disconnected` after a back-off, the rest are not.

use std::error::Error as StdError;
use std::fmt;
use std::sync::Arc;

/// What went wrong, coarsely; stable for `match`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// Nothing arrived (a frame, a motion completion) within the allowed time.
    Timeout,
    /// The device is not reachable (unplugged, powered off, lost on the network).
    Disconnected,
    /// A frame arrived but its payload is incomplete or failed its integrity check.
    Incomplete,
    /// The device or backend does not offer this operation or value.
    NotSupported,
    /// A setting, request or call order the device rejects (out of range, not armed, ...).
    InvalidConfig,
    /// A replay source has served all its frames; retrying cannot help.
    EndOfData,
    /// Anything else (drive faults, I/O errors, frame-source failures).
    Other,
}

impl ErrorKind {
    /// Lower-case name, as used in messages and event payloads.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorKind::Timeout => "timeout",
            ErrorKind::Disconnected => "disconnected",
            ErrorKind::Incomplete => "incomplete",
            ErrorKind::NotSupported => "not supported",
            ErrorKind::InvalidConfig => "invalid config",
            ErrorKind::EndOfData => "end of data",
            ErrorKind::Other => "error",
        }
    }
}

impl fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An error from a camera, a rig or a frame source: a [`kind`](HalError::kind), a readable
/// message naming the device and what was expected, and optionally the underlying cause.
#[derive(Clone, Debug, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct HalError {
    kind: ErrorKind,
    message: String,
    #[source]
    source: Option<Arc<dyn StdError + Send + Sync + 'static>>,
}

impl HalError {
    /// A new error of `kind` with `message`.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        HalError { kind, message: message.into(), source: None }
    }

    /// The same error with `source` attached as its cause.
    pub fn with_source(mut self, source: impl StdError + Send + Sync + 'static) -> Self {
        self.source = Some(Arc::new(source));
        self
    }

    /// What kind of failure this is.
    pub fn kind(&self) -> ErrorKind {
        self.kind
    }

    /// The message, without the kind prefix.
    pub fn message(&self) -> &str {
        &self.message
    }

    /// Shorthand for `HalError::new(ErrorKind::Timeout, message)`.
    pub fn timeout(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Timeout, message)
    }

    /// Shorthand for `HalError::new(ErrorKind::Disconnected, message)`.
    pub fn disconnected(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Disconnected, message)
    }

    /// Shorthand for `HalError::new(ErrorKind::Incomplete, message)`.
    pub fn incomplete(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Incomplete, message)
    }

    /// Shorthand for `HalError::new(ErrorKind::NotSupported, message)`.
    pub fn not_supported(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::NotSupported, message)
    }

    /// Shorthand for `HalError::new(ErrorKind::InvalidConfig, message)`.
    pub fn invalid_config(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::InvalidConfig, message)
    }

    /// Shorthand for `HalError::new(ErrorKind::EndOfData, message)`.
    pub fn end_of_data(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::EndOfData, message)
    }

    /// Shorthand for `HalError::new(ErrorKind::Other, message)`.
    pub fn other(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Other, message)
    }

    /// An `InvalidConfig` error listing every issue, for constructors that validate a config.
    pub fn from_issues(what: &str, issues: &[ConfigIssue]) -> Self {
        let list: Vec<String> = issues.iter().map(ToString::to_string).collect();
        Self::invalid_config(format!("{what}: {}", list.join("; ")))
    }
}

/// One problem found by a config's `validate()`: the key path (relative to the struct that
/// was validated, e.g. `timeout_rate`) and what is wrong with its value. The workspace's one
/// config-issue type, from `wheat3dgs-core`.
pub use wheat3dgs_core::ConfigIssue;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_has_kind_and_message_and_source_is_chained() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = HalError::other("reading /x/p1_c01.png").with_source(io);
        assert_eq!(e.kind(), ErrorKind::Other);
        assert_eq!(e.to_string(), "error: reading /x/p1_c01.png");
        let src = e.source().map(ToString::to_string);
        assert_eq!(src.as_deref(), Some("no such file"));
        let t = HalError::timeout("cam c01: no frame within 100 ms");
        assert_eq!(t.to_string(), "timeout: cam c01: no frame within 100 ms");
        assert!(t.source().is_none());
    }

    #[test]
    fn shorthands_set_their_kind() {
        let cases = [
            (HalError::timeout("x"), ErrorKind::Timeout),
            (HalError::disconnected("x"), ErrorKind::Disconnected),
            (HalError::incomplete("x"), ErrorKind::Incomplete),
            (HalError::not_supported("x"), ErrorKind::NotSupported),
            (HalError::invalid_config("x"), ErrorKind::InvalidConfig),
            (HalError::end_of_data("x"), ErrorKind::EndOfData),
            (HalError::other("x"), ErrorKind::Other),
        ];
        for (e, k) in cases {
            assert_eq!(e.kind(), k);
            assert_eq!(e.message(), "x");
        }
    }

    #[test]
    fn issue_prefixing_builds_key_paths() {
        let i = ConfigIssue::new("timeout_rate", "must be in [0, 1], found 2");
        assert_eq!(i.clone().under("").path, "timeout_rate");
        let p = i.under("cameras.faults");
        assert_eq!(p.path, "cameras.faults.timeout_rate");
        assert_eq!(p.to_string(), "cameras.faults.timeout_rate: must be in [0, 1], found 2");
        let e = HalError::from_issues("mock camera c01", &[p]);
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        assert!(e.message().contains("cameras.faults.timeout_rate"));
    }
}
