//! The mock camera: implements [`Camera`] over a [`FrameSource`] (the application's renderer),
//! simulates exposure time on the [`Clock`], injects the faults of [`MockCameraFaults`]
//! (lost frames, corrupt frames, disconnects and reconnects, and the picture faults of
//! [`super::image_faults`]: blur, over/underexposure, wind), counts [`StreamStats`] and
//! records every call as a [`CameraCall`] and every picture fault as an [`InjectedFaults`].
//!
//! What it does not do: hardware-line triggering (`arm(TriggerMode::Hardware { .. })` is
//! `NotSupported`; its [`CameraInfo::trigger_lines`] is empty).

use std::collections::VecDeque;
use std::fmt;
use std::sync::Arc;
use std::time::Duration;

use rand::seq::index;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::camera::{
    payload_checksum, Camera, CameraConfig, CameraInfo, Frame, FrameData, PixelFormat, Roi, StreamStats,
    TriggerMode,
};
use crate::clock::Clock;
use crate::error::HalError;
use crate::faults::{device_rng, CorruptKind, MockCameraFaults};
use crate::mock::image_faults;

/// Mixed into the seed of the picture-fault stream.
const IMAGE_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;

/// What a [`FrameSource`] is asked to render: one exposure of one camera.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRequest {
    /// Frame number of this camera (0, 1, ... per trigger).
    pub sequence: u64,
    /// Clock reading at the trigger (since the Unix epoch).
    pub trigger_time: Duration,
    /// Sensor region to render; the frame is `roi.width` x `roi.height`.
    pub roi: Roi,
    /// Pixel format to deliver.
    pub format: PixelFormat,
    /// Exposure in force at the trigger, microseconds.
    pub exposure_us: f64,
    /// Gain in force at the trigger, dB.
    pub gain_db: f64,
}

impl FrameRequest {
    /// Width of the frame to render.
    pub fn width(&self) -> u32 {
        self.roi.width
    }

    /// Height of the frame to render.
    pub fn height(&self) -> u32 {
        self.roi.height
    }
}

/// The picture content of mock cameras, supplied by the application (the simulator renders
/// the plot from the camera's pose at the rig position it knows). Must return a frame of
/// exactly `request.roi` size in `request.format`; errors are passed on with their kind.
/// It is called from `grab`, for frames that are not lost to injected timeouts.
pub trait FrameSource: Send + Sync {
    /// Renders exposure `request` of camera `camera_id`.
    fn render(&self, camera_id: &str, request: &FrameRequest) -> Result<FrameData, HalError>;
}

impl<F> FrameSource for F
where
    F: Fn(&str, &FrameRequest) -> Result<FrameData, HalError> + Send + Sync,
{
    fn render(&self, camera_id: &str, request: &FrameRequest) -> Result<FrameData, HalError> {
        self(camera_id, request)
    }
}

/// A built-in [`FrameSource`]: a deterministic test pattern. Sensor pixel `(x, y)` of frame
/// `s` is `R = (x + s) mod 256`, `G = (y + 3 s) mod 256`, `B = ` low byte of the camera id's
/// FNV-1a hash; Mono8 is its Rec. 601 luma.
#[derive(Clone, Copy, Debug, Default)]
pub struct TestPattern;

impl FrameSource for TestPattern {
    fn render(&self, camera_id: &str, request: &FrameRequest) -> Result<FrameData, HalError> {
        let blue = camera_id
            .bytes()
            .fold(0xcbf2_9ce4_8422_2325_u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
            .to_le_bytes()[0];
        let s = request.sequence;
        let Roi { x, y, width, height } = request.roi;
        let mut data = Vec::with_capacity(width as usize * height as usize * 3);
        for row in u64::from(y)..u64::from(y) + u64::from(height) {
            for col in u64::from(x)..u64::from(x) + u64::from(width) {
                data.push((col.wrapping_add(s) % 256) as u8);
                data.push((row.wrapping_add(s.wrapping_mul(3)) % 256) as u8);
                data.push(blue);
            }
        }
        FrameData::new(width, height, PixelFormat::Rgb8, data)?.to_format(request.format)
    }
}

/// One call made to a [`MockCamera`], in order, whatever its result.
#[derive(Clone, Debug, PartialEq)]
pub enum CameraCall {
    /// `configure(config)`.
    Configure(CameraConfig),
    /// `arm(mode)`.
    Arm(TriggerMode),
    /// `disarm()`.
    Disarm,
    /// `trigger()`.
    Trigger,
    /// `grab(timeout)`.
    Grab {
        /// The timeout passed.
        timeout: Duration,
    },
}

/// The picture faults injected into one delivered frame (see [`MockCamera::injected`]).
#[derive(Clone, Debug, PartialEq)]
pub struct InjectedFaults {
    /// Sequence number of the frame.
    pub sequence: u64,
    /// Blurred by `blur_sigma_px`.
    pub blur: bool,
    /// Gain `overexpose_gain` applied.
    pub overexposed: bool,
    /// Gain `underexpose_gain` applied (not when overexposed too).
    pub underexposed: bool,
    /// Displacement `(dx, dy)` of the picture, pixels, when the wind moved the canopy.
    pub wind: Option<(f64, f64)>,
}

impl InjectedFaults {
    /// Whether any fault struck the frame.
    pub fn any(&self) -> bool {
        self.blur || self.overexposed || self.underexposed || self.wind.is_some()
    }
}

/// A simulated camera; see the module docs.
pub struct MockCamera {
    info: CameraInfo,
    config: CameraConfig,
    roi: Roi,
    source: Arc<dyn FrameSource>,
    clock: Arc<dyn Clock>,
    faults: MockCameraFaults,
    rng: ChaCha8Rng,
    /// Draws of the picture faults: a stream of its own, so adding them left the outcomes of
    /// the link faults of every existing seed unchanged.
    image_rng: ChaCha8Rng,
    injected: Vec<InjectedFaults>,
    opened_at: Duration,
    armed: Option<TriggerMode>,
    pending: VecDeque<FrameRequest>,
    next_sequence: u64,
    frames_since_connect: u64,
    lost_at: Option<Duration>,
    has_disconnected: bool,
    stats: StreamStats,
    calls: Vec<CameraCall>,
}

impl fmt::Debug for MockCamera {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MockCamera")
            .field("id", &self.info.id)
            .field("armed", &self.armed)
            .field("pending", &self.pending.len())
            .field("lost_at", &self.lost_at)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl MockCamera {
    /// Capabilities of a typical mock camera `id` with a `width` x `height` sensor: RGB8 and
    /// Mono8, exposure 10 us .. 1 s, gain 0 .. 24 dB, no trigger lines.
    pub fn default_info(id: &str, width: u32, height: u32) -> CameraInfo {
        CameraInfo {
            id: id.to_string(),
            serial: format!("MOCK-{id}"),
            vendor: "wheat3dgs".to_string(),
            model: "mock camera".to_string(),
            width,
            height,
            pixel_formats: vec![PixelFormat::Rgb8, PixelFormat::Mono8],
            exposure_range_us: (10.0, 1_000_000.0),
            gain_range_db: (0.0, 24.0),
            trigger_lines: Vec::new(),
        }
    }

    /// A mock camera described by `info`, drawing pictures from `source`, injecting `faults`
    /// and running on `clock`. Starts disarmed with [`CameraConfig::default`] (its pixel
    /// format replaced by the first of `info.pixel_formats`, its exposure clamped to the
    /// range). `InvalidConfig` for invalid `faults` or `info`.
    pub fn new(
        info: CameraInfo,
        source: Arc<dyn FrameSource>,
        faults: MockCameraFaults,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, HalError> {
        let what = format!("mock camera {}", info.id);
        let issues = faults.validate();
        if !issues.is_empty() {
            return Err(HalError::from_issues(&format!("{what} faults"), &issues));
        }
        let Some(&format) = info.pixel_formats.first() else {
            return Err(HalError::invalid_config(format!("{what}: info lists no pixel formats")));
        };
        let (emin, emax) = info.exposure_range_us;
        let (gmin, gmax) = info.gain_range_db;
        if !(emin <= emax && gmin <= gmax) {
            return Err(HalError::invalid_config(format!(
                "{what}: exposure range ({emin}, {emax}) us or gain range ({gmin}, {gmax}) dB is empty"
            )));
        }
        let defaults = CameraConfig::default();
        let config = CameraConfig {
            pixel_format: format,
            exposure_us: defaults.exposure_us.clamp(emin, emax),
            gain_db: defaults.gain_db.clamp(gmin, gmax),
            roi: None,
        };
        let roi = info.check_config(&config)?;
        let rng = device_rng(faults.seed, &info.id);
        let image_rng = device_rng(faults.seed ^ IMAGE_STREAM, &info.id);
        let now = clock.now();
        let missing = faults.disconnect_after_frames == Some(0);
        Ok(MockCamera {
            info,
            config,
            roi,
            source,
            clock,
            rng,
            image_rng,
            injected: Vec::new(),
            opened_at: now,
            armed: None,
            pending: VecDeque::new(),
            next_sequence: 0,
            frames_since_connect: 0,
            lost_at: missing.then_some(now),
            has_disconnected: missing,
            stats: StreamStats { disconnects: u64::from(missing), ..StreamStats::default() },
            calls: Vec::new(),
            faults,
        })
    }

    /// The calls made so far, oldest first.
    pub fn calls(&self) -> &[CameraCall] {
        &self.calls
    }

    /// The calls made so far, clearing the record.
    pub fn take_calls(&mut self) -> Vec<CameraCall> {
        std::mem::take(&mut self.calls)
    }

    /// The picture faults injected so far, one entry per delivered frame that had any, oldest
    /// first.
    pub fn injected(&self) -> &[InjectedFaults] {
        &self.injected
    }

    /// Draws the picture faults of frame `sequence` (five draws per delivered frame, whatever
    /// the rates, so outcomes depend only on seed and frame order) and applies them: wind, then
    /// blur, then exposure.
    fn inject_picture_faults(&mut self, sequence: u64, image: &mut FrameData) {
        let f = &self.faults;
        let u: [f64; 5] = std::array::from_fn(|_| self.image_rng.gen::<f64>());
        if f.image_fault_frames.is_some_and(|n| sequence >= n) {
            return;
        }
        let angle = u[4] * std::f64::consts::TAU;
        let hit = InjectedFaults {
            sequence,
            blur: u[0] < f.blur_rate,
            overexposed: u[1] < f.overexpose_rate,
            underexposed: u[1] >= f.overexpose_rate && u[2] < f.underexpose_rate,
            wind: (u[3] < f.wind_rate)
                .then(|| (f.wind_shift_px * angle.cos(), f.wind_shift_px * angle.sin())),
        };
        if !hit.any() {
            return;
        }
        if let Some((dx, dy)) = hit.wind {
            image_faults::shift(image, dx, dy);
        }
        if hit.blur {
            image_faults::blur(image, f.blur_sigma_px);
        }
        if hit.overexposed {
            image_faults::gain(image, f.overexpose_gain);
        } else if hit.underexposed {
            image_faults::gain(image, f.underexpose_gain);
        }
        self.injected.push(hit);
    }

    /// The fault settings.
    pub fn faults(&self) -> &MockCameraFaults {
        &self.faults
    }

    /// Exposures triggered but not yet grabbed.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    fn reconnect_at(&self, lost_at: Duration) -> Option<Duration> {
        self.faults.reconnect_after_ms.map(|ms| lost_at + Duration::from_millis(ms))
    }

    /// Reconnects if the outage is over; `Disconnected` while it lasts.
    fn check_link(&mut self) -> Result<(), HalError> {
        let Some(lost_at) = self.lost_at else {
            return Ok(());
        };
        let now = self.clock.now();
        match self.reconnect_at(lost_at) {
            Some(back) if now >= back => {
                self.lost_at = None;
                self.frames_since_connect = 0;
                self.stats.reconnects += 1;
                Ok(())
            }
            back => {
                let down_ms = now.saturating_sub(lost_at).as_millis();
                let when = match back {
                    Some(b) => format!("back in {} ms", b.saturating_sub(now).as_millis()),
                    None => "does not come back".to_string(),
                };
                Err(HalError::disconnected(format!(
                    "mock camera {} is disconnected (lost {down_ms} ms ago, {when})",
                    self.info.id
                )))
            }
        }
    }

    fn lose_link(&mut self) {
        self.lost_at = Some(self.clock.now());
        self.has_disconnected = true;
        self.pending.clear();
        self.stats.disconnects += 1;
    }

    fn wait_until(&self, deadline: Duration) {
        let now = self.clock.now();
        if deadline > now {
            self.clock.sleep(deadline - now);
        }
    }

    fn render(&self, request: &FrameRequest) -> Result<FrameData, HalError> {
        let id = &self.info.id;
        let seq = request.sequence;
        let image = self.source.render(id, request).map_err(|e| {
            HalError::new(e.kind(), format!("mock camera {id}, frame {seq}: frame source: {}", e.message()))
        })?;
        let size_ok = image.width == request.roi.width && image.height == request.roi.height;
        if !size_ok || image.format != request.format || image.check_len().is_err() {
            return Err(HalError::other(format!(
                "mock camera {id}, frame {seq}: frame source returned a {}x{} {} frame of {} bytes for a request of {}x{} {}",
                image.width,
                image.height,
                image.format,
                image.data.len(),
                request.roi.width,
                request.roi.height,
                request.format
            )));
        }
        Ok(image)
    }
}

impl Camera for MockCamera {
    fn info(&self) -> &CameraInfo {
        &self.info
    }

    fn config(&self) -> &CameraConfig {
        &self.config
    }

    fn configure(&mut self, config: &CameraConfig) -> Result<(), HalError> {
        self.calls.push(CameraCall::Configure(config.clone()));
        self.check_link()?;
        let roi = self.info.check_config(config)?;
        if self.armed.is_some() && (roi != self.roi || config.pixel_format != self.config.pixel_format) {
            return Err(HalError::invalid_config(format!(
                "mock camera {}: pixel format and ROI cannot change while armed; disarm first",
                self.info.id
            )));
        }
        self.config = config.clone();
        self.roi = roi;
        Ok(())
    }

    fn arm(&mut self, mode: TriggerMode) -> Result<(), HalError> {
        self.calls.push(CameraCall::Arm(mode));
        self.check_link()?;
        if let TriggerMode::Hardware { line } = mode {
            return Err(HalError::not_supported(format!(
                "mock camera {} has no hardware trigger input (asked for line {line}); use software triggering",
                self.info.id
            )));
        }
        self.armed = Some(mode);
        self.pending.clear();
        Ok(())
    }

    fn disarm(&mut self) -> Result<(), HalError> {
        self.calls.push(CameraCall::Disarm);
        self.check_link()?;
        self.armed = None;
        self.pending.clear();
        Ok(())
    }

    fn trigger(&mut self) -> Result<(), HalError> {
        self.calls.push(CameraCall::Trigger);
        self.check_link()?;
        if self.armed != Some(TriggerMode::Software) {
            return Err(HalError::invalid_config(format!(
                "mock camera {}: trigger() needs arm(TriggerMode::Software) first",
                self.info.id
            )));
        }
        let request = FrameRequest {
            sequence: self.next_sequence,
            trigger_time: self.clock.now(),
            roi: self.roi,
            format: self.config.pixel_format,
            exposure_us: self.config.exposure_us,
            gain_db: self.config.gain_db,
        };
        self.next_sequence += 1;
        self.stats.triggers += 1;
        self.pending.push_back(request);
        Ok(())
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame, HalError> {
        self.calls.push(CameraCall::Grab { timeout });
        self.check_link()?;
        let id = self.info.id.clone();
        let timeout_ms = timeout.as_secs_f64() * 1e3;
        if self.armed.is_none() {
            return Err(HalError::invalid_config(format!("mock camera {id}: grab() needs arm() first")));
        }
        let start = self.clock.now();
        let deadline = start.checked_add(timeout).unwrap_or(Duration::MAX);
        let Some(request) = self.pending.pop_front() else {
            self.wait_until(deadline);
            self.stats.timeouts += 1;
            return Err(HalError::timeout(format!(
                "mock camera {id}: no frame within {timeout_ms} ms (nothing triggered)"
            )));
        };
        // The exposure ends `exposure_us` after the trigger; a grab that gives up earlier
        // leaves the frame pending.
        let ready_at = Duration::try_from_secs_f64(request.exposure_us * 1e-6)
            .ok()
            .and_then(|e| request.trigger_time.checked_add(e))
            .unwrap_or(Duration::MAX);
        if ready_at > deadline {
            let sequence = request.sequence;
            self.pending.push_front(request);
            self.wait_until(deadline);
            self.stats.timeouts += 1;
            return Err(HalError::timeout(format!(
                "mock camera {id}: frame {sequence} still exposing after {timeout_ms} ms"
            )));
        }
        self.wait_until(ready_at);
        // Both draws happen for every frame so outcomes depend only on seed and frame order.
        let lost = self.rng.gen::<f64>() < self.faults.timeout_rate;
        let corrupt = self.rng.gen::<f64>() < self.faults.corrupt_rate;
        if lost {
            self.wait_until(deadline);
            self.stats.timeouts += 1;
            return Err(HalError::timeout(format!(
                "mock camera {id}: frame {} lost, no frame within {timeout_ms} ms",
                request.sequence
            )));
        }
        let mut image = self.render(&request)?;
        self.inject_picture_faults(request.sequence, &mut image);
        let checksum = payload_checksum(&image.data);
        if corrupt {
            let len = image.data.len();
            match self.faults.corrupt_kind {
                CorruptKind::Truncated => {
                    self.stats.incomplete += 1;
                    let received = self.rng.gen_range(0..len);
                    return Err(HalError::incomplete(format!(
                        "mock camera {id}: frame {} incomplete, received {received} of {len} bytes",
                        request.sequence
                    )));
                }
                CorruptKind::BitFlip => {
                    // One or two distinct bits: CRC-32 detects every such error.
                    let flips = self.rng.gen_range(1..=2).min(len * 8);
                    for bit in index::sample(&mut self.rng, len * 8, flips) {
                        image.data[bit / 8] ^= 1 << (bit % 8);
                    }
                }
            }
        }
        let device_ns = request.trigger_time.saturating_sub(self.opened_at).as_nanos();
        let frame = Frame {
            sequence: request.sequence,
            device_timestamp_ns: Some(u64::try_from(device_ns).unwrap_or(u64::MAX)),
            host_timestamp: self.clock.now(),
            checksum: Some(checksum),
            image,
        };
        self.stats.frames_delivered += 1;
        self.frames_since_connect += 1;
        if let Some(n) = self.faults.disconnect_after_frames {
            let again = self.faults.disconnect_repeat || !self.has_disconnected;
            if again && self.frames_since_connect == n {
                self.lose_link();
            }
        }
        Ok(frame)
    }

    fn is_connected(&self) -> bool {
        match self.lost_at {
            None => true,
            Some(lost_at) => self.reconnect_at(lost_at).is_some_and(|back| self.clock.now() >= back),
        }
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

    const T0: Duration = Duration::from_secs(1_000);
    const TIMEOUT: Duration = Duration::from_millis(100);

    fn camera_with(id: &str, faults: MockCameraFaults) -> (MockCamera, Arc<ManualClock>) {
        let clock = Arc::new(ManualClock::new(T0));
        let cam =
            MockCamera::new(MockCamera::default_info(id, 4, 3), Arc::new(TestPattern), faults, clock.clone())
                .expect("valid mock camera");
        (cam, clock)
    }

    fn armed(id: &str, faults: MockCameraFaults) -> (MockCamera, Arc<ManualClock>) {
        let (mut cam, clock) = camera_with(id, faults);
        cam.arm(TriggerMode::Software).expect("arm");
        (cam, clock)
    }

    /// Triggers and grabs `n` frames; `Ok(sequence)` or `Err(kind)` per frame.
    fn run(cam: &mut MockCamera, n: usize) -> Vec<Result<u64, ErrorKind>> {
        (0..n)
            .map(|_| {
                cam.trigger().map_err(|e| e.kind())?;
                cam.grab(TIMEOUT).map(|f| f.sequence).map_err(|e| e.kind())
            })
            .collect()
    }

    #[test]
    fn triggered_frames_arrive_in_order_with_metadata() {
        let (mut cam, clock) = armed("c01", MockCameraFaults::default());
        for _ in 0..3 {
            cam.trigger().expect("trigger");
        }
        assert_eq!(cam.pending(), 3);
        let exposure = Duration::from_millis(10);
        for seq in 0..3 {
            let f = cam.grab(TIMEOUT).expect("frame");
            assert_eq!(f.sequence, seq);
            assert_eq!((f.image.width, f.image.height), (4, 3));
            assert_eq!(f.image.format, PixelFormat::Rgb8);
            assert_eq!(f.image.data.len(), 36);
            f.verify().expect("intact payload");
            // All three were triggered at T0 and expose 10 ms (the default exposure).
            assert_eq!(f.host_timestamp, T0 + exposure);
            assert_eq!(f.device_timestamp_ns, Some(0));
            // TestPattern: pixel (1, 2) of frame s is R = 1 + s, G = 2 + 3 s.
            let px = &f.image.data[(2 * 4 + 1) * 3..(2 * 4 + 1) * 3 + 2];
            assert_eq!(px, [1 + seq as u8, 2 + 3 * seq as u8]);
        }
        assert_eq!(clock.now(), T0 + exposure);
        let s = cam.stats();
        assert_eq!((s.triggers, s.frames_delivered, s.timeouts), (3, 3, 0));
    }

    #[test]
    fn grab_with_nothing_triggered_times_out_on_the_clock() {
        let (mut cam, clock) = armed("c01", MockCameraFaults::default());
        let e = cam.grab(TIMEOUT).expect_err("timeout");
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.message().contains("nothing triggered"), "{e}");
        assert_eq!(clock.now(), T0 + TIMEOUT);
        assert_eq!(cam.stats().timeouts, 1);
    }

    #[test]
    fn exposure_longer_than_the_timeout_leaves_the_frame_pending() {
        let (mut cam, clock) = armed("c01", MockCameraFaults::default());
        let long = CameraConfig { exposure_us: 250_000.0, ..CameraConfig::default() };
        cam.configure(&long).expect("exposure may change while armed");
        cam.trigger().expect("trigger");
        let e = cam.grab(TIMEOUT).expect_err("still exposing");
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.message().contains("frame 0 still exposing"), "{e}");
        assert_eq!(cam.pending(), 1);
        let f = cam.grab(Duration::from_millis(200)).expect("done now");
        assert_eq!(f.sequence, 0);
        assert_eq!(clock.now(), T0 + Duration::from_millis(250));
    }

    #[test]
    fn timeout_rate_is_reproducible_per_seed_and_near_the_rate() {
        let n = 10_000;
        let faults = |seed| MockCameraFaults { timeout_rate: 0.1, seed, ..Default::default() };
        let (mut a, _) = armed("c01", faults(7));
        let (mut b, _) = armed("c01", faults(7));
        let (mut c, _) = armed("c01", faults(8));
        let ra = run(&mut a, n);
        assert_eq!(ra, run(&mut b, n), "same seed, same outcomes");
        assert_ne!(ra, run(&mut c, n), "another seed, other outcomes");
        let timeouts = ra.iter().filter(|r| **r == Err(ErrorKind::Timeout)).count();
        assert_eq!(timeouts as u64, a.stats().timeouts);
        assert_eq!((n - timeouts) as u64, a.stats().frames_delivered);
        // Binomial(10 000, 0.1): sd = 30; accept 5 sd.
        assert!(timeouts.abs_diff(1_000) <= 150, "{timeouts} timeouts");
        // Lost frames leave gaps in the sequence numbers.
        let delivered: Vec<u64> = ra.iter().filter_map(|r| r.ok()).collect();
        assert!(delivered.windows(2).all(|w| w[0] < w[1]));
        assert!(delivered.len() < n && (*delivered.last().unwrap_or(&0) as usize) < n);
    }

    #[test]
    fn timeout_rate_extremes() {
        let (mut never, _) = armed("c01", MockCameraFaults::default());
        assert!(run(&mut never, 200).iter().all(Result::is_ok));
        let always = MockCameraFaults { timeout_rate: 1.0, ..Default::default() };
        let (mut cam, clock) = armed("c01", always);
        assert!(run(&mut cam, 5).iter().all(|r| *r == Err(ErrorKind::Timeout)));
        // Each lost frame costs the whole timeout of its grab.
        assert_eq!(clock.now(), T0 + 5 * TIMEOUT);
    }

    #[test]
    fn cameras_sharing_a_fault_config_fail_independently() {
        let faults = MockCameraFaults { timeout_rate: 0.5, seed: 1, ..Default::default() };
        let (mut a, _) = armed("c01", faults.clone());
        let (mut b, _) = armed("c02", faults);
        assert_ne!(run(&mut a, 64), run(&mut b, 64));
    }

    #[test]
    fn disconnect_after_n_frames_then_reconnect_after_m_ms() {
        let faults = MockCameraFaults {
            disconnect_after_frames: Some(3),
            reconnect_after_ms: Some(500),
            ..Default::default()
        };
        let (mut cam, clock) = armed("c01", faults);
        assert_eq!(run(&mut cam, 3), vec![Ok(0), Ok(1), Ok(2)]);
        let lost_at = clock.now();
        assert!(!cam.is_connected());
        for _ in 0..3 {
            let e = cam.trigger().expect_err("lost");
            assert_eq!(e.kind(), ErrorKind::Disconnected);
            assert_eq!(cam.grab(TIMEOUT).err().map(|e| e.kind()), Some(ErrorKind::Disconnected));
        }
        assert_eq!(clock.now(), lost_at, "calls on a lost camera do not wait");
        clock.advance(Duration::from_millis(499));
        let e = cam.trigger().expect_err("still lost");
        assert!(e.message().contains("lost 499 ms ago, back in 1 ms"), "{e}");
        clock.advance(Duration::from_millis(1));
        assert!(cam.is_connected());
        // Settings and trigger mode survive; sequence numbers continue.
        assert_eq!(run(&mut cam, 4), vec![Ok(3), Ok(4), Ok(5), Ok(6)]);
        let s = cam.stats();
        assert_eq!((s.disconnects, s.reconnects, s.frames_delivered), (1, 1, 7));
    }

    #[test]
    fn disconnect_repeat_drops_again_after_another_n_frames() {
        let faults = MockCameraFaults {
            disconnect_after_frames: Some(2),
            reconnect_after_ms: Some(100),
            disconnect_repeat: true,
            ..Default::default()
        };
        let (mut cam, clock) = armed("c01", faults);
        for round in 0..3 {
            assert_eq!(run(&mut cam, 2).len(), 2);
            assert!(run(&mut cam, 1)[0] == Err(ErrorKind::Disconnected), "round {round}");
            clock.advance(Duration::from_millis(100));
        }
        assert_eq!(cam.stats().disconnects, 3);
        assert_eq!(cam.stats().reconnects, 2);
    }

    #[test]
    fn camera_without_reconnect_stays_lost_and_zero_means_missing_at_start() {
        let lost = MockCameraFaults { disconnect_after_frames: Some(1), ..Default::default() };
        let (mut cam, clock) = armed("c01", lost);
        assert_eq!(run(&mut cam, 1), vec![Ok(0)]);
        clock.advance(Duration::from_secs(3_600));
        let e = cam.trigger().expect_err("lost for good");
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(e.message().contains("does not come back"), "{e}");

        let missing = MockCameraFaults { disconnect_after_frames: Some(0), ..Default::default() };
        let (mut cam, _) = camera_with("c02", missing);
        assert!(!cam.is_connected());
        assert_eq!(cam.arm(TriggerMode::Software).err().map(|e| e.kind()), Some(ErrorKind::Disconnected));
        assert_eq!(cam.stats().disconnects, 1);
    }

    #[test]
    fn truncated_frames_are_reported_incomplete() {
        let faults = MockCameraFaults { corrupt_rate: 1.0, ..Default::default() };
        let (mut cam, _) = armed("c01", faults);
        let e = {
            cam.trigger().expect("trigger");
            cam.grab(TIMEOUT).expect_err("incomplete")
        };
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().contains("of 36 bytes"), "{e}");
        assert!(run(&mut cam, 9).iter().all(|r| *r == Err(ErrorKind::Incomplete)));
        assert_eq!(cam.stats().incomplete, 10);
        assert_eq!(cam.stats().frames_delivered, 0);
    }

    #[test]
    fn bit_flipped_frames_are_delivered_and_fail_verify() {
        let n = 2_000;
        let faults = MockCameraFaults {
            corrupt_rate: 0.3,
            corrupt_kind: CorruptKind::BitFlip,
            seed: 3,
            ..Default::default()
        };
        let (mut cam, _) = armed("c01", faults);
        let mut bad: u64 = 0;
        for _ in 0..n {
            cam.trigger().expect("trigger");
            let f = cam.grab(TIMEOUT).expect("delivered");
            if let Err(e) = f.verify() {
                assert_eq!(e.kind(), ErrorKind::Incomplete);
                bad += 1;
            }
        }
        assert_eq!(cam.stats().frames_delivered, n);
        // Every flipped frame is detected, so `bad` ~ Binomial(2000, 0.3): sd = 20.5; accept 5 sd.
        assert!(bad.abs_diff(600) <= 103, "{bad} corrupt frames");
    }

    /// Triggers and grabs `n` frames of a 16x12 test pattern; their payloads.
    fn pictures(faults: MockCameraFaults, n: usize) -> (Vec<Vec<u8>>, Vec<InjectedFaults>) {
        let clock = Arc::new(ManualClock::new(T0));
        let mut cam =
            MockCamera::new(MockCamera::default_info("c03", 16, 12), Arc::new(TestPattern), faults, clock)
                .expect("camera");
        cam.arm(TriggerMode::Software).expect("arm");
        let frames = (0..n)
            .map(|_| {
                cam.trigger().expect("trigger");
                let f = cam.grab(TIMEOUT).expect("frame");
                f.verify().expect("picture faults keep the checksum right");
                f.image.data
            })
            .collect();
        (frames, cam.injected().to_vec())
    }

    #[test]
    fn picture_faults_are_deterministic_by_seed_and_near_their_rates() {
        let faults = |seed| MockCameraFaults {
            blur_rate: 0.3,
            overexpose_rate: 0.1,
            underexpose_rate: 0.1,
            wind_rate: 0.2,
            seed,
            ..Default::default()
        };
        let n = 400;
        let (a, ia) = pictures(faults(5), n);
        let (b, ib) = pictures(faults(5), n);
        let (_, ic) = pictures(faults(6), n);
        assert_eq!(a, b, "same seed, same pictures");
        assert_eq!(ia, ib);
        assert_ne!(ia, ic, "another seed, other faults");
        let count = |f: fn(&InjectedFaults) -> bool| ia.iter().filter(|i| f(i)).count();
        // Binomial(400, p): accept 5 sd.
        assert!(count(|i| i.blur).abs_diff(120) <= 46, "{}", count(|i| i.blur));
        assert!(count(|i| i.wind.is_some()).abs_diff(80) <= 40);
        assert!(count(|i| i.overexposed).abs_diff(40) <= 30);
        assert!(count(|i| i.underexposed).abs_diff(36) <= 30);
        assert!(ia.iter().all(|i| !(i.overexposed && i.underexposed)));
        for i in &ia {
            if let Some((dx, dy)) = i.wind {
                assert!(((dx * dx + dy * dy).sqrt() - 2.0).abs() < 1e-9);
            }
        }
        // Clean frames are the test pattern itself.
        let (clean, none) = pictures(MockCameraFaults::default(), n);
        assert!(none.is_empty());
        for (s, frame) in clean.iter().enumerate() {
            if !ia.iter().any(|i| i.sequence == s as u64) {
                assert_eq!(&a[s], frame, "frame {s} has no fault");
            } else {
                assert_ne!(&a[s], frame, "frame {s} has one");
            }
        }
        // Link-fault outcomes of a seed do not depend on the picture faults.
        let link =
            |blur_rate| MockCameraFaults { timeout_rate: 0.3, blur_rate, seed: 2, ..Default::default() };
        let (mut x, _) = armed("c01", link(0.0));
        let (mut y, _) = armed("c01", link(0.5));
        assert_eq!(run(&mut x, 200), run(&mut y, 200));
    }

    #[test]
    fn picture_faults_limited_to_the_first_frames_and_their_effects() {
        let faults = MockCameraFaults {
            blur_rate: 1.0,
            underexpose_rate: 1.0,
            image_fault_frames: Some(2),
            ..Default::default()
        };
        let (frames, injected) = pictures(faults, 4);
        assert_eq!(injected.iter().map(|i| i.sequence).collect::<Vec<_>>(), [0, 1]);
        assert!(injected.iter().all(|i| i.blur && i.underexposed && !i.overexposed && i.wind.is_none()));
        let (clean, _) = pictures(MockCameraFaults::default(), 4);
        assert_eq!(frames[2..], clean[2..]);
        // Underexposed: at most a tenth of the brightest value, plus rounding.
        let max = |d: &[u8]| d.iter().copied().max().unwrap_or(0);
        assert!(u32::from(max(&frames[0])) <= u32::from(max(&clean[0])) / 10 + 1);
        let over = MockCameraFaults { overexpose_rate: 1.0, ..Default::default() };
        let (bright, _) = pictures(over, 1);
        let want: Vec<u8> = clean[0].iter().map(|&v| (u32::from(v) * 4).min(255) as u8).collect();
        assert_eq!(bright[0], want, "gain 4, clipped at 255");
        let windy = MockCameraFaults { wind_rate: 1.0, wind_shift_px: 3.0, ..Default::default() };
        let (moved, inj) = pictures(windy, 2);
        assert!(inj.len() == 2 && inj[0].wind != inj[1].wind);
        assert_ne!(moved[0], clean[0]);
    }

    #[test]
    fn hardware_trigger_and_call_order_errors() {
        let (mut cam, _) = camera_with("c01", MockCameraFaults::default());
        let e = cam.arm(TriggerMode::Hardware { line: 1 }).expect_err("no lines");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
        assert!(e.message().contains("no hardware trigger input"), "{e}");
        assert_eq!(cam.trigger().err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        assert_eq!(cam.grab(TIMEOUT).err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        cam.arm(TriggerMode::Software).expect("arm");
        let roi =
            CameraConfig { roi: Some(Roi { x: 1, y: 1, width: 2, height: 2 }), ..CameraConfig::default() };
        let e = cam.configure(&roi).expect_err("ROI locked while armed");
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        cam.trigger().expect("trigger");
        cam.disarm().expect("disarm");
        assert_eq!(cam.pending(), 0, "disarm drops pending exposures");
        cam.configure(&roi).expect("ROI may change while disarmed");
        let bad = CameraConfig { gain_db: 40.0, ..CameraConfig::default() };
        assert_eq!(cam.configure(&bad).err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        assert_eq!(cam.config(), &roi, "a rejected config changes nothing");
    }

    #[test]
    fn roi_and_pixel_format_reach_the_frame_source() {
        let (mut cam, _) = camera_with("c01", MockCameraFaults::default());
        let cfg = CameraConfig {
            pixel_format: PixelFormat::Mono8,
            roi: Some(Roi { x: 2, y: 1, width: 2, height: 2 }),
            ..CameraConfig::default()
        };
        cam.configure(&cfg).expect("configure");
        cam.arm(TriggerMode::Software).expect("arm");
        cam.trigger().expect("trigger");
        let f = cam.grab(TIMEOUT).expect("frame");
        assert_eq!((f.image.width, f.image.height, f.image.format), (2, 2, PixelFormat::Mono8));
        // The same pixels cut from a full RGB frame and converted must match.
        let full = TestPattern
            .render(
                "c01",
                &FrameRequest {
                    sequence: 0,
                    trigger_time: T0,
                    roi: Roi::full(4, 3),
                    format: PixelFormat::Rgb8,
                    exposure_us: 1e4,
                    gain_db: 0.0,
                },
            )
            .expect("render");
        let want = full
            .crop(Roi { x: 2, y: 1, width: 2, height: 2 })
            .and_then(|c| c.to_format(PixelFormat::Mono8))
            .expect("crop");
        assert_eq!(f.image, want);
    }

    #[test]
    fn frame_source_failures_keep_their_kind_and_bad_sizes_are_caught() {
        let clock: Arc<dyn Clock> = Arc::new(ManualClock::new(T0));
        let failing = |_: &str, r: &FrameRequest| -> Result<FrameData, HalError> {
            if r.sequence == 0 {
                Err(HalError::not_supported("scene has no plot"))
            } else {
                FrameData::new(1, 1, PixelFormat::Rgb8, vec![0; 3])
            }
        };
        let mut cam = MockCamera::new(
            MockCamera::default_info("c05", 4, 3),
            Arc::new(failing),
            MockCameraFaults::default(),
            clock,
        )
        .expect("camera");
        cam.arm(TriggerMode::Software).expect("arm");
        cam.trigger().expect("trigger");
        let e = cam.grab(TIMEOUT).expect_err("source error");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
        assert_eq!(e.message(), "mock camera c05, frame 0: frame source: scene has no plot");
        cam.trigger().expect("trigger");
        let e = cam.grab(TIMEOUT).expect_err("wrong size");
        assert_eq!(e.kind(), ErrorKind::Other);
        assert!(
            e.message().contains("returned a 1x1 rgb8 frame of 3 bytes for a request of 4x3 rgb8"),
            "{e}"
        );
    }

    #[test]
    fn calls_are_recorded_in_order() {
        let (mut cam, _) = camera_with("c01", MockCameraFaults::default());
        let cfg = CameraConfig { exposure_us: 500.0, ..CameraConfig::default() };
        cam.configure(&cfg).expect("configure");
        let _ = cam.arm(TriggerMode::Hardware { line: 0 });
        cam.arm(TriggerMode::Software).expect("arm");
        cam.trigger().expect("trigger");
        cam.grab(TIMEOUT).expect("frame");
        cam.disarm().expect("disarm");
        assert_eq!(
            cam.take_calls(),
            vec![
                CameraCall::Configure(cfg),
                CameraCall::Arm(TriggerMode::Hardware { line: 0 }),
                CameraCall::Arm(TriggerMode::Software),
                CameraCall::Trigger,
                CameraCall::Grab { timeout: TIMEOUT },
                CameraCall::Disarm,
            ]
        );
        assert!(cam.calls().is_empty());
    }

    #[test]
    fn invalid_faults_or_info_are_rejected_at_construction() {
        let clock: Arc<dyn Clock> = Arc::new(ManualClock::default());
        let faults = MockCameraFaults { timeout_rate: -0.5, ..Default::default() };
        let e = MockCamera::new(
            MockCamera::default_info("c01", 4, 3),
            Arc::new(TestPattern),
            faults,
            clock.clone(),
        )
        .expect_err("bad faults");
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        assert!(e.message().contains("timeout_rate: must be a probability in [0, 1], found -0.5"), "{e}");
        let mut info = MockCamera::default_info("c01", 4, 3);
        info.pixel_formats.clear();
        let e = MockCamera::new(info, Arc::new(TestPattern), MockCameraFaults::default(), clock.clone());
        assert_eq!(e.err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        let e = MockCamera::new(
            MockCamera::default_info("c01", 0, 3),
            Arc::new(TestPattern),
            MockCameraFaults::default(),
            clock,
        );
        assert_eq!(e.err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
    }
}
