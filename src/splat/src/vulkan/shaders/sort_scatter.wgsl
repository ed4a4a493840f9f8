// Radix sort pass, stable scatter: invocation `tid` owns keys [8 tid, 8 tid + 8) of its
// 2048-key block; ranks come from a digit-major scan of per-invocation digit counts, so equal
// digits keep their input order.
#include "common/util.wgsl"
#include "common/wgscan.wgsl"

struct SortParams {
    m: u32,
    shift: u32,
    num_blocks: u32,
    _p0: u32,
}

var<push_constant> pc: SortParams;

@group(0) @binding(0) var<storage, read> keys_in: array<vec2<u32>>;
@group(0) @binding(1) var<storage, read> vals_in: array<u32>;
@group(0) @binding(2) var<storage, read_write> keys_out: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> vals_out: array<u32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;

// cnt[digit * 256 + tid]
var<workgroup> cnt: array<u32, 4096>;

fn digit(k: vec2<u32>, shift: u32) -> u32 {
    if shift < 32u {
        return (k.x >> shift) & 15u;
    }
    return (k.y >> (shift - 32u)) & 15u;
}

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
    for (var d = 0u; d < 16u; d++) {
        cnt[d * 256u + tid] = 0u;
    }
    let base = block * 2048u + 8u * tid;
    var ks: array<vec2<u32>, 8>;
    var vs: array<u32, 8>;
    var ds: array<u32, 8>;
    for (var k = 0u; k < 8u; k++) {
        ds[k] = 16u;
        if base + k < pc.m {
            ks[k] = keys_in[base + k];
            vs[k] = vals_in[base + k];
            ds[k] = digit(ks[k], pc.shift);
            cnt[ds[k] * 256u + tid] += 1u;
        }
    }
    workgroupBarrier();
    // Exclusive scan of cnt (digit-major) in place: invocation tid owns entries 16 tid ..
    var loc: array<u32, 16>;
    var run = 0u;
    for (var e = 0u; e < 16u; e++) {
        loc[e] = run;
        run += cnt[16u * tid + e];
    }
    let s = wg_exclusive_scan(run, sg_id, sg_lane, sg_size, num_sg);
    for (var e = 0u; e < 16u; e++) {
        cnt[16u * tid + e] = loc[e] + s.x;
    }
    workgroupBarrier();
    for (var k = 0u; k < 8u; k++) {
        let d = ds[k];
        if d < 16u {
            var same = 0u;
            for (var j = 0u; j < k; j++) {
                same += select(0u, 1u, ds[j] == d);
            }
            let rank = cnt[d * 256u + tid] - cnt[d * 256u] + same;
            let dst = offsets[d * pc.num_blocks + block] + rank;
            keys_out[dst] = ks[k];
            vals_out[dst] = vs[k];
        }
    }
}
