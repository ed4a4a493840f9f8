// Stage 6a (raster::rasterize_backward), per-tile part: one workgroup of 64 invocations per
// 16x16 tile; invocation `li` owns the four pixels (x = li % 16, y = li / 16 + 4k, k = 0..3) and
// keeps their state in vec4s, so one Gaussian is evaluated for four pixels with vector math
// and its nine gradient terms are summed over the four in registers before any cross-lane work.
// Gaussians are walked back to front in batches of 64 from the tile's largest n_contrib. Per
// Gaussian a subgroup that hits none of its pixels records zeros (no reduction); otherwise
// the terms are summed over the subgroup (subgroupAdd), and the subgroups' partials are summed
// in shared memory in subgroup order and written once per intersection at its emission slot:
// no atomics, deterministic. The per-Gaussian sum over tiles is `isect_reduce`. `isect_grads`
// must be zeroed first (slots past a tile's largest n_contrib are not written).
#include "common/util.wgsl"
#include "common/raster_params.wgsl"

@group(0) @binding(0) var<storage, read> ranges: array<u32>;
@group(0) @binding(1) var<storage, read> gids: array<u32>;
@group(0) @binding(2) var<storage, read> slots: array<u32>;
@group(0) @binding(3) var<storage, read> means2d: array<f32>;
@group(0) @binding(4) var<storage, read> conics: array<f32>;
@group(0) @binding(5) var<storage, read> colors: array<f32>;
@group(0) @binding(6) var<storage, read> opacities: array<f32>;
@group(0) @binding(7) var<storage, read> final_t: array<f32>;
@group(0) @binding(8) var<storage, read> n_contrib: array<u32>;
@group(0) @binding(9) var<storage, read> v_image: array<f32>;
// [slot * 9 + c]: mean2d (2), conic (3), colour (3), opacity (1).
@group(0) @binding(10) var<storage, read_write> isect_grads: array<f32>;

const WG: u32 = 64u;
const B: u32 = 64u;
// Subgroups per workgroup at the smallest supported subgroup size (8).
const MAX_SG: u32 = 8u;

var<workgroup> s_mean_op: array<vec4<f32>, B>;
var<workgroup> s_conic: array<vec4<f32>, B>;
var<workgroup> s_color: array<vec4<f32>, B>;
var<workgroup> s_part: array<f32, 4608>; // B * 9 * MAX_SG
var<workgroup> s_max: atomic<u32>;

fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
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
    if tile >= pc.num_tiles {
        return;
    }
    let tx = tile % pc.tiles_x;
    let ty = tile / pc.tiles_x;
    let px = tx * TILE + li % TILE;
    let py0 = ty * TILE + li / TILE;
    let fx = f32(px) + 0.5;
    let fy = vec4<f32>(f32(py0), f32(py0 + 4u), f32(py0 + 8u), f32(py0 + 12u)) + 0.5;
    let start = ranges[2u * tile];
    var nc = vec4<u32>(0u);
    var t_final = vec4<f32>(0.0);
    var vr = vec4<f32>(0.0);
    var vg = vec4<f32>(0.0);
    var vb = vec4<f32>(0.0);
    for (var k = 0u; k < 4u; k++) {
        let py = py0 + 4u * k;
        if px < pc.width && py < pc.height {
            let pix = py * pc.width + px;
            nc[k] = n_contrib[pix];
            t_final[k] = final_t[pix];
            vr[k] = v_image[3u * pix];
            vg[k] = v_image[3u * pix + 1u];
            vb[k] = v_image[3u * pix + 2u];
        }
    }
    let bg_dot = pc.background.x * vr + pc.background.y * vg + pc.background.z * vb;
    if li == 0u {
        atomicStore(&s_max, 0u);
    }
    workgroupBarrier();
    atomicMax(&s_max, max(max(nc.x, nc.y), max(nc.z, nc.w)));
    workgroupBarrier();
    let max_nc = atomicLoad(&s_max);

    let zero = vec4<f32>(0.0);
    var tr = t_final;
    var acc_r = zero;
    var acc_g = zero;
    var acc_b = zero;
    var last_alpha = zero;
    var last_r = zero;
    var last_g = zero;
    var last_b = zero;
    var b_end = max_nc;
    while b_end > 0u {
        var b_start = 0u;
        if b_end > B {
            b_start = b_end - B;
        }
        let cnt = b_end - b_start;
        workgroupBarrier();
        if li < cnt {
            let g = gids[start + b_start + li];
            s_mean_op[li] = vec4<f32>(means2d[2u * g], means2d[2u * g + 1u], opacities[g], 0.0);
            s_conic[li] = vec4<f32>(conics[3u * g], conics[3u * g + 1u], conics[3u * g + 2u], 0.0);
            s_color[li] = vec4<f32>(colors[3u * g], colors[3u * g + 1u], colors[3u * g + 2u], 0.0);
        }
        workgroupBarrier();
        for (var jj = cnt; jj > 0u; jj--) {
            let local = jj - 1u;
            let j = b_start + local;
            let mo = s_mean_op[local];
            let co = s_conic[local];
            let col = s_color[local];
            let dx = mo.x - fx;
            let dy = vec4<f32>(mo.y) - fy;
            let power = -0.5 * (co.x * dx * dx + co.z * dy * dy) - co.y * dx * dy;
            let g = exp(power);
            let raw = mo.z * g;
            let alpha = min(raw, vec4<f32>(pc.alpha_max));
            let valid = (vec4<u32>(j) < nc) & (power <= zero) & (alpha >= vec4<f32>(pc.alpha_min));
            let base = local * 9u * MAX_SG + sg_id;
            if subgroupAny(any(valid)) {
                let inv = 1.0 / (1.0 - alpha);
                tr = select(tr, tr * inv, valid);
                let wgt = select(zero, alpha * tr, valid);
                acc_r = select(acc_r, last_alpha * last_r + (1.0 - last_alpha) * acc_r, valid);
                acc_g = select(acc_g, last_alpha * last_g + (1.0 - last_alpha) * acc_g, valid);
                acc_b = select(acc_b, last_alpha * last_b + (1.0 - last_alpha) * acc_b, valid);
                var v_alpha = (col.x - acc_r) * vr + (col.y - acc_g) * vg + (col.z - acc_b) * vb;
                v_alpha = v_alpha * tr - t_final * inv * bg_dot;
                last_alpha = select(last_alpha, alpha, valid);
                last_r = select(last_r, vec4<f32>(col.x), valid);
                last_g = select(last_g, vec4<f32>(col.y), valid);
                last_b = select(last_b, vec4<f32>(col.z), valid);
                let full = valid & (raw < vec4<f32>(pc.alpha_max));
                let vop = select(zero, g * v_alpha, full);
                let vpow = mo.z * vop;
                let ga = -vec4<f32>(
                    hsum(vpow * (co.x * dx + co.y * dy)),
                    hsum(vpow * (co.z * dy + co.y * dx)),
                    0.5 * dx * dx * hsum(vpow),
                    dx * hsum(vpow * dy),
                );
                let gb = vec4<f32>(-0.5 * hsum(vpow * dy * dy), hsum(wgt * vr), hsum(wgt * vg), hsum(wgt * vb));
                let sa = subgroupAdd(ga);
                let sb = subgroupAdd(gb);
                let sc = subgroupAdd(hsum(vop));
                if sg_lane == 0u {
                    s_part[base] = sa.x;
                    s_part[base + MAX_SG] = sa.y;
                    s_part[base + 2u * MAX_SG] = sa.z;
                    s_part[base + 3u * MAX_SG] = sa.w;
                    s_part[base + 4u * MAX_SG] = sb.x;
                    s_part[base + 5u * MAX_SG] = sb.y;
                    s_part[base + 6u * MAX_SG] = sb.z;
                    s_part[base + 7u * MAX_SG] = sb.w;
                    s_part[base + 8u * MAX_SG] = sc;
                }
            } else if sg_lane == 0u {
                for (var c = 0u; c < 9u; c++) {
                    s_part[base + c * MAX_SG] = 0.0;
                }
            }
        }
        workgroupBarrier();
        for (var o = li; o < cnt * 9u; o += WG) {
            let local = o / 9u;
            let c = o % 9u;
            let base = (local * 9u + c) * MAX_SG;
            var s = 0.0;
            for (var k = 0u; k < num_sg; k++) {
                s += s_part[base + k];
            }
            isect_grads[slots[start + b_start + local] * 9u + c] = s;
        }
        b_end = b_start;
    }
}
