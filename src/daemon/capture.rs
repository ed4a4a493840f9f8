//! The rig and its cameras as the daemon drives them: opening them from the config
//! ([`Hardware::open`]), camera supervision (online/offline, paced reconnects) and the capture
//! of one rig position ([`Hardware::capture_position`]): move, settle, arm, fire all cameras
//! together, collect every frame with a timeout and retries, run the quality gate
//! ([`super::gate`]: each camera shoots a burst of two frames, the first is judged; a failing
//! camera is re-shot at the same position up to `capture.quality.max_retries` times, and one
//! that still fails is left out of the dataset, its last frame kept under `rejected/`), write
//! the images atomically.
//!
//! Everything here is blocking (the HAL is synchronous); the daemon calls it from
//! `spawn_blocking` under an outer timeout, and every HAL wait has its own timeout.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use wheat3dgs_hal::{
    Camera, Clock, ErrorKind, Frame, HalError, MockCamera, MockRig, MoveRequest, ReplayCamera, Rig, RigInfo,
    SystemClock, TestPattern, TriggerMode,
};

use super::gate::{self, BrightnessReference, FocusReference, FrameMetrics, ReferenceKind};
use crate::config::{CameraBackend, Config, MotionBackend, PlotConfig, QualityConfig};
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
    /// The quality gate's decisions (absent when `capture.quality.enabled` is false, and in
    /// records stored before the gate existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<PositionGate>,
}

/// The quality gate at one position, as stored in `capture.json` and the state database.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PositionGate {
    /// The thresholds in force (`[capture.quality]`).
    pub thresholds: QualityConfig,
    /// One per camera that delivered a frame, by camera number.
    pub decisions: Vec<GateDecision>,
    /// Cameras whose frames still failed after the re-shoots: not in the dataset.
    pub rejected: Vec<u32>,
    /// Wall time the gate added to the position: burst partners, metrics and re-shoots, ms.
    pub gate_ms: f64,
    /// Of which the metrics alone, ms.
    pub metrics_ms: f64,
}

/// The gate's verdict on one camera at one position.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GateDecision {
    pub camera: u32,
    pub view: String,
    pub passed: bool,
    /// Shots judged (1 without re-shoots).
    pub attempts: u32,
    /// The focus reference of the last shot.
    pub reference: Option<FocusReference>,
    /// The level reference of the last shot (absent in records made before levels were judged).
    #[serde(default)]
    pub level_reference: Option<BrightnessReference>,
    /// Every shot, in order: its metrics and why it failed (empty: passed).
    pub shots: Vec<GateShot>,
}

impl GateDecision {
    /// The reasons of the last shot (empty for a passing camera).
    pub fn reasons(&self) -> &[String] {
        self.shots.last().map_or(&[], |s| s.reasons.as_slice())
    }
}

/// One judged shot of a camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GateShot {
    pub metrics: FrameMetrics,
    pub reasons: Vec<String>,
}

/// What the daemon gives the gate of one position.
#[derive(Clone, Debug, Default)]
pub struct GateInput {
    /// Per camera number, its own focus reference at this plot and position
    /// ([`own_focus_references`] of earlier scans).
    pub own_focus: BTreeMap<u32, f64>,
    /// Per camera number, its own level reference at this plot and position, DN
    /// ([`own_brightness_references`] of earlier scans).
    pub own_brightness: BTreeMap<u32, f64>,
    /// No re-shoot starts at or after this reading of the hardware clock (the night window's end).
    pub retry_deadline: Option<Duration>,
}

/// Every frame the quality gate rejected in `records`, by position and camera.
pub fn frames_rejected(records: &[PositionRecord]) -> Vec<crate::pipeline::summary::RejectedFrame> {
    let mut out: Vec<_> = records
        .iter()
        .flat_map(|r| {
            r.gate.iter().flat_map(move |g| {
                g.decisions.iter().filter(|d| !d.passed).map(move |d| {
                    crate::pipeline::summary::RejectedFrame {
                        view: d.view.clone(),
                        camera: d.camera,
                        position: r.position,
                        attempts: d.attempts,
                        reasons: d.reasons().to_vec(),
                    }
                })
            })
        })
        .collect();
    out.sort_by_key(|f| (f.position, f.camera));
    out
}

/// Per camera, the median focus of its passing frames in `records` (the same plot and position
/// in earlier scans, newest first), over at most `scans` of them.
pub fn own_focus_references(records: &[PositionRecord], scans: usize) -> BTreeMap<u32, f64> {
    own_references(records, scans, |m| m.focus)
}

/// Per camera, the median level (mean luma, DN) of its passing frames in `records`, as
/// [`own_focus_references`]; frames recorded before levels were measured (level 0) do not count.
pub fn own_brightness_references(records: &[PositionRecord], scans: usize) -> BTreeMap<u32, f64> {
    own_references(records, scans, |m| m.brightness)
}

/// Per camera, the median of `metric` over the last shots of its passing frames in `records`
/// where it is positive, over at most `scans` of them.
fn own_references(
    records: &[PositionRecord],
    scans: usize,
    metric: fn(&FrameMetrics) -> f64,
) -> BTreeMap<u32, f64> {
    let mut values: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    for r in records {
        let Some(g) = &r.gate else { continue };
        for d in g.decisions.iter().filter(|d| d.passed) {
            let v = values.entry(d.camera).or_default();
            if v.len() < scans {
                if let Some(x) = d.shots.last().map(|shot| metric(&shot.metrics)).filter(|&x| x > 0.0) {
                    v.push(x);
                }
            }
        }
    }
    values.into_iter().filter_map(|(c, v)| gate::median(&v).map(|m| (c, m))).collect()
}

/// A camera's own reference when it has one, else the cameras' median, with its kind.
fn own_or_cameras(own: Option<&f64>, cameras: Option<f64>) -> Option<(ReferenceKind, f64)> {
    match own {
        Some(&v) => Some((ReferenceKind::Own, v)),
        None => cameras.map(|v| (ReferenceKind::Cameras, v)),
    }
}

/// Why a position could not be captured.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("rig: {0}")]
    Rig(HalError),
    #[error("only {delivered} of {total} cameras delivered a usable frame at position {position}, at least {min} needed (capture.min_cameras); missing: {missing:?}, rejected by the quality gate: {rejected:?}")]
    TooFewCameras {
        position: u32,
        delivered: usize,
        total: usize,
        min: u32,
        missing: Vec<u32>,
        rejected: Vec<u32>,
    },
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
    /// `images/p<position>_c<NN>.png` of the frames that pass the quality gate (re-shooting
    /// failing cameras while `capture.quality.max_retries`, half of
    /// `capture.position_timeout_s` and `gate_input.retry_deadline` allow), the last frame of a
    /// camera that never passed under `rejected/`. Events (retries, re-shoots, lost cameras)
    /// are appended to `events`.
    pub fn capture_position(
        &mut self,
        plot: &PlotConfig,
        position: u32,
        writer: &DatasetWriter,
        gate_input: &GateInput,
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

        let armed: Vec<usize> =
            (0..self.cameras.len()).filter(|&i| self.cameras[i].online && self.cameras[i].armed).collect();
        let triggered = self.clock.now();
        let q = cfg.capture.quality.clone();
        let position_budget = secs(cfg.capture.position_timeout_s / 2.0);
        let mut frames: Vec<FrameMeta> = Vec::new();
        let mut first_round_ns: Vec<u64> = Vec::new();
        let mut decisions: BTreeMap<usize, GateDecision> = BTreeMap::new();
        let mut cameras_focus: Option<f64> = None;
        let mut cameras_brightness: Option<f64> = None;
        let (mut gate_time, mut metrics_time) = (Duration::ZERO, Duration::ZERO);
        let mut round = armed;
        let mut attempt = 1u32;
        loop {
            let shots = self.shoot(&round, position, events);
            if attempt == 1 {
                first_round_ns = shots.iter().map(|s| unix_ns(s.1.host_timestamp)).collect();
            }
            if !q.enabled {
                for (i, frame, grabs, rgb) in shots {
                    frames.push(self.keep(i, position, &frame, grabs, &rgb, writer)?);
                }
                break;
            }
            let t_gate = Instant::now();
            // The second frame of every camera's burst.
            self.clock.sleep(Duration::from_millis(q.burst_interval_ms));
            let ids: Vec<usize> = shots.iter().map(|s| s.0).collect();
            let mut partners = self.burst_partners(&ids, position);
            let t_metrics = Instant::now();
            let metrics: Vec<FrameMetrics> = std::thread::scope(|scope| {
                let handles: Vec<_> = shots
                    .iter()
                    .map(|(i, _, _, rgb)| {
                        let partner = partners.remove(i);
                        scope.spawn(move || gate::frame_metrics(rgb, partner.as_ref()))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or(FrameMetrics {
                            focus: 0.0,
                            noise_dn: 0.0,
                            clipped: 0.0,
                            dark: 0.0,
                            motion_px: None,
                            brightness: 0.0,
                        })
                    })
                    .collect()
            });
            metrics_time += t_metrics.elapsed();
            if cameras_focus.is_none() {
                let f: Vec<f64> = metrics.iter().map(|m| m.focus).collect();
                cameras_focus = gate::median(&f);
                let b: Vec<f64> = metrics.iter().map(|m| m.brightness).collect();
                cameras_brightness = gate::median(&b);
            }
            let mut failing = Vec::new();
            for ((i, frame, grabs, rgb), m) in shots.into_iter().zip(metrics) {
                let number = self.cameras[i].number;
                let reference = own_or_cameras(gate_input.own_focus.get(&number), cameras_focus)
                    .map(|(kind, focus)| FocusReference { kind, focus });
                let level = own_or_cameras(gate_input.own_brightness.get(&number), cameras_brightness)
                    .map(|(kind, brightness)| BrightnessReference { kind, brightness });
                let reasons = gate::judge(&m, reference, level, &q);
                let d = decisions.entry(i).or_insert_with(|| GateDecision {
                    camera: number,
                    view: view_name(position, number),
                    passed: false,
                    attempts: 0,
                    reference,
                    level_reference: level,
                    shots: Vec::new(),
                });
                d.attempts += 1;
                d.reference = reference;
                d.level_reference = level;
                let passed = reasons.is_empty();
                d.passed = passed;
                d.shots.push(GateShot { metrics: m, reasons });
                if passed {
                    frames.push(self.keep(i, position, &frame, grabs, &rgb, writer)?);
                } else {
                    failing.push((i, rgb));
                }
            }
            gate_time += t_gate.elapsed();
            if failing.is_empty() {
                break;
            }
            let now = self.clock.now();
            let out_of_time = now.saturating_sub(triggered) >= position_budget
                || gate_input.retry_deadline.is_some_and(|d| now >= d);
            if attempt > q.max_retries || out_of_time {
                for (i, rgb) in &failing {
                    let d = &decisions[i];
                    let path = writer.root().join("rejected").join(format!("{}.png", d.view));
                    if let Err(e) = write_png(&path, rgb) {
                        tracing::warn!(error = %e, "cannot keep the rejected frame");
                    }
                    let why = if out_of_time && attempt <= q.max_retries {
                        " (no time left to re-shoot: capture.position_timeout_s or the night window)"
                    } else {
                        ""
                    };
                    tracing::warn!(position, camera = d.camera, reasons = ?d.reasons(), attempts = d.attempts, "frame rejected by the quality gate{why}");
                }
                break;
            }
            for (i, _) in &failing {
                let d = &decisions[i];
                let msg = format!(
                    "camera {} at position {position} failed the quality gate ({}); re-shooting (attempt {} of {})",
                    d.camera,
                    d.reasons().join("; "),
                    attempt + 1,
                    q.max_retries + 1
                );
                tracing::info!("{msg}");
                events.push(EventPayload::new("retry", Severity::Info, msg));
            }
            round = failing.into_iter().map(|(i, _)| i).collect();
            attempt += 1;
        }

        frames.sort_by_key(|f| f.camera);
        let delivered: Vec<u32> = frames.iter().map(|f| f.camera).collect();
        let decisions: Vec<GateDecision> = decisions.into_values().collect();
        let rejected: Vec<u32> = decisions.iter().filter(|d| !d.passed).map(|d| d.camera).collect();
        let missing: Vec<u32> = self
            .cameras
            .iter()
            .map(|c| c.number)
            .filter(|n| !delivered.contains(n) && !rejected.contains(n))
            .collect();
        if frames.len() < cfg.capture.min_cameras as usize {
            return Err(CaptureError::TooFewCameras {
                position,
                delivered: frames.len(),
                total: self.cameras.len(),
                min: cfg.capture.min_cameras,
                missing,
                rejected,
            });
        }
        let (lo, hi) = first_round_ns.iter().fold((u64::MAX, 0u64), |(lo, hi), &t| (lo.min(t), hi.max(t)));
        let spread_ms = if first_round_ns.is_empty() { 0.0 } else { (hi - lo) as f64 / 1e6 };
        let gate = q.enabled.then(|| PositionGate {
            thresholds: q.clone(),
            decisions,
            rejected,
            gate_ms: gate_time.as_secs_f64() * 1e3,
            metrics_ms: metrics_time.as_secs_f64() * 1e3,
        });
        Ok(PositionRecord {
            position,
            target_m: target,
            arrival_m: arrival.position_m,
            arrival_error_m: arrival.error_m,
            triggered_ns: unix_ns(triggered),
            trigger_spread_ms: spread_ms,
            frames,
            cameras_missing: missing,
            gate,
        })
    }

    /// Fires cameras `which` together and collects their frames in parallel (one thread per
    /// camera); each grab has its timeout, each retry re-triggers that camera alone. Failures
    /// go to the cameras' supervision; the frames that arrived come back as
    /// (camera index, frame, grabs needed, RGB picture).
    fn shoot(
        &mut self,
        which: &[usize],
        position: u32,
        events: &mut Vec<EventPayload>,
    ) -> Vec<(usize, Frame, u32, image::RgbImage)> {
        let mut fired = Vec::new();
        for &i in which {
            match self.cameras[i].camera.trigger() {
                Ok(()) => fired.push(i),
                Err(e) => self.note_failure(i, &e, events),
            }
        }
        let timeout = Duration::from_millis(self.cfg.capture.timeout_ms);
        let retries = self.cfg.capture.retries;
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
        let mut out = Vec::new();
        for (i, r, notes) in results {
            for n in notes {
                tracing::warn!(position, "{n}");
                events.push(EventPayload::new("retry", Severity::Info, n));
            }
            match r {
                Ok((frame, grabs)) => match frame.image.to_rgb_image() {
                    Ok(rgb) => {
                        self.cameras[i].last_frame_at = self.clock.now();
                        self.cameras[i].last_error = None;
                        out.push((i, frame, grabs, rgb));
                    }
                    Err(e) => self.note_failure(i, &e, events),
                },
                Err(e) => {
                    tracing::warn!(position, camera = self.cameras[i].number, error = %e, "no frame");
                    self.note_failure(i, &e, events);
                }
            }
        }
        out.sort_by_key(|s| s.0);
        out
    }

    /// The second frame of each camera's burst: one trigger and one grab each, in parallel.
    /// A camera whose partner does not arrive is judged without motion (logged, not a failure:
    /// the frame itself arrived).
    fn burst_partners(&mut self, which: &[usize], position: u32) -> BTreeMap<usize, image::RgbImage> {
        let timeout = Duration::from_millis(self.cfg.capture.timeout_ms);
        let mut fired = Vec::new();
        for &i in which {
            match self.cameras[i].camera.trigger() {
                Ok(()) => fired.push(i),
                Err(e) => {
                    tracing::warn!(position, camera = self.cameras[i].number, error = %e, "burst partner not triggered")
                }
            }
        }
        std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .cameras
                .iter_mut()
                .enumerate()
                .filter(|(i, _)| fired.contains(i))
                .map(|(i, slot)| {
                    scope.spawn(move || {
                        let r = slot
                            .camera
                            .grab(timeout)
                            .and_then(|f| f.verify().map(|_| f))
                            .and_then(|f| f.image.to_rgb_image());
                        if let Err(e) = &r {
                            tracing::warn!(position, camera = slot.number, error = %e, "burst partner lost; motion not measured");
                        }
                        (i, r.ok())
                    })
                })
                .collect();
            handles.into_iter().filter_map(|h| h.join().ok()).filter_map(|(i, r)| r.map(|r| (i, r))).collect()
        })
    }

    /// Writes a frame that goes into the dataset and returns its metadata.
    fn keep(
        &mut self,
        i: usize,
        position: u32,
        frame: &Frame,
        grabs: u32,
        rgb: &image::RgbImage,
        writer: &DatasetWriter,
    ) -> Result<FrameMeta, CaptureError> {
        let number = self.cameras[i].number;
        let name = view_name(position, number);
        writer.write_image(&name, rgb)?;
        let cam_cfg = self.cfg.capture.camera_config();
        Ok(FrameMeta {
            camera: number,
            view: name,
            sequence: frame.sequence,
            host_ns: unix_ns(frame.host_timestamp),
            device_ns: frame.device_timestamp_ns,
            checksum: frame.checksum,
            exposure_us: cam_cfg.exposure_us,
            gain_db: cam_cfg.gain_db,
            attempts: grabs,
        })
    }
}

/// Writes `rgb` as a PNG at `path` (atomically, its folder created).
fn write_png(path: &std::path::Path, rgb: &image::RgbImage) -> Result<(), crate::store::error::StoreError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| crate::store::error::StoreError::io(dir, "create", e))?;
    }
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        rgb.as_raw(),
        rgb.width(),
        rgb.height(),
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|err| crate::store::error::StoreError::Image { path: path.to_path_buf(), err })?;
    crate::store::atomic::write_atomic(path, &bytes)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A shot whose level is twice its focus (levels of 0: a record from before levels).
    fn metrics(focus: f64) -> FrameMetrics {
        FrameMetrics {
            focus,
            noise_dn: 1.0,
            clipped: 0.0,
            dark: 0.0,
            motion_px: Some(0.0),
            brightness: 2.0 * focus,
        }
    }

    fn decision(camera: u32, passed: bool, focus: &[f64]) -> GateDecision {
        GateDecision {
            camera,
            view: view_name(1, camera),
            passed,
            attempts: focus.len() as u32,
            reference: None,
            level_reference: None,
            shots: focus
                .iter()
                .map(|&f| GateShot {
                    metrics: metrics(f),
                    reasons: if passed { vec![] } else { vec!["blur: test".into()] },
                })
                .collect(),
        }
    }

    fn record(position: u32, decisions: Vec<GateDecision>) -> PositionRecord {
        let rejected = decisions.iter().filter(|d| !d.passed).map(|d| d.camera).collect();
        PositionRecord {
            position,
            target_m: [0.0; 3],
            arrival_m: [0.0; 3],
            arrival_error_m: 0.0,
            triggered_ns: 0,
            trigger_spread_ms: 0.0,
            frames: Vec::new(),
            cameras_missing: Vec::new(),
            gate: Some(PositionGate {
                thresholds: QualityConfig::default(),
                decisions,
                rejected,
                gate_ms: 1.0,
                metrics_ms: 0.5,
            }),
        }
    }

    #[test]
    fn own_reference_is_the_median_of_passing_frames_of_the_latest_scans() {
        let scans = vec![
            record(1, vec![decision(1, true, &[10.0]), decision(2, false, &[1.0, 1.0, 1.0])]),
            record(1, vec![decision(1, true, &[3.0, 30.0]), decision(2, true, &[50.0])]),
            record(1, vec![decision(1, true, &[20.0])]),
            record(1, vec![decision(1, true, &[1000.0])]),
        ];
        let refs = own_focus_references(&scans, 3);
        // Camera 1: its last passing shots of the 3 newest scans, 10, 30, 20; camera 2 passed once.
        assert_eq!(refs.get(&1), Some(&20.0));
        assert_eq!(refs.get(&2), Some(&50.0));
        assert_eq!(refs.get(&3), None);
        assert!(own_focus_references(&[], 5).is_empty());
        let levels = own_brightness_references(&scans, 3);
        assert_eq!((levels.get(&1), levels.get(&2)), (Some(&40.0), Some(&100.0)));
        // A newer scan recorded before levels were measured (level 0) gives camera 1 a focus
        // but no level: its focus counts among the 3 newest, its level is skipped and the
        // levels stay those of the 3 newest scans that have one (20, 60, 40 DN).
        let mut old = record(1, vec![decision(1, true, &[7.0])]);
        if let Some(g) = old.gate.as_mut() {
            g.decisions[0].shots[0].metrics.brightness = 0.0;
        }
        let mut with_old = scans.clone();
        with_old.insert(0, old);
        assert_eq!(own_focus_references(&with_old, 3).get(&1), Some(&10.0), "7, 10, 30: its focus counts");
        assert_eq!(own_brightness_references(&with_old, 3).get(&1), Some(&40.0), "its level does not");
    }

    #[test]
    fn rejected_frames_are_listed_by_position_and_camera() {
        let scans = vec![
            record(2, vec![decision(7, false, &[1.0, 2.0])]),
            record(1, vec![decision(3, false, &[1.0])]),
        ];
        let r = frames_rejected(&scans);
        let keys: Vec<(u32, u32, u32)> = r.iter().map(|f| (f.position, f.camera, f.attempts)).collect();
        assert_eq!(keys, [(1, 3, 1), (2, 7, 2)]);
        assert_eq!(r[1].view, "p1_c07", "the view the decision named");
        assert_eq!(r[0].reasons, ["blur: test"]);
    }

    #[test]
    fn records_stored_before_the_gate_still_read() {
        let old = r#"{"position":1,"target_m":[0,0,1],"arrival_m":[0,0,1],"arrival_error_m":0.0,
            "triggered_ns":5,"trigger_spread_ms":0.1,"frames":[],"cameras_missing":[]}"#;
        let r: PositionRecord = serde_json::from_str(old).expect("old record");
        assert_eq!(r.gate, None);
        let new = record(1, vec![decision(1, true, &[5.0])]);
        let back: PositionRecord = serde_json::from_str(&serde_json::to_string(&new).unwrap()).unwrap();
        assert_eq!(back, new);
    }
}
