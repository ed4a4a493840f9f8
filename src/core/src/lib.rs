//! wheat3dgs-core: the data every stage shares, and nothing that runs a stage.
//!
//! Owns the camera and pose conventions and their file formats ([`geometry`]: COLMAP,
//! nerfstudio `transforms.json`), the on-disk layout of datasets and results with every file
//! type stored in them ([`store`]: `plot.json`, masks in COCO RLE, `heads.csv`, point-cloud PLY,
//! atomic writes), the rule for ids that become topic levels and message ids ([`ids`]) and the
//! one type of a config problem tied to its key path ([`ConfigIssue`]).
//!
//! Layering (enforced by Cargo): this crate depends on no other crate of the workspace; every
//! stage crate depends on it.

pub mod geometry;
pub mod ids;
mod issue;
pub mod store;
pub mod text;

pub use issue::ConfigIssue;
