//! The MQTT contract (DESIGN.md §6) against a real Mosquitto broker.
//!
//! Every test starts its own `mosquitto` on 127.0.0.1 with a free port and a temporary config
//! (anonymous, no persistence) and kills it when done ([`Broker`]'s `Drop`). Peers are a second
//! rumqttc client ([`Observer`]) and the `mosquitto_sub` / `mosquitto_pub` tools. Every wait is
//! bounded by [`WAIT`]; the waits are failure bounds, not timing assertions. Needs the Debian
//! packages `mosquitto` and `mosquitto-clients` (`.ci/test` installs them).

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use rumqttc::QoS;
use serde_json::Value;
use wheat3dgs::config::MqttConfig;
use wheat3dgs::publish::{
    EventPayload, Link, Outbox, Phase, PlotSummary, Publisher, PublisherOptions, ScanCommand, Severity,
    StatePayload, StatsPayload,
};
use wheat3dgs::store::heads::HeadRecord;

/// Upper bound of every wait (the CI machine is small and busy).
const WAIT: Duration = Duration::from_secs(20);
const RIG: &str = "rig1";

#[path = "broker/mod.rs"]
mod broker;
use broker::{free_port, Broker};
#[path = "broker/observer.rs"]
mod observer;
use observer::Observer;

fn options(url: &str, outbox: &Path) -> PublisherOptions {
    let cfg = MqttConfig {
        url: url.into(),
        client_id: format!("wheatd-test-{}", free_port()),
        ..MqttConfig::default()
    };
    let mut o = PublisherOptions::from_config(&cfg, RIG, outbox).unwrap();
    o.reconnect_min = Duration::from_millis(50);
    o.reconnect_max = Duration::from_millis(300);
    o.connect_timeout = Duration::from_secs(2);
    o
}

async fn wait_link(p: &Publisher, what: &str, f: impl FnMut(&Link) -> bool) -> Link {
    let mut link = p.link();
    let found = match tokio::time::timeout(WAIT, link.wait_for(f)).await {
        Ok(Ok(l)) => Some(l.clone()),
        Ok(Err(_)) => panic!("{what}: the publisher task ended"),
        Err(_) => None,
    };
    found.unwrap_or_else(|| panic!("{what}: not within WAIT, link {:?}", *p.link().borrow()))
}

fn head(id: u32, row: u32, length: f64) -> HeadRecord {
    HeadRecord {
        id,
        row,
        genotype: format!("G{row}"),
        centre: [0.0, 0.0, 0.0],
        length_cm: Some(length),
        width_cm: Some(1.0 + 0.01 * f64::from(id)),
        volume_cm3: Some(length / 2.0),
        curvature: None,
        inclination_deg: None,
        n_points: 100,
        n_views: 4,
    }
}

fn summary(scan_id: &str, plot_id: &str) -> PlotSummary {
    let heads: Vec<HeadRecord> =
        (0..12).map(|i| head(i + 1, 1 + i % 3, 6.0 + f64::from(i % 3) + 0.1 * f64::from(i))).collect();
    observer::summary_of(&heads, scan_id, plot_id)
}

fn mosquitto_pub(port: u16, topic: &str, payload: &[u8], retain: bool) {
    let mut cmd = Command::new("mosquitto_pub");
    // An empty payload (`-n`) clears a retained message; `-s` takes it from stdin.
    let from = if payload.is_empty() { "-n" } else { "-s" };
    cmd.args(["-h", "127.0.0.1", "-p", &port.to_string(), "-q", "1", "-t", topic, from]);
    if retain {
        cmd.arg("-r");
    }
    let mut child = cmd
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("mosquitto_pub (package mosquitto-clients)");
    use std::io::Write;
    let mut stdin = child.stdin.take().unwrap();
    if !payload.is_empty() {
        stdin.write_all(payload).unwrap();
    }
    drop(stdin);
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "mosquitto_pub exited with {}: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The first message on `topic` as `mosquitto_sub` prints it: (retain, qos, payload).
fn mosquitto_sub_one(port: u16, topic: &str) -> (String, String, String) {
    let out = Command::new("mosquitto_sub")
        .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-q", "1", "-t", topic, "-C", "1", "-W", "20"])
        .args(["-F", "%r|%q|%p"])
        .output()
        .expect("mosquitto_sub (package mosquitto-clients)");
    assert!(out.status.success(), "mosquitto_sub: {} {}", out.status, String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let mut parts = text.trim_end_matches('\n').splitn(3, '|');
    let mut next = || parts.next().unwrap_or_default().to_string();
    (next(), next(), next())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn summary_is_published_retained_qos1_with_the_exact_schema() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let (p, _cmds) = Publisher::start(options(&broker.url(), &outbox)).unwrap();
    wait_link(&p, "connect", |l| l.connected).await;

    let s = summary("20260612T0100Z", "plot_07");
    p.publish_summary(&s).await.unwrap();
    let link = wait_link(&p, "PUBACK", |l| l.delivered == 1).await;
    assert_eq!(link.outbox_len, 0);
    assert_eq!(Outbox::open(&outbox).unwrap().len().unwrap(), 0, "acknowledged row deleted on disk");

    // An independent client subscribing afterwards gets it as a retained QoS 1 message.
    let topic = format!("wheat3dgs/{RIG}/plot/plot_07/summary");
    let (retain, qos, payload) = mosquitto_sub_one(broker.port, &topic);
    assert_eq!((retain.as_str(), qos.as_str()), ("1", "1"), "retained, QoS 1");
    let v: Value = serde_json::from_str(&payload).unwrap();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "anova",
            "captured_at",
            "msg_id",
            "n_heads",
            "n_views",
            "plot_id",
            "quality",
            "rows",
            "scan_id",
            "schema",
            "warnings"
        ]
    );
    assert_eq!(v["schema"], "wheat3dgs.plot-summary/1");
    assert_eq!(v["msg_id"], format!("{RIG}:20260612T0100Z:plot_07"));
    let mut row_keys: Vec<&str> = v["rows"][0].as_object().unwrap().keys().map(String::as_str).collect();
    row_keys.sort_unstable();
    assert_eq!(row_keys, ["genotype", "length_cm", "n_heads", "row", "volume_cm3", "width_cm"]);
    let mut stat_keys: Vec<&str> =
        v["rows"][0]["length_cm"].as_object().unwrap().keys().map(String::as_str).collect();
    stat_keys.sort_unstable();
    assert_eq!(stat_keys, ["mean", "median", "sd"]);
    assert!(v["anova"]["length_cm"]["F"].is_number() && v["anova"]["length_cm"]["p"].is_number(), "{v}");
    assert_eq!(payload.as_bytes(), s.to_json().as_slice(), "the payload is the summary, byte for byte");
    assert_eq!(PlotSummary::from_json(payload.as_bytes()).unwrap().msg_id, s.msg_id);

    // The retained status says online.
    let (retain, _, status) = mosquitto_sub_one(broker.port, &format!("wheat3dgs/{RIG}/status"));
    assert_eq!((retain.as_str(), status.as_str()), ("1", "online"));
    p.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn last_will_offline_when_killed_and_stopped_on_clean_shutdown() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let status = format!("wheat3dgs/{RIG}/status");
    let mut obs = Observer::connect(broker.port, &status).await;

    let (a, _cmds_a) = Publisher::start(options(&broker.url(), &dir.path().join("outbox.sqlite"))).unwrap();
    assert_eq!(obs.next_on(&status).await.text(), "online");
    // Crash: the task and its socket go away without DISCONNECT.
    drop(a);
    let will = obs.next_on(&status).await;
    assert_eq!((will.text().as_str(), will.qos), ("offline", QoS::AtLeastOnce));
    assert_eq!(
        mosquitto_sub_one(broker.port, &status),
        ("1".into(), "1".into(), "offline".into()),
        "will retained"
    );

    let (b, _cmds_b) = Publisher::start(options(&broker.url(), &dir.path().join("outbox.sqlite"))).unwrap();
    assert_eq!(obs.next_on(&status).await.text(), "online");
    b.shutdown().await.unwrap();
    assert_eq!(obs.next_on(&status).await.text(), "stopped");
    // Two marker round trips after the socket closed: a will would have reached us by now.
    let mut after = obs.until_marker().await;
    after.extend(obs.until_marker().await);
    assert!(after.iter().all(|m| m.topic != status), "no will after a clean shutdown: {after:?}");
    assert_eq!(mosquitto_sub_one(broker.port, &status), ("1".into(), "1".into(), "stopped".into()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn summaries_wait_in_the_outbox_while_the_broker_is_down_and_arrive_once_per_msg_id() {
    let port = free_port();
    let url = format!("mqtt://127.0.0.1:{port}");
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let (p, _cmds) = Publisher::start(options(&url, &outbox)).unwrap();

    // No broker yet: publishing stores and returns.
    let sent: Vec<PlotSummary> = (1..=3).map(|i| summary("s1", &format!("plot_{i}"))).collect();
    for s in &sent {
        p.publish_summary(s).await.unwrap();
    }
    let link = wait_link(&p, "first connection attempt fails", |l| l.last_error.is_some()).await;
    assert!(!link.connected && link.outbox_len == 3, "{link:?}");
    let waiting = Outbox::open(&outbox).unwrap().pending(10).unwrap();
    assert_eq!(
        waiting.iter().map(|e| e.msg_id.clone()).collect::<Vec<_>>(),
        sent.iter().map(|s| s.msg_id.clone()).collect::<Vec<_>>()
    );
    assert!(link.last_error.as_deref().unwrap_or("").contains(&url), "error names the broker: {link:?}");

    let mut broker = Broker::start_on(port);
    let mut obs = Observer::connect(port, &format!("wheat3dgs/{RIG}/plot/+/summary")).await;
    wait_link(&p, "drain after the broker started", |l| l.outbox_len == 0 && l.delivered == 3).await;
    let mut arrivals: HashMap<String, usize> = HashMap::new();
    while arrivals.len() < 3 {
        let m = obs.next().await;
        *arrivals.entry(m.json()["msg_id"].as_str().unwrap().to_string()).or_default() += 1;
    }
    for s in &sent {
        assert!(arrivals.get(&s.msg_id).is_some_and(|&n| n >= 1), "{} missing: {arrivals:?}", s.msg_id);
    }
    assert_eq!(Outbox::open(&outbox).unwrap().len().unwrap(), 0);

    // Broker killed; a summary made meanwhile is delivered once a new broker is up.
    broker.kill();
    wait_link(&p, "notice the broker is gone", |l| !l.connected).await;
    let late = summary("s2", "plot_1");
    p.publish_summary(&late).await.unwrap();
    assert_eq!(p.link().borrow().outbox_len, 1);
    let _broker = Broker::start_on(port);
    let mut obs = Observer::connect(port, &format!("wheat3dgs/{RIG}/plot/+/summary")).await;
    wait_link(&p, "drain after the restart", |l| l.outbox_len == 0 && l.delivered == 4).await;
    let m = obs.next().await;
    assert_eq!(m.json()["msg_id"], late.msg_id.as_str());
    let link = p.link().borrow().clone();
    assert!(link.connects >= 2, "{link:?}");
    p.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn outbox_survives_a_crash_and_redelivery_is_deduplicated_on_msg_id() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let s = summary("s9", "plot_3");
    let topic = format!("wheat3dgs/{RIG}/plot/plot_3/summary");

    // A daemon that cannot reach its broker stores the summary, then crashes.
    let dead = format!("mqtt://127.0.0.1:{}", free_port());
    let (p1, _c1) = Publisher::start(options(&dead, &outbox)).unwrap();
    p1.publish_summary(&s).await.unwrap();
    drop(p1);
    let rows = Outbox::open(&outbox).unwrap().pending(10).unwrap();
    assert_eq!(rows.len(), 1, "survives the crash");
    assert_eq!(
        (rows[0].msg_id.as_str(), rows[0].topic.as_str(), rows[0].retain),
        (s.msg_id.as_str(), topic.as_str(), true)
    );
    assert_eq!(rows[0].payload, s.to_json());

    // Say the first attempt had reached the broker before the crash (PUBACK lost): a
    // subscriber has seen it once already.
    let mut obs = Observer::connect(broker.port, &format!("wheat3dgs/{RIG}/plot/+/summary")).await;
    mosquitto_pub(broker.port, &topic, &rows[0].payload, true);
    // The restarted daemon sends it again: at least once; the consumer keeps one per msg_id.
    let (p2, _c2) = Publisher::start(options(&broker.url(), &outbox)).unwrap();
    wait_link(&p2, "redelivery", |l| l.delivered == 1 && l.outbox_len == 0).await;
    let mut arrivals = Vec::new();
    while arrivals.len() < 2 {
        arrivals.push(obs.next_on(&topic).await.json()["msg_id"].as_str().unwrap().to_string());
    }
    let mut unique = arrivals.clone();
    unique.dedup();
    assert_eq!((arrivals.len(), unique), (2, vec![s.msg_id.clone()]), "two arrivals, one message");
    assert!(Outbox::open(&outbox).unwrap().is_empty().unwrap());
    p2.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cmd_scan_valid_reaches_the_daemon_invalid_and_retained_are_rejected_with_an_event() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let events = format!("wheat3dgs/{RIG}/events");
    let cmd = format!("wheat3dgs/{RIG}/cmd/scan");
    let mut obs = Observer::connect(broker.port, &events).await;
    let (p, mut cmds) = Publisher::start(options(&broker.url(), &outbox)).unwrap();
    wait_link(&p, "subscribed", |l| l.subscribed).await;

    for bad in [&br#"{"plot": 3}"#[..], b"reboot", br#"{"plot": "p1", "rm": "-rf"}"#] {
        mosquitto_pub(broker.port, &cmd, bad, false);
        let e = obs.next_on(&events).await;
        assert!(!e.retain);
        let v = e.json();
        assert_eq!(
            (v["kind"].as_str(), v["severity"].as_str()),
            (Some("command_rejected"), Some("warning")),
            "{v}"
        );
        assert!(v["message"].as_str().unwrap().starts_with("cmd/scan rejected: "), "{v}");
    }
    mosquitto_pub(broker.port, &cmd, br#"{"plot": "plot_07"}"#, false);
    mosquitto_pub(broker.port, &cmd, b"{}", false);
    let first = tokio::time::timeout(WAIT, cmds.recv()).await.unwrap().unwrap();
    assert_eq!(first, ScanCommand { plot: Some("plot_07".into()) }, "the invalid ones were not passed on");
    let second = tokio::time::timeout(WAIT, cmds.recv()).await.unwrap().unwrap();
    assert_eq!(second, ScanCommand { plot: None });

    // A retained command reaches a new subscription with the retain flag: ignored.
    mosquitto_pub(broker.port, &cmd, br#"{"plot": "plot_9"}"#, true);
    let live = tokio::time::timeout(WAIT, cmds.recv()).await.unwrap().unwrap();
    assert_eq!(live.plot.as_deref(), Some("plot_9"), "delivered live, it is a normal command");
    p.shutdown().await.unwrap();
    let (p, mut cmds) = Publisher::start(options(&broker.url(), &outbox)).unwrap();
    let e = obs.next_on(&events).await.json();
    assert!(e["message"].as_str().unwrap().contains("retained commands are ignored"), "{e}");
    mosquitto_pub(broker.port, &cmd, br#"{"plot": "plot_1"}"#, false);
    let next = tokio::time::timeout(WAIT, cmds.recv()).await.unwrap().unwrap();
    assert_eq!(next.plot.as_deref(), Some("plot_1"), "the retained one was not passed on");
    p.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn state_is_latest_wins_events_and_stats_are_best_effort_and_not_retained() {
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let mut opts = options(&format!("mqtt://127.0.0.1:{port}"), &dir.path().join("outbox.sqlite"));
    opts.stats_interval = Duration::from_millis(200);
    let (p, _cmds) = Publisher::start(opts).unwrap();

    // Offline: the state is kept (latest only), the event is dropped.
    p.publish_state(StatePayload::new(Phase::Moving)).unwrap();
    let mut capturing = StatePayload::new(Phase::Capturing);
    capturing.plot = Some("plot_07".into());
    capturing.position = Some(2);
    capturing.progress = 0.5;
    p.publish_state(capturing.clone()).unwrap();
    let mut bad = StatePayload::new(Phase::Idle);
    bad.progress = 2.0;
    assert!(p.publish_state(bad).is_err(), "progress outside 0..1");
    p.publish_event(EventPayload::new("retry", Severity::Warning, "camera 3 timed out")).unwrap();
    wait_link(&p, "event dropped while offline", |l| l.events_dropped >= 1).await;

    let _broker = Broker::start_on(port);
    let prefix = format!("wheat3dgs/{RIG}");
    let mut obs = Observer::connect(port, &format!("{prefix}/#")).await;
    // Only the latest state is sent on connect (live or retained, whichever comes first).
    let state = obs.next_on(&format!("{prefix}/state")).await;
    assert_eq!(serde_json::from_slice::<StatePayload>(&state.payload).unwrap(), capturing, "latest wins");
    // A later subscriber gets it retained, with status; the dropped event is gone for good.
    let mut late = Observer::connect(port, &format!("{prefix}/#")).await;
    let retained = late.until_marker().await;
    let state = retained.iter().find(|m| m.topic == format!("{prefix}/state")).expect("state retained");
    assert!(state.retain);
    assert_eq!(serde_json::from_slice::<StatePayload>(&state.payload).unwrap(), capturing);
    assert!(retained.iter().all(|m| m.topic != format!("{prefix}/events")), "{retained:?}");

    p.set_stats(StatsPayload {
        cameras_online: 11,
        cameras_total: 12,
        queue_len: 1,
        outbox_len: 99,
        disk_free_gb: 50.0,
        last_scan: None,
        at: time::OffsetDateTime::now_utc(),
    })
    .unwrap();
    let stats = obs.next_on(&format!("{prefix}/stats")).await;
    assert!(!stats.retain);
    let v = stats.json();
    assert_eq!((v["cameras_online"].as_u64(), v["outbox_len"].as_u64()), (Some(11), Some(0)), "{v}");
    p.publish_event(EventPayload::new("retry", Severity::Info, "capture retried")).unwrap();
    let ev = obs.next_on(&format!("{prefix}/events")).await;
    assert_eq!((ev.retain, ev.json()["kind"].as_str()), (false, Some("retry")));

    // A fresh subscriber gets no stats or events (not retained).
    let mut fresh = Observer::connect(port, &format!("{prefix}/#")).await;
    let retained = fresh.until_marker().await;
    assert!(
        retained.iter().all(|m| !m.topic.ends_with("/stats") && !m.topic.ends_with("/events")),
        "{retained:?}"
    );
    assert!(retained.iter().any(|m| m.topic.ends_with("/status") && m.text() == "online"));
    p.shutdown().await.unwrap();
}

/// Guards issue 17: a command larger than `mqtt.max_command_bytes` (1 MB, live and retained)
/// is rejected with a `command_rejected` event and never costs the connection: no reconnect,
/// and a valid command still arrives over the same connection, after a restart too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_commands_are_rejected_and_never_cost_the_connection() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let events = format!("wheat3dgs/{RIG}/events");
    let cmd = format!("wheat3dgs/{RIG}/cmd/scan");
    let mut obs = Observer::connect(broker.port, &events).await;
    let big = format!("{{\"plot\": \"{}\"}}", "x".repeat(1_000_000));
    let rejected = |v: &serde_json::Value| {
        v["kind"] == "command_rejected"
            && v["message"].as_str().unwrap().contains(&format!("{} bytes", big.len()))
            && v["message"].as_str().unwrap().contains("mqtt.max_command_bytes = 65536")
    };
    for retained in [false, true] {
        let (p, mut cmds) = Publisher::start(options(&broker.url(), &outbox)).unwrap();
        wait_link(&p, "subscribed", |l| l.subscribed).await;
        if !retained {
            mosquitto_pub(broker.port, &cmd, big.as_bytes(), false);
            let v = obs.next_on(&events).await.json();
            assert!(rejected(&v), "{v}");
            // Left retained on the broker: the next publisher gets it at its subscription.
            mosquitto_pub(broker.port, &cmd, big.as_bytes(), true);
            let v = obs.next_on(&events).await.json();
            assert!(rejected(&v), "{v}");
        } else {
            let v = obs.next_on(&events).await.json();
            assert!(rejected(&v), "the retained one, at subscription: {v}");
        }
        mosquitto_pub(broker.port, &cmd, br#"{"plot": "plot_1"}"#, false);
        let next = tokio::time::timeout(WAIT, cmds.recv()).await.unwrap().unwrap();
        assert_eq!(next.plot.as_deref(), Some("plot_1"));
        let link = p.link().borrow().clone();
        assert!(link.connected && link.connects == 1, "the connection stayed: {link:?}");
        p.shutdown().await.unwrap();
    }
    mosquitto_pub(broker.port, &cmd, b"", true);
}

/// Guards issue 17: no packet a broker can send costs the connection — a 20 MiB retained
/// command, above the largest `mqtt.max_command_bytes` (16 MiB) that was once the client's
/// packet limit, is read, rejected with an event, and the same connection carries on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn command_above_every_configurable_limit_is_rejected_without_a_reconnect() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let events = format!("wheat3dgs/{RIG}/events");
    let cmd = format!("wheat3dgs/{RIG}/cmd/scan");
    let mut obs = Observer::connect(broker.port, &events).await;
    let huge = vec![b'x'; 20 * 1024 * 1024];
    let (p, mut cmds) = Publisher::start(options(&broker.url(), &outbox)).unwrap();
    wait_link(&p, "subscribed", |l| l.subscribed).await;
    mosquitto_pub(broker.port, &cmd, &huge, true);
    let v = obs.next_on(&events).await.json();
    assert_eq!(v["kind"], "command_rejected", "{v}");
    assert!(v["message"].as_str().unwrap().contains(&format!("{} bytes", huge.len())), "{v}");
    mosquitto_pub(broker.port, &cmd, br#"{"plot": "plot_1"}"#, false);
    let next = tokio::time::timeout(WAIT, cmds.recv()).await.unwrap().unwrap();
    assert_eq!(next.plot.as_deref(), Some("plot_1"));
    let link = p.link().borrow().clone();
    assert!(link.connected && link.connects == 1, "the connection stayed: {link:?}");
    p.shutdown().await.unwrap();
    mosquitto_pub(broker.port, &cmd, b"", true);
}

/// Load (issue 17): 10 000 `cmd/scan` messages in bursts — valid, malformed, oversized and
/// retained — cost no connection, and every one is accounted for: handed to the daemon, or
/// rejected or dropped (queue full), each with an event. Bursts of 500 are published once the
/// previous one is accounted for, so the broker's own per-client queue (1 000) never drops.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_burst_of_ten_thousand_commands_is_accounted_for_and_costs_no_connection() {
    const N: usize = 10_000;
    const BURST: usize = 500;
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let (p, mut cmds) = Publisher::start(options(&broker.url(), &dir.path().join("outbox.sqlite"))).unwrap();
    wait_link(&p, "subscribed", |l| l.subscribed).await;
    let sender = Observer::connect(broker.port, &format!("wheat3dgs/{RIG}/zz-none")).await;
    let cmd = format!("wheat3dgs/{RIG}/cmd/scan");
    let big = vec![b' '; 70 * 1024];
    let (mut valid, mut retained) = (0usize, 0usize);
    for start in (0..N).step_by(BURST) {
        for i in start..start + BURST {
            let (payload, retain): (Vec<u8>, bool) = match i % 40 {
                0 => (big.clone(), false),
                1 | 2 => (br#"{"plot": "plot_1"}"#.to_vec(), true),
                n if n % 2 == 0 => (b"{}".to_vec(), false),
                _ => (format!("not json {i}").into_bytes(), false),
            };
            valid += usize::from(payload.len() < 100 && payload.starts_with(b"{"));
            retained += usize::from(retain);
            sender.client.publish(cmd.clone(), QoS::AtLeastOnce, retain, payload).await.unwrap();
        }
        let n = (start + BURST) as u64;
        wait_link(&p, "burst accounted for", |l| {
            l.commands_taken + l.commands_rejected + l.commands_dropped == n
        })
        .await;
    }
    let link = p.link().borrow().clone();
    assert!(link.connected && link.connects == 1, "the connection stayed: {link:?}");
    // Retained ones arrive live with the flag cleared (MQTT 3.1.1 §3.3.1.3): valid commands.
    assert_eq!(link.commands_taken + link.commands_dropped, valid as u64, "{link:?}");
    assert_eq!(link.commands_rejected, (N - valid) as u64, "{link:?}");
    assert!(retained > 0 && link.commands_taken == 8, "the queue (8) filled, the rest dropped: {link:?}");
    let mut taken = 0;
    while cmds.try_recv().is_ok() {
        taken += 1;
    }
    assert_eq!(taken, 8);
    mosquitto_pub(broker.port, &cmd, b"", true);
    p.shutdown().await.unwrap();
}

/// Guards issue 17: the events that are part of a night's record (`scan_finished`,
/// `scan_failed`, `camera_lost`, `disk_low`) wait in the outbox while the broker is down and
/// arrive once it is back, each with a `msg_id`; best-effort kinds are still dropped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_events_wait_in_the_outbox_while_the_broker_is_down() {
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let outbox = dir.path().join("outbox.sqlite");
    let mut opts = options(&format!("mqtt://127.0.0.1:{port}"), &outbox);
    // After the first failed attempt the next one is 2 s away: time for the observer to
    // subscribe before the publisher reconnects and drains (events are not retained).
    opts.reconnect_min = Duration::from_secs(2);
    opts.reconnect_max = Duration::from_secs(2);
    let (p, _cmds) = Publisher::start(opts).unwrap();
    let recorded = ["scan_finished", "scan_failed", "camera_lost", "disk_low"];
    for kind in recorded {
        p.publish_event(EventPayload::new(kind, Severity::Warning, format!("{kind} while offline"))).unwrap();
    }
    p.publish_event(EventPayload::new("retry", Severity::Info, "best effort")).unwrap();
    let link = wait_link(&p, "stored while offline", |l| l.outbox_len == 4 && l.events_dropped == 1).await;
    assert!(!link.connected, "{link:?}");
    let waiting = Outbox::open(&outbox).unwrap().pending(10).unwrap();
    assert!(waiting.iter().all(|e| e.topic == format!("wheat3dgs/{RIG}/events") && !e.retain), "{waiting:?}");

    let _broker = Broker::start_on(port);
    let mut obs = Observer::connect(port, &format!("wheat3dgs/{RIG}/events")).await;
    let mut got: Vec<serde_json::Value> = Vec::new();
    while got.len() < recorded.len() {
        got.push(obs.next().await.json());
    }
    let kinds: Vec<&str> = got.iter().map(|v| v["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, recorded, "in order, best-effort retry not among them");
    let ids: HashSet<&str> = got.iter().map(|v| v["msg_id"].as_str().expect("msg_id")).collect();
    assert_eq!(ids.len(), recorded.len(), "distinct msg_ids: {got:?}");
    wait_link(&p, "outbox drained", |l| l.outbox_len == 0).await;
    assert!(Outbox::open(&outbox).unwrap().is_empty().unwrap());
    // Online, a recorded event is delivered straight away (through the outbox).
    p.publish_event(EventPayload::new("scan_finished", Severity::Info, "online")).unwrap();
    let v = obs.next().await.json();
    assert_eq!((v["kind"].as_str(), v["message"].as_str()), (Some("scan_finished"), Some("online")));
    assert!(v["msg_id"].is_string(), "{v}");
    p.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_broker_url_is_a_one_line_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = MqttConfig { url: "http://127.0.0.1:1883".into(), ..MqttConfig::default() };
    let e = PublisherOptions::from_config(&cfg, RIG, dir.path().join("o.db")).unwrap_err();
    let msg = format!("{:#}", anyhow::Error::from(e));
    assert_eq!(msg, "invalid MQTT broker URL \"http://127.0.0.1:1883\": unknown scheme \"http\", expected mqtt:// or mqtts://");
}
