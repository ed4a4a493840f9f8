//! The stand-in for a trained model of a simulated dataset, shared by tests/segment3d.rs and
//! tests/segment3d_vulkan.rs through `#[path]`: the library's own
//! (`wheat3dgs_pipeline::budget`, also stage b of `wheatd eval budget`), unwrapped for tests.

use wheat3dgs::pipeline::budget;
use wheat3dgs::splat::model::Gaussians;
use wheat3dgs::store::dataset::Dataset;

/// [`budget::standin_model`]: every gt head cut into `chunks` Gaussians, plus clutter.
pub fn standin_model(ds: &Dataset, chunks: usize) -> Gaussians {
    budget::standin_model(ds, chunks).expect("a simulated dataset")
}

/// [`budget::nearest_gt_head`]: the gt head within 1 cm of every Gaussian, 0 for none.
#[allow(dead_code)]
pub fn nearest_gt_head(ds: &Dataset, g: &Gaussians) -> Vec<u32> {
    budget::nearest_gt_head(ds, g).expect("a simulated dataset")
}
