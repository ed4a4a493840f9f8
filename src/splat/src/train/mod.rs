//! The 3D Gaussian Splatting trainer (the reference's `train.py`) behind `wheatd train`.
//!
//! Owns the training loop ([`Trainer`]), its configuration ([`TrainConfig`], reference
//! defaults, schedules compressed for short runs), the backend abstraction ([`Backend`], with
//! the CPU reference [`CpuBackend`]), initialisation ([`init`]), densification ([`densify`]), the
//! image cache ([`images`]), the result files ([`train`] → `gaussians.ply`, `metrics.json`,
//! `renders/<view>.png`) and the progress bar ([`progress`]).
//!
//! # One step (1-based `step`, as the reference)
//! 1. position learning rate from the exponential schedule; SH degree `min(3, step / 1000)`;
//! 2. the next training view (cameras 11 and 12 are held out), in an order reshuffled every
//!    epoch from the seed;
//! 3. render, loss `(1 - 0.2) L1 + 0.2 (1 - SSIM)` and its image gradient, backward; a loss
//!    that is not finite stops the run with [`TrainError::Diverged`] naming the step;
//! 4. while `step < until_step`: at densification steps (`step > from_step`, multiple of
//!    `interval`) the model is densified and pruned ([`densify::densify_and_prune`]) in place of
//!    the optimiser step (the reference's optimiser has no gradients for the new tensors then);
//!    otherwise one Adam step; at multiples of `opacity_reset_interval` opacities are reset.
//! 5. at every multiple of the densification interval, and before saving, every parameter is
//!    checked to be finite ([`TrainError::Diverged`] names the step, buffer and Gaussian).
//!
//! Everything random comes from the seed (separate ChaCha8 streams for initial points, view
//! order and split samples) and the CPU backend is deterministic across thread counts, so the
//! same dataset, configuration and seed give byte-identical `gaussians.ply`.

pub mod backend;
pub mod config;
pub mod densify;
pub mod images;
pub mod init;
pub mod memory;
pub mod progress;
pub mod stereo;
pub mod vulkan;
pub mod weights;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::adam::{scene_extent, PositionLrSchedule};
use crate::camera::SplatCamera;
use crate::loss::{self, LossError};
use crate::model::{Gaussians, SH_STRIDE};
use crate::ply::{save_ply, PlyError};
use crate::render::{RenderError, RenderOptions};
use wheat3dgs_core::store::atomic::{write_atomic, write_json};
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::StoreError;

pub use backend::{Backend, BackendError, CpuBackend, DensifyStats};
pub use config::{DensifyConfig, TrainConfig, REFERENCE_STEPS};
pub use densify::{densify_and_prune, DensifyOutcome};
pub use images::ImageCache;
pub use init::{initial_gaussians, InitSource, InitialModel};
pub use progress::TrainProgress;
pub use vulkan::VulkanBackend;

/// Error of a training run; every message is one line.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("train config: {0}")]
    Config(String),
    #[error("unknown backend {found:?}: expected one of: {expected}")]
    UnknownBackend { found: String, expected: &'static str },
    #[error(
        "{}: the dataset has no sparse points (sparse/0/points3D) and no plot.json bounds to draw random initial points in",
        root.display()
    )]
    NoInitialPoints { root: PathBuf },
    #[error("{}: no training views: all {total} views are held out (cameras 11 and 12)", root.display())]
    NoTrainingViews { root: PathBuf, total: usize },
    #[error("view {view}: {err}")]
    Camera { view: String, err: RenderError },
    #[error("{n} initial Gaussians exceed the budget of {max}")]
    OverBudget { n: usize, max: usize },
    #[error("backend at step {step}: {err}")]
    Backend { step: u64, err: BackendError },
    #[error("loss at step {step}: {err}")]
    Loss { step: u64, err: LossError },
    /// A non-finite loss or parameter.
    #[error("head masks of view {view}: {message}")]
    HeadMasks { view: String, message: String },
    #[error("training diverged at step {step}: {what}")]
    Diverged { step: u64, what: String },
    #[error("{0}")]
    Ply(#[from] PlyError),
    /// (Transparent: its text says it is about Vulkan, and an error chain printed in full
    /// would repeat it.)
    #[error(transparent)]
    Vulkan(#[from] crate::vulkan::VulkanError),
    /// The Vulkan device trained on was lost (`VK_ERROR_DEVICE_LOST`); see
    /// [`train_dataset_or_cpu`] for the run that goes on on the CPU.
    #[error("training step {step} on Vulkan device {device:?}: {detail}")]
    DeviceLost { device: String, step: u64, detail: String },
}

impl TrainError {
    /// The step and message of a lost Vulkan device, wherever in a run it surfaced.
    fn lost_device(&self) -> Option<(u64, String)> {
        match self {
            TrainError::Backend { step, err: BackendError::DeviceLost(m) } => Some((*step, m.clone())),
            TrainError::Vulkan(e @ crate::vulkan::VulkanError::DeviceLost { .. }) => Some((0, e.to_string())),
            TrainError::DeviceLost { step, detail, .. } => Some((*step, detail.clone())),
            _ => None,
        }
    }

    /// Whether the run failed because its Vulkan device was lost.
    pub fn is_device_lost(&self) -> bool {
        self.lost_device().is_some()
    }
}

/// The compute backends `wheatd train --backend` accepts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    /// [`CpuBackend`], the reference implementation.
    Cpu,
    /// [`VulkanBackend`]: the whole step on a Vulkan device, any kind, lavapipe included
    /// (falls back to the CPU with a warning when no device exists).
    Vulkan,
    /// A GPU if the machine has one, else the CPU: see [`resolve_backend`].
    Auto,
}

impl BackendKind {
    pub const ALL: [BackendKind; 3] = [BackendKind::Cpu, BackendKind::Vulkan, BackendKind::Auto];

    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Cpu => "cpu",
            BackendKind::Vulkan => "vulkan",
            BackendKind::Auto => "auto",
        }
    }
}

/// The backend `kind` trains on here, with the device selector to open: `cpu` and `vulkan` as
/// they are; `auto` becomes `vulkan` on the GPU [`select_gpu`] picks (discrete > integrated >
/// virtual; the selector then names it by index), or `cpu` when the machine has none — no
/// Vulkan loader, no device, or only CPU devices such as lavapipe (logged). With `auto` an
/// explicit `device` must name a GPU.
///
/// [`select_gpu`]: crate::vulkan::select_gpu
pub fn resolve_backend(
    kind: BackendKind,
    device: &crate::vulkan::DeviceSelector,
) -> Result<(BackendKind, crate::vulkan::DeviceSelector), TrainError> {
    use crate::vulkan::DeviceSelector;
    if kind != BackendKind::Auto {
        return Ok((kind, device.clone()));
    }
    let list = match crate::vulkan::devices() {
        Ok(list) => list,
        Err(e) if *device == DeviceSelector::Auto => {
            tracing::info!("backend auto: {e}; training on the CPU");
            return Ok((BackendKind::Cpu, DeviceSelector::Auto));
        }
        Err(e) => return Err(e.into()),
    };
    match crate::vulkan::select_gpu(&list, device)? {
        Some(i) => {
            let d = list.iter().find(|d| d.index == i).map(|d| d.to_string()).unwrap_or_default();
            tracing::info!("backend auto: training on the Vulkan device {d}");
            Ok((BackendKind::Vulkan, DeviceSelector::Index(i)))
        }
        None => {
            let seen: Vec<String> = list.iter().map(|d| format!("{}: {}", d.name, d.kind)).collect();
            let seen = if seen.is_empty() { "none".to_string() } else { seen.join(", ") };
            tracing::info!("backend auto: no GPU among the Vulkan devices ({seen}); training on the CPU");
            Ok((BackendKind::Cpu, DeviceSelector::Auto))
        }
    }
}

impl FromStr for BackendKind {
    type Err = TrainError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| TrainError::UnknownBackend { found: s.to_string(), expected: "cpu, vulkan, auto" })
    }
}

/// What one step did.
#[derive(Clone, Debug, PartialEq)]
pub struct StepInfo {
    /// 1-based step number.
    pub step: u64,
    /// Index into [`Dataset::views`] of the view trained on.
    pub view: usize,
    pub loss: f32,
    pub sh_degree: u32,
    /// Gaussians after the step.
    pub gaussians: usize,
    /// Set when the step densified.
    pub densified: Option<DensifyCounts>,
    pub opacity_reset: bool,
}

/// Counts of one densification, or totals over a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DensifyCounts {
    pub rounds: u64,
    pub cloned: u64,
    pub split: u64,
    pub pruned: u64,
    /// Candidates dropped because of the Gaussian budget.
    pub over_budget: u64,
    pub opacity_resets: u64,
}

impl DensifyCounts {
    fn add(&mut self, o: &DensifyCounts) {
        self.rounds += o.rounds;
        self.cloned += o.cloned;
        self.split += o.split;
        self.pruned += o.pruned;
        self.over_budget += o.over_budget;
        self.opacity_resets += o.opacity_resets;
    }
}

/// Image quality of one held-out view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewQuality {
    pub view: String,
    pub psnr: f32,
    pub ssim: f32,
}

/// Seed streams (the initial points use stream 1, see [`init`]).
const ORDER_STREAM: u64 = 2;
const SPLIT_STREAM: u64 = 3;

/// The training loop over one dataset with one backend.
#[derive(Debug)]
pub struct Trainer<B: Backend> {
    dataset: Dataset,
    config: TrainConfig,
    backend: B,
    cameras: Vec<SplatCamera>,
    train_views: Vec<usize>,
    held_out: Vec<usize>,
    cache: ImageCache,
    order_rng: ChaCha8Rng,
    split_rng: ChaCha8Rng,
    queue: Vec<usize>,
    step: u64,
    extent: f64,
    schedule: PositionLrSchedule,
    totals: DensifyCounts,
    /// Losses of the last epoch (one per training view).
    recent: VecDeque<f32>,
    peak_backend_bytes: u64,
    /// Per view: the union of its head masks when `head_weight != 1` and it has masks.
    head_masks: Vec<Option<std::sync::Arc<weights::HeadMask>>>,
}

impl<B: Backend> Trainer<B> {
    /// A trainer over `dataset` starting from the model `backend` holds (see
    /// [`initial_gaussians`]). Checks the configuration, the cameras and the budget.
    pub fn new(dataset: Dataset, config: TrainConfig, backend: B) -> Result<Self, TrainError> {
        config.validate()?;
        let cameras = dataset
            .views
            .iter()
            .map(|v| {
                SplatCamera::from_view(v).map_err(|err| TrainError::Camera { view: v.name.clone(), err })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let (held_out, train_views): (Vec<usize>, Vec<usize>) =
            (0..dataset.views.len()).partition(|&i| dataset.is_held_out(i));
        if train_views.is_empty() {
            return Err(TrainError::NoTrainingViews {
                root: dataset.root.clone(),
                total: dataset.views.len(),
            });
        }
        if let Some(max) = config.max_gaussians {
            if backend.len() > max {
                return Err(TrainError::OverBudget { n: backend.len(), max });
            }
        }
        let extent = match config.scene_extent {
            Some(e) => e,
            None => {
                let centres: Vec<[f64; 3]> =
                    train_views.iter().map(|&i| cameras[i].centre().map(|c| c as f64)).collect();
                let e = scene_extent(&centres);
                if e > 0.0 {
                    e
                } else {
                    let g = backend.gaussians().map_err(|err| TrainError::Backend { step: 0, err })?;
                    points_half_diagonal(&g).max(1e-3)
                }
            }
        };
        let schedule = PositionLrSchedule {
            lr_init: config.lr.position as f64 * extent,
            lr_final: config.position_lr_final as f64 * extent,
            max_steps: config.position_lr_steps,
            delay_steps: 0,
            delay_mult: 0.01,
        };
        let mut order_rng = ChaCha8Rng::seed_from_u64(config.seed);
        order_rng.set_stream(ORDER_STREAM);
        let mut split_rng = ChaCha8Rng::seed_from_u64(config.seed);
        split_rng.set_stream(SPLIT_STREAM);
        let cache = ImageCache::new(dataset.views.len(), config.image_cache_bytes);
        let peak_backend_bytes = backend.memory_bytes();
        let head_masks = head_masks(&dataset, &cameras, &train_views, &config)?;
        Ok(Self {
            dataset,
            config,
            backend,
            cameras,
            train_views,
            held_out,
            cache,
            order_rng,
            split_rng,
            queue: Vec::new(),
            step: 0,
            extent,
            schedule,
            totals: DensifyCounts::default(),
            recent: VecDeque::new(),
            peak_backend_bytes,
            head_masks,
        })
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// Mutable access to the backend (e.g. to edit the model between steps).
    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// Training views whose loss is head-weighted (they have masks and `head_weight != 1`).
    pub fn head_weighted_views(&self) -> usize {
        self.head_masks.iter().flatten().count()
    }

    /// Pixels whose loss is head-weighted, summed over the training views.
    pub fn head_weighted_pixels(&self) -> u64 {
        self.head_masks.iter().flatten().map(|m| m.count()).sum()
    }

    /// Steps done so far.
    pub fn steps_done(&self) -> u64 {
        self.step
    }

    /// Scene extent used for the position learning rate and densification, metres.
    pub fn scene_extent(&self) -> f64 {
        self.extent
    }

    /// Indices into the dataset's views used for training, and held out.
    pub fn train_views(&self) -> &[usize] {
        &self.train_views
    }

    pub fn held_out_views(&self) -> &[usize] {
        &self.held_out
    }

    /// Densification totals so far.
    pub fn densify_totals(&self) -> DensifyCounts {
        self.totals
    }

    /// Mean loss over the last epoch's steps (`NaN` before the first step).
    pub fn recent_loss(&self) -> f32 {
        if self.recent.is_empty() {
            return f32::NAN;
        }
        (self.recent.iter().map(|&l| l as f64).sum::<f64>() / self.recent.len() as f64) as f32
    }

    /// Largest [`Backend::memory_bytes`] seen after a step.
    pub fn peak_backend_bytes(&self) -> u64 {
        self.peak_backend_bytes
    }

    pub fn image_cache(&self) -> &ImageCache {
        &self.cache
    }

    fn next_view(&mut self) -> usize {
        if self.queue.is_empty() {
            self.queue = self.train_views.clone();
            self.queue.shuffle(&mut self.order_rng);
            self.queue.reverse();
        }
        // Non-empty: `train_views` is checked non-empty in `new`.
        self.queue.pop().unwrap_or(self.train_views[0])
    }

    fn target(&mut self, view: usize) -> Result<Vec<f32>, TrainError> {
        let img = self.cache.get(&self.dataset, view)?;
        Ok(images::to_f32(&img))
    }

    /// Runs one training step.
    pub fn step(&mut self) -> Result<StepInfo, TrainError> {
        self.step += 1;
        let step = self.step;
        let at = |err| TrainError::Backend { step, err };
        let sh_degree = self.config.sh_degree_at(step);
        let mut lr = self.config.lr;
        lr.position = self.schedule.lr(step);
        let view = self.next_view();
        let target = self.target(view)?;
        let cam = self.cameras[view];
        let opts = RenderOptions { sh_degree, ..self.config.render };
        let weights = self.head_masks[view]
            .as_ref()
            .map(|m| weights::PixelWeights { mask: m.clone(), weight: self.config.head_weight });
        self.backend.set_pixel_weights(weights);
        let d = self.config.densify;
        let densifying = step < d.until_step;
        let densify_now = densifying && step > d.from_step && step.is_multiple_of(d.interval);
        // A reset needs a densification round after it, before densification ends (config docs).
        let reset_now =
            densifying && step.is_multiple_of(d.opacity_reset_interval) && step + d.interval < d.until_step;
        // At densification steps the model is densified in place of the optimiser step (the
        // reference's optimiser has no gradients for the new tensors then).
        let loss = self
            .backend
            .train_step(&cam, &opts, &target, self.config.lambda_dssim, (!densify_now).then_some(&lr))
            .map_err(|err| match err {
                BackendError::Loss(err) => TrainError::Loss { step, err },
                err => at(err),
            })?;
        if !loss.is_finite() {
            return Err(TrainError::Diverged {
                step,
                what: format!("the loss is {} (view {})", loss, self.dataset.views[view].name),
            });
        }
        if step.is_multiple_of(d.interval) {
            self.check_parameters()?;
        }
        let mut densified = None;
        if densify_now {
            let counts = {
                let g = self.backend.gaussians().map_err(at)?;
                let stats = self.backend.stats().map_err(at)?;
                let outcome = densify_and_prune(
                    &g,
                    &stats,
                    &d,
                    self.extent as f32,
                    step > d.opacity_reset_interval,
                    self.config.max_gaussians,
                    &mut self.split_rng,
                )
                .map_err(|err| at(BackendError::Model(err)))?;
                let c = DensifyCounts {
                    rounds: 1,
                    cloned: outcome.cloned as u64,
                    split: outcome.split as u64,
                    pruned: outcome.pruned as u64,
                    over_budget: outcome.over_budget as u64,
                    opacity_resets: 0,
                };
                drop((g, stats));
                self.backend.replace(outcome.model, &outcome.sources).map_err(at)?;
                c
            };
            self.totals.add(&counts);
            densified = Some(counts);
        }
        if reset_now {
            self.backend.reset_opacity(d.opacity_reset_value).map_err(at)?;
            self.totals.opacity_resets += 1;
        }
        self.recent.push_back(loss);
        if self.recent.len() > self.train_views.len() {
            self.recent.pop_front();
        }
        self.peak_backend_bytes = self.peak_backend_bytes.max(self.backend.memory_bytes());
        Ok(StepInfo {
            step,
            view,
            loss,
            sh_degree,
            gaussians: self.backend.len(),
            densified,
            opacity_reset: reset_now,
        })
    }

    /// Runs steps until [`TrainConfig::steps`] are done, calling `on_step` after each.
    pub fn run(&mut self, mut on_step: impl FnMut(&StepInfo)) -> Result<(), TrainError> {
        while self.step < self.config.steps {
            let info = self.step()?;
            on_step(&info);
        }
        Ok(())
    }

    /// Fails with [`TrainError::Diverged`] if any parameter is not finite.
    pub fn check_parameters(&self) -> Result<(), TrainError> {
        let g = self.backend.gaussians().map_err(|err| TrainError::Backend { step: self.step, err })?;
        match first_non_finite(&g) {
            None => Ok(()),
            Some((buffer, i, v)) => Err(TrainError::Diverged {
                step: self.step,
                what: format!("parameter `{buffer}` of Gaussian {i} is {v}"),
            }),
        }
    }

    /// Renders view `view` (index into the dataset's views) at the current SH degree, clamped
    /// to 0..1 as the reference evaluates.
    pub fn render_view(&mut self, view: usize) -> Result<Vec<f32>, TrainError> {
        let opts = RenderOptions { sh_degree: self.config.sh_degree_at(self.step), ..self.config.render };
        let cam = self.cameras[view];
        let img =
            self.backend.render(&cam, &opts).map_err(|err| TrainError::Backend { step: self.step, err })?;
        Ok(img.iter().map(|v| v.clamp(0.0, 1.0)).collect())
    }

    /// PSNR and SSIM of every held-out view, with the rendered images.
    pub fn evaluate(&mut self) -> Result<Vec<(ViewQuality, Vec<f32>)>, TrainError> {
        let mut out = Vec::with_capacity(self.held_out.len());
        for v in self.held_out.clone() {
            let img = self.render_view(v)?;
            let target = self.target(v)?;
            let cam = self.cameras[v];
            let step = self.step;
            let le = |err| TrainError::Loss { step, err };
            let psnr = loss::psnr(&img, &target, cam.width, cam.height).map_err(le)?;
            let ssim = loss::ssim(&img, &target, cam.width, cam.height).map_err(le)?;
            out.push((ViewQuality { view: self.dataset.views[v].name.clone(), psnr, ssim }, img));
        }
        Ok(out)
    }
}

/// The first parameter that is not finite: `(buffer, Gaussian, value)`.
pub fn first_non_finite(g: &Gaussians) -> Option<(&'static str, usize, f32)> {
    let bufs: [(&'static str, &[f32], usize); 5] = [
        ("positions", &g.positions, 3),
        ("log_scales", &g.log_scales, 3),
        ("rotations", &g.rotations, 4),
        ("opacity_logits", &g.opacity_logits, 1),
        ("sh", &g.sh, SH_STRIDE),
    ];
    bufs.iter()
        .find_map(|(name, v, per)| v.iter().position(|x| !x.is_finite()).map(|k| (*name, k / per, v[k])))
}

/// Half the diagonal of the bounding box of the model's centres (0 when empty).
fn points_half_diagonal(g: &Gaussians) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in g.positions.chunks_exact(3) {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a] as f64);
            hi[a] = hi[a].max(p[a] as f64);
        }
    }
    if g.is_empty() {
        return 0.0;
    }
    0.5 * (0..3).map(|a| (hi[a] - lo[a]).powi(2)).sum::<f64>().sqrt()
}

/// Wall-clock seconds of the phases of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Opening the dataset and building the initial model.
    pub init_s: f64,
    pub train_s: f64,
    /// Rendering and scoring the held-out views.
    pub eval_s: f64,
    pub total_s: f64,
}

/// The schedule a run used (after compression, see [`config`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScheduleReport {
    pub densify_from: u64,
    pub densify_until: u64,
    pub densify_interval: u64,
    pub opacity_reset_interval: u64,
    pub sh_degree_interval: u64,
    pub position_lr_steps: u64,
}

/// Image cache use over a run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CacheReport {
    pub budget_bytes: u64,
    pub peak_bytes: u64,
    pub hits: u64,
    pub misses: u64,
}

/// The resolution a model was trained at (`metrics.json`'s `resolution`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResolutionReport {
    /// The rule in words: `full resolution`, `downscaled 4x`, `at most 1600 px`.
    pub rule: String,
    pub downscale: f64,
    pub max_resolution: Option<u32>,
    /// The first view's image at the camera's own and at the working resolution, `[w, h]`.
    pub native: [u32; 2],
    pub working: [u32; 2],
    /// Working / native width of the first view: the factor its camera was scaled by.
    pub scale: f64,
}

impl Default for ResolutionReport {
    fn default() -> Self {
        let full = wheat3dgs_core::geometry::Resolution::FULL;
        ResolutionReport {
            rule: full.to_string(),
            downscale: full.downscale,
            max_resolution: None,
            native: [0, 0],
            working: [0, 0],
            scale: 1.0,
        }
    }
}

impl ResolutionReport {
    /// The resolution `ds` is worked at.
    pub fn of(ds: &Dataset) -> ResolutionReport {
        let r = ds.resolution();
        let (native, working) = match ds.views.first() {
            Some(v) => {
                let n = ds.native_intrinsics(&v.name).unwrap_or(v.intrinsics);
                ([n.width, n.height], [v.intrinsics.width, v.intrinsics.height])
            }
            None => ([0, 0], [0, 0]),
        };
        let scale = if native[0] > 0 { f64::from(working[0]) / f64::from(native[0]) } else { 1.0 };
        ResolutionReport {
            rule: r.to_string(),
            downscale: r.downscale,
            max_resolution: r.max_side,
            native,
            working,
            scale,
        }
    }
}

/// Contents of `metrics.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainMetrics {
    /// The backend that trained the model (`auto` resolved; `cpu` after a fallback).
    pub backend: String,
    /// The Vulkan device trained on (`null` for the CPU backend).
    pub device: Option<String>,
    /// Its driver ([`DeviceInfo::driver`](crate::vulkan::DeviceInfo::driver); `null` for the
    /// CPU backend).
    #[serde(default)]
    pub driver: Option<String>,
    /// Set when the run began on a Vulkan device that was lost: the model is a CPU run's from
    /// the start ([`train_dataset_or_cpu`]); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gpu_fallback: Option<GpuFallback>,
    pub seed: u64,
    pub steps: u64,
    /// Mean PSNR (dB) and SSIM over the held-out views (`null` when there are none).
    pub psnr: Option<f32>,
    pub ssim: Option<f32>,
    pub held_out: Vec<ViewQuality>,
    /// The rule that chose the held-out views (`EvalSplit`'s text).
    #[serde(default)]
    pub eval_split: String,
    /// The resolution trained at (renders and PSNR are at it; full when absent).
    #[serde(default)]
    pub resolution: ResolutionReport,
    pub train_views: usize,
    pub gaussians: usize,
    pub initial_gaussians: usize,
    pub init: String,
    pub max_gaussians: Option<usize>,
    /// Mean loss over the last epoch (the last `train_views` steps).
    pub final_loss: f32,
    pub time_s: Timings,
    pub steps_per_s: f64,
    /// Peak resident memory of the process (`VmHWM`), bytes; `null` off Linux.
    pub peak_rss_bytes: Option<u64>,
    /// Peak training state held by the backend, bytes.
    pub peak_backend_bytes: u64,
    pub densify: DensifyCounts,
    pub scene_extent: f64,
    pub schedule: ScheduleReport,
    pub image_cache: CacheReport,
}

/// A Vulkan device lost during training, after which the run was made again on the CPU
/// (`gpu_fallback` of `metrics.json` and of the plot summary).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GpuFallback {
    /// The device that was lost.
    pub device: String,
    /// The step it was lost at (0: before the first step).
    pub step: u64,
    /// The error, one line.
    pub error: String,
}

/// Trains on the dataset at `dataset_dir` and writes `gaussians.ply`, `metrics.json` and
/// `renders/<view>.png` (held-out views) into `out_dir`. `on_step` sees every step (e.g. a
/// [`TrainProgress`]). The Vulkan backend runs on the device [`DeviceSelector::Auto`] picks;
/// see [`train_on`].
///
/// [`DeviceSelector::Auto`]: crate::vulkan::DeviceSelector::Auto
pub fn train(
    dataset_dir: &Path,
    out_dir: &Path,
    config: &TrainConfig,
    backend: BackendKind,
    on_step: impl FnMut(&StepInfo),
) -> Result<TrainMetrics, TrainError> {
    let auto = crate::vulkan::DeviceSelector::Auto;
    train_on(dataset_dir, out_dir, config, backend, &auto, on_step)
}

/// [`train`] with the Vulkan device chosen by `device` (`auto` resolved by
/// [`resolve_backend`]). When the Vulkan backend is asked for but the machine has no Vulkan
/// loader or no usable device (and `device` is `auto`), the run falls back to the CPU backend
/// with a warning; a `device` that matches nothing is an error, and so is a device lost
/// mid-training ([`TrainError::DeviceLost`]; [`train_dataset_or_cpu`] goes on on the CPU).
pub fn train_on(
    dataset_dir: &Path,
    out_dir: &Path,
    config: &TrainConfig,
    backend: BackendKind,
    device: &crate::vulkan::DeviceSelector,
    on_step: impl FnMut(&StepInfo),
) -> Result<TrainMetrics, TrainError> {
    config.validate()?;
    let ds = Dataset::open(dataset_dir)?;
    train_dataset(ds, out_dir, config, backend, device, on_step)
}

/// [`train_on`] on an opened dataset (whose masks may come from elsewhere,
/// [`Dataset::with_masks_at`]).
pub fn train_dataset(
    ds: Dataset,
    out_dir: &Path,
    config: &TrainConfig,
    backend: BackendKind,
    device: &crate::vulkan::DeviceSelector,
    on_step: impl FnMut(&StepInfo),
) -> Result<TrainMetrics, TrainError> {
    use crate::vulkan::{DeviceSelector, VulkanError};
    let start = Instant::now();
    config.validate()?;
    let (backend, device) = resolve_backend(backend, device)?;
    let device = &device;
    let init = initial_gaussians(&ds, config)?;
    let source = init.source;
    let cpu = |ds: Dataset, g: Gaussians, on_step| {
        let b = CpuBackend::new(g, config.adam).map_err(|err| TrainError::Backend { step: 0, err })?;
        let trainer = Trainer::new(ds, config.clone(), b)?;
        train_and_write(trainer, source, out_dir, start, None, on_step)
    };
    match backend {
        BackendKind::Cpu | BackendKind::Auto => cpu(ds, init.gaussians, on_step),
        BackendKind::Vulkan => match crate::vulkan::VulkanContext::new(device) {
            Ok(ctx) => {
                let info = ctx.info().clone();
                let run = || {
                    let b = VulkanBackend::new(&ctx, init.gaussians, config.adam)
                        .map_err(|err| TrainError::Backend { step: 0, err })?;
                    let trainer = Trainer::new(ds, config.clone(), b)?;
                    train_and_write(trainer, source, out_dir, start, Some(&info), on_step)
                };
                run().map_err(|e| match e.lost_device() {
                    Some((step, detail)) => {
                        TrainError::DeviceLost { device: info.name.clone(), step, detail }
                    }
                    None => e,
                })
            }
            Err(
                e @ (VulkanError::Loader(_) | VulkanError::NoDevice | VulkanError::NoSuitableDevice { .. }),
            ) if *device == DeviceSelector::Auto => {
                tracing::warn!("{e}; training with the CPU backend instead");
                cpu(ds, init.gaussians, on_step)
            }
            Err(e) => Err(e.into()),
        },
    }
}

/// [`train_dataset`], and when its Vulkan device is lost mid-training
/// ([`TrainError::DeviceLost`]) the whole run again from the start on the CPU backend, logged
/// as an error and recorded in `metrics.json` (`backend` `cpu`, [`TrainMetrics::gpu_fallback`]).
/// The CPU backend is deterministic, so the model is the one a CPU run gives. Any other error
/// stays an error. What `wheatd process` and the daemon train a plot with.
pub fn train_dataset_or_cpu(
    ds: Dataset,
    out_dir: &Path,
    config: &TrainConfig,
    backend: BackendKind,
    device: &crate::vulkan::DeviceSelector,
    mut on_step: impl FnMut(&StepInfo),
) -> Result<TrainMetrics, TrainError> {
    match train_dataset(ds.clone(), out_dir, config, backend, device, &mut on_step) {
        Err(TrainError::DeviceLost { device, step, detail }) => {
            tracing::error!(
                "training step {step} on Vulkan device {device:?}: {detail}; training again from the start on the CPU backend"
            );
            let auto = crate::vulkan::DeviceSelector::Auto;
            let mut m = train_dataset(ds, out_dir, config, BackendKind::Cpu, &auto, &mut on_step)?;
            m.gpu_fallback = Some(GpuFallback { device, step, error: detail });
            write_json(out_dir.join("metrics.json"), &m)?;
            Ok(m)
        }
        r => r,
    }
}

/// The head masks of the training views when `head_weight != 1`: `masks/weight/<view>.json`
/// where present and `config.weight_masks`, else `masks/<view>.json`; views without either
/// train unweighted. A mask file of another size than its view is an error.
fn head_masks(
    ds: &Dataset,
    cameras: &[SplatCamera],
    train_views: &[usize],
    config: &TrainConfig,
) -> Result<Vec<Option<std::sync::Arc<weights::HeadMask>>>, TrainError> {
    let mut out = vec![None; ds.views.len()];
    if config.head_weight == 1.0 {
        return Ok(out);
    }
    for &i in train_views {
        let view = &ds.views[i].name;
        let weight = if config.weight_masks { ds.weight_masks(view)? } else { None };
        let Some(vm) = (match weight {
            Some(w) => Some(w),
            None => ds.masks(view)?,
        }) else {
            continue;
        };
        let (w, h) = (cameras[i].width, cameras[i].height);
        let m = weights::HeadMask::from_view_masks(&vm, w, h).ok_or_else(|| TrainError::HeadMasks {
            view: view.clone(),
            message: format!("masks are {}x{}, the image is {w}x{h}", vm.width, vm.height),
        })?;
        out[i] = Some(std::sync::Arc::new(m));
    }
    Ok(out)
}

/// Runs `trainer` to the end and writes the result folder (see [`train`]); `device` is the
/// Vulkan device for `metrics.json` (name and driver).
pub fn train_and_write<B: Backend>(
    mut trainer: Trainer<B>,
    source: InitSource,
    out_dir: &Path,
    start: Instant,
    device: Option<&crate::vulkan::DeviceInfo>,
    on_step: impl FnMut(&StepInfo),
) -> Result<TrainMetrics, TrainError> {
    let initial = trainer.backend().len();
    let init_s = start.elapsed().as_secs_f64();
    let t = Instant::now();
    trainer.run(on_step)?;
    let train_s = t.elapsed().as_secs_f64();
    trainer.check_parameters()?;
    let t = Instant::now();
    let evals = trainer.evaluate()?;
    let eval_s = t.elapsed().as_secs_f64();
    for (q, img) in &evals {
        let v = trainer.dataset().view(&q.view).map(|v| v.intrinsics);
        let (w, h) = v.map_or((0, 0), |k| (k.width, k.height));
        write_png(&out_dir.join("renders").join(format!("{}.png", q.view)), img, w, h)?;
    }
    let model = trainer
        .backend()
        .gaussians()
        .map_err(|err| TrainError::Backend { step: trainer.steps_done(), err })?;
    save_ply(out_dir.join("gaussians.ply"), &model, None)?;
    let n = model.len();
    drop(model);
    let mean = |f: fn(&ViewQuality) -> f32| {
        (!evals.is_empty())
            .then(|| (evals.iter().map(|(q, _)| f(q) as f64).sum::<f64>() / evals.len() as f64) as f32)
    };
    let c = trainer.config();
    let d = c.densify;
    let cache = trainer.image_cache();
    let metrics = TrainMetrics {
        backend: trainer.backend().name().to_string(),
        device: device.map(|d| d.name.clone()),
        driver: device.map(|d| d.driver.clone()),
        gpu_fallback: None,
        seed: c.seed,
        steps: trainer.steps_done(),
        psnr: mean(|q| q.psnr),
        ssim: mean(|q| q.ssim),
        held_out: evals.iter().map(|(q, _)| q.clone()).collect(),
        eval_split: trainer.dataset().eval_split().to_string(),
        resolution: ResolutionReport::of(trainer.dataset()),
        train_views: trainer.train_views().len(),
        gaussians: n,
        initial_gaussians: initial,
        init: source.name().to_string(),
        max_gaussians: c.max_gaussians,
        final_loss: trainer.recent_loss(),
        time_s: Timings { init_s, train_s, eval_s, total_s: start.elapsed().as_secs_f64() },
        steps_per_s: if train_s > 0.0 { trainer.steps_done() as f64 / train_s } else { 0.0 },
        peak_rss_bytes: memory::peak_rss_bytes(),
        peak_backend_bytes: trainer.peak_backend_bytes(),
        densify: trainer.densify_totals(),
        scene_extent: trainer.scene_extent(),
        schedule: ScheduleReport {
            densify_from: d.from_step,
            densify_until: d.until_step,
            densify_interval: d.interval,
            opacity_reset_interval: d.opacity_reset_interval,
            sh_degree_interval: c.sh_degree_interval,
            position_lr_steps: c.position_lr_steps,
        },
        image_cache: CacheReport {
            budget_bytes: cache.budget_bytes(),
            peak_bytes: cache.peak_bytes,
            hits: cache.hits,
            misses: cache.misses,
        },
    };
    write_json(out_dir.join("metrics.json"), &metrics)?;
    Ok(metrics)
}

/// Writes an RGB `f32` image (0..1) as an 8-bit PNG, atomically.
fn write_png(path: &Path, img: &[f32], width: u32, height: u32) -> Result<(), TrainError> {
    let bytes: Vec<u8> = img.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &bytes,
        width,
        height,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|err| StoreError::Image { path: path.to_path_buf(), err })?;
    write_atomic(path, &png)?;
    Ok(())
}

#[cfg(test)]
mod tests;
