//! Operations glue: MQTT credentials (never in the config), the Home Assistant discovery
//! documents of the configured plots, the seasons of the plots from the state database
//! ([`seasons`], `wheatd season`), and systemd notifications (`Type=notify`: READY, STATUS,
//! WATCHDOG, STOPPING; no-ops outside systemd).
//!
//! The password is read from `mqtt.password_file`, or else from
//! `$CREDENTIALS_DIRECTORY/mqtt-password` (systemd `LoadCredential=mqtt-password:...`); the
//! user name is `mqtt.username`. A trailing newline is stripped.

use std::path::PathBuf;
use std::time::Duration;

use sd_notify::NotifyState;

use super::DaemonError;
use crate::config::{Config, MqttConfig};
use crate::publish::{Credentials, Discovery, DiscoveryPlot, PublishError, Topics};

/// Name of the systemd credential holding the MQTT password.
pub const PASSWORD_CREDENTIAL: &str = "mqtt-password";

/// `(username, password)` for the broker, or `None` for anonymous access.
pub fn load_credentials(cfg: &MqttConfig) -> Result<Option<Credentials>, DaemonError> {
    let from_env = std::env::var_os("CREDENTIALS_DIRECTORY")
        .map(|d| PathBuf::from(d).join(PASSWORD_CREDENTIAL))
        .filter(|p| p.exists());
    let file = cfg.password_file.clone().or(from_env);
    match (&cfg.username, file) {
        (None, None) => Ok(None),
        (None, Some(f)) => Err(DaemonError::Credentials(format!(
            "a password is configured ({}) but mqtt.username is not set",
            f.display()
        ))),
        (Some(u), None) => Err(DaemonError::Credentials(format!(
            "mqtt.username is {u:?} but there is no password: set mqtt.password_file or provide the systemd credential {PASSWORD_CREDENTIAL}"
        ))),
        (Some(u), Some(f)) => {
            let text = std::fs::read_to_string(&f)
                .map_err(|e| DaemonError::Credentials(format!("cannot read the password file {}: {e}", f.display())))?;
            let pw = text.strip_suffix('\n').unwrap_or(&text);
            let pw = pw.strip_suffix('\r').unwrap_or(pw);
            if pw.is_empty() {
                return Err(DaemonError::Credentials(format!("the password file {} is empty", f.display())));
            }
            Ok(Some(Credentials { username: u.clone(), password: pw.to_string() }))
        }
    }
}

/// The season of every plot `cfg`'s daemon has scanned (or of `plot` alone), in plot id order,
/// read from its state database. Errors when the database does not exist (the daemon has not
/// run with this `storage.root`) or `plot` has never been scanned.
pub fn seasons(
    cfg: &Config,
    plot: Option<&str>,
) -> Result<Vec<crate::pipeline::season::PlotSeason>, DaemonError> {
    let path = cfg.storage.root.join("state/wheatd.sqlite");
    if !path.exists() {
        return Err(DaemonError::State {
            path,
            msg: "no state database: the daemon has not run with this storage.root".into(),
        });
    }
    let db = super::state::StateDb::open(&path)?;
    let scanned = db.scanned_plots()?;
    let plots: Vec<String> = match plot {
        Some(p) if scanned.iter().any(|s| s == p) => vec![p.to_string()],
        Some(p) => {
            return Err(DaemonError::Failed(format!(
                "plot {p:?} has never been scanned (scanned: {})",
                if scanned.is_empty() { "none".to_string() } else { scanned.join(", ") }
            )))
        }
        None => scanned,
    };
    plots
        .iter()
        .map(|p| {
            let nights = db.season_nights(p)?;
            crate::pipeline::season::PlotSeason::build(&cfg.rig.id, p, &nights)
                .map_err(|e| DaemonError::Failed(e.to_string()))
        })
        .collect()
}

/// The Home Assistant discovery documents of `cfg`'s rig and plots, when
/// `mqtt.homeassistant.enabled`.
pub fn discovery(cfg: &Config) -> Result<Option<Discovery>, PublishError> {
    let ha = &cfg.mqtt.homeassistant;
    if !ha.enabled {
        return Ok(None);
    }
    let topics = Topics::from_config(&cfg.mqtt, &cfg.rig.id)?;
    let plots: Vec<DiscoveryPlot> = cfg
        .plots
        .iter()
        .map(|p| DiscoveryPlot {
            id: p.id.clone(),
            rows: p.rows.iter().map(|r| (r.index, r.genotype.clone())).collect(),
        })
        .collect();
    Discovery::new(&ha.discovery_prefix, &topics, &cfg.rig.id, &plots).map(Some)
}

fn notify(state: &[NotifyState<'_>]) {
    if std::env::var_os("NOTIFY_SOCKET").is_some() {
        if let Err(e) = sd_notify::notify(state) {
            tracing::debug!(error = %e, "sd_notify failed");
        }
    }
}

/// Tells systemd the daemon is up.
pub fn notify_ready() {
    notify(&[NotifyState::Ready, NotifyState::Status("idle")]);
}

/// Sets the one-line status `systemctl status` shows.
pub fn notify_status(status: &str) {
    notify(&[NotifyState::Status(status)]);
}

/// Feeds the watchdog.
pub fn notify_watchdog() {
    notify(&[NotifyState::Watchdog]);
}

/// Tells systemd a stop has begun.
pub fn notify_stopping() {
    notify(&[NotifyState::Stopping, NotifyState::Status("stopping")]);
}

/// `WatchdogSec=` of the unit, when systemd asked for watchdog pings.
pub fn watchdog_interval() -> Option<Duration> {
    sd_notify::watchdog_enabled()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discovery_covers_every_configured_plot_and_row_only_when_enabled() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/fip.toml");
        let mut cfg = Config::load(&path).unwrap();
        assert!(cfg.mqtt.homeassistant.enabled, "fip.toml shows discovery on");
        let rows: usize = cfg.plots.iter().map(|p| p.rows.len()).sum();
        let d = discovery(&cfg).unwrap().unwrap();
        assert_eq!(d.entries().len(), 3 + cfg.plots.len() + 3 * rows);
        let first_row = &cfg.plots[0].rows[0];
        let doc = d
            .entries()
            .iter()
            .find(|e| e.topic.ends_with(&format!("_row{}_length_cm/config", first_row.index)))
            .expect("a length sensor for the first row");
        assert!(doc.payload.contains(&first_row.genotype), "{}", doc.payload);
        cfg.mqtt.homeassistant.enabled = false;
        assert!(discovery(&cfg).unwrap().is_none());
    }

    #[test]
    fn credentials_from_a_file_and_their_errors() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("pw");
        std::fs::write(&f, "s3cret\n").unwrap();
        let mut cfg = MqttConfig {
            username: Some("rig".into()),
            password_file: Some(f.clone()),
            ..MqttConfig::default()
        };
        let c = load_credentials(&cfg).unwrap().unwrap();
        assert_eq!(c, Credentials { username: "rig".into(), password: "s3cret".into() });
        let shown = format!("{c:?}");
        assert!(shown.contains("rig") && !shown.contains("s3cret"), "Debug hides the password: {shown}");
        std::fs::write(&f, "\n").unwrap();
        assert!(load_credentials(&cfg).unwrap_err().to_string().contains("is empty"));
        cfg.password_file = Some(dir.path().join("missing"));
        assert!(load_credentials(&cfg).unwrap_err().to_string().contains("cannot read the password file"));
        cfg.username = None;
        assert!(load_credentials(&cfg).unwrap_err().to_string().contains("mqtt.username is not set"));
    }
}
