//! wheat3dgs: the `wheatd` app — config composition, the daemon, cameras, rig bridges and MQTT
//! publishing — over the stage crates of the workspace.
//!
//! See `ARCHITECTURE.md` for the map. The stage crates are re-exported under their module names
//! (`wheat3dgs::splat` is `wheat3dgs_splat`), so the binary, the integration tests and tools
//! have one path to every stage; the dependency graph itself is in the crates' `Cargo.toml`.

pub mod cameras;
pub mod config;
pub mod daemon;
pub mod fuzz;
pub mod publish;
pub mod rig;
pub mod sqlite;

pub use wheat3dgs_cluster as cluster;
pub use wheat3dgs_core::{geometry, store, text};
pub use wheat3dgs_perceive as perceive;
pub use wheat3dgs_phenotype as phenotype;
pub use wheat3dgs_pipeline as pipeline;
pub use wheat3dgs_pipeline::report;
pub use wheat3dgs_segment3d as segment3d;
pub use wheat3dgs_sim as sim;
pub use wheat3dgs_splat as splat;
