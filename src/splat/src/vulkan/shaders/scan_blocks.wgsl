// Exclusive prefix sum, level pass: each workgroup scans 1024 elements (256 invocations x 4)
// of `input` (elements past n_in read as 0), writes `n_out` outputs and its block total.
#include "common/util.wgsl"
#include "common/wgscan.wgsl"

struct ScanParams {
    n_in: u32,
    n_out: u32,
    _p0: u32,
    _p1: u32,
}

var<push_constant> pc: ScanParams;

@group(0) @binding(0) var<storage, read> input: array<u32>;
@group(0) @binding(1) var<storage, read_write> output: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg_id: u32,
    @builtin(subgroup_invocation_id) sg_lane: u32,
    @builtin(subgroup_size) sg_size: u32,
    @builtin(num_subgroups) num_sg: u32,
) {
    let block = linear_group(wg, nwg);
    let tid = sg_id * sg_size + sg_lane;
    let base = block * 1024u + 4u * tid;
    var v: array<u32, 4>;
    var run = 0u;
    for (var k = 0u; k < 4u; k++) {
        var x = 0u;
        if base + k < pc.n_in {
            x = input[base + k];
        }
        v[k] = run;
        run += x;
    }
    let s = wg_exclusive_scan(run, sg_id, sg_lane, sg_size, num_sg);
    for (var k = 0u; k < 4u; k++) {
        if base + k < pc.n_out {
            output[base + k] = v[k] + s.x;
        }
    }
    if tid == 0u {
        block_sums[block] = s.y;
    }
}
