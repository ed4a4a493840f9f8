//! Stages 2–4: tile intersection, key sort and tile ranges.
//!
//! **Intersection (stage 2).** The image is cut into [`TILE`]x[`TILE`] pixel tiles, numbered
//! row-major (`tile = ty * tiles_x + tx`). A visible Gaussian is assigned to every tile that
//! contains a pixel centre where its alpha can reach `alpha_min`, i.e. where
//! `d^T conic d <= 2 ln(opacity / alpha_min)` (the opacity-aware ellipse of gsplat, ≈3.33 sigma
//! at opacity 1; enlarged by a relative and absolute margin of [`LEVEL_MARGIN`] so that
//! rounding never drops a contributing pixel). Candidates are the tiles of the ellipse's
//! bounding box ([`super::project::Projected::extents`]); each is then tested exactly (minimum of
//! the quadratic form over the tile's box of pixel centres), so long diagonal splats do not
//! claim the empty corners of their box. Because the set is a superset of every pixel the
//! rasterizer's `alpha >= alpha_min` test would accept, **the rendered image does not depend on
//! the tiling** (unlike the reference's square 3-sigma box, which truncates some Gaussians).
//! The reference 3-sigma radius is still reported (`Projected::radii`) for densification.
//! With `alpha_min == 0` every tile of the image is a candidate (the smooth test configuration).
//!
//! The GPU runs this as three kernels: count per Gaussian ([`count_tiles`]), exclusive prefix sum
//! ([`exclusive_scan`]), emit keys into each Gaussian's slice ([`emit_intersections`]).
//!
//! **Keys (stage 3).** 64-bit: `(tile << 32) | depth.to_bits()`; depths are > `near` > 0, so
//! their IEEE bits sort like the values. The value is the Gaussian index. Keys are sorted by a
//! stable LSD radix sort over only the significant bits (`32 + bits(tiles - 1)`), 8 bits per pass,
//! like a GPU radix sort; intersections are emitted in Gaussian order, so equal keys stay in
//! Gaussian order and the result equals a stable sort by key (tested).
//!
//! **Ranges (stage 4).** `tile_ranges[2t..2t+2] = [start, end)` into the sorted arrays.

use rayon::prelude::*;

use super::project::Projected;

/// Tile side in pixels.
pub const TILE: u32 = 16;

/// Relative and absolute enlargement of the ellipse level used for tile assignment.
pub const LEVEL_MARGIN: f32 = 1e-3;

/// Value of `d^T conic d` at which `opacity * exp(-0.5 d^T conic d) = alpha_min`, enlarged by
/// [`LEVEL_MARGIN`]; infinite when `alpha_min <= 0`.
pub fn ellipse_level(opacity: f32, alpha_min: f32) -> f32 {
    if alpha_min <= 0.0 {
        return f32::INFINITY;
    }
    let l = (2.0 * (opacity / alpha_min).ln()).max(0.0);
    l * (1.0 + LEVEL_MARGIN) + LEVEL_MARGIN
}

/// The tile grid of an image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileGrid {
    pub width: u32,
    pub height: u32,
    pub tiles_x: u32,
    pub tiles_y: u32,
}

impl TileGrid {
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, tiles_x: width.div_ceil(TILE), tiles_y: height.div_ceil(TILE) }
    }

    pub fn num_tiles(&self) -> usize {
        self.tiles_x as usize * self.tiles_y as usize
    }

    /// Pixel ranges `[x0, x1) x [y0, y1)` of tile `t`.
    pub fn tile_pixels(&self, t: u32) -> (u32, u32, u32, u32) {
        let (tx, ty) = (t % self.tiles_x, t / self.tiles_x);
        let x0 = tx * TILE;
        let y0 = ty * TILE;
        (x0, (x0 + TILE).min(self.width), y0, (y0 + TILE).min(self.height))
    }

    /// Significant bits of a key: 32 depth bits plus enough for the largest tile index.
    pub fn key_bits(&self) -> u32 {
        let max_tile = (self.num_tiles().max(1) - 1) as u64;
        32 + (64 - max_tile.leading_zeros())
    }
}

/// Inclusive pixel index range `[lo, hi]` of pixels whose centre `p + 0.5` lies in
/// `[m - e, m + e]`, clipped to `[0, size)`; `None` if empty.
fn pixel_span(m: f32, e: f32, size: u32) -> Option<(u32, u32)> {
    let lo = (m - e - 0.5).ceil();
    let hi = (m + e - 0.5).floor();
    if hi.is_nan() || lo.is_nan() || hi < 0.0 || lo > (size - 1) as f32 {
        return None;
    }
    let lo = if lo <= 0.0 { 0 } else { lo as u32 };
    let hi = if hi >= (size - 1) as f32 { size - 1 } else { hi as u32 };
    (lo <= hi).then_some((lo, hi))
}

/// Inclusive tile index ranges `(tx0, tx1, ty0, ty1)` of Gaussian `i`'s bounding box.
fn tile_rect(p: &Projected, i: usize, grid: &TileGrid) -> Option<(u32, u32, u32, u32)> {
    let (x0, x1) = pixel_span(p.means2d[2 * i], p.extents[2 * i], grid.width)?;
    let (y0, y1) = pixel_span(p.means2d[2 * i + 1], p.extents[2 * i + 1], grid.height)?;
    Some((x0 / TILE, x1 / TILE, y0 / TILE, y1 / TILE))
}

/// Minimum of `q(d) = a dx² + 2 b dx dy + c dy²` over `dx ∈ [x0, x1]`, `dy ∈ [y0, y1]`
/// (offsets from the mean; `a, c > 0`, positive definite).
fn min_quadratic_over_box(conic: [f32; 3], x0: f32, x1: f32, y0: f32, y1: f32) -> f32 {
    if x0 <= 0.0 && 0.0 <= x1 && y0 <= 0.0 && 0.0 <= y1 {
        return 0.0;
    }
    let [a, b, c] = conic;
    let q = |dx: f32, dy: f32| a * dx * dx + 2.0 * b * dx * dy + c * dy * dy;
    // The minimum lies on the boundary: minimise along each edge.
    let along_y = |dx: f32| q(dx, (-b * dx / c).clamp(y0, y1));
    let along_x = |dy: f32| q((-b * dy / a).clamp(x0, x1), dy);
    along_y(x0).min(along_y(x1)).min(along_x(y0)).min(along_x(y1))
}

/// Whether Gaussian `i` needs tile `(tx, ty)`: some pixel centre of the tile lies inside its
/// alpha ellipse.
pub fn tile_intersects(p: &Projected, i: usize, grid: &TileGrid, level: f32, tx: u32, ty: u32) -> bool {
    if level == f32::INFINITY {
        return true;
    }
    let (mx, my) = (p.means2d[2 * i], p.means2d[2 * i + 1]);
    let x0 = (tx * TILE) as f32 + 0.5 - mx;
    let x1 = ((tx * TILE + TILE).min(grid.width) - 1) as f32 + 0.5 - mx;
    let y0 = (ty * TILE) as f32 + 0.5 - my;
    let y1 = ((ty * TILE + TILE).min(grid.height) - 1) as f32 + 0.5 - my;
    let conic = [p.conics[3 * i], p.conics[3 * i + 1], p.conics[3 * i + 2]];
    min_quadratic_over_box(conic, x0, x1, y0, y1) <= level
}

fn for_each_tile(p: &Projected, i: usize, grid: &TileGrid, alpha_min: f32, mut f: impl FnMut(u32)) {
    if p.radii[i] == 0 {
        return;
    }
    let Some((tx0, tx1, ty0, ty1)) = tile_rect(p, i, grid) else { return };
    let level = ellipse_level(p.opacities[i], alpha_min);
    for ty in ty0..=ty1 {
        for tx in tx0..=tx1 {
            if tile_intersects(p, i, grid, level, tx, ty) {
                f(ty * grid.tiles_x + tx);
            }
        }
    }
}

/// Stage 2a: number of tiles each Gaussian touches (0 when culled).
pub fn count_tiles(p: &Projected, grid: &TileGrid, alpha_min: f32) -> Vec<u32> {
    (0..p.len())
        .into_par_iter()
        .map(|i| {
            let mut n = 0u32;
            for_each_tile(p, i, grid, alpha_min, |_| n += 1);
            n
        })
        .collect()
}

/// Stage 2b: exclusive prefix sum; returns the offsets and the total.
pub fn exclusive_scan(counts: &[u32]) -> (Vec<u32>, usize) {
    let mut offsets = Vec::with_capacity(counts.len());
    let mut acc = 0usize;
    for &c in counts {
        offsets.push(acc as u32);
        acc += c as usize;
    }
    (offsets, acc)
}

/// Stage 2c: the unsorted `(key, gaussian)` pairs, Gaussian `i`'s at `[offsets[i], offsets[i] +
/// counts[i])`, its tiles in row-major order.
pub fn emit_intersections(
    p: &Projected,
    grid: &TileGrid,
    alpha_min: f32,
    counts: &[u32],
    offsets: &[u32],
    total: usize,
) -> (Vec<u64>, Vec<u32>) {
    let mut keys = vec![0u64; total];
    let mut ids = vec![0u32; total];
    // Split the outputs into disjoint per-block slices (blocks of Gaussians), then fill the
    // blocks in parallel.
    const BLOCK: usize = 1024;
    let n = p.len();
    let mut blocks = Vec::with_capacity(n.div_ceil(BLOCK));
    let (mut krest, mut irest) = (keys.as_mut_slice(), ids.as_mut_slice());
    for start in (0..n).step_by(BLOCK) {
        let end = (start + BLOCK).min(n);
        let len = (offsets[end - 1] + counts[end - 1] - offsets[start]) as usize;
        let (kb, kr) = krest.split_at_mut(len);
        let (ib, ir) = irest.split_at_mut(len);
        krest = kr;
        irest = ir;
        blocks.push((start, end, kb, ib));
    }
    blocks.into_par_iter().for_each(|(start, end, kb, ib)| {
        let mut k = 0usize;
        for i in start..end {
            let depth_bits = p.depths[i].to_bits() as u64;
            for_each_tile(p, i, grid, alpha_min, |tile| {
                kb[k] = ((tile as u64) << 32) | depth_bits;
                ib[k] = i as u32;
                k += 1;
            });
            debug_assert_eq!(k, (offsets[i] + counts[i] - offsets[start]) as usize);
        }
    });
    (keys, ids)
}

/// Stage 3: stable LSD radix sort of `(key, value)` pairs on the low `key_bits` bits of the key
/// (higher bits must be zero), 8 bits per pass.
pub fn radix_sort_pairs(keys: &mut Vec<u64>, values: &mut Vec<u32>, key_bits: u32) {
    debug_assert_eq!(keys.len(), values.len());
    let n = keys.len();
    if n < 2 {
        return;
    }
    let mut k_tmp = vec![0u64; n];
    let mut v_tmp = vec![0u32; n];
    let passes = key_bits.min(64).div_ceil(8);
    for pass in 0..passes {
        let shift = 8 * pass;
        let mut hist = [0usize; 256];
        for &k in keys.iter() {
            hist[((k >> shift) & 0xff) as usize] += 1;
        }
        if hist.contains(&n) {
            continue; // every key has the same digit: the pass would not move anything
        }
        let mut offs = [0usize; 256];
        let mut acc = 0;
        for d in 0..256 {
            offs[d] = acc;
            acc += hist[d];
        }
        for idx in 0..n {
            let k = keys[idx];
            let d = ((k >> shift) & 0xff) as usize;
            k_tmp[offs[d]] = k;
            v_tmp[offs[d]] = values[idx];
            offs[d] += 1;
        }
        std::mem::swap(keys, &mut k_tmp);
        std::mem::swap(values, &mut v_tmp);
    }
}

/// Stage 4: `[start, end)` of each tile in the sorted keys (`2 * num_tiles` entries).
pub fn tile_ranges(sorted_keys: &[u64], num_tiles: usize) -> Vec<u32> {
    let mut ranges = vec![0u32; 2 * num_tiles];
    let n = sorted_keys.len();
    for i in 0..n {
        let tile = (sorted_keys[i] >> 32) as usize;
        if i == 0 || (sorted_keys[i - 1] >> 32) as usize != tile {
            ranges[2 * tile] = i as u32;
        }
        if i + 1 == n || (sorted_keys[i + 1] >> 32) as usize != tile {
            ranges[2 * tile + 1] = (i + 1) as u32;
        }
    }
    ranges
}

/// Output of stages 2–4.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Intersections {
    /// Sorted keys `(tile << 32) | depth bits`.
    pub keys: Vec<u64>,
    /// Gaussian index of each sorted key.
    pub gaussian_ids: Vec<u32>,
    /// `[2t..2t+2]`: `[start, end)` of tile `t` in `keys` / `gaussian_ids`.
    pub tile_ranges: Vec<u32>,
    /// Tiles each Gaussian touches (stage 2a), `[i]`.
    pub tiles_touched: Vec<u32>,
}

impl Intersections {
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// `[start, end)` of tile `t`.
    pub fn range(&self, t: usize) -> std::ops::Range<usize> {
        self.tile_ranges[2 * t] as usize..self.tile_ranges[2 * t + 1] as usize
    }
}

/// Stages 2–4 in order.
pub fn intersect(p: &Projected, grid: &TileGrid, alpha_min: f32) -> Intersections {
    let counts = count_tiles(p, grid, alpha_min);
    let (offsets, total) = exclusive_scan(&counts);
    let (mut keys, mut ids) = emit_intersections(p, grid, alpha_min, &counts, &offsets, total);
    radix_sort_pairs(&mut keys, &mut ids, grid.key_bits());
    let tile_ranges = tile_ranges(&keys, grid.num_tiles());
    Intersections { keys, gaussian_ids: ids, tile_ranges, tiles_touched: counts }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn radix_sort_equals_stable_sort() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (n, tiles, distinct_depths) in
            [(0usize, 1u64, 10u32), (1, 1, 10), (1000, 300, 50), (20_000, 4800, 100_000)]
        {
            let grid_bits = 32 + (64 - (tiles - 1).leading_zeros());
            let mut keys: Vec<u64> = (0..n)
                .map(|_| {
                    let t = rng.gen_range(0..tiles);
                    let d = (rng.gen_range(0..distinct_depths) as f32 * 0.01 + 0.2).to_bits() as u64;
                    (t << 32) | d
                })
                .collect();
            let mut vals: Vec<u32> = (0..n as u32).collect();
            let mut want: Vec<(u64, u32)> = keys.iter().copied().zip(vals.iter().copied()).collect();
            want.sort_by_key(|&(k, _)| k); // std stable sort
            radix_sort_pairs(&mut keys, &mut vals, grid_bits);
            let got: Vec<(u64, u32)> = keys.into_iter().zip(vals).collect();
            assert_eq!(got, want, "n = {n}");
        }
    }

    #[test]
    fn depth_bits_order_like_depths() {
        let ds = [0.011f32, 0.2, 0.2000001, 1.0, 3.5, 1e6];
        for w in ds.windows(2) {
            assert!(w[0].to_bits() < w[1].to_bits());
        }
    }

    #[test]
    fn tile_ranges_partition_sorted_keys() {
        let keys: Vec<u64> = vec![5, 9, (2 << 32) | 1, (3 << 32) | 1, (3 << 32) | 2];
        let r = tile_ranges(&keys, 5);
        assert_eq!(r, vec![0, 2, 0, 0, 2, 3, 3, 5, 0, 0]);
    }

    #[test]
    fn box_minimum_of_quadratic_matches_dense_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..200 {
            let a: f32 = rng.gen_range(0.01..2.0);
            let c: f32 = rng.gen_range(0.01..2.0);
            let b: f32 = rng.gen_range(-0.99..0.99) * (a * c).sqrt();
            let x0: f32 = rng.gen_range(-40.0..40.0);
            let y0: f32 = rng.gen_range(-40.0..40.0);
            let (x1, y1) = (x0 + 15.0, y0 + 15.0);
            let got = min_quadratic_over_box([a, b, c], x0, x1, y0, y1);
            let mut best = f32::INFINITY;
            for i in 0..=150 {
                for j in 0..=150 {
                    let dx = x0 + 15.0 * i as f32 / 150.0;
                    let dy = y0 + 15.0 * j as f32 / 150.0;
                    best = best.min(a * dx * dx + 2.0 * b * dx * dy + c * dy * dy);
                }
            }
            // The analytic minimum is never above the sampled one, and within the sampling error
            // (gradient bound 2 (a + c) |d|, |d| <= 78, half grid diagonal 0.071) below it.
            assert!(got <= best * (1.0 + 1e-5) + 1e-5, "{got} > {best}");
            assert!(got >= best - 11.1 * (a + c) - 1e-3, "{got} << {best}");
        }
    }

    #[test]
    fn key_bits_cover_the_tile_count() {
        assert_eq!(TileGrid::new(16, 16).key_bits(), 32);
        assert_eq!(TileGrid::new(32, 16).key_bits(), 33);
        assert_eq!(TileGrid::new(320, 240).key_bits(), 32 + 9); // 300 tiles
    }
}
