//! Procedural wheat plot simulator with exact ground truth.
