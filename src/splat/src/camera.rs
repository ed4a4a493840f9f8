//! The camera as the splat kernels see it: a flat `f32` pinhole camera (a GPU uniform block).
//!
//! Conventions are those of DESIGN.md §3 and [`wheat3dgs_core::geometry`]: OpenCV axes (x right, y down,
//! z forward), world-to-camera pose `x_cam = R x_world + t`, undistorted pinhole intrinsics.
//! Pixel `(px, py)` covers `[px, px+1) x [py, py+1)` and is sampled at its centre
//! `(px + 0.5, py + 0.5)`; a camera-space point projects to `(fx x/z + cx, fy y/z + cy)` (the
//! COLMAP / gsplat convention; the reference's NDC mapping is the same up to that half pixel).

use wheat3dgs_core::geometry::{Intrinsics, Pose, View};

use super::render::RenderError;

/// Pinhole camera in `f32`, ready to upload.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SplatCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// World-to-camera rotation, row-major (`rotation[3*r + c] = R[r][c]`).
    pub rotation: [f32; 9],
    /// World-to-camera translation.
    pub translation: [f32; 3],
}

impl SplatCamera {
    /// From geometry types; refuses distorted intrinsics (images are undistorted before
    /// training), an empty image, and non-positive or non-finite focal lengths.
    pub fn new(intrinsics: &Intrinsics, pose: &Pose) -> Result<Self, RenderError> {
        let k = intrinsics;
        if !k.is_undistorted() {
            return Err(RenderError::Camera(format!(
                "expected undistorted intrinsics, found distortion {:?}",
                k.dist
            )));
        }
        let cam = Self {
            width: k.width,
            height: k.height,
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
            rotation: {
                let m = pose.rotation.matrix();
                let mut r = [0.0f32; 9];
                for row in 0..3 {
                    for col in 0..3 {
                        r[3 * row + col] = m[(row, col)] as f32;
                    }
                }
                r
            },
            translation: [pose.translation.x as f32, pose.translation.y as f32, pose.translation.z as f32],
        };
        cam.validate()?;
        Ok(cam)
    }

    /// The camera of a dataset view.
    pub fn from_view(view: &View) -> Result<Self, RenderError> {
        Self::new(&view.intrinsics, &view.pose)
    }

    /// Checks image size, focal lengths and that every value is finite.
    pub fn validate(&self) -> Result<(), RenderError> {
        if self.width == 0 || self.height == 0 {
            return Err(RenderError::Camera(format!(
                "expected a non-empty image, found {}x{}",
                self.width, self.height
            )));
        }
        if !(self.fx > 0.0 && self.fy > 0.0 && self.fx.is_finite() && self.fy.is_finite()) {
            return Err(RenderError::Camera(format!(
                "expected positive finite focal lengths, found fx {} fy {}",
                self.fx, self.fy
            )));
        }
        if !(self.cx.is_finite()
            && self.cy.is_finite()
            && self.rotation.iter().chain(&self.translation).all(|v| v.is_finite()))
        {
            return Err(RenderError::Camera("expected a finite principal point and pose".into()));
        }
        Ok(())
    }

    /// `R p + t`.
    pub fn world_to_cam(&self, p: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        [
            r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + self.translation[0],
            r[3] * p[0] + r[4] * p[1] + r[5] * p[2] + self.translation[1],
            r[6] * p[0] + r[7] * p[1] + r[8] * p[2] + self.translation[2],
        ]
    }

    /// `R^T v` (a camera-space vector, e.g. a gradient, back to world space).
    pub fn rotate_to_world(&self, v: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        [
            r[0] * v[0] + r[3] * v[1] + r[6] * v[2],
            r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
            r[2] * v[0] + r[5] * v[1] + r[8] * v[2],
        ]
    }

    /// Camera centre in world coordinates, `-R^T t`.
    pub fn centre(&self) -> [f32; 3] {
        let c = self.rotate_to_world(self.translation);
        [-c[0], -c[1], -c[2]]
    }

    /// Tiles across and down for `tile`-pixel tiles.
    pub fn tile_grid(&self, tile: u32) -> (u32, u32) {
        (self.width.div_ceil(tile), self.height.div_ceil(tile))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn matches_geometry_projection() {
        let k = Intrinsics::from_hfov(64, 48, 60.0);
        let pose = Pose::look_at(Vector3::new(0.3, -1.0, 2.0), Vector3::new(0.0, 0.2, 0.1), Vector3::z());
        let cam = SplatCamera::new(&k, &pose).unwrap();
        let p = Vector3::new(0.1, 0.3, 0.2);
        let pc = pose.world_to_cam(&p);
        let q = cam.world_to_cam([0.1, 0.3, 0.2]);
        assert!((pc.x as f32 - q[0]).abs() < 1e-5 && (pc.z as f32 - q[2]).abs() < 1e-5);
        let c = cam.centre();
        assert!((c[0] - 0.3).abs() < 1e-5 && (c[1] + 1.0).abs() < 1e-5 && (c[2] - 2.0).abs() < 1e-5);
        assert_eq!(cam.tile_grid(16), (4, 3));
    }

    #[test]
    fn refuses_distortion_and_empty_images() {
        let mut k = Intrinsics::from_hfov(64, 48, 60.0);
        k.dist[0] = 0.1;
        let e = SplatCamera::new(&k, &Pose::identity()).unwrap_err().to_string();
        assert!(e.contains("expected undistorted intrinsics"), "{e}");
        let k = Intrinsics::from_hfov(0, 48, 60.0);
        let e = SplatCamera::new(&k, &Pose::identity()).unwrap_err().to_string();
        assert!(e.contains("found 0x48"), "{e}");
    }
}
