//! A simulated capture the way the daemon drives the hardware: a rig visits three positions,
//! twelve mock cameras are armed, triggered together and grabbed at each, with one camera that
//! drops out and comes back and one that never delivers. Only the public API, through trait
//! objects.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use wheat3dgs_hal::{
    Camera, CameraCall, Clock, ErrorKind, FrameData, FrameRequest, HalError, ManualClock, MockCamera,
    MockCameraFaults, MockRig, MockRigConfig, MoveRequest, PixelFormat, Rig, RigCall, RigInfo, TriggerMode,
};

const GRAB_TIMEOUT: Duration = Duration::from_millis(200);
const POSITIONS: [[f64; 3]; 3] = [[0.5, 1.0, 2.0], [0.75, 1.0, 2.0], [1.0, 1.0, 2.0]];

/// The simulator's role: it knows where the rig is and renders accordingly. Pixel 0 encodes
/// the rig's x in centimetres, pixel 1 the camera number.
fn source(rig_x: Arc<Mutex<f64>>) -> impl Fn(&str, &FrameRequest) -> Result<FrameData, HalError> {
    move |camera_id, request| {
        let x = *rig_x.lock().map_err(|_| HalError::other("rig state poisoned"))?;
        let cam: u8 = camera_id
            .trim_start_matches('c')
            .parse()
            .map_err(|_| HalError::other(format!("bad camera id {camera_id}")))?;
        let mut data = vec![0; (request.width() * request.height()) as usize * 3];
        data[0] = (x * 100.0).round() as u8;
        data[1] = cam;
        FrameData::new(request.width(), request.height(), PixelFormat::Rgb8, data)
    }
}

fn rig(clock: Arc<dyn Clock>) -> MockRig {
    let info = RigInfo {
        id: "fip".into(),
        model: "mock cable rig".into(),
        travel_min_m: [0.0, 0.0, 0.0],
        travel_max_m: [10.0, 10.0, 4.0],
        home_m: [0.0, 0.0, 2.0],
    };
    MockRig::new(info, MockRigConfig { seed: 1, ..MockRigConfig::default() }, clock).expect("rig")
}

fn cameras(
    clock: &Arc<ManualClock>,
    rig_x: &Arc<Mutex<f64>>,
    faults: impl Fn(u32) -> MockCameraFaults,
) -> Vec<Box<dyn Camera>> {
    (1..=12)
        .map(|n| {
            let id = format!("c{n:02}");
            let cam = MockCamera::new(
                MockCamera::default_info(&id, 8, 6),
                Arc::new(source(rig_x.clone())),
                faults(n),
                clock.clone(),
            )
            .expect("camera");
            Box::new(cam) as Box<dyn Camera>
        })
        .collect()
}

/// Grabs with one retry on a lost or damaged frame, as the daemon's policy does.
fn capture(cam: &mut dyn Camera) -> Result<FrameData, ErrorKind> {
    let mut last = ErrorKind::Other;
    for attempt in 0..2 {
        if attempt > 0 {
            cam.trigger().map_err(|e| e.kind())?;
        }
        match cam.grab(GRAB_TIMEOUT).and_then(|f| f.verify().map(|()| f)) {
            Ok(f) => return Ok(f.image),
            Err(e) if matches!(e.kind(), ErrorKind::Timeout | ErrorKind::Incomplete) => {
                last = e.kind();
            }
            Err(e) => return Err(e.kind()),
        }
    }
    Err(last)
}

#[test]
fn three_positions_twelve_cameras_with_a_dropout_and_a_dead_camera() {
    let clock = Arc::new(ManualClock::new(Duration::from_secs(1_700_000_000)));
    let rig_x = Arc::new(Mutex::new(0.0));
    let mut rig = rig(clock.clone());
    let mut cams = cameras(&clock, &rig_x, |n| match n {
        // Lost right after its first frame; back 4 s later, i.e. after the second move
        // (each move takes about 2.7 s): it misses position 2 only.
        5 => MockCameraFaults {
            disconnect_after_frames: Some(1),
            reconnect_after_ms: Some(4_000),
            ..Default::default()
        },
        7 => MockCameraFaults { timeout_rate: 1.0, ..Default::default() },
        _ => MockCameraFaults::default(),
    });

    rig.home(Duration::from_secs(60)).expect("home");
    for cam in cams.iter_mut() {
        cam.arm(TriggerMode::Software).expect("arm");
    }
    let mut got: Vec<Vec<Result<(u8, u8), ErrorKind>>> = vec![Vec::new(); 12];
    for target in POSITIONS {
        let arrival =
            rig.move_to(&MoveRequest::new(target, 0.002, Duration::from_secs(30))).expect("arrives");
        assert!(arrival.error_m <= 0.002);
        *rig_x.lock().expect("lock") = arrival.position_m[0];
        let triggered: Vec<Result<(), ErrorKind>> =
            cams.iter_mut().map(|c| c.trigger().map_err(|e| e.kind())).collect();
        for (i, cam) in cams.iter_mut().enumerate() {
            let r = match triggered[i] {
                Ok(()) => capture(cam.as_mut()).map(|f| (f.data[0], f.data[1])),
                Err(k) => Err(k),
            };
            got[i].push(r);
        }
    }
    rig.stop().expect("stop");

    for (i, frames) in got.iter().enumerate() {
        let n = i as u8 + 1;
        let want: Vec<Result<(u8, u8), ErrorKind>> = match n {
            5 => vec![Ok((50, 5)), Err(ErrorKind::Disconnected), Ok((100, 5))],
            7 => vec![Err(ErrorKind::Timeout); 3],
            _ => vec![Ok((50, n)), Ok((75, n)), Ok((100, n))],
        };
        assert_eq!(frames, &want, "camera {n}");
    }
    let s5 = cams[4].stats();
    assert_eq!((s5.disconnects, s5.reconnects, s5.frames_delivered), (1, 1, 2));
    let s7 = cams[6].stats();
    assert_eq!((s7.triggers, s7.timeouts, s7.frames_delivered), (6, 6, 0));
    assert_eq!(cams[0].stats().frames_delivered, 3);

    let calls = rig.calls();
    assert_eq!(calls.len(), 5);
    assert_eq!(calls[0], RigCall::Home { timeout: Duration::from_secs(60) });
    for (call, target) in calls[1..4].iter().zip(POSITIONS) {
        assert!(matches!(call, RigCall::MoveTo(r) if r.target_m == target), "{call:?}");
    }
    assert_eq!(calls[4], RigCall::Stop);
}

#[test]
fn cameras_can_be_grabbed_from_worker_threads() {
    let clock = Arc::new(ManualClock::new(Duration::from_secs(10)));
    let rig_x = Arc::new(Mutex::new(0.25));
    let mut cams = cameras(&clock, &rig_x, |_| MockCameraFaults::default());
    for cam in cams.iter_mut() {
        cam.arm(TriggerMode::Software).expect("arm");
        cam.trigger().expect("trigger");
    }
    // As the daemon does with spawn_blocking: each camera is moved to its own thread.
    let frames: Vec<(u64, u8, u8)> = std::thread::scope(|s| {
        let handles: Vec<_> = cams
            .iter_mut()
            .map(|cam| {
                s.spawn(move || {
                    cam.grab(GRAB_TIMEOUT).map(|f| (f.sequence, f.image.data[0], f.image.data[1]))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("no panic").expect("frame")).collect()
    });
    let want: Vec<(u64, u8, u8)> = (1..=12).map(|n| (0, 25, n)).collect();
    assert_eq!(frames, want);
    let delivered: Vec<u64> = cams.iter().map(|c| c.stats().frames_delivered).collect();
    assert_eq!(delivered, vec![1; 12]);
}

#[test]
fn mock_camera_records_the_synchronised_sequence() {
    let clock = Arc::new(ManualClock::default());
    let mut cam = MockCamera::new(
        MockCamera::default_info("c01", 4, 4),
        Arc::new(wheat3dgs_hal::TestPattern),
        MockCameraFaults::default(),
        clock,
    )
    .expect("camera");
    cam.arm(TriggerMode::Software).expect("arm");
    for _ in 0..3 {
        cam.trigger().expect("trigger");
        cam.grab(GRAB_TIMEOUT).expect("frame");
    }
    let want: Vec<CameraCall> = std::iter::once(CameraCall::Arm(TriggerMode::Software))
        .chain((0..3).flat_map(|_| [CameraCall::Trigger, CameraCall::Grab { timeout: GRAB_TIMEOUT }]))
        .collect();
    assert_eq!(cam.calls(), want.as_slice());
}
