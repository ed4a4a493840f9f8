//! On-disk layout of datasets and results (DESIGN.md §4) and the types stored in them.
//!
//! Owns: `plot.json` ([`plot`]), per-view instance masks in COCO RLE ([`masks`]), the per-head
//! table `heads.csv` ([`heads`]), the dataset folder as a whole ([`dataset`]), and atomic file
//! writes ([`atomic`]). Every file is written atomically (temp file, fsync, rename).

pub mod atomic;
pub mod dataset;
pub mod heads;
pub mod masks;
pub mod plot;
