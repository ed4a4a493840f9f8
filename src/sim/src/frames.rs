//! The simulator as the picture source of the HAL's mock cameras.
//!
//! [`SimFrameSource`] implements `wheat3dgs_hal::FrameSource`: when a mock camera `cNN` grabs
//! a frame, it renders camera NN of the simulated rig head at the rig position the application
//! last reported ([`SimFrameSource::set_rig_position`], normally the measured position of the
//! rig's arrival). Frames are the same pixels `write_dataset` writes for that view and seed
//! when the rig stands exactly at the nominal position; a ROI crops, Mono8 converts. A
//! simulated season swaps the scene between nights ([`SimFrameSource::set_scene`]): the rig
//! is the same, the plot has grown.

use std::sync::{Arc, Mutex};

use nalgebra::Vector3;
use wheat3dgs_hal::{FrameData, FrameRequest, FrameSource, HalError};

use super::render::{Renderer, SharedShadow};
use super::scene::Scene;
use super::{rig, Preset};
use wheat3dgs_core::geometry::{view_name, View};

/// Renders mock-camera frames from a simulated scene.
#[derive(Debug)]
pub struct SimFrameSource {
    /// The scene and its sun's shadow map (swapped together).
    scene: Mutex<(Arc<Scene>, SharedShadow)>,
    preset: Preset,
    seed: u64,
    state: Mutex<RigState>,
}

#[derive(Debug, Clone, Copy)]
struct RigState {
    /// Rig head centre in the plot frame, metres.
    position: Vector3<f64>,
    /// 1-based index of the nominal rig position closest to `position` (names the view).
    position_index: u32,
}

impl SimFrameSource {
    /// A source for `scene` (rendered at its preset's resolution) with sensor-noise seed `seed`.
    /// The rig starts at the first nominal position.
    pub fn new(scene: Arc<Scene>, seed: u64) -> Self {
        let shadow = Renderer::new(&scene).shadow();
        let preset = scene.preset;
        let position = rig::rig_positions(&scene.plot)[0];
        Self {
            scene: Mutex::new((scene, shadow)),
            preset,
            seed,
            state: Mutex::new(RigState { position, position_index: 1 }),
        }
    }

    /// The scene frames are rendered from now.
    pub fn scene(&self) -> Arc<Scene> {
        self.scene.lock().unwrap_or_else(|e| e.into_inner()).0.clone()
    }

    /// Renders later frames from `scene` (another night of the same plot: same preset and
    /// layout). The rig position is kept.
    pub fn set_scene(&self, scene: Arc<Scene>) {
        let shadow = Renderer::new(&scene).shadow();
        *self.scene.lock().unwrap_or_else(|e| e.into_inner()) = (scene, shadow);
    }

    /// The mock camera id of rig camera `number` (1-based): `c01` .. `c12`.
    pub fn camera_id(number: u32) -> String {
        format!("c{number:02}")
    }

    /// Moves the simulated rig head (plot frame, metres); later frames are rendered from there.
    pub fn set_rig_position(&self, position: [f64; 3]) {
        let p = Vector3::from(position);
        let nominal = rig::rig_positions(&self.scene().plot);
        let index = (0..nominal.len())
            .min_by(|&a, &b| (nominal[a] - p).norm().total_cmp(&(nominal[b] - p).norm()))
            .map_or(1, |i| i as u32 + 1);
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        *s = RigState { position: p, position_index: index };
    }

    /// The view camera `number` sees with the rig at its current position.
    pub fn view(&self, number: u32) -> Option<View> {
        let s = *self.state.lock().unwrap_or_else(|e| e.into_inner());
        let cam = rig::camera_in_rig(number)?;
        Some(View {
            name: view_name(s.position_index, number),
            camera: number,
            position: s.position_index,
            intrinsics: rig::intrinsics(self.preset),
            pose: cam.compose(&rig::world_to_rig(s.position)),
        })
    }
}

fn parse_camera_id(id: &str) -> Option<u32> {
    id.strip_prefix('c')?.parse().ok()
}

impl FrameSource for SimFrameSource {
    fn render(&self, camera_id: &str, request: &FrameRequest) -> Result<FrameData, HalError> {
        let view = parse_camera_id(camera_id).and_then(|n| self.view(n)).ok_or_else(|| {
            HalError::invalid_config(format!(
                "simulated rig has no camera {camera_id:?}: expected c01..c{:02}",
                rig::N_CAMERAS
            ))
        })?;
        let k = view.intrinsics;
        let roi = request.roi;
        if u64::from(roi.x) + u64::from(roi.width) > u64::from(k.width)
            || u64::from(roi.y) + u64::from(roi.height) > u64::from(k.height)
        {
            return Err(HalError::invalid_config(format!(
                "ROI {}x{}+{}+{} does not fit the simulated {}x{} sensor",
                roi.width, roi.height, roi.x, roi.y, k.width, k.height
            )));
        }
        let (scene, shadow) = self.scene.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let renderer = Renderer::with_shadow(&scene, shadow);
        let frame = FrameData::from_rgb_image(renderer.render(&view, self.seed).rgb);
        let frame = if (roi.x, roi.y, roi.width, roi.height) == (0, 0, k.width, k.height) {
            frame
        } else {
            frame.crop(roi)?
        };
        frame.to_format(request.format)
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use wheat3dgs_hal::{Camera, ErrorKind, ManualClock, MockCamera, MockCameraFaults, PixelFormat, Roi};

    use super::*;
    use crate::render;

    fn camera(source: Arc<SimFrameSource>, number: u32, faults: MockCameraFaults) -> MockCamera {
        let k = rig::intrinsics(Preset::Tiny);
        let id = SimFrameSource::camera_id(number);
        let info = MockCamera::default_info(&id, k.width, k.height);
        MockCamera::new(info, source, faults, Arc::new(ManualClock::new(Duration::ZERO))).unwrap()
    }

    fn grab(cam: &mut MockCamera) -> Result<wheat3dgs_hal::Frame, HalError> {
        cam.arm(wheat3dgs_hal::TriggerMode::Software)?;
        cam.trigger()?;
        cam.grab(Duration::from_millis(500))
    }

    #[test]
    fn mock_camera_frames_are_the_simulated_views() {
        let scene = Arc::new(Scene::generate(Preset::Tiny, 4));
        let source = Arc::new(SimFrameSource::new(scene.clone(), 4));
        let positions = rig::rig_positions(&scene.plot);
        source.set_rig_position(positions[1].into());
        let mut cam = camera(source.clone(), 5, MockCameraFaults::default());
        let frame = grab(&mut cam).unwrap();
        let views = rig::views(Preset::Tiny, &scene.plot);
        let want_view = views.iter().find(|v| v.name == "p2_c05").unwrap();
        let want = render(&scene, want_view, 4).rgb;
        assert_eq!((frame.image.width, frame.image.height), want.dimensions());
        assert!(frame.image.data == want.into_raw(), "frame differs from the dataset view p2_c05");
        assert_eq!(source.view(5).unwrap().name, "p2_c05");
    }

    #[test]
    fn roi_and_mono8_are_honoured_and_bad_ids_rejected() {
        let scene = Arc::new(Scene::generate(Preset::Tiny, 2));
        let source = Arc::new(SimFrameSource::new(scene, 2));
        let req = |roi: Roi, format| FrameRequest {
            sequence: 0,
            trigger_time: Duration::ZERO,
            roi,
            format,
            exposure_us: 1000.0,
            gain_db: 0.0,
        };
        let full = source
            .render("c01", &req(Roi { x: 0, y: 0, width: 160, height: 121 }, PixelFormat::Rgb8))
            .unwrap();
        let crop = source
            .render("c01", &req(Roi { x: 10, y: 20, width: 30, height: 40 }, PixelFormat::Mono8))
            .unwrap();
        assert_eq!((crop.width, crop.height, crop.format), (30, 40, PixelFormat::Mono8));
        assert_eq!(crop.data.len(), 30 * 40);
        let want = full
            .crop(Roi { x: 10, y: 20, width: 30, height: 40 })
            .unwrap()
            .to_format(PixelFormat::Mono8)
            .unwrap();
        assert_eq!(crop.data, want.data);
        let err = source
            .render("c13", &req(Roi { x: 0, y: 0, width: 4, height: 4 }, PixelFormat::Rgb8))
            .unwrap_err();
        assert_eq!(err.kind(), ErrorKind::InvalidConfig);
        let err = source
            .render("c01", &req(Roi { x: 150, y: 0, width: 20, height: 4 }, PixelFormat::Rgb8))
            .unwrap_err();
        assert_eq!(err.kind(), ErrorKind::InvalidConfig);
    }

    #[test]
    fn a_new_night_is_rendered_once_the_scene_is_swapped() {
        let scene = Arc::new(Scene::generate_night(Preset::Tiny, 4, 1));
        let source = Arc::new(SimFrameSource::new(scene.clone(), 4));
        let mut cam = camera(source.clone(), 5, MockCameraFaults::default());
        let views = rig::views(Preset::Tiny, &scene.plot);
        let view = views.iter().find(|v| v.name == "p1_c05").unwrap();
        let before = grab(&mut cam).unwrap();
        assert!(before.image.data == render(&scene, view, 4).rgb.into_raw());
        let later = Arc::new(Scene::generate_night(Preset::Tiny, 4, 12));
        source.set_scene(later.clone());
        assert_eq!(source.scene().night, Some(12));
        let after = grab(&mut cam).unwrap();
        assert!(after.image.data == render(&later, view, 4).rgb.into_raw(), "frame of night 12");
        assert!(after.image.data != before.image.data, "the plot grew between nights 1 and 12");
    }

    #[test]
    fn injected_timeouts_reach_the_simulated_camera() {
        let scene = Arc::new(Scene::generate(Preset::Tiny, 3));
        let source = Arc::new(SimFrameSource::new(scene, 3));
        let faults = MockCameraFaults { timeout_rate: 1.0, ..Default::default() };
        let mut cam = camera(source, 1, faults);
        let err = grab(&mut cam).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::Timeout);
        assert_eq!(cam.stats().timeouts, 1);
    }
}
