//! Shared by the daemon integration tests: a real Mosquitto on 127.0.0.1 (killed on drop), a
//! `mosquitto_sub` recorder of everything under the rig's prefix, the `wheatd` binary, and a
//! simulated `tiny` rig config. Every wait is bounded ([`WAIT`]); waits are failure bounds,
//! not timing assertions. Needs the Debian packages `mosquitto` and `mosquitto-clients`.

#![allow(dead_code)]

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Upper bound of every wait (a night of the `tiny` plot on a busy 2-core machine included).
pub const WAIT: Duration = Duration::from_secs(300);
pub const PREFIX: &str = "wheat3dgs/sim-rig";

#[path = "../broker/mod.rs"]
mod broker;
#[allow(unused_imports)] // not every test file uses both
pub use broker::{free_port, Broker};

/// One message as a subscriber saw it.
#[derive(Clone, Debug)]
pub struct Msg {
    pub topic: String,
    pub retained: bool,
    pub payload: String,
}

impl Msg {
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.payload)
            .unwrap_or_else(|e| panic!("{}: {e}: {}", self.topic, self.payload))
    }
}

/// `mosquitto_sub` on `<prefix>/#`, recording into a file.
pub struct Recorder {
    child: Child,
    file: PathBuf,
    _dir: tempfile::TempDir,
}

impl Recorder {
    pub fn start(port: u16) -> Recorder {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("messages.txt");
        let out = File::create(&file).unwrap();
        let child = Command::new("mosquitto_sub")
            .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-q", "1", "-t", &format!("{PREFIX}/#")])
            .args(["-F", "%r %t %p"])
            .stdout(out)
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn mosquitto_sub (Debian package mosquitto-clients)");
        std::thread::sleep(Duration::from_millis(300));
        Recorder { child, file, _dir: dir }
    }

    pub fn messages(&self) -> Vec<Msg> {
        let text = std::fs::read_to_string(&self.file).unwrap_or_default();
        text.lines()
            .filter_map(|l| {
                let (r, rest) = l.split_once(' ')?;
                let (topic, payload) = rest.split_once(' ').unwrap_or((rest, ""));
                Some(Msg { topic: topic.to_string(), retained: r == "1", payload: payload.to_string() })
            })
            .collect()
    }

    pub fn on(&self, suffix: &str) -> Vec<Msg> {
        let t = format!("{PREFIX}/{suffix}");
        self.messages().into_iter().filter(|m| m.topic == t).collect()
    }

    /// Waits until a message on `suffix` satisfies `f`; returns it.
    pub fn wait(&self, what: &str, suffix: &str, f: impl Fn(&Msg) -> bool) -> Msg {
        let mut found = None;
        wait_for(what, WAIT, || {
            found = self.on(suffix).into_iter().find(|m| f(m));
            found.is_some()
        });
        found.unwrap()
    }

    pub fn events(&self, kind: &str) -> Vec<Value> {
        self.on("events").iter().map(Msg::json).filter(|v| v["kind"] == kind).collect()
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Polls `f` every 100 ms until it is true; panics after `limit`.
pub fn wait_for(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

pub fn wheatd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_wheatd"));
    c.env("RUST_LOG", "info").stdin(Stdio::null());
    c
}

/// `wheatd run --config <config>`, its log appended to `log`.
pub fn start_daemon(config: &Path, log: &Path) -> Child {
    let log = std::fs::OpenOptions::new().create(true).append(true).open(log).unwrap();
    wheatd().args(["run", "--config"]).arg(config).stderr(Stdio::from(log)).spawn().unwrap()
}

/// A `tiny` simulated rig config under `root` for broker `url`, `capture` appended.
pub fn write_config(root: &Path, url: &str, extra: &str) -> PathBuf {
    write_preset_config(wheat3dgs::sim::Preset::Tiny, 5, root, url, extra)
}

/// [`write_config`] for the simulated rig of any preset and seed.
pub fn write_preset_config(
    preset: wheat3dgs::sim::Preset,
    seed: u64,
    root: &Path,
    url: &str,
    extra: &str,
) -> PathBuf {
    let text = wheat3dgs::daemon::demo::simulated_config_toml(preset, seed, &root.join("store"), url);
    // The simulated config's night starts at 22:00 UTC: run between then and 05:00, `wheatd
    // run` would catch that night up and scan. Tests get a night whose window closed 11 h ago.
    let now = time::OffsetDateTime::now_utc();
    let mut text = with_schedule(&text, now + time::Duration::hours(12), now + time::Duration::hours(13));
    text.push('\n');
    text.push_str(extra);
    let path = root.join("wheatd.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `[capture]` with short timeouts (the mocks run on the real clock).
pub const FAST_CAPTURE: &str = "[capture]\ntimeout_ms = 300\nretries = 2\nmin_cameras = 9\noffline_after_s = 1.0\nreconnect_min_s = 0.2\nreconnect_max_s = 1.0\n";

/// `text` with its `[schedule]` replaced by one starting daily at `start`'s UTC hour and minute,
/// its window ending at `end`'s.
fn with_schedule(text: &str, start: time::OffsetDateTime, end: time::OffsetDateTime) -> String {
    let at = text.find("[schedule]\n").expect("a [schedule] table");
    let window = at + text[at..].find("window_end = ").expect("schedule.window_end");
    let line_end = window + text[window..].find('\n').unwrap_or(text.len() - window);
    let block = format!(
        "[schedule]\ncron = \"{} {} * * *\"\ntimezone = \"UTC\"\nwindow_end = \"{:02}:{:02}\"",
        start.minute(),
        start.hour(),
        end.hour(),
        end.minute()
    );
    format!("{}{block}{}", &text[..at], &text[line_end..])
}

/// Replaces the `[schedule]` of a config with one whose last start was a minute ago (UTC)
/// and whose window is open for three more hours: `wheatd run` catches it up at once.
pub fn catch_up_now(config: &Path) {
    let now = time::OffsetDateTime::now_utc() - time::Duration::minutes(1);
    let text = std::fs::read_to_string(config).unwrap();
    std::fs::write(config, with_schedule(&text, now, now + time::Duration::hours(3))).unwrap();
}

/// The daemon's state database.
pub fn state_db(root: &Path) -> rusqlite::Connection {
    rusqlite::Connection::open(root.join("store/state/wheatd.sqlite")).unwrap()
}

/// Checks a summary payload against the contract: every key, the plot's six rows with their
/// genotypes, a finite held-out PSNR, and plausible traits wherever a row has measured heads.
///
/// Heads are not required: on the 160 px `tiny` preset with a few hundred training steps the
/// pipeline finds no instances yet (it reports the warning "no wheat heads were found").
pub fn check_summary(v: &Value) {
    assert_eq!(v["schema"], "wheat3dgs.plot-summary/1");
    for key in [
        "msg_id",
        "scan_id",
        "plot_id",
        "captured_at",
        "n_views",
        "n_heads",
        "rows",
        "anova",
        "quality",
        "warnings",
    ] {
        assert!(v.get(key).is_some(), "summary lacks {key}: {v}");
    }
    let msg_id = v["msg_id"].as_str().unwrap();
    assert_eq!(
        msg_id,
        format!("sim-rig:{}:{}", v["scan_id"].as_str().unwrap(), v["plot_id"].as_str().unwrap())
    );
    let rows = v["rows"].as_array().expect("rows");
    let genotypes: Vec<&str> = rows.iter().filter_map(|r| r["genotype"].as_str()).collect();
    assert_eq!(genotypes, ["G01", "G02", "G03", "G04", "G05", "G06"], "{v}");
    let psnr = v["quality"]["psnr"].as_f64().expect("held-out PSNR");
    assert!(psnr.is_finite() && psnr > 5.0, "PSNR {psnr}");
    let mut heads = 0;
    for r in rows {
        heads += r["n_heads"].as_u64().unwrap();
        if let Some(l) = r["length_cm"]["mean"].as_f64() {
            // Simulated wheat heads are 4..15 cm long (sim genotypes); generous bounds.
            assert!((1.0..30.0).contains(&l), "implausible length {l} cm in {r}");
        }
        if let Some(w) = r["width_cm"]["mean"].as_f64() {
            assert!((0.2..5.0).contains(&w), "implausible width {w} cm in {r}");
        }
    }
    assert_eq!(v["n_heads"].as_u64(), Some(heads), "n_heads is the sum of the rows'");
}

/// The one number `sql` selects.
pub fn count(db: &rusqlite::Connection, sql: &str) -> i64 {
    db.query_row(sql, [], |r| r.get(0)).unwrap()
}

/// The scan ids of the daemon's runs, oldest first.
pub fn run_ids(db: &rusqlite::Connection) -> Vec<String> {
    let mut st = db.prepare("SELECT scan_id FROM runs ORDER BY started_at").unwrap();
    st.query_map([], |r| r.get(0)).unwrap().map(Result::unwrap).collect()
}

/// Publishes `cmd/scan` until the daemon records a new run; returns its scan id. A command sent
/// while the daemon was not yet subscribed is lost (the broker keeps no non-retained messages
/// for a clean session), hence the retries: at most 20, 5 s each.
pub fn request_scan(port: u16, db: &rusqlite::Connection) -> String {
    let before = run_ids(db);
    for _ in 0..20 {
        let _ = Command::new("mosquitto_pub")
            .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-q", "1"])
            .args(["-t", &format!("{PREFIX}/cmd/scan"), "-m", "{}"])
            .stderr(Stdio::null())
            .status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(5) {
            if let Some(id) = run_ids(db).into_iter().find(|id| !before.contains(id)) {
                return id;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    panic!("the daemon took no cmd/scan in 20 tries");
}
