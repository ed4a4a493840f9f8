//! `heads.csv`: one row per wheat head (DESIGN.md §4). Used for results and for the simulator's
//! ground truth (`gt/heads.csv`), with the same columns.

use serde::{Deserialize, Serialize};

/// Column header of `heads.csv`, in order (contract).
pub const HEADS_CSV_HEADER: &str =
    "id,row,genotype,x,y,z,length_cm,width_cm,volume_cm3,curvature,inclination_deg,n_points,n_views";

/// One wheat head. Traits are `None` when they could not be measured (written as empty cells).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadRecord {
    pub id: u32,
    pub row: u32,
    pub genotype: String,
    /// Centre in the plot frame, metres.
    pub centre: [f64; 3],
    pub length_cm: Option<f64>,
    pub width_cm: Option<f64>,
    pub volume_cm3: Option<f64>,
    /// Arc length / chord (>= 1).
    pub curvature: Option<f64>,
    /// Angle between the head's main axis and the vertical, degrees.
    pub inclination_deg: Option<f64>,
    pub n_points: u32,
    pub n_views: u32,
}
