// Radix sort pass, histogram: 4-bit digit counts of each 2048-key block, written digit-major
// (`hist[digit * num_blocks + block]`) so that one exclusive scan gives every block's
// stable output offset per digit.
#include "common/util.wgsl"

struct SortParams {
    m: u32,
    shift: u32,
    num_blocks: u32,
    _p0: u32,
}

var<push_constant> pc: SortParams;

@group(0) @binding(0) var<storage, read> keys: array<vec2<u32>>;
@group(0) @binding(1) var<storage, read_write> hist: array<u32>;

var<workgroup> h: array<atomic<u32>, 16>;

fn digit(k: vec2<u32>, shift: u32) -> u32 {
    if shift < 32u {
        return (k.x >> shift) & 15u;
    }
    return (k.y >> (shift - 32u)) & 15u;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let block = linear_group(wg, nwg);
    if li < 16u {
        atomicStore(&h[li], 0u);
    }
    workgroupBarrier();
    let base = block * 2048u + 8u * li;
    for (var k = 0u; k < 8u; k++) {
        if base + k < pc.m {
            atomicAdd(&h[digit(keys[base + k], pc.shift)], 1u);
        }
    }
    workgroupBarrier();
    if li < 16u {
        hist[li * pc.num_blocks + block] = atomicLoad(&h[li]);
    }
}
