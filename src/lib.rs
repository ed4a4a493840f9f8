//! wheat3dgs: the pipeline library behind the `wheatd` edge daemon.
//!
//! See `ARCHITECTURE.md` for the map. Each module owns one stage and its types; the binary
//! (`src/main.rs`) is a thin clap layer over these modules.

pub mod cameras;
pub mod config;
pub mod daemon;
pub mod geometry;
pub mod perceive;
pub mod phenotype;
pub mod pipeline;
pub mod publish;
pub mod report;
pub mod rig;
pub mod segment3d;
pub mod sim;
pub mod splat;
pub mod store;
