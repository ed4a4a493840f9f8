// Push constants of the loss kernels; the 11-tap window is loss::gaussian_window().
struct LossParams {
    width: u32,
    height: u32,
    tiles_x: u32,
    num_tiles: u32,
    k_l1: f32,
    k_ssim: f32,
    lambda: f32,
    // Gradient factor of pixels in the head mask (ssim_backward; 1 = unweighted).
    head_weight: f32,
    w0: vec4<f32>,
    w1: vec4<f32>,
    w2: vec4<f32>,
}

var<push_constant> pc: LossParams;

const TILE: u32 = 16u;
const R: u32 = 5u;
// Tile plus halo, per side.
const EXT: u32 = 26u;

const SSIM_C1: f32 = 0.0001;
const SSIM_C2: f32 = 0.0009;

fn win(k: u32) -> f32 {
    if k < 4u {
        return pc.w0[k];
    }
    if k < 8u {
        return pc.w1[k - 4u];
    }
    return pc.w2[k - 8u];
}
