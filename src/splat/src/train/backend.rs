//! The compute backend the trainer drives, and its CPU implementation.
//!
//! A [`Backend`] owns the device-resident training state: the model, its Adam moments, the
//! last forward pass and its gradients, and the densification statistics. The trainer (host
//! side) only ever moves images (rendered image down, image gradient up), learning rates and,
//! at densification steps, the model and statistics. A GPU backend implements the same trait;
//! [`CpuBackend`] is the reference, running [`crate::render`] and
//! [`crate::adam`] on the host.

use super::weights::PixelWeights;
use std::borrow::Cow;

use crate::adam::{AdamConfig, GaussianAdam, LearningRates, ParamGroup};
use crate::camera::SplatCamera;
use crate::model::{inverse_sigmoid, sigmoid, GaussianGrads, Gaussians, ModelError};
use crate::render::{backward, render, Render, RenderError, RenderOptions};

/// Error of a backend operation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BackendError {
    #[error("render: {0}")]
    Render(#[from] RenderError),
    #[error("model: {0}")]
    Model(#[from] ModelError),
    /// Operations called out of order (e.g. `backward` before any `render`).
    #[error("backend used out of order: {0}")]
    Order(&'static str),
    #[error("loss: {0}")]
    Loss(#[from] crate::loss::LossError),
    /// A failure of the Vulkan device or its kernels.
    #[error("vulkan: {0}")]
    Device(String),
    /// The Vulkan device was lost (`VK_ERROR_DEVICE_LOST`): the run cannot go on on it.
    #[error("vulkan: {0}")]
    DeviceLost(String),
}

/// Densification statistics accumulated by [`Backend::backward`] since the last
/// [`Backend::replace`] (the reference's `xyz_gradient_accum`, `denom` and `max_radii2D`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DensifyStats {
    /// Sum over the views where Gaussian `i` was visible of its view-space gradient norm
    /// ([`GaussianGrads::viewspace_grad_norms`], NDC units).
    pub grad_accum: Vec<f32>,
    /// Number of those views.
    pub denom: Vec<u32>,
    /// Largest 3-sigma screen radius (pixels) of Gaussian `i` over those views.
    pub max_radii: Vec<u32>,
}

impl DensifyStats {
    pub fn zeros(n: usize) -> Self {
        Self { grad_accum: vec![0.0; n], denom: vec![0; n], max_radii: vec![0; n] }
    }

    pub fn len(&self) -> usize {
        self.denom.len()
    }

    pub fn is_empty(&self) -> bool {
        self.denom.is_empty()
    }

    /// Mean gradient norm of Gaussian `i` (0 when never visible or not finite).
    pub fn mean_grad(&self, i: usize) -> f32 {
        if self.denom[i] == 0 {
            return 0.0;
        }
        let g = self.grad_accum[i] / self.denom[i] as f32;
        if g.is_finite() {
            g
        } else {
            0.0
        }
    }

    /// Adds one view: `norms` per Gaussian, `radii` the view's 3-sigma radii (0 = not visible).
    pub fn add_view(&mut self, norms: &[f32], radii: &[u32]) {
        for i in 0..self.len() {
            if radii[i] > 0 {
                self.grad_accum[i] += norms[i];
                self.denom[i] += 1;
                self.max_radii[i] = self.max_radii[i].max(radii[i]);
            }
        }
    }
}

/// Forward render, backward, optimiser step and model edits on backend-resident state.
///
/// Call order per training step: [`render`](Backend::render), then
/// [`backward`](Backend::backward) with dL/d(image), then [`step`](Backend::step) (or a model
/// edit, which discards the gradients). `render` alone (evaluation) is always allowed.
pub trait Backend {
    /// Short name, as `--backend` spells it.
    fn name(&self) -> &'static str;

    /// Number of Gaussians.
    fn len(&self) -> usize;

    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Renders the current model; returns the image (`[3 (y W + x) + c]`) and keeps what
    /// `backward` needs.
    fn render(&mut self, cam: &SplatCamera, opts: &RenderOptions) -> Result<&[f32], BackendError>;

    /// Gradients of the last render for dL/d(image) `v_image`; adds that view to the
    /// densification statistics.
    fn backward(&mut self, v_image: &[f32]) -> Result<(), BackendError>;

    /// One Adam update with the gradients of the last `backward`, at learning rates `lr`.
    fn step(&mut self, lr: &LearningRates) -> Result<(), BackendError>;

    /// One whole training step: render `cam`, the loss `(1 - λ) L1 + λ (1 - SSIM)` against
    /// `target` (`[3 (y W + x) + c]`) and its gradient, backward (adding the view to the
    /// statistics) and, with `lr = Some(..)`, one Adam update (`None`: a densification step,
    /// where the model is replaced instead). Returns the loss; when it is not finite nothing
    /// after the loss is done. The default runs [`render`](Backend::render), the CPU loss,
    /// [`backward`](Backend::backward) and [`step`](Backend::step); a device backend fuses
    /// them without moving images to the host.
    fn train_step(
        &mut self,
        cam: &SplatCamera,
        opts: &RenderOptions,
        target: &[f32],
        lambda_dssim: f32,
        lr: Option<&LearningRates>,
    ) -> Result<f32, BackendError> {
        let image = self.render(cam, opts)?;
        let mut out = crate::loss::loss_and_grad(image, target, cam.width, cam.height, lambda_dssim)?;
        if !out.loss.is_finite() {
            return Ok(out.loss);
        }
        if let Some(w) = self.pixel_weights() {
            check_weights(w, cam)?;
            super::weights::apply(&mut out.grad, w);
        }
        self.backward(&out.grad)?;
        if let Some(lr) = lr {
            self.step(lr)?;
        }
        Ok(out.loss)
    }

    /// Head weighting of the following [`train_step`](Backend::train_step)s (`None`: off): the
    /// loss gradient of masked pixels is multiplied by the weight ([`super::weights`]).
    fn set_pixel_weights(&mut self, weights: Option<PixelWeights>);

    /// The weighting set by [`set_pixel_weights`](Backend::set_pixel_weights).
    fn pixel_weights(&self) -> Option<&PixelWeights>;

    /// The current model (a download on a device backend).
    fn gaussians(&self) -> Result<Cow<'_, Gaussians>, BackendError>;

    /// The densification statistics since the last `replace`.
    fn stats(&self) -> Result<Cow<'_, DensifyStats>, BackendError>;

    /// Replaces the model after densification: new Gaussian `j` takes the optimiser moments of
    /// old Gaussian `sources[j]`, or zero moments for `None`. Statistics restart at zero.
    fn replace(&mut self, model: Gaussians, sources: &[Option<u32>]) -> Result<(), BackendError>;

    /// The reference's opacity reset: every opacity becomes `min(opacity, max_opacity)` and
    /// the opacity group's Adam moments are zeroed.
    fn reset_opacity(&mut self, max_opacity: f32) -> Result<(), BackendError>;

    /// Bytes of training state the backend holds now (model, optimiser, last pass).
    fn memory_bytes(&self) -> u64;
}

/// The CPU reference backend.
#[derive(Debug)]
pub struct CpuBackend {
    model: Gaussians,
    adam: GaussianAdam,
    stats: DensifyStats,
    last: Option<(SplatCamera, RenderOptions, Render)>,
    grads: Option<GaussianGrads>,
    weights: Option<PixelWeights>,
}

/// A weighting whose mask is not of the camera's size is a programming error of the caller,
/// reported instead of indexing out of bounds.
pub(crate) fn check_weights(w: &PixelWeights, cam: &SplatCamera) -> Result<(), BackendError> {
    if (w.mask.width, w.mask.height) == (cam.width, cam.height) {
        Ok(())
    } else {
        Err(BackendError::Order("head mask size differs from the camera's"))
    }
}

impl CpuBackend {
    /// Takes ownership of the initial model; fresh Adam state with `adam` hyper-parameters.
    pub fn new(model: Gaussians, adam: AdamConfig) -> Result<Self, BackendError> {
        model.validate()?;
        let n = model.len();
        Ok(Self {
            adam: GaussianAdam::new(n, adam, LearningRates::default()),
            stats: DensifyStats::zeros(n),
            model,
            last: None,
            grads: None,
            weights: None,
        })
    }

    /// Direct access to the model (tests, and callers that edit it in place).
    pub fn model_mut(&mut self) -> &mut Gaussians {
        &mut self.model
    }

    /// The optimiser state.
    pub fn adam(&self) -> &GaussianAdam {
        &self.adam
    }
}

fn vec_bytes<T>(v: &[T]) -> u64 {
    std::mem::size_of_val(v) as u64
}

impl Backend for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu"
    }

    fn len(&self) -> usize {
        self.model.len()
    }

    fn render(&mut self, cam: &SplatCamera, opts: &RenderOptions) -> Result<&[f32], BackendError> {
        self.grads = None;
        let r = render(&self.model, cam, opts)?;
        let (_, _, r) = self.last.insert((*cam, *opts, r));
        Ok(r.image())
    }

    fn backward(&mut self, v_image: &[f32]) -> Result<(), BackendError> {
        let (cam, opts, fwd) = self.last.as_ref().ok_or(BackendError::Order("backward before render"))?;
        let g = backward(&self.model, cam, opts, fwd, v_image)?;
        let norms = g.viewspace_grad_norms(cam.width, cam.height);
        self.stats.add_view(&norms, &fwd.projected.radii);
        self.grads = Some(g);
        Ok(())
    }

    fn step(&mut self, lr: &LearningRates) -> Result<(), BackendError> {
        let g = self.grads.take().ok_or(BackendError::Order("step without gradients"))?;
        self.adam.lr = *lr;
        self.adam.step(&mut self.model, &g)?;
        Ok(())
    }

    fn set_pixel_weights(&mut self, weights: Option<PixelWeights>) {
        self.weights = weights;
    }

    fn pixel_weights(&self) -> Option<&PixelWeights> {
        self.weights.as_ref()
    }

    fn gaussians(&self) -> Result<Cow<'_, Gaussians>, BackendError> {
        Ok(Cow::Borrowed(&self.model))
    }

    fn stats(&self) -> Result<Cow<'_, DensifyStats>, BackendError> {
        Ok(Cow::Borrowed(&self.stats))
    }

    fn replace(&mut self, model: Gaussians, sources: &[Option<u32>]) -> Result<(), BackendError> {
        model.validate()?;
        let n_old = self.model.len();
        if sources.len() != model.len() {
            return Err(BackendError::Model(ModelError::BufferLength {
                buffer: "sources",
                expected: model.len(),
                found: sources.len(),
                n: model.len(),
                per: 1,
            }));
        }
        if sources.iter().flatten().any(|&s| s as usize >= n_old) {
            return Err(BackendError::Order("replace: a source index is past the old model"));
        }
        self.adam.gather(sources);
        self.stats = DensifyStats::zeros(model.len());
        self.model = model;
        self.last = None;
        self.grads = None;
        Ok(())
    }

    fn reset_opacity(&mut self, max_opacity: f32) -> Result<(), BackendError> {
        let cap = inverse_sigmoid(max_opacity);
        for l in &mut self.model.opacity_logits {
            // min(sigmoid(l), max) through the logit; the reference recomputes
            // inverse_sigmoid(min(...)), which equals `cap` or leaves `l` as it is.
            if sigmoid(*l) > max_opacity {
                *l = cap;
            }
        }
        self.adam.reset_group(ParamGroup::OpacityLogits);
        self.last = None;
        Ok(())
    }

    fn memory_bytes(&self) -> u64 {
        let g = &self.model;
        let model = vec_bytes(&g.positions)
            + vec_bytes(&g.log_scales)
            + vec_bytes(&g.rotations)
            + vec_bytes(&g.opacity_logits)
            + vec_bytes(&g.sh);
        let s = &self.stats;
        let stats = vec_bytes(&s.grad_accum) + vec_bytes(&s.denom) + vec_bytes(&s.max_radii);
        let grads = self.grads.as_ref().map_or(0, |g| {
            vec_bytes(&g.positions)
                + vec_bytes(&g.log_scales)
                + vec_bytes(&g.rotations)
                + vec_bytes(&g.opacity_logits)
                + vec_bytes(&g.sh)
                + vec_bytes(&g.means2d)
        });
        let last = self.last.as_ref().map_or(0, |(_, _, r)| {
            let p = &r.projected;
            let i = &r.intersections;
            let ra = &r.raster;
            vec_bytes(&p.means2d)
                + vec_bytes(&p.conics)
                + vec_bytes(&p.depths)
                + vec_bytes(&p.radii)
                + vec_bytes(&p.extents)
                + vec_bytes(&p.colors)
                + vec_bytes(&p.opacities)
                + vec_bytes(&i.keys)
                + vec_bytes(&i.gaussian_ids)
                + vec_bytes(&i.tile_ranges)
                + vec_bytes(&i.tiles_touched)
                + vec_bytes(&ra.image)
                + vec_bytes(&ra.final_t)
                + vec_bytes(&ra.n_contrib)
        });
        // Adam: two moments per parameter float.
        2 * model + model + stats + grads + last
    }
}
