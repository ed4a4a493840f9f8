//! Atomic file writes: temp file in the same folder, fsync, rename.
