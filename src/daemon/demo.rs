//! `wheatd demo`: one simulated night of the `small` plot of `config/demo.toml` (mock rig, mock
//! cameras fed by the simulator), published to an MQTT broker — the one given with `--mqtt`,
//! or an embedded `rumqttd` on 127.0.0.1 (cargo feature `embedded-broker`). A subscriber
//! prints every message as a dashboard would see it; at the end a table compares the per-row
//! traits of the published summary with the simulator's ground truth.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};

use super::{run, DaemonError, Mode, StartOptions};
use crate::config::Config;
use crate::publish::{PlotSummary, Topics};
use crate::store::heads::{read_heads_csv, HeadRecord};

/// The demo's config (cameras of the simulated rig at the `small` resolution).
pub const DEMO_CONFIG: &str = include_str!("../../config/demo.toml");

/// Where the demo's lines go (the CLI prints them; the library never prints).
pub type LineSink = std::sync::Arc<dyn Fn(&str) + Send + Sync>;

/// Options of the demo.
#[derive(Clone)]
pub struct DemoOptions {
    /// Broker URL; `None`: the embedded broker.
    pub mqtt_url: Option<String>,
    /// Storage root to keep (default: a temporary folder, deleted at the end).
    pub out: Option<PathBuf>,
    /// Training steps (default: [`DEMO_STEPS`]).
    pub steps: Option<u32>,
    /// Receives every line of the demo's output: each MQTT message as a subscriber sees it,
    /// then the traits table and the stage timings.
    pub say: LineSink,
}

/// Training steps of the demo unless `--steps` says otherwise: long enough to show a trained
/// model and the whole chain, short enough for a 2-core machine (the demo config's own
/// `pipeline.steps` is what a real night would use).
pub const DEMO_STEPS: u32 = 500;

fn free_port() -> Result<u16, DaemonError> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(DaemonError::Runtime)
}

#[cfg(feature = "embedded-broker")]
fn start_embedded_broker() -> Result<String, DaemonError> {
    let port = free_port()?;
    let text = format!(
        "id = 0\n[router]\nid = 0\nmax_connections = 100\nmax_outgoing_packet_count = 200\n\
         max_segment_size = 10485760\nmax_segment_count = 10\n\
         [v4.1]\nname = \"v4-1\"\nlisten = \"127.0.0.1:{port}\"\nnext_connection_delay_ms = 1\n\
         [v4.1.connections]\nconnection_timeout_ms = 60000\nmax_payload_size = 1048576\n\
         max_inflight_count = 100\ndynamic_filters = true\n"
    );
    let config: rumqttd::Config =
        toml::from_str(&text).map_err(|e| DaemonError::Failed(format!("embedded broker config: {e}")))?;
    let mut broker = rumqttd::Broker::new(config);
    std::thread::Builder::new()
        .name("embedded-broker".into())
        .spawn(move || {
            if let Err(e) = broker.start() {
                tracing::error!(error = %e, "embedded broker stopped");
            }
        })
        .map_err(DaemonError::Runtime)?;
    for _ in 0..200 {
        if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return Ok(format!("mqtt://127.0.0.1:{port}"));
        }
        std::thread::sleep(Duration::from_millis(25));
    }
    Err(DaemonError::Failed(format!("the embedded broker did not listen on 127.0.0.1:{port} within 5 s")))
}

#[cfg(not(feature = "embedded-broker"))]
fn start_embedded_broker() -> Result<String, DaemonError> {
    Err(DaemonError::Usage(
        "this wheatd has no embedded broker: pass --mqtt mqtt://host:port, or build with `--features embedded-broker`"
            .into(),
    ))
}

/// Schema of [`DemoReport`].
pub const DEMO_REPORT_SCHEMA: &str = "wheat3dgs.demo-report/1";

/// What the demo measured, as `wheatd demo --json` prints it: the scan, the summary the
/// subscriber received from the broker, and its rows against the simulator's ground truth.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DemoReport {
    /// [`DEMO_REPORT_SCHEMA`].
    pub schema: String,
    /// Training steps of the night.
    pub steps: u32,
    pub scan: super::ScanReportDoc,
    /// The `plot/<id>/summary` payload as the broker delivered it.
    pub summary: PlotSummary,
    /// Heads in the simulated plot (`gt/heads.csv`).
    pub true_heads: usize,
    /// The summary's rows against the ground truth, in the summary's order.
    pub rows: Vec<DemoRow>,
    /// Wall-clock seconds of the whole demo.
    pub seconds: f64,
    /// The storage root (scans, results, state) when kept with `--out`; `null` when it was a
    /// temporary folder, removed at the end.
    pub storage: Option<PathBuf>,
}

/// One row (genotype): the published means against the means of its ground-truth heads.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DemoRow {
    pub row: u32,
    pub genotype: String,
    /// Heads measured in the row.
    pub heads: usize,
    /// Heads of the row in the simulated plot.
    pub true_heads: usize,
    pub length_cm: Option<f64>,
    pub true_length_cm: Option<f64>,
    pub width_cm: Option<f64>,
    pub true_width_cm: Option<f64>,
    pub volume_cm3: Option<f64>,
    pub true_volume_cm3: Option<f64>,
}

/// The summary's rows against the means of the ground-truth heads of the same row.
pub fn compare_rows(summary: &PlotSummary, truth: &[HeadRecord]) -> Vec<DemoRow> {
    summary
        .rows
        .iter()
        .map(|r| {
            let hs: Vec<&HeadRecord> = truth.iter().filter(|h| h.row == r.row).collect();
            let mean = |f: fn(&HeadRecord) -> Option<f64>| {
                let v: Vec<f64> = hs.iter().filter_map(|h| f(h)).collect();
                (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
            };
            DemoRow {
                row: r.row,
                genotype: r.genotype.clone(),
                heads: r.n_heads,
                true_heads: hs.len(),
                length_cm: r.length_cm.mean,
                true_length_cm: mean(|h| h.length_cm),
                width_cm: r.width_cm.mean,
                true_width_cm: mean(|h| h.width_cm),
                volume_cm3: r.volume_cm3.mean,
                true_volume_cm3: mean(|h| h.volume_cm3),
            }
        })
        .collect()
}

/// The final table: estimated against true per-row means.
pub fn traits_table(rows: &[DemoRow]) -> String {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
    let mut out = String::new();
    out.push_str(&format!(
        "{:<4} {:<10} {:>9} {:>17} {:>17} {:>19}\n",
        "row", "genotype", "heads", "length cm est/gt", "width cm est/gt", "volume cm3 est/gt"
    ));
    for r in rows {
        out.push_str(&format!(
            "{:<4} {:<10} {:>4}/{:<4} {:>8}/{:<8} {:>8}/{:<8} {:>9}/{:<9}\n",
            r.row,
            r.genotype,
            r.heads,
            r.true_heads,
            f(r.length_cm),
            f(r.true_length_cm),
            f(r.width_cm),
            f(r.true_width_cm),
            f(r.volume_cm3),
            f(r.true_volume_cm3)
        ));
    }
    out
}

/// A subscriber printing every message under the rig's prefix; returns the summaries seen.
async fn subscribe(
    url: &str,
    topics: &Topics,
    say: LineSink,
) -> Result<(AsyncClient, tokio::sync::mpsc::UnboundedReceiver<(String, Vec<u8>)>), DaemonError> {
    let b = crate::publish::BrokerUrl::parse(url)?;
    let mut o = MqttOptions::new(format!("wheatd-demo-viewer-{}", free_port()?), b.host.clone(), b.port);
    o.set_keep_alive(Duration::from_secs(10)).set_max_packet_size(1 << 20, 1 << 20);
    let (client, mut el) = AsyncClient::new(o, 32);
    client
        .subscribe(topics.all_filter(), QoS::AtLeastOnce)
        .await
        .map_err(|e| DaemonError::Failed(format!("demo subscriber: {e}")))?;
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    tokio::spawn(async move {
        loop {
            match el.poll().await {
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let text = String::from_utf8_lossy(&p.payload);
                    say(&format!("mqtt {}{} {}", p.topic, if p.retain { " (retained)" } else { "" }, text));
                    let _ = tx.send((p.topic.clone(), p.payload.to_vec()));
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
    });
    Ok((client, rx))
}

/// Runs the demo; its output goes to `opts.say`, and what it measured is returned.
pub fn demo_blocking(opts: DemoOptions) -> Result<DemoReport, DaemonError> {
    let t0 = Instant::now();
    let (root, temporary) = match &opts.out {
        Some(d) => (d.clone(), false),
        None => (std::env::temp_dir().join(format!("wheatd-demo-{}", std::process::id())), true),
    };
    if temporary && root.exists() {
        let _ = std::fs::remove_dir_all(&root);
    }
    let mut cfg =
        Config::parse(DEMO_CONFIG).map_err(|i| DaemonError::Failed(format!("config/demo.toml: {i}")))?;
    cfg.storage.root = root.clone();
    cfg.mqtt.client_id = format!("wheatd-demo-{}", std::process::id());
    cfg.pipeline.steps = opts.steps.unwrap_or(DEMO_STEPS);
    let issues = cfg.validate();
    if !issues.is_empty() {
        return Err(DaemonError::Config(crate::config::ConfigError {
            file: "config/demo.toml".into(),
            issues,
        }));
    }
    let url = match &opts.mqtt_url {
        Some(u) => u.clone(),
        None => start_embedded_broker()?,
    };
    let say = opts.say.clone();
    say(&format!(
        "wheatd demo: simulated night of plot {} ({} steps), storage {}, broker {url}",
        cfg.plots[0].id,
        cfg.pipeline.steps,
        root.display()
    ));
    let rt =
        tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(DaemonError::Runtime)?;
    let topics = Topics::from_config(&cfg.mqtt, &cfg.rig.id)?;
    let result = rt.block_on(async {
        let (_client, mut rx) = subscribe(&url, &topics, say.clone()).await?;
        let report = run(
            cfg.clone(),
            Mode::ScanOnce { plot: None },
            StartOptions::new(Some(url.clone()), std::sync::Arc::new(super::process::PipelineProcessor)),
        )
        .await?;
        let report = report.ok_or_else(|| DaemonError::Failed("the scan gave no report".into()))?;
        // Let the subscriber print what is still in flight (the summary, `stopped`).
        let mut summary = None;
        let want = topics.summary(&cfg.plots[0].id)?;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
        let mut stopped = false;
        while !(summary.is_some() && stopped) {
            match tokio::time::timeout_at(deadline, rx.recv()).await {
                Ok(Some((topic, payload))) => {
                    if topic == want {
                        summary = PlotSummary::from_json(&payload).ok();
                    } else if topic == topics.status() && payload == b"stopped" {
                        stopped = true;
                    }
                }
                _ => break,
            }
        }
        Ok::<_, DaemonError>((report, summary))
    });
    rt.shutdown_timeout(Duration::from_millis(500));
    let (report, summary) = result?;
    let Some(summary) = summary else {
        return Err(DaemonError::Failed(format!(
            "no summary arrived from the broker (scan {})",
            report.scan_id
        )));
    };
    let dataset = root.join("scans").join(&report.scan_id).join(&summary.plot_id);
    let truth =
        read_heads_csv(dataset.join("gt/heads.csv")).map_err(|e| DaemonError::Failed(e.to_string()))?;
    say("");
    say(&format!(
        "plot {} scan {}: {} views, {} heads measured ({} in the simulated plot), PSNR {}",
        summary.plot_id,
        summary.scan_id,
        summary.n_views,
        summary.n_heads,
        truth.len(),
        summary.quality.psnr.map_or("-".into(), |p| format!("{p:.2} dB"))
    ));
    let rows = compare_rows(&summary, &truth);
    traits_table(&rows).lines().for_each(|l| say(l));
    for (stage, s) in &report.timings {
        say(&format!("  {stage:<28} {s:>8.1} s"));
    }
    let seconds = t0.elapsed().as_secs_f64();
    say(&format!("demo finished in {seconds:.1} s (results in {})", root.join("results").display()));
    if temporary {
        let _ = std::fs::remove_dir_all(&root);
        say("(temporary folder removed; pass --out DIR to keep it)");
    }
    Ok(DemoReport {
        schema: DEMO_REPORT_SCHEMA.to_string(),
        steps: cfg.pipeline.steps,
        scan: report.doc(),
        summary,
        true_heads: truth.len(),
        rows,
        seconds,
        storage: (!temporary).then_some(root),
    })
}

/// A complete daemon config (TOML) for the simulated rig at `preset` looking at the plot of
/// `(preset, seed)`: 12 mock cameras with the simulator's intrinsics and poses, the plot's
/// rows and its three rig positions, storage under `root`, broker `mqtt_url`, CPU training
/// with few steps. It has no `[capture]` table, so callers may append one. What the
/// integration tests run.
pub fn simulated_config_toml(
    preset: crate::sim::Preset,
    seed: u64,
    root: &std::path::Path,
    mqtt_url: &str,
) -> String {
    use crate::config::PoseConfig;
    use crate::sim::rig;
    use std::fmt::Write as _;
    let scene = crate::sim::Scene::generate(preset, seed);
    let plot = &scene.plot;
    let k = rig::intrinsics(preset);
    let mut t = String::new();
    let _ = writeln!(t, "[rig]\nid = \"sim-rig\"\n\n[rig.motion]\nbackend = \"mock\"\ntolerance_m = 0.005\ntimeout_s = 60.0\nsettle_ms = 50");
    let _ =
        writeln!(t, "mock = {{ speed_m_per_s = 2.0, settle_ms = 20, position_noise_m = 0.0, seed = 1 }}\n");
    for c in 1..=rig::N_CAMERAS {
        let Some(pose) = rig::camera_in_rig(c) else { continue };
        let p = PoseConfig::from_pose(&pose);
        let _ = writeln!(t, "[[rig.cameras]]\nnumber = {c}\nbackend = \"mock\"\nserial = \"SIM-{c:04}\"");
        let _ = writeln!(
            t,
            "intrinsics = {{ width = {}, height = {}, fx = {:?}, fy = {:?}, cx = {:?}, cy = {:?} }}",
            k.width, k.height, k.fx, k.fy, k.cx, k.cy
        );
        let _ = writeln!(
            t,
            "pose = {{ rotation_wxyz = {:?}, translation = {:?} }}\n",
            p.rotation_wxyz, p.translation
        );
    }
    let pos = rig::rig_positions(plot);
    let _ = writeln!(t, "[[plots]]\nid = {:?}", plot.plot_id);
    let _ = writeln!(t, "bounds = {{ min = {:?}, max = {:?} }}", plot.bounds.min, plot.bounds.max);
    let _ = writeln!(
        t,
        "positions = [{}]",
        pos.iter().map(|p| format!("[{:?}, {:?}, {:?}]", p.x, p.y, p.z)).collect::<Vec<_>>().join(", ")
    );
    let _ = writeln!(t, "rows = [");
    for r in &plot.rows {
        let _ = writeln!(
            t,
            "  {{ index = {}, genotype = {:?}, x_range = {:?} }},",
            r.index, r.genotype, r.x_range
        );
    }
    let _ = writeln!(t, "]\n");
    let _ = writeln!(t, "[schedule]\ncron = \"0 22 * * *\"\ntimezone = \"UTC\"\nwindow_end = \"05:00\"\n");
    let _ = writeln!(t, "[pipeline]\nsplat_backend = \"cpu\"\nsteps = 200\nmax_gaussians = 4000\nseed = 1\n");
    let _ = writeln!(t, "[mqtt]\nurl = {mqtt_url:?}\nclient_id = \"wheatd-sim-{seed}\"\nkeepalive_s = 5\n");
    let _ = writeln!(t, "[storage]\nroot = {:?}\nmin_free_gb = 0.0\n", root.display().to_string());
    let _ = writeln!(t, "[simulation]\npreset = \"{preset}\"\nseed = {seed}");
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulated_config_is_valid_and_matches_the_scene() {
        let dir = tempfile::tempdir().unwrap();
        let text = simulated_config_toml(crate::sim::Preset::Tiny, 3, dir.path(), "mqtt://127.0.0.1:1");
        let cfg = Config::parse(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(cfg.validate(), vec![], "{text}");
        assert_eq!(cfg.rig.cameras.len(), 12);
        assert_eq!(cfg.rig.cameras[0].intrinsics.width, 160);
        assert_eq!(cfg.plots[0].positions.len(), 3);
        assert_eq!(cfg.simulation.as_ref().map(|s| s.seed), Some(3));
    }

    #[test]
    fn the_demo_config_is_valid_and_simulated() {
        let cfg = Config::parse(DEMO_CONFIG).unwrap();
        assert_eq!(cfg.validate(), vec![]);
        assert_eq!(cfg.simulation.as_ref().map(|s| s.preset.as_str()), Some("small"));
    }

    #[test]
    fn rows_and_table_compare_each_row_with_its_own_truth() {
        let s = crate::publish::PlotSummary::from_json(
            br#"{"schema":"wheat3dgs.plot-summary/1","msg_id":"r:s:p","scan_id":"s","plot_id":"p",
                "captured_at":"2026-06-12T01:00:00Z","n_views":36,"n_heads":2,
                "rows":[{"row":1,"genotype":"G1","n_heads":2,"length_cm":{"mean":8.0,"sd":1.0,"median":8.0},
                         "width_cm":{"mean":1.0,"sd":null,"median":1.0},"volume_cm3":{"mean":null,"sd":null,"median":null}}],
                "anova":{"length_cm":null,"width_cm":null,"volume_cm3":null},
                "quality":{"psnr":null,"ssim":null,"views_used":36,"cameras_missing":[]},"warnings":[]}"#,
        )
        .unwrap();
        let head = |l| HeadRecord {
            id: 1,
            row: 1,
            genotype: "G1".into(),
            centre: [0.0; 3],
            length_cm: Some(l),
            width_cm: Some(1.2),
            volume_cm3: Some(4.0),
            curvature: None,
            inclination_deg: None,
            n_points: 1,
            n_views: 0,
        };
        let mut other_row = head(20.0);
        other_row.row = 2;
        let rows = compare_rows(&s, &[head(7.0), head(9.0), other_row]);
        assert_eq!(rows.len(), 1, "one row per summary row: {rows:?}");
        let r = &rows[0];
        assert_eq!((r.heads, r.true_heads), (2, 2), "row 2's head is not row 1's: {r:?}");
        assert_eq!((r.length_cm, r.true_length_cm), (Some(8.0), Some(8.0)));
        assert_eq!((r.width_cm, r.true_width_cm), (Some(1.0), Some(1.2)));
        assert_eq!((r.volume_cm3, r.true_volume_cm3), (None, Some(4.0)));
        let table = traits_table(&rows);
        let line = table.lines().nth(1).unwrap();
        assert!(line.contains("8.00/8.00"), "{table}");
        assert!(line.contains("1.00/1.20"), "{table}");
        assert!(line.contains("-/4.00"), "{table}");
    }
}
