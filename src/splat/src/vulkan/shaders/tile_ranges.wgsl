// Stage 4 (tiles::tile_ranges) fused with the gather of sorted Gaussian ids: one thread per
// sorted intersection. `ranges` must be zeroed first.
#include "common/util.wgsl"

struct RangeParams {
    m: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

var<push_constant> pc: RangeParams;

@group(0) @binding(0) var<storage, read> keys: array<vec2<u32>>;
@group(0) @binding(1) var<storage, read> slots: array<u32>;
@group(0) @binding(2) var<storage, read> gids_unsorted: array<u32>;
@group(0) @binding(3) var<storage, read_write> ranges: array<u32>;
@group(0) @binding(4) var<storage, read_write> gids_sorted: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let k = linear_group(wg, nwg) * 256u + li;
    if k >= pc.m {
        return;
    }
    let tile = keys[k].y;
    if k == 0u || keys[k - 1u].y != tile {
        ranges[2u * tile] = k;
    }
    if k + 1u == pc.m || keys[k + 1u].y != tile {
        ranges[2u * tile + 1u] = k + 1u;
    }
    gids_sorted[k] = gids_unsorted[slots[k]];
}
