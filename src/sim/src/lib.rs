//! Procedural wheat plot simulator with exact ground truth.
//!
//! Owns: the presets ([`Preset`]), the procedural plot ([`scene`]: six rows of one genotype
//! each, heads as closed spindle meshes along bent spines, awns, stems, leaves, soil, lighting),
//! the simulated 12-camera rig at three positions ([`rig`]), the CPU renderer ([`mod@render`]:
//! triangle rasterizer with z-buffer, 9-sample MSAA, shadow map, sensor noise, per-pixel head ids
//! and depth, per-head visibility) and the writer of a complete synthetic dataset with ground
//! truth ([`write_dataset`]).
//!
//! Typical use: `Scene::generate(preset, seed)`, `rig::views(preset, &scene.plot)`, then a
//! [`Renderer`] (shares the sun's shadow map between views) and `renderer.render(&view, seed)`,
//! [`render_masks`] for the ground-truth masks; or [`write_dataset`] for all of it on disk.
//! The `full` preset is the `plot` scene rendered at the real camera's 3912 x 2960.
//!
//! The season ([`growth`]): `Scene::generate` is the mature plot; `Scene::generate_night(preset,
//! seed, night)` is the same plot on night `night`, grown by a seeded model per genotype. Each
//! genotype heads on its own night (spread over nights 0..4, ±0.25), its heads emerge over the
//! 1.5 nights after that, and an emerged head's length and width are its mature (plateau) size
//! times `1 - 0.6 exp(-age / tau)` (`tau` 1.2..2.2 nights per genotype, 1.25 `tau` for width),
//! so 40 % at emergence and within 1 % of the plateau for every head from night 18. Heads not
//! yet emerged are absent (no mesh, not in the truth; ids of the others do not change), and the
//! layout, clutter and lighting are the mature plot's on every night. `Scene::truth_trajectory`
//! gives the exact per-genotype truth over nights without rendering, and
//! [`write_dataset_night`] writes a night's dataset (`gt/sim.json` gets the night and each
//! genotype's heading night and time constant).
//!
//! Conventions (DESIGN.md §3): plot frame in metres, X across rows, Y along rows, Z up, soil at
//! z = 0; cameras in OpenCV axes with world-to-camera poses. Pixel `(i, j)` covers
//! `[i, i+1) x [j, j+1)` in image coordinates; its centre is `(i + 0.5, j + 0.5)` (COLMAP's
//! convention). Labels and depth of a pixel are those of the surface seen through its centre.
//!
//! Ground truth (per head, see [`scene::HeadTruth`]): length = arc length of the spine polyline,
//! width = largest ring diameter of the head mesh, volume = enclosed volume of the closed head
//! mesh (divergence theorem), centre = centroid of that solid, curvature = length / chord,
//! inclination = angle of the chord from the vertical in `[0, 90]` degrees. Awns are **not**
//! part of a head: they carry id 0 in the label images (they still occlude), and are excluded
//! from the head's mesh, volume, width and surface samples.
//!
//! Determinism: the same `(preset, seed)` (and night) gives byte-identical scenes, images, masks
//! and files.
//! Every random stream is a `ChaCha8Rng` seeded from the seed and a fixed stream number;
//! rendering is parallel per band of tile rows, and no pixel value depends on scheduling.

mod dataset;
pub mod frames;
pub mod growth;
pub mod mesh;
pub mod plant;
mod raster;
pub mod render;
pub mod rig;
pub mod scene;
mod shade;

use std::fmt;
use std::str::FromStr;

pub use dataset::{
    write_dataset, write_dataset_night, GenotypeInfo, SimInfo, SimSummary, SimTimings, ViewInfo,
};
pub use frames::SimFrameSource;
pub use growth::{growth_fraction, GenotypeNightTruth, Growth, NightTruth, TraitStats};
pub use render::{render, render_masks, HeadVisibility, Render, RenderOptions, Renderer};
pub use scene::{HeadTruth, Scene};

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A preset name that is not one of `tiny`, `small`, `plot`, `full`.
    #[error("unknown simulator preset {found:?}: expected one of tiny, small, plot, full")]
    UnknownPreset { found: String },
    /// Writing the dataset failed.
    #[error("writing the simulated dataset: {0}")]
    Store(#[from] wheat3dgs_core::store::error::StoreError),
}

/// Size presets of the simulated plot and its images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Preset {
    /// Tens of heads on a short patch of the plot, 160 px wide images: unit tests.
    Tiny,
    /// About 120 heads on the whole plot, 480 px wide images.
    Small,
    /// About 350 heads on the whole plot, 1024 px wide images.
    Plot,
    /// The `plot` scene at the real camera resolution, 3912 x 2960.
    Full,
}

impl Preset {
    pub const ALL: [Preset; 4] = [Preset::Tiny, Preset::Small, Preset::Plot, Preset::Full];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::Small => "small",
            Preset::Plot => "plot",
            Preset::Full => "full",
        }
    }

    /// The numbers behind the preset.
    pub fn params(self) -> PresetParams {
        let base = PresetParams {
            width: 1024,
            height: image_height(1024),
            plot_size: [1.0, 1.5],
            rows: 6,
            heads_per_row: 58,
            leaves_per_tiller: 2,
            filler_leaves_per_row: 40,
            samples_per_head: 4000,
            points3d_per_view: 1000,
            shadow_map_size: 2048,
        };
        match self {
            Preset::Tiny => PresetParams {
                width: 160,
                height: image_height(160),
                plot_size: [1.0, 0.6],
                heads_per_row: 6,
                leaves_per_tiller: 1,
                filler_leaves_per_row: 6,
                samples_per_head: 1000,
                points3d_per_view: 150,
                shadow_map_size: 512,
                ..base
            },
            Preset::Small => PresetParams {
                width: 480,
                height: image_height(480),
                heads_per_row: 20,
                filler_leaves_per_row: 16,
                samples_per_head: 3000,
                points3d_per_view: 400,
                shadow_map_size: 1024,
                ..base
            },
            Preset::Plot => base,
            Preset::Full => PresetParams {
                width: rig::FULL_WIDTH,
                height: rig::FULL_HEIGHT,
                points3d_per_view: 3000,
                shadow_map_size: 4096,
                ..base
            },
        }
    }
}

/// Image height with the real camera's aspect ratio (3912:2960) for `width`.
fn image_height(width: u32) -> u32 {
    ((width as f64 * rig::FULL_HEIGHT as f64 / rig::FULL_WIDTH as f64).round() as u32).max(1)
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| SimError::UnknownPreset { found: s.to_string() })
    }
}

/// The numbers of a [`Preset`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PresetParams {
    /// Image size in pixels (aspect of the real camera).
    pub width: u32,
    pub height: u32,
    /// Plot extent `[x, y]` in metres (X across rows, Y along rows).
    pub plot_size: [f64; 2],
    /// Seeding rows across X, one genotype each.
    pub rows: u32,
    /// Heads planted per row (a few may be dropped when they cannot be placed without
    /// intersecting a neighbour).
    pub heads_per_row: u32,
    /// Leaves on every head-bearing stem.
    pub leaves_per_tiller: u32,
    /// Extra lower-canopy leaves per row (non-heading tillers, basal leaves).
    pub filler_leaves_per_row: u32,
    /// Ground-truth surface samples per head (`gt/heads/<id>.ply`).
    pub samples_per_head: usize,
    /// Sparse points sampled per view for `sparse/0/points3D.txt`.
    pub points3d_per_view: usize,
    /// Side of the sun's shadow map in texels.
    pub shadow_map_size: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preset_names_round_trip() {
        for p in Preset::ALL {
            assert_eq!(p.to_string().parse::<Preset>().unwrap(), p);
        }
        assert_eq!(" Small ".parse::<Preset>().unwrap(), Preset::Small);
        let err = "huge".parse::<Preset>().unwrap_err().to_string();
        assert!(err.contains("huge") && err.contains("tiny"), "{err}");
    }

    #[test]
    fn presets_keep_the_camera_aspect() {
        let aspect = rig::FULL_WIDTH as f64 / rig::FULL_HEIGHT as f64;
        for p in Preset::ALL {
            let k = p.params();
            let a = k.width as f64 / k.height as f64;
            assert!((a - aspect).abs() < 0.01, "{p}: {a}");
        }
        assert_eq!(Preset::Tiny.params().width, 160);
        assert_eq!(Preset::Full.params().height, 2960);
    }
}
