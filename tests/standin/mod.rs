//! The stand-in for a trained model of a simulated dataset, shared by tests/segment3d.rs and
//! tests/segment3d_vulkan.rs through `#[path]`.

use std::collections::HashMap;

use wheat3dgs::splat::model::{inverse_sigmoid, Gaussian, Gaussians};
use wheat3dgs::splat::sh::rgb_to_sh_dc;
use wheat3dgs::store::dataset::Dataset;

/// A stand-in for a trained model of a simulated dataset (no training), built directly from the
/// ground truth: every head's surface samples (`gt/heads/<id>.ply`) are cut into `chunks`
/// slices along their principal axis and each slice becomes one Gaussian with the slice's mean
/// and covariance (opacity 0.95) — a solid head, as a trained model at this resolution
/// represents it — plus the dataset's sparse points that are not on a head as clutter (leaves,
/// stems, awns, soil; 8 mm, opacity 0.7), coloured by their point colour.
pub fn standin_model(ds: &Dataset, chunks: usize) -> Gaussians {
    use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
    let mut g = Gaussians::default();
    let push = |g: &mut Gaussians, p: [f32; 3], scale: [f32; 3], q: [f32; 4], op: f32, rgb: [f32; 3]| {
        let mut one = Gaussian {
            position: p,
            log_scale: scale.map(f32::ln),
            rotation: q,
            opacity_logit: inverse_sigmoid(op),
            ..Default::default()
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(rgb[c]);
        }
        g.push(&one);
    };
    let stats = |pts: &[Vector3<f64>]| {
        let n = pts.len() as f64;
        let mean = pts.iter().sum::<Vector3<f64>>() / n;
        let cov = pts.iter().map(|p| (p - mean) * (p - mean).transpose()).sum::<Matrix3<f64>>() / n;
        (mean, cov)
    };
    for h in ds.gt_heads().unwrap().unwrap() {
        let pts: Vec<Vector3<f64>> = ds
            .gt_head_samples(h.id)
            .unwrap()
            .unwrap()
            .iter()
            .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .collect();
        let (mean, cov) = stats(&pts);
        let e = cov.symmetric_eigen();
        let axis = e.eigenvectors.column(e.eigenvalues.imax()).into_owned();
        let mut order: Vec<(f64, usize)> =
            pts.iter().enumerate().map(|(i, p)| ((p - mean).dot(&axis), i)).collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        for c in order.chunks(order.len().div_ceil(chunks)) {
            let slice: Vec<Vector3<f64>> = c.iter().map(|&(_, i)| pts[i]).collect();
            let (m, cov) = stats(&slice);
            let e = cov.symmetric_eigen();
            let mut r = e.eigenvectors;
            if r.determinant() < 0.0 {
                r.column_mut(2).neg_mut();
            }
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            let scale = e.eigenvalues.map(|v| v.max(0.0).sqrt().max(5e-4) as f32);
            push(
                &mut g,
                [m.x as f32, m.y as f32, m.z as f32],
                [scale[0], scale[1], scale[2]],
                [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                0.95,
                [0.75, 0.65, 0.35],
            );
        }
    }
    let mut probe = Gaussians::default();
    for p in &ds.points3d {
        let xyz = [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32];
        push(&mut probe, xyz, [0.01; 3], [1.0, 0.0, 0.0, 0.0], 0.5, [0.0; 3]);
    }
    let near = nearest_gt_head(ds, &probe);
    for (p, &h) in ds.points3d.iter().zip(&near) {
        if h == 0 {
            let xyz = [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32];
            push(&mut g, xyz, [0.008; 3], [1.0, 0.0, 0.0, 0.0], 0.7, p.rgb.map(|c| c as f32 / 255.0));
        }
    }
    g
}

/// Ground-truth head of every Gaussian: the head whose surface samples (`gt/heads/<id>.ply`)
/// lie within one 1 cm grid cell of it, 0 for none.
pub fn nearest_gt_head(ds: &Dataset, g: &Gaussians) -> Vec<u32> {
    let cell = 0.01f32;
    let key = |p: &[f32]| {
        ((p[0] / cell).floor() as i32, (p[1] / cell).floor() as i32, (p[2] / cell).floor() as i32)
    };
    let mut grid: HashMap<(i32, i32, i32), u32> = HashMap::new();
    for h in ds.gt_heads().unwrap().unwrap() {
        for p in ds.gt_head_samples(h.id).unwrap().unwrap() {
            grid.insert(key(&p), h.id);
        }
    }
    (0..g.len())
        .map(|i| {
            let c = key(&g.positions[3 * i..3 * i + 3]);
            (-1..=1)
                .flat_map(|dx| {
                    (-1..=1).flat_map(move |dy| (-1..=1).map(move |dz| (c.0 + dx, c.1 + dy, c.2 + dz)))
                })
                .find_map(|k| grid.get(&k).copied())
                .unwrap_or(0)
        })
        .collect()
}
