//! The rig and its cameras as the daemon drives them: opening them from the config
//! ([`Hardware::open`]), camera supervision (online/offline, paced reconnects) and the capture
//! of one rig position ([`Hardware::capture_position`]): move, settle, arm, fire all cameras
//! together, collect every frame with a timeout and retries, write the images atomically.
//!
//! Everything here is blocking (the HAL is synchronous); the daemon calls it from
//! `spawn_blocking` under an outer timeout, and every HAL wait has its own timeout.

use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use wheat3dgs_hal::{
    Camera, Clock, ErrorKind, Frame, HalError, MockCamera, MockRig, MoveRequest, ReplayCamera, Rig, RigInfo,
    SystemClock, TestPattern, TriggerMode,
};

use crate::config::{CameraBackend, Config, MotionBackend, PlotConfig};
use crate::geometry::{view_name, View};
use crate::publish::{EventPayload, Severity};
use crate::sim::{Preset, Scene, SimFrameSource};
use crate::store::dataset::DatasetWriter;

/// A camera with its supervision state.
pub struct CameraSlot {
    pub number: u32,
    pub camera: Box<dyn Camera>,
    pub online: bool,
    armed: bool,
    /// Clock reading of the last frame delivered (or of the opening).
    last_frame_at: Duration,
    next_reconnect_at: Duration,
    reconnect_delay: Duration,
    /// Reason of the last failure, for events and warnings.
    last_error: Option<String>,
}

/// The rig, its cameras, and (for a simulated rig) the simulator feeding the mock cameras.
pub struct Hardware {
    pub rig: Box<dyn Rig>,
    pub cameras: Vec<CameraSlot>,
    pub sim: Option<(Arc<Scene>, Arc<SimFrameSource>)>,
    pub clock: Arc<dyn Clock>,
    cfg: Arc<Config>,
}

impl std::fmt::Debug for Hardware {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Hardware")
            .field("rig", &self.rig.info().id)
            .field("cameras", &self.cameras.len())
            .field("online", &self.online_count())
            .finish_non_exhaustive()
    }
}

/// Metadata of one frame, as stored in `capture.json` and the state database.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub camera: u32,
    pub view: String,
    pub sequence: u64,
    /// Host timestamp of the frame, nanoseconds since the Unix epoch.
    pub host_ns: u64,
    pub device_ns: Option<u64>,
    pub checksum: Option<u32>,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Grabs needed (1 without retries).
    pub attempts: u32,
}

/// One captured rig position.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PositionRecord {
    /// 1-based.
    pub position: u32,
    pub target_m: [f64; 3],
    /// Measured position after settling.
    pub arrival_m: [f64; 3],
    pub arrival_error_m: f64,
    /// Nanoseconds since the Unix epoch of the software trigger of the first camera.
    pub triggered_ns: u64,
    /// Spread of the frames' host timestamps (all cameras fired together), milliseconds.
    pub trigger_spread_ms: f64,
    pub frames: Vec<FrameMeta>,
    pub cameras_missing: Vec<u32>,
}

/// Why a position could not be captured.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("rig: {0}")]
    Rig(HalError),
    #[error("only {delivered} of {total} cameras delivered a frame at position {position}, at least {min} needed (capture.min_cameras); missing: {missing:?}")]
    TooFewCameras { position: u32, delivered: usize, total: usize, min: u32, missing: Vec<u32> },
    #[error(transparent)]
    Store(#[from] crate::store::error::StoreError),
}

fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s).unwrap_or(Duration::MAX)
}

fn unix_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

impl Hardware {
    /// Opens the rig and cameras of `cfg` on the system clock. For `mock` cameras with a
    /// `[simulation]` section, the simulated plot is generated here (seconds for `small`).
    pub fn open(cfg: Arc<Config>) -> Result<Hardware, HalError> {
        let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
        let sim = match &cfg.simulation {
            Some(s) => {
                let preset: Preset = s
                    .preset
                    .parse()
                    .map_err(|e: crate::sim::SimError| HalError::invalid_config(e.to_string()))?;
                let scene = Arc::new(match s.night_of_run(0) {
                    Some(n) => Scene::generate_night(preset, s.seed, n),
                    None => Scene::generate(preset, s.seed),
                });
                let source = Arc::new(SimFrameSource::new(scene.clone(), s.seed));
                Some((scene, source))
            }
            None => None,
        };
        let mut cameras = Vec::new();
        for c in &cfg.rig.cameras {
            let camera: Box<dyn Camera> = match c.backend {
                CameraBackend::Mock => {
                    let id = SimFrameSource::camera_id(c.number);
                    let mut info = MockCamera::default_info(&id, c.intrinsics.width, c.intrinsics.height);
                    info.serial = c.serial.clone();
                    let source: Arc<dyn wheat3dgs_hal::FrameSource> = match &sim {
                        Some((_, s)) => s.clone(),
                        None => Arc::new(TestPattern),
                    };
                    Box::new(MockCamera::new(
                        info,
                        source,
                        c.faults.clone().unwrap_or_default(),
                        clock.clone(),
                    )?)
                }
                CameraBackend::Replay => {
                    let dir = c.replay_dir.as_deref().ok_or_else(|| {
                        HalError::invalid_config(format!("camera {}: replay_dir is required", c.number))
                    })?;
                    Box::new(ReplayCamera::from_dataset(dir, c.number, clock.clone())?)
                }
                CameraBackend::Aravis => crate::cameras::open_aravis(c, clock.clone())?,
                CameraBackend::V4l2 => crate::cameras::open_v4l2(c, clock.clone())?,
            };
            cameras.push(CameraSlot {
                number: c.number,
                camera,
                online: true,
                armed: false,
                last_frame_at: clock.now(),
                next_reconnect_at: Duration::ZERO,
                reconnect_delay: secs(cfg.capture.reconnect_min_s),
                last_error: None,
            });
        }
        let rig: Box<dyn Rig> = match cfg.rig.motion.backend {
            MotionBackend::Mock => {
                let all: Vec<[f64; 3]> = cfg.plots.iter().flat_map(|p| p.positions.iter().copied()).collect();
                let home = all.first().copied().unwrap_or([0.0; 3]);
                let mut lo = home;
                let mut hi = home;
                for p in &all {
                    for i in 0..3 {
                        lo[i] = lo[i].min(p[i]);
                        hi[i] = hi[i].max(p[i]);
                    }
                }
                let info = RigInfo {
                    id: cfg.rig.id.clone(),
                    model: "simulated cable rig".into(),
                    travel_min_m: lo.map(|v| v - 1.0),
                    travel_max_m: hi.map(|v| v + 1.0),
                    home_m: home,
                };
                Box::new(MockRig::new(info, cfg.rig.motion.mock.clone().unwrap_or_default(), clock.clone())?)
            }
            MotionBackend::Mqtt | MotionBackend::Command => {
                crate::rig::open_bridge(&cfg.rig.id, &cfg.rig.motion, clock.clone())?
            }
        };
        Ok(Hardware { rig, cameras, sim, clock, cfg })
    }

    /// Shows the simulated plot on `night` (`None`: mature) from now on, if it shows another;
    /// a no-op without a simulated plot.
    pub fn set_sim_night(&mut self, night: Option<u32>) {
        let Some((scene, source)) = &mut self.sim else { return };
        if scene.night == night {
            return;
        }
        let next = Arc::new(match night {
            Some(n) => Scene::generate_night(scene.preset, scene.seed, n),
            None => Scene::generate(scene.preset, scene.seed),
        });
        tracing::info!(night = ?night, heads = next.heads.len(), "simulated plot grown to its night");
        source.set_scene(next.clone());
        *scene = next;
    }

    /// Cameras currently online.
    pub fn online_count(&self) -> usize {
        self.cameras.iter().filter(|c| c.online).count()
    }

    /// Marks a camera failing; offline (with a `camera_lost` event) once it is disconnected or
    /// has delivered nothing for `capture.offline_after_s`.
    fn note_failure(&mut self, i: usize, e: &HalError, events: &mut Vec<EventPayload>) {
        let now = self.clock.now();
        let offline_after = secs(self.cfg.capture.offline_after_s);
        let min_delay = secs(self.cfg.capture.reconnect_min_s);
        let slot = &mut self.cameras[i];
        slot.last_error = Some(e.to_string());
        slot.armed = false;
        let silent = now.saturating_sub(slot.last_frame_at) >= offline_after;
        if slot.online && (e.kind() == ErrorKind::Disconnected || silent) {
            slot.online = false;
            slot.reconnect_delay = min_delay;
            slot.next_reconnect_at = now + min_delay;
            tracing::warn!(camera = slot.number, error = %e, "camera offline");
            events.push(EventPayload::new(
                "camera_lost",
                Severity::Warning,
                format!("camera {} offline: {e}", slot.number),
            ));
        }
    }

    /// Tries to bring offline cameras back, each at most once per its (doubling) delay.
    fn reconnect_due(&mut self, events: &mut Vec<EventPayload>) {
        let now = self.clock.now();
        let max_delay = secs(self.cfg.capture.reconnect_max_s);
        let cam_cfg = self.cfg.capture.camera_config();
        for slot in self.cameras.iter_mut().filter(|s| !s.online && s.next_reconnect_at <= now) {
            let r = slot.camera.configure(&cam_cfg).and_then(|_| slot.camera.arm(TriggerMode::Software));
            match r {
                Ok(()) => {
                    slot.online = true;
                    slot.armed = true;
                    slot.last_frame_at = now;
                    tracing::info!(camera = slot.number, "camera reconnected");
                    events.push(EventPayload::new(
                        "camera_restored",
                        Severity::Info,
                        format!("camera {} reconnected", slot.number),
                    ));
                }
                Err(e) => {
                    slot.reconnect_delay = (slot.reconnect_delay * 2).min(max_delay);
                    slot.next_reconnect_at = now + slot.reconnect_delay;
                    tracing::debug!(camera = slot.number, error = %e, delay_s = slot.reconnect_delay.as_secs_f64(), "reconnect failed");
                }
            }
        }
    }

    /// Configures and arms every online camera that is not armed yet.
    fn arm_all(&mut self, events: &mut Vec<EventPayload>) {
        let cam_cfg = self.cfg.capture.camera_config();
        for i in 0..self.cameras.len() {
            let slot = &mut self.cameras[i];
            if !slot.online || slot.armed {
                continue;
            }
            let r = slot.camera.configure(&cam_cfg).and_then(|_| slot.camera.arm(TriggerMode::Software));
            match r {
                Ok(()) => slot.armed = true,
                Err(e) => self.note_failure(i, &e, events),
            }
        }
    }

    /// Captures rig position `position` (1-based) of `plot` into `writer`: images
    /// `images/p<position>_c<NN>.png`. Events (retries, lost cameras) are appended to `events`.
    pub fn capture_position(
        &mut self,
        plot: &PlotConfig,
        position: u32,
        writer: &DatasetWriter,
        events: &mut Vec<EventPayload>,
    ) -> Result<PositionRecord, CaptureError> {
        let cfg = self.cfg.clone();
        let idx = position as usize - 1;
        let target = plot.positions[idx];
        let m = &cfg.rig.motion;
        let request = MoveRequest::new(target, m.tolerance_m, secs(m.timeout_s));
        let arrival = {
            let _s = tracing::info_span!("move", position, target = ?target).entered();
            match self.rig.move_to(&request) {
                Ok(a) => a,
                Err(e) if e.kind() != ErrorKind::InvalidConfig => {
                    tracing::warn!(error = %e, "move failed, retrying once");
                    events.push(EventPayload::new(
                        "retry",
                        Severity::Warning,
                        format!("rig move to position {position} failed: {e}; retrying"),
                    ));
                    self.rig.move_to(&request).map_err(CaptureError::Rig)?
                }
                Err(e) => return Err(CaptureError::Rig(e)),
            }
        };
        self.clock.sleep(Duration::from_millis(m.settle_ms));
        if let Some((_, source)) = &self.sim {
            source.set_rig_position(arrival.position_m);
        }
        self.reconnect_due(events);
        self.arm_all(events);

        // Fire every armed camera together.
        let triggered = self.clock.now();
        let mut fired = Vec::new();
        for i in 0..self.cameras.len() {
            if !(self.cameras[i].online && self.cameras[i].armed) {
                continue;
            }
            match self.cameras[i].camera.trigger() {
                Ok(()) => fired.push(i),
                Err(e) => self.note_failure(i, &e, events),
            }
        }
        // Collect in parallel (one thread per camera); each grab has its timeout, each retry
        // re-triggers that camera alone.
        let timeout = Duration::from_millis(cfg.capture.timeout_ms);
        let retries = cfg.capture.retries;
        let results: Vec<(usize, Result<(Frame, u32), HalError>, Vec<String>)> =
            std::thread::scope(|scope| {
                let mut handles = Vec::new();
                for (i, slot) in self.cameras.iter_mut().enumerate() {
                    if !fired.contains(&i) {
                        continue;
                    }
                    handles.push(scope.spawn(move || {
                        let mut notes = Vec::new();
                        let mut attempt = 1;
                        loop {
                            let r = slot.camera.grab(timeout).and_then(|f| f.verify().map(|_| f));
                            match r {
                                Ok(f) => return (i, Ok((f, attempt)), notes),
                                Err(e)
                                    if attempt <= retries
                                        && matches!(e.kind(), ErrorKind::Timeout | ErrorKind::Incomplete) =>
                                {
                                    notes.push(format!(
                                        "camera {} attempt {attempt}: {e}; re-triggering",
                                        slot.number
                                    ));
                                    attempt += 1;
                                    if let Err(e) = slot.camera.trigger() {
                                        return (i, Err(e), notes);
                                    }
                                }
                                Err(e) => return (i, Err(e), notes),
                            }
                        }
                    }));
                }
                handles.into_iter().filter_map(|h| h.join().ok()).collect()
            });

        let mut frames = Vec::new();
        let cam_cfg = cfg.capture.camera_config();
        for (i, r, notes) in results {
            for n in notes {
                tracing::warn!(position, "{n}");
                events.push(EventPayload::new("retry", Severity::Info, n));
            }
            match r {
                Ok((frame, attempts)) => {
                    let number = self.cameras[i].number;
                    let name = view_name(position, number);
                    let rgb = match frame.image.to_rgb_image() {
                        Ok(rgb) => rgb,
                        Err(e) => {
                            self.note_failure(i, &e, events);
                            continue;
                        }
                    };
                    writer.write_image(&name, &rgb)?;
                    self.cameras[i].last_frame_at = self.clock.now();
                    self.cameras[i].last_error = None;
                    frames.push(FrameMeta {
                        camera: number,
                        view: name,
                        sequence: frame.sequence,
                        host_ns: unix_ns(frame.host_timestamp),
                        device_ns: frame.device_timestamp_ns,
                        checksum: frame.checksum,
                        exposure_us: cam_cfg.exposure_us,
                        gain_db: cam_cfg.gain_db,
                        attempts,
                    });
                }
                Err(e) => {
                    tracing::warn!(position, camera = self.cameras[i].number, error = %e, "no frame");
                    self.note_failure(i, &e, events);
                }
            }
        }
        frames.sort_by_key(|f| f.camera);
        let delivered: Vec<u32> = frames.iter().map(|f| f.camera).collect();
        let missing: Vec<u32> =
            self.cameras.iter().map(|c| c.number).filter(|n| !delivered.contains(n)).collect();
        if frames.len() < cfg.capture.min_cameras as usize {
            return Err(CaptureError::TooFewCameras {
                position,
                delivered: frames.len(),
                total: self.cameras.len(),
                min: cfg.capture.min_cameras,
                missing,
            });
        }
        let (lo, hi) =
            frames.iter().fold((u64::MAX, 0u64), |(lo, hi), f| (lo.min(f.host_ns), hi.max(f.host_ns)));
        let spread_ms = if frames.is_empty() { 0.0 } else { (hi - lo) as f64 / 1e6 };
        let record = PositionRecord {
            position,
            target_m: target,
            arrival_m: arrival.position_m,
            arrival_error_m: arrival.error_m,
            triggered_ns: unix_ns(triggered),
            trigger_spread_ms: spread_ms,
            frames,
            cameras_missing: missing,
        };
        Ok(record)
    }
}

/// The views (cameras with their world poses) of a captured position: each camera's rig pose
/// composed with the measured rig position.
pub fn views_of(cfg: &Config, record: &PositionRecord) -> Vec<View> {
    let rig_pose = crate::geometry::world_to_rig(record.arrival_m.into());
    record
        .frames
        .iter()
        .filter_map(|f| {
            let cam = cfg.rig.cameras.iter().find(|c| c.number == f.camera)?;
            Some(View {
                name: f.view.clone(),
                camera: f.camera,
                position: record.position,
                intrinsics: cam.intrinsics,
                pose: cam.pose.to_pose().compose(&rig_pose),
            })
        })
        .collect()
}
