//! Text from outside input quoted in messages: errors and events are one line, so what they
//! quote of a file or a payload must not break the line.

/// `s` with its control characters (line breaks, NUL, ESC, ...) escaped as Rust escapes them
/// (`\n`, `\u{0}`); everything else as it is.
pub fn escape_controls(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_escaped_and_nothing_else() {
        assert_eq!(escape_controls("a\nb\r\0\u{1b}[1m \"é\""), "a\\nb\\r\\u{0}\\u{1b}[1m \"é\"");
        assert_eq!(escape_controls("plain text, 3 > 2"), "plain text, 3 > 2");
    }
}
