//! The `cmd/scan` command: its payload schema and validation.
//!
//! Schema (JSON, at most `mqtt.max_command_bytes` bytes — default
//! [`DEFAULT_MAX_COMMAND_BYTES`] — UTF-8):
//! ```json
//! {}                    scan every configured plot now
//! {"plot": "plot_07"}   scan one plot now
//! ```
//! `plot` is optional and, when present, a string id (letters, digits, `-`, `_`, `.`; at most
//! 128 bytes). Anything else — another type, another key, an empty or non-JSON payload, a
//! retained message (which would start a scan on every reconnect) — is rejected with a reason;
//! the publisher reports it on `events` and does not pass it on. Whether the plot exists in the
//! config is the daemon's check.

use serde::Deserialize;

use super::topics::check_id;

/// Default largest accepted `cmd/scan` payload, bytes (`mqtt.max_command_bytes`).
pub const DEFAULT_MAX_COMMAND_BYTES: usize = 64 * 1024;

/// A valid "scan now" request.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanCommand {
    /// The plot to scan; `None`: every plot.
    #[serde(default)]
    pub plot: Option<String>,
}

/// Validates a `cmd/scan` message of at most `max_bytes`; the error is the reason, one line
/// (what it quotes of the payload has its control characters escaped).
pub fn parse_scan_command(payload: &[u8], retained: bool, max_bytes: usize) -> Result<ScanCommand, String> {
    parse(payload, retained, max_bytes).map_err(|e| wheat3dgs_core::text::escape_controls(&e))
}

fn parse(payload: &[u8], retained: bool, max_bytes: usize) -> Result<ScanCommand, String> {
    if payload.len() > max_bytes {
        return Err(format!(
            "payload of {} bytes is larger than mqtt.max_command_bytes = {max_bytes}",
            payload.len()
        ));
    }
    if retained {
        return Err("retained commands are ignored (they would repeat on every reconnect)".into());
    }
    let text = std::str::from_utf8(payload).map_err(|_| "payload is not UTF-8".to_string())?;
    if text.trim().is_empty() {
        return Err("empty payload, expected a JSON object such as {} or {\"plot\": \"<id>\"}".into());
    }
    let expected = |e: &dyn std::fmt::Display| format!("expected {{}} or {{\"plot\": \"<id>\"}}: {e}");
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| expected(&e))?;
    // Serde would also read a struct from an array; the schema is an object.
    if !value.is_object() {
        return Err(expected(&"not a JSON object"));
    }
    let cmd: ScanCommand = serde_json::from_value(value).map_err(|e| expected(&e))?;
    if let Some(p) = &cmd.plot {
        check_id("plot id", p).map_err(|e| e.to_string())?;
    }
    Ok(cmd)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_commands() {
        for (payload, plot) in [
            (&b"{}"[..], None),
            (b" { } \n", None),
            (b"{\"plot\": \"plot_07\"}", Some("plot_07")),
            (b"{\"plot\": null}", None),
        ] {
            let c = parse_scan_command(payload, false, DEFAULT_MAX_COMMAND_BYTES).unwrap();
            assert_eq!(c.plot.as_deref(), plot, "{:?}", String::from_utf8_lossy(payload));
        }
    }

    #[test]
    fn invalid_commands_give_a_reason() {
        let big = format!("{{\"plot\": \"{}\"}}", "x".repeat(DEFAULT_MAX_COMMAND_BYTES));
        for (payload, needle) in [
            (&b""[..], "empty payload"),
            (b"scan", "expected {}"),
            (b"[]", "expected {}"),
            (b"{\"plot\": 3}", "expected {}"),
            (b"{\"plot\": \"p1\", \"force\": true}", "unknown field `force`"),
            (b"{\"plot\": \"../etc\"}", "invalid plot id"),
            (b"{\"plot\": \"\"}", "must not be empty"),
            (b"\xff\xfe", "not UTF-8"),
            (big.as_bytes(), "larger than mqtt.max_command_bytes = 65536"),
            (b"{\"p\\nlot\": 1}", "unknown field `p\\nlot`"),
        ] {
            let e = parse_scan_command(payload, false, DEFAULT_MAX_COMMAND_BYTES).unwrap_err();
            assert!(e.contains(needle), "{:?}: {e}", String::from_utf8_lossy(payload));
            assert!(!e.contains('\n'));
        }
        assert!(parse_scan_command(b"{}", true, 64).unwrap_err().contains("retained"));
        assert!(parse_scan_command(b"{}", false, 1).unwrap_err().contains("max_command_bytes = 1"));
    }
}
