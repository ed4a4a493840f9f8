// Push constants of the rasterizer kernels.
struct RasterParams {
    width: u32,
    height: u32,
    tiles_x: u32,
    num_tiles: u32,
    alpha_min: f32,
    alpha_max: f32,
    t_min: f32,
    _p0: f32,
    background: vec3<f32>,
    _p1: f32,
}

var<push_constant> pc: RasterParams;

const TILE: u32 = 16u;
