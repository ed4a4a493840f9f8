//! [`ConfigIssue`]: one problem of a config file, tied to the key path it concerns.

use std::fmt;

/// One problem in a config file, tied to the key path it concerns. Every stage's
/// `validate()` returns these with the full dotted path (e.g. `pipeline.perceive.iou`), so
/// `check-config` can print one line per problem.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigIssue {
    /// Dotted key path, e.g. `rig.cameras[2].intrinsics.fx` (empty for whole-file problems).
    pub path: String,
    pub message: String,
}

impl ConfigIssue {
    pub fn new(path: impl Into<String>, message: impl Into<String>) -> Self {
        Self { path: path.into(), message: message.into() }
    }

    /// The same issue under a parent key: `perceive.iou` under `pipeline` is `pipeline.perceive.iou`.
    pub fn under(mut self, parent: &str) -> Self {
        self.path = match (parent.is_empty(), self.path.is_empty()) {
            (true, _) => self.path,
            (false, true) => parent.to_string(),
            (false, false) if self.path.starts_with('[') => format!("{parent}{}", self.path),
            (false, false) => format!("{parent}.{}", self.path),
        };
        self
    }
}

impl fmt::Display for ConfigIssue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "{}: {}", self.path, self.message)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::ConfigIssue;

    #[test]
    fn under_prefixes_key_paths() {
        assert_eq!(ConfigIssue::new("iou", "x").under("pipeline.perceive").path, "pipeline.perceive.iou");
        assert_eq!(ConfigIssue::new("[2].fx", "x").under("rig.cameras").path, "rig.cameras[2].fx");
        assert_eq!(ConfigIssue::new("", "x").under("pipeline").path, "pipeline");
        assert_eq!(ConfigIssue::new("a", "x").under("").path, "a");
        assert_eq!(ConfigIssue::new("a.b", "bad").to_string(), "a.b: bad");
    }
}
