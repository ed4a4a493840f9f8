//! [`VulkanRenderer`]: the device-resident counterpart of [`crate::render`] for the
//! trainer. The model, every intermediate buffer, the gradients and the Adam moments stay on the
//! device between steps; a training step ([`VulkanRenderer::train_step`]) is two submissions
//! with one 4-byte readback between them (the intersection count, which sizes the sort) and a
//! 12-byte readback at the end (loss, L1, SSIM). Images, gradients and the model are read back
//! only when asked for.
//!
//! Buffers sized by the intersection count grow by 25 % headroom when a view needs more and
//! are kept; buffers sized by the image are rebuilt when the image size changes.

use super::context::{GpuBuffer, RunTimings, VulkanContext};
use super::kernels::{
    DeviceDensifyStats, DeviceGaussianGrads, DeviceGaussians, DeviceIntersections, DeviceProjected,
    DeviceProjectedGrads, DeviceRaster, Kernels, LossScratch, ISECT_GRAD_STRIDE,
};
use super::VulkanError;
use crate::adam::{AdamConfig, AdamState, GaussianAdam, LearningRates, ParamGroup};
use crate::camera::SplatCamera;
use crate::model::{GaussianGrads, Gaussians, SH_STRIDE};
use crate::render::{Render, RenderError, RenderOptions};
use crate::tiles::{Intersections, TileGrid};

/// Buffers whose size depends on the image.
#[derive(Debug)]
struct ImageBuffers {
    grid: TileGrid,
    raster: DeviceRaster,
    v_image: GpuBuffer,
    target: GpuBuffer,
    /// Head-mask bitset of the current step (`ceil(W H / 32)` words).
    head_mask: GpuBuffer,
    loss: LossScratch,
}

/// What the last forward pass was run with.
#[derive(Clone, Copy, Debug)]
struct ForwardState {
    cam: SplatCamera,
    opts: RenderOptions,
    intersections: usize,
    sorted_in_b: bool,
}

/// Adam moments of the five parameter groups on the device.
#[derive(Debug)]
struct DeviceAdam {
    /// `(m, v)` per group, in [`GROUPS`] order.
    moments: Vec<(GpuBuffer, GpuBuffer)>,
    step: u64,
}

const GROUPS: [ParamGroup; 5] = [
    ParamGroup::Positions,
    ParamGroup::LogScales,
    ParamGroup::Rotations,
    ParamGroup::OpacityLogits,
    ParamGroup::Sh,
];

fn group_len(group: ParamGroup, n: usize) -> usize {
    match group {
        ParamGroup::Positions | ParamGroup::LogScales => 3 * n,
        ParamGroup::Rotations => 4 * n,
        ParamGroup::OpacityLogits => n,
        ParamGroup::Sh => SH_STRIDE * n,
    }
}

impl DeviceAdam {
    fn zeros(ctx: &VulkanContext, n: usize) -> Result<Self, VulkanError> {
        let mut moments = Vec::new();
        for g in GROUPS {
            let zeros = vec![0.0f32; group_len(g, n)];
            moments.push((ctx.buffer_from("adam m", &zeros)?, ctx.buffer_from("adam v", &zeros)?));
        }
        Ok(Self { moments, step: 0 })
    }
}

/// Statistics of one [`VulkanRenderer::train_step`].
#[derive(Clone, Debug, PartialEq)]
pub struct StepStats {
    /// `(1 - λ) L1 + λ (1 - SSIM)` of the rendered image before the update.
    pub loss: f32,
    pub l1: f32,
    pub ssim: f32,
    /// Tile-Gaussian intersections of the view.
    pub intersections: usize,
    /// GPU time per stage of the main submission (labels: `emit`, `sort`, `ranges`,
    /// `rasterize`, `ssim_forward`, `ssim_backward`, `loss_finalize`, `isect_zero`,
    /// `raster_backward`, `isect_reduce`, `project_backward`, `densify_stats`, `adam`) and its
    /// wall time.
    pub timings: RunTimings,
}

/// The Vulkan renderer and optimiser state of one model.
#[derive(Debug)]
pub struct VulkanRenderer {
    k: Kernels,
    model: DeviceGaussians,
    proj: DeviceProjected,
    isect: DeviceIntersections,
    isect_grads: GpuBuffer,
    pgrads: DeviceProjectedGrads,
    grads: DeviceGaussianGrads,
    adam: DeviceAdam,
    stats: DeviceDensifyStats,
    image: Option<ImageBuffers>,
    fwd: Option<ForwardState>,
}

impl VulkanRenderer {
    /// Creates the pipelines and uploads `g`.
    pub fn new(ctx: &VulkanContext, g: &Gaussians) -> Result<Self, VulkanError> {
        let k = Kernels::new(ctx)?;
        let n = g.len();
        Ok(Self {
            model: DeviceGaussians::upload(ctx, g)?,
            proj: DeviceProjected::new(ctx, n)?,
            isect: DeviceIntersections::new(ctx, n, 1, 1)?,
            isect_grads: ctx.buffer("intersection grads", 4 * ISECT_GRAD_STRIDE as u64)?,
            pgrads: DeviceProjectedGrads::new(ctx, n)?,
            grads: DeviceGaussianGrads::new(ctx, n)?,
            adam: DeviceAdam::zeros(ctx, n)?,
            stats: DeviceDensifyStats::zeros(ctx, n)?,
            image: None,
            fwd: None,
            k,
        })
    }

    pub fn context(&self) -> &VulkanContext {
        self.k.context()
    }

    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.model.n
    }

    pub fn is_empty(&self) -> bool {
        self.model.n == 0
    }

    /// Replaces the model. Same size: parameters are overwritten and the Adam moments kept.
    /// Another size (after densification or pruning): every per-Gaussian buffer is rebuilt and
    /// the moments are zeroed; restore them with [`Self::set_adam_state`].
    pub fn set_model(&mut self, g: &Gaussians) -> Result<(), VulkanError> {
        let ctx = self.k.context().clone();
        self.fwd = None;
        if g.len() == self.model.n {
            return self.model.write(&ctx, g);
        }
        let n = g.len();
        self.model = DeviceGaussians::upload(&ctx, g)?;
        self.proj = DeviceProjected::new(&ctx, n)?;
        self.isect = DeviceIntersections::new(&ctx, n, self.isect.capacity, self.isect.num_tiles)?;
        self.pgrads = DeviceProjectedGrads::new(&ctx, n)?;
        self.grads = DeviceGaussianGrads::new(&ctx, n)?;
        self.adam = DeviceAdam::zeros(&ctx, n)?;
        self.stats = DeviceDensifyStats::zeros(&ctx, n)?;
        Ok(())
    }

    /// Replaces the model after densification or pruning, keeping the optimiser state:
    /// new Gaussian `j` takes the Adam moments of old Gaussian `sources[j]` (zeros for `None`),
    /// as [`GaussianAdam::gather`]; the step count is kept and the densification statistics
    /// restart at zero. Reads the moments back and uploads them again (densification steps
    /// only). Every index must be below [`Self::len`].
    pub fn replace_model(&mut self, g: &Gaussians, sources: &[Option<u32>]) -> Result<(), VulkanError> {
        if sources.len() != g.len() {
            return Err(RenderError::Length {
                what: "densify sources",
                expected: g.len(),
                found: sources.len(),
            }
            .into());
        }
        if let Some(bad) = sources.iter().flatten().find(|&&s| s as usize >= self.model.n) {
            return Err(RenderError::Length {
                what: "densify source index (old Gaussians)",
                expected: self.model.n,
                found: *bad as usize + 1,
            }
            .into());
        }
        let mut gathered = Vec::with_capacity(GROUPS.len());
        for group in GROUPS {
            let st = self.adam_state(group)?;
            let per = group_len(group, 1);
            gathered.push(st.gather(sources, per));
        }
        let step = self.adam.step;
        self.set_model(g)?;
        let ctx = self.k.context().clone();
        for (st, (m, v)) in gathered.iter().zip(&self.adam.moments) {
            ctx.upload(m, &st.m)?;
            ctx.upload(v, &st.v)?;
        }
        self.adam.step = step;
        self.reset_densify_stats()
    }

    /// The reference's opacity reset on the device model (as the CPU backend's): every
    /// opacity above `max_opacity` becomes `max_opacity`, and the opacity group's moments are
    /// zeroed. Moves the opacity logits (4 bytes per Gaussian) through the host.
    pub fn reset_opacity(&mut self, max_opacity: f32) -> Result<(), VulkanError> {
        let ctx = self.k.context().clone();
        let n = self.model.n;
        let cap = crate::model::inverse_sigmoid(max_opacity);
        let mut logits: Vec<f32> = ctx.download(&self.model.opacity_logits, n)?;
        for l in &mut logits {
            if crate::model::sigmoid(*l) > max_opacity {
                *l = cap;
            }
        }
        ctx.upload(&self.model.opacity_logits, &logits)?;
        let i = GROUPS.iter().position(|g| *g == ParamGroup::OpacityLogits).unwrap_or(3);
        let (m, v) = &self.adam.moments[i];
        ctx.run(|r| {
            r.fill(m, 0);
            r.fill(v, 0);
        })?;
        self.fwd = None;
        Ok(())
    }

    /// Densification statistics accumulated on the device by every backward pass since the
    /// last [`Self::reset_densify_stats`] or model change (a download).
    pub fn densify_stats(&self) -> Result<crate::train::DensifyStats, VulkanError> {
        self.stats.download(self.k.context())
    }

    /// Zeroes the densification statistics.
    pub fn reset_densify_stats(&mut self) -> Result<(), VulkanError> {
        let s = &self.stats;
        self.k.context().run(|r| {
            r.fill(&s.grad_accum, 0);
            r.fill(&s.denom, 0);
            r.fill(&s.max_radii, 0);
        })?;
        Ok(())
    }

    /// Downloads the model.
    pub fn model(&self) -> Result<Gaussians, VulkanError> {
        self.model.download(self.k.context())
    }

    /// Uploads the moments and step count of a CPU optimiser (e.g. after
    /// [`GaussianAdam::gather`]); it must be for [`Self::len`] Gaussians.
    pub fn set_adam_state(&mut self, adam: &GaussianAdam) -> Result<(), VulkanError> {
        if adam.len() != self.model.n {
            return Err(RenderError::Length {
                what: "optimiser state (Gaussians)",
                expected: self.model.n,
                found: adam.len(),
            }
            .into());
        }
        let ctx = self.k.context();
        for (group, (m, v)) in GROUPS.iter().zip(&self.adam.moments) {
            let st = adam.state(*group);
            ctx.upload(m, &st.m)?;
            ctx.upload(v, &st.v)?;
        }
        self.adam.step = adam.state(ParamGroup::Positions).step;
        Ok(())
    }

    /// Downloads the moments of one group.
    pub fn adam_state(&self, group: ParamGroup) -> Result<AdamState, VulkanError> {
        let i = GROUPS.iter().position(|g| *g == group).unwrap_or(0);
        let (m, v) = &self.adam.moments[i];
        let len = group_len(group, self.model.n);
        let ctx = self.k.context();
        Ok(AdamState { m: ctx.download(m, len)?, v: ctx.download(v, len)?, step: self.adam.step })
    }

    fn ensure_image(&mut self, cam: &SplatCamera) -> Result<(), VulkanError> {
        let grid = TileGrid::new(cam.width, cam.height);
        if self.image.as_ref().is_some_and(|b| b.grid == grid) {
            return Ok(());
        }
        let ctx = self.k.context().clone();
        let px = 3 * grid.width as u64 * grid.height as u64;
        self.image = Some(ImageBuffers {
            grid,
            raster: DeviceRaster::new(&ctx, &grid)?,
            v_image: ctx.buffer("v_image", 4 * px)?,
            target: ctx.buffer("target image", 4 * px)?,
            head_mask: ctx.buffer("head mask", 4 * (px / 3).div_ceil(32).max(1))?,
            loss: LossScratch::new(&ctx, &grid)?,
        });
        Ok(())
    }

    /// Submission 1 of a forward pass: projection, tile counts, scan. Returns the intersection
    /// count (a 4-byte readback) after making sure the intersection buffers can hold it.
    fn forward_prepare(
        &mut self,
        cam: &SplatCamera,
        opts: &RenderOptions,
    ) -> Result<(TileGrid, usize), VulkanError> {
        cam.validate()?;
        opts.validate()?;
        self.ensure_image(cam)?;
        let grid = TileGrid::new(cam.width, cam.height);
        let ctx = self.k.context().clone();
        let n = self.model.n;
        if self.isect.num_tiles != grid.num_tiles() {
            self.isect = DeviceIntersections::new(&ctx, n, self.isect.capacity, grid.num_tiles())?;
        }
        let (k, model, proj, isect) = (&self.k, &self.model, &self.proj, &self.isect);
        ctx.run(|r| {
            k.project(r, model, cam, opts, proj);
            k.count_tiles(r, proj, &grid, opts.alpha_min, &isect.counts);
            k.scan(r, &isect.counts, &isect.offsets, n, &isect.scan);
        })?;
        let m = ctx.download_at::<u32>(&self.isect.offsets, n, 1)?[0] as usize;
        if m > self.isect.capacity {
            let grown = DeviceIntersections::new(&ctx, n, m + m / 4, grid.num_tiles())?;
            let old = &self.isect;
            ctx.run(|r| {
                r.copy(&old.counts, &grown.counts, 4 * n as u64);
                r.copy(&old.offsets, &grown.offsets, 4 * (n as u64 + 1));
            })?;
            self.isect = grown;
        }
        let needed = 4 * (ISECT_GRAD_STRIDE * m.max(1)) as u64;
        if self.isect_grads.size() < needed {
            let cap = 4 * (ISECT_GRAD_STRIDE * self.isect.capacity) as u64;
            self.isect_grads = ctx.buffer("intersection grads", cap.max(needed))?;
        }
        Ok((grid, m))
    }

    /// Forward pass of `cam` (stages 1–5, all on the device), like [`crate::render`].
    /// Returns the number of intersections. Read results with [`Self::image`] or
    /// [`Self::download_render`].
    pub fn render(&mut self, cam: &SplatCamera, opts: &RenderOptions) -> Result<usize, VulkanError> {
        let (grid, m) = self.forward_prepare(cam, opts)?;
        let mut in_b = false;
        let (k, proj, isect) = (&self.k, &self.proj, &self.isect);
        let img = self.image.as_ref().ok_or_else(|| VulkanError::Memory("image buffers missing".into()))?;
        self.k.context().run(|r| {
            r.mark("start");
            in_b = forward_rest(k, r, proj, isect, &grid, opts, m, &img.raster);
        })?;
        self.fwd = Some(ForwardState { cam: *cam, opts: *opts, intersections: m, sorted_in_b: in_b });
        Ok(m)
    }

    fn forward_state(&self) -> Result<(ForwardState, &ImageBuffers), VulkanError> {
        match (self.fwd, self.image.as_ref()) {
            (Some(f), Some(img)) => Ok((f, img)),
            _ => Err(VulkanError::NoForwardPass),
        }
    }

    /// The rendered image of the last forward pass, `[3 (y W + x) + c]`.
    pub fn image(&self) -> Result<Vec<f32>, VulkanError> {
        let (_, img) = self.forward_state()?;
        self.k.context().download(&img.raster.image, img.raster.pixels * 3)
    }

    /// Everything the last forward pass produced, as the CPU's [`Render`] (for tests and
    /// debugging; reads back every buffer).
    pub fn download_render(&self) -> Result<Render, VulkanError> {
        let (f, img) = self.forward_state()?;
        let ctx = self.k.context();
        let m = f.intersections;
        let isect = &self.isect;
        let intersections = Intersections {
            keys: ctx.download(isect.sorted_keys(f.sorted_in_b), m)?,
            gaussian_ids: ctx.download(&isect.gids_sorted, m)?,
            tile_ranges: ctx.download(&isect.tile_ranges, 2 * img.grid.num_tiles())?,
            tiles_touched: ctx.download(&isect.counts, self.model.n)?,
        };
        Ok(Render {
            grid: img.grid,
            projected: self.proj.download(ctx)?,
            intersections,
            raster: img.raster.download(ctx)?,
        })
    }

    /// Backward pass of the last forward pass for dL/d(image) `v_image` (`3 W H` floats), like
    /// [`crate::backward`]; read the result with [`Self::grads`].
    pub fn backward(&mut self, v_image: &[f32]) -> Result<(), VulkanError> {
        let (f, img) = self.forward_state()?;
        let expected = 3 * img.raster.pixels;
        if v_image.len() != expected {
            return Err(RenderError::Length { what: "image gradient", expected, found: v_image.len() }.into());
        }
        let ctx = self.k.context();
        ctx.upload(&img.v_image, v_image)?;
        ctx.run(|r| self.record_backward(r, &f, img))?;
        Ok(())
    }

    fn record_backward(&self, r: &mut super::Recorder<'_>, f: &ForwardState, img: &ImageBuffers) {
        let sorted = self.isect.sorted(f.sorted_in_b);
        self.k.rasterize_backward(
            r,
            &self.proj,
            &sorted,
            &self.isect.offsets,
            &img.grid,
            &f.opts,
            &img.raster,
            &img.v_image,
            &self.isect_grads,
            &self.pgrads,
        );
        self.k.project_backward(r, &self.model, &f.cam, &f.opts, &self.pgrads, &self.grads);
        r.mark("project_backward");
        let (w, h) = (f.cam.width, f.cam.height);
        self.k.densify_stats(r, &self.grads.means2d, &self.proj.radii, w, h, &self.stats);
        r.mark("densify_stats");
    }

    /// Parameter gradients of the last backward pass.
    pub fn grads(&self) -> Result<GaussianGrads, VulkanError> {
        self.grads.download(self.k.context())
    }

    /// Training loss of the last forward pass against `target` (`3 W H` floats): returns
    /// `[loss, l1, ssim]` and leaves dLoss/d(image) on the device for [`Self::backward_loss`].
    pub fn loss(&mut self, target: &[f32], lambda_dssim: f32) -> Result<[f32; 3], VulkanError> {
        let (_, img) = self.forward_state()?;
        check_target(target, img)?;
        let ctx = self.k.context();
        ctx.upload(&img.target, target)?;
        ctx.run(|r| {
            self.k.loss(r, &img.raster.image, &img.target, &img.grid, lambda_dssim, &img.loss, &img.v_image)
        })?;
        let v: Vec<f32> = ctx.download(&img.loss.result, 3)?;
        Ok([v[0], v[1], v[2]])
    }

    /// Backward pass of the loss gradient left by [`Self::loss`].
    pub fn backward_loss(&mut self) -> Result<(), VulkanError> {
        let (f, img) = self.forward_state()?;
        self.k.context().run(|r| self.record_backward(r, &f, img))?;
        Ok(())
    }

    /// One Adam update of every group with the gradients on the device.
    pub fn adam_step(&mut self, cfg: &AdamConfig, lr: &LearningRates) -> Result<(), VulkanError> {
        self.adam.step += 1;
        let ctx = self.k.context().clone();
        ctx.run(|r| self.record_adam(r, cfg, lr))?;
        Ok(())
    }

    fn record_adam(&self, r: &mut super::Recorder<'_>, cfg: &AdamConfig, lr: &LearningRates) {
        let n = self.model.n;
        let (p, g) = (&self.model, &self.grads);
        let params = [&p.positions, &p.log_scales, &p.rotations, &p.opacity_logits, &p.sh];
        let grads = [&g.positions, &g.log_scales, &g.rotations, &g.opacity_logits, &g.sh];
        let rates = [lr.position, lr.scaling, lr.rotation, lr.opacity, lr.sh_dc];
        for (i, group) in GROUPS.iter().enumerate() {
            let (m, v) = &self.adam.moments[i];
            let split = (*group == ParamGroup::Sh).then_some((lr.sh_dc, lr.sh_rest));
            self.k.adam(
                r,
                [params[i], grads[i], m, v],
                group_len(*group, n),
                cfg,
                self.adam.step,
                rates[i],
                split,
            );
        }
        r.mark("adam");
    }

    /// One training step on the device: forward pass of `cam`, loss against `target`
    /// (uploaded), backward pass (which adds the view to the densification statistics), Adam
    /// update. Reads back 4 bytes mid-step and 12 at the end.
    pub fn train_step(
        &mut self,
        cam: &SplatCamera,
        opts: &RenderOptions,
        target: &[f32],
        lambda_dssim: f32,
        cfg: &AdamConfig,
        lr: &LearningRates,
    ) -> Result<StepStats, VulkanError> {
        self.fused_step(cam, opts, target, lambda_dssim, Some((cfg, lr)), None)
    }

    /// [`Self::train_step`] with the Adam update optional: with `adam = None` (a densification
    /// step, where the reference edits the model instead) the gradients and statistics are
    /// left on the device and the forward state stays valid. With `head = Some((bits, w))` the
    /// loss gradient of the pixels in the row-major bitset `bits` is multiplied by `w`
    /// ([`crate::train::weights`]).
    pub fn fused_step(
        &mut self,
        cam: &SplatCamera,
        opts: &RenderOptions,
        target: &[f32],
        lambda_dssim: f32,
        adam: Option<(&AdamConfig, &LearningRates)>,
        head: Option<(&[u32], f32)>,
    ) -> Result<StepStats, VulkanError> {
        let (grid, m) = self.forward_prepare(cam, opts)?;
        let img = self.image.as_ref().ok_or_else(|| VulkanError::Memory("image buffers missing".into()))?;
        check_target(target, img)?;
        let ctx = self.k.context().clone();
        ctx.upload(&img.target, target)?;
        if let Some((bits, _)) = head {
            let words = img.raster.pixels.div_ceil(32);
            if bits.len() != words {
                return Err(RenderError::Length {
                    what: "head mask words",
                    expected: words,
                    found: bits.len(),
                }
                .into());
            }
            ctx.upload(&img.head_mask, bits)?;
        }
        let head_buf = head.map(|(_, w)| (&img.head_mask, w));
        if adam.is_some() {
            self.adam.step += 1;
        }
        let mut in_b = false;
        let timings = ctx.run(|r| {
            r.mark("start");
            in_b = forward_rest(&self.k, r, &self.proj, &self.isect, &grid, opts, m, &img.raster);
            self.k.loss_weighted(
                r,
                &img.raster.image,
                &img.target,
                &grid,
                lambda_dssim,
                &img.loss,
                &img.v_image,
                head_buf,
            );
            let f = ForwardState { cam: *cam, opts: *opts, intersections: m, sorted_in_b: in_b };
            self.record_backward(r, &f, img);
            if let Some((cfg, lr)) = adam {
                self.record_adam(r, cfg, lr);
            }
        })?;
        let v: Vec<f32> = ctx.download(&img.loss.result, 3)?;
        // After an update the forward state no longer matches the model: no backward without a
        // new forward pass.
        self.fwd = match adam {
            Some(_) => None,
            None => Some(ForwardState { cam: *cam, opts: *opts, intersections: m, sorted_in_b: in_b }),
        };
        Ok(StepStats { loss: v[0], l1: v[1], ssim: v[2], intersections: m, timings })
    }

    /// Bytes of device memory allocated now (all buffers of the context).
    pub fn device_bytes(&self) -> u64 {
        self.k.context().allocated_bytes()
    }
}

fn check_target(target: &[f32], img: &ImageBuffers) -> Result<(), VulkanError> {
    let expected = 3 * img.raster.pixels;
    if target.len() != expected {
        return Err(RenderError::Length { what: "target image", expected, found: target.len() }.into());
    }
    Ok(())
}

/// Records stages 2c–5 (emit, sort, ranges, rasterize) with timestamp marks; returns where the
/// sort left its result.
fn forward_rest(
    k: &Kernels,
    r: &mut super::Recorder<'_>,
    proj: &DeviceProjected,
    isect: &DeviceIntersections,
    grid: &TileGrid,
    opts: &RenderOptions,
    m: usize,
    raster: &DeviceRaster,
) -> bool {
    k.emit(r, proj, grid, opts.alpha_min, isect);
    r.mark("emit");
    let in_b = k.sort(r, &isect.sort_buffers(), m, grid.key_bits());
    r.mark("sort");
    let slots = isect.sorted(in_b).slots;
    k.tile_ranges(
        r,
        isect.sorted_keys(in_b),
        slots,
        &isect.gids_unsorted,
        &isect.tile_ranges,
        &isect.gids_sorted,
        m,
    );
    r.mark("ranges");
    k.rasterize(r, proj, &isect.sorted(in_b), grid, opts, raster);
    r.mark("rasterize");
    in_b
}
