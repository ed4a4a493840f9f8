// Stage 2c (tiles::emit_intersections): writes Gaussian i's keys (depth bits, tile) at
// [offsets[i], offsets[i] + counts[i]) in row-major tile order, with the slot index as the sort
// value and the Gaussian index beside it.
#include "common/util.wgsl"
#include "common/tiles.wgsl"

@group(0) @binding(0) var<storage, read> means2d: array<f32>;
@group(0) @binding(1) var<storage, read> conics: array<f32>;
@group(0) @binding(2) var<storage, read> extents: array<f32>;
@group(0) @binding(3) var<storage, read> radii: array<u32>;
@group(0) @binding(4) var<storage, read> opacities: array<f32>;
@group(0) @binding(5) var<storage, read> depths: array<f32>;
@group(0) @binding(6) var<storage, read> offsets: array<u32>;
@group(0) @binding(7) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(8) var<storage, read_write> slots: array<u32>;
@group(0) @binding(9) var<storage, read_write> gids: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 64u + li;
    if i >= pc.n || radii[i] == 0u {
        return;
    }
    var k = offsets[i];
    let end = offsets[i + 1u];
    let depth_bits = bitcast<u32>(depths[i]);
    let r = tile_rect(i);
    let level = ellipse_level(opacities[i], pc.alpha_min);
    for (var ty = r.z; ty <= r.w; ty++) {
        for (var tx = r.x; tx <= r.y; tx++) {
            if k < end && tile_intersects(i, level, tx, ty) {
                keys[k] = vec2<u32>(depth_bits, ty * pc.tiles_x + tx);
                slots[k] = k;
                gids[k] = i;
                k += 1u;
            }
        }
    }
}
