//! Measuring a folder of per-head clouds (`<id>.ply` or `<id>.txt` / `<id>.xyz`, metres) in
//! parallel into [`HeadRecord`]s, as `wheatd traits HEADS_DIR --out heads.csv` does.
//!
//! Files are read with `store::ply`; other files in the folder are ignored. Heads are measured
//! in parallel with rayon, each with its own seed derived from the run seed and the head id, so
//! the output (ordered by id) is the same whatever the thread count.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::params::TraitParams;
use super::traits::{measure_head, HeadMeasurement};
use super::{PhenotypeError, Result};
use crate::store::heads::HeadRecord;
use crate::store::plot::PlotInfo;
use crate::store::ply::read_ply_points;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phenotype::shapes;
    use crate::store::plot::{Bounds, RowInfo};
    use crate::store::ply::write_ply_points;

    fn to_f32(p: &[[f64; 3]]) -> Vec<[f32; 3]> {
        p.iter().map(|q| [q[0] as f32, q[1] as f32, q[2] as f32]).collect()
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
        let out = measure_folder(dir.path(), &TraitParams::default(), Some(&plot), 9).unwrap();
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
        let again = measure_folder(dir.path(), &TraitParams::default(), Some(&plot), 9).unwrap();
        assert_eq!(again, out);
    }

    #[test]
    fn bad_folders_and_files_are_errors_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("head7.ply"), "x").unwrap();
        let err = measure_folder(dir.path(), &TraitParams::default(), None, 0).unwrap_err().to_string();
        assert!(err.contains("head7.ply") && err.contains("integer id"), "{err}");

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("7.txt"), "0 0 0\n").unwrap();
        std::fs::write(dir.path().join("007.xyz"), "0 0 0\n").unwrap();
        let err = head_files(dir.path()).unwrap_err().to_string();
        assert!(err.contains("head id 7 also given by"), "{err}");

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("1.txt"), "0 0 0\n1 nan 0\n0 1 0\n1 1 1\n").unwrap();
        let err = measure_folder(dir.path(), &TraitParams::default(), None, 0).unwrap_err().to_string();
        assert!(err.contains("1.txt") && err.contains("not finite"), "{err}");

        let err = measure_folder(&dir.path().join("missing"), &TraitParams::default(), None, 0)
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
