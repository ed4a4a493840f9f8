//! Measuring a folder of per-head clouds (`<id>.ply` or `<id>.txt` / `<id>.xyz`, metres) in
//! parallel into [`HeadRecord`]s, as `wheatd traits HEADS_DIR --out heads.csv` does.
//!
//! Files are read with `store::ply`; other files in the folder are ignored. Heads are measured
//! in parallel with rayon, each with its own seed derived from the run seed and the head id, so
//! the output (ordered by id) is the same whatever the thread count.
//!
//! [`measure_gaussian_heads`] measures the heads of a segmented model directly (what `process`
//! does), with the cloud source of [`HeadCloud`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::params::TraitParams;
use super::splats::{self, HeadCloud};
use super::traits::{measure_head, HeadMeasurement};
use super::{PhenotypeError, Result};
use wheat3dgs_core::store::heads::HeadRecord;
use wheat3dgs_core::store::plot::PlotInfo;
use wheat3dgs_core::store::ply::read_ply_points;
use wheat3dgs_splat::Gaussians;

/// One measured head of a folder.
#[derive(Clone, Debug, PartialEq)]
pub struct MeasuredHead {
    /// The `heads.csv` row (traits in cm / cm³; row and genotype from the plot when given).
    pub record: HeadRecord,
    /// Full measurement (cleaning counts, SI traits, degenerate reason).
    pub measurement: HeadMeasurement,
    /// The file it was read from.
    pub source: PathBuf,
}

impl MeasuredHead {
    /// Why the head has no traits (`None` when it has them).
    pub fn reason(&self) -> Option<String> {
        self.measurement.reason()
    }
}

/// Seed of head `id` in a run seeded with `seed` (SplitMix64 of both).
pub fn head_seed(seed: u64, id: u32) -> u64 {
    let mut z = seed ^ (u64::from(id).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The `heads.csv` record of a measured head. `row`/`genotype` come from `plot` (by centre x)
/// or are 0 / empty; `n_views` is 0 (unknown to this stage).
pub fn head_record(id: u32, m: &HeadMeasurement, plot: Option<&PlotInfo>) -> HeadRecord {
    let (row, genotype) = plot
        .and_then(|p| p.row_of(m.centre[0]))
        .map(|r| (r.index, r.genotype.clone()))
        .unwrap_or((0, String::new()));
    let t = m.traits.as_ref();
    HeadRecord {
        id,
        row,
        genotype,
        centre: m.centre,
        length_cm: t.map(|t| t.length_m * 100.0),
        width_cm: t.map(|t| t.width_m * 100.0),
        volume_cm3: t.map(|t| t.volume_m3 * 1e6),
        curvature: t.map(|t| t.curvature),
        inclination_deg: t.map(|t| t.inclination_deg),
        n_points: u32::try_from(m.n_points).unwrap_or(u32::MAX),
        n_views: 0,
    }
}

/// The head clouds of `dir`: `(id, path)` ordered by id, for files named `<id>.ply`,
/// `<id>.txt` or `<id>.xyz` (`id` a non-negative integer; leading zeros allowed).
///
/// Errors when the folder cannot be read, when a cloud file's stem is not an integer id, or
/// when two files give the same id.
pub fn head_files(dir: &Path) -> Result<Vec<(u32, PathBuf)>> {
    let entries = std::fs::read_dir(dir).map_err(|e| PhenotypeError::File {
        path: dir.to_path_buf(),
        message: format!("cannot read folder: {e}"),
    })?;
    let mut out: BTreeMap<u32, PathBuf> = BTreeMap::new();
    for entry in entries {
        let entry = entry.map_err(|e| PhenotypeError::File {
            path: dir.to_path_buf(),
            message: format!("cannot read folder: {e}"),
        })?;
        let path = entry.path();
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("ply" | "txt" | "xyz")) || !path.is_file() {
            continue;
        }
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let id: u32 = stem.parse().map_err(|_| PhenotypeError::File {
            path: path.clone(),
            message: format!(
                "expected a file named <id>.ply/.txt/.xyz with an integer id, found stem {stem:?}"
            ),
        })?;
        if let Some(prev) = out.insert(id, path.clone()) {
            return Err(PhenotypeError::File {
                path,
                message: format!("head id {id} also given by {}", prev.display()),
            });
        }
    }
    Ok(out.into_iter().collect())
}

/// Reads one head cloud (metres) as f64 points.
pub fn read_head_cloud(path: &Path) -> Result<Vec<[f64; 3]>> {
    let pts = read_ply_points(path)?;
    Ok(pts.into_iter().map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]).collect())
}

/// Measures every head cloud of `dir` in parallel; output ordered by id.
///
/// Degenerate heads are kept with empty traits and their reason. A file that cannot be read,
/// or holds a non-finite coordinate, fails the whole call naming the file.
pub fn measure_folder(
    dir: &Path,
    params: &TraitParams,
    plot: Option<&PlotInfo>,
    seed: u64,
) -> Result<Vec<MeasuredHead>> {
    params.check()?;
    let files = head_files(dir)?;
    files
        .par_iter()
        .map(|(id, path)| {
            let pts = read_head_cloud(path)?;
            let m = measure_head(&pts, params, head_seed(seed, *id)).map_err(|e| match e {
                PhenotypeError::NonFinitePoint { .. } => {
                    PhenotypeError::File { path: path.clone(), message: e.to_string() }
                }
                other => other,
            })?;
            Ok(MeasuredHead { record: head_record(*id, &m, plot), measurement: m, source: path.clone() })
        })
        .collect()
}

/// Measures clouds built elsewhere (`(id, points)`, ids ascending), each with its own seed, as
/// [`measure_folder`] does; `source` is recorded for every head.
pub fn measure_clouds(
    clouds: &[(u32, Vec<[f64; 3]>)],
    params: &TraitParams,
    plot: Option<&PlotInfo>,
    seed: u64,
    source: &Path,
) -> Result<Vec<MeasuredHead>> {
    params.check()?;
    clouds
        .par_iter()
        .map(|(id, pts)| {
            let m = measure_head(pts, params, head_seed(seed, *id)).map_err(|e| PhenotypeError::File {
                path: source.to_path_buf(),
                message: format!("head {id}: {e}"),
            })?;
            Ok(MeasuredHead {
                record: head_record(*id, &m, plot),
                measurement: m,
                source: source.to_path_buf(),
            })
        })
        .collect()
}

/// Each labelled head's cloud in a segmented model: head `id` is the Gaussians whose label is
/// `id` (labels as in `gaussians.ply`'s `instance`, 0 = none), its cloud chosen by `cloud`
/// ([`HeadCloud`]: centres, or `params.subsample_max_points` samples drawn from the splats,
/// seeded per head). In id order. [`HeadCloud::Hull`] is refused: it is carved in the
/// dataset's cameras (`pipeline::measure_heads`), which a model alone does not have.
pub fn gaussian_head_clouds(
    g: &Gaussians,
    labels: &[u32],
    cloud: HeadCloud,
    params: &TraitParams,
    seed: u64,
    model: &Path,
) -> Result<Vec<(u32, Vec<[f64; 3]>)>> {
    if cloud == HeadCloud::Hull {
        return Err(PhenotypeError::InvalidParam {
            key: "head_cloud".into(),
            message: "hull is carved in the dataset's cameras; measure it with the dataset".into(),
        });
    }
    if labels.len() != g.len() {
        return Err(PhenotypeError::File {
            path: model.to_path_buf(),
            message: format!(
                "expected one instance label per Gaussian ({}), found {}",
                g.len(),
                labels.len()
            ),
        });
    }
    let mut members: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (i, &l) in labels.iter().enumerate() {
        if l != 0 {
            members.entry(l).or_default().push(i);
        }
    }
    let members: Vec<(u32, Vec<usize>)> = members.into_iter().collect();
    Ok(members
        .par_iter()
        .map(|(id, idx)| {
            let pts = if cloud.uses_splats(idx.len(), params.hdbscan_min_cluster_size) {
                splats::sample_splats(
                    g,
                    idx,
                    params.subsample_max_points,
                    splats::TRUNCATE_SIGMA,
                    head_seed(seed, *id) ^ 0x5EED,
                )
            } else {
                splats::centres(g, idx)
            };
            (*id, pts)
        })
        .collect())
}

/// Measures every labelled head of a segmented model on its [`gaussian_head_clouds`] cloud.
/// Returns the measurements in id order, each with the cloud it was measured on, and `source`
/// set to `model` for every head.
pub fn measure_gaussian_heads(
    g: &Gaussians,
    labels: &[u32],
    cloud: HeadCloud,
    params: &TraitParams,
    plot: Option<&PlotInfo>,
    seed: u64,
    model: &Path,
) -> Result<Vec<(MeasuredHead, Vec<[f64; 3]>)>> {
    params.check()?;
    let clouds = gaussian_head_clouds(g, labels, cloud, params, seed, model)?;
    let measured = measure_clouds(&clouds, params, plot, seed, model)?;
    Ok(measured.into_iter().zip(clouds.into_iter().map(|(_, pts)| pts)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;
    use wheat3dgs_core::store::plot::{Bounds, RowInfo};
    use wheat3dgs_core::store::ply::write_ply_points;

    fn to_f32(p: &[[f64; 3]]) -> Vec<[f32; 3]> {
        p.iter().map(|q| [q[0] as f32, q[1] as f32, q[2] as f32]).collect()
    }

    /// `k` flat Gaussians fitted to patches of `surface` (nearest of `k` seed points): mean,
    /// covariance eigen-axes as rotation, standard deviations as scales — a coarse splat model
    /// of the surface, as a briefly trained low-resolution 3DGS would have.
    fn splat_model_of(surface: &[[f64; 3]], k: usize, g: &mut wheat3dgs_splat::Gaussians) {
        use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
        let seeds: Vec<Vector3<f64>> =
            (0..k).map(|i| Vector3::from(surface[i * surface.len() / k])).collect();
        let mut groups = vec![Vec::new(); k];
        for p in surface {
            let v = Vector3::from(*p);
            let best =
                (0..k).min_by(|&a, &b| (seeds[a] - v).norm().total_cmp(&(seeds[b] - v).norm())).unwrap();
            groups[best].push(v);
        }
        for pts in groups.iter().filter(|p| p.len() >= 4) {
            let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            let cov = pts.iter().map(|p| (p - mean) * (p - mean).transpose()).sum::<Matrix3<f64>>()
                / pts.len() as f64;
            let eig = cov.symmetric_eigen();
            let mut r = eig.eigenvectors;
            if r.determinant() < 0.0 {
                r.set_column(2, &(-r.column(2)));
            }
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            let scales = eig.eigenvalues.map(|e| e.max(1e-8).sqrt().max(2e-4));
            g.push(&wheat3dgs_splat::Gaussian {
                position: [mean.x as f32, mean.y as f32, mean.z as f32],
                log_scale: [scales.x.ln() as f32, scales.y.ln() as f32, scales.z.ln() as f32],
                rotation: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                opacity_logit: 2.0,
                ..wheat3dgs_splat::Gaussian::default()
            });
        }
    }

    #[test]
    fn a_coarse_splat_model_of_a_head_is_measured_on_splat_samples() {
        // A 9 x 1.6 x 1.2 cm head as 40 splats: too few centres for HDBSCAN's 250, so `centres`
        // leaves it degenerate while `auto` samples the splats and gets the dense surface's
        // traits: length within 8 %, width within 15 %, volume within 25 % (measured: -2.4 %,
        // +0.6 %, +11 %; the hull of splat samples is a little larger than the surface's).
        let mut rng = shapes::rng(11);
        let surface = shapes::ellipsoid_surface(&mut rng, 6000, [0.045, 0.008, 0.006], [0.3, 0.4, 0.8]);
        let truth = measure_head(&surface, &TraitParams::reference(), 1).unwrap().traits.unwrap();
        let mut g = wheat3dgs_splat::Gaussians::default();
        splat_model_of(&surface, 40, &mut g);
        let head_n = g.len();
        // A second, unlabelled patch of ground that must not leak into the head.
        let ground = shapes::ellipsoid_surface(&mut rng, 2000, [0.2, 0.2, 0.001], [0.3, 0.4, 0.0]);
        splat_model_of(&ground, 30, &mut g);
        let labels: Vec<u32> = (0..g.len()).map(|i| if i < head_n { 7 } else { 0 }).collect();
        let params = TraitParams::reference();
        let model = Path::new("gaussians.ply");
        let centres =
            measure_gaussian_heads(&g, &labels, HeadCloud::Centres, &params, None, 5, model).unwrap();
        assert_eq!(centres.len(), 1);
        assert_eq!(centres[0].0.record.id, 7);
        assert!(
            centres[0].0.measurement.traits.is_none(),
            "{head_n} centres cannot form a 250-point cluster"
        );
        let auto = measure_gaussian_heads(&g, &labels, HeadCloud::Auto, &params, None, 5, model).unwrap();
        let (m, cloud) = &auto[0];
        assert_eq!(cloud.len(), params.subsample_max_points);
        assert!(cloud.iter().all(|p| p[2] > 0.7), "a sample left the head: ground leaked in");
        let t = m.measurement.traits.as_ref().expect("splat samples give traits");
        let rel = |a: f64, b: f64| (a - b).abs() / b;
        assert!(rel(t.length_m, truth.length_m) < 0.08, "length {} vs {}", t.length_m, truth.length_m);
        assert!(rel(t.width_m, truth.width_m) < 0.15, "width {} vs {}", t.width_m, truth.width_m);
        assert!(rel(t.volume_m3, truth.volume_m3) < 0.25, "volume {} vs {}", t.volume_m3, truth.volume_m3);
        // Deterministic: the same seed gives the same cloud and traits.
        let again = measure_gaussian_heads(&g, &labels, HeadCloud::Auto, &params, None, 5, model).unwrap();
        assert_eq!(again[0].1, *cloud);
        // A label vector of the wrong length is an error naming the model.
        let err =
            measure_gaussian_heads(&g, &labels[1..], HeadCloud::Auto, &params, None, 5, model).unwrap_err();
        assert!(
            err.to_string().contains("gaussians.ply") && err.to_string().contains("one instance label"),
            "{err}"
        );
        // The hull needs cameras a model alone does not have: refused, not silently `auto`.
        let err = measure_gaussian_heads(&g, &labels, HeadCloud::Hull, &params, None, 5, model).unwrap_err();
        assert!(err.to_string().contains("head_cloud") && err.to_string().contains("dataset"), "{err}");
    }

    #[test]
    fn folder_of_ply_and_txt_heads_is_measured_in_id_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = shapes::rng(40);
        // Head 2 in row 1 (x = 0.1), head 10 in row 2 (x = 0.4), head 3: three points only.
        let h2 = shapes::ellipsoid_surface(&mut rng, 3000, [0.04, 0.006, 0.005], [0.1, 0.5, 0.6]);
        let h10 = shapes::ellipsoid_surface(&mut rng, 3000, [0.03, 0.005, 0.004], [0.4, 0.5, 0.6]);
        write_ply_points(dir.path().join("0002.ply"), &to_f32(&h2)).unwrap();
        let mut txt = String::from("//X Y Z R G B\n");
        for p in &h10 {
            txt.push_str(&format!("{} {} {} 153 153 153\n", p[0], p[1], p[2]));
        }
        std::fs::write(dir.path().join("10.txt"), txt).unwrap();
        std::fs::write(dir.path().join("3.txt"), "0 0 0\n1 0 0\n0 1 0\n").unwrap();
        std::fs::write(dir.path().join("notes.md"), "ignored").unwrap();
        let plot = PlotInfo {
            plot_id: "p".into(),
            bounds: Bounds { min: [0.0; 3], max: [0.6, 1.0, 1.0] },
            rows: vec![
                RowInfo { index: 1, genotype: "A".into(), x_range: [0.0, 0.3] },
                RowInfo { index: 2, genotype: "B".into(), x_range: [0.3, 0.6] },
            ],
        };
        let out = measure_folder(dir.path(), &TraitParams::reference(), Some(&plot), 9).unwrap();
        let ids: Vec<u32> = out.iter().map(|h| h.record.id).collect();
        assert_eq!(ids, [2, 3, 10]);
        let r2 = &out[0].record;
        assert_eq!((r2.row, r2.genotype.as_str()), (1, "A"));
        // Length in cm: the ellipsoid's 8 cm axis, shortened by the percentile and SOR tip
        // trimming (see traits::tests) by at most 6 %.
        let l = r2.length_cm.unwrap();
        assert!(l > 7.5 && l < 8.0, "length {l} cm");
        assert!(r2.volume_cm3.unwrap() > 0.98 * 4.0 / 3.0 * std::f64::consts::PI * 4.0 * 0.6 * 0.5);
        assert!(out[1].record.length_cm.is_none());
        assert!(out[1].reason().unwrap().contains("too few points"));
        assert_eq!((out[2].record.row, out[2].record.genotype.as_str()), (2, "B"));
        assert!(out[2].reason().is_none());
        // Same seed, same bytes of heads.csv.
        let again = measure_folder(dir.path(), &TraitParams::reference(), Some(&plot), 9).unwrap();
        assert_eq!(again, out);
    }

    #[test]
    fn bad_folders_and_files_are_errors_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("head7.ply"), "x").unwrap();
        let err = measure_folder(dir.path(), &TraitParams::reference(), None, 0).unwrap_err().to_string();
        assert!(err.contains("head7.ply") && err.contains("integer id"), "{err}");

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("7.txt"), "0 0 0\n").unwrap();
        std::fs::write(dir.path().join("007.xyz"), "0 0 0\n").unwrap();
        let err = head_files(dir.path()).unwrap_err().to_string();
        assert!(err.contains("head id 7 also given by"), "{err}");

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("1.txt"), "0 0 0\n1 nan 0\n0 1 0\n1 1 1\n").unwrap();
        let err = measure_folder(dir.path(), &TraitParams::reference(), None, 0).unwrap_err().to_string();
        assert!(err.contains("1.txt") && err.contains("not finite"), "{err}");

        let err = measure_folder(&dir.path().join("missing"), &TraitParams::reference(), None, 0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing") && err.contains("cannot read folder"), "{err}");
    }

    #[test]
    fn head_seeds_differ_per_head_and_are_stable() {
        assert_ne!(head_seed(0, 1), head_seed(0, 2));
        assert_ne!(head_seed(1, 1), head_seed(0, 1));
        assert_eq!(head_seed(5, 9), head_seed(5, 9));
    }
}
