//! `wheat3dgs-hal`: the hardware abstraction of the wheat3dgs rig — the [`Camera`] and
//! [`Rig`] traits the daemon drives, the [`Clock`] they run on, and the backends: fault-
//! injecting [`mock`] devices for simulated nights and tests, and the [`replay`] camera that
//! serves a recorded dataset; the [`aravis`] backend for GigE Vision / USB3 Vision cameras
//! (device code behind the `aravis` cargo feature) and the [`v4l2`] backend for UVC webcams
//! (device code behind the `v4l2` cargo feature).
//!
//! Only this crate touches hardware; it knows nothing of the pipeline.

pub mod aravis;
pub mod camera;
pub mod clock;
pub mod error;
pub mod faults;
pub mod mock;
pub mod replay;
pub mod rig;
pub mod v4l2;

pub use camera::{
    payload_checksum, Camera, CameraConfig, CameraInfo, Frame, FrameData, PixelFormat, Roi, StreamStats,
    TriggerMode,
};
pub use clock::{Clock, ManualClock, SystemClock};
pub use error::{ConfigIssue, ErrorKind, HalError};
pub use faults::{CorruptKind, MockCameraFaults, MockRigConfig};
pub use mock::{
    CameraCall, FrameRequest, FrameSource, InjectedFaults, MockCamera, MockRig, RigCall, TestPattern,
};
pub use replay::{dataset_views, parse_view_name, ReplayCamera, ReplayView};
pub use rig::{Arrival, MoveRequest, Rig, RigInfo};
