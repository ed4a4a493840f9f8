//! `wheatd process DATASET --out DIR`: the processing pipeline that turns one plot dataset into
//! a result folder (DESIGN.md §4) — detection → 3DGS training → 3D instances → traits →
//! `metrics.json`, `summary.json` → `report.html`.
//!
//! Owns the chaining of the stages (each lives in its own module: [`wheat3dgs_perceive`],
//! [`wheat3dgs_splat::train`], [`wheat3dgs_segment3d`], [`wheat3dgs_phenotype`], [`summary`],
//! [`report`]), their options ([`ProcessOptions`], from `[pipeline]` of the config),
//! resumability ([`manifest`]: a stage whose recorded inputs are unchanged and whose outputs are
//! intact is not redone) and the quality/accuracy figures of `metrics.json` ([`metrics`]).
//!
//! # Stages and what they write
//! | stage      | writes                                                                 |
//! |------------|------------------------------------------------------------------------|
//! | `detect`   | `masks/<view>.json` of the result (+ overlays, + `masks/weight/` from the classical detector: the set that weights training; the dataset is never written), `detect.json` |
//! | `train`    | `train/gaussians.ply`, `train/metrics.json`, `train/renders/<view>.png`|
//! | `segment`  | `gaussians.ply` (+ `instance`), `heads/<id>.ply`, `instance_masks/`, `segmentation.{csv,json}` |
//! | `traits`   | `heads.csv`, `rows.csv`                                                |
//! | `summary`  | `summary.json` (`wheat3dgs.plot-summary/1`)                            |
//! | `evaluate` | `metrics.json` (NVS PSNR/SSIM, stage timings, accuracy against `gt/`)  |
//! | `report`   | `report.html`, `report-*.png`                                          |
//!
//! Training writes into `train/` so that the labelled `gaussians.ply` of the segment stage does
//! not change the trained model the later stages' manifests refer to.
//!
//! Determinism: every stage is seeded from [`ProcessOptions`] (`pipeline.seed`), so the same
//! dataset, options and seed give the same `gaussians.ply`, `heads/`, `heads.csv`, `rows.csv`
//! and `summary.json` bytes on the CPU backend; `metrics.json` and the report contain timings.

pub mod budget;
pub mod cli;
pub mod config;
pub mod job;
pub mod manifest;
pub mod metrics;
pub mod report;
pub mod season;
pub mod summary;

pub use config::{PipelineConfig, SplatBackend, DEFAULT_HEAD_WEIGHT};

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use time::OffsetDateTime;

use crate::summary::{PlotSummary, Quality, SummaryError, SummaryInput};
use wheat3dgs_core::geometry::Resolution;
use wheat3dgs_core::store::atomic::{read_json, write_json};
use wheat3dgs_core::store::coco::CocoFile;
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::heads::{read_heads_csv, write_heads_csv, HeadRecord};
use wheat3dgs_core::store::StoreError;
use wheat3dgs_perceive::{detect_into, PerceiveConfig, PerceiveError};
use wheat3dgs_phenotype::{batch, rows as prow, HeadCloud, PhenotypeError, TraitParams};
use wheat3dgs_segment3d::{SegmentError, SegmentParams, SegmentationReport};
use wheat3dgs_splat::ply::load_ply;
use wheat3dgs_splat::train::{self, BackendKind, TrainConfig, TrainError};

use manifest::{FileDigest, Root, StageManifest, MANIFEST_SCHEMA};
pub use metrics::{Accuracy, PipelineMetrics, StageTiming};

/// Error of a pipeline run: one line naming the stage and what went wrong.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The dataset folder cannot be used.
    #[error("dataset: {0}")]
    Dataset(StoreError),
    /// Bad options (the key path or flag is named).
    #[error("{0}")]
    Options(String),
    #[error("detect: {0}")]
    Detect(#[from] PerceiveError),
    #[error("train: {0}")]
    Train(#[from] TrainError),
    #[error("segment: {0}")]
    Segment(#[from] SegmentError),
    #[error("traits: {0}")]
    Traits(#[from] PhenotypeError),
    #[error("summary: {0}")]
    Summary(#[from] SummaryError),
    #[error("report: {0}")]
    Report(#[from] crate::report::ReportError),
    #[error("{0}")]
    Store(#[from] StoreError),
}

/// The stages, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Detect,
    Train,
    Segment,
    Traits,
    Summary,
    Evaluate,
    Report,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::Detect,
        Stage::Train,
        Stage::Segment,
        Stage::Traits,
        Stage::Summary,
        Stage::Evaluate,
        Stage::Report,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Detect => "detect",
            Stage::Train => "train",
            Stage::Segment => "segment",
            Stage::Traits => "traits",
            Stage::Evaluate => "evaluate",
            Stage::Summary => "summary",
            Stage::Report => "report",
        }
    }
}

/// Whether a stage ran in this call or its earlier outputs were kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageStatus {
    Ran,
    /// Inputs unchanged and outputs intact (see [`manifest`]): not redone.
    Reused,
}

/// One stage of a call.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageRun {
    pub stage: Stage,
    pub status: StageStatus,
    /// Seconds of this call (`Ran`) or of the run that made the outputs (`Reused`).
    pub seconds: f64,
}

/// Everything a pipeline run takes. [`ProcessOptions::from_config`] fills it from
/// `[pipeline]`; the daemon sets the scan fields.
#[derive(Clone, Debug)]
pub struct ProcessOptions {
    /// Rig id (part of `msg_id`).
    pub rig_id: String,
    /// Scan id; `None`: the dataset folder's name (characters not allowed in ids become `_`).
    pub scan_id: Option<String>,
    /// When the frames were captured; `None`: the modification time of the newest image.
    pub captured_at: Option<OffsetDateTime>,
    /// Camera numbers that delivered no frames (goes into `summary.quality`).
    pub cameras_missing: Vec<u32>,
    /// Frames the capture quality gate rejected (goes into `summary.quality`; with
    /// `cameras_missing` it makes the summary `degraded`).
    pub frames_rejected: Vec<crate::summary::RejectedFrame>,
    /// Warnings of capture, carried into `summary.warnings` (the pipeline adds its own).
    pub warnings: Vec<String>,
    pub perceive: PerceiveConfig,
    /// Keep the dataset's existing masks (`masks/<view>.json` or the release layout's PNGs)
    /// when every training view has some, instead of detecting again.
    pub reuse_masks: bool,
    /// Which views are held out of training (`None`: the dataset's default rule,
    /// `EvalSplit::default_for`).
    pub eval_split: Option<wheat3dgs_core::geometry::EvalSplit>,
    /// The resolution every stage works at (`Dataset::with_resolution`); masks and results
    /// are written at the cameras' own.
    pub resolution: Resolution,
    pub train: TrainConfig,
    /// `auto` is resolved once per [`process`] call ([`train::resolve_backend`]); a Vulkan
    /// device lost mid-training retrains the plot on the CPU ([`train::train_dataset_or_cpu`]).
    pub backend: BackendKind,
    /// The Vulkan device of the `vulkan` and `auto` backends (`--device`; default `auto`).
    pub device: wheat3dgs_splat::vulkan::DeviceSelector,
    pub segment: SegmentParams,
    pub traits: TraitParams,
    /// Where each head's cloud comes from: its Gaussian centres or samples of its splats.
    pub head_cloud: HeadCloud,
    /// Seed of the trait stage's subsampling (training and association have their own in
    /// `train` and `segment`, all set from `pipeline.seed` by [`ProcessOptions::from_config`]).
    pub seed: u64,
    /// Redo every stage even when its outputs are intact.
    pub force: bool,
    /// `wheatd reprocess`'s run id: goes into the summary (`result_version`, `msg_id`).
    pub result_version: Option<String>,
}

impl ProcessOptions {
    /// Defaults for a run of `steps` training steps on the CPU backend with `seed`.
    pub fn new(steps: u64, seed: u64) -> ProcessOptions {
        let mut segment = SegmentParams::default();
        segment.associate.seed = seed;
        ProcessOptions {
            rig_id: "local".into(),
            scan_id: None,
            captured_at: None,
            cameras_missing: Vec::new(),
            frames_rejected: Vec::new(),
            warnings: Vec::new(),
            perceive: PerceiveConfig::default(),
            reuse_masks: false,
            eval_split: None,
            resolution: Resolution::FULL,
            train: TrainConfig {
                seed,
                head_weight: DEFAULT_HEAD_WEIGHT,
                no_points_init: wheat3dgs_splat::train::init::NoPointsInit::Stereo,
                ..TrainConfig::for_steps(steps)
            },
            backend: BackendKind::Cpu,
            device: wheat3dgs_splat::vulkan::DeviceSelector::Auto,
            segment,
            traits: TraitParams::default(),
            head_cloud: HeadCloud::default(),
            seed,
            force: false,
            result_version: None,
        }
    }

    /// The options a `[pipeline]` table asks for: detector and segmenter (`pipeline.perceive`),
    /// steps, backend, Gaussian cap, seed, trait parameters (`rig_id` stays `local`; the daemon
    /// sets it from `rig.id`). Errors name the key path.
    pub fn from_pipeline_config(p: &PipelineConfig) -> Result<ProcessOptions, PipelineError> {
        if let Some(i) = p.validate().into_iter().next() {
            return Err(PipelineError::Options(i.under("pipeline").to_string()));
        }
        let mut o = ProcessOptions::new(u64::from(p.steps), p.seed);
        o.backend = backend_kind(p.splat_backend)
            .map_err(|e| PipelineError::Options(format!("pipeline.splat_backend: {e}")))?;
        o.train.max_gaussians = (p.max_gaussians > 0).then_some(p.max_gaussians as usize);
        o.train.head_weight = p.head_weight;
        o.train.no_points_init = p.init_without_points;
        o.segment.backend = p.segment_backend;
        o.perceive = p.perceive.clone();
        o.traits = p.traits.clone();
        o.head_cloud = p.head_cloud;
        o.reuse_masks = p.reuse_masks;
        o.eval_split = p.eval_split();
        o.resolution =
            p.resolution().map_err(|e| PipelineError::Options(format!("pipeline.downscale: {e}")))?;
        Ok(o)
    }

    fn validate(&self) -> Result<(), PipelineError> {
        self.train.validate().map_err(|e| PipelineError::Options(e.to_string()))?;
        self.traits.check().map_err(|e| PipelineError::Options(format!("traits: {e}")))?;
        self.segment.associate.validate().map_err(|e| PipelineError::Options(format!("segment: {e}")))?;
        if self.rig_id.is_empty() {
            return Err(PipelineError::Options("rig id must not be empty".into()));
        }
        Ok(())
    }
}

/// The trainer backend of a config value (`vulkan` needs a build whose trainer has it).
pub fn backend_kind(b: SplatBackend) -> Result<BackendKind, TrainError> {
    match b {
        SplatBackend::Cpu => "cpu".parse(),
        SplatBackend::Vulkan => "vulkan".parse(),
        SplatBackend::Auto => "auto".parse(),
    }
}

/// The traits stage on a segmented model, the one implementation behind `wheatd process` and
/// `wheatd traits`: every labelled head of `g` measured ([`head_clouds`], then
/// [`HeadClouds::measure`]), with the views it was seen in from the segmentation report when
/// there is one.
#[allow(clippy::too_many_arguments)]
pub fn measure_heads(
    g: &wheat3dgs_splat::Gaussians,
    labels: &[u32],
    model: &Path,
    seg: Option<&SegmentationReport>,
    cloud: HeadCloud,
    ds: Option<&Dataset>,
    params: &TraitParams,
    plot: Option<&wheat3dgs_core::store::plot::PlotInfo>,
    seed: u64,
) -> Result<Vec<batch::MeasuredHead>, PipelineError> {
    head_clouds(g, labels, model, cloud, ds, params, seed)?.measure(params, plot, seed, seg)
}

/// The cloud each head of a segmented model is measured on ([`head_clouds`]); built once and
/// measured with any trait method.
#[derive(Clone, Debug)]
pub struct HeadClouds {
    /// `(id, points)` of the heads measured on their hull's surface, read across
    /// `view_axis`.
    pub hulls: Vec<(u32, Vec<[f64; 3]>)>,
    /// `(id, points)` of the heads measured on their Gaussians (centres or splat samples).
    pub gaussians: Vec<(u32, Vec<[f64; 3]>)>,
    /// The cameras' mean viewing direction (hull clouds only).
    pub view_axis: Option<[f64; 3]>,
    /// The model the heads came from (`source` of every measured head).
    pub model: PathBuf,
}

impl HeadClouds {
    /// Every head measured with `params` (ids ascending); `n_views` from `seg` when given.
    pub fn measure(
        &self,
        params: &TraitParams,
        plot: Option<&wheat3dgs_core::store::plot::PlotInfo>,
        seed: u64,
        seg: Option<&SegmentationReport>,
    ) -> Result<Vec<batch::MeasuredHead>, PipelineError> {
        let mut measured = batch::measure_clouds(&self.gaussians, params, plot, seed, &self.model)?;
        if !self.hulls.is_empty() {
            let across = TraitParams { view_axis: self.view_axis, ..params.clone() };
            measured.extend(batch::measure_clouds(&self.hulls, &across, plot, seed, &self.model)?);
            measured.sort_by_key(|m| m.record.id);
        }
        if let Some(seg) = seg {
            for m in &mut measured {
                if let Some(h) = seg.heads.iter().find(|h| h.id == m.record.id) {
                    m.record.n_views = u32::try_from(h.n_views).unwrap_or(u32::MAX);
                }
            }
        }
        Ok(measured)
    }
}

/// Each labelled head's cloud per `cloud`. With [`HeadCloud::Hull`] a head is measured on the
/// surface of its visual hull in the training cameras of `ds` ([`wheat3dgs_segment3d::hull`],
/// [`training_cameras`]); one whose hull is missing (seen in too few views) or not resolved
/// ([`wheat3dgs_segment3d::hull::HeadHull::resolved`]: too few pixels across) is measured on
/// its Gaussians as [`HeadCloud::Auto`] would. The other clouds are
/// [`batch::gaussian_head_clouds`]'s and do not read `ds`.
pub fn head_clouds(
    g: &wheat3dgs_splat::Gaussians,
    labels: &[u32],
    model: &Path,
    cloud: HeadCloud,
    ds: Option<&Dataset>,
    params: &TraitParams,
    seed: u64,
) -> Result<HeadClouds, PipelineError> {
    let model = model.to_path_buf();
    if cloud != HeadCloud::Hull {
        let gaussians = batch::gaussian_head_clouds(g, labels, cloud, params, seed, &model)?;
        return Ok(HeadClouds { hulls: Vec::new(), gaussians, view_axis: None, model });
    }
    let ds = ds.ok_or_else(|| {
        PipelineError::Options("head cloud hull needs the dataset (the cameras it is carved in)".into())
    })?;
    let cameras = &training_cameras(ds)?;
    if cameras.len() < wheat3dgs_segment3d::hull::MIN_VIEWS {
        return Err(PipelineError::Options(format!(
            "head cloud hull needs at least {} cameras, found {}",
            wheat3dgs_segment3d::hull::MIN_VIEWS,
            cameras.len()
        )));
    }
    let opts = wheat3dgs_splat::render::RenderOptions::default();
    let views = wheat3dgs_segment3d::hull::hull_views(g, cameras, &opts)?;
    let carved = wheat3dgs_segment3d::hull::carve_heads(g, labels, &views, &opts)?;
    let mut fallback: std::collections::BTreeSet<u32> = Default::default();
    let mut hulls = Vec::new();
    for (id, h) in carved {
        match h {
            Some(h) if h.resolved() => hulls.push((id, h.surface)),
            _ => {
                fallback.insert(id);
            }
        }
    }
    let gaussians = if fallback.is_empty() {
        Vec::new()
    } else {
        tracing::info!(
            heads = fallback.len(),
            hulls = hulls.len(),
            "heads without a resolved hull measured on their Gaussians (auto)"
        );
        let only: Vec<u32> = labels.iter().map(|&l| if fallback.contains(&l) { l } else { 0 }).collect();
        batch::gaussian_head_clouds(g, &only, HeadCloud::Auto, params, seed, &model)?
    };
    Ok(HeadClouds {
        hulls,
        gaussians,
        view_axis: Some(wheat3dgs_segment3d::hull::mean_view_axis(cameras)),
        model,
    })
}

/// The cameras of a dataset's training views (its held-out views excluded), as the
/// hull head cloud reads them.
pub fn training_cameras(ds: &Dataset) -> Result<Vec<wheat3dgs_splat::camera::SplatCamera>, PipelineError> {
    ds.training_views()
        .map(|v| {
            wheat3dgs_splat::camera::SplatCamera::from_view(v)
                .map_err(|err| PipelineError::Segment(SegmentError::Camera { view: v.name.clone(), err }))
        })
        .collect()
}

/// The held-out instance masks of a result as one COCO file.
pub const INSTANCE_MASKS_COCO: &str = "instance_masks.coco.json";

/// The dataset at `root` with the held-out rule and the working resolution of `opts`.
fn open_dataset(root: &Path, opts: &ProcessOptions) -> Result<Dataset, PipelineError> {
    let ds = Dataset::open(root).map_err(PipelineError::Dataset)?.with_resolution(opts.resolution);
    Ok(match opts.eval_split {
        Some(split) => ds.with_eval_split(split),
        None => ds,
    })
}

/// `detect.json`: what the detect stage did, read back by the evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DetectRecord {
    /// The detector ran: its report (per-view instances, timings, score against `gt/masks`).
    Detected(wheat3dgs_perceive::DetectReport),
    /// The dataset's own masks were kept (`pipeline.reuse_masks`).
    Reused { reused_masks: bool },
}

/// What a run produced.
#[derive(Clone, Debug)]
pub struct ProcessOutcome {
    pub summary: PlotSummary,
    pub result_dir: PathBuf,
    /// Every stage in order, with whether it ran.
    pub stages: Vec<StageRun>,
    /// `metrics.json`.
    pub metrics: PipelineMetrics,
}

impl ProcessOutcome {
    /// (stage name, seconds) of the stages that ran in this call.
    pub fn ran(&self) -> Vec<(String, f64)> {
        self.stages
            .iter()
            .filter(|s| s.status == StageStatus::Ran)
            .map(|s| (s.stage.name().to_string(), s.seconds))
            .collect()
    }
}

/// Runs the pipeline on the dataset at `dataset`, writing the result folder `out` (created).
/// Stages whose outputs are intact and inputs unchanged are not redone (module docs).
pub fn process(dataset: &Path, out: &Path, opts: &ProcessOptions) -> Result<ProcessOutcome, PipelineError> {
    opts.validate()?;
    let ds = open_dataset(dataset, opts)?;
    if ds.views.is_empty() {
        return Err(PipelineError::Dataset(StoreError::invalid(dataset, "the COLMAP model lists no views")));
    }
    std::fs::create_dir_all(out).map_err(|e| StoreError::io(out, "cannot create result folder", e))?;
    let _span = tracing::info_span!("process", dataset = %dataset.display()).entered();
    // Resolved before the stages: the train stage's inputs name the backend that trains
    // (`auto` on a machine without a GPU is `cpu`, so such results stay current).
    let (backend, device) = train::resolve_backend(opts.backend, &opts.device)?;
    let mut run = Run { ds, out: out.to_path_buf(), opts, backend, device, stages: Vec::new() };

    let dataset_files = run.dataset_inputs()?;
    let detect = run.stage(Stage::Detect, run.detect_inputs(&dataset_files)?, |r| r.detect())?;
    run.use_detected_masks()?;
    let mut train_inputs = run.train_inputs(&dataset_files);
    if opts.train.head_weight != 1.0 {
        // Head-weighted training reads the detected masks.
        train_inputs.extend(lines(&detect));
    }
    let train = run.stage(Stage::Train, train_inputs, |r| r.train())?;
    let seg_inputs = [lines(&train), lines(&detect), vec![format!("segment {:?}", opts.segment)]].concat();
    let segment = run.stage(Stage::Segment, seg_inputs, |r| r.segment())?;
    let plot_line = run.plot_line()?;
    let trait_inputs = [
        lines(&segment),
        vec![
            plot_line.clone(),
            format!("traits {:?}", opts.traits),
            format!("head cloud {}", opts.head_cloud.name()),
            format!("seed {}", opts.seed),
        ],
    ]
    .concat();
    let traits = run.stage(Stage::Traits, trait_inputs, |r| r.traits())?;
    let summary_inputs = [
        lines(&train),
        lines(&traits),
        vec![
            plot_line,
            format!("rig {}", opts.rig_id),
            format!("scan {}", run.scan_id()),
            format!("captured_at {}", run.captured_at()?),
            format!("cameras_missing {:?}", opts.cameras_missing),
            format!("frames_rejected {:?}", opts.frames_rejected),
            format!("warnings {:?}", opts.warnings),
        ],
    ]
    .concat();
    let summary_out = run.stage(Stage::Summary, summary_inputs, |r| r.summary())?;
    let gt = run.gt_inputs()?;
    let eval_inputs =
        [lines(&detect), lines(&train), lines(&segment), lines(&traits), lines(&summary_out), gt].concat();
    let evaluate = run.stage(Stage::Evaluate, eval_inputs, |r| r.evaluate())?;
    let report_inputs = [lines(&evaluate), lines(&summary_out), lines(&segment), lines(&train)].concat();
    run.stage(Stage::Report, report_inputs, |r| r.report())?;

    let summary = PlotSummary::read(out.join("summary.json"))?;
    let metrics: PipelineMetrics = read_json(out.join("metrics.json"))?;
    Ok(ProcessOutcome { summary, result_dir: out.to_path_buf(), stages: run.stages, metrics })
}

fn lines(d: &[FileDigest]) -> Vec<String> {
    d.iter().map(FileDigest::line).collect()
}

/// Replaces characters not allowed in ids (`check_id`) by `_`.
fn sanitize_id(s: &str) -> String {
    wheat3dgs_core::ids::sanitize_id(s, "scan")
}

/// State of one call of [`process`].
struct Run<'a> {
    ds: Dataset,
    out: PathBuf,
    opts: &'a ProcessOptions,
    /// `opts.backend` and `opts.device` with `auto` resolved.
    backend: BackendKind,
    device: wheat3dgs_splat::vulkan::DeviceSelector,
    stages: Vec<StageRun>,
}

impl Run<'_> {
    fn digest(&self, root: Root, rel: &str) -> Result<FileDigest, StoreError> {
        let dir = match root {
            Root::Dataset => self.ds.root.as_path(),
            Root::Result => self.out.as_path(),
        };
        FileDigest::of(root, dir, rel)
    }

    fn digests(&self, root: Root, rels: &[String]) -> Result<Vec<FileDigest>, StoreError> {
        rels.iter().map(|r| self.digest(root, r)).collect()
    }

    /// Runs `body` unless the manifest of `stage` shows its outputs are current; returns the
    /// digests of the stage's outputs.
    fn stage(
        &mut self,
        stage: Stage,
        inputs: Vec<String>,
        body: impl FnOnce(&mut Self) -> Result<Vec<(Root, String)>, PipelineError>,
    ) -> Result<Vec<FileDigest>, PipelineError> {
        let name = stage.name();
        if !self.opts.force {
            if let Some(m) = manifest::read_manifest(&self.out, name) {
                if m.inputs == inputs && manifest::outputs_intact(&m, &self.ds.root, &self.out) {
                    tracing::info!(stage = name, "outputs are current; not redone");
                    self.stages.push(StageRun { stage, status: StageStatus::Reused, seconds: m.seconds });
                    return Ok(m.outputs);
                }
            }
        }
        manifest::remove_manifest(&self.out, name)?;
        let span = tracing::info_span!("stage", stage = name);
        let _e = span.enter();
        tracing::info!("running");
        let t = Instant::now();
        let outs = body(self)?;
        let seconds = t.elapsed().as_secs_f64();
        let mut outputs = Vec::with_capacity(outs.len());
        for (root, rel) in &outs {
            outputs.push(self.digest(*root, rel)?);
        }
        let m =
            StageManifest { schema: MANIFEST_SCHEMA.into(), stage: name.into(), seconds, inputs, outputs };
        manifest::write_manifest(&self.out, &m)?;
        tracing::info!(seconds, "done");
        self.stages.push(StageRun { stage, status: StageStatus::Ran, seconds });
        Ok(m.outputs)
    }

    /// Images and camera model of the dataset.
    fn dataset_inputs(&self) -> Result<Vec<String>, PipelineError> {
        let mut rels = Vec::new();
        for v in &self.ds.views {
            let p = self.ds.image_path(&v.name);
            let rel = p.strip_prefix(&self.ds.root).unwrap_or(&p).to_string_lossy().replace('\\', "/");
            rels.push(rel);
        }
        rels.extend(self.ds.model_files().iter().cloned());
        let mut v = lines(&self.digests(Root::Dataset, &rels).map_err(PipelineError::Dataset)?);
        // The working resolution is an input of every stage that reads images or masks (absent
        // at full resolution, so results made before it existed stay current).
        if !self.opts.resolution.is_full() {
            v.push(format!("resolution {:?}", self.opts.resolution));
        }
        Ok(v)
    }

    fn plot_line(&self) -> Result<String, PipelineError> {
        Ok(if self.ds.root.join("plot.json").is_file() {
            self.digest(Root::Dataset, "plot.json")?.line()
        } else {
            "no plot.json".into()
        })
    }

    fn detect_inputs(&self, dataset_files: &[String]) -> Result<Vec<String>, PipelineError> {
        let cfg = serde_json::to_string(&self.opts.perceive).unwrap_or_default();
        let mut v = dataset_files.to_vec();
        v.push(format!("perceive {cfg}"));
        v.push(format!("reuse_masks {}", self.opts.reuse_masks));
        Ok(v)
    }

    fn train_inputs(&self, dataset_files: &[String]) -> Vec<String> {
        let mut v = dataset_files.to_vec();
        v.push(self.plot_line().unwrap_or_else(|e| e.to_string()));
        v.push(format!("train {:?}", self.opts.train));
        v.push(format!("eval split {:?}", self.ds.eval_split()));
        v.push(format!("backend {}", self.backend.name()));
        v
    }

    fn gt_inputs(&self) -> Result<Vec<String>, PipelineError> {
        let mut rels = Vec::new();
        if self.ds.root.join("gt/heads.csv").is_file() {
            rels.push("gt/heads.csv".to_string());
        }
        rels.extend(manifest::files_in(&self.ds.root, "gt/masks", "json")?);
        Ok(lines(&self.digests(Root::Dataset, &rels)?))
    }

    fn train_views(&self) -> impl Iterator<Item = &wheat3dgs_core::geometry::View> {
        self.ds.training_views()
    }

    fn detect(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        // The dataset's own masks decide reuse (not an earlier detection of this result).
        self.ds = open_dataset(&self.ds.root, self.opts)?;
        let have_all = self.opts.reuse_masks && {
            let mut all = true;
            for v in self.train_views() {
                all &= self.ds.masks(&v.name).map_err(PipelineError::Dataset)?.is_some();
            }
            all
        };
        let mut outs = Vec::new();
        if have_all {
            tracing::info!("reusing the dataset's masks (reuse_masks)");
            write_json(self.out.join("detect.json"), &DetectRecord::Reused { reused_masks: true })?;
        } else {
            // Detections belong to this result: the dataset is only read (two results of one
            // dataset never see each other's masks).
            let report = detect_into(&self.ds, &self.out, &self.opts.perceive)?;
            write_json(self.out.join("detect.json"), &DetectRecord::Detected(report))?;
        }
        outs.push((Root::Result, "detect.json".to_string()));
        if !have_all {
            outs.push((Root::Result, wheat3dgs_perceive::COCO_FILE.to_string()));
        }
        self.use_detected_masks()?;
        let (root, base) = if have_all { (Root::Dataset, &self.ds.root) } else { (Root::Result, &self.out) };
        for rel in manifest::files_in(base, "masks", "json")? {
            outs.push((root, rel));
        }
        for rel in manifest::files_in(base, wheat3dgs_core::store::dataset::WEIGHT_MASKS_DIR, "json")? {
            outs.push((root, rel));
        }
        if have_all {
            for rel in manifest::files_in(base, "masks", "png")? {
                outs.push((root, rel));
            }
        }
        Ok(outs)
    }

    /// Points the dataset's masks at this result's `masks/` when the detector ran here (also
    /// when the detect stage was current and skipped).
    fn use_detected_masks(&mut self) -> Result<(), PipelineError> {
        let path = self.out.join("detect.json");
        if path.is_file() && matches!(read_json(&path)?, DetectRecord::Detected(_)) {
            self.ds = self.ds.clone().with_masks_at(&self.out);
        }
        Ok(())
    }

    fn train(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        let dir = self.out.join("train");
        let steps = self.opts.train.steps;
        let every = (steps / 10).max(1);
        // The detector's recall-oriented masks weight the loss when it ran; reused masks weight
        // by themselves (a `masks/weight/` of an earlier detection would not match them).
        let reused = matches!(read_json(self.out.join("detect.json"))?, DetectRecord::Reused { .. });
        let cfg =
            TrainConfig { weight_masks: self.opts.train.weight_masks && !reused, ..self.opts.train.clone() };
        // A lost Vulkan device: logged, and the plot trained again from the start on the CPU
        // (`gpu_fallback` in train/metrics.json, then in the summary).
        let m = train::train_dataset_or_cpu(self.ds.clone(), &dir, &cfg, self.backend, &self.device, |s| {
            if s.step % every == 0 || s.step == steps {
                tracing::info!(step = s.step, steps, loss = %wheat3dgs_core::text::significant(f64::from(s.loss), 4), gaussians = s.gaussians, "training");
            }
        })?;
        tracing::info!(gaussians = m.gaussians, psnr = ?m.psnr, ssim = ?m.ssim, "trained");
        let mut outs = vec![
            (Root::Result, "train/gaussians.ply".to_string()),
            (Root::Result, "train/metrics.json".to_string()),
        ];
        for rel in manifest::files_in(&self.out, "train/renders", "png")? {
            outs.push((Root::Result, rel));
        }
        Ok(outs)
    }

    fn segment(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        let ply = load_ply(self.out.join("train/gaussians.ply")).map_err(SegmentError::from)?;
        let mut seg = wheat3dgs_segment3d::segment(&self.ds, &ply.gaussians, &self.opts.segment)?;
        // Instance masks are files at the cameras' own resolution.
        for m in &mut seg.held_out {
            *m = self.ds.masks_to_native(m).map_err(PipelineError::Dataset)?;
        }
        // Held-out instance masks of an earlier run that this one would not rewrite.
        for rel in manifest::files_in(&self.out, "instance_masks", "json")? {
            let p = self.out.join(&rel);
            std::fs::remove_file(&p).map_err(|e| StoreError::io(&p, "cannot remove stale file", e))?;
        }
        seg.write_outputs(&self.out, &ply.gaussians)?;
        tracing::info!(heads = seg.heads.len(), "segmented");
        // The held-out instance masks as one COCO file too.
        let ds = &self.ds;
        CocoFile::from_views(&seg.held_out, |v| wheat3dgs_perceive::image_file_name(ds, v))
            .write(self.out.join(INSTANCE_MASKS_COCO))
            .map_err(PipelineError::Dataset)?;
        let mut outs = vec![
            (Root::Result, "gaussians.ply".to_string()),
            (Root::Result, "segmentation.csv".to_string()),
            (Root::Result, "segmentation.json".to_string()),
            (Root::Result, INSTANCE_MASKS_COCO.to_string()),
        ];
        for rel in manifest::files_in(&self.out, "heads", "ply")? {
            outs.push((Root::Result, rel));
        }
        for rel in manifest::files_in(&self.out, "instance_masks", "json")? {
            outs.push((Root::Result, rel));
        }
        Ok(outs)
    }

    fn traits(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        let plot = self.ds.plot.as_ref();
        let model = self.out.join("gaussians.ply");
        let ply = load_ply(&model)
            .map_err(|e| PhenotypeError::File { path: model.clone(), message: e.to_string() })?;
        let labels = ply.instances.map(|i| i.labels).unwrap_or_else(|| vec![0; ply.gaussians.len()]);
        let seg: SegmentationReport = read_json(self.out.join("segmentation.json"))?;
        let measured = measure_heads(
            &ply.gaussians,
            &labels,
            &model,
            Some(&seg),
            self.opts.head_cloud,
            Some(&self.ds),
            &self.opts.traits,
            plot,
            self.opts.seed,
        )?;
        let records: Vec<HeadRecord> = measured.iter().map(|m| m.record.clone()).collect();
        for m in measured.iter().filter(|m| m.reason().is_some()) {
            tracing::info!(head = m.record.id, reason = %m.reason().unwrap_or_default(), "no traits");
        }
        write_heads_csv(self.out.join("heads.csv"), &records)?;
        let rows = prow::row_summaries(&records, plot);
        prow::write_rows_csv(self.out.join("rows.csv"), &rows)?;
        Ok(vec![(Root::Result, "heads.csv".to_string()), (Root::Result, "rows.csv".to_string())])
    }

    fn evaluate(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        let m = metrics::compute(&self.ds, &self.out, &self.stages)?;
        write_json(self.out.join("metrics.json"), &m)?;
        Ok(vec![(Root::Result, "metrics.json".to_string())])
    }

    fn scan_id(&self) -> String {
        match &self.opts.scan_id {
            Some(s) => s.clone(),
            None => sanitize_id(
                &self.ds.root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            ),
        }
    }

    fn plot_id(&self) -> String {
        match &self.ds.plot {
            Some(p) => p.plot_id.clone(),
            None => self.scan_id(),
        }
    }

    /// `captured_at`, RFC 3339.
    fn captured_at(&self) -> Result<String, PipelineError> {
        let t = self.captured_at_time()?;
        Ok(t.format(&time::format_description::well_known::Rfc3339).unwrap_or_default())
    }

    fn captured_at_time(&self) -> Result<OffsetDateTime, PipelineError> {
        if let Some(t) = self.opts.captured_at {
            return Ok(t);
        }
        let mut newest = std::time::SystemTime::UNIX_EPOCH;
        for v in &self.ds.views {
            let p = self.ds.image_path(&v.name);
            let md = std::fs::metadata(&p).map_err(|e| StoreError::io(&p, "cannot stat", e))?;
            if let Ok(t) = md.modified() {
                newest = newest.max(t);
            }
        }
        // Whole seconds: the summary carries no sub-second precision a scan could not give.
        let secs = newest.duration_since(std::time::SystemTime::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        Ok(OffsetDateTime::from_unix_timestamp(secs as i64).unwrap_or(OffsetDateTime::UNIX_EPOCH))
    }

    fn summary(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        let records = read_heads_csv(self.out.join("heads.csv"))?;
        let plot = self.ds.plot.as_ref();
        let rows = prow::row_summaries(&records, plot);
        let anova = prow::anova_by_trait(&records);
        let tm: train::TrainMetrics = read_json(self.out.join("train/metrics.json"))?;
        let views_used = tm.train_views as u64;
        let mut warnings = self.opts.warnings.clone();
        if records.is_empty() {
            warnings.push("no wheat heads were found".into());
        }
        let unmeasured = records.iter().filter(|r| r.length_cm.is_none()).count();
        if unmeasured > 0 {
            warnings.push(format!("{unmeasured} of {} heads could not be measured", records.len()));
        }
        match &tm.gpu_fallback {
            Some(f) => warnings.push(format!(
                "Vulkan device {:?} lost at step {}: the plot was trained again on the {} backend",
                f.device, f.step, tm.backend
            )),
            None if tm.backend != self.backend.name() => warnings.push(format!(
                "trained on the {} backend ({} was asked for)",
                tm.backend,
                self.backend.name()
            )),
            None => {}
        }
        let scan_id = self.scan_id();
        let plot_id = self.plot_id();
        let s = PlotSummary::new(SummaryInput {
            rig_id: &self.opts.rig_id,
            scan_id: &scan_id,
            plot_id: &plot_id,
            captured_at: self.captured_at_time()?,
            n_views: u32::try_from(self.ds.views.len()).unwrap_or(u32::MAX),
            rows: &rows,
            anova: &anova,
            quality: Quality {
                psnr: tm.psnr.map(f64::from),
                ssim: tm.ssim.map(f64::from),
                views_used: u32::try_from(views_used).unwrap_or(u32::MAX),
                cameras_missing: self.opts.cameras_missing.clone(),
                degraded: !self.opts.cameras_missing.is_empty() || !self.opts.frames_rejected.is_empty(),
                frames_rejected: self.opts.frames_rejected.clone(),
            },
            warnings,
        })?;
        let s = PlotSummary { gpu_fallback: tm.gpu_fallback.clone(), ..s };
        let s = match &self.opts.result_version {
            Some(v) => s.with_result_version(v),
            None => s,
        };
        s.write_json(self.out.join("summary.json"))?;
        Ok(vec![(Root::Result, "summary.json".to_string())])
    }

    fn report(&mut self) -> Result<Vec<(Root, String)>, PipelineError> {
        let files = crate::report::write_result_report(&self.ds, &self.out)?;
        Ok(files.into_iter().map(|f| (Root::Result, f)).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_sanitized_for_topics() {
        for (raw, want) in [("small", "small"), ("a b/c", "a_b_c"), ("", "scan"), ("x.y-z_1", "x.y-z_1")] {
            assert_eq!(sanitize_id(raw), want);
            assert!(wheat3dgs_core::ids::check_id("scan id", &sanitize_id(raw)).is_ok());
        }
    }

    #[test]
    fn stage_names_are_distinct_and_ordered() {
        let names: Vec<&str> = Stage::ALL.iter().map(|s| s.name()).collect();
        assert_eq!(names, ["detect", "train", "segment", "traits", "summary", "evaluate", "report"]);
    }
}
