//! The replay camera: a [`Camera`] that serves recorded images — one camera's views of a
//! dataset folder (`<dataset>/images/p<position>_c<camera>.png`, e.g. `p1_c03.png`) in
//! position order, or an explicit list of image files — one image per software trigger.
//!
//! Images are decoded at `grab`, converted to 8-bit RGB, cut to the ROI and converted to the
//! configured pixel format. Exposure and gain are accepted and have no effect on recorded
//! images. Hardware triggering is `NotSupported`; once every image has been triggered,
//! `trigger` and `grab` return `EndOfData`. An image that cannot be decoded is reported as an
//! `Incomplete` frame, so one damaged file costs one view, not the camera.

use std::collections::{BTreeMap, VecDeque};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::camera::{
    Camera, CameraConfig, CameraInfo, Frame, FrameData, PixelFormat, Roi, StreamStats, TriggerMode,
};
use crate::clock::Clock;
use crate::error::HalError;

/// One recorded image a replay camera serves.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReplayView {
    /// The image file.
    pub path: PathBuf,
    /// Rig position from the view name (`p<position>_c<camera>`); `None` for listed files.
    pub position: Option<u32>,
}

pub use wheat3dgs_core::geometry::parse_view_name;

/// The views of every camera in `<dataset>/images/`, by camera number, each in position
/// order. Files whose stem is not a view name or that are not `.png` are ignored.
/// `InvalidConfig` when the folder is missing or unreadable, or one position has two images
/// of the same camera.
pub fn dataset_views(dataset: &Path) -> Result<BTreeMap<u32, Vec<ReplayView>>, HalError> {
    if !dataset.is_dir() {
        return Err(HalError::invalid_config(format!(
            "replay dataset {} is not a folder",
            dataset.display()
        )));
    }
    let images = dataset.join("images");
    if !images.is_dir() {
        return Err(HalError::invalid_config(format!(
            "replay dataset {} has no images/ folder (expected images/p<position>_c<camera>.png)",
            dataset.display()
        )));
    }
    let entries = std::fs::read_dir(&images)
        .map_err(|e| HalError::invalid_config(format!("cannot list {}", images.display())).with_source(e))?;
    let mut by_camera: BTreeMap<u32, BTreeMap<u32, PathBuf>> = BTreeMap::new();
    for entry in entries {
        let entry = entry.map_err(|e| {
            HalError::invalid_config(format!("cannot list {}", images.display())).with_source(e)
        })?;
        let path = entry.path();
        let is_png = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("png"));
        let view = path.file_stem().and_then(|s| s.to_str()).and_then(parse_view_name);
        let (Some((position, camera)), true) = (view, is_png) else {
            continue;
        };
        if let Some(other) = by_camera.entry(camera).or_default().insert(position, path.clone()) {
            return Err(HalError::invalid_config(format!(
                "replay dataset {}: {} and {} are both position {position} of camera {camera}",
                dataset.display(),
                other.display(),
                path.display()
            )));
        }
    }
    Ok(by_camera
        .into_iter()
        .map(|(camera, views)| {
            let list = views
                .into_iter()
                .map(|(position, path)| ReplayView { path, position: Some(position) })
                .collect();
            (camera, list)
        })
        .collect())
}

/// A camera that replays recorded images; see the module docs.
pub struct ReplayCamera {
    info: CameraInfo,
    config: CameraConfig,
    roi: Roi,
    clock: Arc<dyn Clock>,
    views: Vec<ReplayView>,
    next_view: usize,
    armed: Option<TriggerMode>,
    pending: VecDeque<usize>,
    stats: StreamStats,
}

impl fmt::Debug for ReplayCamera {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ReplayCamera")
            .field("id", &self.info.id)
            .field("views", &self.views.len())
            .field("next_view", &self.next_view)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl ReplayCamera {
    /// Camera number `camera` of `dataset`: serves `images/p<position>_c<camera:02>.png` in
    /// position order; its id is `c<camera:02>`. `InvalidConfig` naming the cameras found when
    /// the dataset has no image of `camera`.
    pub fn from_dataset(dataset: &Path, camera: u32, clock: Arc<dyn Clock>) -> Result<Self, HalError> {
        let mut all = dataset_views(dataset)?;
        let Some(views) = all.remove(&camera) else {
            let found: Vec<String> = all.keys().map(ToString::to_string).collect();
            let found = if found.is_empty() { "none".to_string() } else { found.join(", ") };
            return Err(HalError::invalid_config(format!(
                "replay dataset {} has no images of camera {camera} (expected images/p<position>_c{camera:02}.png); cameras found: {found}",
                dataset.display()
            )));
        };
        let serial = format!("{}#c{camera:02}", dataset.display());
        Self::with_views(&format!("c{camera:02}"), serial, views, clock)
    }

    /// A camera `id` serving `files` in the given order. `InvalidConfig` for an empty list, a
    /// missing file, or images of different sizes.
    pub fn from_files(id: &str, files: Vec<PathBuf>, clock: Arc<dyn Clock>) -> Result<Self, HalError> {
        let views = files.into_iter().map(|path| ReplayView { path, position: None }).collect();
        Self::with_views(id, format!("replay:{id}"), views, clock)
    }

    fn with_views(
        id: &str,
        serial: String,
        views: Vec<ReplayView>,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, HalError> {
        if views.is_empty() {
            return Err(HalError::invalid_config(format!("replay camera {id}: no image files given")));
        }
        // Sizes come from the PNG headers; files whose header cannot be read are kept and
        // will fail at grab as incomplete frames.
        let mut size: Option<((u32, u32), &Path)> = None;
        for v in &views {
            if !v.path.is_file() {
                return Err(HalError::invalid_config(format!(
                    "replay camera {id}: image {} does not exist",
                    v.path.display()
                )));
            }
            let Ok(dims) = image::image_dimensions(&v.path) else {
                continue;
            };
            match size {
                None => size = Some((dims, &v.path)),
                Some((first, first_path)) if first != dims => {
                    return Err(HalError::invalid_config(format!(
                        "replay camera {id}: {} is {}x{} but {} is {}x{}; one camera serves one size",
                        first_path.display(),
                        first.0,
                        first.1,
                        v.path.display(),
                        dims.0,
                        dims.1
                    )));
                }
                Some(_) => {}
            }
        }
        let Some(((width, height), _)) = size else {
            return Err(HalError::invalid_config(format!(
                "replay camera {id}: none of its {} images is a readable PNG (first: {})",
                views.len(),
                views[0].path.display()
            )));
        };
        let info = CameraInfo {
            id: id.to_string(),
            serial,
            vendor: "wheat3dgs".to_string(),
            model: "replay camera".to_string(),
            width,
            height,
            pixel_formats: vec![PixelFormat::Rgb8, PixelFormat::Mono8],
            exposure_range_us: (0.0, f64::MAX),
            gain_range_db: (f64::MIN, f64::MAX),
            trigger_lines: Vec::new(),
        };
        let config = CameraConfig::default();
        let roi = info.check_config(&config)?;
        Ok(ReplayCamera {
            info,
            config,
            roi,
            clock,
            views,
            next_view: 0,
            armed: None,
            pending: VecDeque::new(),
            stats: StreamStats::default(),
        })
    }

    /// The images served, in order.
    pub fn views(&self) -> &[ReplayView] {
        &self.views
    }

    /// Images not yet triggered.
    pub fn remaining(&self) -> usize {
        self.views.len() - self.next_view
    }

    fn end_of_data(&self) -> HalError {
        HalError::end_of_data(format!(
            "replay camera {}: all {} images have been served",
            self.info.id,
            self.views.len()
        ))
    }

    fn load(&self, index: usize) -> Result<FrameData, HalError> {
        let path = &self.views[index].path;
        let id = &self.info.id;
        let decoded = image::open(path).map_err(|e| {
            HalError::incomplete(format!("replay camera {id}: cannot decode {}", path.display()))
                .with_source(e)
        })?;
        let rgb = FrameData::from_rgb_image(decoded.to_rgb8());
        if (rgb.width, rgb.height) != (self.info.width, self.info.height) {
            return Err(HalError::incomplete(format!(
                "replay camera {id}: {} is {}x{}, expected {}x{}",
                path.display(),
                rgb.width,
                rgb.height,
                self.info.width,
                self.info.height
            )));
        }
        rgb.crop(self.roi)?.to_format(self.config.pixel_format)
    }
}

impl Camera for ReplayCamera {
    fn info(&self) -> &CameraInfo {
        &self.info
    }

    fn config(&self) -> &CameraConfig {
        &self.config
    }

    fn configure(&mut self, config: &CameraConfig) -> Result<(), HalError> {
        let roi = self.info.check_config(config)?;
        if self.armed.is_some() && (roi != self.roi || config.pixel_format != self.config.pixel_format) {
            return Err(HalError::invalid_config(format!(
                "replay camera {}: pixel format and ROI cannot change while armed; disarm first",
                self.info.id
            )));
        }
        self.config = config.clone();
        self.roi = roi;
        Ok(())
    }

    fn arm(&mut self, mode: TriggerMode) -> Result<(), HalError> {
        if let TriggerMode::Hardware { line } = mode {
            return Err(HalError::not_supported(format!(
                "replay camera {} has no hardware trigger input (asked for line {line}); use software triggering",
                self.info.id
            )));
        }
        self.armed = Some(mode);
        self.pending.clear();
        Ok(())
    }

    fn disarm(&mut self) -> Result<(), HalError> {
        self.armed = None;
        self.pending.clear();
        Ok(())
    }

    fn trigger(&mut self) -> Result<(), HalError> {
        if self.armed != Some(TriggerMode::Software) {
            return Err(HalError::invalid_config(format!(
                "replay camera {}: trigger() needs arm(TriggerMode::Software) first",
                self.info.id
            )));
        }
        if self.next_view >= self.views.len() {
            return Err(self.end_of_data());
        }
        self.pending.push_back(self.next_view);
        self.next_view += 1;
        self.stats.triggers += 1;
        Ok(())
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame, HalError> {
        if self.armed.is_none() {
            return Err(HalError::invalid_config(format!(
                "replay camera {}: grab() needs arm() first",
                self.info.id
            )));
        }
        let Some(index) = self.pending.pop_front() else {
            if self.next_view >= self.views.len() {
                return Err(self.end_of_data());
            }
            self.clock.sleep(timeout);
            self.stats.timeouts += 1;
            return Err(HalError::timeout(format!(
                "replay camera {}: no frame within {} ms (nothing triggered)",
                self.info.id,
                timeout.as_secs_f64() * 1e3
            )));
        };
        let image = match self.load(index) {
            Ok(image) => image,
            Err(e) => {
                self.stats.incomplete += 1;
                return Err(e);
            }
        };
        self.stats.frames_delivered += 1;
        Ok(Frame {
            sequence: index as u64,
            device_timestamp_ns: None,
            host_timestamp: self.clock.now(),
            checksum: None,
            image,
        })
    }

    fn is_connected(&self) -> bool {
        true
    }

    fn stats(&self) -> StreamStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;
    use crate::error::ErrorKind;
    use std::error::Error as _;

    const TIMEOUT: Duration = Duration::from_millis(100);

    fn clock() -> Arc<dyn Clock> {
        Arc::new(ManualClock::new(Duration::from_secs(1)))
    }

    /// A 4x3 PNG whose every pixel is `[tag, 10, 20]`.
    fn write_png(path: &Path, tag: u8, w: u32, h: u32) {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([tag, 10, 20]));
        img.save(path).expect("write test png");
    }

    /// A dataset with cameras 1 and 3 at positions 1, 2, 10 (tag = 10 * position + camera),
    /// plus files that are not views.
    fn dataset() -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("temp dir");
        let images = dir.path().join("images");
        std::fs::create_dir(&images).expect("images dir");
        for p in [10, 2, 1] {
            for c in [1, 3] {
                write_png(&images.join(format!("p{p}_c{c:02}.png")), (10 * p + c) as u8, 4, 3);
            }
        }
        write_png(&images.join("preview.png"), 0, 4, 3);
        std::fs::write(images.join("p1_c01.txt"), "not an image").expect("write");
        dir
    }

    fn grab_tags(cam: &mut ReplayCamera) -> Vec<Result<u8, ErrorKind>> {
        (0..4)
            .map(|_| {
                cam.trigger().map_err(|e| e.kind())?;
                cam.grab(TIMEOUT).map(|f| f.image.data[0]).map_err(|e| e.kind())
            })
            .collect()
    }

    #[test]
    fn view_names_parse_strictly() {
        assert_eq!(parse_view_name("p2_c07"), Some((2, 7)));
        assert_eq!(parse_view_name("p10_c3"), Some((10, 3)));
        for bad in ["img_0001", "p_c01", "p1_c", "p+1_c01", "p1_c01x", "q1_c01"] {
            assert_eq!(parse_view_name(bad), None, "{bad}");
        }
    }

    #[test]
    fn dataset_camera_serves_its_views_in_position_order_then_end_of_data() {
        let dir = dataset();
        let mut cam = ReplayCamera::from_dataset(dir.path(), 3, clock()).expect("camera 3");
        assert_eq!(cam.info().id, "c03");
        assert_eq!((cam.info().width, cam.info().height), (4, 3));
        let positions: Vec<Option<u32>> = cam.views().iter().map(|v| v.position).collect();
        assert_eq!(positions, [Some(1), Some(2), Some(10)], "numeric, not lexical, order");
        cam.arm(TriggerMode::Software).expect("arm");
        assert_eq!(cam.remaining(), 3);
        cam.trigger().expect("trigger");
        let f = cam.grab(TIMEOUT).expect("frame");
        assert_eq!((f.sequence, f.image.width, f.image.height), (0, 4, 3));
        assert_eq!(f.image.format, PixelFormat::Rgb8);
        assert_eq!(&f.image.data[..3], &[13, 10, 20]);
        f.verify().expect("intact");
        assert_eq!(
            grab_tags(&mut cam),
            [Ok(23), Ok(103), Err(ErrorKind::EndOfData), Err(ErrorKind::EndOfData)]
        );
        let e = cam.grab(TIMEOUT).expect_err("end");
        assert_eq!(e.kind(), ErrorKind::EndOfData);
        assert_eq!(e.message(), "replay camera c03: all 3 images have been served");
        assert_eq!(cam.stats().frames_delivered, 3);
    }

    #[test]
    fn roi_and_mono8_apply_to_replayed_images() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("a.png");
        let mut img = image::RgbImage::new(4, 3);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([(10 * y + x) as u8, 0, 0]);
        }
        img.save(&path).expect("save");
        let mut cam = ReplayCamera::from_files("cam", vec![path], clock()).expect("camera");
        let cfg = CameraConfig {
            pixel_format: PixelFormat::Mono8,
            roi: Some(Roi { x: 1, y: 1, width: 2, height: 2 }),
            exposure_us: 123.0,
            gain_db: 6.0,
        };
        cam.configure(&cfg).expect("replay accepts any exposure and gain");
        cam.arm(TriggerMode::Software).expect("arm");
        cam.trigger().expect("trigger");
        let f = cam.grab(TIMEOUT).expect("frame");
        assert_eq!((f.image.width, f.image.height, f.image.format), (2, 2, PixelFormat::Mono8));
        // Luma of pure red v is round(0.299 v): 11 -> 3, 12 -> 4, 21 -> 6, 22 -> 7.
        assert_eq!(f.image.data, vec![3, 4, 6, 7]);
    }

    #[test]
    fn listed_files_are_served_in_the_given_order() {
        let dir = dataset();
        let images = dir.path().join("images");
        let files = vec![images.join("p2_c01.png"), images.join("p1_c03.png")];
        let mut cam = ReplayCamera::from_files("x", files, clock()).expect("camera");
        cam.arm(TriggerMode::Software).expect("arm");
        assert_eq!(grab_tags(&mut cam)[..3], [Ok(21), Ok(13), Err(ErrorKind::EndOfData)]);
    }

    #[test]
    fn bad_dataset_folders_give_clear_errors() {
        let dir = dataset();
        let cases: Vec<(PathBuf, u32, &str)> = vec![
            (dir.path().join("nope"), 1, "is not a folder"),
            (dir.path().join("images"), 1, "has no images/ folder"),
            (
                dir.path().to_path_buf(),
                2,
                "has no images of camera 2 (expected images/p<position>_c02.png); cameras found: 1, 3",
            ),
        ];
        for (path, camera, text) in cases {
            let e = ReplayCamera::from_dataset(&path, camera, clock()).expect_err("rejected");
            assert_eq!(e.kind(), ErrorKind::InvalidConfig);
            assert!(e.message().contains(text), "{e}");
            assert!(e.message().contains(&path.display().to_string()), "{e}");
        }
        // p1_c3 and p1_c03 are the same view.
        write_png(&dir.path().join("images/p1_c3.png"), 0, 4, 3);
        let e = ReplayCamera::from_dataset(dir.path(), 3, clock()).expect_err("duplicate");
        assert!(e.message().contains("are both position 1 of camera 3"), "{e}");
    }

    #[test]
    fn bad_file_lists_give_clear_errors() {
        let dir = tempfile::tempdir().expect("temp dir");
        let a = dir.path().join("a.png");
        let b = dir.path().join("b.png");
        write_png(&a, 1, 4, 3);
        write_png(&b, 1, 5, 3);
        let missing = dir.path().join("missing.png");
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"definitely not a png").expect("write");
        let cases: Vec<(Vec<PathBuf>, &str)> = vec![
            (vec![], "no image files given"),
            (vec![a.clone(), missing], "missing.png does not exist"),
            (vec![a.clone(), b], "is 4x3 but"),
            (vec![junk.clone()], "none of its 1 images is a readable PNG"),
        ];
        for (files, text) in cases {
            let e = ReplayCamera::from_files("cam", files, clock()).expect_err("rejected");
            assert_eq!(e.kind(), ErrorKind::InvalidConfig);
            assert!(e.message().contains(text), "{e}");
        }
        // A damaged file among good ones costs one frame, reported as incomplete.
        let mut cam = ReplayCamera::from_files("cam", vec![junk, a], clock()).expect("camera");
        cam.arm(TriggerMode::Software).expect("arm");
        cam.trigger().expect("trigger");
        let e = cam.grab(TIMEOUT).expect_err("undecodable");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().contains("cannot decode") && e.message().contains("junk.png"), "{e}");
        assert!(e.source().is_some(), "decoder error is chained");
        cam.trigger().expect("trigger");
        assert_eq!(cam.grab(TIMEOUT).map(|f| f.sequence).ok(), Some(1));
        assert_eq!(cam.stats().incomplete, 1);
    }

    #[test]
    fn not_supported_and_call_order_paths() {
        let dir = dataset();
        let clk = Arc::new(ManualClock::new(Duration::from_secs(1)));
        let mut cam = ReplayCamera::from_dataset(dir.path(), 1, clk.clone()).expect("camera");
        let e = cam.arm(TriggerMode::Hardware { line: 0 }).expect_err("no lines");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
        assert_eq!(cam.trigger().err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        assert_eq!(cam.grab(TIMEOUT).err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        cam.arm(TriggerMode::Software).expect("arm");
        assert_eq!(cam.grab(TIMEOUT).err().map(|e| e.kind()), Some(ErrorKind::Timeout));
        assert_eq!(clk.now(), Duration::from_secs(1) + TIMEOUT);
        let big = CameraConfig { roi: Some(Roi { x: 0, y: 0, width: 5, height: 3 }), ..Default::default() };
        assert_eq!(cam.configure(&big).err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        assert!(cam.is_connected());
    }
}
