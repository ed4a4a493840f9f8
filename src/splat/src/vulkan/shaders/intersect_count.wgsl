// Stage 2a (tiles::count_tiles): tiles each Gaussian touches, one thread per Gaussian.
#include "common/util.wgsl"
#include "common/tiles.wgsl"

@group(0) @binding(0) var<storage, read> means2d: array<f32>;
@group(0) @binding(1) var<storage, read> conics: array<f32>;
@group(0) @binding(2) var<storage, read> extents: array<f32>;
@group(0) @binding(3) var<storage, read> radii: array<u32>;
@group(0) @binding(4) var<storage, read> opacities: array<f32>;
@group(0) @binding(5) var<storage, read_write> counts: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 64u + li;
    if i >= pc.n {
        return;
    }
    var n = 0u;
    if radii[i] > 0u {
        let r = tile_rect(i);
        let level = ellipse_level(opacities[i], pc.alpha_min);
        for (var ty = r.z; ty <= r.w; ty++) {
            for (var tx = r.x; tx <= r.y; tx++) {
                if tile_intersects(i, level, tx, ty) {
                    n += 1u;
                }
            }
        }
    }
    counts[i] = n;
}
