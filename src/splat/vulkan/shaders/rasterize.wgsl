// Stage 5 (raster::rasterize): one workgroup per 16x16 tile, one invocation per pixel; the
// tile's depth-sorted Gaussians are staged through shared memory 256 at a time, and the
// workgroup stops as soon as every pixel is saturated (early stop).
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

const BATCH: u32 = 256u;

// (mean x, mean y, opacity, -) and (conic a, b, c, -) and (r, g, b, -).
var<workgroup> s_mean_op: array<vec4<f32>, BATCH>;
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
var<workgroup> s_color: array<vec4<f32>, BATCH>;
var<workgroup> s_done: atomic<u32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let tile = linear_group(wg, nwg);
    // Uniform per workgroup: the whole group returns together.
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
    let end = ranges[2u * tile + 1u];
    if li == 0u {
        atomicStore(&s_done, 0u);
    }
    workgroupBarrier();
    var done = !inside;
    if done {
        atomicAdd(&s_done, 1u);
    }
    var t = 1.0;
    var c = vec3<f32>(0.0);
    var last = 0u;
    for (var b0 = start; b0 < end; b0 += BATCH) {
        workgroupBarrier();
        if atomicLoad(&s_done) == 256u {
            break;
        }
        let k = b0 + li;
        if k < end {
            let g = gids[k];
            s_mean_op[li] = vec4<f32>(means2d[2u * g], means2d[2u * g + 1u], opacities[g], 0.0);
            s_conic[li] = vec4<f32>(conics[3u * g], conics[3u * g + 1u], conics[3u * g + 2u], 0.0);
            s_color[li] = vec4<f32>(colors[3u * g], colors[3u * g + 1u], colors[3u * g + 2u], 0.0);
        }
        workgroupBarrier();
        let cnt = min(BATCH, end - b0);
        for (var j = 0u; j < cnt; j++) {
            if done {
                break;
            }
            let mo = s_mean_op[j];
            let co = s_conic[j];
            let dx = mo.x - fx;
            let dy = mo.y - fy;
            let power = -0.5 * (co.x * dx * dx + co.z * dy * dy) - co.y * dx * dy;
            if power > 0.0 {
                continue;
            }
            let alpha = min(mo.z * exp(power), pc.alpha_max);
            if alpha < pc.alpha_min {
                continue;
            }
            let next_t = t * (1.0 - alpha);
            if next_t < pc.t_min {
                done = true;
                atomicAdd(&s_done, 1u);
                break;
            }
            let wgt = alpha * t;
            c += s_color[j].xyz * wgt;
            t = next_t;
            last = b0 - start + j + 1u;
        }
    }
    if inside {
        let pix = py * pc.width + px;
        image[3u * pix] = c.x + t * pc.background.x;
        image[3u * pix + 1u] = c.y + t * pc.background.y;
        image[3u * pix + 2u] = c.z + t * pc.background.z;
        final_t[pix] = t;
        n_contrib[pix] = last;
    }
}
