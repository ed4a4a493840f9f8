//! The compute pipelines of the splat stages, the device-side buffer sets they read and write
//! (the same flat layouts as the CPU reference's structs, with upload / download), and one
//! recording function per stage.
//!
//! | kernel | CPU function | threads |
//! |---|---|---|
//! | `project` | [`project::project`] | one per Gaussian |
//! | `intersect_count`, `scan_*`, `intersect_emit` | [`tiles::count_tiles`], [`tiles::exclusive_scan`], [`tiles::emit_intersections`] | one per Gaussian; scan 1024 per workgroup |
//! | `sort_count`, `scan_*`, `sort_scatter` | [`tiles::radix_sort_pairs`] | 4-bit LSD passes, 2048 keys per workgroup |
//! | `tile_ranges` | [`tiles::tile_ranges`] (+ gather of sorted Gaussian ids) | one per intersection |
//! | `rasterize` | [`raster::rasterize`] | one workgroup of 64 per 16x16 tile, four pixels per invocation |
//! | `rasterize_backward`, `isect_reduce` | [`raster::rasterize_backward`] | one workgroup of 64 per tile, four pixels per invocation; one thread per Gaussian |
//! | `project_backward` | [`project::project_backward`] | one per Gaussian |
//! | `ssim_*` | [`loss::loss_and_grad`] | one workgroup of 64 per 16x16 tile and channel, four pixels per invocation |
//! | `adam` | [`adam::AdamState::update`] | one per element |
//! | `densify_stats` | [`DensifyStats::add_view`] | one per Gaussian |
//!
//! Keys live on the device as `vec2<u32>` (depth bits, tile), which is the little-endian layout
//! of the CPU's `u64` keys `(tile << 32) | depth bits`. The sort's value is the intersection's
//! *slot* (its index in emission order); `tile_ranges` also gathers the sorted Gaussian ids.
//! The backward pass writes per-intersection gradients at the slot, so each Gaussian's
//! gradients are contiguous and `isect_reduce` sums them in tile order without atomics.
//!
//! [`project::project`]: crate::project::project
//! [`tiles::count_tiles`]: crate::tiles::count_tiles
//! [`tiles::exclusive_scan`]: crate::tiles::exclusive_scan
//! [`tiles::emit_intersections`]: crate::tiles::emit_intersections
//! [`tiles::radix_sort_pairs`]: crate::tiles::radix_sort_pairs
//! [`tiles::tile_ranges`]: crate::tiles::tile_ranges
//! [`raster::rasterize`]: crate::raster::rasterize
//! [`raster::rasterize_backward`]: crate::raster::rasterize_backward
//! [`project::project_backward`]: crate::project::project_backward
//! [`loss::loss_and_grad`]: crate::loss::loss_and_grad
//! [`adam::AdamState::update`]: crate::adam::AdamState::update
//! [`DensifyStats::add_view`]: crate::train::DensifyStats::add_view

use super::context::{grid_1d, GpuBuffer, Kernel, Recorder, VulkanContext};
use super::{shaders, VulkanError};
use crate::camera::SplatCamera;
use crate::model::{GaussianGrads, Gaussians, SH_STRIDE};
use crate::project::{Projected, ProjectedGrads};
use crate::raster::RasterOutput;
use crate::render::RenderOptions;
use crate::tiles::TileGrid;

/// Push-constant bytes, built field by field in the shader's struct order (all fields 4 bytes).
#[derive(Default)]
struct Push(Vec<u8>);

impl Push {
    fn u(mut self, v: u32) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f(mut self, v: f32) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    /// Pads with zeros to a multiple of 16 bytes (the shaders' structs are vec4-aligned).
    fn done(mut self) -> Vec<u8> {
        let padded = self.0.len().next_multiple_of(16);
        self.0.resize(padded, 0);
        self.0
    }
}

/// `CamParams` of `common/project_fwd.wgsl`.
fn cam_push(cam: &SplatCamera, opts: &RenderOptions, n: usize) -> Vec<u8> {
    let r = &cam.rotation;
    let t = &cam.translation;
    Push::default()
        .f(r[0])
        .f(r[1])
        .f(r[2])
        .f(t[0])
        .f(r[3])
        .f(r[4])
        .f(r[5])
        .f(t[1])
        .f(r[6])
        .f(r[7])
        .f(r[8])
        .f(t[2])
        .f(cam.fx)
        .f(cam.fy)
        .f(cam.cx)
        .f(cam.cy)
        .u(cam.width)
        .u(cam.height)
        .u(n as u32)
        .u(opts.sh_degree)
        .f(opts.near)
        .f(opts.dilation)
        .f(opts.alpha_min)
        .f(0.0)
        .done()
}

/// `TileParams` of `common/tiles.wgsl`.
fn tile_push(grid: &TileGrid, n: usize, alpha_min: f32) -> Vec<u8> {
    Push::default().u(grid.width).u(grid.height).u(grid.tiles_x).u(n as u32).f(alpha_min).done()
}

/// `RasterParams` of `rasterize.wgsl` / `rasterize_backward.wgsl`.
fn raster_push(grid: &TileGrid, opts: &RenderOptions) -> Vec<u8> {
    Push::default()
        .u(grid.width)
        .u(grid.height)
        .u(grid.tiles_x)
        .u(grid.num_tiles() as u32)
        .f(opts.alpha_min)
        .f(opts.alpha_max)
        .f(opts.t_min)
        .f(0.0)
        .f(opts.background[0])
        .f(opts.background[1])
        .f(opts.background[2])
        .done()
}

fn groups(items: usize, per_group: usize) -> [u32; 3] {
    grid_1d(items.div_ceil(per_group) as u32)
}

fn bytes_f32(n: usize) -> u64 {
    4 * n as u64
}

/// Elements per scan workgroup.
const SCAN_BLOCK: usize = 1024;
/// Keys per radix-sort workgroup.
pub const SORT_BLOCK: usize = 2048;
/// Bits per radix-sort pass.
pub const RADIX_BITS: u32 = 4;
/// Floats of gradient per intersection (as the CPU's `GRAD_STRIDE`).
pub const ISECT_GRAD_STRIDE: usize = 9;

/// Every pipeline of the backend.
#[derive(Debug)]
pub struct Kernels {
    ctx: VulkanContext,
    project: Kernel,
    intersect_count: Kernel,
    intersect_emit: Kernel,
    scan_blocks: Kernel,
    scan_add: Kernel,
    sort_count: Kernel,
    sort_scatter: Kernel,
    tile_ranges: Kernel,
    rasterize: Kernel,
    rasterize_backward: Kernel,
    isect_reduce: Kernel,
    project_backward: Kernel,
    ssim_forward: Kernel,
    ssim_backward: Kernel,
    loss_finalize: Kernel,
    adam: Kernel,
    densify_stats: Kernel,
}

impl Kernels {
    /// Creates every pipeline (compiles the SPIR-V on the device: on lavapipe this takes a few
    /// seconds, once per context).
    pub fn new(ctx: &VulkanContext) -> Result<Self, VulkanError> {
        Ok(Self {
            ctx: ctx.clone(),
            project: ctx.kernel("project", shaders::PROJECT, 12, 96)?,
            intersect_count: ctx.kernel("intersect_count", shaders::INTERSECT_COUNT, 6, 32)?,
            intersect_emit: ctx.kernel("intersect_emit", shaders::INTERSECT_EMIT, 10, 32)?,
            scan_blocks: ctx.kernel("scan_blocks", shaders::SCAN_BLOCKS, 3, 16)?,
            scan_add: ctx.kernel("scan_add", shaders::SCAN_ADD, 2, 16)?,
            sort_count: ctx.kernel("sort_count", shaders::SORT_COUNT, 2, 16)?,
            sort_scatter: ctx.kernel("sort_scatter", shaders::SORT_SCATTER, 5, 16)?,
            tile_ranges: ctx.kernel("tile_ranges", shaders::TILE_RANGES, 5, 16)?,
            rasterize: ctx.kernel("rasterize", shaders::RASTERIZE, 9, 48)?,
            rasterize_backward: ctx.kernel("rasterize_backward", shaders::RASTERIZE_BACKWARD, 11, 48)?,
            isect_reduce: ctx.kernel("isect_reduce", shaders::ISECT_REDUCE, 6, 16)?,
            project_backward: ctx.kernel("project_backward", shaders::PROJECT_BACKWARD, 15, 96)?,
            ssim_forward: ctx.kernel("ssim_forward", shaders::SSIM_FORWARD, 6, 80)?,
            ssim_backward: ctx.kernel("ssim_backward", shaders::SSIM_BACKWARD, 7, 80)?,
            loss_finalize: ctx.kernel("loss_finalize", shaders::LOSS_FINALIZE, 2, 80)?,
            adam: ctx.kernel("adam", shaders::ADAM, 4, 48)?,
            densify_stats: ctx.kernel("densify_stats", shaders::DENSIFY_STATS, 5, 16)?,
        })
    }

    pub fn context(&self) -> &VulkanContext {
        &self.ctx
    }

    /// Stage 1: [`crate::project::project`] into `out` (sized for `g.len()`).
    pub fn project(
        &self,
        r: &mut Recorder<'_>,
        g: &DeviceGaussians,
        cam: &SplatCamera,
        opts: &RenderOptions,
        out: &DeviceProjected,
    ) {
        let b = [
            &g.positions,
            &g.log_scales,
            &g.rotations,
            &g.opacity_logits,
            &g.sh,
            &out.means2d,
            &out.conics,
            &out.depths,
            &out.radii,
            &out.extents,
            &out.colors,
            &out.opacities,
        ];
        r.dispatch(&self.project, &b, &cam_push(cam, opts, g.n), groups(g.n, 64));
    }

    /// Stage 2a: tiles touched per Gaussian into `counts` (`n` entries).
    pub fn count_tiles(
        &self,
        r: &mut Recorder<'_>,
        p: &DeviceProjected,
        grid: &TileGrid,
        alpha_min: f32,
        counts: &GpuBuffer,
    ) {
        let b = [&p.means2d, &p.conics, &p.extents, &p.radii, &p.opacities, counts];
        r.dispatch(&self.intersect_count, &b, &tile_push(grid, p.n, alpha_min), groups(p.n, 64));
    }

    /// Exclusive prefix sum of the first `n` u32 of `input` into `output[0..=n]`
    /// (`output[n]` = total), with `scratch` planned for at least `n + 1` elements.
    pub fn scan(
        &self,
        r: &mut Recorder<'_>,
        input: &GpuBuffer,
        output: &GpuBuffer,
        n: usize,
        scratch: &ScanScratch,
    ) {
        self.scan_level(r, input, output, n, n + 1, scratch, 0);
    }

    fn scan_level(
        &self,
        r: &mut Recorder<'_>,
        input: &GpuBuffer,
        output: &GpuBuffer,
        n_in: usize,
        n_out: usize,
        scratch: &ScanScratch,
        level: usize,
    ) {
        let blocks = n_out.div_ceil(SCAN_BLOCK);
        let (sums, offs) = &scratch.levels[level];
        let push = Push::default().u(n_in as u32).u(n_out as u32).done();
        r.dispatch(&self.scan_blocks, &[input, output, sums], &push, grid_1d(blocks as u32));
        if blocks > 1 {
            self.scan_level(r, sums, offs, blocks, blocks, scratch, level + 1);
            r.dispatch(&self.scan_add, &[output, offs], &push, grid_1d(blocks as u32));
        }
    }

    /// Stage 2c: emits the intersections of every Gaussian (`offsets` from [`Self::scan`] of
    /// the counts) into `isect.keys_a`, `isect.vals_a` (slots) and `isect.gids_unsorted`.
    pub fn emit(
        &self,
        r: &mut Recorder<'_>,
        p: &DeviceProjected,
        grid: &TileGrid,
        alpha_min: f32,
        isect: &DeviceIntersections,
    ) {
        let b = [
            &p.means2d,
            &p.conics,
            &p.extents,
            &p.radii,
            &p.opacities,
            &p.depths,
            &isect.offsets,
            &isect.keys_a,
            &isect.vals_a,
            &isect.gids_unsorted,
        ];
        r.dispatch(&self.intersect_emit, &b, &tile_push(grid, p.n, alpha_min), groups(p.n, 64));
    }

    /// Stage 3: stable LSD radix sort of the first `m` pairs of `(keys_a, vals_a)` on the low
    /// `key_bits` bits ([`RADIX_BITS`] per pass), ping-ponging with `(keys_b, vals_b)`.
    /// Returns `true` when the sorted pairs end in the `_b` buffers.
    pub fn sort(&self, r: &mut Recorder<'_>, s: &SortBuffers<'_>, m: usize, key_bits: u32) -> bool {
        if m < 2 {
            return false;
        }
        let blocks = m.div_ceil(SORT_BLOCK);
        let passes = key_bits.min(64).div_ceil(RADIX_BITS);
        let mut in_b = false;
        for pass in 0..passes {
            let (ki, vi, ko, vo) = if in_b {
                (s.keys_b, s.vals_b, s.keys_a, s.vals_a)
            } else {
                (s.keys_a, s.vals_a, s.keys_b, s.vals_b)
            };
            let push = Push::default().u(m as u32).u(pass * RADIX_BITS).u(blocks as u32).done();
            r.dispatch(&self.sort_count, &[ki, s.hist], &push, grid_1d(blocks as u32));
            self.scan_level(r, s.hist, s.hist_scan, 16 * blocks, 16 * blocks, s.scratch, 0);
            r.dispatch(&self.sort_scatter, &[ki, vi, ko, vo, s.hist_scan], &push, grid_1d(blocks as u32));
            in_b = !in_b;
        }
        in_b
    }

    /// Stage 4: zeroes and fills `ranges` (`2 * num_tiles` u32) from the first `m` sorted keys
    /// and gathers `gids_sorted[k] = gids_unsorted[slots[k]]`.
    pub fn tile_ranges(
        &self,
        r: &mut Recorder<'_>,
        keys: &GpuBuffer,
        slots: &GpuBuffer,
        gids_unsorted: &GpuBuffer,
        ranges: &GpuBuffer,
        gids_sorted: &GpuBuffer,
        m: usize,
    ) {
        r.fill(ranges, 0);
        let push = Push::default().u(m as u32).done();
        r.dispatch(
            &self.tile_ranges,
            &[keys, slots, gids_unsorted, ranges, gids_sorted],
            &push,
            groups(m, 256),
        );
    }
}

impl Kernels {
    /// Stage 5: [`crate::raster::rasterize`] of every tile into `out`, from the sorted
    /// Gaussian ids and tile ranges.
    pub fn rasterize(
        &self,
        r: &mut Recorder<'_>,
        p: &DeviceProjected,
        sorted: &SortedIntersections<'_>,
        grid: &TileGrid,
        opts: &RenderOptions,
        out: &DeviceRaster,
    ) {
        let b = [
            sorted.tile_ranges,
            sorted.gids,
            &p.means2d,
            &p.conics,
            &p.colors,
            &p.opacities,
            &out.image,
            &out.final_t,
            &out.n_contrib,
        ];
        r.dispatch(&self.rasterize, &b, &raster_push(grid, opts), grid_1d(grid.num_tiles() as u32));
    }

    /// Stage 6a: [`crate::raster::rasterize_backward`]: per-intersection gradients
    /// (zeroed, then written at each intersection's slot), summed per Gaussian into `out`.
    /// `offsets` are the emission offsets (`n + 1` entries).
    pub fn rasterize_backward(
        &self,
        r: &mut Recorder<'_>,
        p: &DeviceProjected,
        sorted: &SortedIntersections<'_>,
        offsets: &GpuBuffer,
        grid: &TileGrid,
        opts: &RenderOptions,
        fwd: &DeviceRaster,
        v_image: &GpuBuffer,
        isect_grads: &GpuBuffer,
        out: &DeviceProjectedGrads,
    ) {
        r.fill(isect_grads, 0);
        let b = [
            sorted.tile_ranges,
            sorted.gids,
            sorted.slots,
            &p.means2d,
            &p.conics,
            &p.colors,
            &p.opacities,
            &fwd.final_t,
            &fwd.n_contrib,
            v_image,
            isect_grads,
        ];
        r.mark("isect_zero");
        r.dispatch(&self.rasterize_backward, &b, &raster_push(grid, opts), grid_1d(grid.num_tiles() as u32));
        r.mark("raster_backward");
        let push = Push::default().u(p.n as u32).done();
        let b = [offsets, isect_grads, &out.means2d, &out.conics, &out.colors, &out.opacities];
        r.dispatch(&self.isect_reduce, &b, &push, groups(p.n, 64));
        r.mark("isect_reduce");
    }

    /// Stage 6b: [`crate::project::project_backward`] into `out`.
    pub fn project_backward(
        &self,
        r: &mut Recorder<'_>,
        g: &DeviceGaussians,
        cam: &SplatCamera,
        opts: &RenderOptions,
        pg: &DeviceProjectedGrads,
        out: &DeviceGaussianGrads,
    ) {
        let b = [
            &g.positions,
            &g.log_scales,
            &g.rotations,
            &g.opacity_logits,
            &g.sh,
            &pg.means2d,
            &pg.conics,
            &pg.colors,
            &pg.opacities,
            &out.positions,
            &out.log_scales,
            &out.rotations,
            &out.opacity_logits,
            &out.sh,
            &out.means2d,
        ];
        r.dispatch(&self.project_backward, &b, &cam_push(cam, opts, g.n), groups(g.n, 64));
    }
}

impl Kernels {
    /// Fused L1 + D-SSIM ([`crate::loss::loss_and_grad`]) of `img` against `target`
    /// (`3 W H` floats each, in `grid`'s size): writes dLoss/d(image) into `grad` and
    /// `[loss, l1, ssim]` into `scratch.result`.
    pub fn loss(
        &self,
        r: &mut Recorder<'_>,
        img: &GpuBuffer,
        target: &GpuBuffer,
        grid: &TileGrid,
        lambda_dssim: f32,
        scratch: &LossScratch,
        grad: &GpuBuffer,
    ) {
        self.loss_weighted(r, img, target, grid, lambda_dssim, scratch, grad, None);
    }

    /// [`Self::loss`] with the gradient of the pixels in `head.0` (a row-major bitset of
    /// `ceil(W H / 32)` words) multiplied by `head.1` ([`crate::train::weights`]).
    #[allow(clippy::too_many_arguments)]
    pub fn loss_weighted(
        &self,
        r: &mut Recorder<'_>,
        img: &GpuBuffer,
        target: &GpuBuffer,
        grid: &TileGrid,
        lambda_dssim: f32,
        scratch: &LossScratch,
        grad: &GpuBuffer,
        head: Option<(&GpuBuffer, f32)>,
    ) {
        // Unweighted: the target (read-only here, larger than any mask) stands in for the mask.
        let (mask, head_weight) = head.unwrap_or((target, 1.0));
        let total = 3 * grid.width as usize * grid.height as usize;
        let w = crate::loss::gaussian_window();
        let mut push = Push::default()
            .u(grid.width)
            .u(grid.height)
            .u(grid.tiles_x)
            .u(grid.num_tiles() as u32)
            .f((1.0 - lambda_dssim) / total as f32)
            .f(-lambda_dssim / total as f32)
            .f(lambda_dssim)
            .f(head_weight);
        for v in w {
            push = push.f(v);
        }
        let push = push.done();
        let tiles = grid_1d(grid.num_tiles() as u32);
        let g3 = [tiles[0], tiles[1], 3];
        let b = [img, target, &scratch.g_m, &scratch.g_xx, &scratch.g_xy, &scratch.partials];
        r.dispatch(&self.ssim_forward, &b, &push, g3);
        r.mark("ssim_forward");
        let b = [img, target, &scratch.g_m, &scratch.g_xx, &scratch.g_xy, grad, mask];
        r.dispatch(&self.ssim_backward, &b, &push, g3);
        r.mark("ssim_backward");
        r.dispatch(&self.loss_finalize, &[&scratch.partials, &scratch.result], &push, [1, 1, 1]);
        r.mark("loss_finalize");
    }

    /// One Adam update ([`crate::adam::AdamState::update`]) of the first `n` elements of
    /// `params` with `grads` and moments `m`, `v`; `step` is the step count after this update
    /// (>= 1). With `sh_lrs = Some((dc, rest))` the SH buffer's two learning rates apply.
    pub fn adam(
        &self,
        r: &mut Recorder<'_>,
        bufs: [&GpuBuffer; 4],
        n: usize,
        cfg: &crate::adam::AdamConfig,
        step: u64,
        lr: f32,
        sh_lrs: Option<(f32, f32)>,
    ) {
        let t = step.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - cfg.beta1.powi(t);
        let bc2_sqrt = (1.0 - cfg.beta2.powi(t)).sqrt();
        let (split, a, b) = match sh_lrs {
            Some((dc, rest)) => (1, dc, rest),
            None => (0, lr, lr),
        };
        let push = Push::default()
            .u(n as u32)
            .u(split)
            .f(a)
            .f(b)
            .f(cfg.beta1)
            .f(cfg.beta2)
            .f(cfg.eps)
            .f(bc1)
            .f(bc2_sqrt)
            .done();
        r.dispatch(&self.adam, &bufs, &push, groups(n, 256));
    }
}

impl Kernels {
    /// Adds one view to the densification statistics
    /// ([`crate::train::DensifyStats::add_view`] of
    /// [`GaussianGrads::viewspace_grad_norms`]): `v_means2d` are the gradients of the view's
    /// 2D means (`grads.means2d`), `radii` its projected radii, `width x height` its size.
    pub fn densify_stats(
        &self,
        r: &mut Recorder<'_>,
        v_means2d: &GpuBuffer,
        radii: &GpuBuffer,
        width: u32,
        height: u32,
        stats: &DeviceDensifyStats,
    ) {
        let push = Push::default().u(stats.n as u32).f(0.5 * width as f32).f(0.5 * height as f32).done();
        let b = [v_means2d, radii, &stats.grad_accum, &stats.denom, &stats.max_radii];
        r.dispatch(&self.densify_stats, &b, &push, groups(stats.n, 256));
    }
}

/// [`crate::train::DensifyStats`] on the device.
#[derive(Debug)]
pub struct DeviceDensifyStats {
    pub grad_accum: GpuBuffer,
    pub denom: GpuBuffer,
    pub max_radii: GpuBuffer,
    pub n: usize,
}

impl DeviceDensifyStats {
    /// Zeroed statistics for `n` Gaussians.
    pub fn zeros(ctx: &VulkanContext, n: usize) -> Result<Self, VulkanError> {
        let z = vec![0u32; n.max(1)];
        Ok(Self {
            grad_accum: ctx.buffer_from("densify grad_accum", &z)?,
            denom: ctx.buffer_from("densify denom", &z)?,
            max_radii: ctx.buffer_from("densify max_radii", &z)?,
            n,
        })
    }

    /// Uploads `s` (for tests and for restoring statistics).
    pub fn upload(ctx: &VulkanContext, s: &crate::train::DensifyStats) -> Result<Self, VulkanError> {
        let d = Self::zeros(ctx, s.len())?;
        ctx.upload(&d.grad_accum, &s.grad_accum)?;
        ctx.upload(&d.denom, &s.denom)?;
        ctx.upload(&d.max_radii, &s.max_radii)?;
        Ok(d)
    }

    pub fn download(&self, ctx: &VulkanContext) -> Result<crate::train::DensifyStats, VulkanError> {
        Ok(crate::train::DensifyStats {
            grad_accum: ctx.download(&self.grad_accum, self.n)?,
            denom: ctx.download(&self.denom, self.n)?,
            max_radii: ctx.download(&self.max_radii, self.n)?,
        })
    }
}

/// Intermediate buffers of [`Kernels::loss`] for one image size.
#[derive(Debug)]
pub struct LossScratch {
    pub g_m: GpuBuffer,
    pub g_xx: GpuBuffer,
    pub g_xy: GpuBuffer,
    /// `[c * tiles + t]`: per-tile (SSIM sum, |x - y| sum).
    pub partials: GpuBuffer,
    /// `[loss, l1, ssim]`.
    pub result: GpuBuffer,
}

impl LossScratch {
    pub fn new(ctx: &VulkanContext, grid: &TileGrid) -> Result<Self, VulkanError> {
        let px = 3 * grid.width as usize * grid.height as usize;
        Ok(Self {
            g_m: ctx.buffer("ssim dS/dmu", bytes_f32(px))?,
            g_xx: ctx.buffer("ssim dS/dxx", bytes_f32(px))?,
            g_xy: ctx.buffer("ssim dS/dxy", bytes_f32(px))?,
            partials: ctx.buffer("loss partials", bytes_f32(2 * 3 * grid.num_tiles()))?,
            result: ctx.buffer("loss result", 16)?,
        })
    }
}

/// The sorted intersection arrays the rasterizer reads.
#[derive(Clone, Copy, Debug)]
pub struct SortedIntersections<'a> {
    /// `[2t..2t+2]` range of tile `t`.
    pub tile_ranges: &'a GpuBuffer,
    /// `[k]` Gaussian of sorted intersection `k`.
    pub gids: &'a GpuBuffer,
    /// `[k]` emission slot of sorted intersection `k`.
    pub slots: &'a GpuBuffer,
}

/// Buffers of one radix sort (see [`Kernels::sort`]).
#[derive(Debug)]
pub struct SortBuffers<'a> {
    pub keys_a: &'a GpuBuffer,
    pub vals_a: &'a GpuBuffer,
    pub keys_b: &'a GpuBuffer,
    pub vals_b: &'a GpuBuffer,
    /// `16 * blocks` u32.
    pub hist: &'a GpuBuffer,
    /// `16 * blocks` u32.
    pub hist_scan: &'a GpuBuffer,
    /// Planned for `16 * blocks` elements.
    pub scratch: &'a ScanScratch,
}

/// Block sums and offsets of every level of a scan of up to `capacity` elements.
#[derive(Debug)]
pub struct ScanScratch {
    levels: Vec<(GpuBuffer, GpuBuffer)>,
    capacity: usize,
}

impl ScanScratch {
    pub fn new(ctx: &VulkanContext, capacity: usize) -> Result<Self, VulkanError> {
        let mut levels = Vec::new();
        let mut n = capacity.max(1);
        loop {
            let blocks = n.div_ceil(SCAN_BLOCK);
            levels.push((
                ctx.buffer("scan sums", bytes_f32(blocks))?,
                ctx.buffer("scan offsets", bytes_f32(blocks))?,
            ));
            if blocks <= 1 {
                break;
            }
            n = blocks;
        }
        Ok(Self { levels, capacity })
    }

    /// Largest element count this scratch serves.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

/// A [`Gaussians`] model on the device (same buffers and layout).
#[derive(Debug)]
pub struct DeviceGaussians {
    pub positions: GpuBuffer,
    pub log_scales: GpuBuffer,
    pub rotations: GpuBuffer,
    pub opacity_logits: GpuBuffer,
    pub sh: GpuBuffer,
    pub n: usize,
}

impl DeviceGaussians {
    /// Uploads `g` (validated first).
    pub fn upload(ctx: &VulkanContext, g: &Gaussians) -> Result<Self, VulkanError> {
        g.validate()?;
        Ok(Self {
            positions: ctx.buffer_from("positions", &g.positions)?,
            log_scales: ctx.buffer_from("log_scales", &g.log_scales)?,
            rotations: ctx.buffer_from("rotations", &g.rotations)?,
            opacity_logits: ctx.buffer_from("opacity_logits", &g.opacity_logits)?,
            sh: ctx.buffer_from("sh", &g.sh)?,
            n: g.len(),
        })
    }

    /// Overwrites the parameters with `g` (same length).
    pub fn write(&self, ctx: &VulkanContext, g: &Gaussians) -> Result<(), VulkanError> {
        g.validate()?;
        if g.len() != self.n {
            return Err(VulkanError::Render(crate::RenderError::Length {
                what: "model (Gaussians)",
                expected: self.n,
                found: g.len(),
            }));
        }
        ctx.upload(&self.positions, &g.positions)?;
        ctx.upload(&self.log_scales, &g.log_scales)?;
        ctx.upload(&self.rotations, &g.rotations)?;
        ctx.upload(&self.opacity_logits, &g.opacity_logits)?;
        ctx.upload(&self.sh, &g.sh)
    }

    pub fn download(&self, ctx: &VulkanContext) -> Result<Gaussians, VulkanError> {
        let n = self.n;
        Ok(Gaussians {
            positions: ctx.download(&self.positions, 3 * n)?,
            log_scales: ctx.download(&self.log_scales, 3 * n)?,
            rotations: ctx.download(&self.rotations, 4 * n)?,
            opacity_logits: ctx.download(&self.opacity_logits, n)?,
            sh: ctx.download(&self.sh, SH_STRIDE * n)?,
        })
    }
}

/// [`Projected`] on the device.
#[derive(Debug)]
pub struct DeviceProjected {
    pub means2d: GpuBuffer,
    pub conics: GpuBuffer,
    pub depths: GpuBuffer,
    pub radii: GpuBuffer,
    pub extents: GpuBuffer,
    pub colors: GpuBuffer,
    pub opacities: GpuBuffer,
    pub n: usize,
}

impl DeviceProjected {
    pub fn new(ctx: &VulkanContext, n: usize) -> Result<Self, VulkanError> {
        Ok(Self {
            means2d: ctx.buffer("means2d", bytes_f32(2 * n))?,
            conics: ctx.buffer("conics", bytes_f32(3 * n))?,
            depths: ctx.buffer("depths", bytes_f32(n))?,
            radii: ctx.buffer("radii", bytes_f32(n))?,
            extents: ctx.buffer("extents", bytes_f32(2 * n))?,
            colors: ctx.buffer("colors", bytes_f32(3 * n))?,
            opacities: ctx.buffer("opacities", bytes_f32(n))?,
            n,
        })
    }

    pub fn upload(ctx: &VulkanContext, p: &Projected) -> Result<Self, VulkanError> {
        let d = Self::new(ctx, p.len())?;
        ctx.upload(&d.means2d, &p.means2d)?;
        ctx.upload(&d.conics, &p.conics)?;
        ctx.upload(&d.depths, &p.depths)?;
        ctx.upload(&d.radii, &p.radii)?;
        ctx.upload(&d.extents, &p.extents)?;
        ctx.upload(&d.colors, &p.colors)?;
        ctx.upload(&d.opacities, &p.opacities)?;
        Ok(d)
    }

    pub fn download(&self, ctx: &VulkanContext) -> Result<Projected, VulkanError> {
        let n = self.n;
        Ok(Projected {
            means2d: ctx.download(&self.means2d, 2 * n)?,
            conics: ctx.download(&self.conics, 3 * n)?,
            depths: ctx.download(&self.depths, n)?,
            radii: ctx.download(&self.radii, n)?,
            extents: ctx.download(&self.extents, 2 * n)?,
            colors: ctx.download(&self.colors, 3 * n)?,
            opacities: ctx.download(&self.opacities, n)?,
        })
    }
}

/// Intersection buffers (stages 2–4) for `n` Gaussians and up to `capacity` intersections.
#[derive(Debug)]
pub struct DeviceIntersections {
    /// `[i]` tiles touched (stage 2a).
    pub counts: GpuBuffer,
    /// `[0..=n]` exclusive scan of `counts`; `[n]` is the intersection count.
    pub offsets: GpuBuffer,
    pub scan: ScanScratch,
    /// Keys `(depth bits, tile)` and slots, ping-pong pair A/B of the sort.
    pub keys_a: GpuBuffer,
    pub vals_a: GpuBuffer,
    pub keys_b: GpuBuffer,
    pub vals_b: GpuBuffer,
    /// `[slot]` Gaussian of each emitted intersection.
    pub gids_unsorted: GpuBuffer,
    /// `[k]` Gaussian of each sorted intersection.
    pub gids_sorted: GpuBuffer,
    pub hist: GpuBuffer,
    pub hist_scan: GpuBuffer,
    pub sort_scan: ScanScratch,
    /// `[2t..2t+2]` range of tile `t` in the sorted arrays.
    pub tile_ranges: GpuBuffer,
    pub n: usize,
    pub capacity: usize,
    pub num_tiles: usize,
}

impl DeviceIntersections {
    pub fn new(
        ctx: &VulkanContext,
        n: usize,
        capacity: usize,
        num_tiles: usize,
    ) -> Result<Self, VulkanError> {
        let cap = capacity.max(1);
        let blocks = cap.div_ceil(SORT_BLOCK);
        Ok(Self {
            counts: ctx.buffer("tile counts", bytes_f32(n))?,
            offsets: ctx.buffer("tile offsets", bytes_f32(n + 1))?,
            scan: ScanScratch::new(ctx, n + 1)?,
            keys_a: ctx.buffer("keys A", 8 * cap as u64)?,
            vals_a: ctx.buffer("slots A", bytes_f32(cap))?,
            keys_b: ctx.buffer("keys B", 8 * cap as u64)?,
            vals_b: ctx.buffer("slots B", bytes_f32(cap))?,
            gids_unsorted: ctx.buffer("gaussian ids (emitted)", bytes_f32(cap))?,
            gids_sorted: ctx.buffer("gaussian ids (sorted)", bytes_f32(cap))?,
            hist: ctx.buffer("sort histogram", bytes_f32(16 * blocks))?,
            hist_scan: ctx.buffer("sort offsets", bytes_f32(16 * blocks))?,
            sort_scan: ScanScratch::new(ctx, 16 * blocks)?,
            tile_ranges: ctx.buffer("tile ranges", bytes_f32(2 * num_tiles))?,
            n,
            capacity: cap,
            num_tiles,
        })
    }

    /// The sorted arrays after [`Kernels::sort`] returned `in_b` and [`Kernels::tile_ranges`].
    pub fn sorted(&self, in_b: bool) -> SortedIntersections<'_> {
        SortedIntersections {
            tile_ranges: &self.tile_ranges,
            gids: &self.gids_sorted,
            slots: if in_b { &self.vals_b } else { &self.vals_a },
        }
    }

    /// The sorted keys after [`Kernels::sort`] returned `in_b`.
    pub fn sorted_keys(&self, in_b: bool) -> &GpuBuffer {
        if in_b {
            &self.keys_b
        } else {
            &self.keys_a
        }
    }

    /// The sort's buffers.
    pub fn sort_buffers(&self) -> SortBuffers<'_> {
        SortBuffers {
            keys_a: &self.keys_a,
            vals_a: &self.vals_a,
            keys_b: &self.keys_b,
            vals_b: &self.vals_b,
            hist: &self.hist,
            hist_scan: &self.hist_scan,
            scratch: &self.sort_scan,
        }
    }
}

/// [`RasterOutput`] on the device.
#[derive(Debug)]
pub struct DeviceRaster {
    pub image: GpuBuffer,
    pub final_t: GpuBuffer,
    pub n_contrib: GpuBuffer,
    pub pixels: usize,
}

impl DeviceRaster {
    pub fn new(ctx: &VulkanContext, grid: &TileGrid) -> Result<Self, VulkanError> {
        let px = grid.width as usize * grid.height as usize;
        Ok(Self {
            image: ctx.buffer("image", bytes_f32(3 * px))?,
            final_t: ctx.buffer("final T", bytes_f32(px))?,
            n_contrib: ctx.buffer("n_contrib", bytes_f32(px))?,
            pixels: px,
        })
    }

    pub fn download(&self, ctx: &VulkanContext) -> Result<RasterOutput, VulkanError> {
        Ok(RasterOutput {
            image: ctx.download(&self.image, 3 * self.pixels)?,
            final_t: ctx.download(&self.final_t, self.pixels)?,
            n_contrib: ctx.download(&self.n_contrib, self.pixels)?,
        })
    }
}

/// [`ProjectedGrads`] on the device.
#[derive(Debug)]
pub struct DeviceProjectedGrads {
    pub means2d: GpuBuffer,
    pub conics: GpuBuffer,
    pub colors: GpuBuffer,
    pub opacities: GpuBuffer,
    pub n: usize,
}

impl DeviceProjectedGrads {
    pub fn new(ctx: &VulkanContext, n: usize) -> Result<Self, VulkanError> {
        Ok(Self {
            means2d: ctx.buffer("v_means2d", bytes_f32(2 * n))?,
            conics: ctx.buffer("v_conics", bytes_f32(3 * n))?,
            colors: ctx.buffer("v_colors", bytes_f32(3 * n))?,
            opacities: ctx.buffer("v_opacities", bytes_f32(n))?,
            n,
        })
    }

    pub fn upload(ctx: &VulkanContext, g: &ProjectedGrads) -> Result<Self, VulkanError> {
        let d = Self::new(ctx, g.opacities.len())?;
        ctx.upload(&d.means2d, &g.means2d)?;
        ctx.upload(&d.conics, &g.conics)?;
        ctx.upload(&d.colors, &g.colors)?;
        ctx.upload(&d.opacities, &g.opacities)?;
        Ok(d)
    }

    pub fn download(&self, ctx: &VulkanContext) -> Result<ProjectedGrads, VulkanError> {
        let n = self.n;
        Ok(ProjectedGrads {
            means2d: ctx.download(&self.means2d, 2 * n)?,
            conics: ctx.download(&self.conics, 3 * n)?,
            colors: ctx.download(&self.colors, 3 * n)?,
            opacities: ctx.download(&self.opacities, n)?,
        })
    }
}

/// [`GaussianGrads`] on the device.
#[derive(Debug)]
pub struct DeviceGaussianGrads {
    pub positions: GpuBuffer,
    pub log_scales: GpuBuffer,
    pub rotations: GpuBuffer,
    pub opacity_logits: GpuBuffer,
    pub sh: GpuBuffer,
    pub means2d: GpuBuffer,
    pub n: usize,
}

impl DeviceGaussianGrads {
    pub fn new(ctx: &VulkanContext, n: usize) -> Result<Self, VulkanError> {
        Ok(Self {
            positions: ctx.buffer("grad positions", bytes_f32(3 * n))?,
            log_scales: ctx.buffer("grad log_scales", bytes_f32(3 * n))?,
            rotations: ctx.buffer("grad rotations", bytes_f32(4 * n))?,
            opacity_logits: ctx.buffer("grad opacity_logits", bytes_f32(n))?,
            sh: ctx.buffer("grad sh", bytes_f32(SH_STRIDE * n))?,
            means2d: ctx.buffer("grad means2d", bytes_f32(2 * n))?,
            n,
        })
    }

    pub fn download(&self, ctx: &VulkanContext) -> Result<GaussianGrads, VulkanError> {
        let n = self.n;
        Ok(GaussianGrads {
            positions: ctx.download(&self.positions, 3 * n)?,
            log_scales: ctx.download(&self.log_scales, 3 * n)?,
            rotations: ctx.download(&self.rotations, 4 * n)?,
            opacity_logits: ctx.download(&self.opacity_logits, n)?,
            sh: ctx.download(&self.sh, SH_STRIDE * n)?,
            means2d: ctx.download(&self.means2d, 2 * n)?,
        })
    }
}
