// adam::AdamState::update for one parameter buffer, one thread per element. With `sh_split`,
// element i uses lr_a when i % 48 < 3 (SH DC) and lr_b otherwise; else lr_a everywhere.
#include "common/util.wgsl"

struct AdamParams {
    n: u32,
    sh_split: u32,
    lr_a: f32,
    lr_b: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bc1: f32,
    bc2_sqrt: f32,
    _p0: f32,
    _p1: f32,
    _p2: f32,
}

var<push_constant> pc: AdamParams;

@group(0) @binding(0) var<storage, read_write> params: array<f32>;
@group(0) @binding(1) var<storage, read> grads: array<f32>;
@group(0) @binding(2) var<storage, read_write> m1: array<f32>;
@group(0) @binding(3) var<storage, read_write> m2: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 256u + li;
    if i >= pc.n {
        return;
    }
    let g = grads[i];
    let m = pc.beta1 * m1[i] + (1.0 - pc.beta1) * g;
    let v = pc.beta2 * m2[i] + (1.0 - pc.beta2) * g * g;
    m1[i] = m;
    m2[i] = v;
    let denom = sqrt(v) / pc.bc2_sqrt + pc.eps;
    var lr = pc.lr_a;
    if pc.sh_split != 0u && i % 48u >= 3u {
        lr = pc.lr_b;
    }
    params[i] = params[i] - lr / pc.bc1 * m / denom;
}
