// Fused L1 + SSIM, pass 3: one workgroup sums the per-tile partials (fixed order) into
// (loss, l1, ssim), each a mean over all pixels and channels.
#include "common/util.wgsl"
#include "common/loss_params.wgsl"

@group(0) @binding(0) var<storage, read> partials: array<vec2<f32>>;
@group(0) @binding(1) var<storage, read_write> result: array<f32>;

var<workgroup> s_sum: array<vec2<f32>, 256>;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) li: u32) {
    let count = 3u * pc.num_tiles;
    var t = vec2<f32>(0.0);
    for (var k = li; k < count; k += 256u) {
        t += partials[k];
    }
    s_sum[li] = t;
    workgroupBarrier();
    if li == 0u {
        var s = vec2<f32>(0.0);
        for (var k = 0u; k < 256u; k++) {
            s += s_sum[k];
        }
        let total = f32(3u * pc.width * pc.height);
        let ssim = s.x / total;
        let l1 = s.y / total;
        result[0] = (1.0 - pc.lambda) * l1 + pc.lambda * (1.0 - ssim);
        result[1] = l1;
        result[2] = ssim;
    }
}
