//! [`VulkanBackend`]: the trainer's [`Backend`] on a Vulkan device
//! ([`crate::vulkan::VulkanRenderer`]). The whole training step runs on the device in
//! one submission after a 4-byte readback (forward, fused L1 + D-SSIM loss and gradient,
//! backward, densification statistics, Adam); per step the host uploads the target image and
//! reads back 16 bytes (intersection count and loss). The model, the statistics and the
//! optimiser moments come back only at densification, opacity-reset and check intervals.

use std::borrow::Cow;

use crate::adam::{AdamConfig, LearningRates};
use crate::camera::SplatCamera;
use crate::model::{Gaussians, ModelError};
use crate::render::RenderOptions;
use crate::vulkan::{DeviceInfo, DeviceSelector, VulkanContext, VulkanError, VulkanRenderer};

use super::backend::{check_weights, Backend, BackendError, DensifyStats};
use super::weights::PixelWeights;

impl From<VulkanError> for BackendError {
    fn from(e: VulkanError) -> Self {
        match e {
            VulkanError::Render(r) => BackendError::Render(r),
            VulkanError::Model(m) => BackendError::Model(m),
            VulkanError::Loss(l) => BackendError::Loss(l),
            VulkanError::NoForwardPass => BackendError::Order("backward before render"),
            lost @ VulkanError::DeviceLost { .. } => BackendError::DeviceLost(lost.to_string()),
            other => BackendError::Device(other.to_string()),
        }
    }
}

/// The Vulkan backend.
#[derive(Debug)]
pub struct VulkanBackend {
    r: VulkanRenderer,
    adam: AdamConfig,
    /// The last image [`Backend::render`] read back (evaluation).
    image: Vec<f32>,
    /// Gradients of a backward pass are on the device and not yet used by a step.
    has_grads: bool,
    /// Head weighting of the next steps.
    weights: Option<PixelWeights>,
}

impl VulkanBackend {
    /// Uploads `model` to the device of `ctx` (pipelines are created once per backend).
    pub fn new(ctx: &VulkanContext, model: Gaussians, adam: AdamConfig) -> Result<Self, BackendError> {
        model.validate()?;
        Ok(Self {
            r: VulkanRenderer::new(ctx, &model)?,
            adam,
            image: Vec::new(),
            has_grads: false,
            weights: None,
        })
    }

    /// Opens the device `sel` chooses and uploads `model`.
    pub fn open(sel: &DeviceSelector, model: Gaussians, adam: AdamConfig) -> Result<Self, VulkanError> {
        let ctx = VulkanContext::new(sel)?;
        model.validate()?;
        Ok(Self {
            r: VulkanRenderer::new(&ctx, &model)?,
            adam,
            image: Vec::new(),
            has_grads: false,
            weights: None,
        })
    }

    /// The device trained on.
    pub fn device(&self) -> &DeviceInfo {
        self.r.context().info()
    }

    /// The renderer (device state, per-stage timings).
    pub fn renderer(&self) -> &VulkanRenderer {
        &self.r
    }

    pub fn renderer_mut(&mut self) -> &mut VulkanRenderer {
        &mut self.r
    }

    /// Peak device memory allocated by this backend's context so far, bytes.
    pub fn peak_device_bytes(&self) -> u64 {
        self.r.context().peak_allocated_bytes()
    }
}

impl Backend for VulkanBackend {
    fn name(&self) -> &'static str {
        "vulkan"
    }

    fn len(&self) -> usize {
        self.r.len()
    }

    fn render(&mut self, cam: &SplatCamera, opts: &RenderOptions) -> Result<&[f32], BackendError> {
        self.has_grads = false;
        self.r.render(cam, opts)?;
        self.image = self.r.image()?;
        Ok(&self.image)
    }

    fn backward(&mut self, v_image: &[f32]) -> Result<(), BackendError> {
        self.r.backward(v_image)?;
        self.has_grads = true;
        Ok(())
    }

    fn step(&mut self, lr: &LearningRates) -> Result<(), BackendError> {
        if !self.has_grads {
            return Err(BackendError::Order("step without gradients"));
        }
        self.r.adam_step(&self.adam, lr)?;
        self.has_grads = false;
        Ok(())
    }

    fn train_step(
        &mut self,
        cam: &SplatCamera,
        opts: &RenderOptions,
        target: &[f32],
        lambda_dssim: f32,
        lr: Option<&LearningRates>,
    ) -> Result<f32, BackendError> {
        let adam = self.adam;
        if let Some(w) = &self.weights {
            check_weights(w, cam)?;
        }
        let head = self.weights.as_ref().map(|w| (w.mask.bits.as_slice(), w.weight));
        let s = self.r.fused_step(cam, opts, target, lambda_dssim, lr.map(|lr| (&adam, lr)), head)?;
        self.has_grads = lr.is_none();
        Ok(s.loss)
    }

    fn set_pixel_weights(&mut self, weights: Option<PixelWeights>) {
        self.weights = weights;
    }

    fn pixel_weights(&self) -> Option<&PixelWeights> {
        self.weights.as_ref()
    }

    fn gaussians(&self) -> Result<Cow<'_, Gaussians>, BackendError> {
        Ok(Cow::Owned(self.r.model()?))
    }

    fn stats(&self) -> Result<Cow<'_, DensifyStats>, BackendError> {
        Ok(Cow::Owned(self.r.densify_stats()?))
    }

    fn replace(&mut self, model: Gaussians, sources: &[Option<u32>]) -> Result<(), BackendError> {
        model.validate()?;
        if sources.len() != model.len() {
            return Err(BackendError::Model(ModelError::BufferLength {
                buffer: "sources",
                expected: model.len(),
                found: sources.len(),
                n: model.len(),
                per: 1,
            }));
        }
        if sources.iter().flatten().any(|&s| s as usize >= self.r.len()) {
            return Err(BackendError::Order("replace: a source index is past the old model"));
        }
        self.r.replace_model(&model, sources)?;
        self.has_grads = false;
        Ok(())
    }

    fn reset_opacity(&mut self, max_opacity: f32) -> Result<(), BackendError> {
        self.r.reset_opacity(max_opacity)?;
        Ok(())
    }

    fn memory_bytes(&self) -> u64 {
        self.r.device_bytes()
    }
}
