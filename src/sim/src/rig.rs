//! The simulated camera rig: 12 cameras on one rig head, moved to three collinear positions
//! 25 cm apart along Y (the plot's long axis), 36 views in all.
//!
//! Layout (rig frame: axes parallel to the plot frame, origin at the rig head centre, Z up):
//! camera 1 looks straight down; cameras 2-5 sit on a ring of radius 0.6 m (azimuths 0, 90,
//! 180, 270 degrees from +X, about 9 degrees oblique); cameras 6-10 on a ring of 1.2 m (azimuths
//! 36 + k*72 degrees, about 18 degrees oblique); the held-out cameras 11 and 12 sit between
//! them at 0.9 m (azimuths 135 and 315 degrees). Every camera aims at a point [`AIM_DEPTH`]
//! below the rig head centre, so at canopy height the views converge on the plot centre. All
//! image x-axes run roughly along -Y, the image's long side along the plot's long side.
//!
//! Intrinsics are those of the real cameras (3912 x 2960, fx = fy = 10129 px, 35 mm lens,
//! HFOV about 21.9 degrees) scaled to the preset resolution. With the rig head 3.8 m above the
//! aim point, one view covers about 1.47 x 1.11 m at canopy height.

use nalgebra::Vector3;

use super::Preset;
use wheat3dgs_core::geometry::{view_name, Intrinsics, Pose, View};
use wheat3dgs_core::store::plot::PlotInfo;

/// Width of the real camera's images in pixels.
pub const FULL_WIDTH: u32 = 3912;
/// Height of the real camera's images in pixels.
pub const FULL_HEIGHT: u32 = 2960;
/// Focal length of the real camera at full resolution, pixels (35 mm lens).
pub const FULL_FOCAL_PX: f64 = 10129.0;
/// Number of cameras on the rig head.
pub const N_CAMERAS: u32 = 12;
/// Number of rig positions per scan.
pub const N_POSITIONS: u32 = 3;
/// Shift between consecutive rig positions along +Y, metres.
pub const POSITION_STEP: f64 = 0.25;
/// Distance from the rig head centre down to the point all cameras aim at, metres.
pub const AIM_DEPTH: f64 = 3.8;
/// Height above the soil of the aim point (the head layer), metres.
pub const AIM_HEIGHT: f64 = 0.72;

/// Horizontal position `(radius m, azimuth deg from +X)` of every camera on the rig head.
const CAMERA_LAYOUT: [(f64, f64); 12] = [
    (0.0, 0.0),
    (0.6, 0.0),
    (0.6, 90.0),
    (0.6, 180.0),
    (0.6, 270.0),
    (1.2, 36.0),
    (1.2, 108.0),
    (1.2, 180.0),
    (1.2, 252.0),
    (1.2, 324.0),
    (0.9, 135.0),
    (0.9, 315.0),
];

/// Intrinsics of the real camera at full resolution.
pub fn full_intrinsics() -> Intrinsics {
    Intrinsics {
        width: FULL_WIDTH,
        height: FULL_HEIGHT,
        fx: FULL_FOCAL_PX,
        fy: FULL_FOCAL_PX,
        cx: 0.5 * FULL_WIDTH as f64,
        cy: 0.5 * FULL_HEIGHT as f64,
        dist: [0.0; 5],
    }
}

/// Intrinsics of every camera at the resolution of `preset`.
pub fn intrinsics(preset: Preset) -> Intrinsics {
    let p = preset.params();
    full_intrinsics().scaled(p.width, p.height)
}

/// Centre of camera `camera` (1-based) in the rig frame; `None` outside 1..=12.
pub fn camera_offset(camera: u32) -> Option<Vector3<f64>> {
    let &(r, az) = CAMERA_LAYOUT.get(camera.checked_sub(1)? as usize)?;
    let a = az.to_radians();
    Some(Vector3::new(r * a.cos(), r * a.sin(), 0.0))
}

/// Rig-to-camera pose of camera `camera` (1-based): `x_cam = R * x_rig + t`. `None` outside
/// 1..=12. The world-to-camera pose of a view is `camera_in_rig(c) ∘ world_to_rig(position)`.
pub fn camera_in_rig(camera: u32) -> Option<Pose> {
    let centre = camera_offset(camera)?;
    let aim = Vector3::new(0.0, 0.0, -AIM_DEPTH);
    Some(Pose::look_at(centre, aim, Vector3::x()))
}

/// Centres of the rig head at the three positions, plot frame: above the plot centre in X,
/// at `y_centre - 0.25`, `y_centre`, `y_centre + 0.25`, [`AIM_DEPTH`] above the aim height.
pub fn rig_positions(plot: &PlotInfo) -> [Vector3<f64>; 3] {
    let b = &plot.bounds;
    let xc = 0.5 * (b.min[0] + b.max[0]);
    let yc = 0.5 * (b.min[1] + b.max[1]);
    let z = b.min[2] + AIM_HEIGHT + AIM_DEPTH;
    [-1.0, 0.0, 1.0].map(|k| Vector3::new(xc, yc + k * POSITION_STEP, z))
}

pub use wheat3dgs_core::geometry::world_to_rig;

/// All 36 views of a scan of `plot` at the resolution of `preset`, ordered by position, then
/// camera; named `view_name(position, camera)`.
pub fn views(preset: Preset, plot: &PlotInfo) -> Vec<View> {
    let k = intrinsics(preset);
    let positions = rig_positions(plot);
    let mut out = Vec::with_capacity((N_POSITIONS * N_CAMERAS) as usize);
    for (pi, p) in positions.iter().enumerate() {
        let rig = world_to_rig(*p);
        for camera in 1..=N_CAMERAS {
            let Some(cam) = camera_in_rig(camera) else { continue };
            let position = pi as u32 + 1;
            out.push(View {
                name: view_name(position, camera),
                camera,
                position,
                intrinsics: k,
                pose: cam.compose(&rig),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::plot::{Bounds, RowInfo};

    fn plot() -> PlotInfo {
        PlotInfo {
            plot_id: "t".into(),
            bounds: Bounds { min: [0.0, 0.0, 0.0], max: [1.0, 1.5, 0.9] },
            rows: vec![RowInfo { index: 1, genotype: "G".into(), x_range: [0.0, 1.0] }],
        }
    }

    #[test]
    fn full_camera_matches_the_real_one() {
        let k = full_intrinsics();
        let hfov = 2.0 * (0.5 * k.width as f64 / k.fx).atan().to_degrees();
        assert!((hfov - 21.86).abs() < 0.05, "{hfov}");
        let s = intrinsics(Preset::Small);
        assert_eq!((s.width, s.height), (480, 363));
        assert!((s.fx - 10129.0 * 480.0 / 3912.0).abs() < 1e-9);
    }

    #[test]
    fn views_are_36_named_and_held_out_11_12() {
        let v = views(Preset::Tiny, &plot());
        assert_eq!(v.len(), 36);
        assert_eq!(v[0].name, "p1_c01");
        assert_eq!(v[35].name, "p3_c12");
        assert_eq!(v.iter().filter(|v| v.on_held_out_camera()).count(), 6);
        assert!(camera_in_rig(0).is_none() && camera_in_rig(13).is_none());
    }

    #[test]
    fn positions_are_collinear_25cm_along_y() {
        let p = rig_positions(&plot());
        assert!(((p[1] - p[0]) - Vector3::new(0.0, 0.25, 0.0)).norm() < 1e-12);
        assert!(((p[2] - p[1]) - Vector3::new(0.0, 0.25, 0.0)).norm() < 1e-12);
        // View centre = rig position + camera offset.
        for v in views(Preset::Tiny, &plot()) {
            let want = p[v.position as usize - 1] + camera_offset(v.camera).unwrap();
            assert!((v.pose.centre() - want).norm() < 1e-9, "{}", v.name);
        }
    }

    #[test]
    fn every_camera_sees_the_aim_point_and_most_of_the_plot() {
        let plot = plot();
        for v in views(Preset::Plot, &plot) {
            let k = &v.intrinsics;
            // Fraction of a grid over the plot at aim height that projects inside the image.
            let mut inside = 0;
            let n = 40;
            for i in 0..n {
                for j in 0..n {
                    let p = Vector3::new(
                        (i as f64 + 0.5) / n as f64,
                        1.5 * (j as f64 + 0.5) / n as f64,
                        AIM_HEIGHT,
                    );
                    if let Some([u, w]) = k.project(&v.pose.world_to_cam(&p)) {
                        if u >= 0.0 && w >= 0.0 && u < k.width as f64 && w < k.height as f64 {
                            inside += 1;
                        }
                    }
                }
            }
            let frac = inside as f64 / (n * n) as f64;
            assert!(frac > 0.7, "{}: sees {frac:.2} of the plot", v.name);
        }
    }

    #[test]
    fn oblique_cameras_look_in_from_different_sides() {
        // Viewing directions of the 12 cameras at one position: tilt from nadir and azimuth.
        let v = views(Preset::Tiny, &plot());
        let dirs: Vec<Vector3<f64>> =
            v[..12].iter().map(|v| v.pose.rotation.inverse() * Vector3::z()).collect();
        let tilt = |d: &Vector3<f64>| (-d.z).acos().to_degrees();
        assert!(tilt(&dirs[0]) < 1e-6);
        for d in &dirs[5..10] {
            assert!(tilt(d) > 15.0, "oblique camera tilt {}", tilt(d));
        }
        // Horizontal components of cameras 6..10 span all four quadrants.
        let quadrants: std::collections::BTreeSet<(bool, bool)> =
            dirs[5..10].iter().map(|d| (d.x > 0.0, d.y > 0.0)).collect();
        assert_eq!(quadrants.len(), 4);
    }
}
