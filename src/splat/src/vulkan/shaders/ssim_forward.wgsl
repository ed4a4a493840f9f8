// Fused L1 + SSIM, pass 1 (loss::ssim_plane forward): one workgroup of 64 invocations (four
// pixels each) per 16x16 tile and channel (z). Loads the tile with a 5-pixel halo (zero padding), blurs x, y, x², y², xy separably in
// shared memory (horizontal then vertical, as the CPU), evaluates the SSIM map and writes the
// three per-pixel factors that pass 2 blurs (dS/dmu_x, dS/dE[x²], dS/dE[xy]) plus per-tile
// partial sums of SSIM and |x - y|.
#include "common/util.wgsl"
#include "common/loss_params.wgsl"

@group(0) @binding(0) var<storage, read> img: array<f32>;
@group(0) @binding(1) var<storage, read> target_img: array<f32>;
// [c * W * H + p]
@group(0) @binding(2) var<storage, read_write> g_m: array<f32>;
@group(0) @binding(3) var<storage, read_write> g_xx: array<f32>;
@group(0) @binding(4) var<storage, read_write> g_xy: array<f32>;
// [c * num_tiles + tile]: (ssim sum, l1 sum)
@group(0) @binding(5) var<storage, read_write> partials: array<vec2<f32>>;

var<workgroup> s_x: array<f32, 676>;
var<workgroup> s_y: array<f32, 676>;
// Horizontally blurred rows: [row * 16 + col], 26 rows.
var<workgroup> h_x: array<f32, 416>;
var<workgroup> h_y: array<f32, 416>;
var<workgroup> h_xx: array<f32, 416>;
var<workgroup> h_yy: array<f32, 416>;
var<workgroup> h_xy: array<f32, 416>;
var<workgroup> s_red: array<vec2<f32>, 32>;

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_id) sg_id: u32,
    @builtin(subgroup_invocation_id) sg_lane: u32,
    @builtin(num_subgroups) num_sg: u32,
) {
    let tile = wg.x + wg.y * nwg.x;
    let c = wg.z;
    if tile >= pc.num_tiles {
        return;
    }
    let w = pc.width;
    let h = pc.height;
    let x0 = i32((tile % pc.tiles_x) * TILE) - i32(R);
    let y0 = i32((tile / pc.tiles_x) * TILE) - i32(R);
    for (var e = li; e < EXT * EXT; e += 64u) {
        let xx = x0 + i32(e % EXT);
        let yy = y0 + i32(e / EXT);
        var a = 0.0;
        var b = 0.0;
        if xx >= 0 && yy >= 0 && xx < i32(w) && yy < i32(h) {
            let p = u32(yy) * w + u32(xx);
            a = img[3u * p + c];
            b = target_img[3u * p + c];
        }
        s_x[e] = a;
        s_y[e] = b;
    }
    workgroupBarrier();
    for (var e = li; e < EXT * TILE; e += 64u) {
        let row = e / TILE;
        let col = e % TILE;
        var sx = 0.0;
        var sy = 0.0;
        var sxx = 0.0;
        var syy = 0.0;
        var sxy = 0.0;
        // The 11 taps unrolled (constant push-constant reads).
        {
            let a = s_x[row * EXT + col + 0u];
            let b = s_y[row * EXT + col + 0u];
            sx += pc.w0.x * a;
            sy += pc.w0.x * b;
            sxx += pc.w0.x * (a * a);
            syy += pc.w0.x * (b * b);
            sxy += pc.w0.x * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 1u];
            let b = s_y[row * EXT + col + 1u];
            sx += pc.w0.y * a;
            sy += pc.w0.y * b;
            sxx += pc.w0.y * (a * a);
            syy += pc.w0.y * (b * b);
            sxy += pc.w0.y * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 2u];
            let b = s_y[row * EXT + col + 2u];
            sx += pc.w0.z * a;
            sy += pc.w0.z * b;
            sxx += pc.w0.z * (a * a);
            syy += pc.w0.z * (b * b);
            sxy += pc.w0.z * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 3u];
            let b = s_y[row * EXT + col + 3u];
            sx += pc.w0.w * a;
            sy += pc.w0.w * b;
            sxx += pc.w0.w * (a * a);
            syy += pc.w0.w * (b * b);
            sxy += pc.w0.w * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 4u];
            let b = s_y[row * EXT + col + 4u];
            sx += pc.w1.x * a;
            sy += pc.w1.x * b;
            sxx += pc.w1.x * (a * a);
            syy += pc.w1.x * (b * b);
            sxy += pc.w1.x * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 5u];
            let b = s_y[row * EXT + col + 5u];
            sx += pc.w1.y * a;
            sy += pc.w1.y * b;
            sxx += pc.w1.y * (a * a);
            syy += pc.w1.y * (b * b);
            sxy += pc.w1.y * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 6u];
            let b = s_y[row * EXT + col + 6u];
            sx += pc.w1.z * a;
            sy += pc.w1.z * b;
            sxx += pc.w1.z * (a * a);
            syy += pc.w1.z * (b * b);
            sxy += pc.w1.z * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 7u];
            let b = s_y[row * EXT + col + 7u];
            sx += pc.w1.w * a;
            sy += pc.w1.w * b;
            sxx += pc.w1.w * (a * a);
            syy += pc.w1.w * (b * b);
            sxy += pc.w1.w * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 8u];
            let b = s_y[row * EXT + col + 8u];
            sx += pc.w2.x * a;
            sy += pc.w2.x * b;
            sxx += pc.w2.x * (a * a);
            syy += pc.w2.x * (b * b);
            sxy += pc.w2.x * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 9u];
            let b = s_y[row * EXT + col + 9u];
            sx += pc.w2.y * a;
            sy += pc.w2.y * b;
            sxx += pc.w2.y * (a * a);
            syy += pc.w2.y * (b * b);
            sxy += pc.w2.y * (a * b);
        }
        {
            let a = s_x[row * EXT + col + 10u];
            let b = s_y[row * EXT + col + 10u];
            sx += pc.w2.z * a;
            sy += pc.w2.z * b;
            sxx += pc.w2.z * (a * a);
            syy += pc.w2.z * (b * b);
            sxy += pc.w2.z * (a * b);
        }
        h_x[e] = sx;
        h_y[e] = sy;
        h_xx[e] = sxx;
        h_yy[e] = syy;
        h_xy[e] = sxy;
    }
    workgroupBarrier();
    var part = vec2<f32>(0.0);
    // 64 invocations, four pixels each (rows li / 16 + 4 q).
    for (var q = 0u; q < 4u; q++) {
    let lx = li % TILE;
    let ly = li / TILE + 4u * q;
    let px = (tile % pc.tiles_x) * TILE + lx;
    let py = (tile / pc.tiles_x) * TILE + ly;
    if px < w && py < h {
        var ux = 0.0;
        var uy = 0.0;
        var exx = 0.0;
        var eyy = 0.0;
        var exy = 0.0;
        // The 11 taps unrolled (constant push-constant reads).
        {
            let e = (ly + 0u) * TILE + lx;
            ux += pc.w0.x * h_x[e];
            uy += pc.w0.x * h_y[e];
            exx += pc.w0.x * h_xx[e];
            eyy += pc.w0.x * h_yy[e];
            exy += pc.w0.x * h_xy[e];
        }
        {
            let e = (ly + 1u) * TILE + lx;
            ux += pc.w0.y * h_x[e];
            uy += pc.w0.y * h_y[e];
            exx += pc.w0.y * h_xx[e];
            eyy += pc.w0.y * h_yy[e];
            exy += pc.w0.y * h_xy[e];
        }
        {
            let e = (ly + 2u) * TILE + lx;
            ux += pc.w0.z * h_x[e];
            uy += pc.w0.z * h_y[e];
            exx += pc.w0.z * h_xx[e];
            eyy += pc.w0.z * h_yy[e];
            exy += pc.w0.z * h_xy[e];
        }
        {
            let e = (ly + 3u) * TILE + lx;
            ux += pc.w0.w * h_x[e];
            uy += pc.w0.w * h_y[e];
            exx += pc.w0.w * h_xx[e];
            eyy += pc.w0.w * h_yy[e];
            exy += pc.w0.w * h_xy[e];
        }
        {
            let e = (ly + 4u) * TILE + lx;
            ux += pc.w1.x * h_x[e];
            uy += pc.w1.x * h_y[e];
            exx += pc.w1.x * h_xx[e];
            eyy += pc.w1.x * h_yy[e];
            exy += pc.w1.x * h_xy[e];
        }
        {
            let e = (ly + 5u) * TILE + lx;
            ux += pc.w1.y * h_x[e];
            uy += pc.w1.y * h_y[e];
            exx += pc.w1.y * h_xx[e];
            eyy += pc.w1.y * h_yy[e];
            exy += pc.w1.y * h_xy[e];
        }
        {
            let e = (ly + 6u) * TILE + lx;
            ux += pc.w1.z * h_x[e];
            uy += pc.w1.z * h_y[e];
            exx += pc.w1.z * h_xx[e];
            eyy += pc.w1.z * h_yy[e];
            exy += pc.w1.z * h_xy[e];
        }
        {
            let e = (ly + 7u) * TILE + lx;
            ux += pc.w1.w * h_x[e];
            uy += pc.w1.w * h_y[e];
            exx += pc.w1.w * h_xx[e];
            eyy += pc.w1.w * h_yy[e];
            exy += pc.w1.w * h_xy[e];
        }
        {
            let e = (ly + 8u) * TILE + lx;
            ux += pc.w2.x * h_x[e];
            uy += pc.w2.x * h_y[e];
            exx += pc.w2.x * h_xx[e];
            eyy += pc.w2.x * h_yy[e];
            exy += pc.w2.x * h_xy[e];
        }
        {
            let e = (ly + 9u) * TILE + lx;
            ux += pc.w2.y * h_x[e];
            uy += pc.w2.y * h_y[e];
            exx += pc.w2.y * h_xx[e];
            eyy += pc.w2.y * h_yy[e];
            exy += pc.w2.y * h_xy[e];
        }
        {
            let e = (ly + 10u) * TILE + lx;
            ux += pc.w2.z * h_x[e];
            uy += pc.w2.z * h_y[e];
            exx += pc.w2.z * h_xx[e];
            eyy += pc.w2.z * h_yy[e];
            exy += pc.w2.z * h_xy[e];
        }
        let sx = exx - ux * ux;
        let sy = eyy - uy * uy;
        let sxy = exy - ux * uy;
        let a1 = 2.0 * ux * uy + SSIM_C1;
        let a2 = 2.0 * sxy + SSIM_C2;
        let b1 = ux * ux + uy * uy + SSIM_C1;
        let b2 = sx + sy + SSIM_C2;
        let d = b1 * b2;
        let s = a1 * a2 / d;
        let dn = 2.0 * uy * (a2 - a1);
        let dd = 2.0 * ux * (b2 - b1);
        let p = py * w + px;
        let plane = c * w * h;
        g_m[plane + p] = (dn - s * dd) / d;
        g_xx[plane + p] = -s * b1 / d;
        g_xy[plane + p] = 2.0 * a1 / d;
        let centre = (ly + R) * EXT + lx + R;
        part += vec2<f32>(s, abs(s_x[centre] - s_y[centre]));
    }
    }
    let sg = subgroupAdd(part);
    if sg_lane == 0u {
        s_red[sg_id] = sg;
    }
    workgroupBarrier();
    if li == 0u {
        var t = vec2<f32>(0.0);
        for (var k = 0u; k < num_sg; k++) {
            t += s_red[k];
        }
        partials[c * pc.num_tiles + tile] = t;
    }
}
