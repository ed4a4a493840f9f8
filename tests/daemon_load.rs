//! Load on the running daemon (issue 17): 10 000 `cmd/scan` messages that must all be refused
//! — malformed, oversized (above `mqtt.max_command_bytes`), unknown plot, retained — sent to
//! `wheatd run` in five bursts of 2 000 through one `mosquitto_pub -l` each. The daemon stays on
//! the same connection (no second `online`), still takes a valid command afterwards, and its
//! resident memory after the fifth burst is within a bound of what it was after the first
//! (measured from `/proc/<pid>/status`; the figures are printed). The message-by-message
//! accounting (every command handed on, rejected or dropped, with its event) is
//! tests/mqtt.rs's `command_burst_*` test on the publisher itself.

#[path = "daemon_support/mod.rs"]
mod support;

use std::io::Write;
use std::process::{Command, Stdio};

use support::*;

/// Bursts, and messages per burst.
const BURSTS: usize = 5;
const PER_BURST: usize = 2_000;
/// Growth of resident memory allowed between the first burst and the last, kB: one burst's
/// payloads (2 000 messages, 1/4 of them 70 kB) would be 35 MB if anything kept them.
const RSS_GROWTH_LIMIT_KB: u64 = 16 * 1024;

fn status_kb(pid: u32, key: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = text.lines().find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("{key} in {text}"));
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// One `mosquitto_pub -l`: every line of `lines` is a message on `cmd/scan` (QoS 1).
fn publish_lines(port: u16, lines: &[String], retain: bool) {
    let mut cmd = Command::new("mosquitto_pub");
    cmd.args(["-h", "127.0.0.1", "-p", &port.to_string(), "-q", "1", "-l"])
        .args(["-t", &format!("{PREFIX}/cmd/scan")]);
    if retain {
        cmd.arg("-r");
    }
    let mut child = cmd.stdin(Stdio::piped()).stderr(Stdio::null()).spawn().expect("mosquitto_pub");
    let mut stdin = child.stdin.take().unwrap();
    for l in lines {
        stdin.write_all(l.as_bytes()).unwrap();
        stdin.write_all(b"\n").unwrap();
    }
    drop(stdin);
    assert!(child.wait().unwrap().success(), "mosquitto_pub");
}

#[test]
fn ten_thousand_refused_commands_cost_no_connection_and_no_memory() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    let rec = Recorder::start(broker.port);
    let mut daemon = start_daemon(&config, &dir.path().join("wheatd.log"));
    rec.wait("online", "status", |m| m.payload == "online");
    let pid = daemon.id();
    let oversized = format!("{{\"plot\": \"{}\"}}", "x".repeat(70_000));
    let mut rss = Vec::new();
    for burst in 0..BURSTS {
        let lines: Vec<String> = (0..PER_BURST)
            .map(|i| match i % 4 {
                0 => format!("{{\"plot\": {i}}}"),
                1 => oversized.clone(),
                2 => format!("{{\"plot\": \"no-such-plot-{burst}-{i}\"}}"),
                _ => format!("[{i}, \"not an object\"]"),
            })
            .collect();
        publish_lines(broker.port, &lines, false);
        // A few retained ones too: live they are refused for their payload, and the last one
        // stays on the broker (cleared below).
        publish_lines(broker.port, &lines[..8], true);
        // The burst is taken once its last rejection is announced (events are best effort and
        // may be dropped under load, so wait for any rejection naming this burst's plots or
        // for the logs to go quiet).
        let marker = format!("no-such-plot-{burst}-");
        wait_for("the burst handled", WAIT, || {
            rec.events("command_rejected").iter().any(|v| v["message"].as_str().unwrap().contains(&marker))
        });
        std::thread::sleep(std::time::Duration::from_millis(500));
        rss.push(status_kb(pid, "VmRSS:"));
    }
    let peak = status_kb(pid, "VmHWM:");
    let online = rec.on("status").iter().filter(|m| m.payload == "online").count();
    assert_eq!(online, 1, "one connection for all {} commands", BURSTS * PER_BURST);
    let rejected = rec.events("command_rejected").len();
    eprintln!(
        "daemon under {} refused commands: VmRSS after each burst {:?} kB, peak {peak} kB; \
         {rejected} command_rejected events seen",
        BURSTS * PER_BURST,
        rss
    );
    let growth = rss.last().unwrap().saturating_sub(rss[0]);
    assert!(growth < RSS_GROWTH_LIMIT_KB, "resident memory grew {growth} kB over the bursts: {rss:?}");
    // Still listening on the same connection: a valid command is accepted.
    let mut pub_valid = Command::new("mosquitto_pub");
    pub_valid
        .args(["-h", "127.0.0.1", "-p", &broker.port.to_string(), "-q", "1", "-r", "-n"])
        .args(["-t", &format!("{PREFIX}/cmd/scan")]);
    assert!(pub_valid.status().unwrap().success(), "retained command cleared");
    publish_lines(broker.port, &["{}".to_string()], false);
    rec.wait("accepted", "events", |m| m.json()["kind"] == "command_accepted");
    assert!(Command::new("kill").args(["-TERM", &pid.to_string()]).status().unwrap().success());
    assert!(daemon.wait().unwrap().success());
}
