//! `[pipeline]`: the processing stages' section of the daemon config (also read alone by
//! `wheatd process --config`), owned here with its validation; the app composes it.

use serde::Deserialize;
use wheat3dgs_core::ConfigIssue;

/// Default of `pipeline.head_weight`: on `small` (500 steps, gt masks for the 3D stage) 4
/// gave 25 measured heads against 21 unweighted, held-out mask IoU 0.213 against 0.160, at the
/// same held-out PSNR (23.46 dB).
pub const DEFAULT_HEAD_WEIGHT: f32 = 4.0;

/// Splat training backend (`pipeline.splat_backend`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SplatBackend {
    /// Any Vulkan device, a CPU one such as lavapipe included.
    Vulkan,
    Cpu,
    /// A GPU if the machine has one (discrete > integrated > virtual), else the CPU; a CPU
    /// Vulkan device (lavapipe) counts as none. The default.
    Auto,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    pub splat_backend: SplatBackend,
    pub steps: u32,
    /// Hard cap on the number of Gaussians (edge memory budget); 0 = the reference's adaptive rule.
    pub max_gaussians: u32,
    pub seed: u64,
    /// Datasets processed at the same time by the daemon (each is CPU/GPU heavy).
    pub max_concurrent: u32,
    /// 2D detection and segmentation (`[pipeline.perceive]`, the `[perceive]` table of
    /// `wheatd detect --config`): detector, segmenter, model files, thresholds.
    pub perceive: wheat3dgs_perceive::PerceiveConfig,
    /// Keep a dataset's existing masks instead of detecting again (datasets that come with
    /// masks, e.g. the paper's release layout).
    pub reuse_masks: bool,
    /// Cleaning and trait extraction (`[pipeline.traits]`: the reference's parameters, the
    /// `extent` method unless `method = "reference"`).
    pub traits: wheat3dgs_phenotype::TraitParams,
    /// A head's point cloud for trait extraction: `hull` (the default: the surface of the solid
    /// carved from the head's own rendered silhouettes in the training cameras; heads too few
    /// pixels across fall back to `auto`), `centres` (the reference: its Gaussian centres),
    /// `splats` (points drawn from its Gaussians, for coarse reconstructions) or `auto`
    /// (centres when the head has at least 4 × `traits.hdbscan_min_cluster_size` Gaussians).
    pub head_cloud: wheat3dgs_phenotype::HeadCloud,
    /// Factor of the training loss gradient inside the detected head masks (1 = the
    /// reference's unweighted loss); see `splat::train::weights`.
    pub head_weight: f32,
    /// Backend of the 3D segmentation's contribution accumulation: `cpu` (the reference, the
    /// default) or `vulkan` (falls back to `cpu` with a warning without a device).
    pub segment_backend: wheat3dgs_segment3d::SegmentBackend,
    /// Initial points of a dataset without sparse points (the rig's own scans): `stereo`
    /// (plane-sweep stereo on the calibrated views) or `random` (the reference: seeded random
    /// points in the plot bounds).
    pub init_without_points: wheat3dgs_splat::train::init::NoPointsInit,
    /// Hold out one view in N (by name, starting with the first) for evaluation; 0 (the
    /// default) = cameras 11 and 12 of every rig position for rig view names, else one in 8.
    pub eval_every: u32,
    /// Work at the cameras' resolution divided by this factor (1, the default: full
    /// resolution): images are scaled once when read, masks and results are written at full
    /// resolution.
    pub downscale: f64,
    /// Work with at most this many pixels on an image's longer side (0, the default: no
    /// limit); with `downscale`, whichever shrinks an image more applies.
    pub max_resolution: u32,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            splat_backend: SplatBackend::Auto,
            steps: 7000,
            max_gaussians: 0,
            seed: 0,
            max_concurrent: 1,
            perceive: wheat3dgs_perceive::PerceiveConfig::default(),
            reuse_masks: false,
            traits: wheat3dgs_phenotype::TraitParams::default(),
            head_cloud: wheat3dgs_phenotype::HeadCloud::default(),
            head_weight: DEFAULT_HEAD_WEIGHT,
            segment_backend: wheat3dgs_segment3d::SegmentBackend::Cpu,
            init_without_points: wheat3dgs_splat::train::init::NoPointsInit::Stereo,
            eval_every: 0,
            downscale: 1.0,
            max_resolution: 0,
        }
    }
}

impl PipelineConfig {
    /// The held-out rule `eval_every` asks for (`None`: the dataset's default).
    pub fn eval_split(&self) -> Option<wheat3dgs_core::geometry::EvalSplit> {
        (self.eval_every >= 2).then_some(wheat3dgs_core::geometry::EvalSplit::Every(self.eval_every))
    }

    /// The working resolution `downscale` and `max_resolution` ask for.
    pub fn resolution(&self) -> Result<wheat3dgs_core::geometry::Resolution, String> {
        wheat3dgs_core::geometry::Resolution::new(
            self.downscale,
            (self.max_resolution > 0).then_some(self.max_resolution),
        )
    }

    /// Every problem of the table, key paths relative to it (`steps`, `perceive.yolo.iou`,
    /// `traits.hdbscan_min_cluster_size`); the daemon's config puts them under `pipeline`.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        if self.steps == 0 {
            v.push(ConfigIssue::new("steps", "must be > 0"));
        }
        if let Err(e) = crate::backend_kind(self.splat_backend) {
            v.push(ConfigIssue::new("splat_backend", e.to_string()));
        }
        if !(self.head_weight.is_finite() && self.head_weight > 0.0) {
            v.push(ConfigIssue::new(
                "head_weight",
                format!("expected a finite factor > 0 (1 = unweighted), found {}", self.head_weight),
            ));
        }
        if self.max_concurrent == 0 {
            v.push(ConfigIssue::new("max_concurrent", "must be >= 1"));
        }
        if self.eval_every == 1 {
            v.push(ConfigIssue::new(
                "eval_every",
                "expected 0 (the default rule) or an interval >= 2, found 1",
            ));
        }
        // The rules are Resolution::new's, checked one key at a time.
        if let Err(e) = wheat3dgs_core::geometry::Resolution::new(self.downscale, None) {
            v.push(ConfigIssue::new("downscale", format!("{e} (1 = full resolution)")));
        }
        if self.max_resolution > 0 {
            if let Err(e) = wheat3dgs_core::geometry::Resolution::new(1.0, Some(self.max_resolution)) {
                v.push(ConfigIssue::new("max_resolution", format!("{e} (0 = no limit)")));
            }
        }
        v.extend(self.traits.validate().into_iter().map(|i| i.under("traits")));
        v.extend(self.perceive.validate().into_iter().map(|i| i.under("perceive")));
        v
    }
}
