//! COLMAP sparse model I/O: `cameras`, `images` and `points3D`, text (`.txt`) and binary (`.bin`),
//! read and write.
//!
//! Mapping to [`View`]: the view name is the file stem of the image's NAME (`p1_c03.png` →
//! `p1_c03`); camera and rig position come from [`parse_view_name`] when the stem parses, else
//! they are sequential: `camera` = 1-based index of the image in the model's listing order,
//! `position` = 1. Views keep the order in which the model lists them.
//!
//! Camera models read: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV
//! (with k4 = k5 = k6 = 0), into [`Intrinsics`] with OpenCV distortion `k1 k2 p1 p2 k3`. Written:
//! PINHOLE when there is no distortion (the dataset contract), else OPENCV (k3 = 0) or
//! FULL_OPENCV. Cameras with identical intrinsics share one camera id, assigned in order of first
//! use. 2D keypoints (`POINTS2D[]`) and point tracks are read past and not kept; they are written
//! empty.
//!
//! Numbers are written with Rust's `{}` Display of `f64` (shortest form that parses back to the
//! same value), so every number of a text model round-trips exactly. Rotations are stored as
//! quaternions `QW QX QY QZ` (canonical sign, `QW >= 0`), so a rotation matrix round-trips to
//! within ~1e-15 per entry.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use nalgebra::Vector3;

use super::{parse_view_name, Intrinsics, Pose, View};
use crate::store::atomic::{read_bytes, read_text, write_atomic};
use crate::store::{Result, StoreError};

/// One 3D point of a COLMAP model (track not kept).
#[derive(Clone, Debug, PartialEq)]
pub struct Point3D {
    pub id: u64,
    /// World coordinates, metres.
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    /// Mean reprojection error, pixels.
    pub error: f64,
}

/// A COLMAP model mapped to the project's types.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapModel {
    pub views: Vec<View>,
    /// The image NAME of each view as listed in the model (relative to the image folder), in the
    /// same order as `views`.
    pub image_names: Vec<String>,
    pub points: Vec<Point3D>,
}

/// Which files a model folder holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelFormat {
    Text,
    Binary,
}

impl ModelFormat {
    fn ext(self) -> &'static str {
        match self {
            ModelFormat::Text => "txt",
            ModelFormat::Binary => "bin",
        }
    }
}

/// COLMAP camera models: `(id, name, number of params)`.
const CAMERA_MODELS: [(i32, &str, usize); 12] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

fn model_by_name(name: &str) -> Option<(i32, &'static str, usize)> {
    CAMERA_MODELS.iter().copied().find(|m| m.1 == name)
}

fn model_by_id(id: i32) -> Option<(i32, &'static str, usize)> {
    CAMERA_MODELS.iter().copied().find(|m| m.0 == id)
}

/// Builds intrinsics from a COLMAP camera; `Err` says what is wrong.
fn intrinsics_from_params(
    model: &str,
    width: u64,
    height: u64,
    p: &[f64],
) -> std::result::Result<Intrinsics, String> {
    if let Some(i) = p.iter().position(|v| !v.is_finite()) {
        return Err(format!("parameter {} of the {model} camera is not finite ({})", i + 1, p[i]));
    }
    let (width, height) = match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => (w, h),
        _ => return Err(format!("image size must be positive and fit in 32 bits, found {width}x{height}")),
    };
    let (fx, fy, cx, cy, dist) = match model {
        "SIMPLE_PINHOLE" => (p[0], p[0], p[1], p[2], [0.0; 5]),
        "PINHOLE" => (p[0], p[1], p[2], p[3], [0.0; 5]),
        "SIMPLE_RADIAL" => (p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0, 0.0]),
        "RADIAL" => (p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0, 0.0]),
        "OPENCV" => (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], 0.0]),
        "FULL_OPENCV" => {
            if p[9..12].iter().any(|&k| k != 0.0) {
                return Err(format!(
                    "FULL_OPENCV rational distortion (k4 k5 k6 = {} {} {}) is not supported; only k1 k2 p1 p2 k3",
                    p[9], p[10], p[11]
                ));
            }
            (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], p[8]])
        }
        other => {
            return Err(format!(
                "unsupported camera model {other}; supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV"
            ))
        }
    };
    if fx <= 0.0 || fy <= 0.0 {
        return Err(format!("focal lengths must be positive, found fx={fx} fy={fy}"));
    }
    Ok(Intrinsics { width, height, fx, fy, cx, cy, dist })
}

/// The COLMAP model and parameters that represent `k` exactly.
fn params_of(k: &Intrinsics) -> (&'static str, Vec<f64>) {
    let [k1, k2, p1, p2, k3] = k.dist;
    if k.is_undistorted() {
        ("PINHOLE", vec![k.fx, k.fy, k.cx, k.cy])
    } else if k3 == 0.0 {
        ("OPENCV", vec![k.fx, k.fy, k.cx, k.cy, k1, k2, p1, p2])
    } else {
        ("FULL_OPENCV", vec![k.fx, k.fy, k.cx, k.cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0])
    }
}

/// One image record before it is mapped to a [`View`].
struct ImageRecord {
    id: u32,
    q: [f64; 4],
    t: [f64; 3],
    camera_id: u32,
    name: String,
    /// Where the record came from, for errors: file and (text only) line.
    line: Option<usize>,
}

fn record_error(path: &Path, line: Option<usize>, msg: impl std::fmt::Display) -> StoreError {
    match line {
        Some(l) => StoreError::line(path, l, msg),
        None => StoreError::invalid(path, msg),
    }
}

/// Maps image records to views (see the module doc for names, cameras and positions).
fn build_views(
    images_path: &Path,
    cameras_path: &Path,
    cameras: &BTreeMap<u32, Intrinsics>,
    records: Vec<ImageRecord>,
) -> Result<(Vec<View>, Vec<String>)> {
    let mut views = Vec::with_capacity(records.len());
    let mut names = Vec::with_capacity(records.len());
    let mut seen_ids = BTreeSet::new();
    let mut seen_stems: BTreeMap<String, String> = BTreeMap::new();
    let cam_file = cameras_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    for (index, r) in records.into_iter().enumerate() {
        if !seen_ids.insert(r.id) {
            return Err(record_error(images_path, r.line, format!("image id {} is listed twice", r.id)));
        }
        let intrinsics = *cameras.get(&r.camera_id).ok_or_else(|| {
            record_error(
                images_path,
                r.line,
                format!(
                    "image {} ({}) refers to camera {}, which {cam_file} does not list",
                    r.id, r.name, r.camera_id
                ),
            )
        })?;
        let stem = Path::new(&r.name)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|s| !s.is_empty())
            .ok_or_else(|| record_error(images_path, r.line, format!("image {} has no file name", r.id)))?;
        if let Some(prev) = seen_stems.insert(stem.clone(), r.name.clone()) {
            return Err(record_error(
                images_path,
                r.line,
                format!("images {prev} and {} have the same view name {stem}", r.name),
            ));
        }
        if r.q.iter().chain(r.t.iter()).any(|v| !v.is_finite()) {
            return Err(record_error(images_path, r.line, format!("pose of image {} is not finite", r.id)));
        }
        let qn = r.q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if qn < 1e-12 {
            return Err(record_error(
                images_path,
                r.line,
                format!("quaternion of image {} has zero norm", r.id),
            ));
        }
        let pose = Pose::from_quaternion_wxyz(r.q, Vector3::from(r.t));
        let (position, camera) = parse_view_name(&stem).unwrap_or((1, index as u32 + 1));
        views.push(View { name: stem, camera, position, intrinsics, pose });
        names.push(r.name);
    }
    Ok((views, names))
}

impl ColmapModel {
    /// A model of `views` whose images are named `<view name>.png` (the dataset contract).
    pub fn from_views(views: &[View], points: &[Point3D]) -> Self {
        Self {
            views: views.to_vec(),
            image_names: views.iter().map(|v| format!("{}.png", v.name)).collect(),
            points: points.to_vec(),
        }
    }

    /// Camera table (deduplicated intrinsics, ids from 1) and each view's camera id.
    fn camera_table(&self) -> (Vec<Intrinsics>, Vec<u32>) {
        let mut cams: Vec<Intrinsics> = Vec::new();
        let mut ids = Vec::with_capacity(self.views.len());
        for v in &self.views {
            let i = match cams.iter().position(|c| *c == v.intrinsics) {
                Some(i) => i,
                None => {
                    cams.push(v.intrinsics);
                    cams.len() - 1
                }
            };
            ids.push(i as u32 + 1);
        }
        (cams, ids)
    }

    /// Checks what the writers rely on; errors name `path`, the file about to be written.
    fn check_writable(&self, path: &Path) -> Result<()> {
        if self.image_names.len() != self.views.len() {
            return Err(StoreError::invalid(
                path,
                format!("{} image names for {} views", self.image_names.len(), self.views.len()),
            ));
        }
        for name in &self.image_names {
            if name.trim().is_empty() || name.trim() != name || name.contains(['\n', '\r', '\0']) {
                return Err(StoreError::invalid(
                    path,
                    format!("image name {name:?} cannot be stored in a COLMAP model"),
                ));
            }
        }
        Ok(())
    }

    /// Writes `cameras.txt`, `images.txt` and `points3D.txt` into `dir` (created if missing).
    pub fn write_text(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        let images_path = dir.join("images.txt");
        self.check_writable(&images_path)?;
        let (cams, cam_ids) = self.camera_table();

        let mut s = String::new();
        s.push_str("# Camera list with one line of data per camera:\n");
        s.push_str("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        let _ = writeln!(s, "# Number of cameras: {}", cams.len());
        for (i, k) in cams.iter().enumerate() {
            let (model, params) = params_of(k);
            let _ = write!(s, "{} {} {} {}", i + 1, model, k.width, k.height);
            for p in params {
                let _ = write!(s, " {p}");
            }
            s.push('\n');
        }
        write_atomic(dir.join("cameras.txt"), s.as_bytes())?;

        let mut s = String::new();
        s.push_str("# Image list with two lines of data per image:\n");
        s.push_str("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n");
        s.push_str("#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
        let _ = writeln!(s, "# Number of images: {}, mean observations per image: 0", self.views.len());
        for (i, (v, name)) in self.views.iter().zip(&self.image_names).enumerate() {
            let [qw, qx, qy, qz] = v.pose.quaternion_wxyz();
            let t = v.pose.translation;
            let _ =
                writeln!(s, "{} {qw} {qx} {qy} {qz} {} {} {} {} {name}", i + 1, t.x, t.y, t.z, cam_ids[i]);
            s.push('\n');
        }
        write_atomic(&images_path, s.as_bytes())?;

        let mut s = String::new();
        s.push_str("# 3D point list with one line of data per point:\n");
        s.push_str("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
        let _ = writeln!(s, "# Number of points: {}, mean track length: 0", self.points.len());
        for p in &self.points {
            let [x, y, z] = p.xyz;
            let [r, g, b] = p.rgb;
            let _ = writeln!(s, "{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error);
        }
        write_atomic(dir.join("points3D.txt"), s.as_bytes())
    }

    /// Writes `cameras.bin`, `images.bin` and `points3D.bin` (little-endian, COLMAP's layout)
    /// into `dir` (created if missing).
    pub fn write_binary(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        let images_path = dir.join("images.bin");
        self.check_writable(&images_path)?;
        let (cams, cam_ids) = self.camera_table();

        let mut b = Vec::new();
        b.extend_from_slice(&(cams.len() as u64).to_le_bytes());
        for (i, k) in cams.iter().enumerate() {
            let (model, params) = params_of(k);
            let (model_id, _, _) = model_by_name(model).expect("params_of returns a known model");
            b.extend_from_slice(&(i as u32 + 1).to_le_bytes());
            b.extend_from_slice(&model_id.to_le_bytes());
            b.extend_from_slice(&u64::from(k.width).to_le_bytes());
            b.extend_from_slice(&u64::from(k.height).to_le_bytes());
            for p in params {
                b.extend_from_slice(&p.to_le_bytes());
            }
        }
        write_atomic(dir.join("cameras.bin"), &b)?;

        let mut b = Vec::new();
        b.extend_from_slice(&(self.views.len() as u64).to_le_bytes());
        for (i, (v, name)) in self.views.iter().zip(&self.image_names).enumerate() {
            b.extend_from_slice(&(i as u32 + 1).to_le_bytes());
            for q in v.pose.quaternion_wxyz() {
                b.extend_from_slice(&q.to_le_bytes());
            }
            for t in v.pose.translation.iter() {
                b.extend_from_slice(&t.to_le_bytes());
            }
            b.extend_from_slice(&cam_ids[i].to_le_bytes());
            b.extend_from_slice(name.as_bytes());
            b.push(0);
            b.extend_from_slice(&0u64.to_le_bytes());
        }
        write_atomic(&images_path, &b)?;

        let mut b = Vec::new();
        b.extend_from_slice(&(self.points.len() as u64).to_le_bytes());
        for p in &self.points {
            b.extend_from_slice(&p.id.to_le_bytes());
            for x in p.xyz {
                b.extend_from_slice(&x.to_le_bytes());
            }
            b.extend_from_slice(&p.rgb);
            b.extend_from_slice(&p.error.to_le_bytes());
            b.extend_from_slice(&0u64.to_le_bytes());
        }
        write_atomic(dir.join("points3D.bin"), &b)
    }
}

/// Which format `dir` holds: binary when `cameras.bin` and `images.bin` exist (COLMAP's own
/// preference), else text when `cameras.txt` and `images.txt` exist. `points3D` is optional
/// (no points when absent).
pub fn detect_format(dir: impl AsRef<Path>) -> Result<ModelFormat> {
    let dir = dir.as_ref();
    if !dir.is_dir() {
        return Err(StoreError::invalid(dir, "COLMAP model folder does not exist"));
    }
    for f in [ModelFormat::Binary, ModelFormat::Text] {
        if ["cameras", "images"].iter().all(|n| dir.join(format!("{n}.{}", f.ext())).is_file()) {
            return Ok(f);
        }
    }
    Err(StoreError::invalid(
        dir,
        "no COLMAP model: expected cameras.txt + images.txt (+ points3D.txt) or cameras.bin + images.bin (+ points3D.bin)",
    ))
}

/// Reads the model in `dir`, text or binary (see [`detect_format`]).
pub fn read_model(dir: impl AsRef<Path>) -> Result<ColmapModel> {
    let dir = dir.as_ref();
    match detect_format(dir)? {
        ModelFormat::Text => read_model_text(dir),
        ModelFormat::Binary => read_model_binary(dir),
    }
}

// ---------------------------------------------------------------------------------------------
// Text

/// Splits off the first `n` whitespace-separated fields; returns them and the trimmed rest.
fn split_fields(line: &str, n: usize) -> (Vec<&str>, &str) {
    let mut fields = Vec::with_capacity(n);
    let mut rest = line.trim_start();
    while fields.len() < n && !rest.is_empty() {
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        fields.push(&rest[..end]);
        rest = rest[end..].trim_start();
    }
    (fields, rest.trim_end())
}

fn parse_num<T: FromStr>(tok: &str, what: &str) -> std::result::Result<T, String> {
    tok.parse().map_err(|_| format!("{what}: expected a number, found {tok:?}"))
}

/// Data lines of a COLMAP text file: `(1-based line number, trimmed text)`, comments and blank
/// lines skipped.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn read_cameras_text(path: &Path) -> Result<BTreeMap<u32, Intrinsics>> {
    let text = read_text(path)?;
    let mut cams = BTreeMap::new();
    for (ln, line) in data_lines(&text) {
        let err = |msg: String| StoreError::line(path, ln, msg);
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() < 4 {
            return Err(err(format!(
                "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], found {} fields",
                fields.len()
            )));
        }
        let id: u32 = parse_num(fields[0], "CAMERA_ID").map_err(err)?;
        let model = fields[1];
        let (_, name, nparams) =
            model_by_name(model).ok_or_else(|| err(format!("unknown camera model {model:?}")))?;
        if fields.len() != 4 + nparams {
            return Err(err(format!("expected {} fields for {name}, found {}", 4 + nparams, fields.len())));
        }
        let w: u64 = parse_num(fields[2], "WIDTH").map_err(err)?;
        let h: u64 = parse_num(fields[3], "HEIGHT").map_err(err)?;
        let params = fields[4..]
            .iter()
            .enumerate()
            .map(|(i, t)| parse_num::<f64>(t, &format!("parameter {}", i + 1)))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(err)?;
        let k = intrinsics_from_params(name, w, h, &params).map_err(|m| err(format!("camera {id}: {m}")))?;
        if cams.insert(id, k).is_some() {
            return Err(err(format!("camera id {id} is listed twice")));
        }
    }
    Ok(cams)
}

fn read_images_text(path: &Path) -> Result<Vec<ImageRecord>> {
    let text = read_text(path)?;
    let mut records = Vec::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((ln, line)) = lines.next() {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |msg: String| StoreError::line(path, ln, msg);
        let (f, name) = split_fields(line, 9);
        if f.len() < 9 || name.is_empty() {
            return Err(err(format!(
                "expected 10 fields IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {}",
                f.len() + usize::from(!name.is_empty())
            )));
        }
        const NAMES: [&str; 8] = ["QW", "QX", "QY", "QZ", "TX", "TY", "TZ", "CAMERA_ID"];
        let id: u32 = parse_num(f[0], "IMAGE_ID").map_err(err)?;
        let mut v = [0.0f64; 7];
        for i in 0..7 {
            v[i] = parse_num(f[i + 1], NAMES[i]).map_err(err)?;
        }
        let camera_id: u32 = parse_num(f[8], NAMES[7]).map_err(err)?;
        // The next physical line holds the 2D points (possibly empty), as COLMAP reads it.
        if let Some((ln2, pts)) = lines.next() {
            let toks: Vec<&str> = pts.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                return Err(StoreError::line(
                    path,
                    ln2,
                    format!(
                        "POINTS2D of image {id}: expected triples X Y POINT3D_ID, found {} numbers",
                        toks.len()
                    ),
                ));
            }
            if let Some(bad) = toks.iter().find(|t| t.parse::<f64>().is_err()) {
                return Err(StoreError::line(
                    path,
                    ln2,
                    format!("POINTS2D of image {id}: expected a number, found {bad:?}"),
                ));
            }
        }
        records.push(ImageRecord {
            id,
            q: [v[0], v[1], v[2], v[3]],
            t: [v[4], v[5], v[6]],
            camera_id,
            name: name.to_string(),
            line: Some(ln),
        });
    }
    Ok(records)
}

fn read_points_text(path: &Path) -> Result<Vec<Point3D>> {
    let text = read_text(path)?;
    let mut points = Vec::new();
    for (ln, line) in data_lines(&text) {
        let err = |msg: String| StoreError::line(path, ln, msg);
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 8 || !(f.len() - 8).is_multiple_of(2) {
            return Err(err(format!(
                "expected POINT3D_ID X Y Z R G B ERROR followed by (IMAGE_ID, POINT2D_IDX) pairs, found {} fields",
                f.len()
            )));
        }
        let id: u64 = parse_num(f[0], "POINT3D_ID").map_err(err)?;
        let xyz = [
            parse_num(f[1], "X").map_err(err)?,
            parse_num(f[2], "Y").map_err(err)?,
            parse_num(f[3], "Z").map_err(err)?,
        ];
        let rgb = [
            parse_num(f[4], "R (0..255)").map_err(err)?,
            parse_num(f[5], "G (0..255)").map_err(err)?,
            parse_num(f[6], "B (0..255)").map_err(err)?,
        ];
        if xyz.iter().any(|v: &f64| !v.is_finite()) {
            return Err(err(format!("point {id}: X Y Z must be finite, found {} {} {}", f[1], f[2], f[3])));
        }
        let error = parse_num(f[7], "ERROR").map_err(err)?;
        if let Some(bad) = f[8..].iter().find(|t| t.parse::<u32>().is_err()) {
            return Err(err(format!("TRACK: expected an integer id, found {bad:?}")));
        }
        points.push(Point3D { id, xyz, rgb, error });
    }
    Ok(points)
}

/// Reads `cameras.txt`, `images.txt` and (when present) `points3D.txt` from `dir`.
pub fn read_model_text(dir: impl AsRef<Path>) -> Result<ColmapModel> {
    let dir = dir.as_ref();
    let cameras_path = dir.join("cameras.txt");
    let images_path = dir.join("images.txt");
    let points_path = dir.join("points3D.txt");
    let cameras = read_cameras_text(&cameras_path)?;
    let records = read_images_text(&images_path)?;
    let (views, image_names) = build_views(&images_path, &cameras_path, &cameras, records)?;
    let points = if points_path.exists() { read_points_text(&points_path)? } else { Vec::new() };
    Ok(ColmapModel { views, image_names, points })
}

// ---------------------------------------------------------------------------------------------
// Binary

/// Little-endian cursor over a binary model file; errors name the file and the offset.
struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.data.len() - self.pos < n {
            return Err(StoreError::invalid(
                self.path,
                format!(
                    "truncated: {what} needs {n} bytes at offset {}, the file has {} bytes",
                    self.pos,
                    self.data.len()
                ),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn arr<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.arr(what)?))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.arr(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.arr(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.arr(what)?))
    }

    /// Skips `count` records of `size` bytes, checking the file holds them.
    fn skip(&mut self, count: u64, size: usize, what: &str) -> Result<()> {
        let n = usize::try_from(count).ok().and_then(|c| c.checked_mul(size));
        match n {
            Some(n) => self.take(n, what).map(|_| ()),
            None => Err(StoreError::invalid(self.path, format!("{what}: implausible count {count}"))),
        }
    }

    /// A record count, checked against the bytes left (each record is at least `min_size`).
    fn count(&mut self, min_size: usize, what: &str) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(what)?;
        let left = (self.data.len() - self.pos) as u64;
        if n.checked_mul(min_size as u64).is_none_or(|b| b > left) {
            return Err(StoreError::invalid(
                self.path,
                format!("{what} at offset {at} is {n}, more than the {left} bytes left can hold"),
            ));
        }
        Ok(n as usize)
    }

    fn cstring(&mut self, what: &str) -> Result<String> {
        let rest = &self.data[self.pos..];
        let end = rest.iter().position(|&b| b == 0).ok_or_else(|| {
            StoreError::invalid(
                self.path,
                format!("truncated: {what} at offset {} has no terminating NUL", self.pos),
            )
        })?;
        let s = std::str::from_utf8(&rest[..end])
            .map_err(|_| {
                StoreError::invalid(self.path, format!("{what} at offset {} is not UTF-8", self.pos))
            })?
            .to_string();
        self.pos += end + 1;
        Ok(s)
    }

    fn finish(&self) -> Result<()> {
        if self.pos != self.data.len() {
            return Err(StoreError::invalid(
                self.path,
                format!("{} unexpected trailing bytes after offset {}", self.data.len() - self.pos, self.pos),
            ));
        }
        Ok(())
    }
}

fn read_cameras_binary(path: &Path) -> Result<BTreeMap<u32, Intrinsics>> {
    let data = read_bytes(path)?;
    let mut c = Cursor { data: &data, pos: 0, path };
    let n = c.count(24, "number of cameras")?;
    let mut cams = BTreeMap::new();
    for _ in 0..n {
        let id = c.u32("CAMERA_ID")?;
        let model_id = c.i32("MODEL_ID")?;
        let (_, name, nparams) = model_by_id(model_id).ok_or_else(|| {
            StoreError::invalid(path, format!("camera {id}: unknown camera model id {model_id}"))
        })?;
        let w = c.u64("WIDTH")?;
        let h = c.u64("HEIGHT")?;
        let mut params = Vec::with_capacity(nparams);
        for _ in 0..nparams {
            params.push(c.f64("camera parameter")?);
        }
        let k = intrinsics_from_params(name, w, h, &params)
            .map_err(|m| StoreError::invalid(path, format!("camera {id}: {m}")))?;
        if cams.insert(id, k).is_some() {
            return Err(StoreError::invalid(path, format!("camera id {id} is listed twice")));
        }
    }
    c.finish()?;
    Ok(cams)
}

fn read_images_binary(path: &Path) -> Result<Vec<ImageRecord>> {
    let data = read_bytes(path)?;
    let mut c = Cursor { data: &data, pos: 0, path };
    let n = c.count(73, "number of images")?;
    let mut records = Vec::with_capacity(n);
    for _ in 0..n {
        let id = c.u32("IMAGE_ID")?;
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = c.f64("quaternion")?;
        }
        let mut t = [0.0; 3];
        for v in &mut t {
            *v = c.f64("translation")?;
        }
        let camera_id = c.u32("CAMERA_ID")?;
        let name = c.cstring("image name")?;
        let npts = c.u64("number of 2D points")?;
        c.skip(npts, 24, "2D points")?;
        records.push(ImageRecord { id, q, t, camera_id, name, line: None });
    }
    c.finish()?;
    Ok(records)
}

fn read_points_binary(path: &Path) -> Result<Vec<Point3D>> {
    let data = read_bytes(path)?;
    let mut c = Cursor { data: &data, pos: 0, path };
    let n = c.count(51, "number of points")?;
    let mut points = Vec::with_capacity(n);
    for _ in 0..n {
        let id = c.u64("POINT3D_ID")?;
        let xyz = [c.f64("X")?, c.f64("Y")?, c.f64("Z")?];
        if xyz.iter().any(|v| !v.is_finite()) {
            let msg = format!("point {id}: X Y Z must be finite, found {} {} {}", xyz[0], xyz[1], xyz[2]);
            return Err(record_error(path, None, msg));
        }
        let rgb = c.arr::<3>("RGB")?;
        let error = c.f64("ERROR")?;
        let track = c.u64("track length")?;
        c.skip(track, 8, "track")?;
        points.push(Point3D { id, xyz, rgb, error });
    }
    c.finish()?;
    Ok(points)
}

/// Reads `cameras.bin`, `images.bin` and (when present) `points3D.bin` from `dir`.
pub fn read_model_binary(dir: impl AsRef<Path>) -> Result<ColmapModel> {
    let dir = dir.as_ref();
    let cameras_path = dir.join("cameras.bin");
    let images_path = dir.join("images.bin");
    let points_path: PathBuf = dir.join("points3D.bin");
    let cameras = read_cameras_binary(&cameras_path)?;
    let records = read_images_binary(&images_path)?;
    let (views, image_names) = build_views(&images_path, &cameras_path, &cameras, records)?;
    let points = if points_path.exists() { read_points_binary(&points_path)? } else { Vec::new() };
    Ok(ColmapModel { views, image_names, points })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::view_name;
    use std::fs;

    /// A small rig: 2 positions x 3 cameras, two distinct intrinsics (one distorted).
    fn sample_views() -> Vec<View> {
        let plain = Intrinsics::from_hfov(64, 48, 60.0);
        let distorted =
            Intrinsics { dist: [-0.12, 0.03, 1e-4, -2e-4, 0.0], ..Intrinsics::from_hfov(64, 48, 55.0) };
        let mut views = Vec::new();
        for p in 1..=2u32 {
            for c in 1..=3u32 {
                let centre = Vector3::new(0.1 * c as f64 - 0.2, 0.25 * p as f64, 1.7 + 0.01 * c as f64);
                let pose = Pose::look_at(centre, Vector3::new(0.05, 0.3, 0.0), Vector3::y());
                let intrinsics = if c == 2 { distorted } else { plain };
                views.push(View { name: view_name(p, c), camera: c, position: p, intrinsics, pose });
            }
        }
        views
    }

    fn sample_points() -> Vec<Point3D> {
        vec![
            Point3D { id: 1, xyz: [0.1, -0.2, 0.3], rgb: [10, 200, 30], error: 0.5 },
            Point3D { id: 7, xyz: [1.0 / 3.0, 2e-9, -5.25], rgb: [255, 0, 1], error: 0.0 },
        ]
    }

    fn assert_views_match(a: &[View], b: &[View]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert_eq!(x.name, y.name);
            assert_eq!((x.camera, x.position), (y.camera, y.position));
            assert_eq!(x.intrinsics, y.intrinsics, "intrinsics must round-trip exactly");
            assert_eq!(x.pose.translation, y.pose.translation, "translation must round-trip exactly");
            let d = (x.pose.rotation.matrix() - y.pose.rotation.matrix()).abs().max();
            assert!(d < 1e-14, "rotation differs by {d}");
        }
    }

    #[test]
    fn text_model_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let model = ColmapModel::from_views(&sample_views(), &sample_points());
        model.write_text(dir.path()).unwrap();
        assert_eq!(detect_format(dir.path()).unwrap(), ModelFormat::Text);
        let back = read_model(dir.path()).unwrap();
        assert_views_match(&model.views, &back.views);
        assert_eq!(back.image_names, model.image_names);
        assert_eq!(back.points, model.points);
        let cams = fs::read_to_string(dir.path().join("cameras.txt")).unwrap();
        assert!(cams.contains("1 PINHOLE 64 48 "), "{cams}");
        assert!(cams.contains("2 OPENCV 64 48 "), "{cams}");
        assert!(cams.contains("# Number of cameras: 2"), "{cams}");
    }

    #[test]
    fn text_model_writes_are_byte_deterministic() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let model = ColmapModel::from_views(&sample_views(), &sample_points());
        model.write_text(a.path()).unwrap();
        model.write_text(b.path()).unwrap();
        for f in ["cameras.txt", "images.txt", "points3D.txt"] {
            assert_eq!(fs::read(a.path().join(f)).unwrap(), fs::read(b.path().join(f)).unwrap(), "{f}");
        }
    }

    #[test]
    fn binary_model_round_trip_matches_text() {
        let dir = tempfile::tempdir().unwrap();
        let model = ColmapModel::from_views(&sample_views(), &sample_points());
        model.write_binary(dir.path()).unwrap();
        assert_eq!(detect_format(dir.path()).unwrap(), ModelFormat::Binary);
        let back = read_model(dir.path()).unwrap();
        assert_views_match(&model.views, &back.views);
        assert_eq!(back.image_names, model.image_names);
        assert_eq!(back.points, model.points);
        // Binary stores the same f64 bits as text parses back: both readers agree exactly.
        model.write_text(dir.path()).unwrap();
        let text = read_model_text(dir.path()).unwrap();
        let bin = read_model_binary(dir.path()).unwrap();
        assert_eq!(text, bin);
    }

    #[test]
    fn full_opencv_with_k3_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let mut views = sample_views();
        views[0].intrinsics.dist = [0.1, -0.05, 0.001, 0.002, 0.01];
        let model = ColmapModel::from_views(&views, &[]);
        model.write_text(dir.path()).unwrap();
        let cams = fs::read_to_string(dir.path().join("cameras.txt")).unwrap();
        assert!(cams.contains("FULL_OPENCV"), "{cams}");
        assert_eq!(read_model_text(dir.path()).unwrap().views[0].intrinsics, views[0].intrinsics);
        model.write_binary(dir.path()).unwrap();
        assert_eq!(read_model_binary(dir.path()).unwrap().views[0].intrinsics, views[0].intrinsics);
    }

    fn write_model_files(dir: &Path, cameras: &str, images: &str, points: &str) {
        fs::write(dir.join("cameras.txt"), cameras).unwrap();
        fs::write(dir.join("images.txt"), images).unwrap();
        fs::write(dir.join("points3D.txt"), points).unwrap();
    }

    #[test]
    fn reads_other_camera_models_and_foreign_names() {
        let dir = tempfile::tempdir().unwrap();
        let cameras = "# comment\n\
            1 SIMPLE_PINHOLE 100 80 90 50 40\n\
            2 SIMPLE_RADIAL 100 80 91 50.5 40.5 -0.1\n\
            3 RADIAL 100 80 92 50 40 -0.1 0.02\n\
            4 OPENCV 100 80 93 94 50 40 -0.1 0.02 0.001 0.002\n";
        let images = "# images\n\
            5 1 0 0 0 0.1 0.2 0.3 1 IMG_0001.JPG\n\
            1.5 2.5 -1 10 20 3\n\
            9 0.7071067811865476 0 0.7071067811865476 0 0 0 1 4 sub/IMG_0002.JPG\n\
            \n\
            2 1 0 0 0 0 0 0 2 p2_c07.png\n\
            \n\
            3 1 0 0 0 0 0 0 3 frame 3.png\n\
            \n";
        let points = "3 0.5 0.5 0.5 1 2 3 0.25 5 0 9 1\n";
        write_model_files(dir.path(), cameras, images, points);
        let m = read_model(dir.path()).unwrap();
        let k: Vec<_> = m.views.iter().map(|v| v.intrinsics).collect();
        assert_eq!((k[0].fx, k[0].fy, k[0].cx, k[0].cy, k[0].dist), (90.0, 90.0, 50.0, 40.0, [0.0; 5]));
        assert_eq!((k[2].fx, k[2].fy, k[2].dist), (91.0, 91.0, [-0.1, 0.0, 0.0, 0.0, 0.0]));
        assert_eq!((k[3].fx, k[3].dist), (92.0, [-0.1, 0.02, 0.0, 0.0, 0.0]));
        assert_eq!((k[1].fx, k[1].fy, k[1].dist), (93.0, 94.0, [-0.1, 0.02, 0.001, 0.002, 0.0]));
        let names: Vec<_> = m.views.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(names, ["IMG_0001", "IMG_0002", "p2_c07", "frame 3"]);
        assert_eq!(m.image_names[1], "sub/IMG_0002.JPG");
        // Canonical names give camera/position; others are sequential (index + 1, position 1).
        let cp: Vec<_> = m.views.iter().map(|v| (v.camera, v.position)).collect();
        assert_eq!(cp, [(1, 1), (2, 1), (7, 2), (4, 1)]);
        // Quaternion (0.7071, 0, 0.7071, 0) is 90° about y: R = [[0,0,1],[0,1,0],[-1,0,0]].
        let r = m.views[1].pose.rotation.matrix();
        assert!((r[(0, 2)] - 1.0).abs() < 1e-12 && (r[(2, 0)] + 1.0).abs() < 1e-12, "{r}");
        assert_eq!(m.points, vec![Point3D { id: 3, xyz: [0.5; 3], rgb: [1, 2, 3], error: 0.25 }]);
    }

    /// `(cameras.txt, images.txt, file the error must name, message fragment)`.
    const BAD_MODELS: &[(&str, &str, &str, &str)] = &[
        (
            "# c\n# c\n1 PINHOLE 10 10 5 5\n",
            "",
            "cameras.txt line 3",
            "expected 8 fields for PINHOLE, found 6",
        ),
        (
            "1 PINHOLE 10 10 5 x 5 5\n",
            "",
            "cameras.txt line 1",
            "parameter 2: expected a number, found \"x\"",
        ),
        ("1 FISHEYE_X 10 10 5 5 5 5\n", "", "cameras.txt line 1", "unknown camera model \"FISHEYE_X\""),
        (
            "1 OPENCV_FISHEYE 10 10 5 5 5 5 0 0 0 0\n",
            "",
            "cameras.txt line 1",
            "unsupported camera model OPENCV_FISHEYE",
        ),
        ("1 PINHOLE 0 10 5 5 5 5\n", "", "cameras.txt line 1", "image size must be positive"),
        (
            "1 PINHOLE 10 10 5 5 5 5\n1 PINHOLE 10 10 5 5 5 5\n",
            "",
            "cameras.txt line 2",
            "camera id 1 is listed twice",
        ),
        (
            "1 PINHOLE 10 10 5 5 5 5\n",
            "1 1 0 0 0 0 0 0 2 a.png\n\n",
            "images.txt line 1",
            "refers to camera 2, which cameras.txt does not list",
        ),
        ("1 PINHOLE 10 10 5 5 5 5\n", "1 1 0 0 0 0 0 1 a.png\n\n", "images.txt line 1", "expected 10 fields"),
        (
            "1 PINHOLE 10 10 5 5 5 5\n",
            "1 1 0 0 q 0 0 0 1 a.png\n\n",
            "images.txt line 1",
            "QZ: expected a number, found \"q\"",
        ),
        (
            "1 PINHOLE 10 10 5 5 5 5\n",
            "1 1 0 0 0 0 0 0 1 a.png\n1 2\n",
            "images.txt line 2",
            "expected triples",
        ),
        ("1 PINHOLE 10 10 5 5 5 5\n", "1 0 0 0 0 0 0 0 1 a.png\n\n", "images.txt line 1", "zero norm"),
        (
            "1 PINHOLE 10 10 5 5 5 5\n",
            "1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0 0 0 1 x/a.png\n\n",
            "images.txt line 3",
            "same view name a",
        ),
    ];

    #[test]
    fn malformed_text_models_give_one_line_errors_naming_file_and_line() {
        for (cameras, images, file, fragment) in BAD_MODELS {
            let dir = tempfile::tempdir().unwrap();
            write_model_files(dir.path(), cameras, images, "");
            let msg = read_model(dir.path()).unwrap_err().to_string();
            assert!(msg.contains(file), "expected {file:?} in {msg:?}");
            assert!(msg.contains(fragment), "expected {fragment:?} in {msg:?}");
            assert!(!msg.contains('\n'), "{msg:?}");
        }
    }

    #[test]
    fn malformed_points_line_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        write_model_files(dir.path(), "1 PINHOLE 10 10 5 5 5 5\n", "", "#\n1 0 0 0 1 2 3\n");
        let msg = read_model(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("points3D.txt line 2") && msg.contains("found 7 fields"), "{msg}");
        write_model_files(dir.path(), "1 PINHOLE 10 10 5 5 5 5\n", "", "1 0 0 0 1 2 300 0\n");
        let msg = read_model(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("points3D.txt line 1") && msg.contains("B (0..255)"), "{msg}");
    }

    /// Guards issue 17: a NaN point is named at load (file, line, point), not found later as
    /// "training diverged".
    #[test]
    fn non_finite_points_are_refused_naming_file_line_and_point() {
        let dir = tempfile::tempdir().unwrap();
        for (xyz, shown) in [("nan 0 0", "nan 0 0"), ("0 inf 0", "0 inf 0"), ("0 0 -NaN", "0 0 -NaN")] {
            write_model_files(
                dir.path(),
                "1 PINHOLE 10 10 5 5 5 5\n",
                "",
                &format!("1 0 0 0 1 2 3 0\n7 {xyz} 1 2 3 0\n"),
            );
            let msg = read_model(dir.path()).unwrap_err().to_string();
            assert!(msg.contains("points3D.txt line 2") && msg.contains("point 7"), "{msg}");
            assert!(msg.contains("must be finite") && msg.contains(shown), "{msg}");
        }
        let mut points = sample_points();
        points[0].xyz[1] = f64::NAN;
        let bin = tempfile::tempdir().unwrap();
        ColmapModel::from_views(&sample_views(), &points).write_binary(bin.path()).unwrap();
        let msg = read_model(bin.path()).unwrap_err().to_string();
        assert!(msg.contains("points3D.bin") && msg.contains("must be finite"), "{msg}");
    }

    #[test]
    fn truncated_or_padded_binary_models_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        ColmapModel::from_views(&sample_views(), &sample_points()).write_binary(dir.path()).unwrap();
        let images = dir.path().join("images.bin");
        let full = fs::read(&images).unwrap();
        fs::write(&images, &full[..full.len() - 3]).unwrap();
        let msg = read_model(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("images.bin") && msg.contains("truncated"), "{msg}");
        let mut padded = full.clone();
        padded.push(0);
        fs::write(&images, &padded).unwrap();
        let msg = read_model(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("images.bin") && msg.contains("1 unexpected trailing bytes"), "{msg}");
        // A huge count must be an error, not an allocation.
        let mut huge = full;
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        fs::write(&images, &huge).unwrap();
        let msg = read_model(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("images.bin") && msg.contains("number of images"), "{msg}");
    }

    #[test]
    fn missing_model_folder_and_files_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let msg = read_model(dir.path().join("nope")).unwrap_err().to_string();
        assert!(msg.contains("nope") && msg.contains("does not exist"), "{msg}");
        fs::write(dir.path().join("cameras.txt"), "").unwrap();
        let msg = read_model(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("expected cameras.txt + images.txt"), "{msg}");
    }
}
