//! Process memory as Linux reports it in `/proc/self/status` (`VmRSS` now, `VmHWM` peak);
//! `None` where that file or field is not there.

/// Resident set size now, bytes.
pub fn rss_bytes() -> Option<u64> {
    status_field("VmRSS:")
}

/// Peak resident set size of the process so far ("high water mark"), bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    status_field("VmHWM:")
}

fn status_field(key: &str) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_kb_field(&text, key)
}

/// `key   1234 kB` → `1234 * 1024`.
fn parse_kb_field(text: &str, key: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with(key))?;
    let mut it = line[key.len()..].split_whitespace();
    let v: u64 = it.next()?.parse().ok()?;
    match it.next() {
        Some("kB") => Some(v * 1024),
        _ => None,
    }
}

/// `bytes` as a short human string (`812 MiB`, `1.4 GiB`).
pub fn human_bytes(bytes: u64) -> String {
    const MIB: f64 = 1024.0 * 1024.0;
    let b = bytes as f64;
    if b >= 1024.0 * MIB {
        format!("{:.1} GiB", b / (1024.0 * MIB))
    } else {
        format!("{:.0} MiB", b / MIB)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_proc_status_fields() {
        let text = "Name:\twheatd\nVmHWM:\t  204800 kB\nVmRSS:\t  102400 kB\n";
        assert_eq!(parse_kb_field(text, "VmHWM:"), Some(200 * 1024 * 1024));
        assert_eq!(parse_kb_field(text, "VmRSS:"), Some(100 * 1024 * 1024));
        assert_eq!(parse_kb_field(text, "VmSwap:"), None);
        assert_eq!(parse_kb_field("VmRSS: 12 MB\n", "VmRSS:"), None);
        assert_eq!(human_bytes(812 * 1024 * 1024), "812 MiB");
        assert_eq!(human_bytes(3 * 1024 * 1024 * 1024 / 2), "1.5 GiB");
    }

    #[test]
    fn this_process_has_a_resident_size_on_linux() {
        if std::path::Path::new("/proc/self/status").exists() {
            let (now, peak) = (rss_bytes().unwrap(), peak_rss_bytes().unwrap());
            assert!(now > 0 && peak >= now, "rss {now} peak {peak}");
        }
    }
}
