//! nerfstudio `transforms.json` I/O: the dataset's cameras in nerfstudio's convention.
//!
//! Each frame carries its own intrinsics (`fl_x fl_y cx cy w h k1 k2 k3 p1 p2`, camera model
//! `OPENCV`) and `transform_matrix`, the 4x4 **camera-to-world** matrix in nerfstudio's OpenGL
//! camera axes (x right, y up, z backward): the OpenCV camera-to-world matrix with its y and z
//! columns negated. The world frame is the plot frame unchanged; the file records that with an
//! identity `applied_transform`.
//!
//! Reading accepts files written by nerfstudio and other tools: intrinsics per frame or shared at
//! the top level, `camera_model` `OPENCV`, `PINHOLE` or `SIMPLE_PINHOLE`, unknown keys ignored.
//! When `applied_transform` (3x4, `world_ns = A * world`) is present it is undone, so a file that
//! nerfstudio converted from COLMAP gives back the COLMAP poses. View names and camera/position
//! numbers follow the rules of [`super::colmap`] (file stem; sequential when the name does not
//! parse).
//!
//! Floats are written by serde_json in shortest round-trip form; intrinsics round-trip exactly,
//! poses to ~1e-15 (the matrix is inverted on the way).

use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::{parse_view_name, Intrinsics, Pose, View};
use crate::store::atomic::{read_json, write_json};
use crate::store::{Result, StoreError};

/// Largest deviation from orthonormality accepted in a rotation read from a file.
const ROTATION_TOLERANCE: f64 = 1e-6;

/// One frame of `transforms.json`. Intrinsics are `None` only in files that share them at the
/// top level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Image path relative to the file's folder, e.g. `images/p1_c03.png`.
    pub file_path: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fl_x: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fl_y: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cy: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub h: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k3: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p2: Option<f64>,
    /// Camera-to-world, OpenGL camera axes, row-major.
    pub transform_matrix: [[f64; 4]; 4],
}

/// Contents of `transforms.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transforms {
    #[serde(default = "default_camera_model")]
    pub camera_model: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fl_x: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fl_y: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cy: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub h: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k3: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p2: Option<f64>,
    pub frames: Vec<Frame>,
    /// `world_ns = A * world` (3x4), applied by whoever wrote the file; identity when we write.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub applied_transform: Option<[[f64; 4]; 3]>,
    /// Initial points (a PLY in the file's world frame), relative to the transforms file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ply_file_path: Option<String>,
}

fn default_camera_model() -> String {
    "OPENCV".to_string()
}

/// Camera-to-world matrix of `pose` in nerfstudio's OpenGL camera axes.
pub fn c2w_opengl(pose: &Pose) -> Matrix4<f64> {
    let r_c2w = pose.rotation.inverse();
    let r = r_c2w.matrix();
    let c = pose.centre();
    let mut m = Matrix4::identity();
    for i in 0..3 {
        m[(i, 0)] = r[(i, 0)];
        m[(i, 1)] = -r[(i, 1)];
        m[(i, 2)] = -r[(i, 2)];
        m[(i, 3)] = c[i];
    }
    m
}

/// Checks that `r` is a proper rotation to [`ROTATION_TOLERANCE`].
fn check_rotation(r: &Matrix3<f64>, what: &str) -> std::result::Result<(), String> {
    let dev = (r.transpose() * r - Matrix3::identity()).abs().max();
    if !dev.is_finite() || dev > ROTATION_TOLERANCE || r.determinant() <= 0.0 {
        return Err(format!(
            "{what} is not a rigid transform (|R^T R - I| = {dev:e}, det = {})",
            r.determinant()
        ));
    }
    Ok(())
}

/// World-to-camera pose (OpenCV axes) from a nerfstudio camera-to-world matrix; `Err` when its
/// rotation part is not a rotation or the bottom row is not `0 0 0 1`.
pub fn pose_from_c2w_opengl(m: &Matrix4<f64>) -> std::result::Result<Pose, String> {
    if m.row(3).iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > ROTATION_TOLERANCE) {
        return Err(format!(
            "bottom row of transform_matrix must be 0 0 0 1, found {:?}",
            m.row(3).iter().collect::<Vec<_>>()
        ));
    }
    let mut r_c2w = m.fixed_view::<3, 3>(0, 0).into_owned();
    for i in 0..3 {
        r_c2w[(i, 1)] = -r_c2w[(i, 1)];
        r_c2w[(i, 2)] = -r_c2w[(i, 2)];
    }
    check_rotation(&r_c2w, "transform_matrix")?;
    let rotation = Rotation3::from_matrix_unchecked(r_c2w.transpose());
    let centre = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(Pose { rotation, translation: -(rotation * centre) })
}

fn to_matrix4(rows: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| rows[i][j])
}

fn to_rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

impl Frame {
    /// The frame of `view`, whose image is at `file_path` (relative to the transforms file).
    pub fn from_view(view: &View, file_path: impl Into<String>) -> Self {
        let k = &view.intrinsics;
        let [k1, k2, p1, p2, k3] = k.dist;
        Self {
            file_path: file_path.into(),
            fl_x: Some(k.fx),
            fl_y: Some(k.fy),
            cx: Some(k.cx),
            cy: Some(k.cy),
            w: Some(k.width),
            h: Some(k.height),
            k1: Some(k1),
            k2: Some(k2),
            k3: Some(k3),
            p1: Some(p1),
            p2: Some(p2),
            transform_matrix: to_rows(&c2w_opengl(&view.pose)),
        }
    }
}

impl Transforms {
    /// Transforms of `views`, images at `images/<view name>.png` (the dataset contract).
    pub fn from_views(views: &[View]) -> Self {
        let frames = views.iter().map(|v| Frame::from_view(v, format!("images/{}.png", v.name))).collect();
        Self::from_frames(frames)
    }

    /// Transforms with the given frames, intrinsics per frame, identity `applied_transform`.
    pub fn from_frames(frames: Vec<Frame>) -> Self {
        Self {
            camera_model: default_camera_model(),
            fl_x: None,
            fl_y: None,
            cx: None,
            cy: None,
            w: None,
            h: None,
            k1: None,
            k2: None,
            k3: None,
            p1: None,
            p2: None,
            frames,
            applied_transform: Some([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]),
            ply_file_path: None,
        }
    }

    /// A point of the file's world (`world_ns`, where its PLY lives) in ours: `applied_transform`
    /// undone. `path` is only used in errors.
    pub fn point_to_world(&self, p: [f64; 3], path: &Path) -> Result<[f64; 3]> {
        let Some(a) = &self.applied_transform else { return Ok(p) };
        let ra = Matrix3::from_fn(|i, j| a[i][j]);
        check_rotation(&ra, "applied_transform").map_err(|m| StoreError::invalid(path, m))?;
        let ta = Vector3::new(a[0][3], a[1][3], a[2][3]);
        let w = ra.transpose() * (Vector3::from(p) - ta);
        Ok([w.x, w.y, w.z])
    }

    /// The frames as views (plot frame, OpenCV axes); `path` is only used in errors.
    pub fn to_views(&self, path: &Path) -> Result<Vec<View>> {
        let bad = |msg: String| StoreError::invalid(path, msg);
        let distorted_ok = match self.camera_model.as_str() {
            "OPENCV" => true,
            "PINHOLE" | "SIMPLE_PINHOLE" => false,
            other => {
                return Err(bad(format!(
                    "unsupported camera_model {other:?}; supported: OPENCV, PINHOLE, SIMPLE_PINHOLE"
                )))
            }
        };
        let undo = match &self.applied_transform {
            None => None,
            Some(a) => {
                let ra = Matrix3::from_fn(|i, j| a[i][j]);
                check_rotation(&ra, "applied_transform").map_err(&bad)?;
                let ta = Vector3::new(a[0][3], a[1][3], a[2][3]);
                let mut inv = Matrix4::identity();
                inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&ra.transpose());
                inv.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(ra.transpose() * ta)));
                Some(inv)
            }
        };
        let mut views = Vec::with_capacity(self.frames.len());
        let mut seen = std::collections::BTreeSet::new();
        for (index, f) in self.frames.iter().enumerate() {
            let at = format!("frame {index} ({})", f.file_path);
            let need = |own: Option<f64>, shared: Option<f64>, key: &str| {
                own.or(shared).ok_or_else(|| {
                    bad(format!("{at}: missing {key} (neither in the frame nor at the top level)"))
                })
            };
            let need_u = |own: Option<u32>, shared: Option<u32>, key: &str| {
                own.or(shared).ok_or_else(|| {
                    bad(format!("{at}: missing {key} (neither in the frame nor at the top level)"))
                })
            };
            let opt = |own: Option<f64>, shared: Option<f64>| own.or(shared).unwrap_or(0.0);
            let fx = need(f.fl_x, self.fl_x, "fl_x")?;
            // Square pixels when fl_y is absent.
            let fy = f.fl_y.or(self.fl_y).unwrap_or(fx);
            let (cx, cy) = (need(f.cx, self.cx, "cx")?, need(f.cy, self.cy, "cy")?);
            let (width, height) = (need_u(f.w, self.w, "w")?, need_u(f.h, self.h, "h")?);
            let dist = [
                opt(f.k1, self.k1),
                opt(f.k2, self.k2),
                opt(f.p1, self.p1),
                opt(f.p2, self.p2),
                opt(f.k3, self.k3),
            ];
            if !distorted_ok && dist.iter().any(|&d| d != 0.0) {
                return Err(bad(format!(
                    "{at}: distortion coefficients given for camera_model {}",
                    self.camera_model
                )));
            }
            if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) || width == 0 || height == 0 {
                return Err(bad(format!("{at}: expected positive focal lengths and size, found fl_x={fx} fl_y={fy} w={width} h={height}")));
            }
            let mut m = to_matrix4(&f.transform_matrix);
            if let Some(inv) = &undo {
                m = inv * m;
            }
            let pose = pose_from_c2w_opengl(&m).map_err(|e| bad(format!("{at}: {e}")))?;
            let name = Path::new(&f.file_path)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .filter(|s| !s.is_empty())
                .ok_or_else(|| bad(format!("{at}: file_path has no file name")))?;
            if !seen.insert(name.clone()) {
                return Err(bad(format!("{at}: view name {name} appears twice")));
            }
            let (position, camera) = parse_view_name(&name).unwrap_or((1, index as u32 + 1));
            let intrinsics = Intrinsics { width, height, fx, fy, cx, cy, dist };
            views.push(View { name, camera, position, intrinsics, pose });
        }
        Ok(views)
    }
}

/// Writes `transforms.json` for `views` (images at `images/<view name>.png`).
pub fn write_transforms(path: impl AsRef<Path>, views: &[View]) -> Result<()> {
    write_json(path, &Transforms::from_views(views))
}

/// Reads a `transforms.json` into views.
pub fn read_transforms(path: impl AsRef<Path>) -> Result<Vec<View>> {
    let path = path.as_ref();
    let t: Transforms = read_json(path)?;
    t.to_views(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::colmap::{read_model, ColmapModel};
    use crate::geometry::view_name;

    fn sample_views() -> Vec<View> {
        let k =
            Intrinsics { dist: [-0.1, 0.01, 0.001, -0.002, 0.0005], ..Intrinsics::from_hfov(80, 60, 50.0) };
        (1..=4u32)
            .map(|c| {
                let centre = Vector3::new(0.3 * c as f64 - 0.7, -0.4 + 0.1 * c as f64, 1.6);
                let pose = Pose::look_at(centre, Vector3::new(0.1, 0.2, 0.05), Vector3::y());
                View { name: view_name(2, c), camera: c, position: 2, intrinsics: k, pose }
            })
            .collect()
    }

    #[test]
    fn transforms_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("transforms.json");
        let views = sample_views();
        write_transforms(&p, &views).unwrap();
        let back = read_transforms(&p).unwrap();
        assert_eq!(back.len(), views.len());
        for (a, b) in views.iter().zip(&back) {
            assert_eq!((&a.name, a.camera, a.position), (&b.name, b.camera, b.position));
            assert_eq!(a.intrinsics, b.intrinsics, "intrinsics exact");
            let dr = (a.pose.rotation.matrix() - b.pose.rotation.matrix()).abs().max();
            let dt = (a.pose.translation - b.pose.translation).abs().max();
            assert!(dr < 1e-15 && dt < 1e-14, "rotation {dr}, translation {dt}");
        }
        // Byte-deterministic.
        let first = std::fs::read(&p).unwrap();
        write_transforms(&p, &views).unwrap();
        assert_eq!(first, std::fs::read(&p).unwrap());
    }

    /// Projection the way nerfstudio does it, from the raw JSON numbers: OpenGL camera axes.
    fn nerfstudio_project(
        frame: &serde_json::Value,
        p: &Vector3<f64>,
    ) -> ([f64; 2], Vector3<f64>, Vector3<f64>) {
        let tm = &frame["transform_matrix"];
        let m = Matrix4::from_fn(|i, j| tm[i][j].as_f64().unwrap());
        let pc = m.try_inverse().unwrap() * p.push(1.0);
        let (fx, fy) = (frame["fl_x"].as_f64().unwrap(), frame["fl_y"].as_f64().unwrap());
        let (cx, cy) = (frame["cx"].as_f64().unwrap(), frame["cy"].as_f64().unwrap());
        // Camera looks down -z, y up; pixel v grows downwards.
        let uv = [cx + fx * pc.x / -pc.z, cy - fy * pc.y / -pc.z];
        let centre = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let forward = -Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]);
        (uv, centre, forward)
    }

    #[test]
    fn colmap_and_nerfstudio_agree_on_the_same_camera() {
        let dir = tempfile::tempdir().unwrap();
        let views = sample_views();
        ColmapModel::from_views(&views, &[]).write_text(dir.path()).unwrap();
        write_transforms(dir.path().join("transforms.json"), &views).unwrap();
        let colmap = read_model(dir.path()).unwrap().views;
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("transforms.json")).unwrap()).unwrap();
        let world_points =
            [Vector3::new(0.1, 0.2, 0.05), Vector3::new(-0.2, 0.1, 0.3), Vector3::new(0.25, -0.3, 0.0)];
        for (i, v) in colmap.iter().enumerate() {
            let frame = &json["frames"][i];
            assert_eq!(frame["file_path"], format!("images/{}.png", v.name));
            for p in &world_points {
                let (uv_ns, centre_ns, forward_ns) = nerfstudio_project(frame, p);
                let uv_colmap = v.intrinsics.project(&v.pose.world_to_cam(p)).unwrap();
                let du = (uv_ns[0] - uv_colmap[0]).abs().max((uv_ns[1] - uv_colmap[1]).abs());
                assert!(du < 1e-9, "{}: projection differs by {du} px", v.name);
                assert!((centre_ns - v.pose.centre()).norm() < 1e-12, "{}: centre", v.name);
                let forward_colmap = v.pose.rotation.inverse() * Vector3::z();
                assert!((forward_ns - forward_colmap).norm() < 1e-12, "{}: viewing direction", v.name);
            }
        }
    }

    #[test]
    fn applied_transform_is_undone() {
        // nerfstudio's colmap conversion: world_ns = A * world with A swapping x/y and flipping z.
        let a =
            Matrix4::new(0.0, 1.0, 0.0, 0.5, 1.0, 0.0, 0.0, -0.25, 0.0, 0.0, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0);
        let views = sample_views();
        let mut t = Transforms::from_views(&views);
        for f in &mut t.frames {
            f.transform_matrix = to_rows(&(a * to_matrix4(&f.transform_matrix)));
        }
        t.applied_transform = Some(std::array::from_fn(|i| std::array::from_fn(|j| a[(i, j)])));
        let back = t.to_views(Path::new("transforms.json")).unwrap();
        for (v, b) in views.iter().zip(&back) {
            assert!((v.pose.centre() - b.pose.centre()).norm() < 1e-12);
            assert!((v.pose.rotation.matrix() - b.pose.rotation.matrix()).abs().max() < 1e-12);
        }
    }

    #[test]
    fn shared_top_level_intrinsics_are_used() {
        let text = r#"{"camera_model":"PINHOLE","fl_x":100,"cx":40,"cy":30,"w":80,"h":60,
            "frames":[{"file_path":"./images/frame_00001.jpg","transform_matrix":
            [[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]],"colmap_im_id":1}]}"#;
        let t: Transforms = serde_json::from_str(text).unwrap();
        let v = t.to_views(Path::new("t.json")).unwrap();
        assert_eq!(v[0].name, "frame_00001");
        assert_eq!((v[0].camera, v[0].position), (1, 1));
        assert_eq!(
            v[0].intrinsics,
            Intrinsics { width: 80, height: 60, fx: 100.0, fy: 100.0, cx: 40.0, cy: 30.0, dist: [0.0; 5] }
        );
        // OpenGL camera at z = 2 looking down -z: OpenCV forward is world -z.
        assert!((v[0].pose.centre() - Vector3::new(0.0, 0.0, 2.0)).norm() < 1e-15);
        assert!((v[0].pose.rotation.inverse() * Vector3::z() + Vector3::z()).norm() < 1e-15);
    }

    #[test]
    fn bad_transforms_name_the_file_and_frame() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("transforms.json");
        let cases = [
            (
                r#"{"frames":[{"file_path":"a.png","transform_matrix":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#,
                "frame 0 (a.png): missing fl_x",
            ),
            (
                r#"{"fl_x":1,"cx":1,"cy":1,"w":2,"h":2,"frames":[{"file_path":"a.png","transform_matrix":[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#,
                "frame 0 (a.png): transform_matrix is not a rigid transform",
            ),
            (
                r#"{"camera_model":"EQUIRECTANGULAR","frames":[]}"#,
                "unsupported camera_model \"EQUIRECTANGULAR\"",
            ),
            (r#"{"frames":[{"file_path":"a.png"}]}"#, "malformed JSON: missing field `transform_matrix`"),
        ];
        for (text, fragment) in cases {
            std::fs::write(&p, text).unwrap();
            let msg = read_transforms(&p).unwrap_err().to_string();
            assert!(
                msg.contains("transforms.json") && msg.contains(fragment),
                "expected {fragment:?} in {msg:?}"
            );
            assert!(!msg.contains('\n'), "{msg}");
        }
    }
}
