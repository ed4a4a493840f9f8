//! Cameras as configured: opening one from its `[[rig.cameras]]` entry ([`open_camera`],
//! including the Aravis and V4L2 backends when built with the `aravis` / `v4l2` features), synchronized capture
//! of many cameras ([`capture_synchronized`]: arm all, trigger all, grab all, record the spread
//! of their timestamps), and `wheatd cameras` ([`cameras_command`]: discovery, listing and a
//! test-trigger of every configured camera with latency and spread figures).
//!
//! Only the HAL `Camera` trait is used here, so the daemon's scan can call
//! [`capture_synchronized`] on whatever backends it opened.

use std::fmt::Write as _;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use wheat3dgs_hal::{
    Camera, Clock, ConfigIssue as HalIssue, Frame, HalError, MockCamera, ReplayCamera, SystemClock,
    TestPattern, TriggerMode,
};

use crate::config::{CameraBackend, CameraConfig, Config, MotionConfig};

/// Spread of the timestamps of one synchronized capture.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TimestampSpread {
    /// Frames the spread is computed over.
    pub frames: usize,
    /// Largest minus smallest device timestamp, nanoseconds; `None` unless every frame has
    /// one. Meaningful only when the cameras' clocks are synchronized (PTP, or one host clock
    /// as for Aravis's fake cameras).
    pub device_ns: Option<u64>,
    /// Largest minus smallest host delivery time, nanoseconds.
    pub host_ns: u64,
}

/// The spread of `frames`' timestamps (zero for a single frame; no device spread for none).
pub fn timestamp_spread(frames: &[&Frame]) -> TimestampSpread {
    let span = |v: &[u64]| v.iter().max().zip(v.iter().min()).map_or(0, |(a, b)| a - b);
    let host: Vec<u64> =
        frames.iter().map(|f| u64::try_from(f.host_timestamp.as_nanos()).unwrap_or(u64::MAX)).collect();
    let device: Option<Vec<u64>> =
        if frames.is_empty() { None } else { frames.iter().map(|f| f.device_timestamp_ns).collect() };
    TimestampSpread { frames: frames.len(), device_ns: device.map(|d| span(&d)), host_ns: span(&host) }
}

/// One synchronized capture: each camera's frame (or why it has none) and the spread.
#[derive(Debug)]
pub struct SyncCapture {
    /// Per camera, in the order given.
    pub frames: Vec<Result<Frame, HalError>>,
    /// Spread over the frames that arrived.
    pub spread: TimestampSpread,
}

/// Fires all `cameras` together and collects one frame from each: with `TriggerMode::Software`
/// every camera is triggered back to back before any is grabbed; with a hardware trigger the
/// external pulse does it and this only grabs. The cameras must be armed with `mode`. A camera
/// whose trigger fails is not grabbed; each grab waits up to `timeout`.
pub fn capture_synchronized(
    cameras: &mut [&mut dyn Camera],
    mode: TriggerMode,
    timeout: Duration,
) -> SyncCapture {
    let mut fired: Vec<Result<(), HalError>> = Vec::with_capacity(cameras.len());
    for cam in cameras.iter_mut() {
        fired.push(if mode == TriggerMode::Software { cam.trigger() } else { Ok(()) });
    }
    let frames: Vec<Result<Frame, HalError>> =
        cameras.iter_mut().zip(fired).map(|(cam, f)| f.and_then(|()| cam.grab(timeout))).collect();
    let ok: Vec<&Frame> = frames.iter().filter_map(|f| f.as_ref().ok()).collect();
    let spread = timestamp_spread(&ok);
    SyncCapture { frames, spread }
}

/// The camera `c` of the config, opened on `clock`: `mock` cameras show a test pattern here
/// (the daemon gives them the simulator instead), `replay` serves its dataset, `aravis` and
/// `v4l2` open the device (need the `aravis` / `v4l2` cargo features).
pub fn open_camera(c: &CameraConfig, clock: Arc<dyn Clock>) -> Result<Box<dyn Camera>, HalError> {
    match c.backend {
        CameraBackend::Mock => {
            let mut info =
                MockCamera::default_info(&camera_id(c.number), c.intrinsics.width, c.intrinsics.height);
            info.serial = c.serial.clone();
            Ok(Box::new(MockCamera::new(
                info,
                Arc::new(TestPattern),
                c.faults.clone().unwrap_or_default(),
                clock,
            )?))
        }
        CameraBackend::Replay => {
            let dir = c.replay_dir.as_deref().ok_or_else(|| {
                HalError::invalid_config(format!("camera {}: replay_dir is required", c.number))
            })?;
            Ok(Box::new(ReplayCamera::from_dataset(dir, c.number, clock)?))
        }
        CameraBackend::Aravis => open_aravis(c, clock),
        CameraBackend::V4l2 => open_v4l2(c, clock),
    }
}

/// The `v4l2` table of camera `c`, with the frame size taken from its intrinsics when the
/// table sets none.
pub fn v4l2_settings(c: &CameraConfig) -> Result<wheat3dgs_hal::v4l2::V4l2Settings, HalError> {
    let mut s = c.v4l2.clone().ok_or_else(|| {
        HalError::invalid_config(format!("camera {}: backend \"v4l2\" needs a `v4l2` table", c.number))
    })?;
    if s.size().is_none() {
        s.width = Some(c.intrinsics.width);
        s.height = Some(c.intrinsics.height);
    }
    Ok(s)
}

/// Opens a V4L2 camera (UVC webcam) from its config entry (`v4l2` table).
#[cfg(feature = "v4l2")]
pub fn open_v4l2(c: &CameraConfig, clock: Arc<dyn Clock>) -> Result<Box<dyn Camera>, HalError> {
    let settings = v4l2_settings(c)?;
    Ok(Box::new(wheat3dgs_hal::v4l2::V4l2Camera::open(&camera_id(c.number), &settings, clock)?))
}

/// Opens a V4L2 camera from its config entry; this build has no V4L2 support.
#[cfg(not(feature = "v4l2"))]
pub fn open_v4l2(c: &CameraConfig, _clock: Arc<dyn Clock>) -> Result<Box<dyn Camera>, HalError> {
    Err(HalError::not_supported(format!(
        "camera {}: backend \"v4l2\" needs wheatd built with the cargo feature `v4l2`",
        c.number
    )))
}

/// Opens an Aravis camera from its config entry (`aravis` table, serial).
#[cfg(feature = "aravis")]
pub fn open_aravis(c: &CameraConfig, clock: Arc<dyn Clock>) -> Result<Box<dyn Camera>, HalError> {
    let settings = c.aravis.clone().unwrap_or_default();
    Ok(Box::new(wheat3dgs_hal::aravis::AravisCamera::open(
        &camera_id(c.number),
        &c.serial,
        &settings,
        clock,
    )?))
}

/// Opens an Aravis camera from its config entry; this build has no Aravis support.
#[cfg(not(feature = "aravis"))]
pub fn open_aravis(c: &CameraConfig, _clock: Arc<dyn Clock>) -> Result<Box<dyn Camera>, HalError> {
    Err(HalError::not_supported(format!(
        "camera {}: backend \"aravis\" needs wheatd built with the cargo feature `aravis` (and libaravis 0.8)",
        c.number
    )))
}

/// The id cameras are known by in logs: `c01`, `c02`, ...
pub fn camera_id(number: u32) -> String {
    format!("c{number:02}")
}

/// The trigger a configured camera is armed with (`aravis.trigger`; software otherwise).
pub fn trigger_mode(c: &CameraConfig) -> TriggerMode {
    c.aravis.as_ref().map_or(TriggerMode::Software, |a| a.trigger)
}

/// Issues of the hardware sections of camera `c` (key prefix `p`, e.g. `rig.cameras[2]`):
/// the `aravis` table is only for `backend = "aravis"` (`is_aravis`), and its values.
pub fn validate_camera_hardware(
    p: &str,
    c: &CameraConfig,
    is_aravis: bool,
    push: &mut impl FnMut(String, String),
) {
    match (&c.aravis, is_aravis) {
        (Some(_), false) => push(format!("{p}.aravis"), "only for backend \"aravis\"".into()),
        (Some(a), true) => push_issues(&format!("{p}.aravis"), a.validate(), push),
        (None, _) => {}
    }
    match (&c.v4l2, c.backend == CameraBackend::V4l2) {
        (Some(_), false) => push(format!("{p}.v4l2"), "only for backend \"v4l2\"".into()),
        (Some(v), true) => {
            push_issues(&format!("{p}.v4l2"), v.validate(), push);
            let k = &c.intrinsics;
            if v.size().is_some_and(|s| s != (k.width, k.height)) {
                push(
                    format!("{p}.v4l2.width"),
                    format!(
                        "the frame size {}x{} must match intrinsics ({}x{}); leave width and height out to use it",
                        v.width.unwrap_or(0),
                        v.height.unwrap_or(0),
                        k.width,
                        k.height
                    ),
                );
            }
        }
        (None, true) => push(format!("{p}.v4l2"), "required for backend \"v4l2\" (at least `device`)".into()),
        (None, false) => {}
    }
}

/// Issues of the motion bridges' sections: `mqtt` only for `backend = "mqtt"`, `command` only
/// for `backend = "command"`, each required by its backend and checked.
pub fn validate_motion_bridges(m: &MotionConfig, backend: &str, push: &mut impl FnMut(String, String)) {
    let p = "rig.motion";
    match (&m.mqtt, backend == "mqtt") {
        (Some(_), false) => push(format!("{p}.mqtt"), "only for backend \"mqtt\"".into()),
        (Some(s), true) => push_issues(&format!("{p}.mqtt"), s.validate(), push),
        (None, true) => push(format!("{p}.mqtt"), "required for backend \"mqtt\"".into()),
        (None, false) => {}
    }
    match (&m.command, backend == "command") {
        (Some(_), false) => push(format!("{p}.command"), "only for backend \"command\"".into()),
        (Some(s), true) => push_issues(&format!("{p}.command"), s.validate(), push),
        (None, true) => push(format!("{p}.command"), "required for backend \"command\"".into()),
        (None, false) => {}
    }
}

fn push_issues(prefix: &str, issues: Vec<HalIssue>, push: &mut impl FnMut(String, String)) {
    for i in issues {
        push(format!("{prefix}.{}", i.path), i.message);
    }
}

/// What `wheatd cameras` found and measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CamerasReport {
    /// Devices discovered by Aravis (empty without the `aravis` feature).
    pub discovered: Vec<wheat3dgs_hal::aravis::DeviceSummary>,
    /// Per configured camera.
    pub cameras: Vec<CameraTest>,
    /// Spread of each synchronized round across the cameras that delivered.
    pub sync_rounds: Vec<TimestampSpread>,
}

/// The test-trigger outcome of one configured camera.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CameraTest {
    pub number: u32,
    pub id: String,
    pub serial: String,
    pub model: String,
    /// Frames received out of `triggers`.
    pub frames: u32,
    pub triggers: u32,
    /// Trigger-to-frame latency of each frame (trigger call to `grab` returning), microseconds.
    pub latency_us: Vec<u64>,
    /// Frame size and format of the last frame, e.g. `64x48 rgb8`.
    pub frame: String,
    /// Why the camera failed, if it did.
    pub error: Option<String>,
}

/// `wheatd cameras`: discovers devices, opens every configured camera, fires `triggers`
/// software triggers at each (one at a time: trigger, grab) to measure trigger-to-frame
/// latency, then `triggers` synchronized rounds across all cameras for the timestamp spread.
/// Cameras armed with a hardware trigger are armed and grabbed only (the pulse is external).
pub fn cameras_command(cfg: &Config, triggers: u32) -> Result<CamerasReport, HalError> {
    let mut report = CamerasReport { discovered: discover_all()?, ..CamerasReport::default() };
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let timeout = Duration::from_millis(cfg.capture.timeout_ms.max(1));
    let settings = cfg.capture.camera_config();
    let mut open: Vec<(Box<dyn Camera>, TriggerMode)> = Vec::new();
    for c in &cfg.rig.cameras {
        let mut t = CameraTest {
            number: c.number,
            id: camera_id(c.number),
            serial: c.serial.clone(),
            triggers,
            ..Default::default()
        };
        let mode = trigger_mode(c);
        let opened = open_camera(c, clock.clone()).and_then(|mut cam| {
            cam.configure(&settings)?;
            cam.arm(mode)?;
            Ok(cam)
        });
        match opened {
            Ok(mut cam) => {
                t.model = cam.info().model.clone();
                for _ in 0..triggers {
                    let start = Instant::now();
                    let r = if mode == TriggerMode::Software { cam.trigger() } else { Ok(()) }
                        .and_then(|()| cam.grab(timeout));
                    match r {
                        Ok(f) => {
                            t.frames += 1;
                            t.latency_us.push(u64::try_from(start.elapsed().as_micros()).unwrap_or(u64::MAX));
                            t.frame = format!("{}x{} {}", f.image.width, f.image.height, f.image.format);
                        }
                        Err(e) => t.error = Some(e.to_string()),
                    }
                }
                open.push((cam, mode));
            }
            Err(e) => t.error = Some(e.to_string()),
        }
        report.cameras.push(t);
    }
    if open.len() > 1 {
        // All cameras fire together only when they share the trigger; software if mixed.
        let mode = open.iter().map(|(_, m)| *m).reduce(|a, b| if a == b { a } else { TriggerMode::Software });
        let mode = mode.unwrap_or(TriggerMode::Software);
        for _ in 0..triggers {
            let mut refs: Vec<&mut dyn Camera> =
                open.iter_mut().map(|(c, _)| c.as_mut() as &mut dyn Camera).collect();
            report.sync_rounds.push(capture_synchronized(&mut refs, mode, timeout).spread);
        }
    }
    for (mut cam, _) in open {
        let _ = cam.disarm();
    }
    Ok(report)
}

/// Devices found by every backend built in: Aravis, then V4L2 nodes.
fn discover_all() -> Result<Vec<wheat3dgs_hal::aravis::DeviceSummary>, HalError> {
    let mut all = discover_aravis()?;
    all.extend(discover_v4l2()?);
    Ok(all)
}

#[cfg(feature = "v4l2")]
fn discover_v4l2() -> Result<Vec<wheat3dgs_hal::aravis::DeviceSummary>, HalError> {
    Ok(wheat3dgs_hal::v4l2::discover()?.iter().map(|d| d.to_device_summary()).collect())
}

#[cfg(not(feature = "v4l2"))]
fn discover_v4l2() -> Result<Vec<wheat3dgs_hal::aravis::DeviceSummary>, HalError> {
    Ok(Vec::new())
}

#[cfg(feature = "aravis")]
fn discover_aravis() -> Result<Vec<wheat3dgs_hal::aravis::DeviceSummary>, HalError> {
    wheat3dgs_hal::aravis::discover()?
        .into_iter()
        .map(|d| {
            let fallback = d.clone();
            Ok(wheat3dgs_hal::aravis::describe(d).unwrap_or(fallback))
        })
        .collect()
}

#[cfg(not(feature = "aravis"))]
fn discover_aravis() -> Result<Vec<wheat3dgs_hal::aravis::DeviceSummary>, HalError> {
    Ok(Vec::new())
}

/// Percentile `q` (0..=100, nearest rank) of `v`; `None` for an empty slice.
fn percentile(v: &[u64], q: f64) -> Option<u64> {
    let mut s = v.to_vec();
    s.sort_unstable();
    let rank = ((q / 100.0) * s.len() as f64).ceil() as usize;
    s.get(rank.clamp(1, s.len().max(1)) - 1).copied()
}

/// The report as the text `wheatd cameras` prints.
pub fn format_report(r: &CamerasReport) -> String {
    let mut s = String::new();
    let missing: Vec<&str> = [("aravis", cfg!(feature = "aravis")), ("v4l2", cfg!(feature = "v4l2"))]
        .iter()
        .filter(|(_, on)| !on)
        .map(|(f, _)| *f)
        .collect();
    let _ = writeln!(
        s,
        "discovered {} device(s){}",
        r.discovered.len(),
        if missing.is_empty() {
            String::new()
        } else {
            let names: Vec<String> = missing.iter().map(|f| format!("`{f}`")).collect();
            let plural = if names.len() > 1 { "s" } else { "" };
            format!(" (built without the {} feature{plural})", names.join(" and "))
        }
    );
    for d in &r.discovered {
        let _ = writeln!(
            s,
            "  {}  serial {}  {} {}  {} {}  formats: {}",
            d.id,
            d.serial,
            d.vendor,
            d.model,
            d.protocol,
            d.address,
            if d.pixel_formats.is_empty() { "?".to_string() } else { d.pixel_formats.join(",") }
        );
    }
    let _ = writeln!(s, "configured cameras:");
    for c in &r.cameras {
        let lat = |q| {
            percentile(&c.latency_us, q)
                .map_or_else(|| "-".to_string(), |v| format!("{:.2} ms", v as f64 / 1000.0))
        };
        let _ = writeln!(
            s,
            "  {} serial {} {}: {}/{} frames {}  latency median {} p95 {}{}",
            c.id,
            c.serial,
            c.model,
            c.frames,
            c.triggers,
            c.frame,
            lat(50.0),
            lat(95.0),
            c.error.as_ref().map(|e| format!("  error: {e}")).unwrap_or_default()
        );
    }
    if !r.sync_rounds.is_empty() {
        let dev: Vec<u64> = r.sync_rounds.iter().filter_map(|x| x.device_ns).collect();
        let host: Vec<u64> = r.sync_rounds.iter().map(|x| x.host_ns).collect();
        let f = |v: &[u64], q| {
            percentile(v, q).map_or_else(|| "-".to_string(), |v| format!("{:.3} ms", v as f64 / 1e6))
        };
        let _ = writeln!(
            s,
            "synchronized rounds: {}  device timestamp spread median {} max {}  host arrival spread median {} max {}",
            r.sync_rounds.len(),
            f(&dev, 50.0),
            f(&dev, 100.0),
            f(&host, 50.0),
            f(&host, 100.0)
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_hal::{CameraConfig as HalCameraConfig, ManualClock, MockCameraFaults};

    fn frame(host_ms: u64, dev: Option<u64>) -> Frame {
        Frame {
            sequence: 0,
            device_timestamp_ns: dev,
            host_timestamp: Duration::from_millis(host_ms),
            checksum: None,
            image: wheat3dgs_hal::FrameData::new(1, 1, wheat3dgs_hal::PixelFormat::Mono8, vec![0])
                .expect("valid"),
        }
    }

    #[test]
    fn spread_is_max_minus_min_and_needs_every_device_stamp() {
        let (a, b, c) = (frame(10, Some(1_000)), frame(13, Some(1_250)), frame(11, Some(900)));
        let s = timestamp_spread(&[&a, &b, &c]);
        assert_eq!((s.frames, s.device_ns, s.host_ns), (3, Some(350), 3_000_000));
        let d = frame(12, None);
        assert_eq!(timestamp_spread(&[&a, &d]).device_ns, None);
        assert_eq!(timestamp_spread(&[]), TimestampSpread::default());
    }

    #[test]
    fn synchronized_capture_fires_every_armed_camera_and_reports_failures() {
        let clock = Arc::new(ManualClock::new(Duration::from_secs(100)));
        let mk = |id: &str, faults: MockCameraFaults| {
            let mut c = MockCamera::new(
                MockCamera::default_info(id, 8, 6),
                Arc::new(TestPattern),
                faults,
                clock.clone(),
            )
            .expect("mock");
            c.configure(&HalCameraConfig::default()).expect("configure");
            c.arm(TriggerMode::Software).expect("arm");
            c
        };
        let mut a = mk("c01", MockCameraFaults::default());
        let mut b = mk("c02", MockCameraFaults::default());
        let mut c = mk("c03", MockCameraFaults::default());
        c.disarm().expect("disarm");
        let mut cams: Vec<&mut dyn Camera> = vec![&mut a, &mut b, &mut c];
        let r = capture_synchronized(&mut cams, TriggerMode::Software, Duration::from_millis(100));
        assert!(r.frames[0].is_ok() && r.frames[1].is_ok());
        assert_eq!(
            r.frames[2].as_ref().err().map(|e| e.kind()),
            Some(wheat3dgs_hal::ErrorKind::InvalidConfig)
        );
        assert_eq!(r.spread.frames, 2);
        assert_eq!(
            r.spread.device_ns.is_some(),
            r.frames[0].as_ref().is_ok_and(|f| f.device_timestamp_ns.is_some())
        );
        assert_eq!((a.stats().triggers, b.stats().triggers, c.stats().triggers), (1, 1, 0));
    }

    #[test]
    fn percentiles_use_the_nearest_rank() {
        assert_eq!(percentile(&[], 50.0), None);
        assert_eq!(percentile(&[5, 1, 3], 50.0), Some(3));
        assert_eq!(percentile(&[5, 1, 3], 100.0), Some(5));
        assert_eq!(percentile(&[5, 1, 3], 0.0), Some(1));
    }
}
