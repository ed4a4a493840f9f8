//! nerfstudio transforms.json I/O.
