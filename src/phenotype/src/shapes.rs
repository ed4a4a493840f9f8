//! Test-only analytic shapes with known geometry: ellipsoid surfaces, bent spindles, noise.

use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn unit_vector(rng: &mut ChaCha8Rng) -> [f64; 3] {
    loop {
        let v: [f64; 3] =
            [StandardNormal.sample(rng), StandardNormal.sample(rng), StandardNormal.sample(rng)];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if n > 1e-9 {
            return [v[0] / n, v[1] / n, v[2] / n];
        }
    }
}

/// `n` points uniformly distributed (by area) on the surface of an axis-aligned ellipsoid
/// with semi-axes `axes` (x, y, z) centred at `centre`: sphere samples scaled, accepted with
/// probability proportional to the area stretch.
pub fn ellipsoid_surface(rng: &mut ChaCha8Rng, n: usize, axes: [f64; 3], centre: [f64; 3]) -> Vec<[f64; 3]> {
    let [a, b, c] = axes;
    let gmax = (b * c).max(a * c).max(a * b);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let u = unit_vector(rng);
        let g = ((b * c * u[0]).powi(2) + (a * c * u[1]).powi(2) + (a * b * u[2]).powi(2)).sqrt();
        if rng.gen::<f64>() * gmax <= g {
            out.push([centre[0] + a * u[0], centre[1] + b * u[1], centre[2] + c * u[2]]);
        }
    }
    out
}

/// A bent spindle: a tube around a circular arc of radius `bend_radius` and arc length
/// `length`, lying in the x-z plane (chord along x, bulging towards +z), with the parabolic
/// cross-section radius `r(s) = r_max (1 - (2 s / length)^2)` (pointed tips). Point density
/// along the arc is proportional to r(s) and uniform around it (uniform by area up to the
/// small bend and slope factors of the tube).
pub fn bent_spindle(
    rng: &mut ChaCha8Rng,
    n: usize,
    length: f64,
    bend_radius: f64,
    r_max: f64,
) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let u: f64 = rng.gen_range(-1.0..1.0);
        let r = r_max * (1.0 - u * u);
        if rng.gen::<f64>() * r_max > r {
            continue;
        }
        let theta = u * length / 2.0 / bend_radius;
        // Centre line: x = R sin(theta), z = R cos(theta) - R cos(theta_max) (tips at z = 0).
        let (st, ct) = theta.sin_cos();
        let centre = [bend_radius * st, 0.0, bend_radius * ct];
        // In-plane normal (pointing away from the bend centre) and the out-of-plane binormal.
        let normal = [st, 0.0, ct];
        let phi: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
        let (sp, cp) = phi.sin_cos();
        out.push([centre[0] + r * cp * normal[0], r * sp, centre[2] + r * cp * normal[2]]);
    }
    out
}

/// `n` points uniform in the axis-aligned box `centre ± half`.
pub fn uniform_box(rng: &mut ChaCha8Rng, n: usize, half: [f64; 3], centre: [f64; 3]) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| {
            [
                centre[0] + rng.gen_range(-half[0]..half[0]),
                centre[1] + rng.gen_range(-half[1]..half[1]),
                centre[2] + rng.gen_range(-half[2]..half[2]),
            ]
        })
        .collect()
}

/// `n` points at a distance uniform in `[r_min, r_max]` from the origin, in random directions.
pub fn shell(rng: &mut ChaCha8Rng, n: usize, r_min: f64, r_max: f64) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| {
            let u = unit_vector(rng);
            let r = rng.gen_range(r_min..r_max);
            [u[0] * r, u[1] * r, u[2] * r]
        })
        .collect()
}

/// Adds isotropic Gaussian jitter of standard deviation `sigma` to every point.
pub fn jitter(rng: &mut ChaCha8Rng, pts: &mut [[f64; 3]], sigma: f64) {
    for p in pts {
        for v in p.iter_mut() {
            let e: f64 = StandardNormal.sample(rng);
            *v += sigma * e;
        }
    }
}

/// Rotates points by `angle` radians about the unit `axis` (Rodrigues), then translates.
pub fn rotate_translate(pts: &mut [[f64; 3]], axis: [f64; 3], angle: f64, t: [f64; 3]) {
    let (s, c) = angle.sin_cos();
    let [kx, ky, kz] = axis;
    for p in pts {
        let [x, y, z] = *p;
        let dot = kx * x + ky * y + kz * z;
        let cross = [ky * z - kz * y, kz * x - kx * z, kx * y - ky * x];
        *p = [
            x * c + cross[0] * s + kx * dot * (1.0 - c) + t[0],
            y * c + cross[1] * s + ky * dot * (1.0 - c) + t[1],
            z * c + cross[2] * s + kz * dot * (1.0 - c) + t[2],
        ];
    }
}
