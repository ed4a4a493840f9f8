//! The Aravis camera: [`AravisCamera`] implements [`Camera`] for GigE Vision and USB3 Vision
//! devices through the system's libaravis 0.8, and [`discover`] lists the devices on all
//! interfaces.
//!
//! Aravis objects are not thread-safe, so each camera lives on one dedicated worker thread
//! that owns the `ArvCamera`, its stream and its buffer pool; the [`AravisCamera`] handle the
//! daemon holds only sends requests over a channel and waits for the answer, which makes it
//! `Send`. The device's `control-lost` signal (heartbeat failure) sets a flag the worker checks
//! while it waits for frames: from then on calls fail with `Disconnected`, and each later call
//! tries to open the device again, restoring its configuration and trigger mode (counted in
//! [`StreamStats::reconnects`]).

use std::ffi::CStr;
use std::os::raw::c_char;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ::aravis::prelude::*;
use ::aravis::{Buffer, BufferStatus, Camera as ArvCamera, DeviceError, Stream};

use super::convert::{convert_raw, SensorFormat};
use super::sequence::SequenceTracker;
use super::settings::AravisSettings;
use super::{DeviceSummary, TransportStats};
use crate::camera::{Camera, CameraConfig, CameraInfo, Frame, PixelFormat, StreamStats, TriggerMode};
use crate::clock::Clock;
use crate::error::HalError;

/// Serialises access to libaravis' global device list.
static DEVICE_LIST: Mutex<()> = Mutex::new(());

/// A possibly-NULL C string from libaravis as an owned `String` (empty for NULL).
///
/// # Safety
/// `p` must be NULL or point to a NUL-terminated string that lives for this call.
unsafe fn c_string(p: *const c_char) -> String {
    if p.is_null() {
        String::new()
    } else {
        // SAFETY: non-NULL and NUL-terminated per the caller's contract.
        unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
    }
}

/// Lists the GenICam devices on every interface (GigE Vision discovery broadcast, USB3 Vision
/// enumeration, and the fake interface when enabled). `pixel_formats` is left empty; see
/// [`describe`] for what needs the device opened.
pub fn discover() -> Result<Vec<DeviceSummary>, HalError> {
    let _guard = DEVICE_LIST.lock().map_err(|_| HalError::other("aravis device list lock poisoned"))?;
    // SAFETY: libaravis' device list is global state; every access from this crate holds
    // DEVICE_LIST. The returned strings belong to the list and are copied before the lock is
    // released; indices are below arv_get_n_devices() of the same update.
    unsafe {
        aravis_sys::arv_update_device_list();
        let n = aravis_sys::arv_get_n_devices();
        Ok((0..n)
            .map(|i| DeviceSummary {
                id: c_string(aravis_sys::arv_get_device_id(i)),
                physical_id: c_string(aravis_sys::arv_get_device_physical_id(i)),
                serial: c_string(aravis_sys::arv_get_device_serial_nbr(i)),
                vendor: c_string(aravis_sys::arv_get_device_vendor(i)),
                model: c_string(aravis_sys::arv_get_device_model(i)),
                protocol: c_string(aravis_sys::arv_get_device_protocol(i)),
                address: c_string(aravis_sys::arv_get_device_address(i)),
                pixel_formats: Vec::new(),
            })
            .collect())
    }
}

/// `summary` with the sensor pixel formats the device offers (opens it briefly on this
/// thread). `Disconnected` when it cannot be opened.
pub fn describe(mut summary: DeviceSummary) -> Result<DeviceSummary, HalError> {
    let cam = open_raw(&summary.id, &summary.id)?;
    summary.pixel_formats = cam
        .dup_available_pixel_formats_as_strings()
        .map_err(|e| map_err(&summary.id, "listing pixel formats", e))?
        .into_iter()
        .map(|s| s.to_string())
        .collect();
    Ok(summary)
}

/// Resolves the device id to open: `settings.device_id`, or the discovered device whose serial
/// is `serial`. `Disconnected` (naming what was found) when there is none.
pub fn resolve_device_id(
    camera_id: &str,
    serial: &str,
    settings: &AravisSettings,
) -> Result<String, HalError> {
    if let Some(id) = &settings.device_id {
        return Ok(id.clone());
    }
    let found = discover()?;
    if let Some(d) = found.iter().find(|d| d.serial == serial) {
        return Ok(d.id.clone());
    }
    let list: Vec<String> = found.iter().map(|d| format!("{} (serial {})", d.id, d.serial)).collect();
    Err(HalError::disconnected(format!(
        "aravis camera {camera_id}: no device with serial {serial:?} found; discovered: {}",
        if list.is_empty() { "none".to_string() } else { list.join(", ") }
    )))
}

fn open_raw(camera_id: &str, device_id: &str) -> Result<ArvCamera, HalError> {
    let _guard = DEVICE_LIST.lock().map_err(|_| HalError::other("aravis device list lock poisoned"))?;
    ArvCamera::new(Some(device_id)).map_err(|e| {
        HalError::disconnected(format!("aravis camera {camera_id}: cannot open device {device_id:?}: {e}"))
            .with_source(e)
    })
}

/// Maps a libaravis error: lost links and timeouts of the control channel are
/// `Disconnected`, unknown features `NotSupported`, the rest `Other`.
fn map_err(camera_id: &str, what: &str, e: ::aravis::glib::Error) -> HalError {
    let msg = format!("aravis camera {camera_id}: {what}: {e}");
    let err = match e.kind::<DeviceError>() {
        Some(
            DeviceError::NotConnected
            | DeviceError::Timeout
            | DeviceError::TransferError
            | DeviceError::NotFound,
        ) => HalError::disconnected(msg),
        Some(DeviceError::FeatureNotFound) => HalError::not_supported(msg),
        _ => HalError::other(msg),
    };
    err.with_source(e)
}

type Reply<T> = mpsc::SyncSender<Result<T, HalError>>;

enum Request {
    Configure(CameraConfig, Reply<()>),
    Arm(TriggerMode, Reply<()>),
    Disarm(Reply<()>),
    Trigger(Reply<()>),
    Grab(Duration, Reply<Frame>),
    Transport(Reply<TransportStats>),
}

/// State shared by the handle and its worker.
#[derive(Debug, Default)]
struct Shared {
    connected: AtomicBool,
    stats: Mutex<StreamStats>,
}

/// An Aravis (GigE Vision / USB3 Vision) camera, owned by a worker thread.
pub struct AravisCamera {
    info: CameraInfo,
    config: CameraConfig,
    tx: Option<mpsc::Sender<Request>>,
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for AravisCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AravisCamera").field("id", &self.info.id).field("serial", &self.info.serial).finish()
    }
}

impl AravisCamera {
    /// Opens the camera the application calls `id`, found by `settings.device_id` or by
    /// `serial`, on a new worker thread. `Disconnected` when the device is not there (the
    /// message lists what was discovered), `InvalidConfig` for bad settings, `NotSupported`
    /// for a sensor format the camera lacks.
    pub fn open(
        id: &str,
        serial: &str,
        settings: &AravisSettings,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, HalError> {
        let issues = settings.validate();
        if !issues.is_empty() {
            return Err(HalError::from_issues(&format!("aravis camera {id}"), &issues));
        }
        let shared = Arc::new(Shared::default());
        let (tx, rx) = mpsc::channel();
        let (init_tx, init_rx) = mpsc::sync_channel(1);
        let mut worker = Worker {
            id: id.to_string(),
            serial: serial.to_string(),
            settings: settings.clone(),
            clock,
            shared: Arc::clone(&shared),
            conn: None,
            info: None,
            config: CameraConfig::default(),
            armed: None,
            tracker: SequenceTracker::gige_block_id(),
            transport_done: TransportStats::default(),
        };
        let handle = std::thread::Builder::new()
            .name(format!("aravis-{id}"))
            .spawn(move || {
                let first = worker.connect().map(|()| worker.info.clone());
                let ok = first.is_ok();
                let _ = init_tx.send(first.and_then(|i| i.ok_or_else(|| HalError::other("no camera info"))));
                if ok {
                    worker.run(rx);
                }
            })
            .map_err(|e| HalError::other(format!("aravis camera {id}: cannot start worker thread: {e}")))?;
        let init = init_rx.recv().unwrap_or_else(|_| {
            Err(HalError::other(format!("aravis camera {id}: worker thread died while opening")))
        });
        match init {
            Ok(info) => Ok(AravisCamera {
                info,
                config: CameraConfig::default(),
                tx: Some(tx),
                shared,
                worker: Some(handle),
            }),
            Err(e) => {
                let _ = handle.join();
                Err(e)
            }
        }
    }

    fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, HalError> {
        let gone = || HalError::other(format!("aravis camera {}: worker thread has stopped", self.info.id));
        let (rtx, rrx) = mpsc::sync_channel(1);
        self.tx.as_ref().ok_or_else(gone)?.send(make(rtx)).map_err(|_| gone())?;
        rrx.recv().map_err(|_| gone())?
    }

    /// Transport counters of the stream (packets, resends, underruns), summed over every
    /// acquisition since the camera was opened.
    pub fn transport_stats(&self) -> Result<TransportStats, HalError> {
        self.call(Request::Transport)
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop; it releases the device on its thread.
        self.tx = None;
        if let Some(h) = self.worker.take() {
            let _ = h.join();
        }
    }
}

impl Camera for AravisCamera {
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
        self.call(Request::Trigger)
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame, HalError> {
        self.call(|r| Request::Grab(timeout, r))
    }

    fn is_connected(&self) -> bool {
        self.shared.connected.load(Ordering::SeqCst)
    }

    fn stats(&self) -> StreamStats {
        self.shared.stats.lock().map(|s| *s).unwrap_or_default()
    }
}

/// An open device with its (optional) running stream.
struct Conn {
    camera: ArvCamera,
    device_id: String,
    control_lost: Arc<AtomicBool>,
    stream: Option<Stream>,
    sensor: SensorFormat,
    has_gain: bool,
}

struct Worker {
    id: String,
    serial: String,
    settings: AravisSettings,
    clock: Arc<dyn Clock>,
    shared: Arc<Shared>,
    conn: Option<Conn>,
    info: Option<CameraInfo>,
    config: CameraConfig,
    armed: Option<TriggerMode>,
    tracker: SequenceTracker,
    /// Transport counters of streams already closed.
    transport_done: TransportStats,
}

/// How often a waiting `grab` looks at the control-lost flag.
const POLL: Duration = Duration::from_millis(50);

impl Worker {
    fn run(&mut self, rx: mpsc::Receiver<Request>) {
        while let Ok(req) = rx.recv() {
            match req {
                Request::Configure(c, r) => {
                    let _ = r.send(self.with_link(|w| w.configure(&c)));
                }
                Request::Arm(m, r) => {
                    let _ = r.send(self.with_link(|w| w.arm(m)));
                }
                Request::Disarm(r) => {
                    let _ = r.send(self.with_link(|w| w.disarm()));
                }
                Request::Trigger(r) => {
                    let _ = r.send(self.with_link(|w| w.trigger()));
                }
                Request::Grab(t, r) => {
                    let _ = r.send(self.with_link(|w| w.grab(t)));
                }
                Request::Transport(r) => {
                    let _ = r.send(Ok(self.transport()));
                }
            }
        }
        self.close_stream();
    }

    fn bump(&self, f: impl FnOnce(&mut StreamStats)) {
        if let Ok(mut s) = self.shared.stats.lock() {
            f(&mut s);
        }
    }

    /// Runs `op` on a live link: reconnects first if the link is down, and turns a lost link
    /// (seen by `op` or by the control-lost flag) into `Disconnected`.
    fn with_link<T>(&mut self, op: impl FnOnce(&mut Self) -> Result<T, HalError>) -> Result<T, HalError> {
        if self.conn.is_none() {
            self.connect()?;
            if let Err(e) = self.restore() {
                // Half restored (say, the camera answered but arming timed out): drop the link
                // so the next call starts over instead of running on an unarmed stream.
                self.close_stream();
                self.conn = None;
                self.shared.connected.store(false, Ordering::SeqCst);
                return Err(e);
            }
            self.bump(|s| s.reconnects += 1);
        }
        let result = op(self);
        let lost = self.conn.as_ref().is_some_and(|c| c.control_lost.load(Ordering::SeqCst));
        match result {
            Err(e) if lost || e.kind() == crate::ErrorKind::Disconnected => {
                self.lose();
                Err(if lost {
                    HalError::disconnected(format!(
                        "aravis camera {}: control of the device was lost",
                        self.id
                    ))
                } else {
                    e
                })
            }
            Ok(_) if lost => {
                self.lose();
                Err(HalError::disconnected(format!(
                    "aravis camera {}: control of the device was lost",
                    self.id
                )))
            }
            other => other,
        }
    }

    fn lose(&mut self) {
        self.close_stream();
        self.conn = None;
        self.shared.connected.store(false, Ordering::SeqCst);
        self.bump(|s| s.disconnects += 1);
    }

    /// Re-applies the configuration and trigger mode after a reconnect.
    fn restore(&mut self) -> Result<(), HalError> {
        let c = self.config.clone();
        self.configure(&c)?;
        if let Some(m) = self.armed {
            self.arm(m)?;
        }
        Ok(())
    }

    fn connect(&mut self) -> Result<(), HalError> {
        let id = self.id.clone();
        let device_id = resolve_device_id(&id, &self.serial, &self.settings)?;
        let camera = open_raw(&id, &device_id)?;
        let control_lost = Arc::new(AtomicBool::new(false));
        if let Some(dev) = camera.device() {
            let flag = Arc::clone(&control_lost);
            dev.connect_control_lost(move |_| flag.store(true, Ordering::SeqCst));
        }
        let e = |what: &str| {
            let id = id.clone();
            let what = what.to_string();
            move |err| map_err(&id, &what, err)
        };
        if camera.is_gv_device() {
            match self.settings.packet_size {
                Some(p) => camera.gv_set_packet_size(p as i32).map_err(e("setting the packet size"))?,
                None => camera.gv_auto_packet_size().map_err(e("negotiating the packet size"))?,
            }
            if let Some(d) = self.settings.packet_delay_ns {
                camera.gv_set_packet_delay(d as i64).map_err(e("setting the inter-packet delay"))?;
            }
        } else if self.settings.packet_size.is_some() || self.settings.packet_delay_ns.is_some() {
            return Err(HalError::not_supported(format!(
                "aravis camera {id}: packet_size and packet_delay_ns apply to GigE Vision devices only"
            )));
        }
        if let Some(f) = self.settings.sensor_format() {
            let avail: Vec<String> = camera
                .dup_available_pixel_formats_as_strings()
                .map_err(e("listing pixel formats"))?
                .iter()
                .map(|s| s.to_string())
                .collect();
            if !avail.iter().any(|a| a == f.genicam_name()) {
                return Err(HalError::not_supported(format!(
                    "aravis camera {id}: sensor format {f} not offered; the camera offers {}",
                    avail.join(", ")
                )));
            }
            camera
                .set_pixel_format_from_string(f.genicam_name())
                .map_err(e("selecting the sensor format"))?;
        }
        let code = camera.pixel_format().map_err(e("reading the pixel format"))?.raw();
        let sensor = SensorFormat::from_pfnc_code(code).ok_or_else(|| {
            HalError::not_supported(format!(
                "aravis camera {id}: sensor pixel format 0x{code:08x} cannot be converted; set sensor_format to one of Mono8, Mono16, RGB8, BayerRG8, BayerGR8, BayerGB8, BayerBG8"
            ))
        })?;
        let (w, h) = camera.sensor_size().map_err(e("reading the sensor size"))?;
        let exposure_range_us = camera.exposure_time_bounds().map_err(e("reading the exposure range"))?;
        let has_gain = camera.is_gain_available().unwrap_or(false);
        let gain_range_db =
            if has_gain { camera.gain_bounds().map_err(e("reading the gain range"))? } else { (0.0, 0.0) };
        let trigger_lines = camera
            .dup_available_trigger_sources()
            .unwrap_or_default()
            .iter()
            .filter_map(|s| s.strip_prefix("Line").and_then(|n| n.parse().ok()))
            .collect();
        let pixel_formats = if sensor.is_colour() {
            vec![PixelFormat::Rgb8, PixelFormat::Mono8]
        } else {
            vec![PixelFormat::Mono8, PixelFormat::Rgb8]
        };
        let info = CameraInfo {
            id: id.clone(),
            serial: camera
                .device_serial_number()
                .map(|s| s.to_string())
                .unwrap_or_else(|_| self.serial.clone()),
            vendor: camera.vendor_name().map(|s| s.to_string()).unwrap_or_default(),
            model: camera.model_name().map(|s| s.to_string()).unwrap_or_default(),
            width: u32::try_from(w).unwrap_or(0),
            height: u32::try_from(h).unwrap_or(0),
            pixel_formats,
            exposure_range_us,
            gain_range_db,
            trigger_lines,
        };
        if self.info.is_none() {
            self.config = CameraConfig {
                exposure_us: camera
                    .exposure_time()
                    .unwrap_or(exposure_range_us.0)
                    .clamp(exposure_range_us.0, exposure_range_us.1),
                gain_db: if has_gain { camera.gain().unwrap_or(gain_range_db.0) } else { 0.0 },
                pixel_format: info.pixel_formats[0],
                roi: None,
            };
        }
        self.info = Some(info);
        self.conn = Some(Conn { camera, device_id, control_lost, stream: None, sensor, has_gain });
        self.tracker.reset_counter();
        self.shared.connected.store(true, Ordering::SeqCst);
        Ok(())
    }

    fn conn(&self) -> Result<&Conn, HalError> {
        self.conn
            .as_ref()
            .ok_or_else(|| HalError::disconnected(format!("aravis camera {} is not connected", self.id)))
    }

    fn configure(&mut self, config: &CameraConfig) -> Result<(), HalError> {
        let info = self.info.as_ref().ok_or_else(|| HalError::other("no camera info"))?;
        let roi = info.check_config(config)?;
        let id = self.id.clone();
        let e = |what: &'static str| {
            let id = id.clone();
            move |err| map_err(&id, what, err)
        };
        let streaming = self.conn()?.stream.is_some();
        if streaming && (config.roi != self.config.roi || config.pixel_format != self.config.pixel_format) {
            return Err(HalError::invalid_config(format!(
                "aravis camera {id}: ROI and pixel format cannot change while armed; disarm first"
            )));
        }
        let c = self.conn()?;
        if !streaming {
            let to_i32 = |v: u32| i32::try_from(v).unwrap_or(i32::MAX);
            c.camera
                .set_region(to_i32(roi.x), to_i32(roi.y), to_i32(roi.width), to_i32(roi.height))
                .map_err(e("setting the region"))?;
        }
        c.camera.set_exposure_time(config.exposure_us).map_err(e("setting the exposure time"))?;
        if c.has_gain {
            c.camera.set_gain(config.gain_db).map_err(e("setting the gain"))?;
        }
        self.config = config.clone();
        Ok(())
    }

    fn arm(&mut self, mode: TriggerMode) -> Result<(), HalError> {
        self.close_stream();
        let id = self.id.clone();
        let buffers = self.settings.buffers;
        let c = self.conn()?;
        let source = match mode {
            TriggerMode::Software => "Software".to_string(),
            TriggerMode::Hardware { line } => format!("Line{line}"),
        };
        let sources: Vec<String> = c
            .camera
            .dup_available_trigger_sources()
            .unwrap_or_default()
            .iter()
            .map(|s| s.to_string())
            .collect();
        if !sources.contains(&source) {
            return Err(HalError::not_supported(format!(
                "aravis camera {id}: trigger source {source} not available; the camera offers {}",
                if sources.is_empty() { "none".to_string() } else { sources.join(", ") }
            )));
        }
        c.camera
            .set_acquisition_mode(::aravis::AcquisitionMode::Continuous)
            .map_err(|e| map_err(&id, "setting continuous acquisition", e))?;
        c.camera.set_trigger(&source).map_err(|e| map_err(&id, "setting the trigger", e))?;
        let payload = c.camera.payload().map_err(|e| map_err(&id, "reading the payload size", e))?;
        let stream = c.camera.create_stream().map_err(|e| map_err(&id, "creating the stream", e))?;
        for _ in 0..buffers {
            stream.push_buffer(Buffer::new_allocate(payload as usize));
        }
        c.camera.start_acquisition().map_err(|e| map_err(&id, "starting acquisition", e))?;
        if let Some(c) = self.conn.as_mut() {
            c.stream = Some(stream);
        }
        self.armed = Some(mode);
        self.tracker.reset_counter();
        Ok(())
    }

    fn disarm(&mut self) -> Result<(), HalError> {
        self.armed = None;
        self.close_stream();
        Ok(())
    }

    /// Stops acquisition and releases the stream and its buffers, keeping its counters.
    fn close_stream(&mut self) {
        let Some(c) = self.conn.as_mut() else { return };
        if let Some(stream) = c.stream.take() {
            let _ = c.camera.stop_acquisition();
            self.transport_done = self.transport_done.plus(&stream_counters(&stream));
        }
    }

    fn trigger(&mut self) -> Result<(), HalError> {
        let id = self.id.clone();
        if self.armed != Some(TriggerMode::Software) {
            return Err(HalError::invalid_config(format!(
                "aravis camera {id}: trigger() needs arm(TriggerMode::Software) first"
            )));
        }
        self.conn()?.camera.software_trigger().map_err(|e| map_err(&id, "software trigger", e))?;
        self.bump(|s| s.triggers += 1);
        Ok(())
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame, HalError> {
        let id = self.id.clone();
        let c = self.conn()?;
        let stream = c.stream.as_ref().ok_or_else(|| {
            HalError::invalid_config(format!("aravis camera {id}: grab() needs arm() first"))
        })?;
        let start = Instant::now();
        let buffer = loop {
            if c.control_lost.load(Ordering::SeqCst) {
                return Err(HalError::disconnected(format!(
                    "aravis camera {id}: control of the device was lost"
                )));
            }
            let left = timeout.saturating_sub(start.elapsed());
            let step = left.min(POLL);
            if let Some(b) = stream.timeout_pop_buffer(u64::try_from(step.as_micros()).unwrap_or(u64::MAX)) {
                break b;
            }
            if left.is_zero() || start.elapsed() >= timeout {
                self.bump(|s| s.timeouts += 1);
                return Err(HalError::timeout(format!(
                    "aravis camera {id} ({}): no frame within {} ms",
                    c.device_id,
                    timeout.as_millis()
                )));
            }
        };
        let status = buffer.status();
        let frame_id = buffer.frame_id();
        let result = if status == BufferStatus::Success {
            let (w, h) = (buffer.image_width(), buffer.image_height());
            let data = buffer.image_data();
            let code = buffer.image_pixel_format().raw();
            let sensor = SensorFormat::from_pfnc_code(code).unwrap_or(c.sensor);
            let ts = buffer.timestamp();
            let w = u32::try_from(w).unwrap_or(0);
            let h = u32::try_from(h).unwrap_or(0);
            convert_raw(&data, w, h, sensor, self.config.pixel_format).map(|image| (image, ts))
        } else {
            Err(HalError::incomplete(format!(
                "aravis camera {id}: frame {frame_id} arrived damaged ({status:?})"
            )))
        };
        stream.push_buffer(buffer);
        let observed = self.tracker.observe(frame_id);
        match result {
            Ok((image, ts)) => {
                self.bump(|s| s.frames_delivered += 1);
                Ok(Frame {
                    sequence: observed.sequence,
                    device_timestamp_ns: (ts != 0).then_some(ts),
                    host_timestamp: self.clock.now(),
                    checksum: None,
                    image,
                })
            }
            Err(e) => {
                self.bump(|s| s.incomplete += 1);
                Err(HalError::incomplete(e.message().to_string()))
            }
        }
    }

    fn transport(&self) -> TransportStats {
        let live =
            self.conn.as_ref().and_then(|c| c.stream.as_ref()).map(stream_counters).unwrap_or_default();
        let mut t = self.transport_done.plus(&live);
        t.frames_lost = self.tracker.dropped();
        t
    }
}

/// The counters of one stream (libaravis stream infos; absent ones read 0).
fn stream_counters(stream: &Stream) -> TransportStats {
    let get = |name: &str| stream.info_uint64_by_name(name);
    TransportStats {
        completed_buffers: get("n_completed_buffers"),
        failures: get("n_failures"),
        underruns: get("n_underruns"),
        timeouts: get("n_timeouts"),
        missing_frames: get("n_missing_frames"),
        received_packets: get("n_received_packets"),
        missing_packets: get("n_missing_packets"),
        error_packets: get("n_error_packets"),
        resend_requests: get("n_resend_requests"),
        resent_packets: get("n_resent_packets"),
        transferred_bytes: get("n_transferred_bytes"),
        frames_lost: 0,
    }
}
