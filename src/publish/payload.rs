//! The JSON payloads of the MQTT contract (DESIGN.md §6): `state`, `stats` and `events`; the
//! plot summary is `wheat3dgs_pipeline::summary` (re-exported here), the one type the
//! pipeline writes and this layer publishes.
//!
//! Times are RFC 3339 in UTC (`2026-06-12T01:00:00.250Z`). Missing numbers are `null`: a row
//! statistic that needs more heads than the row has (sd of one head), an ANOVA that cannot be
//! computed, an F statistic that is infinite (every row constant, means differ; p is then 0).
//!
use serde::{Deserialize, Serialize};
use time::OffsetDateTime;

use super::error::{PublishError, Result};
pub use wheat3dgs_pipeline::summary::{
    msg_id, AnovaStats, AnovaTraits, PlotSummary, Quality, RowTraits, SummaryInput, TraitStats,
    SUMMARY_SCHEMA,
};

/// Event kinds the publisher itself emits on `events`. The daemon's own kinds are free text in
/// snake case, by convention `camera_lost`, `camera_restored`, `retry`, `fault`,
/// `scan_started`, `scan_finished`, `scan_failed`, `disk_low`.
pub mod kinds {
    /// A `cmd/scan` message did not match its schema (or was retained) and was ignored.
    pub const COMMAND_REJECTED: &str = "command_rejected";
    /// A valid `cmd/scan` could not be handed to the daemon (its command queue is full).
    pub const COMMAND_DROPPED: &str = "command_dropped";
    /// The Vulkan device was lost while training a plot, which was trained again on the CPU
    /// (severity warning; the night's summary says so too, in `gpu_fallback` and `warnings`,
    /// so the event is best effort).
    pub const GPU_FALLBACK: &str = "gpu_fallback";

    /// Kinds that are part of a night's record (DESIGN.md §6, round 2): they go through the
    /// outbox like summaries, with a `msg_id`, and survive broker outages and restarts.
    /// `camera_lost` is the daemon's name for a camera going offline.
    pub const RECORDED: &[&str] =
        &["scan_finished", "scan_failed", "camera_offline", "camera_lost", "disk_low"];

    /// Whether events of `kind` go through the outbox ([`RECORDED`]).
    pub fn is_recorded(kind: &str) -> bool {
        RECORDED.contains(&kind)
    }
}

/// Now, in UTC, to the millisecond (what every payload time uses).
pub fn now_utc() -> OffsetDateTime {
    let now = OffsetDateTime::now_utc();
    let ms = now.millisecond();
    now.replace_millisecond(ms).unwrap_or(now)
}

/// Phase of the scan state machine, as published on `state`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Idle,
    Moving,
    Capturing,
    Processing,
    Publishing,
}

/// The retained `state` payload.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatePayload {
    pub phase: Phase,
    /// Plot being scanned or processed.
    pub plot: Option<String>,
    /// Rig position of the scan, 1-based (`null` when not at one).
    pub position: Option<u32>,
    pub scan_id: Option<String>,
    /// Progress of the current phase, 0..1.
    pub progress: f64,
    /// Next scheduled scan.
    #[serde(with = "time::serde::rfc3339::option", default)]
    pub next_scan: Option<OffsetDateTime>,
    #[serde(with = "time::serde::rfc3339")]
    pub updated_at: OffsetDateTime,
}

impl StatePayload {
    /// A state in `phase` with nothing else known, updated now.
    pub fn new(phase: Phase) -> StatePayload {
        StatePayload {
            phase,
            plot: None,
            position: None,
            scan_id: None,
            progress: 0.0,
            next_scan: None,
            updated_at: now_utc(),
        }
    }

    /// Checks the schema's ranges: progress in 0..1.
    pub fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.progress) {
            return Err(PublishError::BadPayload {
                what: "state",
                reason: format!("progress must be in 0..1, found {}", self.progress),
            });
        }
        Ok(())
    }

    /// JSON payload.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("state serializes")
    }
}

/// How a scan ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanOutcome {
    Ok,
    /// Finished with missing cameras or views.
    Partial,
    Failed,
}

/// The last finished scan, in `stats`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LastScan {
    pub scan_id: String,
    pub plot_id: Option<String>,
    pub outcome: ScanOutcome,
    #[serde(with = "time::serde::rfc3339")]
    pub finished_at: OffsetDateTime,
}

/// The `stats` payload, published every `stats_interval` (60 s) while connected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatsPayload {
    pub cameras_online: u32,
    pub cameras_total: u32,
    /// Scans waiting to be captured or processed.
    pub queue_len: usize,
    /// Summaries in the outbox not yet acknowledged by the broker; the publisher fills it in.
    pub outbox_len: usize,
    /// Free space of the storage root, GiB.
    pub disk_free_gb: f64,
    pub last_scan: Option<LastScan>,
    /// When the daemon took these figures.
    #[serde(with = "time::serde::rfc3339")]
    pub at: OffsetDateTime,
}

impl StatsPayload {
    /// JSON payload.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("stats serializes")
    }
}

/// Severity of an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    Info,
    Warning,
    Error,
}

/// The `events` payload.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventPayload {
    /// What happened, snake case (see [`kinds`]).
    pub kind: String,
    pub severity: Severity,
    pub message: String,
    #[serde(with = "time::serde::rfc3339")]
    pub at: OffsetDateTime,
    /// Stable id for de-duplication, set on [recorded](kinds::RECORDED) events when they are
    /// stored in the outbox (`<client_id>:event:<unix ms>:<n>`); absent on best-effort ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub msg_id: Option<String>,
}

impl EventPayload {
    /// An event happening now.
    pub fn new(kind: impl Into<String>, severity: Severity, message: impl Into<String>) -> EventPayload {
        EventPayload { kind: kind.into(), severity, message: message.into(), at: now_utc(), msg_id: None }
    }

    /// The same event with a stable `msg_id` (consumers de-duplicate on it).
    pub fn with_msg_id(mut self, msg_id: impl Into<String>) -> EventPayload {
        self.msg_id = Some(msg_id.into());
        self
    }

    /// JSON payload.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("event serializes")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phenotype::rows::{anova_by_trait, row_summaries, AnovaByTrait};
    use crate::phenotype::stats::Anova;
    use crate::store::heads::HeadRecord;
    use serde_json::{json, Value};
    use time::macros::datetime;

    fn head(id: u32, row: u32, l: f64) -> HeadRecord {
        HeadRecord {
            id,
            row,
            genotype: format!("G{row}"),
            centre: [0.0, 0.0, 0.0],
            length_cm: Some(l),
            width_cm: Some(1.0),
            volume_cm3: if row == 1 { Some(l / 2.0) } else { None },
            curvature: None,
            inclination_deg: None,
            n_points: 10,
            n_views: 3,
        }
    }

    pub(crate) fn sample_summary() -> PlotSummary {
        // Length groups of the textbook ANOVA (F = 8, df 2 and 12); width constant (no
        // ANOVA); volume in row 1 only (one group: no ANOVA).
        let mut heads = Vec::new();
        for (row, vals) in [
            (1u32, [1.0, 2.0, 3.0, 4.0, 5.0]),
            (2, [3.0, 4.0, 5.0, 6.0, 7.0]),
            (3, [5.0, 6.0, 7.0, 8.0, 9.0]),
        ] {
            for v in vals {
                heads.push(head(heads.len() as u32 + 1, row, v));
            }
        }
        let rows = row_summaries(&heads, None);
        let anova = anova_by_trait(&heads);
        PlotSummary::new(SummaryInput {
            rig_id: "fip-1",
            scan_id: "20260612T0100Z",
            plot_id: "plot_07",
            captured_at: datetime!(2026-06-12 03:00:00.25 +02:00),
            n_views: 36,
            rows: &rows,
            anova: &anova,
            quality: Quality {
                psnr: Some(27.5),
                ssim: Some(0.81),
                views_used: 34,
                cameras_missing: vec![7],
                degraded: true,
                frames_rejected: vec![wheat3dgs_pipeline::summary::RejectedFrame {
                    view: "p2_c03".into(),
                    camera: 3,
                    position: 2,
                    attempts: 3,
                    reasons: vec!["blur: focus 10.0 is 0.10 of its own reference (100.0)".into()],
                }],
            },
            warnings: vec!["camera 7 did not deliver frames".into()],
        })
        .unwrap()
    }

    /// `gpu_fallback` is absent from a summary whose plot trained where it was meant to (so
    /// such payloads are what they were), round-trips when set, gives the daemon's event
    /// message, and its event kind is best effort.
    #[test]
    fn gpu_fallback_is_absent_unless_a_device_was_lost_and_gives_the_event_message() {
        let s = sample_summary();
        let v: Value = serde_json::from_slice(&s.to_json()).unwrap();
        assert!(v.get("gpu_fallback").is_none(), "{v}");
        assert_eq!(s.gpu_fallback_message(), None);
        let lost = PlotSummary {
            gpu_fallback: Some(crate::splat::train::GpuFallback {
                device: "NVIDIA RTX A2000".into(),
                step: 812,
                error: "the Vulkan device was lost (vkWaitForFences: ERROR_DEVICE_LOST)".into(),
            }),
            ..s
        };
        let back = PlotSummary::from_json(&lost.to_json()).unwrap();
        assert_eq!(back, lost);
        assert_eq!(
            back.gpu_fallback_message().unwrap(),
            "scan 20260612T0100Z of plot plot_07: Vulkan device \"NVIDIA RTX A2000\" lost at step 812; the plot \
             was trained again on the CPU backend (the Vulkan device was lost (vkWaitForFences: ERROR_DEVICE_LOST))"
        );
        assert!(!kinds::is_recorded(kinds::GPU_FALLBACK));
    }

    #[test]
    fn summary_has_exactly_the_contract_schema() {
        let s = sample_summary();
        let v: Value = serde_json::from_slice(&s.to_json()).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut want = vec![
            "schema",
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
        ];
        want.sort();
        let mut keys = keys;
        keys.sort();
        assert_eq!(keys, want);
        assert_eq!(v["schema"], "wheat3dgs.plot-summary/1");
        assert_eq!(v["msg_id"], "fip-1:20260612T0100Z:plot_07");
        assert_eq!(v["captured_at"], "2026-06-12T01:00:00.25Z", "converted to UTC");
        assert_eq!((v["n_views"].as_u64(), v["n_heads"].as_u64()), (Some(36), Some(15)));
        assert_eq!(
            v["rows"][0],
            json!({"row": 1, "genotype": "G1", "n_heads": 5,
                   "length_cm": {"mean": 3.0, "sd": 2.5f64.sqrt(), "median": 3.0},
                   "width_cm": {"mean": 1.0, "sd": 0.0, "median": 1.0},
                   "volume_cm3": {"mean": 1.5, "sd": 0.625f64.sqrt(), "median": 1.5}})
        );
        assert_eq!(v["rows"][1]["volume_cm3"], json!({"mean": null, "sd": null, "median": null}));
        assert_eq!(v["rows"].as_array().unwrap().len(), 3);
        let f = v["anova"]["length_cm"]["F"].as_f64().unwrap();
        assert!((f - 8.0).abs() < 1e-12, "F = {f}");
        let p = v["anova"]["length_cm"]["p"].as_f64().unwrap();
        assert!(p > 0.0 && p < 0.01, "p = {p}");
        assert_eq!(v["anova"]["width_cm"], Value::Null);
        assert_eq!(v["anova"]["volume_cm3"], Value::Null);
        assert_eq!(
            v["quality"],
            json!({"psnr": 27.5, "ssim": 0.81, "views_used": 34, "cameras_missing": [7], "degraded": true,
                "frames_rejected": [{"view": "p2_c03", "camera": 3, "position": 2, "attempts": 3,
                    "reasons": ["blur: focus 10.0 is 0.10 of its own reference (100.0)"]}]})
        );
        assert_eq!(v["warnings"], json!(["camera 7 did not deliver frames"]));
    }

    #[test]
    fn summary_round_trips_and_checks_schema() {
        let s = sample_summary();
        assert_eq!(PlotSummary::from_json(&s.to_json()).unwrap(), s);
        let mut other: Value = serde_json::from_slice(&s.to_json()).unwrap();
        other["schema"] = json!("wheat3dgs.plot-summary/2");
        let e = PlotSummary::from_json(other.to_string().as_bytes()).unwrap_err().to_string();
        assert!(e.contains("schema must be \"wheat3dgs.plot-summary/1\""), "{e}");
        let e = PlotSummary::from_json(b"{").unwrap_err().to_string();
        assert!(e.starts_with("invalid plot summary payload"), "{e}");
    }

    #[test]
    fn msg_id_is_stable_and_ids_are_checked() {
        assert_eq!(sample_summary().msg_id, sample_summary().msg_id);
        assert_eq!(msg_id("r", "s", "p"), "r:s:p");
        let rows = [];
        let anova = AnovaByTrait::default();
        let input = |plot_id| SummaryInput {
            rig_id: "r",
            scan_id: "s",
            plot_id,
            captured_at: datetime!(2026-01-01 0:00 UTC),
            n_views: 0,
            rows: &rows,
            anova: &anova,
            quality: Quality::default(),
            warnings: vec![],
        };
        let e = PlotSummary::new(input("a/b")).unwrap_err().to_string();
        assert!(e.starts_with("invalid plot id \"a/b\""), "{e}");
        let empty = PlotSummary::new(input("p")).unwrap();
        assert_eq!((empty.n_heads, empty.rows.len()), (0, 0));
        let mut bad = input("p");
        bad.quality.psnr = Some(f64::NAN);
        assert!(PlotSummary::new(bad).unwrap_err().to_string().contains("quality.psnr"));
    }

    /// Guards the outbox size policy's figures (module doc of `outbox`).
    #[test]
    fn summary_payload_size() {
        let three = sample_summary().to_json().len();
        let heads: Vec<HeadRecord> = (0..200)
            .map(|i| head(i + 1, 1 + i % 20, 5.0 + f64::from(i % 7) * 0.37 + f64::from(i) * 1e-3))
            .collect();
        let rows = row_summaries(&heads, None);
        let anova = anova_by_trait(&heads);
        let mut input = SummaryInput {
            rig_id: "fip-1",
            scan_id: "20260612T0100Z",
            plot_id: "plot_07",
            captured_at: datetime!(2026-06-12 01:00 UTC),
            n_views: 36,
            rows: &rows,
            anova: &anova,
            quality: Quality {
                psnr: Some(27.5),
                ssim: Some(0.81),
                views_used: 36,
                cameras_missing: vec![],
                ..Quality::default()
            },
            warnings: vec![],
        };
        input.warnings = vec!["a warning of about this length, for scale".into(); 3];
        let twenty = PlotSummary::new(input).unwrap().to_json().len();
        eprintln!("summary JSON: 3 rows {three} bytes, 20 rows {twenty} bytes");
        assert!(three < 1500, "{three}");
        assert!(twenty < 10_000, "{twenty}");
    }

    #[test]
    fn infinite_f_is_null_with_p() {
        let a = Anova { f: f64::INFINITY, p: 0.0, df_between: 1, df_within: 2 };
        let t = AnovaTraits::from(&AnovaByTrait { length_cm: Some(a), width_cm: None, volume_cm3: None });
        assert_eq!(serde_json::to_value(t).unwrap()["length_cm"], json!({"F": null, "p": 0.0}));
    }

    #[test]
    fn summary_json_file_is_written_atomically_and_parses() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("summary.json");
        let s = sample_summary();
        s.write_json(&p).unwrap();
        assert_eq!(PlotSummary::from_json(&std::fs::read(&p).unwrap()).unwrap(), s);
    }

    #[test]
    fn state_stats_event_payloads() {
        let mut st = StatePayload::new(Phase::Capturing);
        st.plot = Some("plot_07".into());
        st.position = Some(2);
        st.progress = 0.5;
        st.updated_at = datetime!(2026-06-12 01:02:03 UTC);
        st.next_scan = Some(datetime!(2026-06-13 01:00 UTC));
        let v: Value = serde_json::from_slice(&st.to_json()).unwrap();
        assert_eq!(
            v,
            json!({"phase": "capturing", "plot": "plot_07", "position": 2, "scan_id": null, "progress": 0.5,
                   "next_scan": "2026-06-13T01:00:00Z", "updated_at": "2026-06-12T01:02:03Z"})
        );
        assert!(st.validate().is_ok());
        for p in [-0.1, 1.5, f64::NAN] {
            st.progress = p;
            assert!(st.validate().unwrap_err().to_string().contains("progress must be in 0..1"), "{p}");
        }

        let stats = StatsPayload {
            cameras_online: 11,
            cameras_total: 12,
            queue_len: 2,
            outbox_len: 0,
            disk_free_gb: 120.5,
            last_scan: Some(LastScan {
                scan_id: "s1".into(),
                plot_id: Some("p1".into()),
                outcome: ScanOutcome::Partial,
                finished_at: datetime!(2026-06-12 02:00 UTC),
            }),
            at: datetime!(2026-06-12 02:01 UTC),
        };
        let v: Value = serde_json::from_slice(&stats.to_json()).unwrap();
        assert_eq!(v["last_scan"]["outcome"], "partial");
        assert_eq!(v["at"], "2026-06-12T02:01:00Z");
        assert_eq!(serde_json::from_value::<StatsPayload>(v).unwrap(), stats);

        let e = EventPayload::new(kinds::COMMAND_REJECTED, Severity::Warning, "bad");
        let v: Value = serde_json::from_slice(&e.to_json()).unwrap();
        assert_eq!((v["kind"].as_str(), v["severity"].as_str()), (Some("command_rejected"), Some("warning")));
        let at = v["at"].as_str().unwrap();
        assert!(at.ends_with('Z'), "{at}");
        assert_eq!(e.at.nanosecond() % 1_000_000, 0, "millisecond precision");
    }
}
