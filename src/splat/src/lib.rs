//! 3D Gaussian Splatting engine: the model, its PLY file, and the CPU reference renderer with its
//! backward pass, losses and optimiser. The Vulkan backend mirrors the renderer kernel by kernel
//! and is tested against it.
//!
//! # Stages (each a GPU kernel or kernel group; every buffer a flat `f32`/`u32`/`u64` array)
//!
//! | stage | CPU function | reads | writes |
//! |---|---|---|---|
//! | 1 project + SH | [`project::project`] | [`model::Gaussians`], [`camera::SplatCamera`] | [`project::Projected`]: `means2d[N*2]`, `conics[N*3]`, `depths[N]`, `radii[N]` (u32), `extents[N*2]`, `colors[N*3]`, `opacities[N]` |
//! | 2 intersect | [`tiles::count_tiles`], [`tiles::exclusive_scan`], [`tiles::emit_intersections`] | `Projected` | `tiles_touched[N]`, unsorted `keys[M]` (u64), `gaussian_ids[M]` (u32) |
//! | 3 sort | [`tiles::radix_sort_pairs`] | keys, ids | sorted keys, ids |
//! | 4 ranges | [`tiles::tile_ranges`] | sorted keys | `tile_ranges[T*2]` (u32) |
//! | 5 rasterize | [`raster::rasterize`] | all above | `image[H*W*3]`, `final_t[H*W]`, `n_contrib[H*W]` (u32) |
//! | 6a raster backward | [`raster::rasterize_backward`] | all above, `v_image[H*W*3]` | [`project::ProjectedGrads`]: `means2d[N*2]`, `conics[N*3]`, `colors[N*3]`, `opacities[N]` |
//! | 6b project backward | [`project::project_backward`] | `Gaussians`, camera, `ProjectedGrads` | [`model::GaussianGrads`] (parameter layout + `means2d[N*2]`) |
//!
//! [`render::render`] and [`render::backward`] run them in order. Conventions (pixel centres,
//! conic layout, key layout, culling, cut-offs) are documented in each stage's module.
//! Training-side pieces: [`loss`] (L1 + D-SSIM, PSNR), [`adam`] (optimiser and position lr
//! schedule), [`sh`] (spherical harmonics), [`ply`] (the standard 3DGS PLY file).

pub mod adam;
pub mod bench;
pub mod camera;
pub mod loss;
pub mod model;
pub mod ply;
pub mod project;
pub mod raster;
pub mod render;
pub mod sh;
pub mod tiles;
pub mod train;
pub mod vulkan;

pub use camera::SplatCamera;
pub use model::{Gaussian, GaussianGrads, Gaussians};
pub use render::{backward, render, Render, RenderError, RenderOptions};
