//! A season, not a night (issue 20): the simulated plot grows from night to night, the
//! daemon keeps every night, `wheatd season` prints the trajectories (text, JSON, CSV, report)
//! and the daemon publishes the retained `plot/<id>/season` document after each night.
//!
//! - `the_season_of_exact_measurements_is_the_true_trajectory_and_a_fault_is_flagged`: ten
//!   nights of `tiny` (and of `small`) measured exactly (the simulator's own heads through the
//!   phenotype row summaries, the path a measured head takes): every mean equals the truth
//!   trajectory to 1e-9, real growth (emergence, heads joining a row at 40 % of their size) is
//!   never flagged, and a night read 35 % short is.
//! - `a_simulated_season_through_the_daemon`: four runs of the simulated `tiny` rig with
//!   `advance_nightly` (one refused for disk space), real Mosquitto: each night's dataset holds
//!   that night's true heads; the season has the four nights in order with the refused one
//!   skipped; the retained MQTT document equals `wheatd season --json`; CSV, report and the bad
//!   inputs. Processing runs few training steps: what is tested is the record, not the
//!   measurement (tiny is too small to measure, see tests/daemon_support's `check_summary`).

#[path = "daemon_support/mod.rs"]
mod support;

use std::path::Path;
use std::process::Command;

use support::*;
use time::OffsetDateTime;
use wheat3dgs::pipeline::season::{Flag, NightInput, NightResult, NightStatus, PlotSeason};
use wheat3dgs::pipeline::summary::{PlotSummary, Quality, SummaryInput};
use wheat3dgs::sim::{Preset, Scene};

const PLOT: &str = "sim-tiny-5";

/// The summary of `scene`'s true heads, as the pipeline makes it from measured ones.
fn exact_summary(scene: &Scene, night: u32, scale_length: f64) -> PlotSummary {
    let mut heads = scene.head_records(&wheat3dgs::sim::scene::VisibilityTally::default());
    for h in heads.iter_mut() {
        h.length_cm = h.length_cm.map(|l| l * scale_length);
    }
    let rows = wheat3dgs::phenotype::rows::row_summaries(&heads, Some(&scene.plot));
    let anova = wheat3dgs::phenotype::rows::anova_by_trait(&heads);
    PlotSummary::new(SummaryInput {
        rig_id: "rig",
        scan_id: &format!("n{night:02}"),
        plot_id: "p",
        captured_at: OffsetDateTime::UNIX_EPOCH + time::Duration::days(i64::from(night)),
        n_views: 36,
        rows: &rows,
        anova: &anova,
        quality: Quality::default(),
        warnings: vec![],
    })
    .unwrap()
}

#[test]
fn the_season_of_exact_measurements_is_the_true_trajectory_and_a_fault_is_flagged() {
    for (preset, seed) in [(Preset::Tiny, 5), (Preset::Small, 3)] {
        let nights: Vec<u32> = (0..10).collect();
        let truth = Scene::truth_trajectory(preset, seed, &nights);
        let inputs = |fault: Option<u32>| -> Vec<NightInput> {
            nights
                .iter()
                .map(|&n| {
                    let scene = Scene::generate_night(preset, seed, n);
                    let scale = if Some(n) == fault { 0.65 } else { 1.0 };
                    NightInput {
                        scan_id: format!("n{n:02}"),
                        started_at: OffsetDateTime::UNIX_EPOCH + time::Duration::days(i64::from(n)),
                        trigger: "schedule".into(),
                        result: NightResult::Measured(Box::new(exact_summary(&scene, n, scale))),
                    }
                })
                .collect()
        };
        let season = PlotSeason::build("rig", "p", &inputs(None)).unwrap();
        assert_eq!(season.nights.len(), 10);
        for (k, t) in truth.iter().enumerate() {
            for g in &t.genotypes {
                let row = season.rows.iter().find(|r| r.row == g.row).expect("every row in the season");
                let p = &row.length_cm[k];
                assert_eq!(p.n_heads, g.n_heads, "{preset} night {k} row {}", g.row);
                match (p.mean, g.length_cm.mean) {
                    (Some(a), Some(b)) => {
                        assert!((a - b).abs() < 1e-9 * b, "{preset} night {k} row {}: {a} vs {b}", g.row)
                    }
                    (a, b) => assert_eq!(a.is_some(), b.is_some(), "{preset} night {k} row {}", g.row),
                }
                let w = &row.width_cm[k];
                if let (Some(a), Some(b)) = (w.mean, g.width_cm.mean) {
                    assert!((a - b).abs() < 1e-9 * b);
                }
            }
        }
        // Growth is not a fault: nothing is flagged on the true curves.
        for r in &season.rows {
            for t in wheat3dgs::phenotype::Trait::ALL {
                let flagged: Vec<u32> =
                    r.points(t).iter().filter(|p| p.flags.contains(&Flag::Jump)).map(|p| p.night).collect();
                assert!(
                    flagged.is_empty(),
                    "{preset} row {} {t:?}: true growth flagged on nights {flagged:?}: {:?}",
                    r.row,
                    r.points(t)
                        .iter()
                        .map(|p| (p.night, p.n_heads, p.mean, p.se, p.expected))
                        .collect::<Vec<_>>()
                );
            }
        }
        // A night read 35 % short (night index 7 → night number 8) is flagged in every row
        // measured with enough heads that night.
        let faulty = PlotSeason::build("rig", "p", &inputs(Some(7))).unwrap();
        let mut flagged = 0;
        for r in &faulty.rows {
            for p in &r.length_cm {
                if p.flags.contains(&Flag::Jump) {
                    assert_eq!(p.night, 8, "{preset} row {}: only the faulty night", r.row);
                    flagged += 1;
                }
            }
        }
        assert!(faulty.nights[7].flags.contains(&Flag::Jump), "{preset}: the faulty night itself is flagged");
        assert!(
            season.nights.iter().all(|n| !n.flags.contains(&Flag::Jump)),
            "{preset}: no night flagged on the truth"
        );
        let measured_rows = faulty.rows.iter().filter(|r| r.length_cm[7].n_heads >= 3).count();
        assert!(
            flagged >= measured_rows.min(faulty.rows.len()) * 2 / 3,
            "{preset}: {flagged} of {measured_rows} rows flagged"
        );
    }
}

/// Every run finished and no plot scan with work left.
fn all_done(db: &rusqlite::Connection) -> bool {
    count(db, "SELECT count(*) FROM runs WHERE finished_at IS NULL") == 0
        && count(
            db,
            "SELECT count(*) FROM plot_scans WHERE status IN ('capturing', 'captured', 'processing', 'processed')",
        ) == 0
}

fn stop(daemon: &mut std::process::Child) {
    assert!(Command::new("kill").args(["-TERM", &daemon.id().to_string()]).status().unwrap().success());
    assert!(daemon.wait().unwrap().success(), "SIGTERM: clean exit");
}

fn season_cli(config: &Path, extra: &[&str]) -> std::process::Output {
    wheatd().args(["season", "--config"]).arg(config).args(extra).output().unwrap()
}

/// The retained message of `topic` (waits up to 10 s for one).
fn retained(port: u16, topic: &str) -> serde_json::Value {
    let out = Command::new("mosquitto_sub")
        .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-t", topic, "-C", "1", "-W", "10"])
        .output()
        .expect("mosquitto_sub (Debian package mosquitto-clients)");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("retained {topic}: {e}: {:?}", out))
}

#[test]
fn a_simulated_season_through_the_daemon() {
    let broker = Broker::start();
    let port: u16 = broker.url().rsplit(':').next().unwrap().parse().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("steps = 200", "steps = 10")
        .replace("[simulation]\n", "[simulation]\nnight = 1\nadvance_nightly = true\n");
    std::fs::write(&config, &text).unwrap();
    let log = dir.path().join("wheatd.log");

    // Before the daemon ever ran: a one-line error, exit 1.
    let out = season_cli(&config, &[]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no state database") && err.trim().lines().count() == 1, "{err}");

    let mut daemon = start_daemon(&config, &log);
    wait_for("state database", WAIT, || dir.path().join("store/state/wheatd.sqlite").exists());
    let db = state_db(dir.path());
    let mut scans = Vec::new();
    for night in 0..4 {
        if night == 1 {
            // Night 2 is refused for disk space: a skipped night.
            stop(&mut daemon);
            std::fs::write(&config, text.replace("min_free_gb = 0.0", "min_free_gb = 1000000.0")).unwrap();
            daemon = start_daemon(&config, &log);
        }
        if night == 2 {
            stop(&mut daemon);
            std::fs::write(&config, &text).unwrap();
            daemon = start_daemon(&config, &log);
        }
        scans.push(request_scan(port, &db));
        wait_for("the night done", WAIT, || all_done(&db));
        if night == 1 {
            // A night without a summary updates the retained season too.
            let topic = format!("{PREFIX}/plot/{PLOT}/season");
            wait_for("the skipped night published", WAIT, || {
                retained(port, &topic)["nights"].as_array().is_some_and(|n| n.len() == 2)
            });
            let doc = retained(port, &topic);
            assert_eq!(doc["nights"][1]["status"], "skipped", "{doc}");
        }
    }

    // Each captured night's dataset holds that night's true heads: the plot grew.
    let truth = Scene::truth_trajectory(Preset::Tiny, 5, &[1, 2, 3, 4]);
    for (k, scan) in scans.iter().enumerate() {
        let heads = dir.path().join(format!("store/scans/{scan}/{PLOT}/gt/heads.csv"));
        if k == 1 {
            assert!(!heads.exists(), "the refused night captured nothing");
            continue;
        }
        let gt = wheat3dgs::store::heads::read_heads_csv(&heads).unwrap();
        let want: usize = truth[k].genotypes.iter().map(|g| g.n_heads).sum();
        assert_eq!(gt.len(), want, "night {} heads", k + 1);
        let mean_len = gt.iter().filter_map(|h| h.length_cm).sum::<f64>() / gt.len() as f64;
        let want_len = truth[k]
            .genotypes
            .iter()
            .filter_map(|g| g.length_cm.mean.map(|m| m * g.n_heads as f64))
            .sum::<f64>()
            / want as f64;
        assert!((mean_len - want_len).abs() < 1e-6 * want_len, "night {}: {mean_len} vs {want_len}", k + 1);
    }
    assert!(
        truth[3].genotypes.iter().map(|g| g.n_heads).sum::<usize>()
            > truth[0].genotypes.iter().map(|g| g.n_heads).sum::<usize>()
    );

    // The season, as JSON.
    let out = season_cli(&config, &["--plot", PLOT, "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cli: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let season = &cli[0];
    assert_eq!(season["schema"], "wheat3dgs.plot-season/1");
    let nights = season["nights"].as_array().unwrap();
    let ids: Vec<&str> = nights.iter().map(|n| n["scan_id"].as_str().unwrap()).collect();
    assert_eq!(ids, scans.iter().map(String::as_str).collect::<Vec<_>>());
    let status: Vec<&str> = nights.iter().map(|n| n["status"].as_str().unwrap()).collect();
    assert_eq!(status, ["measured", "skipped", "measured", "measured"]);
    assert!(nights[1]["reasons"][0].as_str().unwrap().contains("disk low"), "{}", nights[1]);
    assert_eq!(season["rows"].as_array().unwrap().len(), 6);
    for r in season["rows"].as_array().unwrap() {
        assert_eq!(r["length_cm"].as_array().unwrap().len(), 4);
        assert_eq!(r["length_cm"][1]["flags"], serde_json::json!(["skipped"]));
    }
    let typed = PlotSeason::from_json(&serde_json::to_vec(season).unwrap()).unwrap();
    assert_eq!(typed.nights[1].status, NightStatus::Skipped);

    // The retained document after the last night is the same season.
    let doc = retained(port, &format!("{PREFIX}/plot/{PLOT}/season"));
    assert_eq!(&doc, season, "retained season = wheatd season --json");
    assert_eq!(doc["msg_id"], format!("sim-rig:{}:{PLOT}:season", scans[3]));

    // CSV: a header and one line per row, trait and night.
    let out = season_cli(&config, &["--csv"]);
    assert!(out.status.success());
    let csv = String::from_utf8(out.stdout).unwrap();
    assert!(csv.starts_with("plot_id,night,scan_id,"), "{csv}");
    assert_eq!(csv.lines().count(), 1 + 6 * 3 * 4);
    assert_eq!(csv.lines().filter(|l| l.contains(",skipped,")).count(), 6 * 3);

    // The text table and the report.
    let report = dir.path().join("season-report");
    let out = season_cli(&config, &["--report", report.to_str().unwrap()]);
    assert!(out.status.success());
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(table.contains(&format!("plot {PLOT} — 4 nights")) && table.contains("skipped"), "{table}");
    let html = std::fs::read_to_string(report.join("season.html")).unwrap();
    assert!(html.contains(&scans[1]) && html.contains("data:image/png;base64,"));
    assert!(report.join(format!("season-{PLOT}.png")).exists());

    // Bad inputs: an unknown plot; --json with --csv.
    let out = season_cli(&config, &["--plot", "nowhere"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"nowhere\" has never been scanned") && err.contains(PLOT), "{err}");
    assert_eq!(season_cli(&config, &["--json", "--csv"]).status.code(), Some(2));
    stop(&mut daemon);
}
