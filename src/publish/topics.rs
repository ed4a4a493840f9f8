//! Topic names of the MQTT contract (DESIGN.md §6) and the rules for ids used in them.
//!
//! Under the prefix (default `wheat3dgs/<rig_id>`, `<rig_id>` replaced by the rig id):
//!
//! | topic                      | QoS | retained | payload                                  |
//! |----------------------------|-----|----------|------------------------------------------|
//! | `status`                   | 1   | yes      | `online` / `stopped`; last will `offline` |
//! | `state`                    | 1   | yes      | [`StatePayload`](super::StatePayload) JSON |
//! | `plot/<plot_id>/summary`   | 1   | yes      | [`PlotSummary`](super::PlotSummary) JSON   |
//! | `plot/<plot_id>/season`    | 1   | yes      | [`PlotSeason`](crate::pipeline::season::PlotSeason) JSON |
//! | `stats`                    | 1   | no       | [`StatsPayload`](super::StatsPayload) JSON |
//! | `events`                   | 1   | no       | [`EventPayload`](super::EventPayload) JSON |
//! | `cmd/scan`                 | 1   | —        | subscribed: [`ScanCommand`](super::ScanCommand) JSON |
//!
//! This module is the only place in the crate that spells a topic (an architecture invariant).

use super::error::{PublishError, Result};

/// The placeholder in the configured prefix that is replaced by the rig id.
pub const RIG_ID_PLACEHOLDER: &str = "<rig_id>";

pub use wheat3dgs_core::ids::MAX_ID_LEN;

/// [`wheat3dgs_core::ids::check_id`] with this module's error type.
pub fn check_id(what: &'static str, value: &str) -> Result<()> {
    Ok(wheat3dgs_core::ids::check_id(what, value)?)
}

/// The retained values of the `status` topic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// Published (retained) right after every connect.
    Online,
    /// Published (retained) on a clean shutdown.
    Stopped,
    /// The last will: the broker publishes it when the connection drops without DISCONNECT.
    Offline,
}

impl Status {
    /// The payload text.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Online => "online",
            Status::Stopped => "stopped",
            Status::Offline => "offline",
        }
    }
}

/// The topics of one rig.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Topics {
    prefix: String,
}

impl Topics {
    /// Topics under `prefix_template` with every `<rig_id>` replaced by `rig_id`.
    ///
    /// The prefix must be non-empty, must not start or end with `/`, must not contain empty
    /// levels (`//`), wildcards (`+`, `#`) or NUL, and must not start with `$` (reserved for
    /// broker topics).
    pub fn new(prefix_template: &str, rig_id: &str) -> Result<Topics> {
        check_id("rig id", rig_id)?;
        let prefix = prefix_template.replace(RIG_ID_PLACEHOLDER, rig_id);
        let bad = |reason: &str| PublishError::BadName {
            what: "MQTT topic prefix",
            value: prefix_template.to_string(),
            reason: reason.into(),
        };
        if prefix.is_empty() {
            return Err(bad("must not be empty"));
        }
        if prefix.starts_with('/') || prefix.ends_with('/') {
            return Err(bad("must not start or end with '/'"));
        }
        if prefix.contains("//") {
            return Err(bad("must not contain an empty level ('//')"));
        }
        if prefix.starts_with('$') {
            return Err(bad("must not start with '$' (reserved for the broker)"));
        }
        if let Some(c) = prefix.chars().find(|c| matches!(c, '+' | '#' | '\0')) {
            return Err(bad(&format!("must not contain {c:?}")));
        }
        // Longest suffix is `/plot/<id>/summary`; MQTT topics are at most 65535 bytes.
        if prefix.len() + MAX_ID_LEN + 14 > 65535 {
            return Err(bad("too long for an MQTT topic"));
        }
        Ok(Topics { prefix })
    }

    /// Topics from the `[mqtt]` config section.
    pub fn from_config(cfg: &crate::config::MqttConfig, rig_id: &str) -> Result<Topics> {
        Topics::new(&cfg.prefix, rig_id)
    }

    /// The prefix with the rig id filled in.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn join(&self, rest: &str) -> String {
        format!("{}/{rest}", self.prefix)
    }

    /// `status`: `online` / `stopped` / last will `offline`, retained.
    pub fn status(&self) -> String {
        self.join("status")
    }

    /// `state`: the scan state machine, retained JSON.
    pub fn state(&self) -> String {
        self.join("state")
    }

    /// `stats`: periodic health figures, not retained.
    pub fn stats(&self) -> String {
        self.join("stats")
    }

    /// `events`: camera loss, retries, faults, rejected commands; not retained.
    pub fn events(&self) -> String {
        self.join("events")
    }

    /// `cmd/scan`: the only topic the daemon subscribes to.
    pub fn cmd_scan(&self) -> String {
        self.join("cmd/scan")
    }

    /// `plot/<plot_id>/summary`: the retained plot summary.
    pub fn summary(&self, plot_id: &str) -> Result<String> {
        check_id("plot id", plot_id)?;
        Ok(self.join(&format!("plot/{plot_id}/summary")))
    }

    /// `plot/<plot_id>/reprocessed`: summaries of `wheatd reprocess` runs (QoS 1 through the
    /// outbox, not retained; `result_version` and `msg_id` name the run).
    pub fn reprocessed(&self, plot_id: &str) -> Result<String> {
        check_id("plot id", plot_id)?;
        Ok(self.join(&format!("plot/{plot_id}/reprocessed")))
    }

    /// `plot/<plot_id>/season`: the retained season of the plot
    /// ([`PlotSeason`](crate::pipeline::season::PlotSeason)).
    pub fn season(&self, plot_id: &str) -> Result<String> {
        check_id("plot id", plot_id)?;
        Ok(self.join(&format!("plot/{plot_id}/season")))
    }

    /// Filter matching the summaries of every plot (for subscribers): `plot/+/summary`.
    pub fn summary_filter(&self) -> String {
        self.join("plot/+/summary")
    }

    /// Filter matching every topic of the rig: `#`.
    pub fn all_filter(&self) -> String {
        self.join("#")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_prefix_gives_the_contract_topics() {
        let t = Topics::new("wheat3dgs/<rig_id>", "fip-1").unwrap();
        assert_eq!(t.prefix(), "wheat3dgs/fip-1");
        assert_eq!(t.status(), "wheat3dgs/fip-1/status");
        assert_eq!(t.state(), "wheat3dgs/fip-1/state");
        assert_eq!(t.stats(), "wheat3dgs/fip-1/stats");
        assert_eq!(t.events(), "wheat3dgs/fip-1/events");
        assert_eq!(t.cmd_scan(), "wheat3dgs/fip-1/cmd/scan");
        assert_eq!(t.summary("plot_07").unwrap(), "wheat3dgs/fip-1/plot/plot_07/summary");
        assert_eq!(t.summary_filter(), "wheat3dgs/fip-1/plot/+/summary");
        assert_eq!(t.all_filter(), "wheat3dgs/fip-1/#");
    }

    #[test]
    fn prefix_without_placeholder_and_default_config() {
        let t = Topics::new("site/a/rigs", "r1").unwrap();
        assert_eq!(t.status(), "site/a/rigs/status");
        let t = Topics::from_config(&crate::config::MqttConfig::default(), "r2").unwrap();
        assert_eq!(t.prefix(), "wheat3dgs/r2");
    }

    #[test]
    fn bad_prefixes_are_rejected_naming_the_prefix() {
        for (prefix, needle) in [
            ("", "empty"),
            ("/wheat3dgs/<rig_id>", "start or end"),
            ("wheat3dgs/<rig_id>/", "start or end"),
            ("wheat3dgs//<rig_id>", "empty level"),
            ("wheat3dgs/+/<rig_id>", "'+'"),
            ("wheat3dgs/#", "'#'"),
            ("$SYS/<rig_id>", "'$'"),
        ] {
            let e = Topics::new(prefix, "r1").unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains(&format!("{prefix:?}")), "{prefix:?}: {e}");
        }
    }

    #[test]
    fn ids_with_topic_characters_are_rejected() {
        let t = Topics::new("w/<rig_id>", "r1").unwrap();
        for id in ["", "a/b", "a+b", "#", "a b", "ä", &"x".repeat(MAX_ID_LEN + 1)] {
            let e = t.summary(id).unwrap_err().to_string();
            assert!(e.starts_with("invalid plot id"), "{id:?}: {e}");
            assert!(Topics::new("w/<rig_id>", id).is_err(), "rig id {id:?}");
        }
        assert!(t.summary(&"x".repeat(MAX_ID_LEN)).is_ok());
        assert!(check_id("scan id", "20260612T0100Z.p1-2_b").is_ok());
    }

    #[test]
    fn status_payloads() {
        assert_eq!(
            [Status::Online, Status::Stopped, Status::Offline].map(Status::as_str),
            ["online", "stopped", "offline"]
        );
    }
}
