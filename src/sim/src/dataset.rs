//! Writing a complete synthetic dataset (DESIGN.md §4) with ground truth: images, cameras with
//! sparse points, plot, ground-truth masks, heads, head surface samples, spines, and a summary.
//!
//! Extra simulator files beyond the contract: `gt/spines.json` (per head: id and spine polyline,
//! metres) and `gt/sim.json` ([`SimInfo`]: preset, seed, genotype trait distributions, counts).
//! Everything written is a function of `(preset, seed)` only: timings are returned, not written.
//!
//! `sparse/0/points3D.txt` holds what SfM would give: for every view, a seeded sample of pixels
//! back-projected through the depth buffer onto the visible surfaces (heads, leaves, stems,
//! soil), coloured with the rendered pixel; their reprojection error is 0 by construction.

use std::path::Path;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::render::{render_masks, Render, Renderer};
use super::scene::{stream, Scene, VisibilityTally};
use super::{rig, Preset, SimError};
use wheat3dgs_core::geometry::colmap::Point3D;
use wheat3dgs_core::geometry::View;
use wheat3dgs_core::store::dataset::DatasetWriter;

pub use wheat3dgs_core::store::sim_info::{GenotypeInfo, SimInfo, ViewInfo};

/// Wall-clock timings of [`write_dataset`], seconds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimTimings {
    pub generate_s: f64,
    pub shadow_map_s: f64,
    /// Render time of every view (rasterize, shade, sensor, visibility), in view order.
    pub render_s: Vec<f64>,
    pub total_s: f64,
}

impl SimTimings {
    /// Mean render time per view.
    pub fn mean_render_s(&self) -> f64 {
        self.render_s.iter().sum::<f64>() / self.render_s.len().max(1) as f64
    }
}

/// What [`write_dataset`] produced.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimSummary {
    pub info: SimInfo,
    pub timings: SimTimings,
}

#[derive(Serialize)]
struct SpineRecord<'a> {
    id: u32,
    row: u32,
    genotype: &'a str,
    /// Base to tip, metres.
    points: Vec<[f64; 3]>,
}

/// Appends `n` seeded samples of the visible surfaces of `render` to `out` as sparse points.
fn sample_points(render: &Render, view: &View, n: usize, seed: u64, out: &mut Vec<Point3D>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (render.width, render.height);
    if w == 0 || h == 0 {
        return;
    }
    for _ in 0..n {
        let (x, y) = (rng.gen_range(0..w), rng.gen_range(0..h));
        if let Some(p) = render.back_project(view, x, y) {
            let c = render.rgb.get_pixel(x, y).0;
            out.push(Point3D { id: out.len() as u64 + 1, xyz: [p.x, p.y, p.z], rgb: c, error: 0.0 });
        }
    }
}

/// Generates the plot of `(preset, seed)`, renders all 36 views one at a time (memory stays at
/// one view's buffers) and writes the complete dataset into `out_dir`.
pub fn write_dataset(preset: Preset, seed: u64, out_dir: impl AsRef<Path>) -> Result<SimSummary, SimError> {
    let start = Instant::now();
    let scene = Scene::generate(preset, seed);
    write_scene(&scene, start, out_dir.as_ref())
}

/// [`write_dataset`] for the plot on `night` of the season ([`Scene::generate_night`]): only the
/// heads emerged by then are in the images, masks and truth (their ids have gaps), and
/// `gt/sim.json` also holds the night and every genotype's growth parameters.
pub fn write_dataset_night(
    preset: Preset,
    seed: u64,
    night: u32,
    out_dir: impl AsRef<Path>,
) -> Result<SimSummary, SimError> {
    let start = Instant::now();
    let scene = Scene::generate_night(preset, seed, night);
    write_scene(&scene, start, out_dir.as_ref())
}

/// Renders and writes `scene` (generated since `start`).
fn write_scene(scene: &Scene, start: Instant, out_dir: &Path) -> Result<SimSummary, SimError> {
    let (preset, seed) = (scene.preset, scene.seed);
    let generate_s = start.elapsed().as_secs_f64();
    let writer = DatasetWriter::create(out_dir)?;
    let views = rig::views(preset, &scene.plot);
    let t = Instant::now();
    let renderer = Renderer::new(scene);
    let shadow_map_s = t.elapsed().as_secs_f64();

    let mut tally = VisibilityTally::default();
    let mut points = Vec::new();
    let mut view_info = Vec::with_capacity(views.len());
    let mut render_s = Vec::with_capacity(views.len());
    for (i, view) in views.iter().enumerate() {
        let t = Instant::now();
        let r = renderer.render(view, seed);
        render_s.push(t.elapsed().as_secs_f64());
        writer.write_image(&view.name, &r.rgb)?;
        let masks = render_masks(&r);
        writer.write_gt_masks(&masks)?;
        tally.add(&r);
        sample_points(&r, view, scene.params.points3d_per_view, stream(seed, 7000 + i as u64), &mut points);
        let vis: Vec<f64> = masks.instances.iter().filter_map(|m| m.visibility).collect();
        view_info.push(ViewInfo {
            view: view.name.clone(),
            held_out: view.on_held_out_camera(),
            instances: masks.instances.len(),
            mean_visibility: if vis.is_empty() { 0.0 } else { vis.iter().sum::<f64>() / vis.len() as f64 },
        });
    }
    writer.write_cameras(&views, &points)?;
    writer.write_plot(&scene.plot)?;
    let records = scene.head_records(&tally);
    writer.write_gt_heads(&records)?;
    for h in &scene.heads {
        writer.write_gt_head_samples(h.id, &h.surface_samples(scene.params.samples_per_head, seed))?;
    }
    let spines: Vec<SpineRecord> = scene
        .heads
        .iter()
        .map(|h| SpineRecord {
            id: h.id,
            row: h.row,
            genotype: &h.genotype,
            points: h.spine.points.iter().map(|p| [p.x, p.y, p.z]).collect(),
        })
        .collect();
    writer.write_json("gt/spines.json", &spines)?;
    let info = SimInfo {
        preset: preset.to_string(),
        seed,
        plot_id: scene.plot.plot_id.clone(),
        width: scene.params.width,
        height: scene.params.height,
        n_heads: scene.heads.len(),
        n_views: views.len(),
        heads_seen: records.iter().filter(|r| r.n_views > 0).count(),
        visible_instances: view_info.iter().map(|v| v.instances).sum(),
        n_points3d: points.len(),
        night: scene.night,
        genotypes: scene
            .genotypes
            .iter()
            .zip(&scene.plot.rows)
            .map(|(g, r)| GenotypeInfo {
                row: r.index,
                genotype: g.name.clone(),
                length_cm_mean: g.length_cm.0,
                length_cm_sd: g.length_cm.1,
                width_cm_mean: g.width_cm.0,
                width_cm_sd: g.width_cm.1,
                awned: g.awn_length_cm.is_some(),
                heading_night: scene.night.map(|_| g.growth.heading_night),
                growth_tau_nights: scene.night.map(|_| g.growth.tau_nights),
            })
            .collect(),
        views: view_info,
    };
    writer.write_json("gt/sim.json", &info)?;
    let timings = SimTimings { generate_s, shadow_map_s, render_s, total_s: start.elapsed().as_secs_f64() };
    Ok(SimSummary { info, timings })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::heads::HEADS_CSV_HEADER;
    use wheat3dgs_core::store::masks::ViewMasks;

    fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                    out.push((rel, std::fs::read(&p).unwrap()));
                }
            }
        }
        out.sort();
        out
    }

    #[test]
    fn tiny_dataset_is_complete_and_byte_identical_per_seed() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let sa = write_dataset(Preset::Tiny, 2, a.path()).unwrap();
        let sb = write_dataset(Preset::Tiny, 2, b.path()).unwrap();
        assert_eq!(sa.info, sb.info);
        let fa = files(a.path());
        assert_eq!(fa, files(b.path()), "same (preset, seed) must give the same bytes");

        let names: Vec<&str> = fa.iter().map(|(n, _)| n.as_str()).collect();
        for want in [
            "images/p1_c01.png",
            "images/p3_c12.png",
            "sparse/0/cameras.txt",
            "sparse/0/images.txt",
            "sparse/0/points3D.txt",
            "transforms.json",
            "plot.json",
            "gt/heads.csv",
            "gt/heads/1.ply",
            "gt/masks/p2_c11.json",
            "gt/spines.json",
            "gt/sim.json",
        ] {
            assert!(names.contains(&want), "missing {want}");
        }
        assert_eq!(names.iter().filter(|n| n.starts_with("images/")).count(), 36);
        assert_eq!(names.iter().filter(|n| n.starts_with("gt/heads/")).count(), sa.info.n_heads);
        assert_eq!(sa.timings.render_s.len(), 36);
        assert!(sa.info.n_points3d > 1000);

        let csv = std::fs::read_to_string(a.path().join("gt/heads.csv")).unwrap();
        assert_eq!(csv.lines().next(), Some(HEADS_CSV_HEADER));
        assert_eq!(csv.lines().count(), sa.info.n_heads + 1);

        let masks = ViewMasks::read(a.path().join("gt/masks/p2_c01.json")).unwrap();
        assert_eq!((masks.width, masks.height), (160, 121));
        assert!(!masks.instances.is_empty());
        assert!(masks.instances.iter().all(|i| matches!(i.visibility, Some(v) if v > 0.0 && v <= 1.0)));
        assert!(sa.info.heads_seen * 10 >= sa.info.n_heads * 9);
    }

    #[test]
    fn a_nights_dataset_records_the_night_and_the_growth() {
        let (seed, night) = (2, 3);
        let dir = tempfile::tempdir().unwrap();
        let s = write_dataset_night(Preset::Tiny, seed, night, dir.path()).unwrap();
        let scene = Scene::generate_night(Preset::Tiny, seed, night);
        let mature = Scene::generate(Preset::Tiny, seed);
        assert!(!scene.heads.is_empty() && scene.heads.len() < mature.heads.len());
        assert_eq!(s.info.n_heads, scene.heads.len());
        assert_eq!(s.info.night, Some(night));
        let text = std::fs::read_to_string(dir.path().join("gt/sim.json")).unwrap();
        let read: SimInfo = serde_json::from_str(&text).unwrap();
        assert_eq!(read.night, Some(night));
        for (gi, g) in read.genotypes.iter().zip(&scene.genotypes) {
            let h = gi.heading_night.expect("heading night written for a night's plot");
            assert!((h - g.growth.heading_night).abs() < 1e-12);
            assert!((gi.growth_tau_nights.unwrap() - g.growth.tau_nights).abs() < 1e-12);
        }
        // gt/heads.csv and gt/heads/<id>.ply hold exactly the emerged heads, with their ids.
        let csv = std::fs::read_to_string(dir.path().join("gt/heads.csv")).unwrap();
        let ids: Vec<u32> =
            csv.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect();
        assert_eq!(ids, scene.heads.iter().map(|h| h.id).collect::<Vec<_>>());
        for id in &ids {
            assert!(dir.path().join(format!("gt/heads/{id}.ply")).exists());
        }
        assert!(
            s.info.heads_seen * 10 >= s.info.n_heads * 8,
            "{} of {} seen",
            s.info.heads_seen,
            s.info.n_heads
        );

        // The mature plot's gt/sim.json carries none of the new fields (bytes as before).
        let m = tempfile::tempdir().unwrap();
        write_dataset(Preset::Tiny, seed, m.path()).unwrap();
        let text = std::fs::read_to_string(m.path().join("gt/sim.json")).unwrap();
        assert!(!text.contains("night") && !text.contains("growth_tau"), "{text}");
        assert_eq!(serde_json::from_str::<SimInfo>(&text).unwrap().night, None);
    }
}
