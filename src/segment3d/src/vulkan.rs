//! Kernel S1 (the FlashSplat contribution accumulation, [`super::kernels::accumulate_labels`])
//! on a Vulkan device, and the choice of segmentation backend ([`SegmentBackend`]).
//!
//! Owns [`VulkanAccumulator`] (the two compute pipelines `seg_accumulate` and `seg_reduce` of
//! `src/splat/vulkan/shaders/`), [`DeviceView`] (one view's S0 buffers on the device) and
//! [`open_accumulator`] (device selection with the trainer's CPU fallback).
//!
//! # Design
//! * **Per-view setup = the CPU's S0.** The device reads the view's [`ViewBuffers`] (projected
//!   means, conics, opacities, sorted tile intersections), uploaded once per view. Segmentation
//!   builds them on the host anyway, because association (kernels S2, S3) reads them; so the
//!   device does not project and sort again, and it composites exactly the intersections the
//!   CPU does (the splat backend's own stages 1–4 agree with the CPU's only to 0.1 % of the
//!   intersections, see `tests/vulkan_kernels.rs`, which would change which Gaussians reach a
//!   mask). The host also lists every compact Gaussian's intersections at contiguous "emission
//!   slots" in row-major tile order (`goff`, `kk`, `slot_tile`), as the splat backend's
//!   emission does, for the per-Gaussian reduction.
//! * **Per layer** the label image is uploaded (u32 per pixel, [`NO_LABEL`] skipped), and the
//!   host lists each tile's distinct labels (sorted) — its *slots* — and sizes the records
//!   (`S_t * n_t` per tile: one per slot and intersection).
//! * `seg_accumulate`: one workgroup of 64 per 16x16 tile, four pixels per invocation, the
//!   rasterizer's compositing rules (`alpha_min`, `alpha_max`, `t_min`). The tile is
//!   composited once per slot with only that slot's pixels live (each pixel once in all);
//!   per Gaussian the subgroup sums its pixels' `α T` and the subgroups' partials are summed in
//!   shared memory in a fixed order, then written once per (slot, intersection). **No float
//!   atomics** (lavapipe emulates them with compare-and-swap loops), deterministic run to run.
//! * `seg_reduce`: one thread per compact Gaussian walks its intersections in tile order and
//!   emits `(label, Σ weight)` for each distinct label in ascending order — the CPU's
//!   per-`(label, Gaussian)` sum in the CPU's tile order; only the per-tile pixel sums are
//!   associated differently (subgroup tree instead of row-major).
//! * The host turns the per-Gaussian lists into the CSR [`LabelContribs`] (labels ascending,
//!   Gaussians ascending), so `lift` and `associate` consume it unchanged.
//!
//! One submission per layer (zero, accumulate, reduce) and two downloads (the per-Gaussian
//! counts and pairs); the label image, tile lists and offsets are the only per-layer uploads.
//! Bad input (a label image of the wrong size, inconsistent view buffers) is a
//! [`SegmentError::Input`] before anything reaches the device.
//!
//! Measured (release, lavapipe on the 2 shared cores at load 5–6; `figures` in
//! `tests/segment3d_vulkan.rs`): `small`, stand-in model of 14 955 Gaussians, 30 training
//! views, 3 212 ground-truth masks: accumulation of the whole plot 1.2–1.8 s on the CPU,
//! 2.0–3.1 s on lavapipe (0.56–0.62x); per view ~57 ms in `seg_accumulate`, ~6 ms in
//! `seg_reduce`, < 1 ms of host planning, uploads and downloads. Like the splat backend's
//! kernels, lavapipe is slower than the CPU reference here; the kernel is written for GPUs
//! (no float atomics, shared-memory partials, one record per intersection). Passes of 4
//! slots instead of 1 and the CPU's `power` shortcut per subgroup were kept; on this shared
//! machine their effect was within its run-to-run noise (up to 3x between runs).

use std::str::FromStr;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::kernels::{LabelContribs, ViewBuffers, NO_LABEL};
use super::SegmentError;
use wheat3dgs_splat::render::RenderOptions;
use wheat3dgs_splat::tiles::{TileGrid, TILE};
use wheat3dgs_splat::vulkan::context::grid_1d;
use wheat3dgs_splat::vulkan::{shaders, DeviceSelector, GpuBuffer, Kernel, VulkanContext, VulkanError};

/// Where segmentation runs kernel S1 (the contribution accumulation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentBackend {
    /// [`super::kernels::accumulate_labels`], the reference.
    #[default]
    Cpu,
    /// [`VulkanAccumulator`] (falls back to the CPU with a warning when no device exists).
    Vulkan,
}

impl SegmentBackend {
    pub const ALL: [SegmentBackend; 2] = [SegmentBackend::Cpu, SegmentBackend::Vulkan];

    /// The name the CLI and configs take (`cpu`, `vulkan`).
    pub fn name(self) -> &'static str {
        match self {
            SegmentBackend::Cpu => "cpu",
            SegmentBackend::Vulkan => "vulkan",
        }
    }
}

impl FromStr for SegmentBackend {
    type Err = SegmentError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let want = s.trim().to_ascii_lowercase();
        Self::ALL
            .into_iter()
            .find(|b| b.name() == want)
            .ok_or_else(|| SegmentError::Params(format!("backend: expected `cpu` or `vulkan`, found `{s}`")))
    }
}

/// Opens the device `device` picks and creates the pipelines. When no Vulkan loader or no
/// usable device exists and `device` is `auto`, prints a warning and returns `Ok(None)` (the
/// caller uses the CPU), as the trainer does; any other failure is an error.
pub fn open_accumulator(device: &DeviceSelector) -> Result<Option<VulkanAccumulator>, VulkanError> {
    match VulkanContext::new(device) {
        Ok(ctx) => Ok(Some(VulkanAccumulator::new(&ctx)?)),
        Err(e @ (VulkanError::Loader(_) | VulkanError::NoDevice | VulkanError::NoSuitableDevice { .. }))
            if *device == DeviceSelector::Auto =>
        {
            tracing::warn!("{e}; accumulating contributions on the CPU instead");
            Ok(None)
        }
        Err(e) => Err(e),
    }
}

/// The pipelines of kernel S1 on one device.
#[derive(Debug)]
pub struct VulkanAccumulator {
    ctx: VulkanContext,
    accumulate: Kernel,
    reduce: Kernel,
}

/// One view's S0 state on the device (from [`VulkanAccumulator::upload_view`]), plus the host
/// copies the per-layer planning reads.
#[derive(Debug)]
pub struct DeviceView {
    grid: TileGrid,
    /// `[c]`: Gaussian id of compact index `c` (host).
    ids: Vec<u32>,
    /// `[2t..2t+2]` (host copy).
    tile_ranges: Vec<u32>,
    /// `[c..c+2]`: emission slots of compact Gaussian `c` (host copy).
    goff: Vec<u32>,
    /// `[e]`: tile of emission slot `e` (host copy).
    slot_tile: Vec<u32>,
    d_ranges: GpuBuffer,
    d_isect: GpuBuffer,
    d_means2d: GpuBuffer,
    d_conics: GpuBuffer,
    d_opacities: GpuBuffer,
    d_goff: GpuBuffer,
    d_kk: GpuBuffer,
    d_slot_tile: GpuBuffer,
}

impl DeviceView {
    pub fn grid(&self) -> TileGrid {
        self.grid
    }

    /// Number of visible (compact) Gaussians.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// Where the time of one [`VulkanAccumulator::accumulate_timed`] went, milliseconds.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AccumulateTimings {
    /// Host: tile label lists and offsets.
    pub plan_ms: f64,
    /// Buffer creation and uploads.
    pub upload_ms: f64,
    /// GPU time of `seg_accumulate` and `seg_reduce` (0 without timestamp support).
    pub accumulate_ms: f64,
    pub reduce_ms: f64,
    /// The submission, host clock.
    pub run_ms: f64,
    /// Downloads and the conversion to [`LabelContribs`].
    pub download_ms: f64,
}

/// Per-layer plan built on the host: each tile's sorted distinct labels and the record and
/// output offsets they imply.
struct LayerPlan {
    /// `[t..t+2]` range of tile `t` in `tile_labels`.
    lab_off: Vec<u32>,
    tile_labels: Vec<u32>,
    /// `[t]`: first record of tile `t`; `[T]`: the record count.
    tile_base: Vec<u32>,
    /// `[c]`: first output pair of compact Gaussian `c`; `[V]`: the capacity.
    out_off: Vec<u32>,
    /// Every label of the layer, ascending.
    labels: Vec<u32>,
}

/// An inconsistent [`ViewBuffers`].
fn bad(msg: String) -> SegmentError {
    SegmentError::Input(format!("view buffers: {msg}"))
}

fn too_large(name: &str, size: u64, ctx: &VulkanContext) -> VulkanError {
    VulkanError::BufferTooLarge {
        name: name.to_string(),
        size,
        max: ctx.info().max_storage_buffer_range as u64,
    }
}

impl VulkanAccumulator {
    /// Creates the two pipelines on `ctx`.
    pub fn new(ctx: &VulkanContext) -> Result<Self, VulkanError> {
        Ok(Self {
            ctx: ctx.clone(),
            accumulate: ctx.kernel("seg_accumulate", shaders::SEG_ACCUMULATE, 10, 32)?,
            reduce: ctx.kernel("seg_reduce", shaders::SEG_REDUCE, 11, 16)?,
        })
    }

    pub fn context(&self) -> &VulkanContext {
        &self.ctx
    }

    /// Uploads the S0 buffers of one view and lists every compact Gaussian's intersections at
    /// contiguous slots in tile order.
    pub fn upload_view(&self, vb: &ViewBuffers) -> Result<DeviceView, SegmentError> {
        let ctx = &self.ctx;
        let v = vb.len();
        let m = vb.isect.len();
        let nt = vb.grid.num_tiles();
        for (what, len, per) in [
            ("means2d (2 per visible Gaussian)", vb.means2d.len(), 2),
            ("conics (3 per visible Gaussian)", vb.conics.len(), 3),
            ("opacities (visible Gaussians)", vb.opacities.len(), 1),
        ] {
            if len != per * v {
                return Err(bad(format!("{what}: expected {}, found {len}", per * v)));
            }
        }
        if vb.tile_ranges.len() != 2 * nt {
            return Err(bad(format!(
                "tile ranges: expected {} (2 per tile), found {}",
                2 * nt,
                vb.tile_ranges.len()
            )));
        }
        if let Some(&c) = vb.isect.iter().find(|&&c| c as usize >= v) {
            return Err(bad(format!("intersection of compact Gaussian {c}: expected below {v}")));
        }
        let mut goff = vec![0u32; v + 1];
        for &c in &vb.isect {
            goff[c as usize + 1] += 1;
        }
        for c in 0..v {
            goff[c + 1] += goff[c];
        }
        let mut fill: Vec<u32> = goff[..v].to_vec();
        let mut kk = vec![0u32; m];
        let mut slot_tile = vec![0u32; m];
        for t in 0..nt {
            let (s, e) = (vb.tile_ranges[2 * t] as usize, vb.tile_ranges[2 * t + 1] as usize);
            if s > e || e > m {
                return Err(bad(format!("tile range of tile {t}: [{s}, {e}) outside the {m} intersections")));
            }
            for (k, &c) in vb.isect.iter().enumerate().take(e).skip(s) {
                let slot = fill[c as usize] as usize;
                fill[c as usize] += 1;
                kk[slot] = k as u32;
                slot_tile[slot] = t as u32;
            }
        }
        Ok(DeviceView {
            grid: vb.grid,
            ids: vb.ids.clone(),
            d_ranges: ctx.buffer_from("seg tile ranges", &vb.tile_ranges)?,
            d_isect: ctx.buffer_from("seg intersections", &vb.isect)?,
            d_means2d: ctx.buffer_from("seg means2d", &vb.means2d)?,
            d_conics: ctx.buffer_from("seg conics", &vb.conics)?,
            d_opacities: ctx.buffer_from("seg opacities", &vb.opacities)?,
            d_goff: ctx.buffer_from("seg slot offsets", &goff)?,
            d_kk: ctx.buffer_from("seg slot positions", &kk)?,
            d_slot_tile: ctx.buffer_from("seg slot tiles", &slot_tile)?,
            tile_ranges: vb.tile_ranges.clone(),
            goff,
            slot_tile,
        })
    }

    fn plan(&self, view: &DeviceView, labels: &[u32]) -> Result<LayerPlan, VulkanError> {
        let grid = view.grid;
        let w = grid.width as usize;
        let nt = grid.num_tiles();
        let mut lab_off = Vec::with_capacity(nt + 1);
        let mut tile_labels = Vec::new();
        let mut tile_base = Vec::with_capacity(nt + 1);
        let mut slots_of = Vec::with_capacity(nt);
        let mut rec = 0u64;
        let mut slots: Vec<u32> = Vec::with_capacity(TILE as usize * TILE as usize);
        for t in 0..nt as u32 {
            let (x0, x1, y0, y1) = grid.tile_pixels(t);
            slots.clear();
            let mut prev = NO_LABEL;
            for py in y0..y1 {
                for &l in &labels[py as usize * w + x0 as usize..py as usize * w + x1 as usize] {
                    if l != NO_LABEL && l != prev {
                        if let Err(k) = slots.binary_search(&l) {
                            slots.insert(k, l);
                        }
                        prev = l;
                    }
                }
            }
            lab_off.push(tile_labels.len() as u32);
            tile_base.push(rec as u32);
            tile_labels.extend_from_slice(&slots);
            slots_of.push(slots.len() as u32);
            let n = (view.tile_ranges[2 * t as usize + 1] - view.tile_ranges[2 * t as usize]) as u64;
            rec += slots.len() as u64 * n;
            if 4 * rec > self.ctx.info().max_storage_buffer_range as u64 {
                return Err(too_large("seg records", 4 * rec, &self.ctx));
            }
        }
        lab_off.push(tile_labels.len() as u32);
        tile_base.push(rec as u32);
        let v = view.len();
        let mut out_off = Vec::with_capacity(v + 1);
        let mut cap = 0u64;
        for c in 0..v {
            out_off.push(cap as u32);
            for e in view.goff[c]..view.goff[c + 1] {
                cap += slots_of[view.slot_tile[e as usize] as usize] as u64;
            }
        }
        out_off.push(cap as u32);
        if 8 * cap > self.ctx.info().max_storage_buffer_range as u64 {
            return Err(too_large("seg label sums", 8 * cap, &self.ctx));
        }
        let mut all = tile_labels.clone();
        all.sort_unstable();
        all.dedup();
        Ok(LayerPlan { lab_off, tile_labels, tile_base, out_off, labels: all })
    }

    /// Kernel S1 of one label layer on the device: equals
    /// [`super::kernels::accumulate_labels`]`(vb, labels, opts, None)` of the view `view` was
    /// uploaded from, up to float rounding (see the module docs). `labels` is the row-major
    /// label image (`W * H`; [`NO_LABEL`] pixels are skipped).
    pub fn accumulate(
        &self,
        view: &DeviceView,
        labels: &[u32],
        opts: &RenderOptions,
    ) -> Result<LabelContribs, SegmentError> {
        Ok(self.accumulate_timed(view, labels, opts)?.0)
    }

    /// [`Self::accumulate`] with where its time went.
    pub fn accumulate_timed(
        &self,
        view: &DeviceView,
        labels: &[u32],
        opts: &RenderOptions,
    ) -> Result<(LabelContribs, AccumulateTimings), SegmentError> {
        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
        let mut tm = AccumulateTimings::default();
        let t0 = Instant::now();
        opts.validate().map_err(SegmentError::Model)?;
        let grid = view.grid;
        let px = grid.width as usize * grid.height as usize;
        if labels.len() != px {
            return Err(SegmentError::Input(format!(
                "label image: expected {px} labels ({}x{}), found {}",
                grid.width,
                grid.height,
                labels.len()
            )));
        }
        let plan = self.plan(view, labels)?;
        tm.plan_ms = ms(t0);
        let v = view.len();
        let n_rec = *plan.tile_base.last().unwrap_or(&0) as usize;
        let cap = *plan.out_off.last().unwrap_or(&0) as usize;
        if n_rec == 0 || v == 0 {
            return Ok((LabelContribs::from_triplets(Vec::new()), tm));
        }
        let t0 = Instant::now();
        let ctx = &self.ctx;
        let d_labels = ctx.buffer_from("seg labels", labels)?;
        let d_lab_off = ctx.buffer_from("seg tile label offsets", &plan.lab_off)?;
        let d_tile_labels = ctx.buffer_from("seg tile labels", &plan.tile_labels)?;
        let d_tile_base = ctx.buffer_from("seg tile record offsets", &plan.tile_base)?;
        let d_out_off = ctx.buffer_from("seg output offsets", &plan.out_off)?;
        let d_rec = ctx.buffer("seg records", 4 * n_rec as u64)?;
        let d_out = ctx.buffer("seg label sums", 8 * cap as u64)?;
        let d_count = ctx.buffer("seg label counts", 4 * v as u64)?;
        let push_acc = push(&[
            grid.width,
            grid.height,
            grid.tiles_x,
            grid.num_tiles() as u32,
            opts.alpha_min.to_bits(),
            opts.alpha_max.to_bits(),
            opts.t_min.to_bits(),
            0,
        ]);
        let push_red = push(&[v as u32, 0, 0, 0]);
        tm.upload_ms = ms(t0);
        let run = ctx.run(|r| {
            r.fill(&d_rec, 0);
            r.mark("zero");
            r.dispatch(
                &self.accumulate,
                &[
                    &view.d_ranges,
                    &view.d_isect,
                    &view.d_means2d,
                    &view.d_conics,
                    &view.d_opacities,
                    &d_labels,
                    &d_lab_off,
                    &d_tile_labels,
                    &d_tile_base,
                    &d_rec,
                ],
                &push_acc,
                grid_1d(grid.num_tiles() as u32),
            );
            r.mark("accumulate");
            r.dispatch(
                &self.reduce,
                &[
                    &view.d_goff,
                    &view.d_kk,
                    &view.d_slot_tile,
                    &view.d_ranges,
                    &d_lab_off,
                    &d_tile_labels,
                    &d_tile_base,
                    &d_rec,
                    &d_out_off,
                    &d_out,
                    &d_count,
                ],
                &push_red,
                grid_1d(v.div_ceil(64) as u32),
            );
            r.mark("reduce");
        })?;
        tm.run_ms = run.wall_ms;
        for (label, t) in &run.marks {
            match *label {
                "accumulate" => tm.accumulate_ms = *t,
                "reduce" => tm.reduce_ms = *t,
                _ => {}
            }
        }
        let t0 = Instant::now();
        let count: Vec<u32> = ctx.download(&d_count, v)?;
        let pairs: Vec<[u32; 2]> = ctx.download(&d_out, cap)?;
        let out = to_contribs(&plan, &view.ids, &count, &pairs);
        tm.download_ms = ms(t0);
        Ok((out, tm))
    }
}

fn push(words: &[u32]) -> Vec<u8> {
    words.iter().flat_map(|w| w.to_le_bytes()).collect()
}

/// The CSR of per-Gaussian `(label, weight)` lists (compact Gaussians ascending, labels
/// ascending in each): labels ascending, Gaussian ids ascending under each.
fn to_contribs(plan: &LayerPlan, ids: &[u32], count: &[u32], pairs: &[[u32; 2]]) -> LabelContribs {
    let nl = plan.labels.len();
    let slot = |l: u32| plan.labels.binary_search(&l).unwrap_or(nl);
    let mut per = vec![0usize; nl + 1];
    let each = |f: &mut dyn FnMut(usize, u32, f32)| {
        for (c, &n) in count.iter().enumerate() {
            let o = plan.out_off[c] as usize;
            for p in &pairs[o..o + n as usize] {
                f(c, p[0], f32::from_bits(p[1]));
            }
        }
    };
    each(&mut |_, l, _| per[slot(l)] += 1);
    let mut out = LabelContribs::default();
    let mut start = vec![0usize; nl + 1];
    let mut total = 0;
    for k in 0..nl {
        start[k] = total;
        if per[k] > 0 {
            out.labels.push(plan.labels[k]);
            out.offsets.push(total);
        }
        total += per[k];
    }
    out.offsets.push(total);
    out.ids = vec![0; total];
    out.weights = vec![0.0; total];
    each(&mut |c, l, wgt| {
        let k = slot(l);
        if k < nl {
            out.ids[start[k]] = ids[c];
            out.weights[start[k]] = wgt;
            start[k] += 1;
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backend_names_parse_and_bad_ones_are_refused() {
        assert_eq!("cpu".parse::<SegmentBackend>().unwrap(), SegmentBackend::Cpu);
        assert_eq!(" Vulkan ".parse::<SegmentBackend>().unwrap(), SegmentBackend::Vulkan);
        assert_eq!(SegmentBackend::default(), SegmentBackend::Cpu);
        let e = "cuda".parse::<SegmentBackend>().unwrap_err().to_string();
        assert!(e.contains("backend") && e.contains("cpu") && e.contains("`cuda`"), "{e}");
        for b in SegmentBackend::ALL {
            assert_eq!(b.name().parse::<SegmentBackend>().unwrap(), b);
        }
    }

    #[test]
    fn per_gaussian_lists_become_the_label_major_csr() {
        let plan = LayerPlan {
            lab_off: vec![],
            tile_labels: vec![],
            tile_base: vec![],
            out_off: vec![0, 3, 3, 5],
            labels: vec![0, 2, 7, 300],
        };
        let ids = [4, 9, 11];
        let count = [2, 0, 2];
        let f = |x: f32| x.to_bits();
        let pairs = [[0, f(0.5)], [7, f(1.5)], [99, 0], [0, f(2.0)], [300, f(0.25)]];
        let c = to_contribs(&plan, &ids, &count, &pairs);
        let want =
            LabelContribs::from_triplets(vec![(0, 4, 0.5), (7, 4, 1.5), (0, 11, 2.0), (300, 11, 0.25)]);
        assert_eq!(c, want);
        assert_eq!(c.labels, vec![0, 7, 300], "label 2 has no Gaussian and is left out");
        let empty = to_contribs(&plan, &[], &[], &[]);
        assert_eq!(empty, LabelContribs::from_triplets(Vec::new()));
    }
}
