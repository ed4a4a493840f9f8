// Fused L1 + SSIM, pass 2: blurs pass 1's three factor planes (the blur is its own adjoint) and
// writes dLoss/d(image) = k_l1 sign(x - y) + k_ssim (blur(g_m) + 2 x blur(g_xx) + y blur(g_xy)).
#include "common/util.wgsl"
#include "common/loss_params.wgsl"

@group(0) @binding(0) var<storage, read> img: array<f32>;
@group(0) @binding(1) var<storage, read> target_img: array<f32>;
@group(0) @binding(2) var<storage, read> g_m: array<f32>;
@group(0) @binding(3) var<storage, read> g_xx: array<f32>;
@group(0) @binding(4) var<storage, read> g_xy: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad: array<f32>;

var<workgroup> s_m: array<f32, 676>;
var<workgroup> s_xx: array<f32, 676>;
var<workgroup> s_xy: array<f32, 676>;
var<workgroup> h_m: array<f32, 416>;
var<workgroup> h_xx: array<f32, 416>;
var<workgroup> h_xy: array<f32, 416>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let tile = wg.x + wg.y * nwg.x;
    let c = wg.z;
    if tile >= pc.num_tiles {
        return;
    }
    let w = pc.width;
    let h = pc.height;
    let plane = c * w * h;
    let x0 = i32((tile % pc.tiles_x) * TILE) - i32(R);
    let y0 = i32((tile / pc.tiles_x) * TILE) - i32(R);
    for (var e = li; e < EXT * EXT; e += 256u) {
        let xx = x0 + i32(e % EXT);
        let yy = y0 + i32(e / EXT);
        var a = 0.0;
        var b = 0.0;
        var d = 0.0;
        if xx >= 0 && yy >= 0 && xx < i32(w) && yy < i32(h) {
            let p = plane + u32(yy) * w + u32(xx);
            a = g_m[p];
            b = g_xx[p];
            d = g_xy[p];
        }
        s_m[e] = a;
        s_xx[e] = b;
        s_xy[e] = d;
    }
    workgroupBarrier();
    for (var e = li; e < EXT * TILE; e += 256u) {
        let row = e / TILE;
        let col = e % TILE;
        var a = 0.0;
        var b = 0.0;
        var d = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let wk = win(k);
            let s = row * EXT + col + k;
            a += wk * s_m[s];
            b += wk * s_xx[s];
            d += wk * s_xy[s];
        }
        h_m[e] = a;
        h_xx[e] = b;
        h_xy[e] = d;
    }
    workgroupBarrier();
    let lx = li % TILE;
    let ly = li / TILE;
    let px = (tile % pc.tiles_x) * TILE + lx;
    let py = (tile / pc.tiles_x) * TILE + ly;
    if px < w && py < h {
        var bm = 0.0;
        var bxx = 0.0;
        var bxy = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let wk = win(k);
            let e = (ly + k) * TILE + lx;
            bm += wk * h_m[e];
            bxx += wk * h_xx[e];
            bxy += wk * h_xy[e];
        }
        let p = py * w + px;
        let x = img[3u * p + c];
        let y = target_img[3u * p + c];
        let diff = x - y;
        var sign = 0.0;
        if diff > 0.0 {
            sign = 1.0;
        } else if diff < 0.0 {
            sign = -1.0;
        }
        grad[3u * p + c] = pc.k_l1 * sign + pc.k_ssim * (bm + 2.0 * x * bxx + y * bxy);
    }
}
