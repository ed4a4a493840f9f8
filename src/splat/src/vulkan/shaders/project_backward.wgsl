// Stage 6b (project::project_backward): one thread per Gaussian recomputes the stage-1
// intermediates and applies the chain rule to dL/d(mean2d, conic, colour, opacity). Culled
// Gaussians get all-zero gradients.
#include "common/util.wgsl"
#include "common/project_fwd.wgsl"

@group(0) @binding(0) var<storage, read> positions: array<f32>;
@group(0) @binding(1) var<storage, read> log_scales: array<f32>;
@group(0) @binding(2) var<storage, read> rotations: array<f32>;
@group(0) @binding(3) var<storage, read> opacity_logits: array<f32>;
@group(0) @binding(4) var<storage, read> sh: array<f32>;
@group(0) @binding(5) var<storage, read> v_means2d: array<f32>;
@group(0) @binding(6) var<storage, read> v_conics: array<f32>;
@group(0) @binding(7) var<storage, read> v_colors: array<f32>;
@group(0) @binding(8) var<storage, read> v_opacities: array<f32>;
@group(0) @binding(9) var<storage, read_write> g_positions: array<f32>;
@group(0) @binding(10) var<storage, read_write> g_log_scales: array<f32>;
@group(0) @binding(11) var<storage, read_write> g_rotations: array<f32>;
@group(0) @binding(12) var<storage, read_write> g_opacity_logits: array<f32>;
@group(0) @binding(13) var<storage, read_write> g_sh: array<f32>;
@group(0) @binding(14) var<storage, read_write> g_means2d: array<f32>;

// sh::basis_grad
fn sh_basis_grad(degree: u32, d: vec3<f32>) -> array<vec3<f32>, 16> {
    var g: array<vec3<f32>, 16>;
    for (var k = 0u; k < 16u; k++) {
        g[k] = vec3<f32>(0.0);
    }
    let x = d.x;
    let y = d.y;
    let z = d.z;
    if degree >= 1u {
        g[1] = vec3<f32>(0.0, -SH_C1, 0.0);
        g[2] = vec3<f32>(0.0, 0.0, SH_C1);
        g[3] = vec3<f32>(-SH_C1, 0.0, 0.0);
    }
    if degree >= 2u {
        g[4] = vec3<f32>(SH_C2_0 * y, SH_C2_0 * x, 0.0);
        g[5] = vec3<f32>(0.0, SH_C2_1 * z, SH_C2_1 * y);
        g[6] = vec3<f32>(-2.0 * SH_C2_2 * x, -2.0 * SH_C2_2 * y, 4.0 * SH_C2_2 * z);
        g[7] = vec3<f32>(SH_C2_3 * z, 0.0, SH_C2_3 * x);
        g[8] = vec3<f32>(2.0 * SH_C2_4 * x, -2.0 * SH_C2_4 * y, 0.0);
        if degree >= 3u {
            let xx = x * x;
            let yy = y * y;
            let zz = z * z;
            g[9] = vec3<f32>(6.0 * SH_C3_0 * x * y, SH_C3_0 * (3.0 * xx - 3.0 * yy), 0.0);
            g[10] = vec3<f32>(SH_C3_1 * y * z, SH_C3_1 * x * z, SH_C3_1 * x * y);
            g[11] = vec3<f32>(-2.0 * SH_C3_2 * x * y, SH_C3_2 * (4.0 * zz - xx - 3.0 * yy), 8.0 * SH_C3_2 * y * z);
            g[12] = vec3<f32>(-6.0 * SH_C3_3 * x * z, -6.0 * SH_C3_3 * y * z, SH_C3_3 * (6.0 * zz - 3.0 * xx - 3.0 * yy));
            g[13] = vec3<f32>(SH_C3_4 * (4.0 * zz - 3.0 * xx - yy), -2.0 * SH_C3_4 * x * y, 8.0 * SH_C3_4 * x * z);
            g[14] = vec3<f32>(2.0 * SH_C3_5 * x * z, -2.0 * SH_C3_5 * y * z, SH_C3_5 * (xx - yy));
            g[15] = vec3<f32>(SH_C3_6 * (3.0 * xx - 3.0 * yy), -6.0 * SH_C3_6 * x * y, 0.0);
        }
    }
    return g;
}

// model::quat_to_rotmat_backward; g = rows of dL/dR.
fn quat_backward(qn: vec4<f32>, norm: f32, g0: vec3<f32>, g1: vec3<f32>, g2: vec3<f32>) -> vec4<f32> {
    let w = qn.x;
    let x = qn.y;
    let y = qn.z;
    let z = qn.w;
    let vw = 2.0 * (-z * g0.y + y * g0.z + z * g1.x - x * g1.z - y * g2.x + x * g2.y);
    let vx = 2.0 * (y * g0.y + z * g0.z + y * g1.x - 2.0 * x * g1.y - w * g1.z + z * g2.x + w * g2.y - 2.0 * x * g2.z);
    let vy = 2.0 * (-2.0 * y * g0.x + x * g0.y + w * g0.z + x * g1.x + z * g1.z - w * g2.x + z * g2.y - 2.0 * y * g2.z);
    let vz = 2.0 * (-2.0 * z * g0.x - w * g0.y + x * g0.z + w * g1.x - 2.0 * z * g1.y + y * g1.z + x * g2.x + y * g2.y);
    let vn = vec4<f32>(vw, vx, vy, vz);
    let dot = qn.x * vn.x + qn.y * vn.y + qn.z * vn.z + qn.w * vn.w;
    return (vn - qn * dot) / norm;
}

fn write_zero(i: u32) {
    for (var a = 0u; a < 3u; a++) {
        g_positions[3u * i + a] = 0.0;
        g_log_scales[3u * i + a] = 0.0;
    }
    for (var a = 0u; a < 4u; a++) {
        g_rotations[4u * i + a] = 0.0;
    }
    g_opacity_logits[i] = 0.0;
    for (var k = 0u; k < 48u; k++) {
        g_sh[48u * i + k] = 0.0;
    }
    g_means2d[2u * i] = 0.0;
    g_means2d[2u * i + 1u] = 0.0;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 64u + li;
    if i >= pc.n {
        return;
    }
    var f = project_fwd(i);
    if !f.ok {
        write_zero(i);
        return;
    }
    let v_mean = vec2<f32>(v_means2d[2u * i], v_means2d[2u * i + 1u]);
    let v_conic = vec3<f32>(v_conics[3u * i], v_conics[3u * i + 1u], v_conics[3u * i + 2u]);
    let v_color = vec3<f32>(v_colors[3u * i], v_colors[3u * i + 1u], v_colors[3u * i + 2u]);
    let v_opacity = v_opacities[i];

    g_opacity_logits[i] = v_opacity * f.opacity * (1.0 - f.opacity);

    // Colour from SH (sh::eval_color_backward).
    let degree = pc.sh_degree;
    let dl = normalize_or_zero(f.view_dir);
    let d = dl.xyz;
    let len = dl.w;
    var b = sh_basis(degree, d);
    let n = num_sh_coeffs(degree);
    let raw = sh_raw_color(i, degree, f.view_dir);
    let vc = select(v_color, vec3<f32>(0.0), raw < vec3<f32>(0.0));
    let base = 48u * i;
    for (var k = 0u; k < 16u; k++) {
        var bk = 0.0;
        if k < n {
            bk = b[k];
        }
        g_sh[base + 3u * k] = bk * vc.x;
        g_sh[base + 3u * k + 1u] = bk * vc.y;
        g_sh[base + 3u * k + 2u] = bk * vc.z;
    }
    var v_pos = vec3<f32>(0.0);
    if degree > 0u && len != 0.0 {
        var bg = sh_basis_grad(degree, d);
        var v_d = vec3<f32>(0.0);
        for (var k = 1u; k < n; k++) {
            let s = sh[base + 3u * k] * vc.x + sh[base + 3u * k + 1u] * vc.y + sh[base + 3u * k + 2u] * vc.z;
            v_d += bg[k] * s;
        }
        let dt = d.x * v_d.x + d.y * v_d.y + d.z * v_d.z;
        v_pos = (v_d - d * dt) / len;
    }

    // Conic Q = cov2^-1: dL/dcov2 = -Q G_Q Q.
    let qa = f.conic.x;
    let qb = f.conic.y;
    let qc = f.conic.z;
    let g00 = v_conic.x;
    let g01 = 0.5 * v_conic.y;
    let g11 = v_conic.z;
    // X = Q G (2x2), then X Q.
    let x00 = qa * g00 + qb * g01;
    let x01 = qa * g01 + qb * g11;
    let x10 = qb * g00 + qc * g01;
    let x11 = qb * g01 + qc * g11;
    var gs2: array<vec2<f32>, 2>;
    gs2[0] = -vec2<f32>(x00 * qa + x01 * qb, x00 * qb + x01 * qc);
    gs2[1] = -vec2<f32>(x10 * qa + x11 * qb, x10 * qb + x11 * qc);

    // cov2 = T Σ T^T: G_Σ = T^T G T, G_T = 2 G T Σ.
    var tm = f.tmat;
    var sigma = f.sigma;
    var g_sigma: array<vec3<f32>, 3>;
    for (var a = 0u; a < 3u; a++) {
        var row = vec3<f32>(0.0);
        for (var bb = 0u; bb < 3u; bb++) {
            var acc = 0.0;
            for (var k = 0u; k < 2u; k++) {
                for (var l = 0u; l < 2u; l++) {
                    acc += tm[k][a] * gs2[k][l] * tm[l][bb];
                }
            }
            row[bb] = acc;
        }
        g_sigma[a] = row;
    }
    var g_t: array<vec3<f32>, 2>;
    for (var a = 0u; a < 2u; a++) {
        let gt_row = gs2[a].x * tm[0] + gs2[a].y * tm[1];
        g_t[a] = 2.0 * (gt_row.x * sigma[0] + gt_row.y * sigma[1] + gt_row.z * sigma[2]);
    }
    // T = J W: G_J[a][c] = sum_k G_T[a][k] W[c][k].
    var w = cam_rows();
    var g_j: array<vec3<f32>, 2>;
    for (var a = 0u; a < 2u; a++) {
        g_j[a] = vec3<f32>(dot(g_t[a], w[0]), dot(g_t[a], w[1]), dot(g_t[a], w[2]));
    }
    let fx = pc.intr.x;
    let fy = pc.intr.y;
    let rz = 1.0 / f.t.z;
    let rz2 = rz * rz;
    let rz3 = rz * rz * rz;
    var v_t = vec3<f32>(0.0);
    v_t.z += -fx * rz2 * g_j[0].x - fy * rz2 * g_j[1].y;
    if f.clamped_x {
        v_t.z += fx * f.tx_c * rz3 * g_j[0].z;
    } else {
        v_t.x += -fx * rz2 * g_j[0].z;
        v_t.z += 2.0 * fx * f.tx_c * rz3 * g_j[0].z;
    }
    if f.clamped_y {
        v_t.z += fy * f.ty_c * rz3 * g_j[1].z;
    } else {
        v_t.y += -fy * rz2 * g_j[1].z;
        v_t.z += 2.0 * fy * f.ty_c * rz3 * g_j[1].z;
    }
    v_t.x += v_mean.x * fx * rz;
    v_t.y += v_mean.y * fy * rz;
    v_t.z -= (v_mean.x * fx * f.t.x + v_mean.y * fy * f.t.y) * rz2;
    // R^T v_t
    let vw = v_t.x * w[0] + v_t.y * w[1] + v_t.z * w[2];
    v_pos += vw;

    // Σ = M M^T, M = R diag(s): G_M = 2 G_Σ M.
    var r = f.r;
    let s = f.s;
    var g_m: array<vec3<f32>, 3>;
    for (var a = 0u; a < 3u; a++) {
        var row = vec3<f32>(0.0);
        for (var bb = 0u; bb < 3u; bb++) {
            var acc = 0.0;
            for (var k = 0u; k < 3u; k++) {
                acc += g_sigma[a][k] * r[k][bb] * s[bb];
            }
            row[bb] = 2.0 * acc;
        }
        g_m[a] = row;
    }
    var g_r: array<vec3<f32>, 3>;
    var log_scale = vec3<f32>(0.0);
    for (var bb = 0u; bb < 3u; bb++) {
        var v_s = 0.0;
        for (var a = 0u; a < 3u; a++) {
            v_s += g_m[a][bb] * r[a][bb];
            g_r[a][bb] = g_m[a][bb] * s[bb];
        }
        log_scale[bb] = v_s * s[bb];
    }
    let rot = quat_backward(f.qn, f.qnorm, g_r[0], g_r[1], g_r[2]);

    for (var a = 0u; a < 3u; a++) {
        g_positions[3u * i + a] = v_pos[a];
        g_log_scales[3u * i + a] = log_scale[a];
    }
    for (var a = 0u; a < 4u; a++) {
        g_rotations[4u * i + a] = rot[a];
    }
    g_means2d[2u * i] = v_mean.x;
    g_means2d[2u * i + 1u] = v_mean.y;
}
