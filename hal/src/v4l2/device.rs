//! The V4L2 camera: [`V4l2Camera`] implements [`Camera`] for UVC webcams and other
//! Video4Linux2 capture devices through the `v4l` crate (mmap streaming), and [`discover`]
//! lists the `/dev/video*` nodes with their capabilities and formats.
//!
//! Trigger semantics. A UVC camera has no trigger: once streaming it runs free at its frame
//! rate. [`Camera::arm`] starts streaming (and waits for the first frame, so the camera is
//! really running); [`Camera::trigger`] records the time on CLOCK_MONOTONIC, the clock the
//! driver stamps buffers with; [`Camera::grab`] returns the first frame whose driver
//! timestamp is at or after that time. Frames nobody triggered for are dropped (stale), so a
//! grab never returns a picture taken before its trigger. Expect a trigger-to-frame latency of
//! up to one frame period plus the transfer. The worker keeps dequeuing between triggers so
//! the driver's queue never fills: gaps in the driver's sequence numbers then mean frames the
//! host really lost, counted in [`V4l2Stats::frames_dropped`]. Frame sequence numbers count
//! triggers; a trigger whose grab timed out leaves a gap.
//!
//! Each camera lives on one worker thread that owns the device, its buffer pool and the
//! trigger queue; the handle sends requests over a channel and decodes the raw frames it gets
//! back (MJPEG decoding does not hold up the stream). ENODEV / EIO (the camera unplugged or
//! hung) make the next call fail with `Disconnected`; the call after that opens the device
//! again — by card name or bus info when configured so, so it is found under a new
//! `/dev/videoN` — restoring format, controls and streaming (counted in
//! [`StreamStats::reconnects`]).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use v4l::control::{Control, Description, Type as ControlType, Value};
use v4l::framesize::FrameSizeEnum;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::CaptureStream;
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{Device, FourCC};

use super::acquisition::{Acquisition, BufferMeta, Offer, V4l2Stats, MAX_PENDING_TRIGGERS};
use super::frames::{decode_frame, fourcc_str, timeval_to_ns, V4l2Format};
use super::negotiate::{
    check_capabilities, choose_format, exposure_range_us, exposure_to_v4l2, io_error, resolve_device,
    Negotiated, NodeIdentity, OfferedFormat, SizeRange,
};
use super::settings::V4l2Settings;
use super::V4l2DeviceSummary;
use crate::camera::{Camera, CameraConfig, CameraInfo, Frame, PixelFormat, Roi, StreamStats, TriggerMode};
use crate::clock::Clock;
use crate::error::{ErrorKind, HalError};

/// `V4L2_CID_EXPOSURE_AUTO` (menu: 0 auto, 1 manual, 2 shutter priority, 3 aperture priority).
const CID_EXPOSURE_AUTO: u32 = 0x009a_0901;
/// `V4L2_CID_EXPOSURE_ABSOLUTE` (units of 100 µs).
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_CID_AUTOGAIN` (boolean).
const CID_AUTOGAIN: u32 = 0x0098_0912;
/// `V4L2_CID_GAIN` (device units).
const CID_GAIN: u32 = 0x0098_0913;
const EXPOSURE_AUTO: i64 = 0;
const EXPOSURE_MANUAL: i64 = 1;
const EXPOSURE_APERTURE_PRIORITY: i64 = 3;

/// `POLLIN` (Linux ABI).
const POLLIN: i16 = 0x0001;
/// How long the worker waits for a frame before looking at its request channel again.
const POLL: Duration = Duration::from_millis(20);
/// How long `arm` waits for the first frame after `VIDIOC_STREAMON` (UVC cameras take up to a
/// second to start, longer with auto exposure in the dark).
const FIRST_FRAME: Duration = Duration::from_secs(5);

/// CLOCK_MONOTONIC now, nanoseconds (the clock UVC drivers stamp buffers with).
fn monotonic_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    u64::try_from(t.tv_sec)
        .unwrap_or(0)
        .saturating_mul(1_000_000_000)
        .saturating_add(u64::try_from(t.tv_nsec).unwrap_or(0))
}

/// Runs `f`, turning a panic inside the `v4l` crate (it unwraps on odd driver replies, e.g. a
/// card name that is not UTF-8, and on failed cleanup) into an `Other` error.
fn guarded<T>(what: &str, doing: &str, f: impl FnOnce() -> T) -> Result<T, HalError> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|_| {
        HalError::other(format!("{what}: {doing}: the v4l crate panicked on the driver's reply"))
    })
}

/// Opens `path` and checks it is a capture node; returns the device and its capabilities.
/// `Disconnected` when there is no such node, `NotSupported` when it is not a V4L2 device or
/// not a VIDEO_CAPTURE | STREAMING one.
fn open_node(what: &str, path: &Path) -> Result<(Device, v4l::Capabilities), HalError> {
    let shown = path.display();
    if path.as_os_str().as_encoded_bytes().contains(&0) {
        return Err(HalError::invalid_config(format!("{what}: device path {shown:?} contains a NUL byte")));
    }
    let dev = Device::with_path(path).map_err(|e| io_error(what, &format!("opening {shown}"), e))?;
    let caps = guarded(what, "VIDIOC_QUERYCAP", || dev.query_caps())?.map_err(|e| {
        let base = io_error(what, &format!("{shown}: VIDIOC_QUERYCAP"), e);
        if base.kind() == ErrorKind::NotSupported {
            let cause = base.message().rsplit_once(": ").map_or("", |(_, c)| c).to_string();
            HalError::not_supported(format!(
                "{what}: {shown} is not a V4L2 device (VIDIOC_QUERYCAP: {cause})"
            ))
        } else {
            base
        }
    })?;
    check_capabilities(&format!("{what}: {shown} ({})", caps.card), caps.capabilities.bits())?;
    Ok((dev, caps))
}

/// The formats a device offers with their frame sizes (a format whose sizes cannot be
/// enumerated is listed without sizes).
fn offered_formats(what: &str, dev: &Device) -> Result<Vec<OfferedFormat>, HalError> {
    let descs = guarded(what, "VIDIOC_ENUM_FMT", || dev.enum_formats())?
        .map_err(|e| io_error(what, "VIDIOC_ENUM_FMT", e))?;
    let mut out = Vec::with_capacity(descs.len());
    for d in descs {
        let sizes = guarded(what, "VIDIOC_ENUM_FRAMESIZES", || dev.enum_framesizes(d.fourcc))?
            .unwrap_or_default()
            .into_iter()
            .map(|s| match s.size {
                FrameSizeEnum::Discrete(x) => SizeRange::Discrete { width: x.width, height: x.height },
                FrameSizeEnum::Stepwise(x) => SizeRange::Stepwise {
                    min_width: x.min_width,
                    max_width: x.max_width,
                    step_width: x.step_width,
                    min_height: x.min_height,
                    max_height: x.max_height,
                    step_height: x.step_height,
                },
            })
            .collect();
        out.push(OfferedFormat { fourcc: d.fourcc.repr, description: d.description, sizes });
    }
    Ok(out)
}

/// `/dev/video*` nodes, in number order.
fn video_nodes() -> Result<Vec<PathBuf>, HalError> {
    let dir = std::fs::read_dir("/dev").map_err(|e| HalError::other(format!("listing /dev: {e}")))?;
    let mut nodes: Vec<(u32, PathBuf)> = dir
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name();
            let n = name.to_str()?.strip_prefix("video")?.parse().ok()?;
            Some((n, e.path()))
        })
        .collect();
    nodes.sort();
    Ok(nodes.into_iter().map(|(_, p)| p).collect())
}

/// Lists every `/dev/video*` node: card, driver, bus info, whether it is a capture node and
/// the formats it offers. A node that cannot be opened or queried (permissions, busy) is
/// listed with its error.
pub fn discover() -> Result<Vec<V4l2DeviceSummary>, HalError> {
    let mut out = Vec::new();
    for path in video_nodes()? {
        let shown = path.display().to_string();
        let mut s = V4l2DeviceSummary { path: shown.clone(), ..Default::default() };
        match Device::with_path(&path) {
            Err(e) => {
                s.error = Some(
                    io_error("", &format!("opening {shown}"), e)
                        .message()
                        .trim_start_matches(": ")
                        .to_string(),
                )
            }
            Ok(dev) => match guarded(&shown, "VIDIOC_QUERYCAP", || dev.query_caps()) {
                Ok(Ok(caps)) => {
                    s.card = caps.card.clone();
                    s.driver = caps.driver.clone();
                    s.bus_info = caps.bus.clone();
                    s.capture = check_capabilities(&shown, caps.capabilities.bits()).is_ok();
                    if s.capture {
                        match offered_formats(&shown, &dev) {
                            Ok(f) => s.formats = f,
                            Err(e) => s.error = Some(e.message().to_string()),
                        }
                    }
                }
                Ok(Err(e)) => s.error = Some(format!("VIDIOC_QUERYCAP: {e}")),
                Err(e) => s.error = Some(e.message().to_string()),
            },
        }
        out.push(s);
    }
    Ok(out)
}

/// The capture nodes present now, for finding a device by card name or bus info.
fn capture_nodes() -> Result<Vec<NodeIdentity>, HalError> {
    Ok(discover()?
        .into_iter()
        .filter(|s| s.capture)
        .map(|s| NodeIdentity { path: PathBuf::from(s.path), card: s.card, bus_info: s.bus_info })
        .collect())
}

/// A control's range and the values of its menu, if it is one.
#[derive(Clone, Debug)]
struct Ctrl {
    min: i64,
    max: i64,
    menu: Vec<i64>,
}

impl Ctrl {
    fn from_description(d: &Description) -> Self {
        Ctrl {
            min: d.minimum,
            max: d.maximum,
            menu: d
                .items
                .as_ref()
                .map(|v| v.iter().map(|(i, _)| i64::from(*i)).collect())
                .unwrap_or_default(),
        }
    }
}

/// The controls this backend uses, where the device has them.
#[derive(Clone, Debug, Default)]
struct Controls {
    exposure_auto: Option<Ctrl>,
    exposure: Option<Ctrl>,
    autogain: Option<Ctrl>,
    gain: Option<Ctrl>,
}

/// A raw frame from the worker, decoded by the handle.
struct Captured {
    sequence: u64,
    raw: Vec<u8>,
    negotiated: Negotiated,
    device_ns: Option<u64>,
    host: Duration,
}

type Reply<T> = mpsc::SyncSender<Result<T, HalError>>;

enum Request {
    Configure(CameraConfig, Reply<()>),
    Arm(TriggerMode, Reply<()>),
    Disarm(Reply<()>),
    /// A trigger taken at this CLOCK_MONOTONIC time (read by the caller, so the worker's
    /// response time does not move it).
    Trigger(u64, Reply<()>),
    Grab(Duration, Reply<Captured>),
    Stats(Reply<V4l2Stats>),
}

/// State shared by the handle and its worker.
#[derive(Debug, Default)]
struct Shared {
    connected: AtomicBool,
    stats: Mutex<StreamStats>,
}

impl Shared {
    fn bump(&self, f: impl FnOnce(&mut StreamStats)) {
        if let Ok(mut s) = self.stats.lock() {
            f(&mut s);
        }
    }
}

/// A V4L2 (UVC webcam) camera, owned by a worker thread.
pub struct V4l2Camera {
    info: CameraInfo,
    config: CameraConfig,
    tx: Option<mpsc::Sender<Request>>,
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Camera").field("id", &self.info.id).field("serial", &self.info.serial).finish()
    }
}

impl V4l2Camera {
    /// Opens the camera the application calls `id` on a new worker thread: finds the device
    /// (`settings.device`: a path, card name or bus info), checks it is a VIDEO_CAPTURE |
    /// STREAMING node, negotiates format and size, sets the frame rate and gain. Errors are one
    /// line naming the camera and the device: `Disconnected` when it is not there,
    /// `NotSupported` when it is not a capture device or lacks the format, size or a control,
    /// `InvalidConfig` for bad settings. [`CameraInfo::serial`] is the bus info, `vendor` the
    /// driver, `model` the card name.
    pub fn open(id: &str, settings: &V4l2Settings, clock: Arc<dyn Clock>) -> Result<Self, HalError> {
        let what = format!("v4l2 camera {id}");
        let issues = settings.validate();
        if !issues.is_empty() {
            return Err(HalError::from_issues(&what, &issues));
        }
        let shared = Arc::new(Shared::default());
        let (tx, rx) = mpsc::channel();
        let (init_tx, init_rx) = mpsc::sync_channel(1);
        let mut worker = Worker {
            id: id.to_string(),
            what: what.clone(),
            settings: settings.clone(),
            clock,
            shared: Arc::clone(&shared),
            conn: None,
            info: None,
            config: CameraConfig::default(),
            armed: false,
            acq: Acquisition::default(),
            ready: std::collections::VecDeque::new(),
            fault: None,
            deferred: None,
        };
        let handle = std::thread::Builder::new()
            .name(format!("v4l2-{id}"))
            .spawn(move || {
                let first = worker.connect().and_then(|()| {
                    worker.info.clone().ok_or_else(|| HalError::other("no camera info after opening"))
                });
                let ok = first.is_ok();
                let config = worker.config.clone();
                let _ = init_tx.send(first.map(|i| (i, config)));
                if ok {
                    worker.run(rx);
                }
            })
            .map_err(|e| HalError::other(format!("{what}: cannot start worker thread: {e}")))?;
        let init = init_rx
            .recv()
            .unwrap_or_else(|_| Err(HalError::other(format!("{what}: worker thread died while opening"))));
        match init {
            Ok((info, config)) => Ok(V4l2Camera { info, config, tx: Some(tx), shared, worker: Some(handle) }),
            Err(e) => {
                let _ = handle.join();
                Err(e)
            }
        }
    }

    fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, HalError> {
        let gone = || HalError::other(format!("v4l2 camera {}: worker thread has stopped", self.info.id));
        let (rtx, rrx) = mpsc::sync_channel(1);
        self.tx.as_ref().ok_or_else(gone)?.send(make(rtx)).map_err(|_| gone())?;
        rrx.recv().map_err(|_| gone())?
    }

    /// Stream counters: frames seen, dropped (driver sequence gaps), damaged, stale, expired.
    pub fn v4l2_stats(&self) -> Result<V4l2Stats, HalError> {
        self.call(Request::Stats)
    }

    fn decode(&self, c: Captured) -> Result<Frame, HalError> {
        let n = c.negotiated;
        let image = decode_frame(&c.raw, n.width, n.height, n.format, self.config.pixel_format)
            .and_then(|f| match self.config.roi {
                Some(roi) if roi != Roi::full(n.width, n.height) => f.crop(roi),
                _ => Ok(f),
            })
            .map_err(|e| {
                HalError::incomplete(format!(
                    "v4l2 camera {}: frame {}: {}",
                    self.info.id,
                    c.sequence,
                    e.message()
                ))
            })?;
        Ok(Frame {
            sequence: c.sequence,
            device_timestamp_ns: c.device_ns,
            host_timestamp: c.host,
            checksum: None,
            image,
        })
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop; it releases the device on its thread.
        self.tx = None;
        if let Some(h) = self.worker.take() {
            let _ = h.join();
        }
    }
}

impl Camera for V4l2Camera {
    fn info(&self) -> &CameraInfo {
        &self.info
    }

    fn config(&self) -> &CameraConfig {
        &self.config
    }

    fn configure(&mut self, config: &CameraConfig) -> Result<(), HalError> {
        self.call(|r| Request::Configure(config.clone(), r))?;
        self.config = config.clone();
        Ok(())
    }

    fn arm(&mut self, mode: TriggerMode) -> Result<(), HalError> {
        self.call(|r| Request::Arm(mode, r))
    }

    fn disarm(&mut self) -> Result<(), HalError> {
        self.call(Request::Disarm)
    }

    fn trigger(&mut self) -> Result<(), HalError> {
        let t = monotonic_ns();
        self.call(|r| Request::Trigger(t, r))
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame, HalError> {
        let c = self.call(|r| Request::Grab(timeout, r))?;
        match self.decode(c) {
            Ok(f) => {
                self.shared.bump(|s| s.frames_delivered += 1);
                Ok(f)
            }
            Err(e) => {
                self.shared.bump(|s| s.incomplete += 1);
                Err(e)
            }
        }
    }

    fn is_connected(&self) -> bool {
        self.shared.connected.load(Ordering::SeqCst)
    }

    fn stats(&self) -> StreamStats {
        self.shared.stats.lock().map(|s| *s).unwrap_or_default()
    }
}

/// An open device and, while armed, its stream.
struct Conn {
    path: PathBuf,
    // Field order is drop order: the stream (and its buffers) before the device.
    stream: Option<MmapStream<'static>>,
    device: Device,
    negotiated: Negotiated,
    controls: Controls,
}

/// The worker thread's state: the device, its configuration and the trigger queue.
struct Worker {
    id: String,
    /// `v4l2 camera <id>`, how messages name the camera.
    what: String,
    settings: V4l2Settings,
    clock: Arc<dyn Clock>,
    shared: Arc<Shared>,
    conn: Option<Conn>,
    info: Option<CameraInfo>,
    config: CameraConfig,
    armed: bool,
    acq: Acquisition,
    ready: std::collections::VecDeque<Captured>,
    /// A failure seen while streaming between calls, returned by the next call.
    fault: Option<HalError>,
    /// A request that arrived while a frame was being booked, served next.
    deferred: Option<Request>,
}

impl Worker {
    fn run(&mut self, rx: mpsc::Receiver<Request>) {
        loop {
            let req = match self.deferred.take() {
                Some(r) => r,
                None if self.streaming() => match rx.try_recv() {
                    Ok(r) => r,
                    Err(mpsc::TryRecvError::Empty) => {
                        // Keep the driver's queue drained between calls.
                        if let Err(e) = self.pump(POLL, &rx) {
                            self.fault = Some(e);
                        }
                        continue;
                    }
                    Err(mpsc::TryRecvError::Disconnected) => break,
                },
                None => match rx.recv() {
                    Ok(r) => r,
                    Err(_) => break,
                },
            };
            self.serve(req, &rx);
        }
        self.close_stream();
    }

    fn serve(&mut self, req: Request, rx: &mpsc::Receiver<Request>) {
        match req {
            Request::Configure(c, r) => {
                let _ = r.send(self.with_link(|w| w.configure(&c)));
            }
            Request::Arm(m, r) => {
                let _ = r.send(self.with_link(|w| w.arm(m)));
            }
            Request::Disarm(r) => {
                self.armed = false;
                self.close_stream();
                self.ready.clear();
                self.acq.restart();
                self.fault = None;
                let _ = r.send(Ok(()));
            }
            Request::Trigger(t, r) => {
                let _ = r.send(self.with_link(|w| w.trigger(t)));
            }
            Request::Grab(t, r) => {
                let _ = r.send(self.with_link(|w| w.grab(t, rx)));
            }
            Request::Stats(r) => {
                let _ = r.send(Ok(self.acq.stats()));
            }
        }
    }

    fn streaming(&self) -> bool {
        self.conn.as_ref().is_some_and(|c| c.stream.is_some())
    }

    /// Runs `op` on an open device: returns a fault seen while streaming first (the device
    /// was lost), reopens the device if it was lost, and turns a `Disconnected` failure of
    /// `op` into a lost device.
    fn with_link<T>(&mut self, op: impl FnOnce(&mut Self) -> Result<T, HalError>) -> Result<T, HalError> {
        if let Some(e) = self.fault.take() {
            return Err(e);
        }
        if self.conn.is_none() {
            self.connect()?;
            if let Err(e) = self.restore() {
                self.lose();
                return Err(e);
            }
            self.shared.bump(|s| s.reconnects += 1);
        }
        let result = op(self);
        if let Err(e) = &result {
            if e.kind() == ErrorKind::Disconnected && self.conn.is_some() {
                self.lose();
            }
        }
        result
    }

    fn lose(&mut self) {
        self.close_stream();
        self.conn = None;
        self.ready.clear();
        self.acq.restart();
        self.shared.connected.store(false, Ordering::SeqCst);
        self.shared.bump(|s| s.disconnects += 1);
    }

    /// Re-applies the configuration and streaming after a reconnect.
    fn restore(&mut self) -> Result<(), HalError> {
        let c = self.config.clone();
        self.configure(&c)?;
        if self.armed {
            self.arm(TriggerMode::Software)?;
        }
        Ok(())
    }

    fn set_control(&self, id: u32, name: &str, value: i64) -> Result<(), HalError> {
        let c = self.conn()?;
        set_control(&c.device, &format!("{} ({})", self.what, c.path.display()), id, name, value)
    }

    fn connect(&mut self) -> Result<(), HalError> {
        let what = self.what.clone();
        let path = if self.settings.device.starts_with('/') {
            PathBuf::from(&self.settings.device)
        } else {
            resolve_device(&what, &self.settings.device, &capture_nodes()?)?
        };
        let (device, caps) = open_node(&what, &path)?;
        let shown = path.display().to_string();
        let at = format!("{what} ({shown}, {})", caps.card);
        let offered = offered_formats(&at, &device)?;
        let negotiated = choose_format(&at, &offered, self.settings.format, self.settings.size())?;
        let mut fmt = device.format().map_err(|e| io_error(&at, "VIDIOC_G_FMT", e))?;
        fmt.width = negotiated.width;
        fmt.height = negotiated.height;
        fmt.fourcc = FourCC::new(&negotiated.format.fourcc());
        let got = device.set_format(&fmt).map_err(|e| io_error(&at, "VIDIOC_S_FMT", e))?;
        if (got.width, got.height, got.fourcc.repr)
            != (negotiated.width, negotiated.height, negotiated.format.fourcc())
        {
            return Err(HalError::not_supported(format!(
                "{at}: asked the driver for {} {}x{}, it set {} {}x{}",
                fourcc_str(negotiated.format.fourcc()),
                negotiated.width,
                negotiated.height,
                fourcc_str(got.fourcc.repr),
                got.width,
                got.height
            )));
        }
        if let Some(fps) = self.settings.fps {
            // The driver picks the nearest interval it offers.
            device
                .set_params(&Parameters::with_fps(fps))
                .map_err(|e| io_error(&at, &format!("setting {fps} frames/s"), e))?;
        }
        let descriptions =
            guarded(&at, "VIDIOC_QUERY_EXT_CTRL", || device.query_controls())?.unwrap_or_default();
        let find = |id: u32| {
            descriptions
                .iter()
                .find(|d| d.id == id && !matches!(d.typ, ControlType::CtrlClass | ControlType::Button))
                .map(Ctrl::from_description)
        };
        let controls = Controls {
            exposure_auto: find(CID_EXPOSURE_AUTO),
            exposure: find(CID_EXPOSURE_ABSOLUTE),
            autogain: find(CID_AUTOGAIN),
            gain: find(CID_GAIN),
        };
        let exposure_range = match (&controls.exposure, self.settings.auto_exposure) {
            (Some(c), false) => exposure_range_us(c.min, c.max),
            // Auto exposure, or no control (configure then says so): any positive value passes.
            _ => (0.0, f64::INFINITY),
        };
        let pixel_formats = if negotiated.format == V4l2Format::Grey {
            vec![PixelFormat::Mono8, PixelFormat::Rgb8]
        } else {
            vec![PixelFormat::Rgb8, PixelFormat::Mono8]
        };
        let info = CameraInfo {
            id: self.id.clone(),
            serial: caps.bus.clone(),
            vendor: caps.driver.clone(),
            model: caps.card.clone(),
            width: negotiated.width,
            height: negotiated.height,
            pixel_formats,
            exposure_range_us: exposure_range,
            gain_range_db: (0.0, 0.0),
            trigger_lines: Vec::new(),
        };
        let current_exposure_us = controls
            .exposure
            .as_ref()
            .and_then(|_| guarded(&at, "VIDIOC_G_EXT_CTRLS", || device.control(CID_EXPOSURE_ABSOLUTE)).ok())
            .and_then(Result::ok)
            .and_then(|c| match c.value {
                Value::Integer(v) => Some(v as f64 * 100.0),
                _ => None,
            });
        if let Some(g) = self.settings.gain {
            let gain = controls.gain.as_ref().ok_or_else(|| {
                HalError::not_supported(format!(
                    "{at}: the device has no gain control (V4L2_CID_GAIN); remove v4l2.gain"
                ))
            })?;
            if !(gain.min..=gain.max).contains(&g) {
                return Err(HalError::invalid_config(format!(
                    "{at}: v4l2.gain {g} outside the device's range [{}, {}]",
                    gain.min, gain.max
                )));
            }
            if controls.autogain.is_some() {
                set_control(&device, &at, CID_AUTOGAIN, "auto gain", 0)?;
            }
            set_control(&device, &at, CID_GAIN, "gain", g)?;
        }
        self.conn = Some(Conn { path, stream: None, device, negotiated, controls });
        if self.info.is_none() {
            let (lo, hi) = exposure_range;
            let e = current_exposure_us.filter(|e| *e > 0.0).unwrap_or(10_000.0);
            self.config = CameraConfig {
                // Not `clamp`: a device reporting max < min must not panic here.
                exposure_us: if e < lo {
                    lo.max(1.0)
                } else if e > hi {
                    hi
                } else {
                    e
                },
                gain_db: 0.0,
                pixel_format: info.pixel_formats[0],
                roi: None,
            };
        }
        self.info = Some(info);
        self.shared.connected.store(true, Ordering::SeqCst);
        Ok(())
    }

    fn conn(&self) -> Result<&Conn, HalError> {
        self.conn.as_ref().ok_or_else(|| HalError::disconnected(format!("{} is not connected", self.what)))
    }

    fn configure(&mut self, config: &CameraConfig) -> Result<(), HalError> {
        let info = self.info.as_ref().ok_or_else(|| HalError::other("no camera info"))?;
        info.check_config(config)?;
        let what = self.what.clone();
        if config.gain_db != 0.0 {
            return Err(HalError::not_supported(format!(
                "{what}: gain_db must be 0, found {}: V4L2 gain controls have no unit; set v4l2.gain (device units) instead",
                config.gain_db
            )));
        }
        let controls = self.conn()?.controls.clone();
        if self.settings.auto_exposure {
            if let Some(c) = &controls.exposure_auto {
                let mode =
                    [EXPOSURE_APERTURE_PRIORITY, EXPOSURE_AUTO].into_iter().find(|m| c.menu.contains(m));
                if let Some(m) = mode {
                    self.set_control(CID_EXPOSURE_AUTO, "auto exposure", m)?;
                }
            }
        } else {
            let exposure = controls.exposure.ok_or_else(|| {
                HalError::not_supported(format!(
                    "{what}: the device has no manual exposure control (V4L2_CID_EXPOSURE_ABSOLUTE); set v4l2.auto_exposure = true"
                ))
            })?;
            if controls.exposure_auto.is_some() {
                self.set_control(CID_EXPOSURE_AUTO, "manual exposure", EXPOSURE_MANUAL)?;
            }
            let v = exposure_to_v4l2(config.exposure_us, exposure.min, exposure.max);
            self.set_control(CID_EXPOSURE_ABSOLUTE, "exposure (100 us units)", v)?;
        }
        self.config = config.clone();
        Ok(())
    }

    fn arm(&mut self, mode: TriggerMode) -> Result<(), HalError> {
        if let TriggerMode::Hardware { line } = mode {
            return Err(HalError::not_supported(format!(
                "{}: V4L2 cameras have no trigger input (line {line} requested); use the software trigger",
                self.what
            )));
        }
        self.close_stream();
        self.ready.clear();
        self.acq.restart();
        let what = self.what.clone();
        let buffers = self.settings.buffers;
        let c =
            self.conn.as_mut().ok_or_else(|| HalError::disconnected(format!("{what} is not connected")))?;
        let shown = c.path.display().to_string();
        let mut stream: MmapStream<'static> =
            MmapStream::with_buffers(&c.device, v4l::buffer::Type::VideoCapture, buffers)
                .map_err(|e| io_error(&what, &format!("{shown}: requesting {buffers} mmap buffers"), e))?;
        stream.set_timeout(FIRST_FRAME);
        // The first `next` queues every buffer, starts streaming and waits for a frame.
        let first = CaptureStream::next(&mut stream).map(|(_, m)| *m);
        let meta = match first {
            Ok(m) => m,
            Err(e) => {
                drop_stream(stream);
                let e = io_error(
                    &what,
                    &format!("{shown}: starting the stream (first frame within {} s)", FIRST_FRAME.as_secs()),
                    e,
                );
                return Err(e);
            }
        };
        c.stream = Some(stream);
        self.acq.offer(&buffer_meta(&meta));
        self.armed = true;
        Ok(())
    }

    /// Stops streaming and releases the buffers.
    fn close_stream(&mut self) {
        if let Some(s) = self.conn.as_mut().and_then(|c| c.stream.take()) {
            drop_stream(s);
        }
    }

    fn trigger(&mut self, at_ns: u64) -> Result<(), HalError> {
        if !self.armed || !self.streaming() {
            return Err(HalError::invalid_config(format!(
                "{}: trigger() needs arm(TriggerMode::Software) first",
                self.what
            )));
        }
        let waiting = self.ready.len() + self.acq.pending();
        if waiting >= MAX_PENDING_TRIGGERS {
            return Err(HalError::invalid_config(format!(
                "{}: {waiting} triggered frames are not grabbed yet; grab() them before triggering again",
                self.what
            )));
        }
        self.acq
            .trigger(at_ns)
            .map_err(|e| HalError::invalid_config(format!("{}: {}", self.what, e.message())))?;
        self.shared.bump(|s| s.triggers += 1);
        Ok(())
    }

    fn grab(&mut self, timeout: Duration, rx: &mpsc::Receiver<Request>) -> Result<Captured, HalError> {
        if let Some(c) = self.ready.pop_front() {
            return Ok(c);
        }
        if !self.streaming() {
            return Err(HalError::invalid_config(format!("{}: grab() needs arm() first", self.what)));
        }
        if self.acq.pending() == 0 {
            return Err(HalError::invalid_config(format!(
                "{}: grab() without a trigger: call trigger() first (the camera runs free; untriggered frames are dropped)",
                self.what
            )));
        }
        let start = Instant::now();
        loop {
            let left = timeout.saturating_sub(start.elapsed());
            self.pump(left.min(POLL), rx)?;
            if let Some(c) = self.ready.pop_front() {
                return Ok(c);
            }
            if start.elapsed() >= timeout {
                self.acq.expire_oldest();
                self.shared.bump(|s| s.timeouts += 1);
                let path = self.conn.as_ref().map(|c| c.path.display().to_string()).unwrap_or_default();
                return Err(HalError::timeout(format!(
                    "{} ({path}): no frame after the trigger within {} ms",
                    self.what,
                    timeout.as_millis()
                )));
            }
        }
    }

    /// Waits up to `wait` for the driver to fill a buffer; books it, keeps it when it answers
    /// a trigger, and gives the buffer back. A trigger that arrives meanwhile is booked before
    /// the frame, so a frame stamped after it is never dropped as stale. Any stream failure
    /// loses the device (the stream cannot be resumed) and is returned.
    fn pump(&mut self, wait: Duration, rx: &mpsc::Receiver<Request>) -> Result<(), HalError> {
        let what = self.what.clone();
        let Some(c) = self.conn.as_mut() else { return Ok(()) };
        let Some(stream) = c.stream.as_mut() else { return Ok(()) };
        let ms = i32::try_from(wait.as_millis()).unwrap_or(i32::MAX);
        let shown = c.path.display().to_string();
        let negotiated = c.negotiated;
        let polled = stream.handle().poll(POLLIN, ms);
        let dequeued = match polled {
            Ok(0) => return Ok(()),
            Ok(_) => CaptureStream::next(stream).map(|(buf, m)| {
                let n = (m.bytesused as usize).min(buf.len());
                (buf[..n].to_vec(), *m)
            }),
            Err(e) => Err(e),
        };
        let (raw, meta) = match dequeued {
            Ok(x) => x,
            Err(e) => {
                let err = io_error(&what, &format!("{shown}: dequeuing a frame"), e);
                self.lose();
                return Err(err);
            }
        };
        let host = self.clock.now();
        if self.deferred.is_none() {
            match rx.try_recv() {
                Ok(Request::Trigger(t, r)) => {
                    let _ = r.send(self.trigger(t));
                }
                Ok(other) => self.deferred = Some(other),
                Err(_) => {}
            }
        }
        let bm = buffer_meta(&meta);
        if let Offer::Answers { sequence, .. } = self.acq.offer(&bm) {
            self.ready.push_back(Captured { sequence, raw, negotiated, device_ns: bm.driver_ns, host });
        }
        Ok(())
    }
}

/// Sets control `id` (called `name` in messages) to `value`.
fn set_control(device: &Device, what: &str, id: u32, name: &str, value: i64) -> Result<(), HalError> {
    device
        .set_control(Control { id, value: Value::Integer(value) })
        .map_err(|e| io_error(what, &format!("setting {name} to {value}"), e))
}

/// The bookkeeping view of a dequeued buffer, stamped with the dequeue time.
#[allow(clippy::useless_conversion)] // time_t is i64 here but not on every target
fn buffer_meta(m: &v4l::buffer::Metadata) -> BufferMeta {
    let driver_ns =
        timeval_to_ns(i64::from(m.timestamp.sec), i64::from(m.timestamp.usec)).filter(|&t| t != 0);
    BufferMeta { sequence: m.sequence, flags: m.flags.bits(), driver_ns, dequeued_ns: monotonic_ns() }
}

/// Drops a stream (`VIDIOC_STREAMOFF`, unmapping, `VIDIOC_REQBUFS` 0). The `v4l` crate panics
/// when that cleanup fails other than with ENODEV; a half-dead device must not take the
/// worker down, so the panic is contained.
fn drop_stream(stream: MmapStream<'static>) {
    let _ = catch_unwind(AssertUnwindSafe(move || drop(stream)));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::SystemClock;

    fn settings(device: &str) -> V4l2Settings {
        V4l2Settings { device: device.into(), ..Default::default() }
    }

    fn open_err(device: &str) -> HalError {
        V4l2Camera::open("c01", &settings(device), Arc::new(SystemClock::new())).expect_err("no camera there")
    }

    #[test]
    fn a_missing_device_node_is_a_one_line_disconnected_error() {
        let e = open_err("/dev/video99");
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        let m = e.to_string();
        assert!(m.starts_with("disconnected: v4l2 camera c01: opening /dev/video99: No such file"), "{m}");
        assert!(!m.contains('\n'), "{m}");
    }

    #[test]
    fn a_file_that_is_not_a_video_device_is_not_supported() {
        let e = open_err("/dev/null");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
        let m = e.to_string();
        assert!(m.contains("v4l2 camera c01: /dev/null is not a V4L2 device (VIDIOC_QUERYCAP: "), "{m}");
        assert!(!m.contains('\n'), "{m}");
        let dir = tempfile::tempdir().expect("tempdir");
        let f = dir.path().join("plain");
        std::fs::write(&f, b"not a camera").expect("write");
        let e = open_err(f.to_str().expect("utf-8 path"));
        assert_eq!(e.kind(), ErrorKind::NotSupported, "{e}");
    }

    #[test]
    fn an_unknown_card_name_lists_what_was_found() {
        let e = open_err("No Such Webcam 3000");
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(
            e.message()
                .contains("no capture device with card name or bus info \"No Such Webcam 3000\"; found: "),
            "{e}"
        );
    }

    #[test]
    fn bad_settings_are_rejected_before_touching_a_device() {
        let s = V4l2Settings { buffers: 0, ..settings("/dev/video0") };
        let e = V4l2Camera::open("c01", &s, Arc::new(SystemClock::new())).expect_err("invalid");
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        assert!(e.message().contains("v4l2 camera c01: buffers: must be 2..=32, found 0"), "{e}");
    }

    #[test]
    fn discovery_lists_nodes_without_failing() {
        // CI has no /dev/video*: the list is empty there; on a workstation every entry names a
        // node and either its card or why it could not be queried.
        for d in discover().expect("listing /dev works") {
            assert!(d.path.starts_with("/dev/video"), "{d:?}");
            assert!(d.error.is_some() || !d.driver.is_empty(), "{d:?}");
        }
        assert!(monotonic_ns() > 0);
    }
}
