//! `metrics.json` of a result folder: novel-view quality on the held-out views, stage timings,
//! counts, and — for simulated datasets (`gt/`) — accuracy against ground truth: head counts,
//! trait agreement (Pearson ρ, MAE, MAPE per instance and per row, [`wheat3dgs_phenotype::agreement`],
//! heads paired by nearest centre within 2 cm) and instance masks rendered on the held-out views
//! against `gt/masks` ([`wheat3dgs_segment3d::eval`]).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{DetectRecord, PipelineError, StageRun, StageStatus};
use wheat3dgs_core::store::atomic::read_json;
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::heads::read_heads_csv;
use wheat3dgs_core::store::sim_info::SimInfo;
use wheat3dgs_perceive::eval::MatchStats;
use wheat3dgs_perceive::DetectReport;
use wheat3dgs_phenotype::agreement::{agreement, AgreementParams, AgreementReport};
use wheat3dgs_segment3d::eval::{evaluate, EvalParams, EvalReport};
use wheat3dgs_segment3d::SegmentationReport;
use wheat3dgs_splat::ply::load_ply;
use wheat3dgs_splat::train::TrainMetrics;

/// Schema id of `metrics.json`.
pub const METRICS_SCHEMA: &str = "wheat3dgs.metrics/1";

/// Image quality of one held-out view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewScore {
    pub view: String,
    pub psnr: f64,
    pub ssim: f64,
}

/// Novel-view synthesis quality on the held-out views.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Nvs {
    pub psnr: Option<f64>,
    pub ssim: Option<f64>,
    pub views: Vec<ViewScore>,
    /// The rule that held `views` out of training.
    #[serde(default)]
    pub eval_split: String,
}

/// Seconds of one stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    pub stage: String,
    pub seconds: f64,
    /// The outputs of an earlier run were kept; `seconds` is that run's.
    pub reused: bool,
}

/// Counts of the result.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub n_views: usize,
    pub train_views: usize,
    pub held_out_views: usize,
    /// Instances the detector found, summed over views (`null` when masks were reused).
    pub detected_instances: Option<u64>,
    pub gaussians: usize,
    /// Gaussians labelled as some head.
    pub labelled_gaussians: usize,
    pub heads: usize,
    /// Heads with traits.
    pub measured_heads: usize,
}

/// Accuracy against the simulator's ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Accuracy {
    /// Heads in `gt/heads.csv`.
    pub gt_heads: usize,
    /// Of those, heads visible in at least one view (`gt/sim.json`), when known.
    pub gt_heads_seen: Option<u64>,
    /// Estimated heads (rows of `heads.csv`).
    pub heads: usize,
    /// Precision / recall / mean IoU of the 2D detector against `gt/masks` (training views).
    pub detection: Option<MatchStats>,
    /// Trait agreement (`wheatd eval traits`), heads paired by centre.
    pub traits: AgreementReport,
    /// Held-out instance masks against `gt/masks` (`wheatd eval`); `null` with the reason in
    /// `masks_error` when it could not be computed.
    pub masks: Option<EvalReport>,
    pub masks_error: Option<String>,
}

/// Contents of `metrics.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PipelineMetrics {
    pub schema: String,
    pub nvs: Nvs,
    pub counts: Counts,
    /// The stages up to this one, in order, and their total.
    pub timings: Vec<StageTiming>,
    pub total_s: f64,
    /// `train/metrics.json` as the trainer wrote it (backend, device, Gaussians, memory, ...).
    pub train: TrainMetrics,
    pub accuracy: Option<Accuracy>,
}

/// Largest centre distance of a head pairing with ground truth, metres.
pub const MATCH_TOLERANCE_M: f64 = 0.02;

/// Computes `metrics.json` of the result folder `out` after the stages `stages` ran.
pub fn compute(ds: &Dataset, out: &Path, stages: &[StageRun]) -> Result<PipelineMetrics, PipelineError> {
    let train: TrainMetrics = read_json(out.join("train/metrics.json"))?;
    let views = train
        .held_out
        .iter()
        .map(|q| ViewScore { view: q.view.clone(), psnr: f64::from(q.psnr), ssim: f64::from(q.ssim) })
        .collect();
    let nvs = Nvs {
        psnr: train.psnr.map(f64::from),
        ssim: train.ssim.map(f64::from),
        views,
        eval_split: train.eval_split.clone(),
    };

    let detect: Option<DetectReport> = match read_json(out.join("detect.json"))? {
        DetectRecord::Detected(r) => Some(r),
        DetectRecord::Reused { .. } => None,
    };
    let seg: SegmentationReport = read_json(out.join("segmentation.json"))?;
    let heads = read_heads_csv(out.join("heads.csv"))?;
    let detected_instances = detect.as_ref().map(|d| d.views.iter().map(|v| v.n_instances as u64).sum());
    let held_out_views = ds.held_out_views().count();
    let counts = Counts {
        n_views: ds.views.len(),
        train_views: ds.views.len() - held_out_views,
        held_out_views,
        detected_instances,
        gaussians: seg.n_gaussians,
        labelled_gaussians: seg.n_labelled,
        heads: heads.len(),
        measured_heads: heads.iter().filter(|h| h.length_cm.is_some()).count(),
    };

    let accuracy = match ds.gt_heads()? {
        None => None,
        Some(gt) => {
            let params = AgreementParams { tolerance_m: MATCH_TOLERANCE_M, ..Default::default() };
            let traits = agreement(&gt, &heads, &params)?;
            let sim: Option<SimInfo> = if ds.root.join("gt/sim.json").is_file() {
                Some(read_json(ds.root.join("gt/sim.json"))?)
            } else {
                None
            };
            let (masks, masks_error) = match mask_eval(ds, out) {
                Ok(r) => (Some(r), None),
                Err(e) => (None, Some(e.to_string())),
            };
            Some(Accuracy {
                gt_heads: gt.len(),
                gt_heads_seen: sim.as_ref().map(|s| s.heads_seen as u64),
                heads: heads.len(),
                detection: detect.as_ref().and_then(|d| d.score),
                traits,
                masks,
                masks_error,
            })
        }
    };

    let timings: Vec<StageTiming> = stages
        .iter()
        .map(|s| StageTiming {
            stage: s.stage.name().to_string(),
            seconds: s.seconds,
            reused: s.status == StageStatus::Reused,
        })
        .collect();
    let total_s = timings.iter().map(|t| t.seconds).sum();
    Ok(PipelineMetrics { schema: METRICS_SCHEMA.into(), nvs, counts, timings, total_s, train, accuracy })
}

fn mask_eval(ds: &Dataset, out: &Path) -> Result<EvalReport, PipelineError> {
    let path = out.join("gaussians.ply");
    let ply = load_ply(&path).map_err(wheat3dgs_segment3d::SegmentError::from)?;
    let Some(inst) = ply.instances else {
        return Err(PipelineError::Options(format!("{}: no `instance` property", path.display())));
    };
    Ok(evaluate(ds, &ply.gaussians, &inst.labels, &EvalParams::default())?)
}
