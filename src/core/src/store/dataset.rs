//! The dataset folder as a whole (DESIGN.md §4): writing a complete dataset ([`DatasetWriter`])
//! and opening one for reading ([`Dataset`]).
//!
//! Layout written (every file atomically, byte-deterministic for the same inputs):
//! ```text
//! images/<view>.png              8-bit RGB PNG
//! sparse/0/{cameras,images,points3D}.txt   COLMAP text model (PINHOLE when undistorted)
//! transforms.json                the same cameras, nerfstudio convention
//! plot.json                      PlotInfo
//! masks/<view>.json              ViewMasks (detections)
//! masks/weight/<view>.json       ViewMasks (the classical detector's recall-oriented superset,
//!                                weights the training loss only)
//! gt/masks/<view>.json           ViewMasks (simulator ground truth, id = head id)
//! gt/heads.csv                   HeadRecord table
//! gt/heads/<id>.ply              binary little-endian PLY, float x y z, metres
//! ```
//!
//! [`Dataset::open`] reads that layout and also the paper's public release layout:
//! - `sparse/0` in COLMAP binary or text (binary preferred when both are there); image files are
//!   `images/<NAME>` with NAME as the model lists it (any extension, PNG or JPEG);
//! - `masks/<img>_<NNN>.png`: one binary mask per instance (nonzero = inside), `<img>` the image's
//!   file stem or file name. When a view has no `masks/<view>.json`, [`Dataset::masks`] converts
//!   its PNG masks into a [`ViewMasks`]: one instance per file in NNN order, `id = NNN + 1` (so 0
//!   stays "no instance" as in label images), score 1.0, bbox and area from the mask. The PNG
//!   files are indexed when the dataset is opened and decoded when a view's masks are asked for.
//!   PNG files in `masks/` that match no image are skipped with a warning.
//!
//! `plot.json`, masks and ground truth are optional. Problems with the folder (no `sparse/0`, an
//! image listed but missing, malformed JSON, an image that does not decode or whose size differs
//! from its camera) are one-line [`StoreError`]s naming the path.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use image::RgbImage;
use serde::Serialize;

use super::atomic::{self, write_atomic};
use super::error::{Result, StoreError};
use super::heads::{read_heads_csv, write_heads_csv, HeadRecord};
use super::masks::{Instance, Rle, ViewMasks};
use super::plot::PlotInfo;
pub use super::ply::{read_ply_points, write_ply_points};
use crate::geometry::colmap::{read_model, ColmapModel, Point3D};

/// Where the detector's recall-oriented instances go ([`Dataset::weight_masks`]).
pub const WEIGHT_MASKS_DIR: &str = "masks/weight";
use crate::geometry::nerfstudio::write_transforms;
use crate::geometry::{EvalSplit, Intrinsics, Resolution, View};

/// Checks that `name` can be a file stem inside a dataset folder.
fn check_view_name(root: &Path, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains(['/', '\\', '\0', '\n', '\r'])
        && name.trim() == name;
    if ok {
        Ok(())
    } else {
        Err(StoreError::invalid(root, format!("view name {name:?} cannot be used as a file name")))
    }
}

/// Writes the files of one dataset folder.
#[derive(Clone, Debug)]
pub struct DatasetWriter {
    root: PathBuf,
}

impl DatasetWriter {
    /// Creates `root` with `images/` and `sparse/0/` (other folders appear as files are written).
    /// Existing files are kept and replaced when written again.
    pub fn create(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if root.exists() && !root.is_dir() {
            return Err(StoreError::invalid(&root, "cannot create a dataset here: the path is a file"));
        }
        for sub in ["images", "sparse/0"] {
            let d = root.join(sub);
            std::fs::create_dir_all(&d).map_err(|e| StoreError::io(&d, "cannot create folder", e))?;
        }
        Ok(Self { root })
    }

    /// A writer of the masks made for a dataset into another folder (a result folder's
    /// `masks/`, see [`Dataset::with_masks_at`]): nothing is created until written.
    pub fn masks_at(root: impl AsRef<Path>) -> Self {
        Self { root: root.as_ref().to_path_buf() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Writes `images/<view>.png` (8-bit RGB PNG); returns its path.
    pub fn write_image(&self, view: &str, image: &RgbImage) -> Result<PathBuf> {
        check_view_name(&self.root, view)?;
        let path = self.root.join("images").join(format!("{view}.png"));
        let mut bytes = Vec::new();
        image::ImageEncoder::write_image(
            image::codecs::png::PngEncoder::new(&mut bytes),
            image.as_raw(),
            image.width(),
            image.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|err| StoreError::Image { path: path.clone(), err })?;
        write_atomic(&path, &bytes)?;
        Ok(path)
    }

    /// Writes the cameras: `sparse/0/{cameras,images,points3D}.txt` and `transforms.json`.
    pub fn write_cameras(&self, views: &[View], points: &[Point3D]) -> Result<()> {
        let mut seen = std::collections::BTreeSet::new();
        for v in views {
            check_view_name(&self.root, &v.name)?;
            if !seen.insert(v.name.as_str()) {
                return Err(StoreError::invalid(&self.root, format!("view name {} appears twice", v.name)));
            }
        }
        ColmapModel::from_views(views, points).write_text(self.root.join("sparse/0"))?;
        write_transforms(self.root.join("transforms.json"), views)
    }

    /// Writes `plot.json` (validated).
    pub fn write_plot(&self, plot: &PlotInfo) -> Result<()> {
        plot.write(self.root.join("plot.json"))
    }

    /// Writes `masks/<view>.json` (validated).
    pub fn write_masks(&self, masks: &ViewMasks) -> Result<()> {
        check_view_name(&self.root, &masks.view)?;
        masks.write(self.root.join("masks").join(format!("{}.json", masks.view)))
    }

    /// Writes `masks/weight/<view>.json` (validated): the detector's recall-oriented
    /// instances that weight the training loss ([`Dataset::weight_masks`]).
    pub fn write_weight_masks(&self, masks: &ViewMasks) -> Result<()> {
        check_view_name(&self.root, &masks.view)?;
        masks.write(self.root.join(WEIGHT_MASKS_DIR).join(format!("{}.json", masks.view)))
    }

    /// Removes `masks/weight/<view>.json` if present, so a detector without a recall-oriented
    /// set does not leave an earlier detector's behind.
    pub fn remove_weight_masks(&self, view: &str) -> Result<()> {
        check_view_name(&self.root, view)?;
        let path = self.root.join(WEIGHT_MASKS_DIR).join(format!("{view}.json"));
        match std::fs::remove_file(&path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(StoreError::io(&path, "cannot remove stale weight masks", e)),
        }
    }

    /// Writes `gt/masks/<view>.json` (validated).
    pub fn write_gt_masks(&self, masks: &ViewMasks) -> Result<()> {
        check_view_name(&self.root, &masks.view)?;
        masks.write(self.root.join("gt/masks").join(format!("{}.json", masks.view)))
    }

    /// Writes `gt/heads.csv`.
    pub fn write_gt_heads(&self, heads: &[HeadRecord]) -> Result<()> {
        write_heads_csv(self.root.join("gt/heads.csv"), heads)
    }

    /// Writes `gt/heads/<id>.ply`: surface samples of one head, metres.
    pub fn write_gt_head_samples(&self, id: u32, points: &[[f32; 3]]) -> Result<()> {
        write_ply_points(self.root.join("gt/heads").join(format!("{id}.ply")), points)
    }

    /// Writes any JSON file at `rel_path` inside the dataset (relative, no `..`).
    pub fn write_json<T: Serialize + ?Sized>(&self, rel_path: impl AsRef<Path>, value: &T) -> Result<()> {
        let rel = rel_path.as_ref();
        if rel.as_os_str().is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
            return Err(StoreError::invalid(
                rel,
                "expected a path relative to the dataset folder, without `..`",
            ));
        }
        atomic::write_json(self.root.join(rel), value)
    }
}

/// An opened dataset folder. Images and masks are read on demand, one at a time.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    /// Views in the order the COLMAP model lists them.
    pub views: Vec<View>,
    pub points3d: Vec<Point3D>,
    pub plot: Option<PlotInfo>,
    /// View name → image path relative to the root (`images/<NAME>` of a COLMAP model, a
    /// nerfstudio frame's `file_path`).
    image_names: BTreeMap<String, String>,
    /// View name → release-layout mask PNGs `(NNN, path)`, sorted by NNN.
    release_masks: BTreeMap<String, Vec<(u32, PathBuf)>>,
    /// Folder whose `masks/` holds the instance masks read by [`masks`](Self::masks) and
    /// [`weight_masks`](Self::weight_masks): the dataset itself, or a result folder that
    /// holds detections made for it ([`with_masks_at`](Self::with_masks_at)).
    masks_root: PathBuf,
    /// The rule that holds views out of training, and its outcome per view (in `views` order).
    split: EvalSplit,
    held_out: Vec<bool>,
    /// A nerfstudio folder's `transforms_val.json` frames (per view), when it has one.
    val_file: Option<Vec<bool>>,
    /// The files the cameras and points were read from, relative to the root.
    model_files: Vec<String>,
    /// The resolution the dataset is worked at, and each view's camera at its own (full)
    /// resolution, in `views` order; `views` hold the working cameras.
    resolution: Resolution,
    native: Vec<Intrinsics>,
}

impl Dataset {
    /// Opens a dataset folder in this project's layout or the paper's release layout (module
    /// doc). Reads the camera model and `plot.json`, checks every listed image exists and indexes
    /// release-layout PNG masks.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(StoreError::invalid(&root, "dataset folder does not exist or is not a folder"));
        }
        let sparse = root.join("sparse/0");
        if !sparse.is_dir() {
            if root.join("transforms.json").is_file() {
                return Dataset::open_nerfstudio(root);
            }
            return Err(StoreError::invalid(
                &sparse,
                "missing: a dataset needs a COLMAP model in sparse/0 (cameras, images, points3D as .txt or .bin) or a nerfstudio transforms.json",
            ));
        }
        let model = read_model(&sparse)?;
        let images_dir = root.join("images");
        let mut image_names = BTreeMap::new();
        for (v, name) in model.views.iter().zip(&model.image_names) {
            let p = images_dir.join(name);
            if !p.is_file() {
                return Err(StoreError::invalid(
                    &p,
                    format!("missing: image of view {} listed in {} is not there", v.name, sparse.display()),
                ));
            }
            image_names.insert(v.name.clone(), format!("images/{name}"));
        }
        let plot_path = root.join("plot.json");
        let plot = if plot_path.exists() { Some(PlotInfo::read(&plot_path)?) } else { None };
        let release_masks = index_release_masks(&root.join("masks"), &model.views, &model.image_names)?;
        let masks_root = root.clone();
        let split = EvalSplit::default_for(model.views.iter().map(|v| v.name.as_str()));
        let held_out = split.held_out(&model.views);
        let val_file = None;
        let mut model_files = Vec::new();
        for f in ["cameras", "images", "points3D"] {
            for ext in ["txt", "bin"] {
                let rel = format!("sparse/0/{f}.{ext}");
                if root.join(&rel).is_file() {
                    model_files.push(rel);
                }
            }
        }
        Ok(Dataset {
            root,
            views: model.views,
            points3d: model.points,
            plot,
            image_names,
            release_masks,
            masks_root,
            split,
            held_out,
            val_file,
            model_files,
            resolution: Resolution::FULL,
            native: Vec::new(),
        }
        .with_native_cameras())
    }

    fn with_native_cameras(mut self) -> Dataset {
        self.native = self.views.iter().map(|v| v.intrinsics).collect();
        self
    }

    /// The same dataset worked at `res`: each view's camera (in `views`) at the working size of
    /// [`Resolution::working_size`], its image scaled to that size once when read
    /// ([`load_image`](Self::load_image)), and every mask read ([`masks`](Self::masks),
    /// [`weight_masks`](Self::weight_masks), [`gt_masks`](Self::gt_masks)) mapped to it. Files
    /// stay at the cameras' own resolution: map masks back with
    /// [`masks_to_native`](Self::masks_to_native) before writing them.
    pub fn with_resolution(mut self, res: Resolution) -> Dataset {
        for (v, k) in self.views.iter_mut().zip(&self.native) {
            let (w, h) = res.working_size(k.width, k.height);
            v.intrinsics = if (w, h) == (k.width, k.height) { *k } else { k.scaled(w, h) };
        }
        self.resolution = res;
        self
    }

    /// The resolution the dataset is worked at ([`with_resolution`](Self::with_resolution)).
    pub fn resolution(&self) -> Resolution {
        self.resolution
    }

    /// The camera of `view` at its own (full) resolution; `views` hold the working ones.
    pub fn native_intrinsics(&self, view: &str) -> Option<Intrinsics> {
        self.cameras(view).ok().map(|(_, native)| native)
    }

    /// Whether any view is worked below its own resolution.
    pub fn is_scaled(&self) -> bool {
        self.views
            .iter()
            .zip(&self.native)
            .any(|(v, k)| (v.intrinsics.width, v.intrinsics.height) != (k.width, k.height))
    }

    /// `masks` (of the working or the full size) at the view's own resolution, as files hold them.
    pub fn masks_to_native(&self, masks: &ViewMasks) -> Result<ViewMasks> {
        let k = self.native_intrinsics(&masks.view).ok_or_else(|| self.no_view(&masks.view))?;
        self.resample(masks, k)
    }

    /// `masks` (of the working or the full size) at the view's working resolution.
    pub fn masks_to_working(&self, masks: &ViewMasks) -> Result<ViewMasks> {
        let k = self.view_or_err(&masks.view)?.intrinsics;
        self.resample(masks, k)
    }

    fn resample(&self, masks: &ViewMasks, k: Intrinsics) -> Result<ViewMasks> {
        if (masks.width, masks.height) == (k.width, k.height) {
            return Ok(masks.clone());
        }
        masks.resampled(k.width, k.height).map_err(|e| {
            StoreError::invalid(&self.root, format!("masks of view {} cannot be resampled: {e}", masks.view))
        })
    }

    fn no_view(&self, name: &str) -> StoreError {
        StoreError::invalid(&self.root, format!("the dataset has no view named {name:?}"))
    }

    /// The same dataset with its instance masks (`masks/<view>.json`, `masks/weight/`) read
    /// from `dir` instead: detections that `wheatd process` made into its result folder,
    /// leaving the dataset untouched. The dataset's own masks (release-layout PNGs included)
    /// are then not used; ground truth still comes from the dataset.
    pub fn with_masks_at(mut self, dir: impl Into<PathBuf>) -> Dataset {
        self.masks_root = dir.into();
        if self.masks_root != self.root {
            self.release_masks.clear();
        }
        self
    }

    /// The folder whose `masks/` the instance masks are read from (the dataset's root unless
    /// [`with_masks_at`](Self::with_masks_at) says otherwise).
    pub fn masks_root(&self) -> &Path {
        &self.masks_root
    }

    /// The same dataset with views held out of training by `split` instead of the default
    /// ([`EvalSplit::default_for`] its view names).
    pub fn with_eval_split(mut self, split: EvalSplit) -> Dataset {
        self.held_out = match (split, &self.val_file) {
            (EvalSplit::ValFile, Some(v)) => v.clone(),
            // No val file: the split stays as it was.
            (EvalSplit::ValFile, None) => return self,
            _ => split.held_out(&self.views),
        };
        self.split = split;
        self
    }

    /// A nerfstudio folder (`transforms.json` and no `sparse/0`): the frames of
    /// `transforms.json` and, when present, `transforms_val.json` (the held-out views), images
    /// at each frame's `file_path`, initial points from `ply_file_path` (grey; in the file's
    /// world, `applied_transform` undone), `plot.json` if present.
    fn open_nerfstudio(root: PathBuf) -> Result<Dataset> {
        use crate::geometry::nerfstudio::Transforms;
        let mut views = Vec::new();
        let mut files = Vec::new();
        let mut val = Vec::new();
        let mut points3d = Vec::new();
        let mut model_files = Vec::new();
        for (name, is_val) in [("transforms.json", false), ("transforms_val.json", true)] {
            let path = root.join(name);
            if is_val && !path.is_file() {
                continue;
            }
            model_files.push(name.to_string());
            let t: Transforms = atomic::read_json(&path)?;
            let vs = t.to_views(&path)?;
            val.extend(std::iter::repeat_n(is_val, vs.len()));
            files.extend(t.frames.iter().map(|f| f.file_path.trim_start_matches("./").to_string()));
            views.extend(vs);
            if let (false, Some(ply)) = (is_val, &t.ply_file_path) {
                let rel = ply.trim_start_matches("./").to_string();
                let ply_path = root.join(&rel);
                model_files.push(rel);
                for (i, p) in super::ply::read_ply_points(&ply_path)?.into_iter().enumerate() {
                    let xyz = t.point_to_world([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])], &path)?;
                    points3d.push(Point3D { id: i as u64 + 1, xyz, rgb: [128, 128, 128], error: 0.0 });
                }
            }
        }
        let mut image_names = BTreeMap::new();
        for (v, rel) in views.iter().zip(&files) {
            if !root.join(rel).is_file() {
                return Err(StoreError::invalid(
                    root.join(rel),
                    format!("missing: image of frame {} listed in a transforms file is not there", v.name),
                ));
            }
            if image_names.insert(v.name.clone(), rel.clone()).is_some() {
                return Err(StoreError::invalid(
                    &root,
                    format!("view name {} appears twice in the transforms files", v.name),
                ));
            }
        }
        let plot_path = root.join("plot.json");
        let plot = if plot_path.exists() { Some(PlotInfo::read(&plot_path)?) } else { None };
        let has_val = val.iter().any(|&v| v);
        let (split, held_out) = if has_val {
            (EvalSplit::ValFile, val.clone())
        } else {
            let split = EvalSplit::default_for(views.iter().map(|v| v.name.as_str()));
            let h = split.held_out(&views);
            (split, h)
        };
        let masks_root = root.clone();
        Ok(Dataset {
            root,
            views,
            points3d,
            plot,
            image_names,
            release_masks: BTreeMap::new(),
            masks_root,
            split,
            held_out,
            val_file: has_val.then_some(val),
            model_files,
            resolution: Resolution::FULL,
            native: Vec::new(),
        }
        .with_native_cameras())
    }

    /// The files the cameras (and points) were read from, relative to the root: `sparse/0/*`
    /// of a COLMAP model, the transforms files (and the points' PLY) of a nerfstudio folder.
    pub fn model_files(&self) -> &[String] {
        &self.model_files
    }

    /// The rule that holds views out of training.
    pub fn eval_split(&self) -> EvalSplit {
        self.split
    }

    /// Whether view `index` (of [`views`](Self::views)) is held out of training.
    pub fn is_held_out(&self, index: usize) -> bool {
        self.held_out.get(index).copied().unwrap_or(false)
    }

    /// The held-out views, in the dataset's order.
    pub fn held_out_views(&self) -> impl Iterator<Item = &View> {
        self.views.iter().zip(&self.held_out).filter(|(_, &h)| h).map(|(v, _)| v)
    }

    /// The training views, in the dataset's order.
    pub fn training_views(&self) -> impl Iterator<Item = &View> {
        self.views.iter().zip(&self.held_out).filter(|(_, &h)| !h).map(|(v, _)| v)
    }

    /// The view called `name`.
    pub fn view(&self, name: &str) -> Option<&View> {
        self.views.iter().find(|v| v.name == name)
    }

    fn view_or_err(&self, name: &str) -> Result<&View> {
        self.view(name).ok_or_else(|| self.no_view(name))
    }

    /// The working and the native camera of `view`.
    fn cameras(&self, view: &str) -> Result<(Intrinsics, Intrinsics)> {
        let i = self.views.iter().position(|v| v.name == view).ok_or_else(|| self.no_view(view))?;
        // `native` is built beside `views`; a view without one is at its own resolution.
        let native = self.native.get(i).copied().unwrap_or(self.views[i].intrinsics);
        Ok((self.views[i].intrinsics, native))
    }

    /// Path of the image of view `view` (`images/<NAME>`; `images/<view>.png` for a name the
    /// model does not list).
    pub fn image_path(&self, view: &str) -> PathBuf {
        match self.image_names.get(view) {
            Some(rel) => self.root.join(rel),
            None => self.root.join("images").join(format!("{view}.png")),
        }
    }

    /// Loads the image of `view` as 8-bit RGB; its size must match the view's camera. Below
    /// full resolution ([`with_resolution`](Self::with_resolution)) it is scaled to the
    /// working camera's size (triangle filter, widened with the factor: area-averaging).
    pub fn load_image(&self, view: &str) -> Result<RgbImage> {
        let (work, k) = self.cameras(view)?;
        let path = self.image_path(view);
        let img = decode_image(&path)?;
        if img.dimensions() != (k.width, k.height) {
            return Err(StoreError::invalid(
                &path,
                format!(
                    "image is {}x{}, expected {}x{} from the camera of view {view} in sparse/0",
                    img.width(),
                    img.height(),
                    k.width,
                    k.height
                ),
            ));
        }
        if (work.width, work.height) != (k.width, k.height) {
            return Ok(image::imageops::resize(
                &img,
                work.width,
                work.height,
                image::imageops::FilterType::Triangle,
            ));
        }
        Ok(img)
    }

    /// Reads `<dir>/<view>.json`, checking it belongs to `view` and has its camera's own size;
    /// returns it at the working size.
    fn read_view_masks(&self, base: &Path, dir: &str, view: &str) -> Result<Option<ViewMasks>> {
        let (work, k) = self.cameras(view)?;
        let path = base.join(dir).join(format!("{view}.json"));
        if !path.exists() {
            return Ok(None);
        }
        let m = ViewMasks::read(&path)?;
        if m.view != view {
            return Err(StoreError::invalid(
                &path,
                format!("holds masks of view {:?}, expected {view:?}", m.view),
            ));
        }
        if (m.width, m.height) != (k.width, k.height) {
            return Err(StoreError::invalid(
                &path,
                format!(
                    "masks are {}x{}, expected {}x{} from the camera of view {view}",
                    m.width, m.height, k.width, k.height
                ),
            ));
        }
        self.resample(&m, work).map(Some)
    }

    /// Instance masks of `view`: `masks/<view>.json`, else the release layout's PNG masks
    /// converted, else `None`.
    pub fn masks(&self, view: &str) -> Result<Option<ViewMasks>> {
        if let Some(m) = self.read_view_masks(&self.masks_root, "masks", view)? {
            return Ok(Some(m));
        }
        let Some(files) = self.release_masks.get(view) else {
            return Ok(None);
        };
        let (work, k) = self.cameras(view)?;
        let mut instances = Vec::with_capacity(files.len());
        for (nnn, path) in files {
            let img = image::ImageReader::open(path)
                .map_err(|e| StoreError::io(path, "cannot open mask", e))?
                .with_guessed_format()
                .map_err(|e| StoreError::io(path, "cannot read mask", e))?
                .decode()
                .map_err(|err| StoreError::Image { path: path.clone(), err })?
                .into_luma16();
            if img.dimensions() != (k.width, k.height) {
                return Err(StoreError::invalid(
                    path,
                    format!(
                        "mask is {}x{}, expected {}x{} of view {view}",
                        img.width(),
                        img.height(),
                        k.width,
                        k.height
                    ),
                ));
            }
            let rle = Rle::from_fn(k.width, k.height, |x, y| img.get_pixel(x, y)[0] > 0);
            instances.push(Instance::from_rle(nnn + 1, rle, 1.0));
        }
        let m = ViewMasks { view: view.to_string(), width: k.width, height: k.height, instances };
        self.resample(&m, work).map(Some)
    }

    /// The detector's recall-oriented instances of `view` (`masks/weight/<view>.json`, written
    /// by the classical detector: a superset of `masks/<view>.json` down to a lower region
    /// score), which weight the training loss; `None` when absent.
    pub fn weight_masks(&self, view: &str) -> Result<Option<ViewMasks>> {
        self.read_view_masks(&self.masks_root, WEIGHT_MASKS_DIR, view)
    }

    /// Ground-truth masks of `view` (`gt/masks/<view>.json`), `None` when absent.
    pub fn gt_masks(&self, view: &str) -> Result<Option<ViewMasks>> {
        self.read_view_masks(&self.root, "gt/masks", view)
    }

    /// Ground-truth heads (`gt/heads.csv`), `None` when absent.
    pub fn gt_heads(&self) -> Result<Option<Vec<HeadRecord>>> {
        let p = self.root.join("gt/heads.csv");
        if !p.exists() {
            return Ok(None);
        }
        read_heads_csv(&p).map(Some)
    }

    /// Ground-truth surface samples of head `id` (`gt/heads/<id>.ply`), `None` when absent.
    pub fn gt_head_samples(&self, id: u32) -> Result<Option<Vec<[f32; 3]>>> {
        let p = self.root.join("gt/heads").join(format!("{id}.ply"));
        if !p.exists() {
            return Ok(None);
        }
        read_ply_points(&p).map(Some)
    }
}

/// Finds `masks/<img>_<NNN>.png` files and groups them by view (see the module doc).
fn index_release_masks(
    dir: &Path,
    views: &[View],
    image_names: &[String],
) -> Result<BTreeMap<String, Vec<(u32, PathBuf)>>> {
    let mut out: BTreeMap<String, Vec<(u32, PathBuf)>> = BTreeMap::new();
    if !dir.is_dir() {
        return Ok(out);
    }
    // `<img>` may be the view name (file stem) or the image's file name with extension.
    let mut by_img: BTreeMap<String, &str> = BTreeMap::new();
    for (v, name) in views.iter().zip(image_names) {
        by_img.insert(v.name.clone(), &v.name);
        if let Some(f) = Path::new(name).file_name() {
            by_img.insert(f.to_string_lossy().into_owned(), &v.name);
        }
    }
    let entries = std::fs::read_dir(dir).map_err(|e| StoreError::io(dir, "cannot list folder", e))?;
    let mut files = Vec::new();
    for e in entries {
        let e = e.map_err(|e| StoreError::io(dir, "cannot list folder", e))?;
        files.push(e.path());
    }
    files.sort();
    for path in files {
        let is_png = path.extension().is_some_and(|x| x.eq_ignore_ascii_case("png"));
        if !is_png || !path.is_file() {
            continue;
        }
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let parsed = stem.rsplit_once('_').and_then(|(img, nnn)| {
            let n = (!nnn.is_empty() && nnn.bytes().all(|b| b.is_ascii_digit()))
                .then(|| nnn.parse::<u32>().ok())??;
            by_img.get(img).map(|v| (v.to_string(), n))
        });
        match parsed {
            Some((view, n)) => {
                let list = out.entry(view.clone()).or_default();
                if list.iter().any(|(m, _)| *m == n) {
                    return Err(StoreError::invalid(&path, format!("a second mask {n} for view {view}")));
                }
                list.push((n, path));
            }
            None => {
                tracing::warn!(path = %path.display(), "mask PNG matches no <image>_<NNN>.png of the model; skipped")
            }
        }
    }
    for list in out.values_mut() {
        list.sort_by_key(|(n, _)| *n);
    }
    Ok(out)
}

/// Decodes the image file `path` as 8-bit RGB, its format guessed from its bytes (what
/// [`Dataset::load_image`] reads views with).
pub fn decode_image(path: &Path) -> Result<RgbImage> {
    Ok(image::ImageReader::open(path)
        .map_err(|e| StoreError::io(path, "cannot open image", e))?
        .with_guessed_format()
        .map_err(|e| StoreError::io(path, "cannot read image", e))?
        .decode()
        .map_err(|err| StoreError::Image { path: path.to_path_buf(), err })?
        .into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{view_name, Intrinsics, Pose};
    use crate::store::heads::HEADS_CSV_HEADER;
    use crate::store::plot::{Bounds, RowInfo};
    use nalgebra::Vector3;
    use std::fs;

    const W: u32 = 8;
    const H: u32 = 6;

    fn views() -> Vec<View> {
        let k = Intrinsics::from_hfov(W, H, 60.0);
        (1..=3u32)
            .map(|c| {
                let pose =
                    Pose::look_at(Vector3::new(0.1 * c as f64, 0.0, 1.5), Vector3::zeros(), Vector3::y());
                View { name: view_name(1, c), camera: c, position: 1, intrinsics: k, pose }
            })
            .collect()
    }

    fn image(seed: u8) -> RgbImage {
        RgbImage::from_fn(W, H, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, seed]))
    }

    fn labels(shift: u32) -> Vec<u32> {
        (0..W * H)
            .map(|i| if (i % W + shift).is_multiple_of(3) && i / W > 1 { 1 + (i % W) / 4 } else { 0 })
            .collect()
    }

    fn plot() -> PlotInfo {
        PlotInfo {
            plot_id: "demo".into(),
            bounds: Bounds { min: [0.0, 0.0, 0.0], max: [1.0, 1.0, 1.0] },
            rows: vec![RowInfo { index: 1, genotype: "A".into(), x_range: [0.0, 0.5] }],
        }
    }

    fn heads() -> Vec<HeadRecord> {
        vec![HeadRecord {
            id: 1,
            row: 1,
            genotype: "A".into(),
            centre: [0.2, 0.3, 0.7],
            length_cm: Some(9.5),
            width_cm: None,
            volume_cm3: Some(4.25),
            curvature: Some(1.01),
            inclination_deg: Some(10.0),
            n_points: 100,
            n_views: 3,
        }]
    }

    #[test]
    fn a_dataset_worked_at_half_resolution_scales_cameras_images_and_masks_once_when_read() {
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path());
        let full = Dataset::open(dir.path()).unwrap();
        let half = full.clone().with_resolution(Resolution::new(2.0, None).unwrap());
        assert!(half.is_scaled() && !full.is_scaled());
        let (v, k) = (half.views[0].clone(), full.views[0].intrinsics);
        assert_eq!((v.intrinsics.width, v.intrinsics.height), (W / 2, H / 2));
        assert_eq!(v.intrinsics.fx, k.fx / 2.0);
        assert_eq!(v.intrinsics.cx, k.cx / 2.0);
        assert_eq!(half.native_intrinsics(&v.name), Some(k));
        // The image: each pixel the mean of its 2x2 block (a triangle filter widened by 2).
        let img = half.load_image(&v.name).unwrap();
        assert_eq!(img.dimensions(), (W / 2, H / 2));
        let src = full.load_image(&v.name).unwrap();
        let mean = |x: u32, y: u32, c: usize| {
            (0..4).map(|i| f64::from(src.get_pixel(2 * x + i % 2, 2 * y + i / 2)[c])).sum::<f64>() / 4.0
        };
        for (x, y) in [(1, 1), (2, 1)] {
            for c in 0..3 {
                let got = f64::from(img.get_pixel(x, y)[c]);
                assert!(
                    (got - mean(x, y, c)).abs() <= 16.0,
                    "({x}, {y}) channel {c}: {got} vs {}",
                    mean(x, y, c)
                );
            }
        }
        // Masks are read at the working size and go back to the file's own size.
        let m = half.masks(&v.name).unwrap().unwrap();
        assert_eq!((m.width, m.height), (W / 2, H / 2));
        let back = half.masks_to_native(&m).unwrap();
        assert_eq!((back.width, back.height), (W, H));
        let gt = half.gt_masks(&v.name).unwrap().unwrap();
        assert_eq!((gt.width, gt.height), (W / 2, H / 2));
        assert_eq!(half.masks_to_working(&back).unwrap(), m, "working -> native -> working is stable");
        // Back at full resolution nothing is scaled.
        let again = half.with_resolution(Resolution::FULL);
        assert_eq!(again.views[0].intrinsics, k);
        assert_eq!(again.load_image(&v.name).unwrap(), src);
    }

    /// Writes a complete synthetic dataset into `root`.
    fn write_dataset(root: &Path) {
        let w = DatasetWriter::create(root).unwrap();
        let vs = views();
        for (i, v) in vs.iter().enumerate() {
            w.write_image(&v.name, &image(i as u8)).unwrap();
            w.write_masks(&ViewMasks::from_labels(&v.name, W, H, &labels(i as u32))).unwrap();
            w.write_gt_masks(&ViewMasks::from_labels(&v.name, W, H, &labels(i as u32 + 1))).unwrap();
        }
        let pts = [Point3D { id: 1, xyz: [0.1, 0.2, 0.3], rgb: [1, 2, 3], error: 0.5 }];
        w.write_cameras(&vs, &pts).unwrap();
        w.write_plot(&plot()).unwrap();
        w.write_gt_heads(&heads()).unwrap();
        w.write_gt_head_samples(1, &[[0.1, 0.2, 0.3], [0.15, 0.25, 0.35]]).unwrap();
        w.write_json("metrics/extra.json", &serde_json::json!({"a": 1})).unwrap();
    }

    /// Every file under `root` with its bytes, sorted by relative path.
    fn tree(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    out.push((p.strip_prefix(root).unwrap().to_path_buf(), fs::read(&p).unwrap()));
                }
            }
        }
        out.sort();
        out
    }

    #[test]
    fn written_dataset_opens_with_everything_back() {
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path());
        let ds = Dataset::open(dir.path()).unwrap();
        let vs = views();
        assert_eq!(ds.views.len(), 3);
        for (a, b) in vs.iter().zip(&ds.views) {
            assert_eq!(
                (&a.name, a.camera, a.position, a.intrinsics),
                (&b.name, b.camera, b.position, b.intrinsics)
            );
            assert!((a.pose.rotation.matrix() - b.pose.rotation.matrix()).abs().max() < 1e-14);
            assert_eq!(a.pose.translation, b.pose.translation);
        }
        assert_eq!(ds.points3d.len(), 1);
        assert_eq!(ds.plot, Some(plot()));
        assert_eq!(ds.image_path("p1_c02"), dir.path().join("images/p1_c02.png"));
        assert_eq!(ds.load_image("p1_c02").unwrap(), image(1));
        for (i, v) in vs.iter().enumerate() {
            assert_eq!(
                ds.masks(&v.name).unwrap(),
                Some(ViewMasks::from_labels(&v.name, W, H, &labels(i as u32)))
            );
            assert_eq!(
                ds.gt_masks(&v.name).unwrap(),
                Some(ViewMasks::from_labels(&v.name, W, H, &labels(i as u32 + 1)))
            );
        }
        assert_eq!(ds.gt_heads().unwrap(), Some(heads()));
        assert_eq!(ds.gt_head_samples(1).unwrap(), Some(vec![[0.1, 0.2, 0.3], [0.15, 0.25, 0.35]]));
        assert_eq!(ds.gt_head_samples(2).unwrap(), None);
        let csv = fs::read_to_string(dir.path().join("gt/heads.csv")).unwrap();
        assert!(csv.starts_with(HEADS_CSV_HEADER));
        let tj = crate::geometry::nerfstudio::read_transforms(dir.path().join("transforms.json")).unwrap();
        assert_eq!(tj.len(), 3);
        assert!((tj[2].pose.centre() - vs[2].pose.centre()).norm() < 1e-12);
    }

    #[test]
    fn dataset_output_is_byte_deterministic() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        write_dataset(a.path());
        write_dataset(b.path());
        let (ta, tb) = (tree(a.path()), tree(b.path()));
        assert_eq!(ta.len(), 17, "{:?}", ta.iter().map(|t| &t.0).collect::<Vec<_>>());
        assert_eq!(ta, tb);
    }

    #[test]
    fn optional_parts_are_none_when_absent() {
        let dir = tempfile::tempdir().unwrap();
        let w = DatasetWriter::create(dir.path()).unwrap();
        w.write_cameras(&views(), &[]).unwrap();
        for v in views() {
            w.write_image(&v.name, &image(0)).unwrap();
        }
        let ds = Dataset::open(dir.path()).unwrap();
        assert_eq!(ds.plot, None);
        assert!(ds.points3d.is_empty());
        assert_eq!(ds.masks("p1_c01").unwrap(), None);
        assert_eq!(ds.gt_masks("p1_c01").unwrap(), None);
        assert_eq!(ds.gt_heads().unwrap(), None);
        let msg = ds.masks("p9_c01").unwrap_err().to_string();
        assert!(msg.contains("no view named \"p9_c01\""), "{msg}");
    }

    /// A tiny folder in the paper's release layout: JPEG-free but with foreign names, a binary
    /// model and per-instance PNG masks.
    #[test]
    fn release_layout_is_imported() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let k = Intrinsics::from_hfov(W, H, 50.0);
        let names = ["FPWW036_0001", "FPWW036_0002"];
        let vs: Vec<View> = names
            .iter()
            .enumerate()
            .map(|(i, n)| View {
                name: n.to_string(),
                camera: 0,
                position: 0,
                intrinsics: k,
                pose: Pose::look_at(Vector3::new(i as f64 * 0.25, 0.0, 1.5), Vector3::zeros(), Vector3::y()),
            })
            .collect();
        let model = ColmapModel {
            views: vs.clone(),
            image_names: names.iter().map(|n| format!("{n}.PNG")).collect(),
            points: vec![],
        };
        model.write_binary(root.join("sparse/0")).unwrap();
        fs::create_dir_all(root.join("images")).unwrap();
        fs::create_dir_all(root.join("masks")).unwrap();
        for n in names {
            image(3).save_with_format(root.join(format!("images/{n}.PNG")), image::ImageFormat::Png).unwrap();
        }
        let square = |x0: u32, y0: u32| {
            image::GrayImage::from_fn(W, H, |x, y| {
                image::Luma([if (x0..x0 + 2).contains(&x) && (y0..y0 + 3).contains(&y) { 255 } else { 0 }])
            })
        };
        square(1, 1).save(root.join("masks/FPWW036_0001_000.png")).unwrap();
        square(4, 2).save(root.join("masks/FPWW036_0001_002.png")).unwrap();
        square(0, 0).save(root.join("masks/FPWW036_0002.PNG_000.png")).unwrap();
        square(0, 0).save(root.join("masks/unrelated_001.png")).unwrap();
        fs::write(root.join("masks/notes.txt"), "ignored").unwrap();

        let ds = Dataset::open(root).unwrap();
        let got: Vec<_> = ds.views.iter().map(|v| (v.name.as_str(), v.camera, v.position)).collect();
        assert_eq!(got, [("FPWW036_0001", 1, 1), ("FPWW036_0002", 2, 1)], "sequential camera numbers");
        assert_eq!(ds.load_image("FPWW036_0002").unwrap(), image(3));
        let m = ds.masks("FPWW036_0001").unwrap().unwrap();
        assert_eq!((m.view.as_str(), m.width, m.height), ("FPWW036_0001", W, H));
        let ids: Vec<u32> = m.instances.iter().map(|i| i.id).collect();
        assert_eq!(ids, [1, 3]);
        let expect = Rle::from_fn(W, H, |x, y| (1..3).contains(&x) && (1..4).contains(&y));
        assert_eq!(m.instances[0].segmentation, expect);
        assert_eq!(
            (m.instances[0].area, m.instances[0].bbox, m.instances[0].score),
            (6, [1.0, 1.0, 2.0, 3.0], 1.0)
        );
        assert_eq!(m.instances[1].bbox, [4.0, 2.0, 2.0, 3.0]);
        let m2 = ds.masks("FPWW036_0002").unwrap().unwrap();
        assert_eq!(m2.instances.len(), 1);
        assert_eq!(m2.instances[0].bbox, [0.0, 0.0, 2.0, 3.0]);

        // A JSON file for the view takes precedence over its PNG masks.
        let json = ViewMasks::from_labels("FPWW036_0001", W, H, &vec![0; (W * H) as usize]);
        DatasetWriter::create(root).unwrap().write_masks(&json).unwrap();
        assert_eq!(Dataset::open(root).unwrap().masks("FPWW036_0001").unwrap(), Some(json));

        // A mask of the wrong size is an error naming the file.
        image::GrayImage::new(3, 3).save(root.join("masks/FPWW036_0002_001.png")).unwrap();
        let msg = Dataset::open(root).unwrap().masks("FPWW036_0002").unwrap_err().to_string();
        assert!(msg.contains("FPWW036_0002_001.png: mask is 3x3, expected 8x6"), "{msg}");
    }

    fn assert_err(result: Result<impl std::fmt::Debug>, fragments: &[&str]) {
        let msg = result.unwrap_err().to_string();
        for f in fragments {
            assert!(msg.contains(f), "expected {f:?} in {msg:?}");
        }
        assert!(!msg.contains('\n'), "{msg:?}");
    }

    #[test]
    fn bad_dataset_folders_give_one_line_errors_naming_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        assert_err(Dataset::open(root.join("nope")), &["nope", "does not exist"]);
        fs::create_dir_all(root.join("images")).unwrap();
        assert_err(Dataset::open(root), &["sparse/0", "missing: a dataset needs a COLMAP model"]);
        write_dataset(root);

        fs::remove_file(root.join("images/p1_c03.png")).unwrap();
        assert_err(Dataset::open(root), &["images/p1_c03.png", "missing: image of view p1_c03"]);

        fs::write(root.join("images/p1_c03.png"), b"not a png").unwrap();
        let ds = Dataset::open(root).unwrap();
        assert_err(ds.load_image("p1_c03"), &["images/p1_c03.png", "cannot decode image"]);

        RgbImage::new(5, 5).save(root.join("images/p1_c03.png")).unwrap();
        assert_err(ds.load_image("p1_c03"), &["images/p1_c03.png", "image is 5x5, expected 8x6"]);

        fs::write(root.join("masks/p1_c02.json"), b"{\"view\": 3").unwrap();
        assert_err(ds.masks("p1_c02"), &["masks/p1_c02.json", "malformed JSON"]);
        fs::copy(root.join("masks/p1_c01.json"), root.join("masks/p1_c02.json")).unwrap();
        assert_err(
            ds.masks("p1_c02"),
            &["masks/p1_c02.json", "holds masks of view \"p1_c01\", expected \"p1_c02\""],
        );

        fs::write(root.join("gt/heads.csv"), "id,row\n").unwrap();
        assert_err(ds.gt_heads(), &["gt/heads.csv line 1", "expected header"]);

        fs::write(root.join("plot.json"), b"[]").unwrap();
        assert_err(Dataset::open(root), &["plot.json", "malformed JSON"]);
        fs::remove_file(root.join("plot.json")).unwrap();

        fs::write(root.join("sparse/0/cameras.txt"), "1 PINHOLE 8 6 1 1\n").unwrap();
        assert_err(
            Dataset::open(root),
            &["sparse/0/cameras.txt line 1", "expected 8 fields for PINHOLE, found 6"],
        );
    }

    #[test]
    fn writer_rejects_bad_names_and_paths() {
        let dir = tempfile::tempdir().unwrap();
        let w = DatasetWriter::create(dir.path()).unwrap();
        assert_err(w.write_image("../x", &image(0)), &["view name \"../x\""]);
        assert_err(w.write_json("../escape.json", &1), &["without `..`"]);
        assert_err(w.write_json("/abs.json", &1), &["without `..`"]);
        let mut vs = views();
        vs[1].name = vs[0].name.clone();
        assert_err(w.write_cameras(&vs, &[]), &["view name p1_c01 appears twice"]);
        let file = dir.path().join("file");
        fs::write(&file, b"x").unwrap();
        assert_err(DatasetWriter::create(&file), &["the path is a file"]);
    }
}
