//! Home Assistant MQTT discovery (DESIGN.md §6 round 2) against a real Mosquitto broker.
//!
//! The publisher runs with the discovery documents of one plot of three rows. A second client
//! ([`Observer`]) reads the retained documents the way Home Assistant does at start-up; their
//! `value_template`s are rendered by Jinja2 (the template engine Home Assistant uses, from
//! PyPI) against the summary and state the daemon really publishes, and must give the values
//! of the contract's JSON. Home Assistant's birth message on `homeassistant/status` makes the
//! daemon send every document again. Needs `mosquitto` and the `jinja2` wheel
//! (`.ci/test` installs both).

use std::collections::HashMap;
use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use rumqttc::QoS;
use serde_json::{json, Value};
use wheat3dgs::config::MqttConfig;
use wheat3dgs::publish::{
    Discovery, DiscoveryPlot, Link, Phase, PlotSummary, Publisher, PublisherOptions, StatePayload, Topics,
};
use wheat3dgs::store::heads::HeadRecord;

const WAIT: Duration = Duration::from_secs(20);
const RIG: &str = "rig1";

#[path = "broker/mod.rs"]
mod broker;
use broker::{free_port, Broker};
#[path = "broker/observer.rs"]
mod observer;
use observer::{Msg, Observer};

fn genotype(row: u32) -> String {
    ["CH Nara", "Arina", "Zinal"][row as usize - 1].to_string()
}

fn plot() -> DiscoveryPlot {
    DiscoveryPlot { id: "plot_07".into(), rows: (1..=3).map(|r| (r, genotype(r))).collect() }
}

fn options(url: &str, dir: &std::path::Path) -> PublisherOptions {
    let cfg = MqttConfig {
        url: url.into(),
        client_id: format!("wheatd-ha-{}", free_port()),
        ..MqttConfig::default()
    };
    let mut o = PublisherOptions::from_config(&cfg, RIG, dir.join("outbox.sqlite")).unwrap();
    o.reconnect_min = Duration::from_millis(50);
    o.reconnect_max = Duration::from_millis(300);
    let topics = Topics::from_config(&cfg, RIG).unwrap();
    o.discovery = Some(Arc::new(Discovery::new("homeassistant", &topics, RIG, &[plot()]).unwrap()));
    o
}

/// Twelve heads over rows 1 and 2 only: row 3 is configured but absent from the summary.
fn summary() -> PlotSummary {
    let heads: Vec<HeadRecord> = (0..12u32)
        .map(|i| {
            let row = 1 + i % 2;
            HeadRecord {
                id: i + 1,
                row,
                genotype: genotype(row),
                centre: [0.0; 3],
                // Skewed, so that mean, median and sd all differ.
                length_cm: Some(6.0 + f64::from(row) + 0.01 * f64::from(i * i)),
                width_cm: Some(1.0 + 0.001 * f64::from(i * i)),
                volume_cm3: Some(3.0 + 0.02 * f64::from(i * i)),
                curvature: None,
                inclination_deg: None,
                n_points: 100,
                n_views: 4,
            }
        })
        .collect();
    observer::summary_of(&heads, "20260612T0100Z", "plot_07")
}

async fn wait_link(p: &Publisher, what: &str, f: impl FnMut(&Link) -> bool) {
    let mut link = p.link();
    if tokio::time::timeout(WAIT, link.wait_for(f)).await.is_err() {
        panic!("{what}: not within WAIT, link {:?}", *p.link().borrow());
    }
}

/// Renders each (template, value) with Jinja2 the way Home Assistant's MQTT sensor does
/// (`value` the payload text, `value_json` its JSON); a template error is a test failure.
fn render(jobs: &[(String, String)]) -> Vec<String> {
    let script = r#"
import json, sys, jinja2
env = jinja2.Environment(undefined=jinja2.StrictUndefined)
out = []
for template, value in json.load(sys.stdin):
    try:
        vj = json.loads(value)
    except ValueError:
        vj = None
    out.append(env.from_string(template).render(value=value, value_json=vj))
json.dump(out, sys.stdout)
"#;
    let mut child = Command::new("python3")
        .args(["-c", script])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3");
    child.stdin.take().unwrap().write_all(serde_json::to_string(jobs).unwrap().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "jinja2: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn configs(msgs: &[Msg]) -> HashMap<String, Value> {
    msgs.iter()
        .filter(|m| m.topic.starts_with("homeassistant/sensor/") && m.topic.ends_with("/config"))
        .map(|m| (m.topic.clone(), m.json()))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn discovery_documents_are_retained_and_their_templates_read_what_the_daemon_publishes() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let (p, _cmds) = Publisher::start(options(&broker.url(), dir.path())).unwrap();
    let s = summary();
    p.publish_summary(&s).await.unwrap();
    let mut state = StatePayload::new(Phase::Processing);
    state.progress = 0.25;
    state.plot = Some("plot_07".into());
    p.publish_state(state).unwrap();
    wait_link(&p, "summary delivered", |l| l.delivered == 1).await;

    // A Home Assistant starting now: the retained documents and the topics they read.
    let mut ha = Observer::connect(broker.port, "homeassistant/#").await;
    let mut seen = ha.until_marker().await;
    // `state` is sent on its own schedule: wait until it is retained before reading it.
    let mut data = Observer::connect(broker.port, &format!("wheat3dgs/{RIG}/#")).await;
    let mut retained: HashMap<String, Msg> = HashMap::new();
    while !retained.contains_key(&format!("wheat3dgs/{RIG}/state")) {
        for m in data.until_marker().await {
            retained.insert(m.topic.clone(), m);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    while seen.len() < 13 {
        seen.extend(ha.until_marker().await);
    }
    // Some may have reached `ha` live, still on their way when it subscribed; now that all are
    // at the broker, a Home Assistant starting later gets every one retained.
    let mut late = Observer::connect(broker.port, "homeassistant/#").await;
    let seen = late.until_marker().await;
    assert!(seen.iter().all(|m| m.retain && m.qos == QoS::AtLeastOnce), "retained, QoS 1");
    let docs = configs(&seen);
    // 3 rig sensors + heads of the plot + 3 rows x 3 traits.
    assert_eq!(docs.len(), 13, "{:?}", docs.keys().collect::<Vec<_>>());
    let ids: std::collections::HashSet<&str> =
        docs.values().map(|d| d["unique_id"].as_str().unwrap()).collect();
    assert_eq!(ids.len(), 13, "unique ids");

    let summary_json: Value = serde_json::from_slice(&s.to_json()).unwrap();
    let mut jobs = Vec::new();
    let mut expected = Vec::new();
    for (topic, doc) in &docs {
        let state_topic = doc["state_topic"].as_str().unwrap();
        let payload =
            retained.get(state_topic).unwrap_or_else(|| panic!("{topic}: nothing retained on {state_topic}"));
        let template = doc["value_template"].as_str().unwrap_or("{{ value }}").to_string();
        jobs.push((template, payload.text()));
        let object = topic.trim_start_matches("homeassistant/sensor/").trim_end_matches("/config");
        let want = match object {
            "rig1_status" => "online".to_string(),
            "rig1_phase" => "processing".to_string(),
            "rig1_progress" => "25.0".to_string(),
            "rig1_plot_07_heads" => "12".to_string(),
            o => {
                let rest = o.strip_prefix("rig1_plot_07_row").expect(o);
                let (row, field) = rest.split_once('_').unwrap();
                let row: u64 = row.parse().unwrap();
                let entry = summary_json["rows"].as_array().unwrap().iter().find(|r| r["row"] == json!(row));
                match entry {
                    Some(r) => format!("{}", r[field]["mean"].as_f64().unwrap()),
                    // Home Assistant takes the text `None` as "unknown".
                    None => "None".to_string(),
                }
            }
        };
        expected.push((object.to_string(), want));
    }
    for (got, (object, want)) in render(&jobs).iter().zip(&expected) {
        match (got.parse::<f64>(), want.parse::<f64>()) {
            // serde_json (without `float_roundtrip`) may read a float 1 ulp off Python's value.
            (Ok(g), Ok(w)) => assert!((g - w).abs() <= 1e-12 * w.abs(), "{object}: {got} vs {want}"),
            _ => assert_eq!(got, want, "{object}"),
        }
    }
    // Attributes of a row sensor: the row's sd, median and count.
    let row_doc = &docs["homeassistant/sensor/rig1_plot_07_row2_length_cm/config"];
    assert_eq!(row_doc["unit_of_measurement"], "cm");
    assert_eq!(row_doc["name"], "plot_07 row 2 Arina length");
    let attrs = render(&[(
        row_doc["json_attributes_template"].as_str().unwrap().to_string(),
        retained[row_doc["json_attributes_topic"].as_str().unwrap()].text(),
    )]);
    let attrs: Value = serde_json::from_str(&attrs[0]).unwrap();
    assert_eq!(attrs["n_heads"], json!(6));
    assert_eq!(attrs["genotype"], json!("Arina"));
    assert!(attrs["sd"].as_f64().unwrap() > 0.0, "{attrs}");
    p.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_document_is_sent_again_when_home_assistant_announces_itself() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let (p, _cmds) = Publisher::start(options(&broker.url(), dir.path())).unwrap();
    wait_link(&p, "subscribed", |l| l.subscribed).await;
    let mut ha = Observer::connect(broker.port, "homeassistant/sensor/#").await;
    let mut first = ha.until_marker().await;
    while first.len() < 13 {
        first.extend(ha.until_marker().await);
    }
    assert_eq!(configs(&first).len(), 13);

    // Anything but `online` changes nothing; `online` brings all 13 again, live.
    ha.client.publish("homeassistant/status", QoS::AtLeastOnce, false, "offline").await.unwrap();
    ha.client.publish("homeassistant/status", QoS::AtLeastOnce, false, "online").await.unwrap();
    let mut again = Vec::new();
    while again.len() < 13 {
        again.push(ha.next().await);
    }
    assert_eq!(configs(&again), configs(&first), "the same documents");
    assert!(again.iter().all(|m| !m.retain), "delivered live to a subscriber");
    // Exactly one round: nothing more after a marker round trip.
    let extra = ha.until_marker().await;
    assert!(configs(&extra).is_empty(), "{} more documents", extra.len());
    p.shutdown().await.unwrap();
}
