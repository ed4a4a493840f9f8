//! Kernel S1 on Vulkan ([`wheat3dgs::segment3d::VulkanAccumulator`]) against the CPU reference
//! ([`accumulate_labels`]) on random scenes with several label layers, a tile with hundreds of
//! overlapping Gaussians and a view with more than 255 labels; and `segment` end to end on the
//! simulator's `tiny` preset with `--backend vulkan` against the CPU backend, through the
//! library and through `wheatd segment`.
//!
//! Needs a Vulkan device: lavapipe (`mesa-vulkan-drivers`) is enough. Without one every test
//! fails and says so, unless `WHEAT_SKIP_VULKAN=1`, which skips them with a printed note (as
//! `tests/vulkan_kernels.rs`).
//!
//! Tolerance of the accumulation (stated once, [`assert_contribs_close`]): every `(label,
//! Gaussian)` entry of either side within `1e-4` relative + `1e-6` absolute of the other
//! (a missing entry counts as 0), and the same set of entries above `1e-4`. The device sums a
//! tile's pixels in another order (subgroup tree) and its `exp` may differ from the host's by
//! an ulp; intersections, cut-offs and the order across tiles are the CPU's.

#[path = "standin/mod.rs"]
mod standin;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use standin::standin_model;
use wheat3dgs::geometry::{Intrinsics, Pose};
use wheat3dgs::segment3d::kernels::NO_LABEL;
use wheat3dgs::segment3d::masks::label_layers;
use wheat3dgs::segment3d::{
    accumulate_labels, segment, LabelContribs, MaskBits, MaskSource, SegmentBackend, SegmentParams,
    ViewBuffers, VulkanAccumulator,
};
use wheat3dgs::sim::Preset;
use wheat3dgs::splat::model::{inverse_sigmoid, Gaussian, Gaussians};
use wheat3dgs::splat::ply::load_ply;
use wheat3dgs::splat::render::RenderOptions;
use wheat3dgs::splat::sh::rgb_to_sh_dc;
use wheat3dgs::splat::vulkan::{DeviceSelector, VulkanContext};
use wheat3dgs::splat::SplatCamera;
use wheat3dgs::store::dataset::Dataset;

static GPU: OnceLock<Result<VulkanAccumulator, String>> = OnceLock::new();

/// The shared accumulator, or `None` (with a note) when `WHEAT_SKIP_VULKAN=1`. Panics with
/// install advice when no device can be opened.
fn gpu() -> Option<&'static VulkanAccumulator> {
    if std::env::var("WHEAT_SKIP_VULKAN").as_deref() == Ok("1") {
        eprintln!("note: WHEAT_SKIP_VULKAN=1, skipping this Vulkan segmentation test");
        return None;
    }
    let g = GPU.get_or_init(|| {
        let ctx = VulkanContext::new(&DeviceSelector::Auto).map_err(|e| e.to_string())?;
        VulkanAccumulator::new(&ctx).map_err(|e| e.to_string())
    });
    match g {
        Ok(g) => Some(g),
        Err(e) => panic!(
            "no usable Vulkan device: {e}. Install mesa-vulkan-drivers and libvulkan1 (lavapipe; CI \
             installs them), or set WHEAT_SKIP_VULKAN=1 to skip the Vulkan tests"
        ),
    }
}

fn opts() -> RenderOptions {
    RenderOptions { sh_degree: 0, ..Default::default() }
}

/// `n` random Gaussians in a box of half-side `half` around `centre`, log-scales in `ls`,
/// opacities in `op`.
fn push_random(
    g: &mut Gaussians,
    rng: &mut ChaCha8Rng,
    n: usize,
    centre: [f32; 3],
    half: f32,
    ls: (f32, f32),
    op: (f32, f32),
) {
    for _ in 0..n {
        let mut one = Gaussian {
            position: [
                centre[0] + rng.gen_range(-half..half),
                centre[1] + rng.gen_range(-half..half),
                centre[2] + rng.gen_range(-half..half),
            ],
            log_scale: [rng.gen_range(ls.0..ls.1), rng.gen_range(ls.0..ls.1), rng.gen_range(ls.0..ls.1)],
            rotation: [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.3, rng.gen_range(-1.0..1.0)],
            opacity_logit: inverse_sigmoid(rng.gen_range(op.0..op.1)),
            ..Default::default()
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(0.5);
        }
        g.push(&one);
    }
}

fn camera(w: u32, h: u32) -> SplatCamera {
    let k = Intrinsics::from_hfov(w, h, 60.0);
    let pose = Pose::look_at(Vector3::new(0.4, -1.6, 1.0), Vector3::new(0.0, 0.0, 0.0), Vector3::z());
    SplatCamera::new(&k, &pose).unwrap()
}

/// Random elliptical masks (some overlapping, some empty) in a `w x h` image.
fn random_masks(rng: &mut ChaCha8Rng, n: usize, w: u32, h: u32, rmax: f32) -> Vec<MaskBits> {
    (0..n)
        .map(|_| {
            let (cx, cy) = (rng.gen_range(0.0..w as f32), rng.gen_range(0.0..h as f32));
            let (rx, ry) = (rng.gen_range(1.0..rmax), rng.gen_range(1.0..rmax));
            let img: Vec<f32> = (0..w * h)
                .map(|p| {
                    let (x, y) = ((p % w) as f32 + 0.5, (p / w) as f32 + 0.5);
                    let d = ((x - cx) / rx).powi(2) + ((y - cy) / ry).powi(2);
                    if d <= 1.0 {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            MaskBits::from_threshold(&img, 0, 0, w, h, 0.5)
        })
        .collect()
}

/// The stated tolerance (module docs); returns the number of entries compared and prints the
/// largest relative difference among entries above 1e-3.
fn assert_contribs_close(what: &str, gpu: &LabelContribs, cpu: &LabelContribs) -> usize {
    let map = |c: &LabelContribs| {
        let mut m = BTreeMap::new();
        for (k, &l) in c.labels.iter().enumerate() {
            for q in c.offsets[k]..c.offsets[k + 1] {
                m.insert((l, c.ids[q]), c.weights[q]);
            }
        }
        m
    };
    let (g, c) = (map(gpu), map(cpu));
    let keys: std::collections::BTreeSet<(u32, u32)> = g.keys().chain(c.keys()).copied().collect();
    let mut worst = 0.0f32;
    for &(l, i) in &keys {
        let a = g.get(&(l, i)).copied().unwrap_or(0.0);
        let b = c.get(&(l, i)).copied().unwrap_or(0.0);
        if b > 1e-3 {
            worst = worst.max((a - b).abs() / b);
        }
        assert!(
            (a - b).abs() <= 1e-4 * a.abs().max(b.abs()) + 1e-6,
            "{what}: label {l}, Gaussian {i}: Vulkan {a}, CPU {b}"
        );
        if a.max(b) > 1e-4 {
            assert!(
                g.contains_key(&(l, i)) && c.contains_key(&(l, i)),
                "{what}: ({l}, {i}) on one side only"
            );
        }
    }
    // CSR invariants the consumers rely on: labels ascending, ids ascending per label.
    assert!(gpu.labels.windows(2).all(|w| w[0] < w[1]), "{what}: labels not ascending");
    for k in 0..gpu.labels.len() {
        let ids = &gpu.ids[gpu.offsets[k]..gpu.offsets[k + 1]];
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "{what}: ids of label {} not ascending", gpu.labels[k]);
    }
    assert_eq!(gpu.labels, cpu.labels, "{what}: label sets");
    eprintln!("{what}: {} entries, largest relative difference above 1e-3: {worst:.2e}", keys.len());
    keys.len()
}

/// Every layer of `masks` through both backends.
fn check_layers(what: &str, acc: &VulkanAccumulator, vb: &ViewBuffers, masks: &[MaskBits]) -> usize {
    let o = opts();
    let layers = label_layers(masks, vb.grid.width, vb.grid.height);
    let dv = acc.upload_view(vb).unwrap();
    let mut n = 0;
    for (li, l) in layers.iter().enumerate() {
        let cpu = accumulate_labels(vb, l, &o, None);
        let gpu = acc.accumulate(&dv, l, &o).unwrap();
        n += assert_contribs_close(&format!("{what}, layer {li}"), &gpu, &cpu);
        // Deterministic: a second run gives the same bits.
        if li == 0 {
            assert!(cpu.labels.len() > 1, "{what}: the masks of layer 0 receive nothing (bad scene)");
            assert_eq!(acc.accumulate(&dv, l, &o).unwrap(), gpu, "{what}: second run differs");
        }
    }
    n
}

#[test]
fn random_scenes_with_overlapping_mask_layers_match_the_cpu() {
    let Some(acc) = gpu() else { return };
    for (seed, n, w, h) in [(1u64, 600usize, 96u32, 80u32), (2, 1500, 75, 53), (3, 300, 130, 37)] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut g = Gaussians::default();
        push_random(&mut g, &mut rng, n, [0.0; 3], 0.5, (-4.0, -2.5), (0.05, 0.99));
        let vb = ViewBuffers::new(&g, &camera(w, h), &opts()).unwrap();
        let masks = random_masks(&mut rng, 25, w, h, 14.0);
        let layers = label_layers(&masks, w, h);
        assert!(layers.len() >= 3, "seed {seed}: only {} layers", layers.len());
        let entries = check_layers(&format!("seed {seed}"), acc, &vb, &masks);
        eprintln!(
            "seed {seed}: {} layers, {entries} entries, {} intersections",
            layers.len(),
            vb.isect.len()
        );
    }
}

/// One tile with ~1 500 faint Gaussians stacked on it (several shared-memory batches of 256 per
/// slot before the pixels saturate) and masks cutting through it.
#[test]
fn a_tile_with_many_overlapping_gaussians_matches_the_cpu() {
    let Some(acc) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut g = Gaussians::default();
    push_random(&mut g, &mut rng, 300, [0.0; 3], 0.5, (-4.0, -2.5), (0.05, 0.99));
    push_random(&mut g, &mut rng, 1500, [0.0; 3], 0.03, (-4.0, -3.0), (0.01, 0.03));
    let (w, h) = (64, 48);
    let vb = ViewBuffers::new(&g, &camera(w, h), &opts()).unwrap();
    let busiest =
        (0..vb.grid.num_tiles()).map(|t| vb.tile_ranges[2 * t + 1] - vb.tile_ranges[2 * t]).max().unwrap();
    assert!(busiest > 1000, "busiest tile has only {busiest} Gaussians");
    let mut masks = random_masks(&mut rng, 12, w, h, 20.0);
    // A mask covering the middle, where the stack projects.
    let mid: Vec<f32> = (0..w * h).map(|p| if (p % w).abs_diff(w / 2) < 9 { 1.0 } else { 0.0 }).collect();
    masks.push(MaskBits::from_threshold(&mid, 0, 0, w, h, 0.5));
    check_layers("stacked tile", acc, &vb, &masks);
}

/// 600 masks of 2x2 pixels in one layer: labels past 255, about 30 slots per tile.
#[test]
fn a_view_with_hundreds_of_labels_matches_the_cpu() {
    let Some(acc) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut g = Gaussians::default();
    push_random(&mut g, &mut rng, 1200, [0.0; 3], 0.5, (-4.0, -2.5), (0.05, 0.99));
    let (w, h) = (96, 64);
    let vb = ViewBuffers::new(&g, &camera(w, h), &opts()).unwrap();
    let mut masks = Vec::new();
    for y in (0..h).step_by(3) {
        for x in (0..w).step_by(3) {
            if masks.len() < 600 {
                masks.push(MaskBits { x0: x, y0: y, w: 2, h: 2, bits: vec![true; 4], area: 4 });
            }
        }
    }
    let layers = label_layers(&masks, w, h);
    assert_eq!(layers.len(), 1, "disjoint masks share layer 0");
    let max_label = layers[0].iter().filter(|&&l| l != NO_LABEL).max().copied().unwrap();
    assert!(max_label > 255, "largest label {max_label}");
    check_layers("600 labels", acc, &vb, &masks);
    // And the same labels with the background skipped (no label 0, most pixels NO_LABEL).
    let o = opts();
    let skip: Vec<u32> = layers[0].iter().map(|&l| if l == 0 { NO_LABEL } else { l }).collect();
    let dv = acc.upload_view(&vb).unwrap();
    let cpu = accumulate_labels(&vb, &skip, &o, None);
    assert!(cpu.labels.len() > 255, "{} labels reached", cpu.labels.len());
    assert_contribs_close("600 labels, no background", &acc.accumulate(&dv, &skip, &o).unwrap(), &cpu);
}

#[test]
fn bad_label_images_are_errors_and_empty_views_give_empty_sums() {
    let Some(acc) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut g = Gaussians::default();
    push_random(&mut g, &mut rng, 50, [0.0; 3], 0.5, (-4.0, -2.5), (0.05, 0.99));
    let vb = ViewBuffers::new(&g, &camera(40, 30), &opts()).unwrap();
    let dv = acc.upload_view(&vb).unwrap();
    let e = acc.accumulate(&dv, &[0; 10], &opts()).unwrap_err().to_string();
    assert!(e.contains("label image") && e.contains("1200") && e.contains("10"), "{e}");
    // Inconsistent S0 buffers are refused before anything reaches the device.
    let mut bad = vb.clone();
    bad.conics.pop();
    let e = acc.upload_view(&bad).unwrap_err().to_string();
    assert!(e.contains("conics"), "{e}");
    let mut bad = vb.clone();
    bad.tile_ranges[1] = vb.isect.len() as u32 + 5;
    let e = acc.upload_view(&bad).unwrap_err().to_string();
    assert!(e.contains("tile range"), "{e}");
    let all_skipped = vec![NO_LABEL; 1200];
    let c = acc.accumulate(&dv, &all_skipped, &opts()).unwrap();
    assert_eq!(c, accumulate_labels(&vb, &all_skipped, &opts(), None));
    assert!(c.labels.is_empty());
    // A view no Gaussian reaches.
    let behind = {
        let k = Intrinsics::from_hfov(40, 30, 60.0);
        let pose = Pose::look_at(Vector3::new(0.0, 5.0, 0.0), Vector3::new(0.0, 10.0, 0.0), Vector3::z());
        SplatCamera::new(&k, &pose).unwrap()
    };
    let vb = ViewBuffers::new(&g, &behind, &opts()).unwrap();
    assert!(vb.is_empty());
    let dv = acc.upload_view(&vb).unwrap();
    assert_eq!(
        acc.accumulate(&dv, &[0; 1200], &opts()).unwrap(),
        accumulate_labels(&vb, &[0; 1200], &opts(), None)
    );
}

/// The dataset of `tiny` (seed 1), generated once per test binary.
fn tiny_dataset() -> &'static Path {
    static TINY: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, p) = TINY.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("tiny");
        wheat3dgs::sim::write_dataset(Preset::Tiny, 1, &p).unwrap();
        (dir, p)
    });
    p
}

/// `segment` on `tiny` with the stand-in model and ground-truth masks: the Vulkan backend gives
/// the same heads (ids, Gaussian counts, matched masks) and the same per-Gaussian labels as the
/// CPU backend, and `wheatd segment --backend vulkan` writes the same table.
#[test]
fn segment_on_tiny_with_the_vulkan_backend_gives_the_cpu_heads() {
    if gpu().is_none() {
        return;
    }
    let root = tiny_dataset();
    let ds = Dataset::open(root).unwrap();
    let g = standin_model(&ds, 8);
    let cpu_p = SegmentParams { masks: MaskSource::GroundTruth, ..Default::default() };
    let vk_p = SegmentParams { backend: SegmentBackend::Vulkan, ..cpu_p };
    let cpu = segment(&ds, &g, &cpu_p).unwrap();
    let vk = segment(&ds, &g, &vk_p).unwrap();
    assert_eq!(vk.params.backend, SegmentBackend::Vulkan, "ran on the device");
    assert_eq!(cpu.params.backend, SegmentBackend::Cpu);
    assert!(cpu.heads.len() >= 20, "only {} heads", cpu.heads.len());
    assert_eq!(vk.heads, cpu.heads);
    assert_eq!(vk.labels, cpu.labels);
    assert_eq!(vk.held_out, cpu.held_out);
    eprintln!(
        "tiny: {} heads; accumulate CPU {:.3} s, Vulkan {:.3} s (prepare incl. device {:.3} s)",
        cpu.heads.len(),
        cpu.timings.accumulate_s,
        vk.timings.accumulate_s,
        vk.timings.prepare_s
    );
    // Through the CLI.
    let tmp = tempfile::tempdir().unwrap();
    let res = tmp.path().join("result");
    std::fs::create_dir_all(&res).unwrap();
    wheat3dgs::splat::ply::save_ply(res.join("gaussians.ply"), &g, None).unwrap();
    let (r, s) = (res.to_str().unwrap(), root.to_str().unwrap());
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_wheatd"))
            .args(args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        (o.status.code().unwrap_or(-1), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (code, err) = run(&["segment", s, r, "--masks", "gt", "--backend", "vulkan"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(std::fs::read_to_string(res.join("segmentation.csv")).unwrap(), cpu.heads_csv());
    assert_eq!(load_ply(res.join("gaussians.ply")).unwrap().instances.unwrap().labels, cpu.labels);
    let json = std::fs::read_to_string(res.join("segmentation.json")).unwrap();
    assert!(json.contains("\"backend\": \"vulkan\""), "{json}");
    let (code, err) = run(&["segment", s, r, "--masks", "gt", "--backend", "cuda"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.trim().lines().count() == 1 && err.contains("backend"), "{err}");
    let (code, err) =
        run(&["segment", s, r, "--masks", "gt", "--backend", "vulkan", "--device", "no-such-gpu"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no-such-gpu"), "{err}");
}

/// Figures (release; not part of CI): `SEG3D_PRESET=small SEG3D_DIR=/tmp/x cargo test --release
/// --test segment3d_vulkan figures -- --ignored --nocapture`. Segments the preset (simulated
/// with seed 1 into `SEG3D_DIR/dataset` unless already there) with the stand-in model and
/// ground-truth masks on both backends, asserts the same heads, and prints the accumulation
/// time of the whole plot per backend, then per view: the CPU's layers vs the device's upload
/// and layers.
#[test]
#[ignore]
fn figures() {
    let Some(acc) = gpu() else { return };
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let preset: Preset = env("SEG3D_PRESET", "small").parse().unwrap();
    let dir = PathBuf::from(env("SEG3D_DIR", &format!("/tmp/seg3d_vulkan_{preset}")));
    let data = dir.join("dataset");
    if !data.join("sparse/0").is_dir() {
        wheat3dgs::sim::write_dataset(preset, 1, &data).unwrap();
    }
    let ds = Dataset::open(&data).unwrap();
    let g = standin_model(&ds, 8);
    let cpu_p = SegmentParams { masks: MaskSource::GroundTruth, ..Default::default() };
    let vk_p = SegmentParams { backend: SegmentBackend::Vulkan, ..cpu_p };
    let cpu = segment(&ds, &g, &cpu_p).unwrap();
    let vk = segment(&ds, &g, &vk_p).unwrap();
    assert_eq!(vk.heads, cpu.heads);
    eprintln!(
        "{preset}: {} Gaussians, {} training views, {} masks, {} heads; accumulate per plot: CPU {:.1} ms, \
         Vulkan {:.1} ms (ratio CPU/Vulkan {:.2}); device + pipelines {:.1} ms (in prepare)",
        g.len(),
        cpu.n_train_views,
        cpu.stats.masks,
        cpu.heads.len(),
        1e3 * cpu.timings.accumulate_s,
        1e3 * vk.timings.accumulate_s,
        cpu.timings.accumulate_s / vk.timings.accumulate_s,
        1e3 * (vk.timings.prepare_s - cpu.timings.prepare_s)
    );
    let o = opts();
    let (mut t_cpu, mut t_up, mut t_gpu, mut n_isect) = (0.0, 0.0, 0.0, 0usize);
    let views: Vec<_> = ds.training_views().take(3).collect();
    for v in &views {
        let cam = SplatCamera::from_view(v).unwrap();
        let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
        n_isect += vb.isect.len();
        let gm = ds.gt_masks(&v.name).unwrap().unwrap();
        let bits: Vec<MaskBits> =
            gm.instances.iter().map(|i| MaskBits::from_rle(&i.segmentation).unwrap()).collect();
        let layers = label_layers(&bits, gm.width, gm.height);
        let t = std::time::Instant::now();
        let want: Vec<_> = layers.iter().map(|l| accumulate_labels(&vb, l, &o, None)).collect();
        t_cpu += t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let dv = acc.upload_view(&vb).unwrap();
        t_up += t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let got: Vec<_> = layers
            .iter()
            .map(|l| {
                let (c, tm) = acc.accumulate_timed(&dv, l, &o).unwrap();
                eprintln!("{}: {tm:?}", v.name);
                c
            })
            .collect();
        t_gpu += t.elapsed().as_secs_f64();
        for (k, (a, b)) in got.iter().zip(&want).enumerate() {
            assert_contribs_close(&format!("{} layer {k}", v.name), a, b);
        }
    }
    let n = views.len() as f64;
    eprintln!(
        "per view ({} views, {:.0} intersections each): CPU {:.1} ms; Vulkan upload {:.1} ms + layers {:.1} ms",
        views.len(),
        n_isect as f64 / n,
        1e3 * t_cpu / n,
        1e3 * t_up / n,
        1e3 * t_gpu / n
    );
}

/// `[pipeline] segment_backend` reaches the segment stage's options (no device needed).
#[test]
fn pipeline_config_selects_the_segment_backend() {
    use wheat3dgs::config::PipelineConfig;
    use wheat3dgs::pipeline::ProcessOptions;
    let p: PipelineConfig = toml::from_str("segment_backend = \"vulkan\"\n").unwrap();
    assert_eq!(p.segment_backend, SegmentBackend::Vulkan);
    assert_eq!(ProcessOptions::from_pipeline_config(&p).unwrap().segment.backend, SegmentBackend::Vulkan);
    let p: PipelineConfig = toml::from_str("").unwrap();
    assert_eq!(ProcessOptions::from_pipeline_config(&p).unwrap().segment.backend, SegmentBackend::Cpu);
    let e = toml::from_str::<PipelineConfig>("segment_backend = \"cuda\"\n").unwrap_err().to_string();
    assert!(e.contains("cuda") && e.contains("vulkan"), "{e}");
}
