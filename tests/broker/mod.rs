//! A real Mosquitto broker for integration tests: started on 127.0.0.1 with a config of its own,
//! waited for (bounded: 10 s, or an early exit reported with the broker's log), killed on drop.
//! Shared by tests/mqtt.rs, tests/rig_bridges.rs and tests/daemon_support via `#[path]`. Needs the
//! Debian package `mosquitto` (.ci/test installs it).

#![allow(dead_code)]

use std::fs::File;
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

fn mosquitto_binary() -> PathBuf {
    for p in ["/usr/sbin/mosquitto", "/usr/bin/mosquitto", "/usr/local/sbin/mosquitto"] {
        if Path::new(p).exists() {
            return p.into();
        }
    }
    panic!(
        "mosquitto not found: install the Debian packages mosquitto and mosquitto-clients (.ci/test does)"
    );
}

/// A port free on 127.0.0.1 at the time of the call.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A mosquitto process on 127.0.0.1, killed on drop.
pub struct Broker {
    child: Option<Child>,
    pub port: u16,
    dir: tempfile::TempDir,
}

impl Broker {
    pub fn start() -> Broker {
        Broker::start_on(free_port())
    }

    /// On a given port (a restarted broker keeps its clients' URL).
    pub fn start_on(port: u16) -> Broker {
        Broker::start_with(port, "persistence false\n")
    }

    /// On `port` with persistence in `data` (made writable for the `mosquitto` user the broker
    /// drops to when started as root): persistent sessions and their queued QoS 1 messages
    /// survive a [`stop`](Self::stop) and the next start on the same folder.
    pub fn start_persistent(port: u16, data: &Path) -> Broker {
        use std::os::unix::fs::PermissionsExt;
        std::fs::create_dir_all(data).unwrap();
        std::fs::set_permissions(data, std::fs::Permissions::from_mode(0o777)).unwrap();
        Broker::start_with(port, &format!("persistence true\npersistence_location {}/\n", data.display()))
    }

    fn start_with(port: u16, extra: &str) -> Broker {
        let dir = tempfile::tempdir().unwrap();
        let conf = dir.path().join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!("listener {port} 127.0.0.1\nallow_anonymous true\n{extra}log_dest stderr\n"),
        )
        .unwrap();
        let log = File::create(dir.path().join("mosquitto.log")).unwrap();
        let child = Command::new(mosquitto_binary())
            .arg("-c")
            .arg(&conf)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("spawn mosquitto");
        let mut b = Broker { child: Some(child), port, dir };
        for _ in 0..400 {
            if TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return b;
            }
            if let Some(status) = b.child.as_mut().unwrap().try_wait().unwrap() {
                panic!("mosquitto exited with {status}: {}", b.log());
            }
            std::thread::sleep(Duration::from_millis(25));
        }
        panic!("mosquitto did not listen on 127.0.0.1:{port} within 10 s: {}", b.log());
    }

    /// What the broker logged so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("mosquitto.log")).unwrap_or_default()
    }

    pub fn url(&self) -> String {
        format!("mqtt://127.0.0.1:{}", self.port)
    }

    /// SIGKILL: the broker vanishes without closing anything cleanly.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Broker {
    /// SIGTERM, then waits: the broker closes its connections and saves its persistence.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill").args(["-TERM", &c.id().to_string()]).status();
            let _ = c.wait();
        }
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        self.kill();
    }
}
