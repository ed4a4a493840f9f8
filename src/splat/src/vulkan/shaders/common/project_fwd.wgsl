// Stage-1 forward of one Gaussian (project::forward_one), shared by project.wgsl and
// project_backward.wgsl. Expects module-scope `positions`, `log_scales`, `rotations`,
// `opacity_logits`, `sh` (read-only f32 storage arrays) and the push constants `pc: CamParams`.

struct CamParams {
    // Rows of the world-to-camera rotation, translation in w.
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    // fx, fy, cx, cy
    intr: vec4<f32>,
    width: u32,
    height: u32,
    n: u32,
    sh_degree: u32,
    near: f32,
    dilation: f32,
    alpha_min: f32,
    _pad: f32,
}

var<push_constant> pc: CamParams;

const FOV_CLAMP: f32 = 1.3;
const MIN_DET: f32 = 1e-12;
const LEVEL_MARGIN: f32 = 1e-3;

const SH_C0: f32 = 0.28209479177387814;
const SH_C1: f32 = 0.4886025119029199;
const SH_C2_0: f32 = 1.0925484305920792;
const SH_C2_1: f32 = -1.0925484305920792;
const SH_C2_2: f32 = 0.31539156525252005;
const SH_C2_3: f32 = -1.0925484305920792;
const SH_C2_4: f32 = 0.5462742152960396;
const SH_C3_0: f32 = -0.5900435899266435;
const SH_C3_1: f32 = 2.890611442640554;
const SH_C3_2: f32 = -0.4570457994644658;
const SH_C3_3: f32 = 0.3731763325901154;
const SH_C3_4: f32 = -0.4570457994644658;
const SH_C3_5: f32 = 1.445305721320277;
const SH_C3_6: f32 = -0.5900435899266435;

struct Fwd {
    ok: bool,
    t: vec3<f32>,
    s: vec3<f32>,
    qn: vec4<f32>,
    qnorm: f32,
    // Rows of R(q), of Σ and of T = J W.
    r: array<vec3<f32>, 3>,
    sigma: array<vec3<f32>, 3>,
    tmat: array<vec3<f32>, 2>,
    tx_c: f32,
    ty_c: f32,
    clamped_x: bool,
    clamped_y: bool,
    conic: vec3<f32>,
    mean2d: vec2<f32>,
    opacity: f32,
    view_dir: vec3<f32>,
    color: vec3<f32>,
    radius: u32,
    extent: vec2<f32>,
}

fn cam_rows() -> array<vec3<f32>, 3> {
    return array<vec3<f32>, 3>(pc.r0.xyz, pc.r1.xyz, pc.r2.xyz);
}

// -R^T t (camera::SplatCamera::centre).
fn cam_centre() -> vec3<f32> {
    let t = vec3<f32>(pc.r0.w, pc.r1.w, pc.r2.w);
    let c = vec3<f32>(
        pc.r0.x * t.x + pc.r1.x * t.y + pc.r2.x * t.z,
        pc.r0.y * t.x + pc.r1.y * t.y + pc.r2.y * t.z,
        pc.r0.z * t.x + pc.r1.z * t.y + pc.r2.z * t.z,
    );
    return -c;
}

fn quat_to_rotmat(q: vec4<f32>) -> array<vec3<f32>, 3> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    return array<vec3<f32>, 3>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
        vec3<f32>(2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
        vec3<f32>(2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

// tiles::ellipse_level
fn ellipse_level(opacity: f32, alpha_min: f32) -> f32 {
    if alpha_min <= 0.0 {
        return inf();
    }
    let l = max(2.0 * log(opacity / alpha_min), 0.0);
    return l * (1.0 + LEVEL_MARGIN) + LEVEL_MARGIN;
}

fn num_sh_coeffs(degree: u32) -> u32 {
    let d = min(degree, 3u);
    return (d + 1u) * (d + 1u);
}

// sh::basis
fn sh_basis(degree: u32, d: vec3<f32>) -> array<f32, 16> {
    var b: array<f32, 16>;
    for (var k = 0u; k < 16u; k++) {
        b[k] = 0.0;
    }
    let x = d.x;
    let y = d.y;
    let z = d.z;
    b[0] = SH_C0;
    if degree >= 1u {
        b[1] = -SH_C1 * y;
        b[2] = SH_C1 * z;
        b[3] = -SH_C1 * x;
    }
    if degree >= 2u {
        let xx = x * x;
        let yy = y * y;
        let zz = z * z;
        b[4] = SH_C2_0 * x * y;
        b[5] = SH_C2_1 * y * z;
        b[6] = SH_C2_2 * (2.0 * zz - xx - yy);
        b[7] = SH_C2_3 * x * z;
        b[8] = SH_C2_4 * (xx - yy);
        if degree >= 3u {
            b[9] = SH_C3_0 * y * (3.0 * xx - yy);
            b[10] = SH_C3_1 * x * y * z;
            b[11] = SH_C3_2 * y * (4.0 * zz - xx - yy);
            b[12] = SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
            b[13] = SH_C3_4 * x * (4.0 * zz - xx - yy);
            b[14] = SH_C3_5 * z * (xx - yy);
            b[15] = SH_C3_6 * x * (xx - 3.0 * yy);
        }
    }
    return b;
}

// Unit vector (w = length); zero vector for a zero input.
fn normalize_or_zero(v: vec3<f32>) -> vec4<f32> {
    let n = sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    if n > 0.0 {
        return vec4<f32>(v.x / n, v.y / n, v.z / n, n);
    }
    return vec4<f32>(0.0);
}

// Unclamped SH sums + 0.5 per channel (sh::eval_color before the clamp).
fn sh_raw_color(i: u32, degree: u32, view_dir: vec3<f32>) -> vec3<f32> {
    let d = normalize_or_zero(view_dir).xyz;
    var b = sh_basis(degree, d);
    let n = num_sh_coeffs(degree);
    let base = 48u * i;
    var s = vec3<f32>(0.0);
    for (var k = 0u; k < n; k++) {
        s.x += b[k] * sh[base + 3u * k];
        s.y += b[k] * sh[base + 3u * k + 1u];
        s.z += b[k] * sh[base + 3u * k + 2u];
    }
    return s + vec3<f32>(0.5);
}

fn clamp_color(v: vec3<f32>) -> vec3<f32> {
    return select(v, vec3<f32>(0.0), v < vec3<f32>(0.0));
}

fn project_fwd(i: u32) -> Fwd {
    var f: Fwd;
    f.ok = false;
    let p = vec3<f32>(positions[3u * i], positions[3u * i + 1u], positions[3u * i + 2u]);
    if !finite3(p) {
        return f;
    }
    let w0 = pc.r0.xyz;
    let w1 = pc.r1.xyz;
    let w2 = pc.r2.xyz;
    let t = vec3<f32>(
        w0.x * p.x + w0.y * p.y + w0.z * p.z + pc.r0.w,
        w1.x * p.x + w1.y * p.y + w1.z * p.z + pc.r1.w,
        w2.x * p.x + w2.y * p.y + w2.z * p.z + pc.r2.w,
    );
    if !finite3(t) || t.z <= pc.near {
        return f;
    }
    let opacity = sigmoid(opacity_logits[i]);
    if !is_finite(opacity) || opacity < pc.alpha_min || opacity <= 0.0 {
        return f;
    }
    let s = vec3<f32>(exp(log_scales[3u * i]), exp(log_scales[3u * i + 1u]), exp(log_scales[3u * i + 2u]));
    if !(s.x > 0.0 && s.y > 0.0 && s.z > 0.0 && finite3(s)) {
        return f;
    }
    let q = vec4<f32>(rotations[4u * i], rotations[4u * i + 1u], rotations[4u * i + 2u], rotations[4u * i + 3u]);
    let n2 = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
    if !is_finite(n2) || n2 <= 1e-12 {
        return f;
    }
    let qnorm = sqrt(n2);
    let qn = vec4<f32>(q.x / qnorm, q.y / qnorm, q.z / qnorm, q.w / qnorm);
    let r = quat_to_rotmat(qn);
    // Σ = M M^T, M = R diag(s).
    var m = array<vec3<f32>, 3>(r[0] * s, r[1] * s, r[2] * s);
    var sigma: array<vec3<f32>, 3>;
    for (var a = 0u; a < 3u; a++) {
        let ma = m[a];
        sigma[a] = vec3<f32>(
            ma.x * m[0].x + ma.y * m[0].y + ma.z * m[0].z,
            ma.x * m[1].x + ma.y * m[1].y + ma.z * m[1].z,
            ma.x * m[2].x + ma.y * m[2].y + ma.z * m[2].z,
        );
    }
    let fx = pc.intr.x;
    let fy = pc.intr.y;
    let cx = pc.intr.z;
    let cy = pc.intr.w;
    let wf = f32(pc.width);
    let hf = f32(pc.height);
    let tan_fovx = 0.5 * wf / fx;
    let tan_fovy = 0.5 * hf / fy;
    let lim_x_pos = (wf - cx) / fx + (FOV_CLAMP - 1.0) * tan_fovx;
    let lim_x_neg = cx / fx + (FOV_CLAMP - 1.0) * tan_fovx;
    let lim_y_pos = (hf - cy) / fy + (FOV_CLAMP - 1.0) * tan_fovy;
    let lim_y_neg = cy / fy + (FOV_CLAMP - 1.0) * tan_fovy;
    let rz = 1.0 / t.z;
    let txz = t.x * rz;
    let tyz = t.y * rz;
    f.clamped_x = txz < -lim_x_neg || txz > lim_x_pos;
    f.clamped_y = tyz < -lim_y_neg || tyz > lim_y_pos;
    f.tx_c = t.z * clamp(txz, -lim_x_neg, lim_x_pos);
    f.ty_c = t.z * clamp(tyz, -lim_y_neg, lim_y_pos);
    let j0 = vec3<f32>(fx * rz, 0.0, -fx * f.tx_c * rz * rz);
    let j1 = vec3<f32>(0.0, fy * rz, -fy * f.ty_c * rz * rz);
    let t0 = j0.x * w0 + j0.y * w1 + j0.z * w2;
    let t1 = j1.x * w0 + j1.y * w1 + j1.z * w2;
    let ts0 = t0.x * sigma[0] + t0.y * sigma[1] + t0.z * sigma[2];
    let ts1 = t1.x * sigma[0] + t1.y * sigma[1] + t1.z * sigma[2];
    let ca = (ts0.x * t0.x + ts0.y * t0.y + ts0.z * t0.z) + pc.dilation;
    let cb = ts0.x * t1.x + ts0.y * t1.y + ts0.z * t1.z;
    let cc = (ts1.x * t1.x + ts1.y * t1.y + ts1.z * t1.z) + pc.dilation;
    let det = ca * cc - cb * cb;
    if !(is_finite(det) && is_finite(ca) && is_finite(cb) && is_finite(cc)) || det <= MIN_DET || ca <= 0.0 || cc <= 0.0 {
        return f;
    }
    let conic = vec3<f32>(cc / det, -cb / det, ca / det);
    if !finite3(conic) {
        return f;
    }
    let mean2d = vec2<f32>(fx * t.x * rz + cx, fy * t.y * rz + cy);
    let mid = 0.5 * (ca + cc);
    let lambda_max = mid + sqrt(max(mid * mid - det, 0.1));
    let radius_f = ceil(3.0 * sqrt(lambda_max));
    var radius = 0xffffffffu;
    if radius_f < 4294967295.0 {
        radius = max(u32(radius_f), 1u);
    }
    let k2 = ellipse_level(opacity, pc.alpha_min);
    let extent = vec2<f32>(sqrt(k2 * ca), sqrt(k2 * cc));
    let on_image = mean2d.x + extent.x >= 0.5 && mean2d.x - extent.x <= wf - 0.5 && mean2d.y + extent.y >= 0.5 && mean2d.y - extent.y <= hf - 0.5;
    if !on_image {
        return f;
    }
    let view_dir = p - cam_centre();
    let color = clamp_color(sh_raw_color(i, pc.sh_degree, view_dir));
    if !finite3(color) {
        return f;
    }
    f.ok = true;
    f.t = t;
    f.s = s;
    f.qn = qn;
    f.qnorm = qnorm;
    f.r = r;
    f.sigma = sigma;
    f.tmat = array<vec3<f32>, 2>(t0, t1);
    f.conic = conic;
    f.mean2d = mean2d;
    f.opacity = opacity;
    f.view_dir = view_dir;
    f.color = color;
    f.radius = radius;
    f.extent = extent;
    return f;
}
