//! The one rule for ids that become an MQTT topic level (rig id, plot id) or part of a
//! `msg_id` (scan id), and for result folder names derived from them.

/// Longest id accepted in a topic or `msg_id` (rig, plot, scan), in bytes.
pub const MAX_ID_LEN: usize = 128;

/// An id that breaks the rule of [`check_id`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("invalid {what} {value:?}: {reason}")]
pub struct IdError {
    pub what: &'static str,
    pub value: String,
    pub reason: String,
}

fn allowed(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')
}

/// An id made from free text (a folder name): characters [`check_id`] refuses become `_`,
/// cut to 64 characters; `fallback` when nothing is left.
pub fn sanitize_id(s: &str, fallback: &str) -> String {
    let s: String = s.chars().map(|c| if allowed(c) { c } else { '_' }).take(64).collect();
    if s.is_empty() {
        fallback.into()
    } else {
        s
    }
}

/// Checks an id that becomes one topic level (rig id, plot id) or part of a `msg_id` (scan
/// id): 1 to [`MAX_ID_LEN`] ASCII letters, digits, `-`, `_` or `.`. This is a superset of the
/// ids `check-config` accepts, and it excludes the characters MQTT gives a meaning to (`/`,
/// `+`, `#`, NUL).
pub fn check_id(what: &'static str, value: &str) -> Result<(), IdError> {
    let bad = |reason: &str| IdError { what, value: value.to_string(), reason: reason.into() };
    if value.is_empty() {
        return Err(bad("must not be empty"));
    }
    if value.len() > MAX_ID_LEN {
        return Err(bad(&format!("longer than {MAX_ID_LEN} bytes")));
    }
    if let Some(c) = value.chars().find(|&c| !allowed(c)) {
        return Err(bad(&format!("only letters, digits, '-', '_' and '.' are allowed, found {c:?}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sanitized_ids_pass_the_check() {
        for raw in ["scan 2026/06/12", "", "ü-ä", "plot_07.v2", &"x".repeat(300)] {
            let id = sanitize_id(raw, "scan");
            assert!(check_id("id", &id).is_ok(), "{raw:?} -> {id:?}");
        }
        assert_eq!(sanitize_id("a b/c", "scan"), "a_b_c");
        assert_eq!(sanitize_id("", "scan"), "scan");
    }

    #[test]
    fn ids_with_topic_characters_are_refused() {
        for bad in ["", "a/b", "a+b", "a#b", "a b", &"x".repeat(MAX_ID_LEN + 1)] {
            assert!(check_id("plot id", bad).is_err(), "{bad:?}");
        }
        assert!(check_id("plot id", "plot_07-a.b").is_ok());
    }
}
