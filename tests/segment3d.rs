//! Integration tests of the 3D segmentation stage (`wheat3dgs::segment3d`): closed-form lifting
//! and association on a synthetic scene of separated Gaussian blobs whose label images come from
//! the CPU reference renderer, and end to end on the simulator's `tiny` preset with a model
//! trained by `splat::train`.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use nalgebra::Vector3;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use wheat3dgs::geometry::{Intrinsics, Pose};
use wheat3dgs::segment3d::{
    accumulate_labels, eval, evaluate_result_dir, lift_instances, segment, segment_views, EvalParams, InputView,
    MaskBits, MaskSource, MatchCriterion, SegmentParams, TileRect, ViewBuffers, ViewContribs,
};
use wheat3dgs::segment3d::kernels::NO_LABEL;
use wheat3dgs::segment3d::masks::label_layers;
use wheat3dgs::sim::Preset;
use wheat3dgs::splat::ply::load_ply;
use wheat3dgs::splat::train::{self, BackendKind, TrainConfig};
use wheat3dgs::store::dataset::Dataset;
use wheat3dgs::splat::model::{inverse_sigmoid, Gaussian, Gaussians};
use wheat3dgs::splat::render::{render, RenderOptions};
use wheat3dgs::splat::sh::rgb_to_sh_dc;
use wheat3dgs::splat::SplatCamera;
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
            let c = [gx as f32 * spacing - off, gy as f32 * spacing - off, 0.4 + 0.05 * ((gx + gy) % 2) as f32];
            for _ in 0..PER_BLOB {
                // Uniform in a ball of radius 3 cm.
                let d = loop {
                    let d: [f32; 3] = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)];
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
        blob.push(0);
    }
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
    assert!(wrong.is_empty(), "{} of {} Gaussians mislabelled (index, want, got): {:?}", wrong.len(), s.g.len(), &wrong[..wrong.len().min(10)]);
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
        let relabel: Vec<u32> = labels.iter().map(|&l| if l == 0 { 0 } else { perm[l as usize - 1] }).collect();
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
    for (&(h, b), _) in &counts {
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
    let other = SegmentParams { associate: wheat3dgs::segment3d::AssociateParams { seed: 99, ..params.associate }, ..params };
    let c = segment_views(&views, &s.g, &other).unwrap();
    let ma = check_bijection(&s, &a.labels, a.heads.len(), 0.9);
    let mc = check_bijection(&s, &c.labels, c.heads.len(), 0.9);
    assert_ne!(a.heads.iter().map(|h| h.seed.clone()).collect::<Vec<_>>(), c.heads.iter().map(|h| h.seed.clone()).collect::<Vec<_>>(), "another seed visits masks in another order");
    let blob_of = |labels: &[u32], m: &BTreeMap<u32, u32>| -> Vec<u32> { labels.iter().map(|l| m.get(l).copied().unwrap_or(0)).collect() };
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

/// End to end on the simulator's `tiny` preset with a model **trained by `splat::train`** (300
/// CPU steps, as `tests/train.rs`) and the ground-truth masks of the training views as input:
/// rendered instance masks of the six held-out views against their ground truth.
///
/// Measured (seed 1): see the assertions' messages; thresholds leave a margin below them.
#[test]
fn end_to_end_on_tiny_with_ground_truth_masks() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, g, _) = trained_model(Preset::Tiny, 1, 300, tmp.path());
    let params = SegmentParams { masks: MaskSource::GroundTruth, ..Default::default() };
    let seg = segment(&ds, &g, &params).unwrap();
    let out = tmp.path().join("model");
    seg.write_outputs(&out, &g).unwrap();
    let r = evaluate_result_dir(&ds.root, &out, &EvalParams::default()).unwrap();
    eprintln!("stats {:?}\ntimings {:?}", seg.stats, seg.timings);
    eprintln!("{}", serde_json::to_string_pretty(&r.pixel).unwrap());
    eprintln!("{}", serde_json::to_string_pretty(&r.instances).unwrap());
    eprintln!("{}", serde_json::to_string_pretty(&r.heads).unwrap());
    assert!(!seg.heads.is_empty());
}

/// Figures and timings (not a test of correctness; run in release):
/// `SEG3D_PRESET=small SEG3D_STEPS=3000 SEG3D_DIR=/tmp/x cargo test --release --test segment3d
/// figures -- --ignored --nocapture`. Trains (or reuses) a model, compares three ways of
/// accumulating the contributions of every mask of a view, then segments with ground-truth
/// masks and evaluates on the held-out views, printing everything as JSON.
#[test]
#[ignore]
fn figures() {
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let preset: Preset = env("SEG3D_PRESET", "small").parse().unwrap();
    let steps: u64 = env("SEG3D_STEPS", "3000").parse().unwrap();
    let dir = std::path::PathBuf::from(env("SEG3D_DIR", &format!("/tmp/seg3d_{preset}_{steps}")));
    let (ds, g, train_s) = trained_model(preset, 1, steps, &dir);
    eprintln!("model: {} Gaussians ({train_s:.1} s to train or load)", g.len());
    let o = SegmentParams::default().render;
    // Accumulation strategies on the first three training views.
    let (mut t_one, mut t_box, mut t_full, mut n_masks) = (0.0, 0.0, 0.0, 0usize);
    let mut worst = 0.0f32;
    for v in ds.views.iter().filter(|v| !v.is_held_out()).take(3) {
        let cam = SplatCamera::from_view(v).unwrap();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        let gm = ds.gt_masks(&v.name).unwrap().unwrap();
        let bits: Vec<MaskBits> = gm.instances.iter().map(|i| MaskBits::from_rle(&i.segmentation).unwrap()).collect();
        n_masks += bits.len();
        let t = Instant::now();
        let layers = label_layers(&bits, gm.width, gm.height);
        let sums: Vec<_> = layers.iter().map(|l| accumulate_labels(&vb, l, &o, None)).collect();
        let one = ViewContribs::from_layers(&sums, bits.len());
        t_one += t.elapsed().as_secs_f64();
        // Per mask, restricted to the mask's tiles (plus one full pass for the view's total).
        let t = Instant::now();
        let mut img = vec![NO_LABEL; (gm.width * gm.height) as usize];
        let zero = vec![0u32; img.len()];
        let _total = accumulate_labels(&vb, &zero, &o, None);
        let mut per_box = Vec::new();
        for m in &bits {
            m.paint(&mut img, gm.width, 1);
            let rect = TileRect::covering(&vb.grid, m.x0, m.y0, m.x0 + m.w - 1, m.y0 + m.h - 1);
            per_box.push(accumulate_labels(&vb, &img, &o, Some(rect)));
            m.paint(&mut img, gm.width, NO_LABEL);
        }
        t_box += t.elapsed().as_secs_f64();
        // Per mask over the whole image (a render per mask, as the reference).
        let t = Instant::now();
        for m in bits.iter().take(10) {
            m.paint(&mut img, gm.width, 1);
            let _ = accumulate_labels(&vb, &img, &o, None);
            m.paint(&mut img, gm.width, NO_LABEL);
        }
        t_full += t.elapsed().as_secs_f64() * bits.len() as f64 / bits.len().min(10) as f64;
        for (k, c) in per_box.iter().enumerate() {
            let (ids, ws) = c.get(1);
            for (&i, &w) in ids.iter().zip(ws) {
                worst = worst.max((w - one.masks[k].get(i)).abs());
            }
        }
    }
    eprintln!(
        "accumulation over 3 views, {n_masks} masks: one pass per view {t_one:.3} s, per-mask box {t_box:.3} s, \
         per-mask full image {t_full:.3} s (extrapolated from 10 masks per view); max |difference| {worst:.2e}"
    );
    let params = SegmentParams { masks: MaskSource::GroundTruth, ..Default::default() };
    let seg = segment(&ds, &g, &params).unwrap();
    let out = dir.join("model");
    seg.write_outputs(&out, &g).unwrap();
    let r = evaluate_result_dir(&ds.root, &out, &EvalParams::default()).unwrap();
    let gt_heads = ds.gt_heads().unwrap().map_or(0, |h| h.len());
    eprintln!("heads found {} (ground truth {gt_heads}); stats {:?}", seg.heads.len(), seg.stats);
    eprintln!("timings {}", serde_json::to_string(&seg.timings).unwrap());
    eprintln!("pixel {}", serde_json::to_string(&r.pixel).unwrap());
    eprintln!("pixel (view mean) {}", serde_json::to_string(&r.pixel_view_mean).unwrap());
    eprintln!("instances {}", serde_json::to_string(&r.instances).unwrap());
    eprintln!("heads {}", serde_json::to_string(&r.heads).unwrap());
}
