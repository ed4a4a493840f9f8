//! Phenotyping: per-head point-cloud cleaning, trait extraction, per-row statistics and
//! agreement with a reference (paper §3.5 and §5.3, reference code `wheatheadsmorphology`).
//!
//! Owns:
//! - [`TraitParams`]: every parameter of cleaning and trait extraction, with the reference
//!   defaults (embeddable in the daemon config: `deny_unknown_fields`);
//! - [`clean`]: seeded subsampling, HDBSCAN main-cluster extraction, robust statistical outlier
//!   removal;
//! - [`traits`]: PCA, length (smoothing curve in the PC1-PC2 plane, [`spline`]), width, convex
//!   hull volume ([`hull`]), curvature, inclination; [`measure_head`] runs the whole chain and
//!   reports degenerate heads with a reason instead of failing;
//! - [`splats`]: a head's cloud from its Gaussians — their centres, or points drawn from the
//!   splats for coarse reconstructions ([`HeadCloud`]);
//! - [`batch`]: measuring a folder of per-head clouds in parallel into [`HeadRecord`]s;
//! - [`rows`]: row assignment from `plot.json`, per-row summaries, `rows.csv`, one-way ANOVA;
//! - [`stats`]: descriptive statistics, ANOVA, Pearson correlation, MAE/MAPE;
//! - [`mcd`]: the Minimum Covariance Determinant (FastMCD) failure-case filter;
//! - [`agreement`]: matching estimated heads to reference heads and the paper's agreement tables
//!   (per instance and per row average, before and after the MCD filter).
//!
//! Units: point clouds are in metres; traits in [`HeadTraits`] are in metres / m³ and are
//! converted to the cm / cm³ of `heads.csv` only when a [`HeadRecord`] is built.
//!
//! [`HeadRecord`]: wheat3dgs_core::store::heads::HeadRecord

pub mod agreement;
pub mod batch;
pub mod clean;
pub mod extent;
pub mod hull;
pub mod mcd;
pub mod params;
pub mod rows;
pub mod splats;
pub mod spline;
pub mod stats;
pub mod traits;

#[cfg(test)]
pub(crate) mod shapes;

pub use agreement::{agreement, AgreementParams, AgreementReport};
pub use batch::{measure_folder, MeasuredHead};
pub use params::{TraitMethod, TraitParams};
pub use rows::{anova_by_trait, row_summaries, write_rows_csv, RowSummary, Trait};
pub use splats::HeadCloud;
pub use traits::{measure_head, Degenerate, HeadMeasurement, HeadTraits};

use std::path::PathBuf;

use wheat3dgs_core::store::error::StoreError;

/// Errors of the phenotyping stage: bad input data or parameters, or unreadable files.
///
/// Degenerate heads (too few points, flat clouds, everything noise) are *not* errors: they are
/// reported per head with a [`Degenerate`] reason.
#[derive(Debug, thiserror::Error)]
pub enum PhenotypeError {
    /// A point of a head cloud has a NaN or infinite coordinate.
    #[error("point {index} is not finite: ({}, {}, {}); expected finite coordinates in metres", point[0], point[1], point[2])]
    NonFinitePoint { index: usize, point: [f64; 3] },
    /// A parameter is out of its valid range.
    #[error("invalid parameter {key}: {message}")]
    InvalidParam { key: String, message: String },
    /// Bad input to a statistic (e.g. mismatched lengths); the message says what was expected.
    #[error("{0}")]
    InvalidInput(String),
    /// A file could not be read or written.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A head cloud file is malformed (names the file).
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
}

/// Result with [`PhenotypeError`].
pub type Result<T, E = PhenotypeError> = std::result::Result<T, E>;
