//! `job.json` (`wheat3dgs.process-job/1`): what the daemon knows of a scan that `wheatd
//! process` cannot read from the dataset — rig and scan ids, capture time, missing cameras,
//! the quality gate's rejections, capture warnings, and (for `wheatd reprocess`) the result
//! version. The daemon writes it beside a dataset it stages on a cluster; `wheatd process
//! --job FILE` reads it, so the cluster's summary is the one the edge computer would have made.

use std::path::Path;

use serde::{Deserialize, Serialize};
use time::OffsetDateTime;

use crate::summary::RejectedFrame;
use crate::{PipelineError, ProcessOptions};

/// The schema id of `job.json`.
pub const JOB_SCHEMA: &str = "wheat3dgs.process-job/1";

/// One processing job, as a file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobFile {
    pub schema: String,
    pub rig_id: String,
    pub scan_id: String,
    /// The plot the dataset is of (checked against its `plot.json`).
    pub plot_id: String,
    #[serde(with = "time::serde::rfc3339")]
    pub captured_at: OffsetDateTime,
    #[serde(default)]
    pub cameras_missing: Vec<u32>,
    #[serde(default)]
    pub frames_rejected: Vec<RejectedFrame>,
    #[serde(default)]
    pub warnings: Vec<String>,
    /// `wheatd reprocess`'s run id, which goes into the summary (`result_version`, `msg_id`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result_version: Option<String>,
}

impl JobFile {
    /// Reads and checks a job file; errors name the file.
    pub fn read(path: &Path) -> Result<JobFile, PipelineError> {
        let bad = |m: String| PipelineError::Options(format!("{}: {m}", path.display()));
        let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        let job: JobFile = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        if job.schema != JOB_SCHEMA {
            return Err(bad(format!("schema must be {JOB_SCHEMA:?}, found {:?}", job.schema)));
        }
        for (what, id) in [("rig_id", &job.rig_id), ("scan_id", &job.scan_id), ("plot_id", &job.plot_id)] {
            wheat3dgs_core::ids::check_id(what, id).map_err(|e| bad(e.to_string()))?;
        }
        if let Some(v) = &job.result_version {
            wheat3dgs_core::ids::check_id("result_version", v).map_err(|e| bad(e.to_string()))?;
        }
        Ok(job)
    }

    /// Sets the scan fields of `o` from the job.
    pub fn apply(&self, o: &mut ProcessOptions) {
        o.rig_id = self.rig_id.clone();
        o.scan_id = Some(self.scan_id.clone());
        o.captured_at = Some(self.captured_at);
        o.cameras_missing = self.cameras_missing.clone();
        o.frames_rejected = self.frames_rejected.clone();
        o.warnings = self.warnings.clone();
        o.result_version = self.result_version.clone();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job() -> JobFile {
        JobFile {
            schema: JOB_SCHEMA.into(),
            rig_id: "rig-1".into(),
            scan_id: "20260612T0100Z".into(),
            plot_id: "plot_07".into(),
            captured_at: time::macros::datetime!(2026-06-12 01:02:03 UTC),
            cameras_missing: vec![4],
            frames_rejected: vec![],
            warnings: vec!["camera 4 timed out".into()],
            result_version: Some("r20261222T0100Z".into()),
        }
    }

    #[test]
    fn job_file_round_trips_and_sets_the_scan_fields() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("job.json");
        std::fs::write(&p, serde_json::to_vec(&job()).unwrap()).unwrap();
        let back = JobFile::read(&p).unwrap();
        assert_eq!(back, job());
        let mut o = ProcessOptions::new(10, 0);
        back.apply(&mut o);
        assert_eq!((o.rig_id.as_str(), o.scan_id.as_deref()), ("rig-1", Some("20260612T0100Z")));
        assert_eq!(
            (o.cameras_missing.clone(), o.result_version.as_deref()),
            (vec![4], Some("r20261222T0100Z"))
        );
    }

    #[test]
    fn bad_job_files_are_one_line_errors_naming_the_file() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("job.json");
        let mut j = serde_json::to_value(job()).unwrap();
        j["schema"] = "other/1".into();
        std::fs::write(&p, j.to_string()).unwrap();
        let e = JobFile::read(&p).unwrap_err().to_string();
        assert!(e.contains("job.json") && e.contains("schema must be"), "{e}");
        let mut j = serde_json::to_value(job()).unwrap();
        j["scan_id"] = "a/b".into();
        std::fs::write(&p, j.to_string()).unwrap();
        assert!(JobFile::read(&p).unwrap_err().to_string().contains("scan_id"));
        std::fs::write(&p, b"{not json").unwrap();
        let e = JobFile::read(&p).unwrap_err().to_string();
        assert!(!e.contains('\n'), "{e}");
        assert!(JobFile::read(&d.path().join("missing.json"))
            .unwrap_err()
            .to_string()
            .contains("cannot read"));
    }
}
