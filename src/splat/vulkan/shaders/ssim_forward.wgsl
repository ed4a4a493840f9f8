// Fused L1 + SSIM, pass 1 (loss::ssim_plane forward): one workgroup per 16x16 tile and channel
// (z). Loads the tile with a 5-pixel halo (zero padding), blurs x, y, x², y², xy separably in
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

@compute @workgroup_size(256)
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
    for (var e = li; e < EXT * EXT; e += 256u) {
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
    for (var e = li; e < EXT * TILE; e += 256u) {
        let row = e / TILE;
        let col = e % TILE;
        var sx = 0.0;
        var sy = 0.0;
        var sxx = 0.0;
        var syy = 0.0;
        var sxy = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let wk = win(k);
            let a = s_x[row * EXT + col + k];
            let b = s_y[row * EXT + col + k];
            sx += wk * a;
            sy += wk * b;
            sxx += wk * (a * a);
            syy += wk * (b * b);
            sxy += wk * (a * b);
        }
        h_x[e] = sx;
        h_y[e] = sy;
        h_xx[e] = sxx;
        h_yy[e] = syy;
        h_xy[e] = sxy;
    }
    workgroupBarrier();
    let lx = li % TILE;
    let ly = li / TILE;
    let px = (tile % pc.tiles_x) * TILE + lx;
    let py = (tile / pc.tiles_x) * TILE + ly;
    var part = vec2<f32>(0.0);
    if px < w && py < h {
        var ux = 0.0;
        var uy = 0.0;
        var exx = 0.0;
        var eyy = 0.0;
        var exy = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let wk = win(k);
            let e = (ly + k) * TILE + lx;
            ux += wk * h_x[e];
            uy += wk * h_y[e];
            exx += wk * h_xx[e];
            eyy += wk * h_yy[e];
            exy += wk * h_xy[e];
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
        part = vec2<f32>(s, abs(s_x[centre] - s_y[centre]));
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
