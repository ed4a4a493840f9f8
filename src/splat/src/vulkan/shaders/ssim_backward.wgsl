// Fused L1 + SSIM, pass 2: blurs pass 1's three factor planes (the blur is its own adjoint) and
// writes dLoss/d(image) (64 invocations per tile and channel, four pixels each) = k_l1 sign(x - y) + k_ssim (blur(g_m) + 2 x blur(g_xx) + y blur(g_xy)).
#include "common/util.wgsl"
#include "common/loss_params.wgsl"

@group(0) @binding(0) var<storage, read> img: array<f32>;
@group(0) @binding(1) var<storage, read> target_img: array<f32>;
@group(0) @binding(2) var<storage, read> g_m: array<f32>;
@group(0) @binding(3) var<storage, read> g_xx: array<f32>;
@group(0) @binding(4) var<storage, read> g_xy: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad: array<f32>;
// Row-major bitset of head pixels (bit p of word p / 32); read only when head_weight != 1.
@group(0) @binding(6) var<storage, read> head_mask: array<u32>;

var<workgroup> s_m: array<f32, 676>;
var<workgroup> s_xx: array<f32, 676>;
var<workgroup> s_xy: array<f32, 676>;
var<workgroup> h_m: array<f32, 416>;
var<workgroup> h_xx: array<f32, 416>;
var<workgroup> h_xy: array<f32, 416>;

@compute @workgroup_size(64)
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
    for (var e = li; e < EXT * EXT; e += 64u) {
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
    for (var e = li; e < EXT * TILE; e += 64u) {
        let row = e / TILE;
        let col = e % TILE;
        var a = 0.0;
        var b = 0.0;
        var d = 0.0;
        // The 11 taps unrolled (constant push-constant reads).
        {
            let s = row * EXT + col + 0u;
            a += pc.w0.x * s_m[s];
            b += pc.w0.x * s_xx[s];
            d += pc.w0.x * s_xy[s];
        }
        {
            let s = row * EXT + col + 1u;
            a += pc.w0.y * s_m[s];
            b += pc.w0.y * s_xx[s];
            d += pc.w0.y * s_xy[s];
        }
        {
            let s = row * EXT + col + 2u;
            a += pc.w0.z * s_m[s];
            b += pc.w0.z * s_xx[s];
            d += pc.w0.z * s_xy[s];
        }
        {
            let s = row * EXT + col + 3u;
            a += pc.w0.w * s_m[s];
            b += pc.w0.w * s_xx[s];
            d += pc.w0.w * s_xy[s];
        }
        {
            let s = row * EXT + col + 4u;
            a += pc.w1.x * s_m[s];
            b += pc.w1.x * s_xx[s];
            d += pc.w1.x * s_xy[s];
        }
        {
            let s = row * EXT + col + 5u;
            a += pc.w1.y * s_m[s];
            b += pc.w1.y * s_xx[s];
            d += pc.w1.y * s_xy[s];
        }
        {
            let s = row * EXT + col + 6u;
            a += pc.w1.z * s_m[s];
            b += pc.w1.z * s_xx[s];
            d += pc.w1.z * s_xy[s];
        }
        {
            let s = row * EXT + col + 7u;
            a += pc.w1.w * s_m[s];
            b += pc.w1.w * s_xx[s];
            d += pc.w1.w * s_xy[s];
        }
        {
            let s = row * EXT + col + 8u;
            a += pc.w2.x * s_m[s];
            b += pc.w2.x * s_xx[s];
            d += pc.w2.x * s_xy[s];
        }
        {
            let s = row * EXT + col + 9u;
            a += pc.w2.y * s_m[s];
            b += pc.w2.y * s_xx[s];
            d += pc.w2.y * s_xy[s];
        }
        {
            let s = row * EXT + col + 10u;
            a += pc.w2.z * s_m[s];
            b += pc.w2.z * s_xx[s];
            d += pc.w2.z * s_xy[s];
        }
        h_m[e] = a;
        h_xx[e] = b;
        h_xy[e] = d;
    }
    workgroupBarrier();
    // 64 invocations, four pixels each (rows li / 16 + 4 q).
    for (var q = 0u; q < 4u; q++) {
    let lx = li % TILE;
    let ly = li / TILE + 4u * q;
    let px = (tile % pc.tiles_x) * TILE + lx;
    let py = (tile / pc.tiles_x) * TILE + ly;
    if px < w && py < h {
        var bm = 0.0;
        var bxx = 0.0;
        var bxy = 0.0;
        // The 11 taps unrolled (constant push-constant reads).
        {
            let e = (ly + 0u) * TILE + lx;
            bm += pc.w0.x * h_m[e];
            bxx += pc.w0.x * h_xx[e];
            bxy += pc.w0.x * h_xy[e];
        }
        {
            let e = (ly + 1u) * TILE + lx;
            bm += pc.w0.y * h_m[e];
            bxx += pc.w0.y * h_xx[e];
            bxy += pc.w0.y * h_xy[e];
        }
        {
            let e = (ly + 2u) * TILE + lx;
            bm += pc.w0.z * h_m[e];
            bxx += pc.w0.z * h_xx[e];
            bxy += pc.w0.z * h_xy[e];
        }
        {
            let e = (ly + 3u) * TILE + lx;
            bm += pc.w0.w * h_m[e];
            bxx += pc.w0.w * h_xx[e];
            bxy += pc.w0.w * h_xy[e];
        }
        {
            let e = (ly + 4u) * TILE + lx;
            bm += pc.w1.x * h_m[e];
            bxx += pc.w1.x * h_xx[e];
            bxy += pc.w1.x * h_xy[e];
        }
        {
            let e = (ly + 5u) * TILE + lx;
            bm += pc.w1.y * h_m[e];
            bxx += pc.w1.y * h_xx[e];
            bxy += pc.w1.y * h_xy[e];
        }
        {
            let e = (ly + 6u) * TILE + lx;
            bm += pc.w1.z * h_m[e];
            bxx += pc.w1.z * h_xx[e];
            bxy += pc.w1.z * h_xy[e];
        }
        {
            let e = (ly + 7u) * TILE + lx;
            bm += pc.w1.w * h_m[e];
            bxx += pc.w1.w * h_xx[e];
            bxy += pc.w1.w * h_xy[e];
        }
        {
            let e = (ly + 8u) * TILE + lx;
            bm += pc.w2.x * h_m[e];
            bxx += pc.w2.x * h_xx[e];
            bxy += pc.w2.x * h_xy[e];
        }
        {
            let e = (ly + 9u) * TILE + lx;
            bm += pc.w2.y * h_m[e];
            bxx += pc.w2.y * h_xx[e];
            bxy += pc.w2.y * h_xy[e];
        }
        {
            let e = (ly + 10u) * TILE + lx;
            bm += pc.w2.z * h_m[e];
            bxx += pc.w2.z * h_xx[e];
            bxy += pc.w2.z * h_xy[e];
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
        var wgt = 1.0;
        if pc.head_weight != 1.0 && ((head_mask[p >> 5u] >> (p & 31u)) & 1u) == 1u {
            wgt = pc.head_weight;
        }
        grad[3u * p + c] = wgt * (pc.k_l1 * sign + pc.k_ssim * (bm + 2.0 * x * bxx + y * bxy));
    }
    }
}
