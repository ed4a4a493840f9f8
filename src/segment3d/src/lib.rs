//! 3D wheat-head instance segmentation (paper §3.3–3.4): lifting per-view 2D masks to groups of
//! Gaussians in closed form and associating masks across views (behind `wheatd segment` and
//! `wheatd eval`).
//!
//! Owns: the segmentation kernels of the CPU reference ([`kernels`]: per-view buffers, the
//! FlashSplat contribution accumulation, selection and instance-label rendering — written as
//! tile kernels on flat buffers that port 1:1 to the Vulkan backend), cropped binary masks and
//! label layers ([`masks`]), kernel S1 on Vulkan and the backend choice ([`vulkan`]), the
//! closed-form assignment ([`lift`]), the match-and-fine-tune loop
//! ([`associate`]), the result files ([`Segmentation::write_outputs`]) and the evaluation
//! against ground truth ([`eval`]).
//!
//! # Pipeline of [`segment`]
//! 1. **prepare**: every view's stages 1–4 ([`kernels::ViewBuffers`], kernel S0);
//! 2. **accumulate**: per training view, its masks are painted into label layers and kernel S1
//!    sums, in one pass over the image, every Gaussian's `α T` over each mask and over the
//!    whole view. Each pixel is composited once per layer (usually one) whatever the number of
//!    masks. Measured (release, 2 shared cores, 3 views; `figures` in `tests/segment3d.rs`):
//!    `small` with a 57 k-Gaussian trained model, 295 masks: one pass 0.20 s, one box-restricted
//!    pass per mask 0.22 s, one full-image pass per mask (a render per mask, as the reference)
//!    19.5 s; `plot` (1024 px) with a 36 k-Gaussian model, 861 masks: 0.46 s, 0.54 s and 124 s.
//!    The one-pass and per-box sums are identical; one pass is kept because its cost is bounded
//!    by the image, not by the masks' total box area (which grows with overlapping boxes). A
//!    per-pixel cache of the top-K contributors was not built: at K = 16 and 8 bytes per entry
//!    it would hold 22 MB per `small` view, 100 MB per `plot` view and 1.5 GB per full-size
//!    view, against 2–3 MB per view for the compacted stage 1–4 buffers that association reads,
//!    and it truncates the sums;
//! 3. **associate**: the loop of [`associate`], re-solving from those sums and rendering
//!    selections only inside their tiles;
//! 4. **held-out renders**: instance masks of the held-out views (cameras 11, 12) rendered from
//!    the labelled model (kernel S3).
//!
//! # Result folder ([`Segmentation::write_outputs`], DESIGN.md §4)
//! ```text
//! gaussians.ply                  the model with `instance` (uint, 0 = no head)
//! heads/<id>.ply                 Gaussian centres of head <id> (metres, float x y z)
//! instance_masks/<view>.json     rendered instance masks of the held-out views (COCO RLE, id = head)
//! segmentation.csv               one row per head: id,n_gaussians,n_views,x,y,z,seed_view,seed_mask
//! segmentation.json              heads (with every matched view and mask), loop counts, timings, parameters
//! ```
//!
//! # For the CLI
//! `wheatd segment DATASET RESULT [--masks detected|gt] [--criterion iou|precision]
//! [--threshold T] [--background-bias B] [--seed N] [--backend cpu|vulkan] [--device D] [--json]`
//! = [`SegmentParams::from_cli`] (+ [`SegmentParams::backend`]) + [`segment_result_dir_on`]
//! (reads `RESULT/gaussians.ply`, masks from `DATASET/masks/` or, with `--masks gt`
//! ([`MaskSource::GroundTruth`]), `DATASET/gt/masks/`; writes the files above into RESULT) + [`Segmentation::summary_lines`]. `wheatd eval masks DATASET RESULT [--iou T]
//! [--json]` = [`eval::evaluate_result_dir`], whose [`eval::EvalReport`] serialises to JSON and
//! prints as [`eval::EvalReport::summary_lines`].
//!
//! # What is not here
//! Kernel S1 also runs on Vulkan ([`vulkan`]: [`SegmentParams::backend`] =
//! [`SegmentBackend::Vulkan`], `wheatd segment --backend vulkan [--device D]`,
//! `pipeline.segment_backend`; it reads the same S0 buffers and gives the same sums up to float
//! rounding); kernels S2 and S3 (association's selection renders, the held-out renders) run on
//! the CPU only.

pub mod associate;
pub mod eval;
pub mod hull;
pub mod kernels;
pub mod lift;
pub mod masks;
pub mod vulkan;

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use wheat3dgs_core::store::atomic::{write_atomic, write_json};
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::masks::ViewMasks;
use wheat3dgs_core::store::ply::write_ply_points;
use wheat3dgs_core::store::StoreError;
use wheat3dgs_splat::camera::SplatCamera;
use wheat3dgs_splat::model::Gaussians;
use wheat3dgs_splat::ply::{load_ply, save_ply, InstanceType, Instances, PlyError};
use wheat3dgs_splat::render::{RenderError, RenderOptions};
use wheat3dgs_splat::vulkan::DeviceSelector;

pub use associate::{
    associate, AssocHead, AssocView, AssociateParams, Association, AssociationStats, MatchCriterion,
};
pub use eval::{evaluate, evaluate_result_dir, EvalParams, EvalReport};
pub use kernels::{
    accumulate_labels, render_instance_labels, render_selection, LabelContribs, TileRect, ViewBuffers,
};
pub use lift::{is_foreground, lift_instances, lift_mask_set, ViewContribs};
pub use masks::MaskBits;
pub use vulkan::{open_accumulator, DeviceView, SegmentBackend, VulkanAccumulator};

/// Error of segmentation and evaluation; every message is one line.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{0}")]
    Ply(#[from] PlyError),
    #[error("{}: {err}", path.display())]
    PlyFile { path: std::path::PathBuf, err: PlyError },
    #[error("view {view}: {err}")]
    Camera { view: String, err: RenderError },
    #[error("{0}")]
    Model(RenderError),
    #[error("masks of view {view}: {msg}")]
    Masks { view: String, msg: String },
    #[error("segment parameters: {0}")]
    Params(String),
    #[error("{0}")]
    Input(String),
    #[error("Vulkan accumulation: {0}")]
    Vulkan(#[from] wheat3dgs_splat::vulkan::VulkanError),
}

/// Which masks of a dataset association uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskSource {
    /// `masks/<view>.json` (or the release layout's PNGs): the detector's output.
    #[default]
    Detected,
    /// `gt/masks/<view>.json`: the simulator's ground truth (an upper bound for the 3D stage).
    GroundTruth,
}

impl MaskSource {
    /// The name the CLI takes (`detected`, `gt`).
    pub fn name(self) -> &'static str {
        match self {
            MaskSource::Detected => "detected",
            MaskSource::GroundTruth => "gt",
        }
    }
}

impl std::str::FromStr for MaskSource {
    type Err = SegmentError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "detected" => Ok(MaskSource::Detected),
            "gt" | "ground-truth" | "ground_truth" => Ok(MaskSource::GroundTruth),
            _ => Err(SegmentError::Params(format!("masks: expected `detected` or `gt`, found `{s}`"))),
        }
    }
}

/// Everything [`segment`] takes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmentParams {
    pub masks: MaskSource,
    pub associate: AssociateParams,
    /// Compositing rules (cut-offs); the SH degree is irrelevant here.
    pub render: RenderOptions,
    /// Masks with fewer pixels neither seed nor match (1: every non-empty mask, as the reference).
    pub min_mask_area: u64,
    /// Where kernel S1 runs (the CPU reference by default).
    pub backend: SegmentBackend,
}

impl Default for SegmentParams {
    fn default() -> Self {
        Self {
            masks: MaskSource::default(),
            associate: AssociateParams::default(),
            render: RenderOptions { sh_degree: 0, ..Default::default() },
            min_mask_area: 1,
            backend: SegmentBackend::Cpu,
        }
    }
}

impl SegmentParams {
    /// The parameters of `wheatd segment`: the mask source by name ([`MaskSource`]), the match
    /// criterion by name (`iou`, `precision`; see [`MatchCriterion::from_name`]), FlashSplat's
    /// background bias and the seed of the visiting order; everything else at its default.
    /// Errors name the option, what was expected and what was found.
    pub fn from_cli(
        masks: &str,
        criterion: &str,
        threshold: Option<f64>,
        background_bias: f32,
        seed: u64,
    ) -> Result<Self, SegmentError> {
        let mut p = SegmentParams { masks: masks.parse()?, ..Default::default() };
        p.associate.criterion =
            MatchCriterion::from_name(criterion, threshold).map_err(SegmentError::Params)?;
        p.associate.background_bias = background_bias;
        p.associate.seed = seed;
        p.associate.validate().map_err(SegmentError::Params)?;
        Ok(p)
    }
}

/// One view given to [`segment_views`].
#[derive(Clone, Debug)]
pub struct InputView {
    pub name: String,
    pub camera: SplatCamera,
    /// Masks of a training view (`None`: the view takes no part in association).
    pub masks: Option<ViewMasks>,
    /// Held-out views get rendered instance masks in the result.
    pub held_out: bool,
}

/// A mask named the way the dataset names it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaskRef {
    pub view: String,
    /// The instance's `id` in the view's masks file.
    pub mask_id: u32,
}

/// One head of the result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadSummary {
    pub id: u32,
    pub n_gaussians: usize,
    /// Distinct views whose masks matched.
    pub n_views: usize,
    /// Mean of its Gaussians' centres, metres.
    pub centre: [f64; 3],
    pub seed: MaskRef,
    /// Every matched mask, seed first.
    pub masks: Vec<MaskRef>,
    pub rounds: u32,
    pub merged_seeds: u32,
}

/// Wall-clock seconds of the phases, and the memory of the per-view state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentTimings {
    pub prepare_s: f64,
    pub accumulate_s: f64,
    pub associate_s: f64,
    pub held_out_s: f64,
    pub total_s: f64,
    pub view_buffer_bytes: u64,
    pub contrib_bytes: u64,
}

/// The parameters as written to `segmentation.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsReport {
    pub masks: MaskSource,
    pub associate: AssociateParams,
    pub min_mask_area: u64,
    pub alpha_min: f32,
    pub alpha_max: f32,
    pub t_min: f32,
    /// The backend kernel S1 ran on (`cpu` after a fallback).
    #[serde(default)]
    pub backend: SegmentBackend,
}

/// Contents of `segmentation.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentationReport {
    pub schema: String,
    pub n_gaussians: usize,
    pub n_labelled: usize,
    /// Views whose masks took part in association.
    #[serde(default)]
    pub n_train_views: usize,
    pub heads: Vec<HeadSummary>,
    pub stats: AssociationStats,
    pub timings: SegmentTimings,
    pub params: ParamsReport,
    pub held_out_views: Vec<String>,
}

/// The result of [`segment`].
#[derive(Clone, Debug, PartialEq)]
pub struct Segmentation {
    /// Head id of every Gaussian (0 = none), `1..=heads.len()`.
    pub labels: Vec<u32>,
    pub heads: Vec<HeadSummary>,
    /// Rendered instance masks of the held-out views (id = head id).
    pub held_out: Vec<ViewMasks>,
    pub stats: AssociationStats,
    pub timings: SegmentTimings,
    pub params: SegmentParams,
    /// Views whose masks took part in association.
    pub n_train_views: usize,
}

/// Segments a dataset: training views' masks from `params.masks`, held-out views (cameras 11
/// and 12) rendered. Fails when no training view has masks.
pub fn segment(ds: &Dataset, g: &Gaussians, params: &SegmentParams) -> Result<Segmentation, SegmentError> {
    segment_on(ds, g, params, &DeviceSelector::Auto)
}

/// [`segment`] with the Vulkan device (for [`SegmentBackend::Vulkan`]) chosen by `device`.
pub fn segment_on(
    ds: &Dataset,
    g: &Gaussians,
    params: &SegmentParams,
    device: &DeviceSelector,
) -> Result<Segmentation, SegmentError> {
    let mut views = Vec::with_capacity(ds.views.len());
    for (i, v) in ds.views.iter().enumerate() {
        let camera =
            SplatCamera::from_view(v).map_err(|err| SegmentError::Camera { view: v.name.clone(), err })?;
        let held_out = ds.is_held_out(i);
        let masks = if held_out {
            None
        } else {
            match params.masks {
                MaskSource::Detected => ds.masks(&v.name)?,
                MaskSource::GroundTruth => ds.gt_masks(&v.name)?,
            }
        };
        views.push(InputView { name: v.name.clone(), camera, masks, held_out });
    }
    if !views.iter().any(|v| v.masks.is_some()) {
        let want = match params.masks {
            MaskSource::Detected => "masks/<view>.json (run `wheatd detect` first)",
            MaskSource::GroundTruth => "gt/masks/<view>.json (simulated datasets only)",
        };
        return Err(SegmentError::Input(format!(
            "{}: no training view has masks: expected {want}",
            ds.root.display()
        )));
    }
    segment_views_on(&views, g, params, device)
}

/// [`segment`] on in-memory views (see [`InputView`]).
pub fn segment_views(
    views: &[InputView],
    g: &Gaussians,
    params: &SegmentParams,
) -> Result<Segmentation, SegmentError> {
    segment_views_on(views, g, params, &DeviceSelector::Auto)
}

/// [`segment_views`] with the Vulkan device chosen by `device`. With
/// [`SegmentBackend::Vulkan`] and no usable device (`device` = `auto`), kernel S1 falls back
/// to the CPU with a warning and the result's `params.backend` says `cpu`.
pub fn segment_views_on(
    views: &[InputView],
    g: &Gaussians,
    params: &SegmentParams,
    device: &DeviceSelector,
) -> Result<Segmentation, SegmentError> {
    let start = Instant::now();
    params.associate.validate().map_err(SegmentError::Params)?;
    params.render.validate().map_err(SegmentError::Model)?;
    g.validate().map_err(|e| SegmentError::Model(e.into()))?;
    let opts = &params.render;
    // 1. prepare
    let t = Instant::now();
    let train: Vec<&InputView> = views.iter().filter(|v| v.masks.is_some()).collect();
    let mut buffers = Vec::with_capacity(train.len());
    for v in &train {
        buffers.push(
            ViewBuffers::new(g, &v.camera, opts)
                .map_err(|err| SegmentError::Camera { view: v.name.clone(), err })?,
        );
    }
    // The device and its two pipelines (counted in `prepare`).
    let gpu = match params.backend {
        SegmentBackend::Cpu => None,
        SegmentBackend::Vulkan => open_accumulator(device)?,
    };
    let mut params = *params;
    params.backend = if gpu.is_some() { SegmentBackend::Vulkan } else { SegmentBackend::Cpu };
    let prepare_s = t.elapsed().as_secs_f64();
    // 2. accumulate
    let t = Instant::now();
    let mut bits = Vec::with_capacity(train.len());
    let mut contribs = Vec::with_capacity(train.len());
    for (v, vb) in train.iter().zip(&buffers) {
        let Some(m) = &v.masks else { continue };
        let bad = |msg: String| SegmentError::Masks { view: v.name.clone(), msg };
        if (m.width, m.height) != (v.camera.width, v.camera.height) {
            return Err(bad(format!(
                "masks are {}x{}, expected {}x{} of the camera",
                m.width, m.height, v.camera.width, v.camera.height
            )));
        }
        m.validate().map_err(bad)?;
        let mut mb = Vec::with_capacity(m.instances.len());
        for inst in &m.instances {
            let b = MaskBits::from_rle(&inst.segmentation)
                .map_err(|e| bad(format!("instance {}: {e}", inst.id)))?;
            mb.push(if b.area < params.min_mask_area { MaskBits::empty() } else { b });
        }
        let layers = masks::label_layers(&mb, m.width, m.height);
        let sums: Vec<LabelContribs> = match &gpu {
            None => layers.iter().map(|l| accumulate_labels(vb, l, opts, None)).collect(),
            Some(acc) => {
                let dv = acc.upload_view(vb)?;
                layers.iter().map(|l| acc.accumulate(&dv, l, opts)).collect::<Result<_, _>>()?
            }
        };
        contribs.push(ViewContribs::from_layers(&sums, mb.len()));
        bits.push(mb);
    }
    let accumulate_s = t.elapsed().as_secs_f64();
    // 3. associate
    let t = Instant::now();
    let av: Vec<AssocView> = buffers
        .iter()
        .zip(&bits)
        .zip(&contribs)
        .map(|((b, m), c)| AssocView { buffers: b, masks: m, contribs: c })
        .collect();
    let assoc = associate(&av, &g.positions, opts, &params.associate);
    let associate_s = t.elapsed().as_secs_f64();
    let view_buffer_bytes = buffers.iter().map(|b| b.memory_bytes() as u64).sum();
    let contrib_bytes = contribs.iter().map(|c| c.memory_bytes() as u64).sum();
    drop(av);
    drop(buffers);
    // 4. held-out renders
    let t = Instant::now();
    let mut held_out = Vec::new();
    for v in views.iter().filter(|v| v.held_out) {
        let vb = ViewBuffers::new(g, &v.camera, opts)
            .map_err(|err| SegmentError::Camera { view: v.name.clone(), err })?;
        let img = render_instance_labels(&vb, &assoc.labels, opts, params.associate.alpha_threshold);
        held_out.push(ViewMasks::from_labels(v.name.clone(), v.camera.width, v.camera.height, &img));
    }
    let held_out_s = t.elapsed().as_secs_f64();
    let heads = summarise(&assoc, &train, g);
    Ok(Segmentation {
        labels: assoc.labels,
        heads,
        held_out,
        stats: assoc.stats,
        timings: SegmentTimings {
            prepare_s,
            accumulate_s,
            associate_s,
            held_out_s,
            total_s: start.elapsed().as_secs_f64(),
            view_buffer_bytes,
            contrib_bytes,
        },
        params,
        n_train_views: train.len(),
    })
}

fn summarise(a: &Association, train: &[&InputView], g: &Gaussians) -> Vec<HeadSummary> {
    let n = a.heads.len();
    let mut sums = vec![[0.0f64; 3]; n + 1];
    for (i, &l) in a.labels.iter().enumerate() {
        for c in 0..3 {
            sums[l as usize][c] += g.positions[3 * i + c] as f64;
        }
    }
    let mref = |(v, k): (usize, usize)| MaskRef {
        view: train[v].name.clone(),
        mask_id: train[v].masks.as_ref().map_or(0, |m| m.instances[k].id),
    };
    a.heads
        .iter()
        .map(|h| {
            let s = sums[h.id as usize];
            let c = h.n_gaussians.max(1) as f64;
            HeadSummary {
                id: h.id,
                n_gaussians: h.n_gaussians,
                n_views: h.n_views(),
                centre: [s[0] / c, s[1] / c, s[2] / c],
                seed: mref(h.seed),
                masks: h.masks.iter().map(|&m| mref(m)).collect(),
                rounds: h.rounds,
                merged_seeds: h.merged_seeds,
            }
        })
        .collect()
}

impl Segmentation {
    /// Gaussian centres of head `id` (metres).
    pub fn head_points(&self, g: &Gaussians, id: u32) -> Vec<[f32; 3]> {
        self.labels
            .iter()
            .enumerate()
            .filter(|(_, &l)| l == id)
            .map(|(i, _)| [g.positions[3 * i], g.positions[3 * i + 1], g.positions[3 * i + 2]])
            .collect()
    }

    /// The summary `wheatd segment` prints: one line of counts and timings, then one line per
    /// file group written into `result`.
    pub fn summary_lines(&self, result: &Path) -> Vec<String> {
        let s = &self.stats;
        let t = &self.timings;
        let labelled = self.labels.iter().filter(|&&l| l != 0).count();
        vec![
            format!(
                "{}: {} heads ({} of {} Gaussians labelled) from {} masks ({} source) of {} training views; \
                 {} seeds, {} merged, {} unmatched ({} joined on retry), {} without foreground",
                result.display(),
                self.heads.len(),
                labelled,
                self.labels.len(),
                s.masks,
                self.params.masks.name(),
                self.n_train_views,
                s.seeds,
                s.merged + s.merged_by_masks,
                s.unmatched,
                s.retry_joined,
                s.no_foreground
            ),
            format!(
                "time: prepare {:.2} s, accumulate {:.2} s, associate {:.2} s ({} selection renders), \
                 held-out renders {:.2} s, total {:.2} s",
                t.prepare_s, t.accumulate_s, t.associate_s, s.renders, t.held_out_s, t.total_s
            ),
            format!(
                "wrote gaussians.ply (instance), heads/<id>.ply x {}, instance_masks/<view>.json x {}, \
                 segmentation.csv (per head: Gaussians, views matched), segmentation.json",
                self.heads.len(),
                self.held_out.len()
            ),
        ]
    }

    /// What `segmentation.json` holds.
    pub fn report(&self) -> SegmentationReport {
        let r = &self.params.render;
        SegmentationReport {
            schema: "wheat3dgs.segmentation/1".into(),
            n_gaussians: self.labels.len(),
            n_labelled: self.labels.iter().filter(|&&l| l != 0).count(),
            n_train_views: self.n_train_views,
            heads: self.heads.clone(),
            stats: self.stats,
            timings: self.timings,
            params: ParamsReport {
                masks: self.params.masks,
                associate: self.params.associate,
                min_mask_area: self.params.min_mask_area,
                alpha_min: r.alpha_min,
                alpha_max: r.alpha_max,
                t_min: r.t_min,
                backend: self.params.backend,
            },
            held_out_views: self.held_out.iter().map(|m| m.view.clone()).collect(),
        }
    }

    /// The per-head table `segmentation.csv`.
    pub fn heads_csv(&self) -> String {
        let mut s = String::from("id,n_gaussians,n_views,x,y,z,seed_view,seed_mask\n");
        for h in &self.heads {
            s.push_str(&format!(
                "{},{},{},{:.6},{:.6},{:.6},{},{}\n",
                h.id,
                h.n_gaussians,
                h.n_views,
                h.centre[0],
                h.centre[1],
                h.centre[2],
                h.seed.view,
                h.seed.mask_id
            ));
        }
        s
    }

    /// Writes the result files (module docs) into `dir` for the model `g` this segmentation was
    /// computed on; stale `heads/<n>.ply` files of an earlier run are removed. Every file is
    /// written atomically.
    pub fn write_outputs(&self, dir: &Path, g: &Gaussians) -> Result<(), SegmentError> {
        if self.labels.len() != g.len() {
            return Err(SegmentError::Input(format!(
                "instance labels: expected {} (one per Gaussian), found {}",
                g.len(),
                self.labels.len()
            )));
        }
        let inst = Instances { labels: self.labels.clone(), ty: InstanceType::U32 };
        save_ply(dir.join("gaussians.ply"), g, Some(&inst))?;
        let heads_dir = dir.join("heads");
        std::fs::create_dir_all(&heads_dir)
            .map_err(|e| StoreError::io(&heads_dir, "cannot create folder", e))?;
        let keep: std::collections::BTreeSet<u32> = self.heads.iter().map(|h| h.id).collect();
        let entries =
            std::fs::read_dir(&heads_dir).map_err(|e| StoreError::io(&heads_dir, "cannot list folder", e))?;
        for e in entries {
            let e = e.map_err(|e| StoreError::io(&heads_dir, "cannot list folder", e))?;
            let p = e.path();
            let stale = p.extension().is_some_and(|x| x == "ply")
                && p.file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.parse::<u32>().ok())
                    .is_some_and(|id| !keep.contains(&id));
            if stale {
                std::fs::remove_file(&p)
                    .map_err(|e| StoreError::io(&p, "cannot remove stale head file", e))?;
            }
        }
        let mut points: Vec<Vec<[f32; 3]>> = vec![Vec::new(); self.heads.len() + 1];
        for (i, &l) in self.labels.iter().enumerate() {
            if (l as usize) < points.len() {
                points[l as usize].push([g.positions[3 * i], g.positions[3 * i + 1], g.positions[3 * i + 2]]);
            }
        }
        for h in &self.heads {
            write_ply_points(heads_dir.join(format!("{}.ply", h.id)), &points[h.id as usize])?;
        }
        for m in &self.held_out {
            m.write(dir.join("instance_masks").join(format!("{}.json", m.view)))?;
        }
        write_atomic(dir.join("segmentation.csv"), self.heads_csv().as_bytes())?;
        write_json(dir.join("segmentation.json"), &self.report())?;
        Ok(())
    }
}

/// `wheatd segment DATASET RESULT`: reads `RESULT/gaussians.ply` (any `instance` attribute in it
/// is ignored and replaced), segments and writes the result files into RESULT.
pub fn segment_result_dir(
    dataset: &Path,
    result: &Path,
    params: &SegmentParams,
) -> Result<Segmentation, SegmentError> {
    segment_result_dir_on(dataset, result, params, &DeviceSelector::Auto)
}

/// [`segment_result_dir`] with the Vulkan device chosen by `device` (`wheatd segment --device`).
pub fn segment_result_dir_on(
    dataset: &Path,
    result: &Path,
    params: &SegmentParams,
    device: &DeviceSelector,
) -> Result<Segmentation, SegmentError> {
    let ds = Dataset::open(dataset)?;
    let path = result.join("gaussians.ply");
    let ply = load_ply(&path).map_err(|err| SegmentError::PlyFile { path, err })?;
    let seg = segment_on(&ds, &ply.gaussians, params, device)?;
    seg.write_outputs(result, &ply.gaussians)?;
    Ok(seg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::geometry::{Intrinsics, Pose};
    use wheat3dgs_core::store::masks::Rle;
    use wheat3dgs_splat::model::Gaussian;

    fn view(name: &str, masks: Option<ViewMasks>) -> InputView {
        let k = Intrinsics::from_hfov(32, 24, 60.0);
        let pose = Pose::look_at(
            nalgebra::Vector3::new(0.0, -1.0, 1.0),
            nalgebra::Vector3::zeros(),
            nalgebra::Vector3::z(),
        );
        InputView { name: name.into(), camera: SplatCamera::new(&k, &pose).unwrap(), masks, held_out: false }
    }

    fn model() -> Gaussians {
        let mut g = Gaussians::default();
        g.push(&Gaussian { log_scale: [-3.0; 3], ..Default::default() });
        g
    }

    #[test]
    fn bad_masks_are_errors_naming_the_view() {
        let wrong_size = ViewMasks { view: "p1_c01".into(), width: 10, height: 10, instances: vec![] };
        let e = segment_views(&[view("p1_c01", Some(wrong_size))], &model(), &SegmentParams::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("p1_c01") && e.contains("10x10") && e.contains("32x24"), "{e}");
        let mut bad = ViewMasks::from_labels("p1_c02", 32, 24, &[1; 32 * 24]);
        bad.instances[0].segmentation = Rle { size: [24, 32], counts: vec![5, 5] };
        bad.instances[0].area = 5;
        let e = segment_views(&[view("p1_c02", Some(bad))], &model(), &SegmentParams::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("p1_c02") && e.contains("instance 0"), "{e}");
    }

    #[test]
    fn bad_parameters_and_label_counts_are_refused() {
        let mut p = SegmentParams::default();
        p.associate.merge_intersection = 2.0;
        let e = segment_views(&[view("v", None)], &model(), &p).unwrap_err().to_string();
        assert!(e.starts_with("segment parameters: merge_intersection"), "{e}");
        let seg = segment_views(&[view("v", None)], &model(), &SegmentParams::default()).unwrap();
        assert!(seg.heads.is_empty() && seg.labels == vec![0]);
        let dir = tempfile::tempdir().unwrap();
        let e = seg.write_outputs(dir.path(), &Gaussians::with_len(3)).unwrap_err().to_string();
        assert!(e.contains("expected 3") && e.contains("found 1"), "{e}");
    }
}
