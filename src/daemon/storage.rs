//! Disk space: free space of the storage root, what one plot scan needs, and the retention
//! policy for raw frames (results are kept forever).
//!
//! Retention prunes the `images/` folder of a dataset (the raw frames; cameras, plot and
//! capture metadata stay), and `rejected/` (the frames the quality gate left out) with it, when its plot scan is published (or failed/refused) and either it is
//! older than `storage.keep_nights` days or the raw frames of all scans take more than
//! `storage.raw_budget_gb` (oldest first). Scans with work left are never pruned.

use std::path::Path;

use super::state::{ScanStatus, StateDb};
use super::Ctx;
use crate::config::Config;

/// `bytes` in decimal units with the figures showing (`812 B`, `3.4 kB`, `45.0 MB`, `12.30 GB`,
/// `2.10 TB`), as disk sizes and `storage.min_free_gb` are stated.
pub fn human_bytes(bytes: u64) -> String {
    let b = bytes as f64;
    match bytes {
        0..1_000 => format!("{bytes} B"),
        1_000..1_000_000 => format!("{:.1} kB", b / 1e3),
        1_000_000..1_000_000_000 => format!("{:.1} MB", b / 1e6),
        1_000_000_000..1_000_000_000_000 => format!("{:.2} GB", b / 1e9),
        _ => format!("{:.2} TB", b / 1e12),
    }
}

/// Free bytes available to the daemon on the file system of `path`.
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    let s = rustix::fs::statvfs(path).map_err(std::io::Error::from)?;
    Ok(s.f_bavail.saturating_mul(s.f_frsize))
}

/// Upper bound of the bytes one plot scan writes: every frame as uncompressed RGB plus 10 %.
pub fn scan_bytes_estimate(cfg: &Config) -> u64 {
    let per_position: u64 = cfg
        .rig
        .cameras
        .iter()
        .map(|c| u64::from(c.intrinsics.width) * u64::from(c.intrinsics.height) * 3)
        .sum();
    let positions = cfg.plots.iter().map(|p| p.positions.len() as u64).max().unwrap_or(3);
    per_position * positions * 11 / 10
}

/// Bytes of the files under `dir` (0 when it does not exist).
pub fn dir_bytes(dir: &Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(dir) else { return 0 };
    rd.flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_bytes(&e.path()),
            Ok(_) => e.metadata().map_or(0, |m| m.len()),
            Err(_) => 0,
        })
        .sum()
}

/// Applies the retention policy of the config once; returns the plot scans pruned.
pub(crate) fn apply_retention(ctx: &Ctx) -> Vec<(String, String)> {
    let s = &ctx.cfg.storage;
    prune_raw(&super::lock(&ctx.db), s.keep_nights, s.raw_budget_gb, jiff::Timestamp::now())
}

/// The retention policy at `now`: deletes `images/` of finished plot scans older than
/// `keep_nights` days, and of the oldest finished ones while all raw frames together exceed
/// `raw_budget_gb`. Returns the (scan, plot) pairs pruned, oldest first.
pub fn prune_raw(
    db: &StateDb,
    keep_nights: u32,
    raw_budget_gb: Option<f64>,
    now: jiff::Timestamp,
) -> Vec<(String, String)> {
    let Ok(scans) = db.plot_scans() else { return Vec::new() };
    let keep = jiff::SignedDuration::from_hours(24 * i64::from(keep_nights));
    let mut candidates: Vec<_> = scans
        .into_iter()
        .filter(|s| {
            !s.raw_pruned
                && matches!(s.status, ScanStatus::Published | ScanStatus::Failed | ScanStatus::Refused)
        })
        .collect();
    // Oldest first, by parsed time (text order is time order only for fixed-width timestamps).
    candidates.sort_by_key(|s| (s.created_at.parse::<jiff::Timestamp>().ok(), s.scan_id.clone()));
    let raw_bytes = |ds: &std::path::Path| dir_bytes(&ds.join("images")) + dir_bytes(&ds.join("rejected"));
    let mut raw_total: u64 = candidates.iter().map(|s| raw_bytes(&s.dataset)).sum();
    let budget = raw_budget_gb.map(|g| (g * 1e9) as u64);
    let mut pruned = Vec::new();
    for s in candidates {
        let age_ok = s.created_at.parse::<jiff::Timestamp>().is_ok_and(|t| now.duration_since(t) > keep);
        let over_budget = budget.is_some_and(|b| raw_total > b);
        if !(age_ok || over_budget) {
            continue;
        }
        let images = s.dataset.join("images");
        let bytes = raw_bytes(&s.dataset);
        match std::fs::remove_dir_all(s.dataset.join("rejected")) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(path = %s.dataset.display(), error = %e, "retention: cannot delete rejected frames")
            }
        }
        match std::fs::remove_dir_all(&images) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(path = %images.display(), error = %e, "retention: cannot delete raw frames");
                continue;
            }
        }
        raw_total = raw_total.saturating_sub(bytes);
        if db.set_raw_pruned(&s.scan_id, &s.plot_id).is_ok() {
            tracing::info!(scan_id = %s.scan_id, plot = %s.plot_id, mb = bytes as f64 / 1e6, "retention: raw frames pruned");
            pruned.push((s.scan_id, s.plot_id));
        }
    }
    pruned
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Guards the disk refusal's figures: small sizes read in kB/MB, never "0.00 GB".
    #[test]
    fn human_bytes_shows_the_figures_of_small_and_large_sizes() {
        for (b, s) in [
            (0, "0 B"),
            (999, "999 B"),
            (3_400, "3.4 kB"),
            (45_000_000, "45.0 MB"),
            (12_300_000_000, "12.30 GB"),
            (2_100_000_000_000, "2.10 TB"),
        ] {
            assert_eq!(human_bytes(b), s);
        }
    }

    #[test]
    fn free_bytes_of_a_temp_dir_is_positive_and_missing_paths_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        assert!(free_bytes(dir.path()).unwrap() > 0);
        assert!(free_bytes(&dir.path().join("missing")).is_err());
    }

    /// Guards the retention policy: age and budget prune finished scans only, oldest first,
    /// and keep everything but `images/`.
    #[test]
    fn retention_prunes_old_and_over_budget_raw_frames_of_finished_scans_only() {
        let dir = tempfile::tempdir().unwrap();
        let db = StateDb::open(dir.path().join("state/wheatd.sqlite")).unwrap();
        let mut datasets = Vec::new();
        for (i, status) in
            [ScanStatus::Published, ScanStatus::Failed, ScanStatus::Captured].into_iter().enumerate()
        {
            let ds = dir.path().join(format!("scans/s{i}/p"));
            std::fs::create_dir_all(ds.join("images")).unwrap();
            std::fs::write(ds.join("images/a.png"), vec![0u8; 1000]).unwrap();
            std::fs::write(ds.join("plot.json"), "{}").unwrap();
            if i == 0 {
                // The quality gate's rejected frames go with the raw frames.
                std::fs::create_dir_all(ds.join("rejected")).unwrap();
                std::fs::write(ds.join("rejected/p1_c01.png"), vec![0u8; 100]).unwrap();
            }
            db.create_plot_scan(&format!("s{i}"), "p", &ds, &dir.path().join("r")).unwrap();
            db.set_status(&format!("s{i}"), "p", status, None).unwrap();
            datasets.push(ds);
            std::thread::sleep(std::time::Duration::from_millis(5)); // distinct created_at
        }
        let now = jiff::Timestamp::now();
        // Young and within budget: nothing.
        assert!(prune_raw(&db, 7, Some(1.0), now).is_empty());
        // Over a 1.5 kB budget (2.1 kB of finished scans): the oldest goes, then it fits.
        assert_eq!(prune_raw(&db, 7, Some(1.5e-6), now), [("s0".to_string(), "p".to_string())]);
        assert!(!datasets[0].join("images").exists() && datasets[0].join("plot.json").exists());
        assert!(!datasets[0].join("rejected").exists());
        assert!(datasets[1].join("images/a.png").exists());
        // Eight days later with keep_nights = 7: the other finished one goes, the one with
        // work left stays until it is finished.
        let later = now.checked_add(jiff::SignedDuration::from_hours(24 * 8)).unwrap();
        assert_eq!(prune_raw(&db, 7, None, later), [("s1".to_string(), "p".to_string())]);
        assert!(datasets[2].join("images/a.png").exists(), "work left: kept");
        db.set_status("s2", "p", ScanStatus::Published, None).unwrap();
        assert_eq!(prune_raw(&db, 7, None, later).len(), 1);
        assert!(db.plot_scans().unwrap().iter().all(|s| s.raw_pruned));
    }

    #[test]
    fn dir_bytes_sums_nested_files() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("a/b")).unwrap();
        std::fs::write(dir.path().join("a/x"), [0u8; 10]).unwrap();
        std::fs::write(dir.path().join("a/b/y"), [0u8; 5]).unwrap();
        assert_eq!(dir_bytes(dir.path()), 15);
        assert_eq!(dir_bytes(&dir.path().join("none")), 0);
    }
}
