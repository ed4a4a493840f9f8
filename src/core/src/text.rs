//! Text for people: what errors and events quote of outside input (one line: a file or a
//! payload must not break it), and figures to a number of significant digits.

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

/// `x` to `digits` significant digits (`0.0123`, `12.3`, `1230`); scientific (`1.23e7`)
/// when that would need more than 6 digits before or 4 zeros after the decimal point; `0` for
/// zero, `NaN` / `inf` as Rust writes them.
pub fn significant(x: f64, digits: usize) -> String {
    if !x.is_finite() {
        return x.to_string();
    }
    if x == 0.0 {
        return "0".to_string();
    }
    let digits = digits.max(1);
    // Round through the scientific form so the exponent is the rounded value's (0.09996 → 0.100).
    let sci = format!("{:.*e}", digits - 1, x);
    let exp: i32 = sci.rsplit('e').next().and_then(|e| e.parse().ok()).unwrap_or(0);
    let rounded: f64 = sci.parse().unwrap_or(x);
    if !(-4..6).contains(&exp) {
        return sci;
    }
    let decimals = usize::try_from(digits as i32 - 1 - exp).unwrap_or(0);
    format!("{rounded:.decimals$}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn significant_digits_as_a_reader_counts_them() {
        for (x, d, want) in [
            (12.345, 3, "12.3"),
            (1234.5, 3, "1230"),
            (9.996, 3, "10.0"),
            (0.0, 3, "0"),
            (-4.5678, 3, "-4.57"),
            (0.000_123_45, 3, "0.000123"),
            (1.234e-5, 3, "1.23e-5"),
            (2.5e7, 3, "2.50e7"),
            (0.012345678, 4, "0.01235"),
            (0.1, 4, "0.1000"),
            (999.96, 4, "1000"),
            (9.99996, 4, "10.00"),
            (12346.0, 4, "12350"),
            (f64::NAN, 4, "NaN"),
        ] {
            assert_eq!(significant(x, d), want, "{x} to {d}");
        }
    }

    #[test]
    fn control_characters_are_escaped_and_nothing_else() {
        assert_eq!(escape_controls("a\nb\r\0\u{1b}[1m \"é\""), "a\\nb\\r\\u{0}\\u{1b}[1m \"é\"");
        assert_eq!(escape_controls("plain text, 3 > 2"), "plain text, 3 > 2");
    }
}
