//! Integration tests of the 3D segmentation stage (`wheat3dgs::segment3d`): closed-form lifting
//! and association on a synthetic scene of separated Gaussian blobs whose label images come from
//! the CPU reference renderer, and end to end on the simulator's `tiny` and `small` presets with
//! a stand-in model built from the simulator's ground-truth surfaces (see [`standin_model`]),
//! once with the ground-truth masks and once with the classical detector's masks, through the
//! library and through `wheatd segment` / `wheatd eval masks`.

#[path = "standin/mod.rs"]
mod standin;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use nalgebra::Vector3;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use standin::{nearest_gt_head, standin_model};
use wheat3dgs::geometry::{Intrinsics, Pose};
use wheat3dgs::segment3d::kernels::NO_LABEL;
use wheat3dgs::segment3d::masks::label_layers;
use wheat3dgs::segment3d::{
    accumulate_labels, eval, evaluate_result_dir, lift_instances, segment, segment_views, EvalParams,
    EvalReport, InputView, MaskBits, MaskSource, MatchCriterion, SegmentParams, TileRect, ViewBuffers,
    ViewContribs,
};
use wheat3dgs::sim::Preset;
use wheat3dgs::splat::model::{inverse_sigmoid, Gaussian, Gaussians};
use wheat3dgs::splat::ply::load_ply;
use wheat3dgs::splat::render::{render, RenderOptions};
use wheat3dgs::splat::sh::rgb_to_sh_dc;
use wheat3dgs::splat::train::{self, BackendKind, TrainConfig};
use wheat3dgs::splat::SplatCamera;
use wheat3dgs::store::dataset::Dataset;
use wheat3dgs::store::masks::ViewMasks;

/// Blobs of Gaussians on a grid above a ground layer, and cameras looking down at them.
struct BlobScene {
    g: Gaussians,
    /// Blob of each Gaussian, 1-based; 0 = ground.
    blob: Vec<u32>,
    k: u32,
    cams: Vec<SplatCamera>,
}

const PER_BLOB: usize = 40;

fn blob_scene(grid: u32, n_cams: usize, seed: u64) -> BlobScene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    let mut blob = Vec::new();
    let spacing = 0.22f32;
    let off = (grid as f32 - 1.0) * 0.5 * spacing;
    let push = |g: &mut Gaussians, p: [f32; 3], s: f32, op: f32, rgb: [f32; 3]| {
        let mut one = Gaussian {
            position: p,
            log_scale: [s.ln(); 3],
            opacity_logit: inverse_sigmoid(op),
            ..Default::default()
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(rgb[c]);
        }
        g.push(&one);
    };
    let mut k = 0;
    for gy in 0..grid {
        for gx in 0..grid {
            k += 1;
            let c =
                [gx as f32 * spacing - off, gy as f32 * spacing - off, 0.4 + 0.05 * ((gx + gy) % 2) as f32];
            for _ in 0..PER_BLOB {
                // Uniform in a ball of radius 3 cm.
                let d = loop {
                    let d: [f32; 3] =
                        [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)];
                    if d.iter().map(|v| v * v).sum::<f32>() <= 1.0 {
                        break d;
                    }
                };
                let p = [c[0] + 0.03 * d[0], c[1] + 0.03 * d[1], c[2] + 0.03 * d[2]];
                push(&mut g, p, 0.012, 0.7, [0.8, 0.7, 0.2]);
                blob.push(k);
            }
        }
    }
    // Ground: a sparse layer of flat Gaussians at z = 0.
    for _ in 0..300 {
        let p = [rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5), rng.gen_range(-0.01..0.01)];
        push(&mut g, p, 0.02, 0.5, [0.3, 0.25, 0.2]);
    }
    blob.resize(g.len(), 0);
    let intr = Intrinsics::from_hfov(160, 120, 55.0);
    let cams = (0..n_cams)
        .map(|i| {
            let a = i as f64 / n_cams as f64 * std::f64::consts::TAU + 0.3;
            let r = 0.45 + 0.1 * (i % 2) as f64;
            let eye = Vector3::new(r * a.cos(), r * a.sin(), 1.3);
            let pose = Pose::look_at(eye, Vector3::new(0.0, 0.0, 0.4), Vector3::z());
            SplatCamera::new(&intr, &pose).unwrap()
        })
        .collect();
    BlobScene { g, blob, k, cams }
}

fn opts() -> RenderOptions {
    RenderOptions { sh_degree: 0, ..Default::default() }
}

/// Label image of a view rendered by the CPU reference: blob `b` wherever blob `b` alone,
/// rendered white on black with every other Gaussian black, exceeds 0.5.
fn reference_labels(s: &BlobScene, cam: &SplatCamera) -> Vec<u32> {
    let n = (cam.width * cam.height) as usize;
    let mut labels = vec![0u32; n];
    for b in 1..=s.k {
        let mut g = s.g.clone();
        for i in 0..g.len() {
            let c = if s.blob[i] == b { 1.0 } else { 0.0 };
            for ch in 0..3 {
                g.sh[48 * i + ch] = rgb_to_sh_dc(c);
            }
        }
        let r = render(&g, cam, &opts()).unwrap();
        for p in 0..n {
            if r.image()[3 * p] > 0.5 {
                labels[p] = b;
            }
        }
    }
    labels
}

#[test]
fn lifting_recovers_every_blob_exactly() {
    let s = blob_scene(3, 6, 1);
    let o = opts();
    let sums: Vec<_> = s
        .cams
        .iter()
        .map(|cam| {
            let labels = reference_labels(&s, cam);
            let vb = ViewBuffers::new(&s.g, cam, &o).unwrap();
            accumulate_labels(&vb, &labels, &o, None)
        })
        .collect();
    let got = lift_instances(&sums, s.g.len(), 0.0);
    let wrong: Vec<(usize, u32, u32)> =
        (0..s.g.len()).filter(|&i| got[i] != s.blob[i]).map(|i| (i, s.blob[i], got[i])).collect();
    assert!(
        wrong.is_empty(),
        "{} of {} Gaussians mislabelled (index, want, got): {:?}",
        wrong.len(),
        s.g.len(),
        &wrong[..wrong.len().min(10)]
    );
}

/// Masks files of the scene's views: instance ids shuffled per view, so association cannot
/// read the correspondence from them.
fn blob_views(s: &BlobScene, held_out: &[usize], seed: u64) -> (Vec<InputView>, Vec<ViewMasks>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut views = Vec::new();
    let mut gt_held = Vec::new();
    for (i, cam) in s.cams.iter().enumerate() {
        let labels = reference_labels(s, cam);
        let name = format!("v{i:02}");
        if held_out.contains(&i) {
            gt_held.push(ViewMasks::from_labels(name.clone(), cam.width, cam.height, &labels));
            views.push(InputView { name, camera: *cam, masks: None, held_out: true });
            continue;
        }
        let mut perm: Vec<u32> = (1..=s.k).map(|b| 100 + b).collect();
        perm.shuffle(&mut rng);
        let relabel: Vec<u32> =
            labels.iter().map(|&l| if l == 0 { 0 } else { perm[l as usize - 1] }).collect();
        let masks = ViewMasks::from_labels(name.clone(), cam.width, cam.height, &relabel);
        views.push(InputView { name, camera: *cam, masks: Some(masks), held_out: false });
    }
    (views, gt_held)
}

/// Checks heads against blobs: a bijection in which every head holds Gaussians of one blob only
/// and at least `min_cover` of that blob's Gaussians. Returns head -> blob.
fn check_bijection(s: &BlobScene, labels: &[u32], n_heads: usize, min_cover: f64) -> BTreeMap<u32, u32> {
    let mut counts: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    for (i, &l) in labels.iter().enumerate() {
        if l != 0 {
            *counts.entry((l, s.blob[i])).or_default() += 1;
        }
    }
    assert_eq!(n_heads, s.k as usize, "one head per blob; (head, blob) counts: {counts:?}");
    let mut map = BTreeMap::new();
    for &(h, b) in counts.keys() {
        assert!(b != 0, "head {h} holds ground Gaussians: {counts:?}");
        if let Some(&other) = map.get(&h) {
            assert_eq!(other, b, "head {h} mixes blobs {other} and {b} (merge): {counts:?}");
        }
        map.insert(h, b);
    }
    let mut blobs: Vec<u32> = map.values().copied().collect();
    blobs.sort_unstable();
    blobs.dedup();
    assert_eq!(blobs.len(), s.k as usize, "every blob exactly one head (no split): {counts:?}");
    for (&h, &b) in &map {
        let c = counts[&(h, b)] as f64 / PER_BLOB as f64;
        assert!(c >= min_cover, "head {h} holds {c:.2} of blob {b}, expected >= {min_cover}");
    }
    map
}

#[test]
fn association_finds_every_blob_once_and_is_seeded() {
    let s = blob_scene(3, 8, 2);
    let (views, gt_held) = blob_views(&s, &[3, 7], 5);
    let params = SegmentParams::default();
    let a = segment_views(&views, &s.g, &params).unwrap();
    // Tolerance: a Gaussian no training view sees (inside a blob, behind others) may stay 0.
    check_bijection(&s, &a.labels, a.heads.len(), 0.9);
    for h in &a.heads {
        assert!(h.n_views >= 2, "head {} matched {} views", h.id, h.n_views);
    }
    assert_eq!(a.stats.merged, 0);
    // The rendered held-out masks reproduce the reference label images.
    let pred: Vec<(String, u32, Vec<u32>)> = a
        .held_out
        .iter()
        .map(|m| {
            let mut img = vec![0u32; (m.width * m.height) as usize];
            for inst in &m.instances {
                let bits = inst.segmentation.decode().unwrap();
                for (p, b) in bits.iter().enumerate() {
                    if *b {
                        img[p] = inst.id;
                    }
                }
            }
            (m.view.clone(), m.width, img)
        })
        .collect();
    let r = eval::evaluate_label_images(&pred, &gt_held, &eval::EvalParams::default()).unwrap();
    assert!(r.pixel.f1 > 0.95, "held-out pixel F1 {:.3}", r.pixel.f1);
    assert_eq!(r.instances.recall, 1.0, "{:?}", r.instances);
    assert_eq!((r.instances.merged, r.instances.split), (0, 0));

    // Seeded: the same seed gives the same labels; another seed the same partition.
    let b = segment_views(&views, &s.g, &params).unwrap();
    assert_eq!(a.labels, b.labels);
    assert_eq!(a.heads, b.heads);
    let other = SegmentParams {
        associate: wheat3dgs::segment3d::AssociateParams { seed: 99, ..params.associate },
        ..params
    };
    let c = segment_views(&views, &s.g, &other).unwrap();
    let ma = check_bijection(&s, &a.labels, a.heads.len(), 0.9);
    let mc = check_bijection(&s, &c.labels, c.heads.len(), 0.9);
    assert_ne!(
        a.heads.iter().map(|h| h.seed.clone()).collect::<Vec<_>>(),
        c.heads.iter().map(|h| h.seed.clone()).collect::<Vec<_>>(),
        "another seed visits masks in another order"
    );
    let blob_of = |labels: &[u32], m: &BTreeMap<u32, u32>| -> Vec<u32> {
        labels.iter().map(|l| m.get(l).copied().unwrap_or(0)).collect()
    };
    let (pa, pc) = (blob_of(&a.labels, &ma), blob_of(&c.labels, &mc));
    let differ = pa.iter().zip(&pc).filter(|(x, y)| x != y).count();
    assert!(differ <= s.g.len() / 100, "{differ} Gaussians change blob with the seed");
}

#[test]
fn association_with_the_paper_precision_criterion() {
    let s = blob_scene(3, 8, 3);
    let (views, _) = blob_views(&s, &[], 6);
    let mut params = SegmentParams::default();
    params.associate.criterion = MatchCriterion::PAPER;
    let a = segment_views(&views, &s.g, &params).unwrap();
    check_bijection(&s, &a.labels, a.heads.len(), 0.9);
    assert!(a.held_out.is_empty());
}

/// Simulates `preset` (seed `seed`) into `dir/dataset` and trains `steps` steps with the CPU
/// trainer into `dir/model`, reusing both when they are already there.
fn trained_model(preset: Preset, seed: u64, steps: u64, dir: &Path) -> (Dataset, Gaussians, f64) {
    let data = dir.join("dataset");
    if !data.join("sparse/0").is_dir() {
        wheat3dgs::sim::write_dataset(preset, seed, &data).unwrap();
    }
    let model = dir.join("model");
    let t = Instant::now();
    if !model.join("gaussians.ply").is_file() {
        let cfg = TrainConfig { seed, ..TrainConfig::for_steps(steps) };
        let m = train::train(&data, &model, &cfg, BackendKind::Cpu, |_| {}).unwrap();
        eprintln!(
            "trained {preset} {steps} steps: {} Gaussians, held-out PSNR {:?} dB, {:.1} s",
            m.gaussians, m.psnr, m.time_s.total_s
        );
    }
    let train_s = t.elapsed().as_secs_f64();
    let g = load_ply(model.join("gaussians.ply")).unwrap().gaussians;
    (Dataset::open(&data).unwrap(), g, train_s)
}

/// The dataset of `preset` (seed 1), generated once per test binary.
fn sim_dataset(preset: Preset) -> &'static Path {
    static TINY: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    static SMALL: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let cell = match preset {
        Preset::Tiny => &TINY,
        Preset::Small => &SMALL,
        p => panic!("no cached dataset for {p}"),
    };
    let (_, p) = cell.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(preset.name());
        wheat3dgs::sim::write_dataset(preset, 1, &p).unwrap();
        (dir, p)
    });
    p
}

/// 3D check of a segmentation against the simulator: ground-truth heads the model represents
/// (at least 5 Gaussians near the head's surface), those found (some head's Gaussians near a
/// ground-truth head are mostly near this one), and predicted heads whose Gaussians near any
/// head are mostly near one head (pure). Returns (represented, found, pure, predicted).
fn heads_in_3d(ds: &Dataset, g: &Gaussians, labels: &[u32]) -> (usize, usize, usize, usize) {
    let near = nearest_gt_head(ds, g);
    let mut per_gt: BTreeMap<u32, usize> = BTreeMap::new();
    let mut per_pred: BTreeMap<u32, BTreeMap<u32, usize>> = BTreeMap::new();
    for (i, &h) in near.iter().enumerate() {
        if h != 0 {
            *per_gt.entry(h).or_default() += 1;
        }
        if labels[i] != 0 {
            *per_pred.entry(labels[i]).or_default().entry(h).or_default() += 1;
        }
    }
    let represented: Vec<u32> = per_gt.iter().filter(|(_, &c)| c >= 5).map(|(&h, _)| h).collect();
    let mut found = std::collections::BTreeSet::new();
    let mut pure = 0;
    for counts in per_pred.values() {
        let on_heads: usize = counts.iter().filter(|(&h, _)| h != 0).map(|(_, &c)| c).sum();
        if let Some((&h, &c)) = counts.iter().filter(|(&h, _)| h != 0).max_by_key(|(_, &c)| c) {
            if 2 * c > on_heads {
                pure += 1;
                found.insert(h);
            }
        }
    }
    let found = represented.iter().filter(|h| found.contains(h)).count();
    (represented.len(), found, pure, per_pred.len())
}

fn print_report(r: &EvalReport) {
    eprintln!("pixel {}", serde_json::to_string(&r.pixel).unwrap());
    eprintln!("instances {}", serde_json::to_string(&r.instances).unwrap());
    eprintln!("heads {}", serde_json::to_string(&r.heads).unwrap());
}

/// Segments `ds` with `masks` as input, writes the result folder into `out`, evaluates it on the
/// held-out views and prints everything (the figures of the report come from these lines).
fn segment_and_score(
    ds: &Dataset,
    g: &Gaussians,
    masks: MaskSource,
    out: &Path,
) -> (wheat3dgs::segment3d::Segmentation, EvalReport, (usize, usize, usize, usize)) {
    let params = SegmentParams { masks, ..Default::default() };
    let seg = segment(ds, g, &params).unwrap();
    seg.write_outputs(out, g).unwrap();
    let r = evaluate_result_dir(&ds.root, out, &EvalParams::default()).unwrap();
    let in3d = heads_in_3d(ds, g, &seg.labels);
    eprintln!(
        "{} ({:?} masks): {} heads; stats {:?}\ntimings {:?}\n3D: {} of {} represented heads found; {} of {} predicted heads pure",
        ds.root.display(),
        masks,
        seg.heads.len(),
        seg.stats,
        seg.timings,
        in3d.1,
        in3d.0,
        in3d.2,
        in3d.3
    );
    print_report(&r);
    (seg, r, in3d)
}

/// End to end on `tiny` (160 px images: a head is 2-4 px wide) with the stand-in model and the
/// ground-truth masks; also checks the result folder and that the same seed writes the same
/// bytes. At this resolution a stand-in Gaussian spreads over more pixels outside a head's
/// mask than inside it, so about half the seeds lift nothing (FlashSplat's vote is per view),
/// and masks of a few pixels rarely reach IoU 0.5.
///
/// Measured (association seed 0): 42 heads for 36; heads found 30 of 36, 32 of 39 rendered heads
/// matched; held-out pixel F1 0.64, instance precision and recall 0.47; all 42 heads pure in 3D.
/// Asserted: head recall and precision >= 0.7, pixel F1 >= 0.55, >= 90 % of the heads pure.
#[test]
fn end_to_end_on_tiny_with_ground_truth_masks() {
    let ds = Dataset::open(sim_dataset(Preset::Tiny)).unwrap();
    let g = standin_model(&ds, 8);
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("result");
    let (seg, r, (_, _, pure, predicted)) = segment_and_score(&ds, &g, MaskSource::GroundTruth, &out);
    assert!(r.heads.recall >= 0.7 && r.heads.precision >= 0.7, "{:?}", r.heads);
    assert!(r.pixel.f1 >= 0.55, "{:?}", r.pixel);
    assert!(pure as f64 >= 0.9 * predicted as f64, "{pure} of {predicted} predicted heads pure");
    // The result folder: labelled model, one point cloud per head, held-out masks, table.
    let ply = load_ply(out.join("gaussians.ply")).unwrap();
    assert_eq!(ply.instances.unwrap().labels, seg.labels);
    assert_eq!(std::fs::read_dir(out.join("heads")).unwrap().count(), seg.heads.len());
    let h = &seg.heads[0];
    let pts =
        wheat3dgs::store::ply::read_ply_points(out.join("heads").join(format!("{}.ply", h.id))).unwrap();
    assert_eq!(pts.len(), h.n_gaussians);
    assert_eq!(pts, seg.head_points(&g, h.id));
    let held_out: Vec<String> = ds.held_out_views().map(|v| v.name.clone()).collect();
    assert_eq!(held_out.len(), 6);
    for v in &held_out {
        assert!(out.join("instance_masks").join(format!("{v}.json")).is_file(), "{v}");
    }
    let csv = std::fs::read_to_string(out.join("segmentation.csv")).unwrap();
    assert_eq!(csv.lines().count(), seg.heads.len() + 1);
    assert!(csv.starts_with("id,n_gaussians,n_views,"));
    let ids: Vec<u32> = seg.heads.iter().map(|h| h.id).collect();
    assert_eq!(ids, (1..=seg.heads.len() as u32).collect::<Vec<_>>(), "unique ids 1..=H");
    // Seeded: a second run writes the same bytes.
    let again =
        segment(&ds, &g, &SegmentParams { masks: MaskSource::GroundTruth, ..Default::default() }).unwrap();
    let out2 = tmp.path().join("again");
    again.write_outputs(&out2, &g).unwrap();
    for f in ["gaussians.ply", "segmentation.csv", "instance_masks/p2_c12.json"] {
        assert_eq!(std::fs::read(out.join(f)).unwrap(), std::fs::read(out2.join(f)).unwrap(), "{f}");
    }
}

/// End to end on `small` (480 px) with the stand-in model and the ground-truth masks of the
/// training views: this isolates the 3D stage from the quality of training.
///
/// Measured (association seed 0): 120 heads for 120, all found and all matched; held-out
/// instance precision and recall 0.98; pixel IoU 0.79, precision 0.85, recall 0.93, F1 0.89; no
/// split or merged head. Asserted: instance precision and recall >= 0.95, pixel F1 >= 0.8, head
/// recall >= 0.98, at most 3 split and 2 merged heads.
#[test]
fn end_to_end_on_small_with_ground_truth_masks() {
    let ds = Dataset::open(sim_dataset(Preset::Small)).unwrap();
    let g = standin_model(&ds, 8);
    let tmp = tempfile::tempdir().unwrap();
    let (seg, r, _) = segment_and_score(&ds, &g, MaskSource::GroundTruth, &tmp.path().join("result"));
    assert!(r.instances.precision >= 0.95 && r.instances.recall >= 0.95, "{:?}", r.instances);
    assert!(r.pixel.f1 >= 0.8, "{:?}", r.pixel);
    assert!(r.heads.recall >= 0.98, "{:?}", r.heads);
    assert!(r.heads.split <= 3 && r.heads.merged <= 2, "{:?}", r.heads);
    hull_heads_are_resolved_and_true_to_size(&ds, &g, &seg.labels);
}

/// The `hull` head cloud (the pipeline's default) on `small`'s lifted stand-in heads: at 480
/// px a head is 3-5 px across, enough for its hull to be resolved (guards `hull::MIN_WIDTH_PX`
/// against falling back where the hull measures), and the extent method on the hulls reads
/// them near size. The stand-in's 8 slices per head are coarse Gaussians that spill past the
/// head's outline, so its hulls read wide; a trained model's are the README's budget table.
///
/// Measured (seed 1): 120 of 120 heads on hulls, all matched; median bias / MAPE length
/// -7.9 / 11.7 %, width +15.8 / 19.8 %, volume +15.5 / 26.4 %. Asserted: >= 90 % of the heads
/// on a hull; |median bias| of length, width and volume below 15, 25 and 30 % (a collapsed
/// hull, as on `tiny` without the resolution guard, reads width -58 %, volume -98 %).
fn hull_heads_are_resolved_and_true_to_size(ds: &Dataset, g: &Gaussians, labels: &[u32]) {
    use wheat3dgs::phenotype::agreement::MatchBy;
    use wheat3dgs::phenotype::{Trait, TraitMethod, TraitParams};
    let t = Instant::now();
    let params = TraitParams::default();
    let model = Path::new("standin.ply");
    let clouds = wheat3dgs::pipeline::head_clouds(
        g,
        labels,
        model,
        wheat3dgs::phenotype::HeadCloud::Hull,
        Some(ds),
        &params,
        0,
    )
    .unwrap();
    let (hulls, fallback) = (clouds.hulls.len(), clouds.gaussians.len());
    let est: Vec<_> =
        clouds.measure(&params, ds.plot.as_ref(), 0, None).unwrap().into_iter().map(|m| m.record).collect();
    let gt = wheat3dgs::store::heads::read_heads_csv(ds.root.join("gt/heads.csv")).unwrap();
    let s =
        wheat3dgs::pipeline::budget::score("b", TraitMethod::Extent, &gt, &est, MatchBy::Centre, None, 0.0)
            .unwrap();
    let bias = |t: Trait| s.traits.iter().find(|x| x.trait_ == t).and_then(|x| x.median_bias_pct).unwrap();
    let mape = |t: Trait| s.traits.iter().find(|x| x.trait_ == t).and_then(|x| x.mape).unwrap();
    eprintln!(
        "hull: {hulls} heads on hulls, {fallback} on Gaussians, in {:.1} s; matched {}; bias/MAPE L {:.1}/{:.1} W {:.1}/{:.1} V {:.1}/{:.1}",
        t.elapsed().as_secs_f64(),
        s.matched,
        bias(Trait::Length),
        mape(Trait::Length),
        bias(Trait::Width),
        mape(Trait::Width),
        bias(Trait::Volume),
        mape(Trait::Volume)
    );
    assert!(hulls as f64 >= 0.9 * (hulls + fallback) as f64, "{hulls} hulls, {fallback} fallbacks");
    assert!(bias(Trait::Length).abs() < 15.0, "{s:?}");
    assert!(bias(Trait::Width).abs() < 25.0, "{s:?}");
    assert!(bias(Trait::Volume).abs() < 30.0, "{s:?}");
}

/// End to end on `small` with the stand-in model and the masks of the classical detector
/// (`wheatd detect`'s default, [`wheat3dgs::perceive::detect_dataset`]) as input, scored against
/// the ground truth of the held-out views. The classical detector finds about 60 % of the visible
/// heads per view on `small` (measured: 2 779 instances in 36 views, 2 248 of them matching one of
/// 3 819 visible ground-truth masks: recall 0.59, precision 0.81); across 30 views most heads are
/// found in enough of them for the 3D stage.
///
/// Measured (association seed 0): 111 heads, all pure in 3D; held-out pixel precision 0.86,
/// recall 0.71, F1 0.78; instance precision 0.83, recall 0.75; heads precision 0.91, recall
/// 0.84 (101 of 120), 5 merged (the colour-threshold detector before: 51 heads, pixel F1 0.58,
/// heads recall 0.42). Asserted: pixel precision >= 0.8 and F1 >= 0.7, head precision >= 0.85
/// and recall >= 0.75, >= 85 % of the heads pure.
#[test]
fn end_to_end_on_small_with_detected_masks() {
    let root = sim_dataset(Preset::Small);
    let cfg = wheat3dgs::perceive::PerceiveConfig { overlay: false, ..Default::default() };
    let det = wheat3dgs::perceive::detect_dataset(root, &cfg).unwrap();
    let n: usize = det.views.iter().map(|v| v.n_instances).sum();
    eprintln!("classical detector: {n} instances in {} views; score {:?}", det.views.len(), det.score);
    let ds = Dataset::open(root).unwrap();
    let g = standin_model(&ds, 8);
    let tmp = tempfile::tempdir().unwrap();
    let (seg, r, (_, _, pure, predicted)) =
        segment_and_score(&ds, &g, MaskSource::Detected, &tmp.path().join("result"));
    eprintln!(
        "{} heads ({pure} pure); pixel {:?}; instances {:?}; heads {:?}",
        seg.heads.len(),
        r.pixel,
        r.instances,
        r.heads
    );
    assert_eq!(seg.params.masks, MaskSource::Detected);
    assert!(seg.stats.masks > 0);
    assert!(r.pixel.precision >= 0.8 && r.pixel.f1 >= 0.7, "{:?}", r.pixel);
    assert!(r.heads.precision >= 0.85 && r.heads.recall >= 0.75, "{:?}", r.heads);
    assert!(pure as f64 >= 0.85 * predicted as f64, "{pure} of {predicted} predicted heads pure");
}

fn wheatd(args: &[&str]) -> (i32, String, String) {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_wheatd"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

/// `wheatd segment` and `wheatd eval masks` on `tiny` with the stand-in model: the files, the
/// JSON, and one-line errors with the documented exit codes for bad input.
#[test]
fn cli_segment_and_eval_masks() {
    let root = sim_dataset(Preset::Tiny);
    let ds = Dataset::open(root).unwrap();
    let g = standin_model(&ds, 8);
    let tmp = tempfile::tempdir().unwrap();
    let res = tmp.path().join("result");
    std::fs::create_dir_all(&res).unwrap();
    wheat3dgs::splat::ply::save_ply(res.join("gaussians.ply"), &g, None).unwrap();
    let (r, s) = (res.to_str().unwrap(), root.to_str().unwrap());
    // Evaluating before segmenting: no `instance` property.
    let (code, _, err) = wheatd(&["eval", "masks", s, r]);
    assert_eq!(code, 1, "{err}");
    assert!(err.trim().lines().count() == 1 && err.contains("instance"), "{err}");
    // Detected masks do not exist yet (tiny has only gt/masks unless detected).
    let (code, _, err) = wheatd(&["segment", s, r]);
    assert_eq!(code, 1, "{err}");
    assert!(err.trim().lines().count() == 1 && err.contains("wheatd detect"), "{err}");
    let (code, out, err) = wheatd(&["segment", s, r, "--masks", "gt"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains(" heads (") && out.contains("accumulate"), "{out}");
    let want =
        segment(&ds, &g, &SegmentParams { masks: MaskSource::GroundTruth, ..Default::default() }).unwrap();
    assert_eq!(load_ply(res.join("gaussians.ply")).unwrap().instances.unwrap().labels, want.labels);
    let table = std::fs::read_to_string(res.join("segmentation.csv")).unwrap();
    assert_eq!(table, want.heads_csv());
    let (code, out, err) = wheatd(&["eval", "masks", s, r, "--json"]);
    assert_eq!(code, 0, "{err}");
    let rep: EvalReport = serde_json::from_str(&out).unwrap();
    let want = evaluate_result_dir(root, &res, &EvalParams::default()).unwrap();
    // Counts exactly; scores to 1e-12 (JSON round trip of f64).
    assert_eq!((rep.pixel.tp, rep.pixel.fp, rep.pixel.fn_), (want.pixel.tp, want.pixel.fp, want.pixel.fn_));
    assert_eq!((rep.instances.matched, rep.heads.found), (want.instances.matched, want.heads.found));
    assert_eq!(rep.views.len(), want.views.len());
    assert!((rep.pixel.f1 - want.pixel.f1).abs() < 1e-12);
    let (code, out, _) = wheatd(&["eval", "masks", s, r]);
    assert_eq!(code, 0);
    assert!(out.contains("instances (IoU >= 0.5)") && out.contains("p1_c11"), "{out}");
    // Bad usage: exit 2, one line naming the option.
    for (args, needle) in [
        (vec!["segment", s, r, "--masks", "sam"], "masks"),
        (vec!["segment", s, r, "--masks", "gt", "--criterion", "dice"], "criterion"),
        (vec!["segment", s, r, "--masks", "gt", "--threshold", "1.5"], "threshold"),
        (vec!["segment", s, r, "--masks", "gt", "--background-bias", "-2"], "background_bias"),
        (vec!["eval", "masks", s, r, "--iou", "0"], "--iou"),
    ] {
        let (code, _, err) = wheatd(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.trim().lines().count() == 1 && err.contains(needle), "{args:?}: {err}");
    }
    // A missing model: exit 1, one line naming the file.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (code, _, err) = wheatd(&["segment", s, empty.to_str().unwrap(), "--masks", "gt"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.trim().lines().count() == 1 && err.contains("gaussians.ply"), "{err}");
}

/// Figures and timings (run in release; not part of CI):
/// `SEG3D_PRESET=small SEG3D_MODEL=standin|trained SEG3D_STEPS=2000 SEG3D_DIR=/tmp/x cargo test
/// --release --test segment3d figures -- --ignored --nocapture`. Compares three ways of
/// accumulating the contributions of every mask of a view (one pass over label layers, one
/// box-restricted pass per mask, one full-image pass per mask as the reference's FlashSplat call
/// per mask) and asserts that the first two agree, then segments with ground-truth masks and
/// evaluates on the held-out views, printing everything.
#[test]
#[ignore]
fn figures() {
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let preset: Preset = env("SEG3D_PRESET", "small").parse().unwrap();
    let steps: u64 = env("SEG3D_STEPS", "2000").parse().unwrap();
    let dir = std::path::PathBuf::from(env("SEG3D_DIR", &format!("/tmp/seg3d_{preset}_{steps}")));
    let standin = env("SEG3D_MODEL", "standin") == "standin";
    let (ds, g) = if standin {
        let data = dir.join("dataset");
        if !data.join("sparse/0").is_dir() {
            wheat3dgs::sim::write_dataset(preset, 1, &data).unwrap();
        }
        let ds = Dataset::open(&data).unwrap();
        let g = standin_model(&ds, 8);
        eprintln!("stand-in model from ground-truth surface samples: {} Gaussians", g.len());
        (ds, g)
    } else {
        let (ds, g, train_s) = trained_model(preset, 1, steps, &dir);
        eprintln!("model: {} Gaussians ({train_s:.1} s to train or load)", g.len());
        (ds, g)
    };
    let o = SegmentParams::default().render;
    let (mut t_one, mut t_box, mut t_full, mut n_masks) = (0.0, 0.0, 0.0, 0usize);
    let mut worst = 0.0f32;
    let mut largest = 0.0f32;
    for v in ds.training_views().take(3) {
        let cam = SplatCamera::from_view(v).unwrap();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let gm = ds.gt_masks(&v.name).unwrap().unwrap();
        let bits: Vec<MaskBits> =
            gm.instances.iter().map(|i| MaskBits::from_rle(&i.segmentation).unwrap()).collect();
        n_masks += bits.len();
        let t = Instant::now();
        let layers = label_layers(&bits, gm.width, gm.height);
        let sums: Vec<_> = layers.iter().map(|l| accumulate_labels(&vb, l, &o, None)).collect();
        let one = ViewContribs::from_layers(&sums, bits.len());
        t_one += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut img = vec![NO_LABEL; (gm.width * gm.height) as usize];
        let zero = vec![0u32; img.len()];
        let _total = accumulate_labels(&vb, &zero, &o, None);
        let mut per_box = Vec::new();
        for m in &bits {
            if m.is_empty() {
                per_box.push(Default::default());
                continue;
            }
            m.paint(&mut img, gm.width, 1);
            let rect = TileRect::covering(&vb.grid, m.x0, m.y0, m.x0 + m.w - 1, m.y0 + m.h - 1);
            per_box.push(accumulate_labels(&vb, &img, &o, Some(rect)));
            m.paint(&mut img, gm.width, NO_LABEL);
        }
        t_box += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut fullimg = zero.clone();
        for m in bits.iter().take(10) {
            m.paint(&mut fullimg, gm.width, 1);
            let _ = accumulate_labels(&vb, &fullimg, &o, None);
            m.paint(&mut fullimg, gm.width, 0);
        }
        t_full += t.elapsed().as_secs_f64() * bits.len() as f64 / bits.len().clamp(1, 10) as f64;
        for (k, c) in per_box.iter().enumerate() {
            let c: &wheat3dgs::segment3d::LabelContribs = c;
            let (ids, ws) = c.get(1);
            for (&i, &w) in ids.iter().zip(ws) {
                worst = worst.max((w - one.masks[k].get(i)).abs());
                largest = largest.max(w);
            }
        }
    }
    eprintln!(
        "accumulation over 3 views, {n_masks} masks: one pass per view {t_one:.3} s, per-mask box {t_box:.3} s, \
         per-mask full image {t_full:.3} s (extrapolated from 10 masks per view); max |difference| {worst:.2e}"
    );
    // The same per-pixel sums in the same order: equal up to float reassociation (1e-5 relative).
    assert!(worst <= 1e-5 * largest.max(1.0), "one pass and per-box sums differ by {worst}");
    let out = dir.join(if standin { "standin" } else { "model" });
    segment_and_score(&ds, &g, MaskSource::GroundTruth, &out);
}
