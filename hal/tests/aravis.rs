//! The Aravis backend against Aravis's own fake GigE Vision camera (`arv-fake-gv-camera-0.8`,
//! Debian package `aravis-tools`), started and stopped by each test on its own loopback
//! address (127.0.0.21 and up; a missing address is added to `lo`, which needs root — CI runs
//! as root). Every wait is a bounded loop; nothing asserts on wall-clock time.
//!
//! Run with `cargo test -p wheat3dgs-hal --features aravis --test aravis`.
#![cfg(feature = "aravis")]

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use wheat3dgs_hal::aravis::{describe, discover, AravisCamera, AravisSettings};
use wheat3dgs_hal::{Camera, CameraConfig, ErrorKind, Frame, PixelFormat, Roi, SystemClock, TriggerMode};

const FAKE: &str = "arv-fake-gv-camera-0.8";
const GRAB: Duration = Duration::from_secs(5);
/// Damaged frames one shot may re-trigger past before the test fails.
const MAX_DAMAGED: u64 = 5;

/// Triggers and grabs one frame, re-triggering after a damaged one (`Incomplete`), as the
/// daemon's capture does (`capture.rs`, attempts on `Timeout | Incomplete`): on a loaded 2-core
/// machine the fake camera's UDP packets are sometimes lost on loopback and libaravis hands
/// back a buffer it never filled (status `Cleared`, seen once in CI). Returns the frame and how
/// many damaged frames came before it; any other error, or more than [`MAX_DAMAGED`], fails.
///
/// Also after a timeout: the first trigger right after `arm` is sometimes not acted on when the
/// fake camera's threads are slow to start on a loaded machine (seen with the other tests' fake
/// cameras on the same 2 cores). Tests that count frame ids exactly call [`shot_retrying`] with
/// `Incomplete` only.
fn shot(cam: &mut AravisCamera) -> (Frame, u64) {
    shot_retrying(cam, &[ErrorKind::Incomplete, ErrorKind::Timeout])
}

/// Triggers and grabs one frame, re-triggering after the errors of `kinds` (at most
/// [`MAX_DAMAGED`] times); returns the frame and how many re-triggers it took.
fn shot_retrying(cam: &mut AravisCamera, kinds: &[ErrorKind]) -> (Frame, u64) {
    let mut damaged = 0;
    loop {
        cam.trigger().expect("trigger");
        match cam.grab(GRAB) {
            Ok(f) => return (f, damaged),
            Err(e) if kinds.contains(&e.kind()) && damaged < MAX_DAMAGED => {
                eprintln!("damaged or lost frame, re-triggering: {e}");
                damaged += 1;
            }
            Err(e) => panic!("frame: {e}"),
        }
    }
}

/// Makes `addr` an address of the loopback interface (the fake camera binds to an interface
/// address, and only 127.0.0.1 exists by default).
fn ensure_loopback_address(addr: &str) {
    let out =
        Command::new("ip").args(["-o", "addr", "show", "dev", "lo"]).output().expect("run `ip` (iproute2)");
    if String::from_utf8_lossy(&out.stdout).contains(&format!("inet {addr}/")) {
        return;
    }
    let add = Command::new("ip")
        .args(["addr", "add", &format!("{addr}/8"), "dev", "lo"])
        .output()
        .expect("run `ip`");
    let now = Command::new("ip").args(["-o", "addr", "show", "dev", "lo"]).output().expect("run `ip`");
    assert!(
        String::from_utf8_lossy(&now.stdout).contains(&format!("inet {addr}/")),
        "cannot add {addr} to lo ({}); run as root or `sudo ip addr add {addr}/8 dev lo`",
        String::from_utf8_lossy(&add.stderr).trim()
    );
}

/// One fake camera process, killed on drop.
struct FakeCamera {
    addr: String,
    serial: String,
    child: Option<Child>,
}

impl FakeCamera {
    fn start(addr: &str, serial: &str) -> FakeCamera {
        ensure_loopback_address(addr);
        let mut f = FakeCamera { addr: addr.into(), serial: serial.into(), child: None };
        f.restart();
        f
    }

    fn restart(&mut self) {
        assert!(self.child.is_none(), "already running");
        let child = Command::new(FAKE)
            .args(["-i", &self.addr, "-s", &self.serial])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {FAKE} (Debian package aravis-tools): {e}"));
        self.child = Some(child);
        // Ready when discovery sees it (bounded: 100 rounds).
        for _ in 0..100 {
            if let Some(c) = self.child.as_mut() {
                if let Ok(Some(status)) = c.try_wait() {
                    panic!("{FAKE} -i {} exited with {status}", self.addr);
                }
            }
            if discover().expect("discovery").iter().any(|d| d.serial == self.serial) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("fake camera {} on {} never showed up in discovery", self.serial, self.addr);
    }

    fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        self.kill();
    }
}

fn settings(addr: &str) -> AravisSettings {
    AravisSettings { device_id: Some(addr.into()), ..AravisSettings::default() }
}

fn small(format: PixelFormat) -> CameraConfig {
    CameraConfig {
        exposure_us: 1000.0,
        gain_db: 0.0,
        pixel_format: format,
        roi: Some(Roi { x: 0, y: 0, width: 64, height: 48 }),
    }
}

#[test]
fn discovery_lists_the_fake_camera_with_serial_model_and_formats() {
    let _fake = FakeCamera::start("127.0.0.21", "WT-DISC");
    let found = discover().expect("discovery");
    let d = found.iter().find(|d| d.serial == "WT-DISC").expect("listed").clone();
    assert_eq!((d.vendor.as_str(), d.model.as_str()), ("Aravis", "Fake"));
    assert_eq!(d.address, "127.0.0.21");
    assert!(d.id.contains("WT-DISC"), "{d:?}");
    let d = describe(d).expect("describe");
    for f in ["Mono8", "BayerRG8", "RGB8"] {
        assert!(d.pixel_formats.iter().any(|p| p == f), "{f} missing from {:?}", d.pixel_formats);
    }
}

#[test]
fn software_triggered_frames_have_the_configured_size_format_and_statistics() {
    let fake = FakeCamera::start("127.0.0.22", "WT-SW");
    // Opened by serial (no device_id), Bayer sensor, small packets with a delay.
    let s = AravisSettings {
        sensor_format: Some("BayerRG8".into()),
        packet_size: Some(1500),
        packet_delay_ns: Some(1000),
        buffers: 4,
        ..AravisSettings::default()
    };
    let mut cam = AravisCamera::open("c01", &fake.serial, &s, Arc::new(SystemClock::new())).expect("open");
    assert_eq!(cam.info().serial, "WT-SW");
    assert_eq!(cam.info().pixel_formats[0], PixelFormat::Rgb8, "colour sensor prefers RGB");
    assert!(cam.info().trigger_lines.contains(&0), "{:?}", cam.info().trigger_lines);
    cam.configure(&small(PixelFormat::Rgb8)).expect("configure");
    cam.arm(TriggerMode::Software).expect("arm");
    let mut damaged = 0;
    for i in 0..5u64 {
        let (f, d) = shot_retrying(&mut cam, &[ErrorKind::Incomplete]);
        damaged += d;
        assert_eq!((f.image.width, f.image.height, f.image.format), (64, 48, PixelFormat::Rgb8));
        assert_eq!(f.image.data.len(), 64 * 48 * 3);
        // A damaged frame still took its frame id.
        assert_eq!(f.sequence, i + damaged);
        assert!(f.device_timestamp_ns.is_some());
        f.verify().expect("length matches");
    }
    let st = cam.stats();
    assert_eq!(
        (st.triggers, st.frames_delivered, st.incomplete, st.timeouts, st.disconnects),
        (5 + damaged, 5, damaged, 0, 0)
    );
    let t = cam.transport_stats().expect("transport stats");
    assert!(t.completed_buffers >= 5, "{t:?}");
    // 3072-byte frames in packets of at most 1500 bytes: at least 3 data packets each.
    assert!(t.received_packets >= 15, "{t:?}");
    if damaged == 0 {
        assert_eq!((t.missing_packets, t.frames_lost), (0, 0), "{t:?}");
    }
    // Nothing triggered: a timeout, counted.
    let e = cam.grab(Duration::from_millis(200)).expect_err("no trigger");
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    assert_eq!(cam.stats().timeouts, 1);
    // Mono output from the same sensor, after a disarm.
    cam.disarm().expect("disarm");
    cam.configure(&small(PixelFormat::Mono8)).expect("mono");
    cam.arm(TriggerMode::Software).expect("arm");
    let (f, _) = shot(&mut cam);
    assert_eq!((f.image.format, f.image.data.len()), (PixelFormat::Mono8, 64 * 48));
}

#[test]
fn bad_requests_are_rejected_with_their_kind() {
    let fake = FakeCamera::start("127.0.0.23", "WT-BAD");
    let mut cam =
        AravisCamera::open("c02", "", &settings(&fake.addr), Arc::new(SystemClock::new())).expect("open");
    let e = cam.trigger().expect_err("not armed");
    assert_eq!(e.kind(), ErrorKind::InvalidConfig, "{e}");
    let too_big =
        CameraConfig { roi: Some(Roi { x: 2000, y: 0, width: 64, height: 48 }), ..small(PixelFormat::Mono8) };
    assert_eq!(cam.configure(&too_big).err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
    let e = cam.arm(TriggerMode::Hardware { line: 5 }).expect_err("no line 5");
    assert_eq!(e.kind(), ErrorKind::NotSupported, "{e}");
    assert!(e.message().contains("Line5") && e.message().contains("Line0"), "{e}");
    // Line 0 exists: armed, software triggers refused, and no frame without a pulse.
    cam.configure(&small(PixelFormat::Mono8)).expect("configure");
    cam.arm(TriggerMode::Hardware { line: 0 }).expect("line 0");
    assert_eq!(cam.trigger().err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
    assert_eq!(cam.grab(Duration::from_millis(300)).err().map(|e| e.kind()), Some(ErrorKind::Timeout));
    // GigE Vision gives one controller at a time: release the camera before reopening it.
    drop(cam);
    let clock = Arc::new(SystemClock::new());
    let bg = AravisSettings { sensor_format: Some("BayerBG8".into()), ..settings(&fake.addr) };
    let mut cam = AravisCamera::open("c03", "", &bg, clock.clone()).expect("BayerBG8 is offered");
    cam.configure(&small(PixelFormat::Rgb8)).expect("configure");
    cam.arm(TriggerMode::Software).expect("arm");
    assert_eq!(shot(&mut cam).0.image.data.len(), 64 * 48 * 3);
    drop(cam);
    let yuv = AravisSettings { sensor_format: Some("Mono12".into()), ..settings(&fake.addr) };
    let e = AravisCamera::open("c03", "", &yuv, clock).expect_err("not a known format");
    assert_eq!(e.kind(), ErrorKind::InvalidConfig, "{e}");
    assert!(e.message().contains("sensor_format"), "{e}");
}

#[test]
fn a_configured_camera_that_does_not_exist_is_a_clear_error() {
    let clock = Arc::new(SystemClock::new());
    let e =
        AravisCamera::open("c09", "NOPE-404", &AravisSettings::default(), clock.clone()).expect_err("absent");
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(e.message().contains("no device with serial \"NOPE-404\" found"), "{e}");
    ensure_loopback_address("127.0.0.99");
    let e = AravisCamera::open("c09", "", &settings("127.0.0.99"), clock).expect_err("nothing there");
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(e.message().contains("cannot open device \"127.0.0.99\""), "{e}");
}

#[test]
fn killed_camera_is_disconnected_then_reconnects_when_it_returns() {
    let mut fake = FakeCamera::start("127.0.0.24", "WT-KILL");
    let mut cam =
        AravisCamera::open("c04", "", &settings(&fake.addr), Arc::new(SystemClock::new())).expect("open");
    cam.configure(&small(PixelFormat::Mono8)).expect("configure");
    cam.arm(TriggerMode::Software).expect("arm");
    shot(&mut cam);
    assert!(cam.is_connected());

    fake.kill();
    // The heartbeat notices within seconds; until then calls time out or fail (bounded).
    let mut outcome = Vec::new();
    let mut lost = false;
    for _ in 0..100 {
        let r = cam.trigger().and_then(|()| cam.grab(Duration::from_millis(250)));
        match r {
            Err(e) if e.kind() == ErrorKind::Disconnected => {
                lost = true;
                break;
            }
            Err(e) => outcome.push(e.kind()),
            Ok(_) => panic!("frame from a killed camera"),
        }
    }
    assert!(lost, "never Disconnected; saw {outcome:?}");
    assert!(!cam.is_connected());
    assert_eq!(cam.stats().disconnects, 1);
    // While it is away every call stays Disconnected.
    assert_eq!(cam.trigger().err().map(|e| e.kind()), Some(ErrorKind::Disconnected));

    fake.restart();
    let mut back = None;
    let mut seen = Vec::new();
    for _ in 0..50 {
        match cam.trigger().and_then(|()| cam.grab(GRAB)) {
            Ok(f) => {
                back = Some(f);
                break;
            }
            Err(e) => {
                assert!(
                    matches!(e.kind(), ErrorKind::Disconnected | ErrorKind::Timeout | ErrorKind::Incomplete),
                    "unexpected error while reconnecting: {e}"
                );
                seen.push(e.to_string());
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let f = back.unwrap_or_else(|| panic!("no frames after the camera returned; saw {seen:#?}"));
    assert_eq!((f.image.width, f.image.height), (64, 48), "configuration restored");
    assert!(cam.is_connected());
    let st = cam.stats();
    assert_eq!((st.disconnects, st.reconnects), (1, 1), "{st:?}");
}

#[test]
fn several_fake_cameras_trigger_together() {
    let addrs = ["127.0.0.25", "127.0.0.26", "127.0.0.27"];
    let fakes: Vec<FakeCamera> =
        addrs.iter().enumerate().map(|(i, a)| FakeCamera::start(a, &format!("WT-SYNC{i}"))).collect();
    let clock: Arc<SystemClock> = Arc::new(SystemClock::new());
    let mut cams: Vec<AravisCamera> = fakes
        .iter()
        .enumerate()
        .map(|(i, f)| {
            AravisCamera::open(&format!("c{i}"), "", &settings(&f.addr), clock.clone()).expect("open")
        })
        .collect();
    for c in &mut cams {
        c.configure(&small(PixelFormat::Mono8)).expect("configure");
        c.arm(TriggerMode::Software).expect("arm");
    }
    let mut spreads = Vec::new();
    let mut damaged = vec![0u64; cams.len()];
    for round in 0..5u64 {
        for c in &mut cams {
            c.trigger().expect("trigger");
        }
        let mut frames = Vec::new();
        for (c, d) in cams.iter_mut().zip(&mut damaged) {
            let f = match c.grab(GRAB) {
                Ok(f) => {
                    assert_eq!(f.sequence, round + *d, "frames numbered per camera, damaged ones included");
                    f
                }
                // Re-shot alone: this round's spread then includes the re-trigger. A timeout is
                // a frame whose every packet was lost on loopback (its id taken) or a trigger the
                // camera did not act on (no id taken; seen in round 0, right after `arm`, with
                // the other tests' fake cameras on the same 2 cores); the daemon's capture
                // re-shoots both kinds. Which it was cannot be told from here, so the camera's
                // numbering must only not go back.
                Err(e) if matches!(e.kind(), ErrorKind::Incomplete | ErrorKind::Timeout) => {
                    eprintln!("round {round}: {e}; re-shooting alone");
                    let (f, _) = shot(c);
                    assert!(
                        f.sequence >= round + *d,
                        "frame ids never go back: {} after {}",
                        f.sequence,
                        round + *d
                    );
                    *d = f.sequence - round;
                    f
                }
                Err(e) => panic!("frame: {e}"),
            };
            frames.push(f);
        }
        let ts: Vec<u64> = frames.iter().map(|f| f.device_timestamp_ns.expect("timestamp")).collect();
        let spread = ts.iter().max().copied().unwrap_or(0) - ts.iter().min().copied().unwrap_or(0);
        spreads.push(spread);
    }
    eprintln!("device timestamp spread across 3 fake cameras, ns: {spreads:?}");
    assert_eq!(spreads.len(), 5);
}

/// Figures, printed (not asserted): software-trigger round trips on loopback (trigger, wait
/// for the frame) at two sizes, raw Mono8 and demosaiced Bayer.
#[test]
fn loopback_trigger_to_frame_latency_and_rate() {
    let fake = FakeCamera::start("127.0.0.28", "WT-RATE");
    let clock = Arc::new(SystemClock::new());
    for (sensor, out, w, h) in [
        ("Mono8", PixelFormat::Mono8, 640u32, 480u32),
        ("BayerRG8", PixelFormat::Rgb8, 640, 480),
        ("BayerRG8", PixelFormat::Rgb8, 2048, 2048),
    ] {
        let s = AravisSettings { sensor_format: Some(sensor.into()), ..settings(&fake.addr) };
        let mut cam = AravisCamera::open("c05", "", &s, clock.clone()).expect("open");
        let cfg = CameraConfig { roi: Some(Roi { x: 0, y: 0, width: w, height: h }), ..small(out) };
        cam.configure(&cfg).expect("configure");
        cam.arm(TriggerMode::Software).expect("arm");
        let n: u32 = 30;
        let mut lat = Vec::new();
        let all = std::time::Instant::now();
        let mut damaged = 0;
        for _ in 0..n {
            let t = std::time::Instant::now();
            let (f, d) = shot(&mut cam);
            damaged += d;
            lat.push(t.elapsed());
            assert_eq!((f.image.width, f.image.height), (w, h));
        }
        let total = all.elapsed();
        lat.sort();
        let t = cam.transport_stats().expect("stats");
        eprintln!(
            "figure: {sensor}->{out} {w}x{h}: {:.1} frames/s, trigger-to-frame median {:.2} ms, p95 {:.2} ms, max {:.2} ms; packets {} missing {} resent {}; damaged frames re-shot {damaged}",
            f64::from(n) / total.as_secs_f64(),
            lat[lat.len() / 2].as_secs_f64() * 1e3,
            lat[lat.len() * 95 / 100].as_secs_f64() * 1e3,
            lat[lat.len() - 1].as_secs_f64() * 1e3,
            t.received_packets,
            t.missing_packets,
            t.resent_packets
        );
        assert_eq!(cam.stats().frames_delivered, u64::from(n));
    }
}
