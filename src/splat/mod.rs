//! 3D Gaussian Splatting engine.
