// Tile intersection tests (tiles::pixel_span, tile_rect, min_quadratic_over_box,
// tile_intersects). Expects module-scope `means2d`, `conics`, `extents` f32 arrays and push
// constants `pc: TileParams`.

const TILE: u32 = 16u;

struct TileParams {
    width: u32,
    height: u32,
    tiles_x: u32,
    n: u32,
    alpha_min: f32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

var<push_constant> pc: TileParams;

// (lo, hi, ok) of pixels whose centre lies in [m - e, m + e], clipped to [0, size).
fn pixel_span(m: f32, e: f32, size: u32) -> vec3<u32> {
    let lo = ceil(m - e - 0.5);
    let hi = floor(m + e - 0.5);
    let last = f32(size - 1u);
    if is_nan(hi) || is_nan(lo) || hi < 0.0 || lo > last {
        return vec3<u32>(0u, 0u, 0u);
    }
    var l = 0u;
    if lo > 0.0 {
        l = u32(lo);
    }
    var h = size - 1u;
    if hi < last {
        h = u32(hi);
    }
    return vec3<u32>(l, h, select(0u, 1u, l <= h));
}

fn quad(a: f32, b: f32, c: f32, dx: f32, dy: f32) -> f32 {
    return a * dx * dx + 2.0 * b * dx * dy + c * dy * dy;
}

fn min_quadratic_over_box(conic: vec3<f32>, x0: f32, x1: f32, y0: f32, y1: f32) -> f32 {
    if x0 <= 0.0 && 0.0 <= x1 && y0 <= 0.0 && 0.0 <= y1 {
        return 0.0;
    }
    let a = conic.x;
    let b = conic.y;
    let c = conic.z;
    let ay0 = quad(a, b, c, x0, clamp(-b * x0 / c, y0, y1));
    let ay1 = quad(a, b, c, x1, clamp(-b * x1 / c, y0, y1));
    let ax0 = quad(a, b, c, clamp(-b * y0 / a, x0, x1), y0);
    let ax1 = quad(a, b, c, clamp(-b * y1 / a, x0, x1), y1);
    return min(min(min(ay0, ay1), ax0), ax1);
}

fn tile_intersects(i: u32, level: f32, tx: u32, ty: u32) -> bool {
    if is_pos_inf(level) {
        return true;
    }
    let mx = means2d[2u * i];
    let my = means2d[2u * i + 1u];
    let x0 = f32(tx * TILE) + 0.5 - mx;
    let x1 = f32(min(tx * TILE + TILE, pc.width) - 1u) + 0.5 - mx;
    let y0 = f32(ty * TILE) + 0.5 - my;
    let y1 = f32(min(ty * TILE + TILE, pc.height) - 1u) + 0.5 - my;
    let conic = vec3<f32>(conics[3u * i], conics[3u * i + 1u], conics[3u * i + 2u]);
    return min_quadratic_over_box(conic, x0, x1, y0, y1) <= level;
}

// (tx0, tx1, ty0, ty1) inclusive; tx0 > tx1 when the Gaussian touches no tile.
fn tile_rect(i: u32) -> vec4<u32> {
    let sx = pixel_span(means2d[2u * i], extents[2u * i], pc.width);
    let sy = pixel_span(means2d[2u * i + 1u], extents[2u * i + 1u], pc.height);
    if sx.z == 0u || sy.z == 0u {
        return vec4<u32>(1u, 0u, 1u, 0u);
    }
    return vec4<u32>(sx.x / TILE, sx.y / TILE, sy.x / TILE, sy.y / TILE);
}

fn ellipse_level(opacity: f32, alpha_min: f32) -> f32 {
    if alpha_min <= 0.0 {
        return inf();
    }
    let l = max(2.0 * log(opacity / alpha_min), 0.0);
    return l * (1.0 + 1e-3) + 1e-3;
}
