// Stage 1 forward (project::project): one thread per Gaussian. Culled Gaussians get all-zero
// outputs (radius 0).
#include "common/util.wgsl"
#include "common/project_fwd.wgsl"

@group(0) @binding(0) var<storage, read> positions: array<f32>;
@group(0) @binding(1) var<storage, read> log_scales: array<f32>;
@group(0) @binding(2) var<storage, read> rotations: array<f32>;
@group(0) @binding(3) var<storage, read> opacity_logits: array<f32>;
@group(0) @binding(4) var<storage, read> sh: array<f32>;
@group(0) @binding(5) var<storage, read_write> out_means2d: array<f32>;
@group(0) @binding(6) var<storage, read_write> out_conics: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_depths: array<f32>;
@group(0) @binding(8) var<storage, read_write> out_radii: array<u32>;
@group(0) @binding(9) var<storage, read_write> out_extents: array<f32>;
@group(0) @binding(10) var<storage, read_write> out_colors: array<f32>;
@group(0) @binding(11) var<storage, read_write> out_opacities: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, nwg) * 64u + li;
    if i >= pc.n {
        return;
    }
    let f = project_fwd(i);
    if f.ok {
        out_means2d[2u * i] = f.mean2d.x;
        out_means2d[2u * i + 1u] = f.mean2d.y;
        out_conics[3u * i] = f.conic.x;
        out_conics[3u * i + 1u] = f.conic.y;
        out_conics[3u * i + 2u] = f.conic.z;
        out_depths[i] = f.t.z;
        out_radii[i] = f.radius;
        out_extents[2u * i] = f.extent.x;
        out_extents[2u * i + 1u] = f.extent.y;
        out_colors[3u * i] = f.color.x;
        out_colors[3u * i + 1u] = f.color.y;
        out_colors[3u * i + 2u] = f.color.z;
        out_opacities[i] = f.opacity;
    } else {
        out_means2d[2u * i] = 0.0;
        out_means2d[2u * i + 1u] = 0.0;
        out_conics[3u * i] = 0.0;
        out_conics[3u * i + 1u] = 0.0;
        out_conics[3u * i + 2u] = 0.0;
        out_depths[i] = 0.0;
        out_radii[i] = 0u;
        out_extents[2u * i] = 0.0;
        out_extents[2u * i + 1u] = 0.0;
        out_colors[3u * i] = 0.0;
        out_colors[3u * i + 1u] = 0.0;
        out_colors[3u * i + 2u] = 0.0;
        out_opacities[i] = 0.0;
    }
}
