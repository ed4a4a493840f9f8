// Segmentation kernel S1 (segment3d::kernels::accumulate_labels), per-tile part: one workgroup
// of 64 invocations per 16x16 tile; invocation `li` owns the four pixels (x = li % 16,
// y = li / 16 + 4k) as the rasterizer does and composites them front to back with the
// rasterizer's rules (alpha_min, alpha_max, t_min). The tile's distinct labels (sorted, from
// the host) are its slots; each pixel finds its slot by binary search. The tile is composited
// in passes of up to GROUP = 4 slots, with only those slots' pixels live (each pixel is
// composited exactly once in all), staging its depth-sorted Gaussians through shared memory 64
// at a time. Per Gaussian the four pixels are summed in registers and the subgroup sums them
// (subgroupAdd) per slot — once when all its live pixels share a slot, else once per slot in
// its range; a subgroup with no live pixel, or none the Gaussian reaches with alpha >= alpha_min
// (the CPU's `power` shortcut), does nothing. The subgroups' partials are summed in
// shared memory in subgroup order and written once per (slot, intersection) at
// `rec[tile_base[t] + s * n_t + j]` (j: position in the tile's depth order). No atomics on
// floats, deterministic. `rec` must be zeroed first (positions after a pass's early stop are
// not written). The per-Gaussian sum over tiles is `seg_reduce`.
#include "common/util.wgsl"

struct SegParams {
    width: u32,
    height: u32,
    tiles_x: u32,
    num_tiles: u32,
    alpha_min: f32,
    alpha_max: f32,
    t_min: f32,
    _p0: u32,
}

var<push_constant> pc: SegParams;

@group(0) @binding(0) var<storage, read> ranges: array<u32>;
// Compact Gaussian of each sorted intersection.
@group(0) @binding(1) var<storage, read> isect: array<u32>;
@group(0) @binding(2) var<storage, read> means2d: array<f32>;
@group(0) @binding(3) var<storage, read> conics: array<f32>;
@group(0) @binding(4) var<storage, read> opacities: array<f32>;
// Row-major label image; 0xffffffff = skipped pixel.
@group(0) @binding(5) var<storage, read> labels: array<u32>;
// [t..t+2]: the tile's range in tile_labels.
@group(0) @binding(6) var<storage, read> lab_off: array<u32>;
@group(0) @binding(7) var<storage, read> tile_labels: array<u32>;
// [t]: first record of tile t (records: slot-major, n_t per slot).
@group(0) @binding(8) var<storage, read> tile_base: array<u32>;
@group(0) @binding(9) var<storage, read_write> rec: array<f32>;

const TILE: u32 = 16u;
const WG: u32 = 64u;
const BATCH: u32 = 64u;
// Slots composited together in one pass over the tile's Gaussians.
const GROUP: u32 = 4u;
// Subgroups per workgroup at the smallest supported subgroup size (8).
const MAX_SG: u32 = 8u;
const NONE: u32 = 0xffffffffu;
// Margin of the `power` shortcut, as in `splat::raster` (changes no result).
const SKIP_MARGIN: f32 = 1e-3;

// (mean x, mean y, opacity, power below which alpha < alpha_min) and (conic a, b, c, -).
var<workgroup> s_mean_op: array<vec4<f32>, BATCH>;
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
// [(j * GROUP + g) * MAX_SG + subgroup]: the subgroup's sum for Gaussian j and slot s0 + g.
var<workgroup> s_part: array<f32, 2048>; // BATCH * GROUP * MAX_SG
// Pixels of the tile that are done in this pass (other slots, saturated, outside).
var<workgroup> s_done: atomic<u32>;

fn count_true(b: vec4<bool>) -> u32 {
    return dot(select(vec4<u32>(0u), vec4<u32>(1u), b), vec4<u32>(1u));
}

fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

// Index of label `l` in tile_labels[lo .. lo + n] (sorted; `l` is present).
fn find_slot(lo: u32, n: u32, l: u32) -> u32 {
    var a = 0u;
    var b = n;
    while a + 1u < b {
        let m = (a + b) / 2u;
        if tile_labels[lo + m] <= l {
            a = m;
        } else {
            b = m;
        }
    }
    return a;
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_id) sg_id: u32,
    @builtin(subgroup_invocation_id) sg_lane: u32,
    @builtin(num_subgroups) num_sg: u32,
) {
    let tile = linear_group(wg, nwg);
    // Uniform per workgroup: the whole group returns together.
    if tile >= pc.num_tiles {
        return;
    }
    let lo = lab_off[tile];
    let n_slots = lab_off[tile + 1u] - lo;
    let start = ranges[2u * tile];
    let end = ranges[2u * tile + 1u];
    if n_slots == 0u || end <= start {
        return;
    }
    let n = end - start;
    let tx = tile % pc.tiles_x;
    let ty = tile / pc.tiles_x;
    let px = tx * TILE + li % TILE;
    let py0 = ty * TILE + li / TILE;
    let pys = vec4<u32>(py0, py0 + 4u, py0 + 8u, py0 + 12u);
    let fx = f32(px) + 0.5;
    let fy = vec4<f32>(pys) + 0.5;
    var slot = vec4<u32>(NONE);
    for (var k = 0u; k < 4u; k++) {
        if px < pc.width && pys[k] < pc.height {
            let l = labels[pys[k] * pc.width + px];
            if l != NONE {
                slot[k] = find_slot(lo, n_slots, l);
            }
        }
    }
    let base = tile_base[tile];
    let zero = vec4<f32>(0.0);
    for (var s0 = 0u; s0 < n_slots; s0 += GROUP) {
        let gs = min(GROUP, n_slots - s0);
        workgroupBarrier();
        if li == 0u {
            atomicStore(&s_done, 0u);
        }
        workgroupBarrier();
        // Pixels of this pass: slots s0 .. s0 + gs; `g`: their slot - s0.
        let live = (slot >= vec4<u32>(s0)) & (slot < vec4<u32>(s0 + gs));
        let g = select(vec4<u32>(GROUP), slot - vec4<u32>(s0), live);
        var done = !live;
        atomicAdd(&s_done, count_true(done));
        // The subgroup's range of slots in this pass (uniform per subgroup).
        let g_lo = subgroupMin(min(min(g.x, g.y), min(g.z, g.w)));
        let g_hi = subgroupMax(max(max(select(0u, g.x, live.x), select(0u, g.y, live.y)),
                                   max(select(0u, g.z, live.z), select(0u, g.w, live.w))));
        var t = vec4<f32>(1.0);
        for (var b0 = start; b0 < end; b0 += BATCH) {
            workgroupBarrier();
            if atomicLoad(&s_done) == TILE * TILE {
                break;
            }
            let k = b0 + li;
            if k < end {
                let gi = isect[k];
                let op = opacities[gi];
                // Below this `power` alpha < alpha_min (the CPU's shortcut, with its margin).
                let skip = select(-3.0e38, log(pc.alpha_min / op) - SKIP_MARGIN, pc.alpha_min > 0.0);
                s_mean_op[li] = vec4<f32>(means2d[2u * gi], means2d[2u * gi + 1u], op, skip);
                s_conic[li] = vec4<f32>(conics[3u * gi], conics[3u * gi + 1u], conics[3u * gi + 2u], 0.0);
            }
            for (var q = li; q < BATCH * GROUP * MAX_SG; q += WG) {
                s_part[q] = 0.0;
            }
            workgroupBarrier();
            let cnt = min(BATCH, end - b0);
            for (var j = 0u; j < cnt; j++) {
                if g_lo > g_hi || subgroupAll(all(done)) {
                    continue;
                }
                let mo = s_mean_op[j];
                let co = s_conic[j];
                let dx = mo.x - fx;
                let dy = vec4<f32>(mo.y) - fy;
                let power = -0.5 * (co.x * dx * dx + co.z * dy * dy) - co.y * dx * dy;
                let near = !done & (power <= zero) & (power >= vec4<f32>(mo.w));
                if !subgroupAny(any(near)) {
                    continue;
                }
                let alpha = min(mo.z * exp(power), vec4<f32>(pc.alpha_max));
                let valid = near & (alpha >= vec4<f32>(pc.alpha_min));
                let next_t = t * (1.0 - alpha);
                let stop = valid & (next_t < vec4<f32>(pc.t_min));
                let take = valid & !stop;
                let w = select(zero, alpha * t, take);
                let pb = j * GROUP * MAX_SG + sg_id;
                if g_lo == g_hi {
                    let ws = subgroupAdd(hsum(w));
                    if sg_lane == 0u {
                        s_part[pb + g_lo * MAX_SG] = ws;
                    }
                } else {
                    for (var q = g_lo; q <= g_hi; q++) {
                        let ws = subgroupAdd(hsum(select(zero, w, g == vec4<u32>(q))));
                        if sg_lane == 0u {
                            s_part[pb + q * MAX_SG] = ws;
                        }
                    }
                }
                t = select(t, next_t, take);
                if any(stop) {
                    done = done | stop;
                    atomicAdd(&s_done, count_true(stop));
                }
            }
            workgroupBarrier();
            for (var q = li; q < cnt * gs; q += WG) {
                let j = q / gs;
                let gq = q % gs;
                var sum = 0.0;
                for (var k = 0u; k < num_sg; k++) {
                    sum += s_part[(j * GROUP + gq) * MAX_SG + k];
                }
                rec[base + (s0 + gq) * n + (b0 - start) + j] = sum;
            }
        }
    }
}
