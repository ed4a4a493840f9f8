// DensifyStats::add_view with GaussianGrads::viewspace_grad_norms, one thread per Gaussian:
// for every Gaussian visible in the view (radius > 0) adds |(g.x W/2, g.y H/2)| to grad_accum,
// 1 to denom and raises max_radii to its radius. No atomics (one thread owns each Gaussian).
#include "common/util.wgsl"

struct StatsParams {
    n: u32,
    half_w: f32,
    half_h: f32,
    _p0: u32,
}

var<push_constant> pc: StatsParams;

@group(0) @binding(0) var<storage, read> v_means2d: array<f32>;
@group(0) @binding(1) var<storage, read> radii: array<u32>;
@group(0) @binding(2) var<storage, read_write> grad_accum: array<f32>;
@group(0) @binding(3) var<storage, read_write> denom: array<u32>;
@group(0) @binding(4) var<storage, read_write> max_radii: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 256u + li;
    if i >= pc.n {
        return;
    }
    let r = radii[i];
    if r == 0u {
        return;
    }
    let gx = v_means2d[2u * i] * pc.half_w;
    let gy = v_means2d[2u * i + 1u] * pc.half_h;
    grad_accum[i] = grad_accum[i] + sqrt(gx * gx + gy * gy);
    denom[i] = denom[i] + 1u;
    max_radii[i] = max(max_radii[i], r);
}
