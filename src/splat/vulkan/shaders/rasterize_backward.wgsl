// Stage 6a (raster::rasterize_backward), per-tile part: one workgroup per tile, one invocation
// per pixel, walking the tile's Gaussians back to front in batches of 16 from the largest
// n_contrib of the tile. Each pixel's 9 gradient terms per Gaussian are summed over the
// workgroup (subgroupAdd, then the subgroups' partials in shared memory, in subgroup order) and
// written once per intersection at its emission slot: no atomics, deterministic. The
// per-Gaussian sum over tiles is `isect_reduce`. `isect_grads` must be zeroed first (slots past
// a tile's largest n_contrib are not written).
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

const B: u32 = 16u;
const MAX_SG: u32 = 32u;

var<workgroup> s_mean_op: array<vec4<f32>, B>;
var<workgroup> s_conic: array<vec4<f32>, B>;
var<workgroup> s_color: array<vec4<f32>, B>;
var<workgroup> s_part: array<f32, 4608>; // B * 9 * MAX_SG
var<workgroup> s_max: atomic<u32>;

@compute @workgroup_size(256)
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
    let py = ty * TILE + li / TILE;
    let inside = px < pc.width && py < pc.height;
    let fx = f32(px) + 0.5;
    let fy = f32(py) + 0.5;
    let start = ranges[2u * tile];
    var nc = 0u;
    var t_final = 0.0;
    var vp = vec3<f32>(0.0);
    if inside {
        let pix = py * pc.width + px;
        nc = n_contrib[pix];
        t_final = final_t[pix];
        vp = vec3<f32>(v_image[3u * pix], v_image[3u * pix + 1u], v_image[3u * pix + 2u]);
    }
    let bg_dot = pc.background.x * vp.x + pc.background.y * vp.y + pc.background.z * vp.z;
    if li == 0u {
        atomicStore(&s_max, 0u);
    }
    workgroupBarrier();
    atomicMax(&s_max, nc);
    workgroupBarrier();
    let max_nc = atomicLoad(&s_max);

    var tr = t_final;
    var accum = vec3<f32>(0.0);
    var last_alpha = 0.0;
    var last_color = vec3<f32>(0.0);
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
            // (v_mean.x, v_mean.y, v_conic.a, v_conic.b), (v_conic.c, v_color), v_opacity
            var ga = vec4<f32>(0.0);
            var gb = vec4<f32>(0.0);
            var gc = 0.0;
            if j < nc {
                let mo = s_mean_op[local];
                let co = s_conic[local];
                let dx = mo.x - fx;
                let dy = mo.y - fy;
                let power = -0.5 * (co.x * dx * dx + co.z * dy * dy) - co.y * dx * dy;
                let g = exp(power);
                let raw = mo.z * g;
                let alpha = min(raw, pc.alpha_max);
                if power <= 0.0 && alpha >= pc.alpha_min {
                    tr = tr / (1.0 - alpha);
                    let wgt = alpha * tr;
                    let col = s_color[local].xyz;
                    gb = vec4<f32>(0.0, wgt * vp.x, wgt * vp.y, wgt * vp.z);
                    accum = last_alpha * last_color + (1.0 - last_alpha) * accum;
                    var v_alpha = (col.x - accum.x) * vp.x;
                    v_alpha += (col.y - accum.y) * vp.y;
                    v_alpha += (col.z - accum.z) * vp.z;
                    v_alpha *= tr;
                    v_alpha += -t_final / (1.0 - alpha) * bg_dot;
                    last_alpha = alpha;
                    last_color = col;
                    if raw < pc.alpha_max {
                        gc = g * v_alpha;
                        let v_power = mo.z * g * v_alpha;
                        ga = vec4<f32>(
                            -v_power * (co.x * dx + co.y * dy),
                            -v_power * (co.z * dy + co.y * dx),
                            -0.5 * v_power * dx * dx,
                            -v_power * dx * dy,
                        );
                        gb.x = -0.5 * v_power * dy * dy;
                    }
                }
            }
            let sa = subgroupAdd(ga);
            let sb = subgroupAdd(gb);
            let sc = subgroupAdd(gc);
            if sg_lane == 0u {
                let base = local * 9u * MAX_SG + sg_id;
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
        }
        workgroupBarrier();
        if li < cnt * 9u {
            let local = li / 9u;
            let c = li % 9u;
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
