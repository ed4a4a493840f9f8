//! A season of nights against faults (issue 17): 30 scans of the simulated `tiny` rig with
//! `wheatd run` and a real Mosquitto, while a seeded schedule of faults stops the broker and
//! SIGKILLs the daemon at random points (capture, processing, publishing, idle). At the end
//! every night scanned has its summary and its `scan_finished` delivered (by `msg_id`), no
//! `msg_id` stands for two scans, the outbox is empty and no run is left open.
//!
//! The broker is stopped with SIGTERM and has persistence on: to the daemon that is the same
//! as a crash (its TCP connection closes, the next connect fails until the restart), and it lets
//! the observer (a persistent session, QoS 1) miss nothing the broker acknowledged while it was
//! itself reconnecting. A broker SIGKILL would lose what the broker had acknowledged and not yet
//! saved — the broker's durability, not the daemon's.
//!
//! A night is one `cmd/scan` (the schedule's own nights are tested in tests/daemon_night.rs and
//! tests/schedule.rs); processing runs few training steps, since what is tested here is the
//! record, not the measurement. Bounded: 30 nights, every wait bounded by [`WAIT`].

#[path = "daemon_support/mod.rs"]
mod support;

use std::collections::{BTreeMap, BTreeSet};
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use support::*;

const NIGHTS: usize = 30;
const SEED: u64 = 17;
const PLOT: &str = "sim-tiny-5";

/// `mosquitto_sub` with a persistent session (`-c`, QoS 1), appending `%r %t %p` lines to a
/// file; restarted (same client id) if it ever exits.
struct Observer {
    child: Child,
    port: u16,
    file: PathBuf,
}

impl Observer {
    fn start(port: u16, file: &Path) -> Observer {
        Observer { child: Observer::spawn(port, file), port, file: file.to_path_buf() }
    }

    fn spawn(port: u16, file: &Path) -> Child {
        let out = OpenOptions::new().create(true).append(true).open(file).unwrap();
        let child = Command::new("mosquitto_sub")
            .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-q", "1", "-c", "-i", "season-observer"])
            .args(["-t", &format!("{PREFIX}/#"), "-F", "%r %t %p"])
            .stdout(out)
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn mosquitto_sub (Debian package mosquitto-clients)");
        std::thread::sleep(Duration::from_millis(300));
        child
    }

    fn keep_alive(&mut self) {
        if self.child.try_wait().unwrap().is_some() {
            self.child = Observer::spawn(self.port, &self.file);
        }
    }

    /// Live (not retained) messages on `<prefix>/<suffix>`.
    fn live(&self, suffix: &str) -> Vec<serde_json::Value> {
        let topic = format!("{PREFIX}/{suffix}");
        std::fs::read_to_string(&self.file)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| {
                let (r, rest) = l.split_once(' ')?;
                let (t, payload) = rest.split_once(' ')?;
                (r == "0" && t == topic).then(|| serde_json::from_str(payload).ok()).flatten()
            })
            .collect()
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Every run finished and every plot scan published or failed.
fn all_done(db: &rusqlite::Connection) -> bool {
    count(db, "SELECT count(*) FROM runs WHERE finished_at IS NULL") == 0
        && count(db, "SELECT count(*) FROM plot_scans WHERE status NOT IN ('published', 'failed')") == 0
}

#[derive(Debug, Default)]
struct Faults {
    daemon_kills: usize,
    broker_outages: usize,
    /// Kills that found the daemon capturing, processing or publishing (not idle).
    kills_mid_night: usize,
}

#[test]
fn season_of_30_nights_with_broker_outages_and_daemon_kills_delivers_every_record_once_per_msg_id() {
    let t0 = Instant::now();
    let data = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut broker = Broker::start_persistent(port, data.path());
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &format!("mqtt://127.0.0.1:{port}"), FAST_CAPTURE);
    let text = std::fs::read_to_string(&config).unwrap().replace("steps = 200", "steps = 10");
    std::fs::write(&config, text).unwrap();
    let log = dir.path().join("wheatd.log");
    let mut observer = Observer::start(port, &dir.path().join("messages.txt"));
    let mut daemon = start_daemon(&config, &log);
    wait_for("state database", WAIT, || dir.path().join("store/state/wheatd.sqlite").exists());
    let db = state_db(dir.path());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED);
    let mut faults = Faults::default();
    let mut requested = Vec::new();

    for _night in 0..NIGHTS {
        requested.push(request_scan(port, &db));
        let fault = rng.gen_range(0..100);
        let delay = Duration::from_millis(rng.gen_range(0..4000));
        let down = Duration::from_millis(rng.gen_range(200..2000));
        if fault < 70 {
            std::thread::sleep(delay);
        }
        if fault < 35 || (70..85).contains(&fault) {
            // SIGKILL of the daemon (in 15 % of nights while the broker is down too).
            let outage = fault >= 70;
            if outage {
                broker.stop();
                faults.broker_outages += 1;
                std::thread::sleep(down / 2);
            }
            if !all_done(&db) {
                faults.kills_mid_night += 1;
            }
            assert!(Command::new("kill")
                .args(["-KILL", &daemon.id().to_string()])
                .status()
                .unwrap()
                .success());
            daemon.wait().unwrap();
            faults.daemon_kills += 1;
            std::thread::sleep(Duration::from_millis(rng.gen_range(0..500)));
            daemon = start_daemon(&config, &log);
            if outage {
                std::thread::sleep(down / 2);
                broker = Broker::start_persistent(port, data.path());
                observer.keep_alive();
            }
        } else if fault < 70 {
            broker.stop();
            faults.broker_outages += 1;
            std::thread::sleep(down);
            broker = Broker::start_persistent(port, data.path());
            observer.keep_alive();
        }
        wait_for("the night processed and published", WAIT, || all_done(&db));
    }

    let outbox = rusqlite::Connection::open(dir.path().join("store/state/outbox.sqlite")).unwrap();
    wait_for("outbox drained", WAIT, || count(&outbox, "SELECT count(*) FROM outbox") == 0);
    assert!(Command::new("kill").args(["-TERM", &daemon.id().to_string()]).status().unwrap().success());
    assert!(daemon.wait().unwrap().success(), "SIGTERM: clean exit");

    // The record, from the state database: which scans were made, and how they ended.
    let mut st = db.prepare("SELECT scan_id, status FROM plot_scans").unwrap();
    let scans: BTreeMap<String, String> =
        st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).unwrap().map(Result::unwrap).collect();
    let failed: Vec<_> = scans.iter().filter(|(_, s)| s.as_str() != "published").collect();
    assert!(failed.is_empty(), "every night published: {failed:?}");
    for id in &requested {
        assert!(scans.contains_key(id), "requested scan {id} was made");
    }
    assert!(scans.len() >= NIGHTS);
    let want: BTreeSet<String> = scans.keys().map(|s| format!("sim-rig:{s}:{PLOT}")).collect();
    let want_events: BTreeSet<String> = want.iter().map(|m| format!("{m}:scan_finished")).collect();

    // What the observer saw: each expected msg_id, nothing else, each for one scan only.
    let mut seen = BTreeSet::new();
    let mut delivered = 0;
    wait_for("every summary and scan_finished observed", WAIT, || {
        let summaries = observer.live(&format!("plot/{PLOT}/summary"));
        let ids: BTreeSet<String> =
            summaries.iter().map(|v| v["msg_id"].as_str().unwrap().to_string()).collect();
        let events: BTreeSet<String> = observer
            .live("events")
            .iter()
            .filter(|v| v["kind"] == "scan_finished")
            .map(|v| v["msg_id"].as_str().unwrap().to_string())
            .collect();
        delivered = summaries.len();
        seen = ids.clone();
        ids == want && events == want_events
    });
    for v in observer.live(&format!("plot/{PLOT}/summary")) {
        check_summary(&v);
        let scan = v["scan_id"].as_str().unwrap();
        assert_eq!(v["msg_id"].as_str().unwrap(), format!("sim-rig:{scan}:{PLOT}"), "one msg_id per scan");
    }
    let finished = observer.live("events").into_iter().filter(|v| v["kind"] == "scan_finished").count();
    eprintln!(
        "season: {} nights in {:.0} s; {} daemon SIGKILLs ({} mid-night), {} broker outages; \
         {} summaries delivered for {} msg_ids ({} redeliveries), {} scan_finished for {}",
        scans.len(),
        t0.elapsed().as_secs_f64(),
        faults.daemon_kills,
        faults.kills_mid_night,
        faults.broker_outages,
        delivered,
        seen.len(),
        delivered - seen.len(),
        finished,
        want_events.len()
    );
    let log_text = std::fs::read_to_string(&log).unwrap();
    if let Some(line) = log_text.lines().rev().find(|l| l.contains("processed")) {
        eprintln!("last night's processing: {line}");
    }
    assert!(faults.daemon_kills >= 5 && faults.broker_outages >= 5, "the seed injects faults: {faults:?}");
    drop(broker);
}
