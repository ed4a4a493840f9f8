// Stage 6a, per-Gaussian part: sums each Gaussian's per-intersection gradients (contiguous
// slots, in tile order as the CPU's ordered reduction) into ProjectedGrads.
#include "common/util.wgsl"

struct ReduceParams {
    n: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

var<push_constant> pc: ReduceParams;

@group(0) @binding(0) var<storage, read> offsets: array<u32>;
@group(0) @binding(1) var<storage, read> isect_grads: array<f32>;
@group(0) @binding(2) var<storage, read_write> v_means2d: array<f32>;
@group(0) @binding(3) var<storage, read_write> v_conics: array<f32>;
@group(0) @binding(4) var<storage, read_write> v_colors: array<f32>;
@group(0) @binding(5) var<storage, read_write> v_opacities: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 64u + li;
    if i >= pc.n {
        return;
    }
    var s: array<f32, 9>;
    for (var c = 0u; c < 9u; c++) {
        s[c] = 0.0;
    }
    for (var slot = offsets[i]; slot < offsets[i + 1u]; slot++) {
        for (var c = 0u; c < 9u; c++) {
            s[c] += isect_grads[slot * 9u + c];
        }
    }
    v_means2d[2u * i] = s[0];
    v_means2d[2u * i + 1u] = s[1];
    v_conics[3u * i] = s[2];
    v_conics[3u * i + 1u] = s[3];
    v_conics[3u * i + 2u] = s[4];
    v_colors[3u * i] = s[5];
    v_colors[3u * i + 1u] = s[6];
    v_colors[3u * i + 2u] = s[7];
    v_opacities[i] = s[8];
}
