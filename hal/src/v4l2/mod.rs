//! The V4L2 backend: UVC webcams and other Video4Linux2 capture devices. Decoding and frame
//! bookkeeping ([`frames`]) are pure and always compiled; the device code ([`V4l2Camera`])
//! needs the `v4l2` cargo feature.

pub mod frames;

pub use frames::{decode_frame, decode_mjpeg, timeval_to_ns, with_huffman_tables, yuyv_to_rgb, V4l2Format};
