//! `gt/sim.json`: what the simulator (`wheat3dgs-sim`) says of a dataset it wrote, read back by
//! the pipeline's evaluation (heads visible in at least one view). One type for writer and readers.

use serde::{Deserialize, Serialize};

/// Deterministic facts about a simulated dataset (written to `gt/sim.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimInfo {
    pub preset: String,
    pub seed: u64,
    pub plot_id: String,
    pub width: u32,
    pub height: u32,
    pub n_heads: usize,
    pub n_views: usize,
    /// Heads visible in at least one view.
    pub heads_seen: usize,
    /// Sum over views of the visible head instances.
    pub visible_instances: usize,
    pub n_points3d: usize,
    /// The night of the season for a grown plot (`wheat3dgs_sim::Scene::generate_night`);
    /// absent for the mature plot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub night: Option<u32>,
    pub genotypes: Vec<GenotypeInfo>,
    pub views: Vec<ViewInfo>,
}

/// A genotype's trait distributions, as drawn by the simulator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GenotypeInfo {
    pub row: u32,
    pub genotype: String,
    pub length_cm_mean: f64,
    pub length_cm_sd: f64,
    pub width_cm_mean: f64,
    pub width_cm_sd: f64,
    pub awned: bool,
    /// Night (fractional) on which the genotype's first heads emerge; written for a night's
    /// plot only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_night: Option<f64>,
    /// Time constant of head length growth, nights (width: 1.25 times this); night's plot only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub growth_tau_nights: Option<f64>,
}

/// Per view: visible instances and their mean visibility fraction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewInfo {
    pub view: String,
    pub held_out: bool,
    pub instances: usize,
    pub mean_visibility: f64,
}
