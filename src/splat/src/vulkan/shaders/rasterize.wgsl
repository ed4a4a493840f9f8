// Stage 5 (raster::rasterize): one workgroup of 64 invocations per 16x16 tile; invocation `li`
// owns the four pixels (x = li % 16, y = li / 16 + 4k, k = 0..3) and composites them together
// with vec4 math (masked per pixel). The tile's depth-sorted Gaussians are staged through
// shared memory 256 at a time (four per invocation), and the workgroup stops as soon as every
// pixel is saturated (early stop).
#include "common/util.wgsl"
#include "common/raster_params.wgsl"

@group(0) @binding(0) var<storage, read> ranges: array<u32>;
@group(0) @binding(1) var<storage, read> gids: array<u32>;
@group(0) @binding(2) var<storage, read> means2d: array<f32>;
@group(0) @binding(3) var<storage, read> conics: array<f32>;
@group(0) @binding(4) var<storage, read> colors: array<f32>;
@group(0) @binding(5) var<storage, read> opacities: array<f32>;
@group(0) @binding(6) var<storage, read_write> image: array<f32>;
@group(0) @binding(7) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(8) var<storage, read_write> n_contrib: array<u32>;

const WG: u32 = 64u;
const BATCH: u32 = 256u;

// (mean x, mean y, opacity, -) and (conic a, b, c, -) and (r, g, b, -).
var<workgroup> s_mean_op: array<vec4<f32>, BATCH>;
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
var<workgroup> s_color: array<vec4<f32>, BATCH>;
// Pixels of the tile that are done (saturated or outside the image).
var<workgroup> s_done: atomic<u32>;

fn count_true(b: vec4<bool>) -> u32 {
    return dot(select(vec4<u32>(0u), vec4<u32>(1u), b), vec4<u32>(1u));
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let tile = linear_group(wg, nwg);
    // Uniform per workgroup: the whole group returns together.
    if tile >= pc.num_tiles {
        return;
    }
    let tx = tile % pc.tiles_x;
    let ty = tile / pc.tiles_x;
    let px = tx * TILE + li % TILE;
    let py0 = ty * TILE + li / TILE;
    let pys = vec4<u32>(py0, py0 + 4u, py0 + 8u, py0 + 12u);
    let inside = vec4<bool>(px < pc.width) & (pys < vec4<u32>(pc.height));
    let fx = f32(px) + 0.5;
    let fy = vec4<f32>(pys) + 0.5;
    let start = ranges[2u * tile];
    let end = ranges[2u * tile + 1u];
    if li == 0u {
        atomicStore(&s_done, 0u);
    }
    workgroupBarrier();
    var done = !inside;
    atomicAdd(&s_done, count_true(done));
    let zero = vec4<f32>(0.0);
    var t = vec4<f32>(1.0);
    var cr = zero;
    var cg = zero;
    var cb = zero;
    var last = vec4<u32>(0u);
    for (var b0 = start; b0 < end; b0 += BATCH) {
        workgroupBarrier();
        if atomicLoad(&s_done) == TILE * TILE {
            break;
        }
        for (var q = 0u; q < BATCH; q += WG) {
            let k = b0 + q + li;
            if k < end {
                let g = gids[k];
                s_mean_op[q + li] = vec4<f32>(means2d[2u * g], means2d[2u * g + 1u], opacities[g], 0.0);
                s_conic[q + li] = vec4<f32>(conics[3u * g], conics[3u * g + 1u], conics[3u * g + 2u], 0.0);
                s_color[q + li] = vec4<f32>(colors[3u * g], colors[3u * g + 1u], colors[3u * g + 2u], 0.0);
            }
        }
        workgroupBarrier();
        let cnt = min(BATCH, end - b0);
        for (var j = 0u; j < cnt; j++) {
            if all(done) {
                break;
            }
            let mo = s_mean_op[j];
            let co = s_conic[j];
            let dx = mo.x - fx;
            let dy = vec4<f32>(mo.y) - fy;
            let power = -0.5 * (co.x * dx * dx + co.z * dy * dy) - co.y * dx * dy;
            let alpha = min(mo.z * exp(power), vec4<f32>(pc.alpha_max));
            let valid = !done & (power <= zero) & (alpha >= vec4<f32>(pc.alpha_min));
            if !any(valid) {
                continue;
            }
            let next_t = t * (1.0 - alpha);
            let stop = valid & (next_t < vec4<f32>(pc.t_min));
            let take = valid & !stop;
            let wgt = select(zero, alpha * t, take);
            let col = s_color[j];
            cr += col.x * wgt;
            cg += col.y * wgt;
            cb += col.z * wgt;
            t = select(t, next_t, take);
            last = select(last, vec4<u32>(b0 - start + j + 1u), take);
            if any(stop) {
                done = done | stop;
                atomicAdd(&s_done, count_true(stop));
            }
        }
    }
    for (var k = 0u; k < 4u; k++) {
        if inside[k] {
            let pix = pys[k] * pc.width + px;
            image[3u * pix] = cr[k] + t[k] * pc.background.x;
            image[3u * pix + 1u] = cg[k] + t[k] * pc.background.y;
            image[3u * pix + 2u] = cb[k] + t[k] * pc.background.z;
            final_t[pix] = t[k];
            n_contrib[pix] = last[k];
        }
    }
}
