//! On-disk layout of datasets and results (DESIGN.md §4) and the types stored in them.
//!
//! Owns: `plot.json` ([`plot`]), per-view instance masks in COCO RLE ([`masks`]) and as one COCO
//! file ([`coco`]), the per-head
//! table `heads.csv` ([`heads`]), point-cloud PLY / xyz files ([`ply`]), the dataset folder as a
//! whole ([`dataset`]), atomic file writes ([`atomic`]) and the error type of every file format
//! ([`StoreError`], also used by `geometry::colmap` and `geometry::nerfstudio`). Every file is
//! written atomically (temp file, fsync, rename).

pub mod atomic;
pub mod coco;
pub mod dataset;
pub mod error;
pub mod heads;
pub mod masks;
pub mod plot;
pub mod ply;
pub mod ply_header;
pub mod sim_info;

pub use error::{Result, StoreError};
