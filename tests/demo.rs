//! The README's first command, `wheatd demo`, end to end against a real Mosquitto: the simulated
//! `small` night of `config/demo.toml` with few training steps, `--json`. Stdout is one document
//! (`wheat3dgs.demo-report/1`) and nothing else; its summary is the one the result folder holds,
//! and its rows are the summary's rows against the means of the simulator's own `gt/heads.csv`,
//! recomputed here. What the heads measure after so few steps is not asserted (the budget in the
//! README is where accuracy is reported).

#[path = "daemon_support/mod.rs"]
mod support;

use support::*;
use wheat3dgs::daemon::demo::{DemoReport, DEMO_REPORT_SCHEMA};
use wheat3dgs::daemon::state::ScanStatus;
use wheat3dgs::publish::PlotSummary;
use wheat3dgs::store::heads::read_heads_csv;

/// Training steps: enough to run every stage, few enough for a debug build.
const STEPS: u32 = 30;

fn mean(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = v.flatten().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

#[test]
fn demo_json_reports_the_published_night_against_ground_truth() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("demo");
    let out = wheatd()
        .args(["demo", "--json", "--steps", &STEPS.to_string(), "--mqtt", &broker.url(), "--out"])
        .arg(&out_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "wheatd demo failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: DemoReport = serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("demo --json is not one report: {e}: {stdout}"));
    assert_eq!(report.schema, DEMO_REPORT_SCHEMA);
    assert_eq!(report.steps, STEPS);
    assert_eq!(report.storage.as_deref(), Some(out_dir.as_path()), "--out keeps the storage root");
    assert!(report.seconds > 0.0);

    // The scan: one plot, published, its timings.
    assert_eq!(report.scan.failed, Vec::<String>::new());
    assert_eq!(report.scan.plots.len(), 1, "{:?}", report.scan);
    let plot = &report.scan.plots[0];
    assert_eq!(plot.status, ScanStatus::Published);
    assert_eq!(
        plot.summary.as_ref(),
        Some(&report.summary),
        "the broker delivered the summary the scan made"
    );
    assert!(report.scan.timings.iter().any(|t| t.stage == "train"), "{:?}", report.scan.timings);

    // The summary is the result folder's summary.json.
    let result = out_dir.join("results").join(&report.scan.scan_id).join(&plot.plot);
    let on_disk = PlotSummary::from_json(&std::fs::read(result.join("summary.json")).unwrap()).unwrap();
    assert_eq!(on_disk, report.summary);

    // Rows against the ground truth, recomputed from the dataset's gt/heads.csv.
    let dataset = out_dir.join("scans").join(&report.scan.scan_id).join(&plot.plot);
    let truth = read_heads_csv(dataset.join("gt/heads.csv")).unwrap();
    assert_eq!(report.true_heads, truth.len());
    assert_eq!(report.true_heads, 120, "the small plot has 120 heads");
    assert_eq!(report.rows.len(), report.summary.rows.len());
    for (r, s) in report.rows.iter().zip(&report.summary.rows) {
        let heads: Vec<_> = truth.iter().filter(|h| h.row == r.row).collect();
        assert_eq!((r.row, &r.genotype, r.heads), (s.row, &s.genotype, s.n_heads));
        assert_eq!(r.true_heads, heads.len(), "row {}", r.row);
        assert_eq!(r.length_cm, s.length_cm.mean);
        assert_eq!(r.width_cm, s.width_cm.mean);
        assert_eq!(r.volume_cm3, s.volume_cm3.mean);
        let close = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => (a - b).abs() <= 1e-9 * b.abs().max(1.0),
            (a, b) => a.is_none() && b.is_none(),
        };
        assert!(close(r.true_length_cm, mean(heads.iter().map(|h| h.length_cm))), "row {}: {r:?}", r.row);
        assert!(close(r.true_width_cm, mean(heads.iter().map(|h| h.width_cm))), "row {}: {r:?}", r.row);
        assert!(close(r.true_volume_cm3, mean(heads.iter().map(|h| h.volume_cm3))), "row {}: {r:?}", r.row);
        assert!(r.true_length_cm.is_some(), "every simulated head has a length: row {}", r.row);
    }
}
