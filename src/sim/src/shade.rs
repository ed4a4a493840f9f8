//! Appearance: procedural textures per material (value noise in world space and patterns in
//! texture space), sun and sky lighting with a shadow map and canopy ambient occlusion, and the
//! camera's sensor model (vignetting, shot and read noise, sRGB encoding).

use nalgebra::Vector3;
use rayon::prelude::*;

use super::raster::{bin, ScreenTri, TILE};
use super::scene::{Lighting, Material, SceneMesh};

/// Integer lattice hash to `[0, 1)` (each coordinate mixed in turn, so lattice axes do not
/// correlate).
#[inline]
fn hash3(x: i32, y: i32, z: i32, salt: u32) -> f32 {
    let mut h = salt.wrapping_mul(0x9e37_79b9) ^ 0x85eb_ca6b;
    for v in [x as u32, y as u32, z as u32] {
        h ^= v;
        h = h.wrapping_mul(0x7feb_352d);
        h ^= h >> 15;
        h = h.wrapping_mul(0x846c_a68b);
        h ^= h >> 16;
    }
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Trilinear value noise in `[0, 1)` with smoothstep interpolation.
fn value_noise(p: [f64; 3], salt: u32) -> f32 {
    let f = [p[0].floor(), p[1].floor(), p[2].floor()];
    let i = [f[0] as i32, f[1] as i32, f[2] as i32];
    let t = [(p[0] - f[0]) as f32, (p[1] - f[1]) as f32, (p[2] - f[2]) as f32];
    let s = t.map(|t| t * t * (3.0 - 2.0 * t));
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let wx = if dx == 1 { s[0] } else { 1.0 - s[0] };
                let wy = if dy == 1 { s[1] } else { 1.0 - s[1] };
                let wz = if dz == 1 { s[2] } else { 1.0 - s[2] };
                acc += wx * wy * wz * hash3(i[0] + dx, i[1] + dy, i[2] + dz, salt);
            }
        }
    }
    acc
}

fn noise_at(p: &Vector3<f64>, freq: f64, salt: u32) -> f32 {
    value_noise([p.x * freq, p.y * freq, p.z * freq], salt)
}

fn mix3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    let t = t.clamp(0.0, 1.0);
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn mul3(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Albedo of `material` at world point `p` and texture coordinates `uv`, from the interpolated
/// vertex albedo `base`.
fn textured(material: Material, base: [f32; 3], uv: [f32; 2], pattern: f32, p: &Vector3<f64>) -> [f32; 3] {
    match material {
        Material::Soil => {
            let clods = noise_at(p, 40.0, 1);
            let crumbs = noise_at(p, 180.0, 2);
            let grains = noise_at(p, 700.0, 3);
            let f = 0.45 + 0.35 * clods + 0.3 * crumbs + 0.2 * grains;
            let stone = ((noise_at(p, 70.0, 4) - 0.8) * 5.0).clamp(0.0, 1.0);
            mix3(mul3(base, f), [0.36, 0.34, 0.31], stone)
        }
        Material::Head => {
            // Spikelets alternate on the two sides of the rachis: bumps along u, offset by half
            // a period between the two halves of the circumference.
            let v = uv[1] * std::f32::consts::TAU;
            let side = if v.cos() >= 0.0 { 0.0 } else { 0.5 };
            let phase = uv[0] * pattern + side;
            let bump = 0.5 - 0.5 * (phase * std::f32::consts::TAU).cos();
            let groove = v.sin().abs().powi(8);
            let fine = noise_at(p, 900.0, 5);
            let f = (0.72 + 0.38 * bump.powf(0.7)) * (1.0 - 0.22 * groove) * (0.92 + 0.16 * fine);
            mul3(base, f)
        }
        Material::Leaf => {
            let veins = 1.0 + 0.06 * (uv[1] * pattern * std::f32::consts::TAU).cos();
            let midrib = 1.0 + 0.25 * (-((uv[1] - 0.5) / 0.05).powi(2)).exp();
            let mottle = 0.85 + 0.3 * noise_at(p, 60.0, 6);
            let dry = ((uv[0] - 0.8) * 4.0).clamp(0.0, 1.0) * noise_at(p, 8.0, 7);
            mix3(mul3(base, veins * midrib * mottle), [0.36, 0.30, 0.14], dry)
        }
        Material::Stem => mul3(base, 0.9 + 0.2 * noise_at(p, 300.0, 8)),
        Material::Awn => mul3(base, 0.85 + 0.3 * noise_at(p, 200.0, 9)),
        Material::Flat => base,
    }
}

/// Orthographic depth map of the scene seen from the sun.
#[derive(Debug)]
pub(crate) struct ShadowMap {
    u: Vector3<f64>,
    v: Vector3<f64>,
    l: Vector3<f64>,
    origin: [f64; 2],
    texel: f64,
    size: usize,
    /// Distance along the light's travel (`-p . l`) of the first surface per texel.
    depth: Vec<f32>,
}

impl ShadowMap {
    /// Renders the depth of `meshes` from the sun over the box `lo..hi` (geometry outside the box
    /// casts no shadow, and points outside it are lit).
    pub fn build(
        meshes: &[&SceneMesh],
        light: &Lighting,
        lo: Vector3<f64>,
        hi: Vector3<f64>,
        size: u32,
    ) -> Self {
        let l = light.sun_dir.normalize();
        let reference = if l.z.abs() < 0.95 { Vector3::z() } else { Vector3::x() };
        let u = l.cross(&reference).normalize();
        let v = l.cross(&u);
        let mut umin = [f64::INFINITY; 2];
        let mut umax = [f64::NEG_INFINITY; 2];
        for k in 0..8 {
            let c = Vector3::new(
                if k & 1 == 0 { lo.x } else { hi.x },
                if k & 2 == 0 { lo.y } else { hi.y },
                if k & 4 == 0 { lo.z } else { hi.z },
            );
            let q = [c.dot(&u), c.dot(&v)];
            for i in 0..2 {
                umin[i] = umin[i].min(q[i]);
                umax[i] = umax[i].max(q[i]);
            }
        }
        let size = size.max(16) as usize;
        let texel = (umax[0] - umin[0]).max(umax[1] - umin[1]) / size as f64;
        let mut map =
            ShadowMap { u, v, l, origin: umin, texel, size, depth: vec![f32::INFINITY; size * size] };
        let mut tris = Vec::new();
        for (mi, m) in meshes.iter().enumerate() {
            let proj: Vec<([f64; 2], f64)> = m.mesh.vertices.iter().map(|p| map.to_map(p)).collect();
            for (ti, t) in m.mesh.triangles.iter().enumerate() {
                let c = [proj[t[0] as usize], proj[t[1] as usize], proj[t[2] as usize]];
                if let Some(st) =
                    ScreenTri::orthographic(c.map(|c| c.0), c.map(|c| c.1), mi as u32, ti as u32)
                {
                    tris.push(st);
                }
            }
        }
        let bins = bin(&tris, 0..tris.len(), size, size);
        let tiles_x = bins.tiles_x;
        map.depth.par_chunks_mut(size * TILE).enumerate().for_each(|(ty, band)| {
            let rows = band.len() / size;
            for tx in 0..tiles_x {
                for &ti in &bins.bins[ty * tiles_x + tx] {
                    let t = &tris[ti as usize];
                    let x0 = t.bbox[0].max((tx * TILE) as i64);
                    let x1 = t.bbox[2].min(((tx + 1) * TILE).min(size) as i64 - 1);
                    let y0 = t.bbox[1].max((ty * TILE) as i64);
                    let y1 = t.bbox[3].min((ty * TILE + rows) as i64 - 1);
                    for py in y0..=y1 {
                        for px in x0..=x1 {
                            if let Some(l) = t.inside([px as f64 + 0.5, py as f64 + 0.5]) {
                                let d = t.affine(&l) as f32;
                                let i = (py as usize - ty * TILE) * size + px as usize;
                                if d < band[i] {
                                    band[i] = d;
                                }
                            }
                        }
                    }
                }
            }
        });
        map
    }

    /// Map coordinates (texels) and depth of a world point.
    fn to_map(&self, p: &Vector3<f64>) -> ([f64; 2], f64) {
        (
            [(p.dot(&self.u) - self.origin[0]) / self.texel, (p.dot(&self.v) - self.origin[1]) / self.texel],
            -p.dot(&self.l),
        )
    }

    /// Fraction of the sun visible from `p` (2x2 percentage-closer filtering); `ndl` = cosine
    /// of the angle between the surface normal and the sun, for the slope-scaled bias.
    pub fn visibility(&self, p: &Vector3<f64>, ndl: f64) -> f32 {
        let ([x, y], d) = self.to_map(p);
        let tan = (1.0 - ndl * ndl).max(0.0).sqrt() / ndl.abs().max(0.25);
        let bias = (self.texel * (1.5 + 1.5 * tan) + 0.0015) as f32;
        let (fx, fy) = (x - 0.5, y - 0.5);
        let (ix, iy) = (fx.floor(), fy.floor());
        let (tx, ty) = ((fx - ix) as f32, (fy - iy) as f32);
        let lit = |i: f64, j: f64| -> f32 {
            if i < 0.0 || j < 0.0 || i >= self.size as f64 || j >= self.size as f64 {
                return 1.0;
            }
            let stored = self.depth[j as usize * self.size + i as usize];
            if d as f32 <= stored + bias {
                1.0
            } else {
                0.0
            }
        };
        let a = lit(ix, iy) * (1.0 - tx) + lit(ix + 1.0, iy) * tx;
        let b = lit(ix, iy + 1.0) * (1.0 - tx) + lit(ix + 1.0, iy + 1.0) * tx;
        a * (1.0 - ty) + b * ty
    }
}

/// Ambient occlusion of the canopy: full sky outside the plot footprint, darker deeper below
/// the canopy top inside it (soft 5 cm edge).
fn canopy_ao(light: &Lighting, p: &Vector3<f64>) -> f32 {
    let [x0, y0, x1, y1] = light.canopy_xy;
    let inside = (p.x - x0).min(x1 - p.x).min(p.y - y0).min(y1 - p.y);
    let w = ((inside + 0.05) / 0.1).clamp(0.0, 1.0) as f32;
    let depth = (light.canopy_top - p.z).max(0.0);
    let ao = 0.22 + 0.78 * (-depth / 0.28).exp() as f32;
    1.0 - w * (1.0 - ao)
}

/// Linear radiance of the surface point at source barycentrics `b` of triangle `tri` of `m`,
/// seen from `eye`.
pub(crate) fn shade(
    m: &SceneMesh,
    tri: usize,
    b: [f64; 3],
    eye: &Vector3<f64>,
    light: &Lighting,
    shadow: Option<&ShadowMap>,
) -> [f32; 3] {
    let t = m.mesh.triangles[tri];
    let idx = [t[0] as usize, t[1] as usize, t[2] as usize];
    let p = m.mesh.vertices[idx[0]] * b[0] + m.mesh.vertices[idx[1]] * b[1] + m.mesh.vertices[idx[2]] * b[2];
    let mut n = m.normals[idx[0]] * b[0] + m.normals[idx[1]] * b[1] + m.normals[idx[2]] * b[2];
    if n.norm() < 1e-12 {
        let [a, bb, c] = m.mesh.corners(tri);
        n = (bb - a).cross(&(c - a));
    }
    let mut n = n.normalize();
    let view = (eye - p).normalize();
    let two_sided = matches!(m.material, Material::Leaf | Material::Awn);
    if two_sided && n.dot(&view) < 0.0 {
        n = -n;
    }
    let f = |k: usize| {
        b[0] as f32 * m.albedo[idx[0]][k]
            + b[1] as f32 * m.albedo[idx[1]][k]
            + b[2] as f32 * m.albedo[idx[2]][k]
    };
    let uvf = |k: usize| {
        b[0] as f32 * m.uv[idx[0]][k] + b[1] as f32 * m.uv[idx[1]][k] + b[2] as f32 * m.uv[idx[2]][k]
    };
    let albedo = textured(m.material, [f(0), f(1), f(2)], [uvf(0), uvf(1)], m.pattern, &p);
    let l = light.sun_dir;
    let ndl = n.dot(&l);
    let direct = if ndl > 0.0 {
        ndl as f32
    } else if two_sided {
        // Light transmitted through a thin blade.
        0.3 * (-ndl) as f32
    } else {
        0.0
    };
    let sun_vis = match shadow {
        Some(s) if direct > 0.0 => s.visibility(&p, ndl),
        _ => 1.0,
    };
    let ambient = canopy_ao(light, &p) * (0.55 + 0.45 * n.z as f32);
    let (spec_k, shininess) = match m.material {
        Material::Head => (0.05, 24),
        Material::Leaf => (0.08, 40),
        Material::Stem | Material::Awn => (0.04, 20),
        Material::Soil | Material::Flat => (0.0, 1),
    };
    let spec = if spec_k > 0.0 && ndl > 0.0 {
        let h = (l + view).normalize();
        spec_k * (n.dot(&h).max(0.0) as f32).powi(shininess) * sun_vis
    } else {
        0.0
    };
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = albedo[k] * (light.sun[k] * direct * sun_vis + light.sky[k] * ambient) + spec * light.sun[k];
    }
    out
}

/// The camera's response.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Sensor {
    pub exposure: f32,
    /// Read noise standard deviation (linear units of full scale).
    pub read_sigma: f32,
    /// Shot noise variance per unit of signal.
    pub shot_gain: f32,
    pub vignetting: bool,
}

impl Default for Sensor {
    fn default() -> Self {
        Self { exposure: 0.85, read_sigma: 0.003, shot_gain: 0.0003, vignetting: true }
    }
}

/// sRGB transfer function, `v` in `[0, 1]`.
pub(crate) fn srgb_encode(v: f32) -> f32 {
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// Inverse of [`srgb_encode`].
#[cfg(test)]
pub(crate) fn srgb_decode(v: f32) -> f32 {
    if v <= 0.040_45 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// 8-bit value of linear `v` with optional additive noise `n` (already scaled).
#[inline]
pub(crate) fn encode_u8(v: f32) -> u8 {
    (srgb_encode(v.clamp(0.0, 1.0)) * 255.0).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_bounded_and_continuous() {
        let mut prev = value_noise([0.0, 0.3, 0.7], 1);
        for i in 1..1000 {
            let x = i as f64 * 0.001;
            let v = value_noise([x, 0.3, 0.7], 1);
            assert!((0.0..1.0).contains(&v));
            assert!((v - prev).abs() < 0.01, "jump at {x}");
            prev = v;
        }
    }

    #[test]
    fn srgb_round_trip() {
        for i in 0..=100 {
            let v = i as f32 / 100.0;
            assert!((srgb_decode(srgb_encode(v)) - v).abs() < 1e-5);
        }
        assert_eq!(encode_u8(1.5), 255);
        assert_eq!(encode_u8(-0.1), 0);
    }

    #[test]
    fn canopy_darkens_ambient_inside_the_plot_only() {
        let light = Lighting {
            sun_dir: Vector3::z(),
            sun: [1.0; 3],
            sky: [0.3; 3],
            canopy_top: 0.9,
            canopy_xy: [0.0, 0.0, 1.0, 1.5],
        };
        let outside = canopy_ao(&light, &Vector3::new(-0.5, 0.5, 0.0));
        let under = canopy_ao(&light, &Vector3::new(0.5, 0.7, 0.0));
        let top = canopy_ao(&light, &Vector3::new(0.5, 0.7, 0.9));
        assert_eq!(outside, 1.0);
        assert!(under < 0.3 && (top - 1.0).abs() < 1e-6);
    }
}
