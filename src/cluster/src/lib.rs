//! Processing offloaded to a Slurm cluster, the parts that know nothing of the daemon:
//! `[processing.slurm]` ([`SlurmConfig`]), the Slurm client ([`Slurm`]: `sbatch`, `squeue`,
//! `scontrol`, `sacct`, `scancel`, `sinfo`, each bounded by a timeout, locally or behind a
//! command prefix such as `ssh`), staging folders to and from the shared file system with
//! SHA-256 manifests ([`stage`]), and the batch scripts ([`script`]).
//!
//! The daemon (`wheat3dgs::daemon::cluster`) decides when to submit, retry and fall back; the
//! job itself runs `wheatd process --job job.json` on a node.

pub mod config;
pub mod script;
pub mod slurm;
pub mod stage;

pub use config::SlurmConfig;
pub use slurm::{ErrorKind, JobState, Slurm, SlurmError};
pub use stage::{Manifest, StageError};
