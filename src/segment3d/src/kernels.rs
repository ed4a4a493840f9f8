//! The segmentation kernels of the CPU reference: per-view renderer state on flat buffers and the
//! three compositing kernels that read it. Each is written as the GPU kernel it ports to (one
//! workgroup per 16x16 tile, one thread per pixel) and composites **exactly** like
//! [`wheat3dgs_splat::raster`] (same pixel centres, `power`, `alpha_min` / `alpha_max` / `t_min`
//! rules, same order of Gaussians), so a Vulkan version reuses the stage 1–4 buffers of the
//! splat backend unchanged and adds only these kernels.
//!
//! | kernel | CPU function | reads | writes |
//! |---|---|---|---|
//! | S0 compact | [`ViewBuffers::new`] | stages 1–4 of [`wheat3dgs_splat`] | `ids[V]`, `means2d[V*2]`, `conics[V*3]`, `opacities[V]`, `extents[V*2]`, `tile_ranges[T*2]`, `isect[M]` (compact indices) |
//! | S1 label accumulation | [`accumulate_labels`] | S0, `labels[H*W]` (u32, [`NO_LABEL`] = skip) | per tile, per (label slot, intersection) weight sums; reduced to [`LabelContribs`] |
//! | S2 selection alpha | [`render_selection`] | S0, `selected[N]` (u8), a tile rectangle | `alpha[h*w]` of the rectangle: `Σ_{i selected} α_i T_i` |
//! | S3 instance labels | [`render_instance_labels`] | S0, `instance[N]` (u32, 0 = none) | `labels[H*W]`: the instance whose weight exceeds a threshold, else 0 |
//!
//! **S0** keeps, per view, only the Gaussians that survived culling and touch a tile (`V` of
//! them, in Gaussian order, so `ids` is sorted and a Gaussian is found by binary search), with
//! the sorted intersections re-indexed to those compact indices. It is what association needs
//! to render a selection into any training view without re-projecting the model.
//!
//! **S1** is the FlashSplat quantity: for every pixel with label `l` and every Gaussian `i`
//! composited there, `A_l[i] += α_i T_i`. A tile first lists its distinct labels (sorted; a
//! tile rarely holds more than a few) and keeps one accumulator per (label slot, intersection of
//! the tile's range) — the layout of the splat backward pass's per-intersection gradient slices
//! ([`wheat3dgs_splat::raster::rasterize_backward`]). Pixels are visited in row-major order inside
//! the tile, so each accumulator is summed in a fixed order; the per-tile results are then
//! reduced by a stable sort on `(label, Gaussian)` whose runs are summed in tile order. The
//! result therefore does not depend on the number of threads (tested). On the GPU the slot
//! accumulators live in shared memory (a tile with more labels than fit runs extra passes over
//! its slots) and the reduction is a segmented sort + sum, as for the gradients.
//!
//! **S2** is the rendering of a binary selection (`x_k = W_k` in eq. 1 of the paper): the
//! "alpha" of the selected Gaussians with every Gaussian still occluding. Only tiles inside the
//! rectangle are composited — association renders a head into a view restricted to the box of
//! its projected Gaussians.
//!
//! **S3** renders an instance-labelled model: per pixel the weights of each instance are summed
//! (a pixel sees few instances; a short list per thread) and the pixel takes the instance whose
//! weight exceeds `threshold` (at most one can exceed 0.5, since the weights sum to at most 1).

use rayon::prelude::*;

use wheat3dgs_splat::camera::SplatCamera;
use wheat3dgs_splat::model::Gaussians;
use wheat3dgs_splat::project::project;
use wheat3dgs_splat::render::{RenderError, RenderOptions};
use wheat3dgs_splat::tiles::{intersect, TileGrid, TILE};

/// Label of a pixel that S1 skips.
pub const NO_LABEL: u32 = u32::MAX;

/// Per-view renderer state (kernel S0): the visible Gaussians' stage-1 outputs and the sorted
/// tile intersections, re-indexed to compact indices.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewBuffers {
    pub grid: TileGrid,
    /// `[c]`: Gaussian id of compact index `c` (ascending).
    pub ids: Vec<u32>,
    /// `[2c..2c+2]`: projected mean, pixels.
    pub means2d: Vec<f32>,
    /// `[3c..3c+3]`: conic `(a, b, c)`.
    pub conics: Vec<f32>,
    /// `[c]`: opacity.
    pub opacities: Vec<f32>,
    /// `[2c..2c+2]`: half-extents of the `alpha_min` ellipse's box, pixels.
    pub extents: Vec<f32>,
    /// `[2t..2t+2]`: `[start, end)` of tile `t` in `isect`.
    pub tile_ranges: Vec<u32>,
    /// Compact index of each sorted intersection (tile-major, depth order inside a tile).
    pub isect: Vec<u32>,
}

/// An inclusive rectangle of tiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileRect {
    pub tx0: u32,
    pub ty0: u32,
    pub tx1: u32,
    pub ty1: u32,
}

impl TileRect {
    /// Every tile of `grid`.
    pub fn full(grid: &TileGrid) -> Self {
        Self { tx0: 0, ty0: 0, tx1: grid.tiles_x - 1, ty1: grid.tiles_y - 1 }
    }

    /// The tiles holding pixels `[x0, x1] x [y0, y1]` (inclusive, clipped to the image).
    pub fn covering(grid: &TileGrid, x0: u32, y0: u32, x1: u32, y1: u32) -> Self {
        let cx = |x: u32| x.min(grid.width - 1) / TILE;
        let cy = |y: u32| y.min(grid.height - 1) / TILE;
        Self { tx0: cx(x0), ty0: cy(y0), tx1: cx(x1), ty1: cy(y1) }
    }

    /// The smallest rectangle holding both.
    pub fn union(self, o: TileRect) -> Self {
        Self {
            tx0: self.tx0.min(o.tx0),
            ty0: self.ty0.min(o.ty0),
            tx1: self.tx1.max(o.tx1),
            ty1: self.ty1.max(o.ty1),
        }
    }

    /// Pixel rectangle `(x0, y0, width, height)` of these tiles in `grid`.
    pub fn pixels(&self, grid: &TileGrid) -> (u32, u32, u32, u32) {
        let x0 = self.tx0 * TILE;
        let y0 = self.ty0 * TILE;
        let x1 = ((self.tx1 + 1) * TILE).min(grid.width);
        let y1 = ((self.ty1 + 1) * TILE).min(grid.height);
        (x0, y0, x1 - x0, y1 - y0)
    }

    pub fn num_tiles(&self) -> usize {
        (self.tx1 - self.tx0 + 1) as usize * (self.ty1 - self.ty0 + 1) as usize
    }
}

impl ViewBuffers {
    /// Runs stages 1–4 of the splat renderer for `cam` and compacts them (kernel S0). Checks the
    /// model, camera and options like [`wheat3dgs_splat::render::render`].
    pub fn new(g: &Gaussians, cam: &SplatCamera, opts: &RenderOptions) -> Result<Self, RenderError> {
        g.validate()?;
        cam.validate()?;
        opts.validate()?;
        let grid = TileGrid::new(cam.width, cam.height);
        let p = project(g, cam, opts);
        let is = intersect(&p, &grid, opts.alpha_min);
        let n = g.len();
        let mut compact = vec![u32::MAX; n];
        let mut ids = Vec::new();
        for i in 0..n {
            if is.tiles_touched[i] > 0 {
                compact[i] = ids.len() as u32;
                ids.push(i as u32);
            }
        }
        let v = ids.len();
        let (mut means2d, mut conics, mut opacities, mut extents) = (
            Vec::with_capacity(2 * v),
            Vec::with_capacity(3 * v),
            Vec::with_capacity(v),
            Vec::with_capacity(2 * v),
        );
        for &i in &ids {
            let i = i as usize;
            means2d.extend_from_slice(&p.means2d[2 * i..2 * i + 2]);
            conics.extend_from_slice(&p.conics[3 * i..3 * i + 3]);
            opacities.push(p.opacities[i]);
            extents.extend_from_slice(&p.extents[2 * i..2 * i + 2]);
        }
        let isect = is.gaussian_ids.iter().map(|&i| compact[i as usize]).collect();
        Ok(Self { grid, ids, means2d, conics, opacities, extents, tile_ranges: is.tile_ranges, isect })
    }

    /// Number of visible Gaussians.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        4 * (self.ids.len() * 9 + self.tile_ranges.len() + self.isect.len())
    }

    /// The tiles the `alpha_min` boxes of `ids` (sorted Gaussian ids) touch; `None` when none of
    /// them is visible here.
    pub fn bounding_tiles(&self, ids: &[u32]) -> Option<TileRect> {
        let (w, h) = (self.grid.width as f32, self.grid.height as f32);
        let mut rect: Option<TileRect> = None;
        // Merge-join two ascending lists.
        let (mut a, mut b) = (0usize, 0usize);
        while a < ids.len() && b < self.ids.len() {
            match ids[a].cmp(&self.ids[b]) {
                std::cmp::Ordering::Less => a += 1,
                std::cmp::Ordering::Greater => b += 1,
                std::cmp::Ordering::Equal => {
                    let (mx, my) = (self.means2d[2 * b], self.means2d[2 * b + 1]);
                    let (ex, ey) = (self.extents[2 * b], self.extents[2 * b + 1]);
                    let x0 = (mx - ex - 0.5).ceil().clamp(0.0, w - 1.0) as u32;
                    let x1 = (mx + ex - 0.5).floor().clamp(0.0, w - 1.0) as u32;
                    let y0 = (my - ey - 0.5).ceil().clamp(0.0, h - 1.0) as u32;
                    let y1 = (my + ey - 0.5).floor().clamp(0.0, h - 1.0) as u32;
                    if x0 <= x1 && y0 <= y1 {
                        let r = TileRect::covering(&self.grid, x0, y0, x1, y1);
                        rect = Some(rect.map_or(r, |q| q.union(r)));
                    }
                    a += 1;
                    b += 1;
                }
            }
        }
        rect
    }

    fn range(&self, t: usize) -> std::ops::Range<usize> {
        self.tile_ranges[2 * t] as usize..self.tile_ranges[2 * t + 1] as usize
    }
}

/// One Gaussian of a tile as the compositor reads it (the GPU's shared-memory batch entry).
#[derive(Clone, Copy)]
struct Entry {
    mx: f32,
    my: f32,
    ca: f32,
    cb: f32,
    cc: f32,
    op: f32,
    skip_below: f32,
    /// Gaussian id.
    id: u32,
}

fn gather(vb: &ViewBuffers, t: usize, alpha_min: f32) -> Vec<Entry> {
    vb.isect[vb.range(t)]
        .iter()
        .map(|&c| {
            let c = c as usize;
            let op = vb.opacities[c];
            Entry {
                mx: vb.means2d[2 * c],
                my: vb.means2d[2 * c + 1],
                ca: vb.conics[3 * c],
                cb: vb.conics[3 * c + 1],
                cc: vb.conics[3 * c + 2],
                op,
                skip_below: wheat3dgs_splat::raster::skip_below(alpha_min, op),
                id: vb.ids[c],
            }
        })
        .collect()
}

/// Front-to-back compositing of pixel `(px, py)` with exactly the rules of `splat::raster`;
/// calls `f(j, weight)` for every composited Gaussian `j` (position in the tile's batch).
#[inline]
fn composite(b: &[Entry], px: u32, py: u32, opts: &RenderOptions, mut f: impl FnMut(usize, f32)) {
    let (fx, fy) = (px as f32 + 0.5, py as f32 + 0.5);
    let mut t = 1.0f32;
    for (j, e) in b.iter().enumerate() {
        let dx = e.mx - fx;
        let dy = e.my - fy;
        let power = -0.5 * (e.ca * dx * dx + e.cc * dy * dy) - e.cb * dx * dy;
        if power > 0.0 || power < e.skip_below {
            continue;
        }
        let alpha = (e.op * power.exp()).min(opts.alpha_max);
        if alpha < opts.alpha_min {
            continue;
        }
        let next_t = t * (1.0 - alpha);
        if next_t < opts.t_min {
            break;
        }
        f(j, alpha * t);
        t = next_t;
    }
}

/// Output of S1: for each label (ascending), the Gaussians (ascending) with their summed
/// weights, CSR-style.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LabelContribs {
    /// Distinct labels, ascending.
    pub labels: Vec<u32>,
    /// `[k..k+2]` of label `k`: `[start, end)` into `ids` / `weights`.
    pub offsets: Vec<usize>,
    pub ids: Vec<u32>,
    pub weights: Vec<f32>,
}

impl LabelContribs {
    /// Gaussians and weights of label `label` (empty slices when absent).
    pub fn get(&self, label: u32) -> (&[u32], &[f32]) {
        match self.labels.binary_search(&label) {
            Ok(k) => {
                let r = self.offsets[k]..self.offsets[k + 1];
                (&self.ids[r.clone()], &self.weights[r])
            }
            Err(_) => (&[], &[]),
        }
    }

    /// Builds the CSR from `(label, id, weight)` triplets: a stable sort on `(label, id)`, each
    /// run summed in the triplets' order.
    pub fn from_triplets(mut t: Vec<(u32, u32, f32)>) -> Self {
        t.sort_by_key(|&(l, i, _)| (l, i));
        let mut out = LabelContribs::default();
        let mut k = 0;
        while k < t.len() {
            let (l, i, _) = t[k];
            if out.labels.last() != Some(&l) {
                out.labels.push(l);
                out.offsets.push(out.ids.len());
            }
            let mut s = 0.0f32;
            while k < t.len() && t[k].0 == l && t[k].1 == i {
                s += t[k].2;
                k += 1;
            }
            out.ids.push(i);
            out.weights.push(s);
        }
        out.offsets.push(out.ids.len());
        out
    }
}

/// Kernel S1 over the tiles of `rect` (every tile when `None`): per label, the summed `α T` of
/// every Gaussian over the pixels with that label. `labels` is the row-major label image
/// (`W * H`; [`NO_LABEL`] pixels are skipped). Parallel over tiles, deterministic.
pub fn accumulate_labels(
    vb: &ViewBuffers,
    labels: &[u32],
    opts: &RenderOptions,
    rect: Option<TileRect>,
) -> LabelContribs {
    let grid = vb.grid;
    debug_assert_eq!(labels.len(), grid.width as usize * grid.height as usize);
    let rect = rect.unwrap_or_else(|| TileRect::full(&grid));
    let tiles: Vec<u32> = (rect.ty0..=rect.ty1)
        .flat_map(|ty| (rect.tx0..=rect.tx1).map(move |tx| ty * grid.tiles_x + tx))
        .collect();
    let per_tile: Vec<Vec<(u32, u32, f32)>> =
        tiles.par_iter().map(|&t| accumulate_tile(vb, t, labels, opts)).collect();
    LabelContribs::from_triplets(per_tile.concat())
}

/// S1 for one tile: `(label, Gaussian id, weight)` in (label, batch position) order.
fn accumulate_tile(vb: &ViewBuffers, t: u32, labels: &[u32], opts: &RenderOptions) -> Vec<(u32, u32, f32)> {
    let grid = vb.grid;
    let w = grid.width as usize;
    let (x0, x1, y0, y1) = grid.tile_pixels(t);
    // The tile's distinct labels (sorted).
    let mut slots: Vec<u32> = Vec::new();
    for py in y0..y1 {
        for px in x0..x1 {
            let l = labels[py as usize * w + px as usize];
            if l != NO_LABEL {
                if let Err(k) = slots.binary_search(&l) {
                    slots.insert(k, l);
                }
            }
        }
    }
    if slots.is_empty() {
        return Vec::new();
    }
    let batch = gather(vb, t as usize, opts.alpha_min);
    if batch.is_empty() {
        return Vec::new();
    }
    let n = batch.len();
    let mut acc = vec![0.0f32; slots.len() * n];
    for py in y0..y1 {
        for px in x0..x1 {
            let l = labels[py as usize * w + px as usize];
            if l == NO_LABEL {
                continue;
            }
            let s = slots.binary_search(&l).unwrap_or(0);
            let row = &mut acc[s * n..(s + 1) * n];
            composite(&batch, px, py, opts, |j, wgt| row[j] += wgt);
        }
    }
    let mut out = Vec::new();
    for (s, &l) in slots.iter().enumerate() {
        for (j, e) in batch.iter().enumerate() {
            let v = acc[s * n + j];
            if v > 0.0 {
                out.push((l, e.id, v));
            }
        }
    }
    out
}

/// Kernel S2: `Σ_{i selected} α_i T_i` over the pixels of `rect`, row-major over the
/// rectangle's pixels (see [`TileRect::pixels`]). `selected[id]` marks Gaussian `id` (length N
/// of the model). Sequential over tiles (callers run views in parallel).
pub fn render_selection(
    vb: &ViewBuffers,
    selected: &[bool],
    opts: &RenderOptions,
    rect: TileRect,
) -> Vec<f32> {
    let grid = vb.grid;
    let (rx, ry, rw, rh) = rect.pixels(&grid);
    let mut out = vec![0.0f32; rw as usize * rh as usize];
    for ty in rect.ty0..=rect.ty1 {
        for tx in rect.tx0..=rect.tx1 {
            let t = ty * grid.tiles_x + tx;
            let range = vb.range(t as usize);
            // A tile without selected Gaussians renders zero: skip it.
            if !vb.isect[range].iter().any(|&c| selected[vb.ids[c as usize] as usize]) {
                continue;
            }
            let batch = gather(vb, t as usize, opts.alpha_min);
            let sel: Vec<bool> = batch.iter().map(|e| selected[e.id as usize]).collect();
            let (x0, x1, y0, y1) = grid.tile_pixels(t);
            for py in y0..y1 {
                for px in x0..x1 {
                    let mut a = 0.0f32;
                    composite(&batch, px, py, opts, |j, wgt| {
                        if sel[j] {
                            a += wgt;
                        }
                    });
                    out[(py - ry) as usize * rw as usize + (px - rx) as usize] = a;
                }
            }
        }
    }
    out
}

/// Kernel S3: the instance label image (`W * H`, row-major) of a model whose Gaussian `id` has
/// instance `instance[id]` (0 = none): each pixel takes the instance whose summed weight
/// exceeds `threshold` (the largest such; 0 if none). Parallel over rows of tiles.
pub fn render_instance_labels(
    vb: &ViewBuffers,
    instance: &[u32],
    opts: &RenderOptions,
    threshold: f32,
) -> Vec<u32> {
    let grid = vb.grid;
    let w = grid.width as usize;
    let rows = TILE as usize * w;
    let mut out = vec![0u32; w * grid.height as usize];
    out.par_chunks_mut(rows).enumerate().for_each(|(ty, chunk)| {
        let mut sums: Vec<(u32, f32)> = Vec::new();
        for tx in 0..grid.tiles_x {
            let t = ty as u32 * grid.tiles_x + tx;
            let range = vb.range(t as usize);
            if !vb.isect[range].iter().any(|&c| instance[vb.ids[c as usize] as usize] != 0) {
                continue;
            }
            let batch = gather(vb, t as usize, opts.alpha_min);
            let inst: Vec<u32> = batch.iter().map(|e| instance[e.id as usize]).collect();
            let (x0, x1, y0, y1) = grid.tile_pixels(t);
            for py in y0..y1 {
                for px in x0..x1 {
                    sums.clear();
                    composite(&batch, px, py, opts, |j, wgt| {
                        let l = inst[j];
                        if l != 0 {
                            match sums.iter_mut().find(|(k, _)| *k == l) {
                                Some(e) => e.1 += wgt,
                                None => sums.push((l, wgt)),
                            }
                        }
                    });
                    let best = sums
                        .iter()
                        .filter(|&&(_, s)| s > threshold)
                        .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
                        .map_or(0, |&(l, _)| l);
                    chunk[(py as usize - ty * TILE as usize) * w + px as usize] = best;
                }
            }
        }
    });
    out
}

/// Kernel S4: the median depth image (`W * H`, row-major) of the view: at each pixel, the
/// camera-space depth `depth[id]` of the Gaussian whose contribution takes the accumulated
/// opacity `Σ αᵢ Tᵢ` to 0.5 or more, `+∞` where it stays below (nothing opaque there).
/// `depth[id]` is indexed by the model's Gaussian id. Parallel over rows of tiles.
pub fn render_median_depth(vb: &ViewBuffers, depth: &[f32], opts: &RenderOptions) -> Vec<f32> {
    let grid = vb.grid;
    let w = grid.width as usize;
    let rows = TILE as usize * w;
    let mut out = vec![f32::INFINITY; w * grid.height as usize];
    out.par_chunks_mut(rows).enumerate().for_each(|(ty, chunk)| {
        for tx in 0..grid.tiles_x {
            let t = ty as u32 * grid.tiles_x + tx;
            if vb.range(t as usize).is_empty() {
                continue;
            }
            let batch = gather(vb, t as usize, opts.alpha_min);
            let (x0, x1, y0, y1) = grid.tile_pixels(t);
            for py in y0..y1 {
                for px in x0..x1 {
                    let mut acc = 0.0f32;
                    let mut d = f32::INFINITY;
                    composite(&batch, px, py, opts, |j, wgt| {
                        if acc < 0.5 {
                            acc += wgt;
                            if acc >= 0.5 {
                                d = depth[batch[j].id as usize];
                            }
                        }
                    });
                    chunk[(py as usize - ty * TILE as usize) * w + px as usize] = d;
                }
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use wheat3dgs_core::geometry::{Intrinsics, Pose};
    use wheat3dgs_splat::model::{inverse_sigmoid, Gaussian};
    use wheat3dgs_splat::render::render;
    use wheat3dgs_splat::sh::rgb_to_sh_dc;

    /// Random Gaussians in front of an oblique camera, colour 1 for the selected ones, 0 else.
    fn scene(n: usize, seed: u64) -> (Gaussians, Vec<bool>, SplatCamera) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut g = Gaussians::default();
        let mut sel = Vec::new();
        for _ in 0..n {
            let s: bool = rng.gen_bool(0.4);
            let mut one = Gaussian {
                position: [rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5), rng.gen_range(-0.3..0.3)],
                log_scale: [rng.gen_range(-4.0..-2.5), rng.gen_range(-4.0..-2.5), rng.gen_range(-4.0..-2.5)],
                rotation: [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.3, rng.gen_range(-1.0..1.0)],
                opacity_logit: inverse_sigmoid(rng.gen_range(0.05..0.99)),
                ..Default::default()
            };
            let c = if s { 1.0 } else { 0.0 };
            for ch in 0..3 {
                one.sh[ch] = rgb_to_sh_dc(c);
            }
            g.push(&one);
            sel.push(s);
        }
        let k = Intrinsics::from_hfov(75, 53, 60.0);
        let pose = Pose::look_at(Vector3::new(0.4, -1.6, 1.0), Vector3::new(0.0, 0.0, 0.0), Vector3::z());
        (g, sel, SplatCamera::new(&k, &pose).unwrap())
    }

    fn opts() -> RenderOptions {
        RenderOptions { sh_degree: 0, ..Default::default() }
    }

    #[test]
    fn selection_alpha_equals_reference_render_of_a_binary_colour() {
        let (g, sel, cam) = scene(400, 1);
        let o = opts();
        let r = render(&g, &cam, &o).unwrap();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let full = TileRect::full(&vb.grid);
        let a = render_selection(&vb, &sel, &o, full);
        let mut worst = 0.0f32;
        for (p, &v) in a.iter().enumerate() {
            worst = worst.max((v - r.image()[3 * p]).abs());
        }
        // The reference composites colour 0.5 + C0 * dc, which is 1.0 to within 1 ulp.
        assert!(worst < 1e-5, "max |selection - reference| = {worst}");
        // All selected: 1 - final transmittance of the reference.
        let all = vec![true; g.len()];
        let a = render_selection(&vb, &all, &o, full);
        for (p, &v) in a.iter().enumerate() {
            assert!((v - (1.0 - r.raster.final_t[p])).abs() < 1e-5, "pixel {p}");
        }
    }

    #[test]
    fn a_rectangle_renders_the_same_pixels_as_the_full_image() {
        let (g, sel, cam) = scene(300, 2);
        let o = opts();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let full = render_selection(&vb, &sel, &o, TileRect::full(&vb.grid));
        let rect = TileRect { tx0: 1, ty0: 1, tx1: 3, ty1: 2 };
        let part = render_selection(&vb, &sel, &o, rect);
        let (x0, y0, w, h) = rect.pixels(&vb.grid);
        assert_eq!((x0, y0, w, h), (16, 16, 48, 32));
        for y in 0..h {
            for x in 0..w {
                let fw = vb.grid.width;
                assert_eq!(part[(y * w + x) as usize], full[((y0 + y) * fw + x0 + x) as usize]);
            }
        }
    }

    #[test]
    fn label_sums_match_per_pixel_selection_renders_and_are_thread_independent() {
        let (g, _, cam) = scene(300, 3);
        let o = opts();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let (w, h) = (vb.grid.width, vb.grid.height);
        // Three labels in stripes, a hole of skipped pixels.
        let labels: Vec<u32> = (0..w * h)
            .map(|p| {
                let (x, y) = (p % w, p / w);
                if (20..30).contains(&x) && (10..20).contains(&y) {
                    NO_LABEL
                } else {
                    x * 3 / w
                }
            })
            .collect();
        let c = accumulate_labels(&vb, &labels, &o, None);
        assert_eq!(c.labels, vec![0, 1, 2]);
        // Sum over all labels and Gaussians = sum over labelled pixels of (1 - T).
        let all = vec![true; g.len()];
        let a = render_selection(&vb, &all, &o, TileRect::full(&vb.grid));
        let want: f64 = a.iter().zip(&labels).filter(|(_, &l)| l != NO_LABEL).map(|(&v, _)| v as f64).sum();
        let got: f64 = c.weights.iter().map(|&v| v as f64).sum();
        assert!((got - want).abs() < 1e-3 * want.max(1.0), "got {got}, want {want}");
        // One Gaussian's weight on label 1 = its selection render summed over label-1 pixels.
        let (ids, ws) = c.get(1);
        let k = ids.len() / 2;
        let mut one = vec![false; g.len()];
        one[ids[k] as usize] = true;
        let a1 = render_selection(&vb, &one, &o, TileRect::full(&vb.grid));
        let want1: f32 = a1.iter().zip(&labels).filter(|(_, &l)| l == 1).map(|(&v, _)| v).sum();
        assert!((ws[k] - want1).abs() < 1e-4 * want1.max(1.0), "{} vs {want1}", ws[k]);
        // Deterministic across thread counts.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let c1 = pool.install(|| accumulate_labels(&vb, &labels, &o, None));
        assert_eq!(c, c1);
    }

    #[test]
    fn instance_labels_take_the_majority_instance() {
        let (g, sel, cam) = scene(300, 4);
        let o = opts();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let inst: Vec<u32> = sel.iter().map(|&s| if s { 7 } else { 0 }).collect();
        let labels = render_instance_labels(&vb, &inst, &o, 0.5);
        let a = render_selection(&vb, &sel, &o, TileRect::full(&vb.grid));
        for (p, (&l, &v)) in labels.iter().zip(&a).enumerate() {
            assert_eq!(l == 7, v > 0.5, "pixel {p}: alpha {v}");
        }
        assert!(labels.contains(&7) && labels.contains(&0));
    }

    #[test]
    fn bounding_tiles_cover_every_pixel_a_selection_reaches() {
        let (g, _, cam) = scene(200, 5);
        let o = opts();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let pick: Vec<u32> = vb.ids.iter().copied().step_by(37).take(3).collect();
        let rect = vb.bounding_tiles(&pick).unwrap();
        let mut sel = vec![false; g.len()];
        for &i in &pick {
            sel[i as usize] = true;
        }
        let full = render_selection(&vb, &sel, &o, TileRect::full(&vb.grid));
        let (x0, y0, w, h) = rect.pixels(&vb.grid);
        for (p, &v) in full.iter().enumerate() {
            let (x, y) = (p as u32 % vb.grid.width, p as u32 / vb.grid.width);
            let inside = x >= x0 && x < x0 + w && y >= y0 && y < y0 + h;
            assert!(inside || v == 0.0, "pixel ({x}, {y}) outside the box has alpha {v}");
        }
        assert_eq!(vb.bounding_tiles(&[]), None);
    }
}
