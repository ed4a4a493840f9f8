//! COLMAP model I/O (text and binary).
