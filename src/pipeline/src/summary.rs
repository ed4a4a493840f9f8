//! The plot summary (`wheat3dgs.plot-summary/1`): what the pipeline writes as
//! `<result>/summary.json` and the daemon publishes on `plot/<plot_id>/summary` (DESIGN.md §6).
//!
//! One type for every reader and writer: the pipeline makes it ([`PlotSummary::new`]), the
//! report and the daemon read it back ([`PlotSummary::read`]), `publish` sends [`PlotSummary::to_json`].
//! Missing numbers are `null`: a row statistic that needs more heads than the row has (sd of one
//! head), an ANOVA that cannot be computed, an F statistic that is infinite (every row constant,
//! means differ; p is then 0).
//!
//! Example (one row shown):
//! ```json
//! {"schema":"wheat3dgs.plot-summary/1","msg_id":"fip-1:20260612T0100Z:plot_07",
//!  "scan_id":"20260612T0100Z","plot_id":"plot_07","captured_at":"2026-06-12T01:00:00Z",
//!  "n_views":36,"n_heads":42,
//!  "rows":[{"row":1,"genotype":"CH Nara","n_heads":21,
//!           "length_cm":{"mean":8.1,"sd":0.9,"median":8.0},
//!           "width_cm":{"mean":1.1,"sd":0.1,"median":1.1},
//!           "volume_cm3":{"mean":5.2,"sd":1.0,"median":5.0}}],
//!  "anova":{"length_cm":{"F":8.0,"p":0.006},"width_cm":null,"volume_cm3":{"F":2.1,"p":0.2}},
//!  "quality":{"psnr":27.5,"ssim":0.81,"views_used":34,"cameras_missing":[7]},
//!  "warnings":["camera 7 did not deliver frames"]}
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};
use time::{OffsetDateTime, UtcOffset};
use wheat3dgs_core::ids::{check_id, IdError};
use wheat3dgs_core::store::atomic::write_atomic;
use wheat3dgs_core::store::StoreError;
use wheat3dgs_phenotype::rows::{AnovaByTrait, RowSummary, TraitSummary};
use wheat3dgs_phenotype::stats::Anova;

/// The `schema` value of every plot summary this build writes.
pub const SUMMARY_SCHEMA: &str = "wheat3dgs.plot-summary/1";

/// Why a summary cannot be made, read or written (one line, naming what it is about).
#[derive(Debug, thiserror::Error)]
pub enum SummaryError {
    /// An id is not usable in a topic or `msg_id`.
    #[error(transparent)]
    BadId(#[from] IdError),
    /// The summary does not satisfy its schema.
    #[error("invalid {what} payload: {reason}")]
    BadPayload { what: &'static str, reason: String },
    /// `summary.json` cannot be read or written.
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn finite(v: Option<f64>) -> Option<f64> {
    v.filter(|x| x.is_finite())
}

/// mean, sd and median of one trait in one row (`null` where not computable).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TraitStats {
    pub mean: Option<f64>,
    pub sd: Option<f64>,
    pub median: Option<f64>,
}

impl From<&TraitSummary> for TraitStats {
    fn from(s: &TraitSummary) -> Self {
        Self { mean: finite(s.mean), sd: finite(s.sd), median: finite(s.median) }
    }
}

/// One row (= genotype) of the summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowTraits {
    pub row: u32,
    pub genotype: String,
    /// Heads of the row with at least one measured trait.
    pub n_heads: usize,
    pub length_cm: TraitStats,
    pub width_cm: TraitStats,
    pub volume_cm3: TraitStats,
}

impl From<&RowSummary> for RowTraits {
    fn from(r: &RowSummary) -> Self {
        Self {
            row: r.row,
            genotype: r.genotype.clone(),
            n_heads: r.n,
            length_cm: (&r.length_cm).into(),
            width_cm: (&r.width_cm).into(),
            volume_cm3: (&r.volume_cm3).into(),
        }
    }
}

/// One-way ANOVA of one trait across rows.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnovaStats {
    /// F statistic; `null` when infinite.
    #[serde(rename = "F")]
    pub f: Option<f64>,
    /// Upper-tail p-value of F.
    pub p: f64,
}

impl AnovaStats {
    fn of(a: Option<&Anova>) -> Option<AnovaStats> {
        let a = a?;
        if !a.p.is_finite() || a.f.is_nan() {
            return None;
        }
        Some(AnovaStats { f: finite(Some(a.f)), p: a.p })
    }
}

/// ANOVA of each trait; `null` for a trait that cannot be computed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnovaTraits {
    pub length_cm: Option<AnovaStats>,
    pub width_cm: Option<AnovaStats>,
    pub volume_cm3: Option<AnovaStats>,
}

impl From<&AnovaByTrait> for AnovaTraits {
    fn from(a: &AnovaByTrait) -> Self {
        Self {
            length_cm: AnovaStats::of(a.length_cm.as_ref()),
            width_cm: AnovaStats::of(a.width_cm.as_ref()),
            volume_cm3: AnovaStats::of(a.volume_cm3.as_ref()),
        }
    }
}

/// Reconstruction and capture quality of the scan.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quality {
    /// Novel-view PSNR on held-out views, dB (`null` when there were none).
    pub psnr: Option<f64>,
    /// Novel-view SSIM on held-out views (`null` when there were none).
    pub ssim: Option<f64>,
    /// Views that went into the reconstruction.
    pub views_used: u32,
    /// Camera numbers (1-based) that delivered no frames.
    pub cameras_missing: Vec<u32>,
    /// The scan lacks views it should have had: a camera missing, or a frame rejected by the
    /// capture quality gate (`false` in summaries stored before the gate existed).
    #[serde(default)]
    pub degraded: bool,
    /// The frames the capture quality gate left out of the dataset, with its reasons.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub frames_rejected: Vec<RejectedFrame>,
}

/// A frame the capture quality gate rejected (in `capture.json` and `summary.quality`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RejectedFrame {
    /// The view it would have been, `p<position>_c<camera:02>`.
    pub view: String,
    pub camera: u32,
    pub position: u32,
    /// Shots judged at that position (the first and the re-shoots).
    pub attempts: u32,
    /// Why its last shot failed, one line each, starting with the kind (`blur`,
    /// `overexposed`, `underexposed`, `wind`).
    pub reasons: Vec<String>,
}

/// The `plot/<plot_id>/summary` payload and `summary.json`, schema `wheat3dgs.plot-summary/1`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlotSummary {
    /// Always [`SUMMARY_SCHEMA`].
    pub schema: String,
    /// Stable id for de-duplication: `<rig_id>:<scan_id>:<plot_id>` (see [`msg_id`]).
    pub msg_id: String,
    pub scan_id: String,
    pub plot_id: String,
    #[serde(with = "time::serde::rfc3339")]
    pub captured_at: OffsetDateTime,
    /// Views in the dataset.
    pub n_views: u32,
    /// Measured heads, the sum of the rows' `n_heads`.
    pub n_heads: usize,
    pub rows: Vec<RowTraits>,
    pub anova: AnovaTraits,
    pub quality: Quality,
    pub warnings: Vec<String>,
    /// The reprocessing run that made this result (`wheatd reprocess`: a new result folder
    /// and `msg_id` `<rig>:<scan>:<plot>:<version>` per run); absent for the night's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result_version: Option<String>,
    /// Set when training began on a Vulkan device that was lost and the plot was trained
    /// again from the start on the CPU (the daemon publishes a `gpu_fallback` event for it);
    /// absent otherwise, and in summaries from before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gpu_fallback: Option<wheat3dgs_splat::train::GpuFallback>,
}

/// The stable message id of a plot summary: the same rig, scan and plot always give the same
/// id, so a consumer that sees it twice (at-least-once delivery) keeps one.
pub fn msg_id(rig_id: &str, scan_id: &str, plot_id: &str) -> String {
    format!("{rig_id}:{scan_id}:{plot_id}")
}

/// What a plot summary is made of; see [`PlotSummary::new`].
#[derive(Clone, Debug)]
pub struct SummaryInput<'a> {
    pub rig_id: &'a str,
    pub scan_id: &'a str,
    pub plot_id: &'a str,
    /// When the frames were captured (converted to UTC).
    pub captured_at: OffsetDateTime,
    pub n_views: u32,
    /// `phenotype::row_summaries` of the plot.
    pub rows: &'a [RowSummary],
    /// `phenotype::anova_by_trait` of the plot.
    pub anova: &'a AnovaByTrait,
    pub quality: Quality,
    pub warnings: Vec<String>,
}

impl PlotSummary {
    /// The summary of one scanned plot from its phenotype row summaries and ANOVA.
    ///
    /// Errors when an id is not usable in a topic or `msg_id` (see
    /// [`check_id`]) or a quality figure is not finite.
    pub fn new(input: SummaryInput<'_>) -> Result<PlotSummary, SummaryError> {
        check_id("rig id", input.rig_id)?;
        check_id("scan id", input.scan_id)?;
        check_id("plot id", input.plot_id)?;
        for (name, v) in [("psnr", input.quality.psnr), ("ssim", input.quality.ssim)] {
            if v.is_some_and(|x| !x.is_finite()) {
                return Err(SummaryError::BadPayload {
                    what: "plot summary",
                    reason: format!("quality.{name} must be a finite number or null, found {v:?}"),
                });
            }
        }
        let rows: Vec<RowTraits> = input.rows.iter().map(RowTraits::from).collect();
        Ok(PlotSummary {
            schema: SUMMARY_SCHEMA.to_string(),
            msg_id: msg_id(input.rig_id, input.scan_id, input.plot_id),
            scan_id: input.scan_id.to_string(),
            plot_id: input.plot_id.to_string(),
            captured_at: input.captured_at.to_offset(UtcOffset::UTC),
            n_views: input.n_views,
            n_heads: rows.iter().map(|r| r.n_heads).sum(),
            rows,
            anova: input.anova.into(),
            quality: input.quality,
            warnings: input.warnings,
            result_version: None,
            gpu_fallback: None,
        })
    }

    /// The same summary as the result of reprocessing run `version`: its own `msg_id`
    /// (`<rig>:<scan>:<plot>:<version>`), so consumers keep it beside the night's own.
    pub fn with_result_version(mut self, version: &str) -> PlotSummary {
        if let Some(old) = &self.result_version {
            if let Some(base) = self.msg_id.strip_suffix(&format!(":{old}")) {
                self.msg_id = base.to_string();
            }
        }
        self.msg_id = format!("{}:{version}", self.msg_id);
        self.result_version = Some(version.to_string());
        self
    }

    /// The message of the daemon's `gpu_fallback` event for this summary (`None` when its
    /// plot trained where it was meant to): which device was lost, at which step, and that
    /// the plot was trained again on the CPU.
    pub fn gpu_fallback_message(&self) -> Option<String> {
        let f = self.gpu_fallback.as_ref()?;
        Some(format!(
            "scan {} of plot {}: Vulkan device {:?} lost at step {}; the plot was trained again on the CPU backend ({})",
            self.scan_id, self.plot_id, f.device, f.step, f.error
        ))
    }

    /// The MQTT payload: compact JSON.
    pub fn to_json(&self) -> Vec<u8> {
        // Serializing plain structs of strings and numbers into a Vec cannot fail.
        serde_json::to_vec(self).expect("summary serializes")
    }

    /// Parses a payload and checks its schema id.
    pub fn from_json(bytes: &[u8]) -> Result<PlotSummary, SummaryError> {
        let bad = |reason: String| SummaryError::BadPayload { what: "plot summary", reason };
        let s: PlotSummary = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
        if s.schema != SUMMARY_SCHEMA {
            return Err(bad(format!("schema must be {SUMMARY_SCHEMA:?}, found {:?}", s.schema)));
        }
        Ok(s)
    }

    /// Writes `summary.json` (pretty JSON, atomically).
    pub fn write_json(&self, path: impl AsRef<Path>) -> Result<(), SummaryError> {
        let mut text = serde_json::to_vec_pretty(self).expect("summary serializes");
        text.push(b'\n');
        write_atomic(path, &text)?;
        Ok(())
    }
}

impl PlotSummary {
    /// Reads and checks `summary.json` (the one reader of a result's summary).
    pub fn read(path: impl AsRef<Path>) -> Result<PlotSummary, SummaryError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| StoreError::io(path, "read", e))?;
        PlotSummary::from_json(&bytes).map_err(|e| match e {
            SummaryError::BadPayload { what, reason } => {
                SummaryError::BadPayload { what, reason: format!("{}: {reason}", path.display()) }
            }
            other => other,
        })
    }
}
