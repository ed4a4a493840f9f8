//! Camera models, poses and the multi-view camera set of a dataset.
//!
//! Owns the conventions of DESIGN.md §3: world frame plot-local metres, Z up; cameras in OpenCV
//! axes (x right, y down, z forward); poses stored world-to-camera (`x_cam = R * x_world + t`) as
//! in COLMAP. File formats for these types live in [`colmap`] and [`nerfstudio`].

pub mod colmap;
pub mod nerfstudio;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics with OpenCV distortion `k1 k2 p1 p2 k3` (zero for undistorted images).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub dist: [f64; 5],
}

impl Intrinsics {
    /// Intrinsics of a camera whose horizontal field of view is `hfov_deg`, principal point at
    /// the image centre, square pixels, no distortion.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let fx = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Self { width, height, fx, fy: fx, cx: 0.5 * width as f64, cy: 0.5 * height as f64, dist: [0.0; 5] }
    }

    /// Same camera at another resolution (focal lengths and principal point scale with it).
    pub fn scaled(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            dist: self.dist,
        }
    }

    /// Projects a point in camera coordinates to pixel coordinates (no distortion applied);
    /// `None` behind the camera.
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<[f64; 2]> {
        if p_cam.z <= 1e-9 {
            return None;
        }
        Some([self.fx * p_cam.x / p_cam.z + self.cx, self.fy * p_cam.y / p_cam.z + self.cy])
    }

    /// Direction (not normalised, z = 1) in camera coordinates through pixel `(u, v)`.
    pub fn unproject(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// True when every distortion coefficient is zero.
    pub fn is_undistorted(&self) -> bool {
        self.dist.iter().all(|&d| d == 0.0)
    }
}

/// World-to-camera rigid transform: `x_cam = rotation * x_world + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Self { rotation: Rotation3::identity(), translation: Vector3::zeros() }
    }

    /// A camera at `centre` looking at `target`; image "up" (−y) as close to `up` as possible.
    pub fn look_at(centre: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Self {
        let z = (target - centre).normalize();
        let mut x = z.cross(&up);
        if x.norm() < 1e-9 {
            // Looking along `up`: pick any perpendicular axis deterministically.
            x = z.cross(&Vector3::x());
            if x.norm() < 1e-9 {
                x = z.cross(&Vector3::y());
            }
        }
        let x = x.normalize();
        let y = z.cross(&x);
        // Rows of R are the camera axes expressed in world coordinates.
        let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let rotation = Rotation3::from_matrix_unchecked(r);
        Self { rotation, translation: -(rotation * centre) }
    }

    /// Camera centre in world coordinates.
    pub fn centre(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }

    pub fn world_to_cam(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    pub fn cam_to_world(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.inverse() * (p - self.translation)
    }

    /// COLMAP quaternion order `(qw, qx, qy, qz)` of the rotation.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&self.rotation);
        // Canonical sign: qw >= 0, so round trips are stable.
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    pub fn from_quaternion_wxyz(q: [f64; 4], translation: Vector3<f64>) -> Self {
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        Self { rotation: uq.to_rotation_matrix(), translation }
    }

    /// Composition `self ∘ other` (apply `other`, then `self`).
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }
}

/// One image of a dataset: a camera of the rig at one rig position.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    /// File stem of the image, e.g. `p1_c03` (see [`view_name`]).
    pub name: String,
    /// Camera number on the rig head, 1-based (1..=12 on the FIP rig).
    pub camera: u32,
    /// Rig position index, 1-based (1..=3).
    pub position: u32,
    pub intrinsics: Intrinsics,
    pub pose: Pose,
}

impl View {
    /// Whether the view's camera is one the rig holds out (cameras 11 and 12,
    /// reference-notes.md): the [`EvalSplit::RigCameras`] rule. A dataset's own split, which
    /// may follow another rule, is `Dataset::is_held_out`.
    pub fn on_held_out_camera(&self) -> bool {
        HELD_OUT_CAMERAS.contains(&self.camera)
    }
}

/// Camera numbers held out from training for novel-view evaluation.
pub const HELD_OUT_CAMERAS: [u32; 2] = [11, 12];

/// Which views of a dataset are held out of training for evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalSplit {
    /// Cameras 11 and 12 at every rig position (views named `p<pos>_c<cam>`, the paper's split).
    RigCameras,
    /// Every `n`-th view (n >= 2) of the views sorted by name, the first included: Brush's and
    /// gsplat's `eval-every` / `test_every`, Mip-NeRF 360's `llffhold`.
    Every(u32),
    /// The frames of a nerfstudio folder's `transforms_val.json` (the dataset knows which).
    ValFile,
}

/// The split of a dataset whose views are not all rig views (Mip-NeRF 360's `llffhold`).
pub const DEFAULT_EVAL_EVERY: u32 = 8;

impl EvalSplit {
    /// The rule for views named `names`: [`RigCameras`](Self::RigCameras) when every name is a
    /// rig view name, else every [`DEFAULT_EVAL_EVERY`]-th.
    pub fn default_for<'a>(names: impl IntoIterator<Item = &'a str>) -> EvalSplit {
        let mut any = false;
        for n in names {
            any = true;
            if parse_view_name(n).is_none() {
                return EvalSplit::Every(DEFAULT_EVAL_EVERY);
            }
        }
        if any {
            EvalSplit::RigCameras
        } else {
            EvalSplit::Every(DEFAULT_EVAL_EVERY)
        }
    }

    /// `Every(n)` with n checked (at least 2: 1 would leave nothing to train on).
    pub fn every(n: u32) -> Result<EvalSplit, String> {
        if n < 2 {
            return Err(format!("expected an interval of at least 2 views, found {n}"));
        }
        Ok(EvalSplit::Every(n))
    }

    /// For each of `views` (in their order), whether it is held out.
    pub fn held_out(&self, views: &[View]) -> Vec<bool> {
        match *self {
            EvalSplit::RigCameras => views.iter().map(View::on_held_out_camera).collect(),
            // Only a dataset read with its val file knows them (`Dataset::with_eval_split`).
            EvalSplit::ValFile => vec![false; views.len()],
            EvalSplit::Every(n) => {
                let mut order: Vec<usize> = (0..views.len()).collect();
                order.sort_by(|&a, &b| views[a].name.cmp(&views[b].name));
                let mut out = vec![false; views.len()];
                for (rank, &i) in order.iter().enumerate() {
                    out[i] = rank % n.max(1) as usize == 0;
                }
                out
            }
        }
    }
}

impl std::fmt::Display for EvalSplit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EvalSplit::RigCameras => write!(f, "rig cameras 11 and 12 at every position"),
            EvalSplit::Every(n) => write!(f, "one view in {n} by name, starting with the first"),
            EvalSplit::ValFile => write!(f, "the frames of transforms_val.json"),
        }
    }
}

/// The resolution a dataset is worked at: its images scaled once when read, its cameras with
/// them, and masks mapped between that and the cameras' own (full) resolution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Resolution {
    /// Every side divided by this factor (1 = full resolution).
    pub downscale: f64,
    /// Longest side at most this many pixels (`None`: no limit); a view is scaled by whichever
    /// of the two shrinks it more.
    pub max_side: Option<u32>,
}

impl Default for Resolution {
    fn default() -> Self {
        Resolution::FULL
    }
}

impl Resolution {
    /// The cameras' own resolution.
    pub const FULL: Resolution = Resolution { downscale: 1.0, max_side: None };

    /// Checks the factor (finite, at least 1) and the limit (at least 16 pixels).
    pub fn new(downscale: f64, max_side: Option<u32>) -> Result<Resolution, String> {
        if !(downscale.is_finite() && downscale >= 1.0) {
            return Err(format!("the downscale factor must be a number >= 1, found {downscale}"));
        }
        if let Some(m) = max_side {
            if m < 16 {
                return Err(format!("the maximum resolution must be at least 16 pixels, found {m}"));
            }
        }
        Ok(Resolution { downscale, max_side })
    }

    /// Whether this leaves every image at its own size.
    pub fn is_full(&self) -> bool {
        self.downscale == 1.0 && self.max_side.is_none()
    }

    /// The working size of an image of `width x height`: both sides divided by the larger of
    /// `downscale` and longest side / `max_side`, rounded, at least 1; never enlarged.
    pub fn working_size(&self, width: u32, height: u32) -> (u32, u32) {
        let longest = width.max(height).max(1) as f64;
        let f = self.max_side.map_or(1.0, |m| longest / m as f64).max(self.downscale).max(1.0);
        if f == 1.0 {
            return (width, height);
        }
        let side = |n: u32| ((n as f64 / f).round() as u32).clamp(1, n.max(1));
        (side(width), side(height))
    }
}

impl std::fmt::Display for Resolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = self.downscale;
        match (d == 1.0, self.max_side) {
            (true, None) => write!(f, "full resolution"),
            (false, None) => write!(f, "downscaled {d}x"),
            (true, Some(m)) => write!(f, "at most {m} px"),
            (false, Some(m)) => write!(f, "downscaled {d}x, at most {m} px"),
        }
    }
}

/// World-to-rig pose of the rig head at `position` (the rig convention of DESIGN.md §3: rig axes
/// parallel to the plot frame, origin at the head). A view's world-to-camera pose is its
/// camera-in-rig pose composed with this; the capture path and the simulator both use it.
pub fn world_to_rig(position: Vector3<f64>) -> Pose {
    Pose { rotation: Rotation3::identity(), translation: -position }
}

/// Canonical view name for camera `camera` at rig position `position`: `p{position}_c{camera:02}`.
pub fn view_name(position: u32, camera: u32) -> String {
    format!("p{position}_c{camera:02}")
}

/// Parses a view name `p<position>_c<camera>` (digits only) back into `(position, camera)`;
/// the one parser of view names (datasets, replay cameras, held-out split).
pub fn parse_view_name(name: &str) -> Option<(u32, u32)> {
    let (p, c) = name.strip_prefix('p')?.split_once("_c")?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !(digits(p) && digits(c)) {
        return None;
    }
    Some((p.parse().ok()?, c.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn working_sizes_follow_the_stronger_of_factor_and_limit() {
        let r = |d, m| Resolution::new(d, m).unwrap();
        for (res, (w, h), want) in [
            (Resolution::FULL, (3912, 2960), (3912, 2960)),
            (r(4.0, None), (3912, 2960), (978, 740)),
            (r(1.0, Some(1600)), (3912, 2960), (1600, 1211)),
            (r(4.0, Some(1600)), (3912, 2960), (978, 740)),
            (r(2.0, Some(500)), (3912, 2960), (500, 378)),
            // Never enlarged; a small image stays as it is.
            (r(1.0, Some(1600)), (320, 240), (320, 240)),
            (r(1000.0, None), (320, 240), (1, 1)),
        ] {
            assert_eq!(res.working_size(w, h), want, "{res}");
        }
        assert!(Resolution::new(0.5, None).is_err());
        assert!(Resolution::new(f64::NAN, None).is_err());
        assert!(Resolution::new(1.0, Some(8)).is_err());
        assert_eq!(r(2.0, Some(800)).to_string(), "downscaled 2x, at most 800 px");
        assert!(Resolution::FULL.is_full() && !r(1.5, None).is_full());
    }

    #[test]
    fn look_at_puts_target_on_optical_axis() {
        let c = Vector3::new(0.3, -0.2, 2.0);
        let t = Vector3::new(0.5, 0.7, 0.0);
        let pose = Pose::look_at(c, t, Vector3::y());
        let pc = pose.world_to_cam(&t);
        assert!(pc.x.abs() < 1e-12 && pc.y.abs() < 1e-12 && pc.z > 0.0);
        assert!((pose.centre() - c).norm() < 1e-12);
        assert!((pose.cam_to_world(&pose.world_to_cam(&t)) - t).norm() < 1e-12);
    }

    #[test]
    fn quaternion_round_trip() {
        let pose = Pose::look_at(Vector3::new(1.0, 2.0, 3.0), Vector3::zeros(), Vector3::z());
        let q = pose.quaternion_wxyz();
        let back = Pose::from_quaternion_wxyz(q, pose.translation);
        assert!((back.rotation.matrix() - pose.rotation.matrix()).norm() < 1e-12);
    }

    #[test]
    fn view_names_round_trip() {
        assert_eq!(view_name(2, 7), "p2_c07");
        assert_eq!(parse_view_name("p2_c07"), Some((2, 7)));
        assert_eq!(parse_view_name("img_0001"), None);
        // The split: rig names use the rig's cameras, anything else every 8th view by name.
        assert_eq!(EvalSplit::default_for(["p1_c01", "p2_c12"]), EvalSplit::RigCameras);
        assert_eq!(EvalSplit::default_for(["p1_c01", "IMG_1"]), EvalSplit::Every(8));
        assert!(EvalSplit::every(1).is_err());
    }

    #[test]
    fn hfov_intrinsics() {
        let k = Intrinsics::from_hfov(200, 100, 90.0);
        assert!((k.fx - 100.0).abs() < 1e-9);
        let p = k.project(&Vector3::new(1.0, 0.0, 1.0)).unwrap();
        assert!((p[0] - 200.0).abs() < 1e-9);
    }
}
