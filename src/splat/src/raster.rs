//! Stage 5 (one GPU workgroup per tile, one thread per pixel): front-to-back compositing, and
//! its backward (stage 6, back to front from the final transmittance, as the reference).
//!
//! Per pixel (centre `(px + 0.5, py + 0.5)`), over the tile's depth-sorted Gaussians:
//! `d = mean2d - pixel`, `power = -0.5 (a dx² + c dy²) - b dx dy` (skipped if `> 0`),
//! `alpha = min(alpha_max, opacity · exp(power))` (skipped if `< alpha_min`); if
//! `T · (1 - alpha) < t_min` compositing stops *before* this Gaussian; otherwise
//! `C += colour · alpha · T`, `T *= 1 - alpha`. Output `C + T · background`, the final `T`, and
//! `n_contrib` = 1-based position in the tile's range of the last Gaussian composited (the
//! backward pass walks `n_contrib - 1 .. 0`).
//!
//! Backward follows the reference (`renderCUDA` backward) with one deliberate difference: where
//! `opacity · G` exceeds `alpha_max` the clamped alpha has zero derivative, so no gradient flows
//! to opacity, mean or conic through it (as gsplat; the reference passes `G` regardless).
//!
//! Determinism: tiles write disjoint pixels; in the backward pass every tile accumulates into
//! its own slice of per-intersection gradients (pixels in row-major order), and those are
//! summed into per-Gaussian gradients sequentially in sorted-intersection order, so results do
//! not depend on the number of threads.

use rayon::prelude::*;

use super::project::{Projected, ProjectedGrads};
use super::render::RenderOptions;
use super::tiles::{Intersections, TileGrid, TILE};

/// Output of stage 5.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RasterOutput {
    /// `[3 (y W + x) + c]`: RGB, row-major, interleaved.
    pub image: Vec<f32>,
    /// `[y W + x]`: transmittance after the last composited Gaussian.
    pub final_t: Vec<f32>,
    /// `[y W + x]`: see the module docs.
    pub n_contrib: Vec<u32>,
}

/// One Gaussian of a tile, as the rasterizer reads it (the GPU's shared-memory batch entry).
#[derive(Clone, Copy)]
struct Entry {
    mx: f32,
    my: f32,
    ca: f32,
    cb: f32,
    cc: f32,
    op: f32,
    /// `ln(alpha_min / opacity) - SKIP_MARGIN`: below this power, alpha is certainly below
    /// `alpha_min`, so the exact test can be skipped (a CPU shortcut that changes no result).
    skip_below: f32,
    col: [f32; 3],
}

/// Margin (in `power`, i.e. log alpha) of the shortcut test; f32 `exp` is accurate to ~1e-7
/// relative, so 1e-3 keeps the shortcut strictly inside the region the exact test rejects.
const SKIP_MARGIN: f32 = 1e-3;

/// The power below which a Gaussian of opacity `op` certainly contributes less than
/// `alpha_min` (`ln(alpha_min / op) - SKIP_MARGIN`; `-inf` when `alpha_min` is 0): the CPU
/// shortcut of every compositing loop (the renderer here, the segmentation kernels).
pub fn skip_below(alpha_min: f32, op: f32) -> f32 {
    if alpha_min > 0.0 {
        (alpha_min / op).ln() - SKIP_MARGIN
    } else {
        f32::NEG_INFINITY
    }
}

impl Entry {
    /// `(dx, dy, power)` at pixel centre `(fx, fy)`.
    #[inline]
    fn power(&self, fx: f32, fy: f32) -> (f32, f32, f32) {
        let dx = self.mx - fx;
        let dy = self.my - fy;
        (dx, dy, -0.5 * (self.ca * dx * dx + self.cc * dy * dy) - self.cb * dx * dy)
    }
}

/// The tile's Gaussians in depth order.
fn gather_tile(p: &Projected, isect: &Intersections, t: usize, alpha_min: f32) -> Vec<Entry> {
    isect.gaussian_ids[isect.range(t)]
        .iter()
        .map(|&i| {
            let i = i as usize;
            let op = p.opacities[i];
            Entry {
                mx: p.means2d[2 * i],
                my: p.means2d[2 * i + 1],
                ca: p.conics[3 * i],
                cb: p.conics[3 * i + 1],
                cc: p.conics[3 * i + 2],
                op,
                skip_below: skip_below(alpha_min, op),
                col: [p.colors[3 * i], p.colors[3 * i + 1], p.colors[3 * i + 2]],
            }
        })
        .collect()
}

/// Stage 5: rasterize every tile (rayon over rows of tiles).
pub fn rasterize(
    p: &Projected,
    isect: &Intersections,
    grid: &TileGrid,
    opts: &RenderOptions,
) -> RasterOutput {
    let (w, h) = (grid.width as usize, grid.height as usize);
    let mut out =
        RasterOutput { image: vec![0.0; 3 * w * h], final_t: vec![0.0; w * h], n_contrib: vec![0; w * h] };
    let rows = TILE as usize * w;
    out.image
        .par_chunks_mut(3 * rows)
        .zip(out.final_t.par_chunks_mut(rows))
        .zip(out.n_contrib.par_chunks_mut(rows))
        .enumerate()
        .for_each(|(ty, ((img, tr), nc))| {
            for tx in 0..grid.tiles_x {
                let t = ty as u32 * grid.tiles_x + tx;
                let batch = gather_tile(p, isect, t as usize, opts.alpha_min);
                let (x0, x1, y0, y1) = grid.tile_pixels(t);
                for py in y0..y1 {
                    for px in x0..x1 {
                        let local = (py - y0) as usize * w + px as usize;
                        let (c, tf, n) = composite(&batch, px, py, opts);
                        img[3 * local..3 * local + 3].copy_from_slice(&c);
                        tr[local] = tf;
                        nc[local] = n;
                    }
                }
            }
        });
    out
}

/// Front-to-back compositing of one pixel.
#[inline]
fn composite(b: &[Entry], px: u32, py: u32, opts: &RenderOptions) -> ([f32; 3], f32, u32) {
    let (fx, fy) = (px as f32 + 0.5, py as f32 + 0.5);
    let mut t = 1.0f32;
    let mut c = [0.0f32; 3];
    let mut last = 0u32;
    for (j, e) in b.iter().enumerate() {
        let (_, _, power) = e.power(fx, fy);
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
        let wgt = alpha * t;
        for ch in 0..3 {
            c[ch] += e.col[ch] * wgt;
        }
        t = next_t;
        last = j as u32 + 1;
    }
    let bg = opts.background;
    ([c[0] + t * bg[0], c[1] + t * bg[1], c[2] + t * bg[2]], t, last)
}

/// Floats of gradient per intersection: mean2d (2), conic (3), colour (3), opacity (1).
const GRAD_STRIDE: usize = 9;

/// Tiles whose per-intersection gradients are held at once before the ordered reduction.
const TILE_BATCH: usize = 256;

/// Stage 6 (raster part): dL/d(stage-1 outputs) from dL/d(image) (`3 W H` floats, the layout
/// of [`RasterOutput::image`]).
pub fn rasterize_backward(
    p: &Projected,
    isect: &Intersections,
    grid: &TileGrid,
    opts: &RenderOptions,
    fwd: &RasterOutput,
    v_image: &[f32],
) -> ProjectedGrads {
    let mut out = ProjectedGrads::zeros(p.len());
    let n_tiles = grid.num_tiles();
    for batch_start in (0..n_tiles).step_by(TILE_BATCH) {
        let batch_end = (batch_start + TILE_BATCH).min(n_tiles);
        let per_tile: Vec<Vec<f32>> = (batch_start..batch_end)
            .into_par_iter()
            .map(|t| tile_backward(p, isect, grid, opts, fwd, v_image, t))
            .collect();
        // Ordered reduction: tile order, then position within the tile's range.
        for (t, grads) in (batch_start..batch_end).zip(&per_tile) {
            for (k, idx) in isect.range(t).enumerate() {
                let i = isect.gaussian_ids[idx] as usize;
                let e = &grads[GRAD_STRIDE * k..GRAD_STRIDE * (k + 1)];
                out.means2d[2 * i] += e[0];
                out.means2d[2 * i + 1] += e[1];
                out.conics[3 * i] += e[2];
                out.conics[3 * i + 1] += e[3];
                out.conics[3 * i + 2] += e[4];
                out.colors[3 * i] += e[5];
                out.colors[3 * i + 1] += e[6];
                out.colors[3 * i + 2] += e[7];
                out.opacities[i] += e[8];
            }
        }
    }
    out
}

fn tile_backward(
    p: &Projected,
    isect: &Intersections,
    grid: &TileGrid,
    opts: &RenderOptions,
    fwd: &RasterOutput,
    v_image: &[f32],
    t: usize,
) -> Vec<f32> {
    let b = gather_tile(p, isect, t, opts.alpha_min);
    let mut acc = vec![0.0f32; GRAD_STRIDE * b.len()];
    if b.is_empty() {
        return acc;
    }
    let w = grid.width as usize;
    let (x0, x1, y0, y1) = grid.tile_pixels(t as u32);
    let bg = opts.background;
    for py in y0..y1 {
        for px in x0..x1 {
            let pix = py as usize * w + px as usize;
            let (fx, fy) = (px as f32 + 0.5, py as f32 + 0.5);
            let t_final = fwd.final_t[pix];
            let vp = [v_image[3 * pix], v_image[3 * pix + 1], v_image[3 * pix + 2]];
            let bg_dot = bg[0] * vp[0] + bg[1] * vp[1] + bg[2] * vp[2];
            let mut tr = t_final;
            let mut accum = [0.0f32; 3];
            let mut last_alpha = 0.0f32;
            let mut last_color = [0.0f32; 3];
            for j in (0..fwd.n_contrib[pix] as usize).rev() {
                let en = &b[j];
                let (dx, dy, power) = en.power(fx, fy);
                if power > 0.0 || power < en.skip_below {
                    continue;
                }
                let g = power.exp();
                let raw = en.op * g;
                let alpha = raw.min(opts.alpha_max);
                if alpha < opts.alpha_min {
                    continue;
                }
                tr /= 1.0 - alpha;
                let wgt = alpha * tr;
                let e = &mut acc[GRAD_STRIDE * j..GRAD_STRIDE * (j + 1)];
                let col = en.col;
                let mut v_alpha = 0.0f32;
                for ch in 0..3 {
                    e[5 + ch] += wgt * vp[ch];
                    accum[ch] = last_alpha * last_color[ch] + (1.0 - last_alpha) * accum[ch];
                    v_alpha += (col[ch] - accum[ch]) * vp[ch];
                }
                v_alpha *= tr;
                v_alpha += -t_final / (1.0 - alpha) * bg_dot;
                last_alpha = alpha;
                last_color = col;
                if raw < opts.alpha_max {
                    e[8] += g * v_alpha;
                    let v_power = en.op * g * v_alpha;
                    e[0] += -v_power * (en.ca * dx + en.cb * dy);
                    e[1] += -v_power * (en.cc * dy + en.cb * dx);
                    e[2] += -0.5 * v_power * dx * dx;
                    e[3] += -v_power * dx * dy;
                    e[4] += -0.5 * v_power * dy * dy;
                }
            }
        }
    }
    acc
}
