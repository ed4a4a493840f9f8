// Exclusive prefix sum, down pass: adds each 1024-element block's offset.
#include "common/util.wgsl"

struct ScanParams {
    n_in: u32,
    n_out: u32,
    _p0: u32,
    _p1: u32,
}

var<push_constant> pc: ScanParams;

@group(0) @binding(0) var<storage, read_write> output: array<u32>;
@group(0) @binding(1) var<storage, read> block_offsets: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let block = linear_group(wg, nwg);
    let add = block_offsets[block];
    for (var k = 0u; k < 4u; k++) {
        let e = block * 1024u + k * 256u + li;
        if e < pc.n_out {
            output[e] += add;
        }
    }
}
