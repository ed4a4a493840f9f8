//! Mock devices for simulated nights and tests: [`MockCamera`], whose pictures come from a
//! [`FrameSource`] the application supplies, and [`MockRig`]. Both are deterministic for a
//! given seed and call sequence, run on an injectable [`Clock`](crate::Clock), inject the
//! faults of [`crate::faults`], and record the calls made to them so tests can assert them.

pub mod camera;
pub mod image_faults;
pub mod rig;

pub use camera::{CameraCall, FrameRequest, FrameSource, InjectedFaults, MockCamera, TestPattern};
pub use rig::{MockRig, RigCall};
