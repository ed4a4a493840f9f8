//! Every Vulkan kernel against its CPU reference function on random scenes with fixed seeds.
//!
//! Needs a Vulkan device: lavapipe (`mesa-vulkan-drivers`, which CI installs) is enough. Without
//! one every test fails and says so, unless `WHEAT_SKIP_VULKAN=1`, which skips them with a
//! printed note. Scenes are small (at most a few thousand Gaussians, images up to 96x80) because
//! lavapipe shares the machine's two cores.
//!
//! Tolerances (each test states its own): projection means and extents 1e-4 relative + 1e-3 px,
//! colours 1e-4, conics 1e-3 relative, culling identical, radii within 1 px (a `ceil`);
//! tile counts, offsets, keys, the sort (keys and values, i.e. stability), tile ranges and
//! `n_contrib` exact; rasterized image and final T 1e-4 absolute; raster-backward gradients
//! 1e-3 relative + 1e-4 of each buffer's largest magnitude (the GPU sums pixels in another
//! order), projection-backward 1e-3 relative + 1e-5 of the largest; loss scalars 1e-5,
//! loss gradient 1e-3 relative + 1e-4 of the largest; Adam 1e-5 relative.

use std::sync::OnceLock;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use wheat3dgs::geometry::{Intrinsics, Pose};
use wheat3dgs::splat::adam::{AdamConfig, AdamState, LearningRates, ParamGroup};
use wheat3dgs::splat::camera::SplatCamera;
use wheat3dgs::splat::loss::{self, LAMBDA_DSSIM};
use wheat3dgs::splat::model::{Gaussian, Gaussians, SH_STRIDE};
use wheat3dgs::splat::project::project;
use wheat3dgs::splat::project::ProjectedGrads;
use wheat3dgs::splat::raster;
use wheat3dgs::splat::render::{self, RenderOptions};
use wheat3dgs::splat::sh::rgb_to_sh_dc;
use wheat3dgs::splat::tiles::{self, TileGrid};
use wheat3dgs::splat::vulkan::kernels::{
    DeviceGaussianGrads, DeviceGaussians, DeviceIntersections, DeviceProjected, DeviceProjectedGrads,
    DeviceRaster, Kernels, LossScratch, ScanScratch, SORT_BLOCK,
};
use wheat3dgs::splat::vulkan::{devices, DeviceSelector, VulkanContext, VulkanError, VulkanRenderer};

struct Gpu {
    ctx: VulkanContext,
    k: Kernels,
}

static GPU: OnceLock<Result<Gpu, String>> = OnceLock::new();

/// The shared device, or `None` (with a note) when `WHEAT_SKIP_VULKAN=1`. Panics with install
/// advice when no device can be opened.
fn gpu() -> Option<&'static Gpu> {
    if std::env::var("WHEAT_SKIP_VULKAN").as_deref() == Ok("1") {
        eprintln!("note: WHEAT_SKIP_VULKAN=1, skipping this Vulkan kernel test");
        return None;
    }
    let g = GPU.get_or_init(|| {
        let ctx = VulkanContext::new(&DeviceSelector::Auto).map_err(|e| e.to_string())?;
        let k = Kernels::new(&ctx).map_err(|e| e.to_string())?;
        Ok(Gpu { ctx, k })
    });
    match g {
        Ok(g) => Some(g),
        Err(e) => panic!(
            "no usable Vulkan device: {e}. Install mesa-vulkan-drivers and libvulkan1 (lavapipe; CI \
             installs them), or set WHEAT_SKIP_VULKAN=1 to skip the Vulkan tests"
        ),
    }
}

fn camera(w: u32, h: u32, f: f64, eye: [f64; 3]) -> SplatCamera {
    let k = Intrinsics {
        width: w,
        height: h,
        fx: f,
        fy: f * 1.05,
        cx: w as f64 / 2.0 - 0.3,
        cy: h as f64 / 2.0 + 0.2,
        dist: [0.0; 5],
    };
    let pose = Pose::look_at(Vector3::new(eye[0], eye[1], eye[2]), Vector3::new(0.0, 0.0, 0.1), Vector3::z());
    SplatCamera::new(&k, &pose).expect("valid test camera")
}

/// Random Gaussians in a cube of half-side `half` around the origin, with a few degenerate ones
/// (zero quaternion, NaN position, huge scale) that projection must cull.
fn random_scene(seed: u64, n: usize, half: f32, log_scale: (f32, f32), sh_rest: f32) -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    for i in 0..n {
        let mut one = Gaussian {
            position: [rng.gen_range(-half..half), rng.gen_range(-half..half), rng.gen_range(-half..half)],
            log_scale: [
                rng.gen_range(log_scale.0..log_scale.1),
                rng.gen_range(log_scale.0..log_scale.1),
                rng.gen_range(log_scale.0..log_scale.1),
            ],
            rotation: [
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            ],
            opacity_logit: rng.gen_range(-4.0..4.0),
            sh: [0.0; SH_STRIDE],
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(rng.gen_range(0.1..0.9));
        }
        for k in 3..SH_STRIDE {
            one.sh[k] = rng.gen_range(-sh_rest..sh_rest);
        }
        match i % 97 {
            13 => one.rotation = [0.0; 4],
            29 => one.position[1] = f32::NAN,
            41 => one.log_scale[2] = 200.0,
            _ => {}
        }
        g.push(&one);
    }
    g
}

/// `|a - b| <= abs + rel * |b|` for every element, with a message naming the worst element.
fn assert_close(what: &str, got: &[f32], want: &[f32], rel: f32, abs: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f32);
    for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
        let excess = (a - b).abs() - (abs + rel * b.abs());
        if !(excess <= worst.1) && !(a == b) {
            worst = (i, excess);
        }
    }
    let i = worst.0;
    assert!(
        worst.1 <= 0.0,
        "{what}[{i}]: GPU {} vs CPU {} (tolerance {rel} rel + {abs} abs)",
        got[i],
        want[i]
    );
}

#[test]
fn devices_are_listed_and_auto_selection_opens_one() {
    let Some(g) = gpu() else { return };
    let list = devices().expect("device list");
    assert!(!list.is_empty());
    let opened = g.ctx.info();
    assert!(list.iter().any(|d| d.name == opened.name && d.unsuitable.is_none()), "{opened} not in {list:?}");
    // Selecting by index and by a name substring opens the same device.
    let by_index = VulkanContext::new(&DeviceSelector::Index(opened.index)).expect("open by index");
    assert_eq!(by_index.info().name, opened.name);
    let needle = opened.name.split_whitespace().next().unwrap_or("").to_uppercase();
    let by_name = VulkanContext::new(&needle.parse().unwrap()).expect("open by name");
    assert_eq!(by_name.info().name, opened.name);
    let e = VulkanContext::new(&DeviceSelector::Name("no such device xyz".into())).unwrap_err().to_string();
    assert!(e.contains("no Vulkan device matches") && e.contains(&opened.name), "{e}");
}

#[test]
fn buffers_round_trip_and_fill_with_timing_marks() {
    let Some(g) = gpu() else { return };
    let data: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5 - 3.0).collect();
    let a = g.ctx.buffer_from("a", &data).unwrap();
    assert_eq!(g.ctx.download::<f32>(&a, 1000).unwrap(), data);
    let b = g.ctx.buffer("b", 4000).unwrap();
    let t = g
        .ctx
        .run(|r| {
            r.mark("start");
            r.copy(&a, &b, 4000);
            r.mark("copy");
            r.fill(&a, 7);
            r.mark("fill");
        })
        .unwrap();
    assert_eq!(g.ctx.download::<f32>(&b, 1000).unwrap(), data);
    assert!(g.ctx.download::<u32>(&a, 1000).unwrap().iter().all(|&v| v == 7));
    if g.ctx.has_timestamps() {
        let labels: Vec<&str> = t.marks.iter().map(|m| m.0).collect();
        assert_eq!(labels, ["copy", "fill"]);
        assert!(t.marks.iter().all(|m| m.1 >= 0.0));
    }
    // Too-small buffers are an error, not a panic.
    assert!(g.ctx.upload(&b, &vec![0u32; 2000]).is_err());
}

/// Projection + SH on the GPU vs `project::project`.
fn check_projection(seed: u64, n: usize, opts: &RenderOptions) {
    let Some(g) = gpu() else { return };
    let cam = camera(96, 80, 70.0, [0.6, -2.4, 1.2]);
    let scene = random_scene(seed, n, 0.8, (-4.5, -2.0), 0.3);
    let want = project(&scene, &cam, opts);
    let dg = DeviceGaussians::upload(&g.ctx, &scene).unwrap();
    let dp = DeviceProjected::new(&g.ctx, n).unwrap();
    g.ctx.run(|r| g.k.project(r, &dg, &cam, opts, &dp)).unwrap();
    let got = dp.download(&g.ctx).unwrap();
    // Culling identical.
    let vis_cpu: Vec<bool> = want.radii.iter().map(|&r| r > 0).collect();
    let vis_gpu: Vec<bool> = got.radii.iter().map(|&r| r > 0).collect();
    assert_eq!(vis_gpu, vis_cpu, "culled set differs");
    assert!(want.num_visible() > n / 4, "scene too sparse: {} visible", want.num_visible());
    // Radii: ceil() of a value that differs in the last bits may step by one pixel.
    for (i, (&a, &b)) in got.radii.iter().zip(&want.radii).enumerate() {
        assert!(a.abs_diff(b) <= 1, "radius {i}: {a} vs {b}");
    }
    assert_close("means2d", &got.means2d, &want.means2d, 1e-4, 1e-3);
    assert_close("depths", &got.depths, &want.depths, 1e-5, 1e-6);
    assert_close("conics", &got.conics, &want.conics, 1e-3, 1e-6);
    assert_close("extents", &got.extents, &want.extents, 1e-4, 1e-3);
    assert_close("colors", &got.colors, &want.colors, 1e-4, 1e-4);
    assert_close("opacities", &got.opacities, &want.opacities, 1e-5, 1e-6);
}

#[test]
fn projection_matches_cpu_at_every_sh_degree() {
    for degree in 0..=3 {
        check_projection(
            100 + degree as u64,
            1500,
            &RenderOptions { sh_degree: degree, ..Default::default() },
        );
    }
}

#[test]
fn projection_matches_cpu_without_alpha_cutoff() {
    // alpha_min = 0: infinite extents, nothing culled by opacity.
    check_projection(
        7,
        800,
        &RenderOptions { alpha_min: 0.0, background: [0.2, 0.3, 0.4], ..Default::default() },
    );
}

#[test]
fn scan_matches_cpu_exclusive_scan_over_three_levels() {
    let Some(g) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for n in [1usize, 1000, 1023, 1024, 5000, 1_100_000] {
        let counts: Vec<u32> = (0..n).map(|_| rng.gen_range(0..40)).collect();
        let (want, total) = tiles::exclusive_scan(&counts);
        let input = g.ctx.buffer_from("counts", &counts).unwrap();
        let output = g.ctx.buffer("offsets", 4 * (n as u64 + 1)).unwrap();
        let scratch = ScanScratch::new(&g.ctx, n + 1).unwrap();
        g.ctx.run(|r| g.k.scan(r, &input, &output, n, &scratch)).unwrap();
        let got: Vec<u32> = g.ctx.download(&output, n + 1).unwrap();
        assert_eq!(&got[..n], &want[..], "n = {n}");
        assert_eq!(got[n] as usize, total, "n = {n}: total");
    }
}

/// Random `(key, value)` pairs with the CPU key layout: `(tile << 32) | depth bits`.
fn random_pairs(rng: &mut ChaCha8Rng, m: usize, tiles: u64, distinct: u32) -> (Vec<u64>, Vec<u32>) {
    let keys = (0..m)
        .map(|_| {
            let t = rng.gen_range(0..tiles);
            let d = (rng.gen_range(0..distinct) as f32 * 0.013 + 0.05).to_bits() as u64;
            (t << 32) | d
        })
        .collect();
    let vals = (0..m).map(|_| rng.gen()).collect();
    (keys, vals)
}

#[test]
fn radix_sort_matches_cpu_sort_exactly() {
    let Some(g) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Sizes around the 2048-key block, one with a two-level histogram scan (> 64 blocks);
    // few distinct depths make many equal keys (stability).
    for (m, tiles, distinct) in [
        (2usize, 1u64, 4u32),
        (2047, 7, 50),
        (2049, 300, 100_000),
        (40_000, 300, 30),
        (150_001, 4800, 1_000_000),
    ] {
        let (keys, vals) = random_pairs(&mut rng, m, tiles, distinct);
        let key_bits = 32 + (64 - (tiles - 1).leading_zeros());
        let (mut want_k, mut want_v) = (keys.clone(), vals.clone());
        tiles::radix_sort_pairs(&mut want_k, &mut want_v, key_bits);
        let isect = DeviceIntersections::new(&g.ctx, 1, m, 1).unwrap();
        g.ctx.upload(&isect.keys_a, &keys).unwrap();
        g.ctx.upload(&isect.vals_a, &vals).unwrap();
        let mut in_b = false;
        g.ctx.run(|r| in_b = g.k.sort(r, &isect.sort_buffers(), m, key_bits)).unwrap();
        let (kb, vb) = if in_b { (&isect.keys_b, &isect.vals_b) } else { (&isect.keys_a, &isect.vals_a) };
        let got_k: Vec<u64> = g.ctx.download(kb, m).unwrap();
        let got_v: Vec<u32> = g.ctx.download(vb, m).unwrap();
        assert!(got_k == want_k, "m = {m}: keys differ");
        assert!(got_v == want_v, "m = {m}: values differ (stability)");
    }
}

/// GPU stages 2–4 on the CPU's stage-1 output vs `tiles::intersect` (exact).
fn check_intersections(seed: u64, n: usize, w: u32, h: u32, opts: &RenderOptions) {
    let Some(g) = gpu() else { return };
    let cam = camera(w, h, 0.9 * w as f64, [0.6, -2.4, 1.2]);
    let scene = random_scene(seed, n, 0.8, (-4.0, -2.0), 0.2);
    let grid = TileGrid::new(w, h);
    let p = project(&scene, &cam, opts);
    let want = tiles::intersect(&p, &grid, opts.alpha_min);
    let dp = DeviceProjected::upload(&g.ctx, &p).unwrap();
    let mut isect = DeviceIntersections::new(&g.ctx, n, 1, grid.num_tiles()).unwrap();
    g.ctx
        .run(|r| {
            g.k.count_tiles(r, &dp, &grid, opts.alpha_min, &isect.counts);
            g.k.scan(r, &isect.counts, &isect.offsets, n, &isect.scan);
        })
        .unwrap();
    let counts: Vec<u32> = g.ctx.download(&isect.counts, n).unwrap();
    assert_eq!(counts, want.tiles_touched, "tile counts");
    let offsets: Vec<u32> = g.ctx.download(&isect.offsets, n + 1).unwrap();
    let (want_off, m) = tiles::exclusive_scan(&want.tiles_touched);
    assert_eq!(&offsets[..n], &want_off[..]);
    assert_eq!(offsets[n] as usize, m);
    assert!(m > 2 * SORT_BLOCK, "scene too small: {m} intersections");
    // Re-plan for the real count (as the renderer does), keeping counts and offsets.
    let fresh = DeviceIntersections::new(&g.ctx, n, m, grid.num_tiles()).unwrap();
    g.ctx.upload(&fresh.offsets, &offsets).unwrap();
    isect = fresh;
    g.ctx.run(|r| g.k.emit(r, &dp, &grid, opts.alpha_min, &isect)).unwrap();
    let (want_keys, want_ids) =
        tiles::emit_intersections(&p, &grid, opts.alpha_min, &want.tiles_touched, &want_off, m);
    assert_eq!(g.ctx.download::<u64>(&isect.keys_a, m).unwrap(), want_keys, "emitted keys");
    assert_eq!(g.ctx.download::<u32>(&isect.gids_unsorted, m).unwrap(), want_ids, "emitted ids");
    assert_eq!(g.ctx.download::<u32>(&isect.vals_a, m).unwrap(), (0..m as u32).collect::<Vec<_>>(), "slots");
    let mut in_b = false;
    g.ctx
        .run(|r| {
            in_b = g.k.sort(r, &isect.sort_buffers(), m, grid.key_bits());
            let (k, v) = if in_b { (&isect.keys_b, &isect.vals_b) } else { (&isect.keys_a, &isect.vals_a) };
            g.k.tile_ranges(r, k, v, &isect.gids_unsorted, &isect.tile_ranges, &isect.gids_sorted, m);
        })
        .unwrap();
    let kb = if in_b { &isect.keys_b } else { &isect.keys_a };
    assert_eq!(g.ctx.download::<u64>(kb, m).unwrap(), want.keys, "sorted keys");
    assert_eq!(g.ctx.download::<u32>(&isect.gids_sorted, m).unwrap(), want.gaussian_ids, "sorted ids");
    assert_eq!(
        g.ctx.download::<u32>(&isect.tile_ranges, 2 * grid.num_tiles()).unwrap(),
        want.tile_ranges,
        "ranges"
    );
}

#[test]
fn intersection_sort_and_ranges_match_cpu_exactly() {
    check_intersections(31, 2000, 96, 80, &RenderOptions::default());
    // Partial edge tiles (100x70 is not a multiple of 16).
    check_intersections(32, 1500, 100, 70, &RenderOptions::default());
}

#[test]
fn intersections_without_alpha_cutoff_cover_every_tile() {
    check_intersections(33, 500, 64, 48, &RenderOptions { alpha_min: 0.0, ..Default::default() });
}

/// Stages 2–4 on the GPU for the projected Gaussians `dp`: count, scan, read the 4-byte total,
/// allocate, emit, sort, ranges. Returns the buffers, the intersection count and where the sort
/// left its result.
fn gpu_intersect(
    g: &Gpu,
    dp: &DeviceProjected,
    grid: &TileGrid,
    alpha_min: f32,
) -> (DeviceIntersections, usize, bool) {
    let n = dp.n;
    let probe = DeviceIntersections::new(&g.ctx, n, 1, grid.num_tiles()).unwrap();
    g.ctx
        .run(|r| {
            g.k.count_tiles(r, dp, grid, alpha_min, &probe.counts);
            g.k.scan(r, &probe.counts, &probe.offsets, n, &probe.scan);
        })
        .unwrap();
    let offsets: Vec<u32> = g.ctx.download(&probe.offsets, n + 1).unwrap();
    let m = offsets[n] as usize;
    let isect = DeviceIntersections::new(&g.ctx, n, m, grid.num_tiles()).unwrap();
    g.ctx.upload(&isect.offsets, &offsets).unwrap();
    let mut in_b = false;
    g.ctx
        .run(|r| {
            g.k.emit(r, dp, grid, alpha_min, &isect);
            in_b = g.k.sort(r, &isect.sort_buffers(), m, grid.key_bits());
            let (k, v) = (isect.sorted_keys(in_b), isect.sorted(in_b).slots);
            g.k.tile_ranges(r, k, v, &isect.gids_unsorted, &isect.tile_ranges, &isect.gids_sorted, m);
        })
        .unwrap();
    (isect, m, in_b)
}

/// Largest |x| of a buffer (the scale of gradient tolerances).
fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0f32, |m, x| m.max(x.abs()))
}

/// Gradient buffer `a` (device) against `b` (CPU reference): 1e-3 relative + 1e-3 of `b`'s
/// largest magnitude, on all but 0.5 % of the values.
fn assert_grads_close(name: &str, a: &[f32], b: &[f32]) {
    let scale = max_abs(b);
    let bad = a.iter().zip(b).filter(|(x, y)| (*x - *y).abs() > 1e-3 * y.abs() + 1e-3 * scale).count();
    assert!(bad as f64 <= 5e-3 * b.len() as f64, "{name}: {bad} of {} outside tolerance", b.len());
}

struct RasterCase {
    seed: u64,
    n: usize,
    w: u32,
    h: u32,
    opts: RenderOptions,
}

const RASTER_CASES: [RasterCase; 3] = [
    RasterCase {
        seed: 41,
        n: 2500,
        w: 96,
        h: 80,
        opts: RenderOptions {
            sh_degree: 3,
            background: [0.0; 3],
            near: 0.01,
            dilation: 0.3,
            alpha_min: 1.0 / 255.0,
            alpha_max: 0.99,
            t_min: 1e-4,
        },
    },
    // Partial edge tiles, coloured background, dense enough for early stops.
    RasterCase {
        seed: 42,
        n: 3000,
        w: 100,
        h: 70,
        opts: RenderOptions {
            sh_degree: 1,
            background: [0.3, 0.6, 0.9],
            near: 0.01,
            dilation: 0.3,
            alpha_min: 1.0 / 255.0,
            alpha_max: 0.99,
            t_min: 1e-2,
        },
    },
    // No cut-off: every Gaussian reaches every pixel of the image.
    RasterCase {
        seed: 43,
        n: 200,
        w: 48,
        h: 40,
        opts: RenderOptions {
            sh_degree: 2,
            background: [0.1, 0.2, 0.3],
            near: 0.01,
            dilation: 0.3,
            alpha_min: 0.0,
            alpha_max: 0.99,
            t_min: 1e-4,
        },
    },
];

#[test]
fn rasterize_matches_cpu() {
    let Some(g) = gpu() else { return };
    for c in &RASTER_CASES {
        let cam = camera(c.w, c.h, 0.9 * c.w as f64, [0.6, -2.4, 1.2]);
        let scene = random_scene(c.seed, c.n, 0.8, (-4.0, -2.3), 0.2);
        let grid = TileGrid::new(c.w, c.h);
        let p = project(&scene, &cam, &c.opts);
        let isect = tiles::intersect(&p, &grid, c.opts.alpha_min);
        let want = raster::rasterize(&p, &isect, &grid, &c.opts);
        let dp = DeviceProjected::upload(&g.ctx, &p).unwrap();
        let (di, _m, in_b) = gpu_intersect(g, &dp, &grid, c.opts.alpha_min);
        let out = DeviceRaster::new(&g.ctx, &grid).unwrap();
        g.ctx.run(|r| g.k.rasterize(r, &dp, &di.sorted(in_b), &grid, &c.opts, &out)).unwrap();
        let got = out.download(&g.ctx).unwrap();
        // Tolerance: 1e-4 absolute on colour and transmittance; n_contrib exact.
        assert_close("image", &got.image, &want.image, 0.0, 1e-4);
        assert_close("final_t", &got.final_t, &want.final_t, 0.0, 1e-4);
        assert_eq!(got.n_contrib, want.n_contrib, "seed {}: n_contrib", c.seed);
        let saturated = want.final_t.iter().filter(|&&t| t < 0.05).count();
        assert!(
            saturated > 0 && saturated < want.final_t.len(),
            "seed {}: {saturated} saturated pixels",
            c.seed
        );
    }
}

/// `|a - b| <= rel * |b| + frac * max|want|` elementwise.
fn assert_grad_close(what: &str, got: &[f32], want: &[f32], rel: f32, frac: f32) {
    let scale = max_abs(want);
    assert!(scale > 0.0, "{what}: all-zero reference gradient");
    assert_close(what, got, want, rel, frac * scale);
}

#[test]
fn rasterize_backward_matches_cpu() {
    let Some(g) = gpu() else { return };
    for c in &RASTER_CASES {
        let cam = camera(c.w, c.h, 0.9 * c.w as f64, [0.6, -2.4, 1.2]);
        let scene = random_scene(c.seed, c.n, 0.8, (-4.0, -2.3), 0.2);
        let grid = TileGrid::new(c.w, c.h);
        let p = project(&scene, &cam, &c.opts);
        let isect = tiles::intersect(&p, &grid, c.opts.alpha_min);
        let fwd = raster::rasterize(&p, &isect, &grid, &c.opts);
        let mut rng = ChaCha8Rng::seed_from_u64(c.seed + 1000);
        let v_image: Vec<f32> = (0..fwd.image.len()).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let want = raster::rasterize_backward(&p, &isect, &grid, &c.opts, &fwd, &v_image);
        let dp = DeviceProjected::upload(&g.ctx, &p).unwrap();
        let (di, m, in_b) = gpu_intersect(g, &dp, &grid, c.opts.alpha_min);
        let out = DeviceRaster::new(&g.ctx, &grid).unwrap();
        let dv = g.ctx.buffer_from("v_image", &v_image).unwrap();
        let ig = g.ctx.buffer("isect grads", 4 * 9 * m as u64).unwrap();
        let pg = DeviceProjectedGrads::new(&g.ctx, c.n).unwrap();
        g.ctx
            .run(|r| {
                g.k.rasterize(r, &dp, &di.sorted(in_b), &grid, &c.opts, &out);
                g.k.rasterize_backward(
                    r,
                    &dp,
                    &di.sorted(in_b),
                    &di.offsets,
                    &grid,
                    &c.opts,
                    &out,
                    &dv,
                    &ig,
                    &pg,
                );
            })
            .unwrap();
        let got = pg.download(&g.ctx).unwrap();
        // Per-pixel terms are summed in another order on the GPU (subgroup tree): 1e-3 relative
        // plus 1e-4 of the buffer's largest magnitude.
        assert_grad_close("v_means2d", &got.means2d, &want.means2d, 1e-3, 1e-4);
        assert_grad_close("v_conics", &got.conics, &want.conics, 1e-3, 1e-4);
        assert_grad_close("v_colors", &got.colors, &want.colors, 1e-3, 1e-4);
        assert_grad_close("v_opacities", &got.opacities, &want.opacities, 1e-3, 1e-4);
    }
}

#[test]
fn project_backward_matches_cpu() {
    let Some(g) = gpu() else { return };
    for (seed, degree) in [(51u64, 3u32), (52, 0), (53, 2)] {
        let opts = RenderOptions { sh_degree: degree, ..Default::default() };
        let n = 1200;
        let cam = camera(96, 80, 70.0, [0.6, -2.4, 1.2]);
        let scene = random_scene(seed, n, 0.8, (-4.0, -2.0), 0.3);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pg = ProjectedGrads::zeros(n);
        for v in pg.means2d.iter_mut().chain(&mut pg.conics).chain(&mut pg.colors).chain(&mut pg.opacities) {
            *v = rng.gen_range(-1.0..1.0);
        }
        let want = wheat3dgs::splat::project::project_backward(&scene, &cam, &opts, &pg);
        let dg = DeviceGaussians::upload(&g.ctx, &scene).unwrap();
        let dpg = DeviceProjectedGrads::upload(&g.ctx, &pg).unwrap();
        let out = DeviceGaussianGrads::new(&g.ctx, n).unwrap();
        g.ctx.run(|r| g.k.project_backward(r, &dg, &cam, &opts, &dpg, &out)).unwrap();
        let got = out.download(&g.ctx).unwrap();
        // Same formulas, f32 rounding differs (fma, exp/sqrt ulps): 1e-3 relative plus 1e-5 of
        // the buffer's largest magnitude.
        assert_grad_close("positions", &got.positions, &want.positions, 1e-3, 1e-5);
        assert_grad_close("log_scales", &got.log_scales, &want.log_scales, 1e-3, 1e-5);
        assert_grad_close("rotations", &got.rotations, &want.rotations, 1e-3, 1e-5);
        assert_grad_close("opacity_logits", &got.opacity_logits, &want.opacity_logits, 1e-4, 1e-6);
        assert_grad_close("sh", &got.sh, &want.sh, 1e-4, 1e-6);
        assert_eq!(got.means2d, want.means2d, "means2d pass through");
    }
}

#[test]
fn fused_l1_dssim_loss_and_gradient_match_cpu() {
    let Some(g) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(61);
    for (w, h, lambda) in [(70u32, 50u32, LAMBDA_DSSIM), (32, 16, 0.5), (5, 3, 0.2)] {
        let target: Vec<f32> = (0..3 * w * h).map(|_| rng.gen_range(0.0..1.0)).collect();
        // A rendered image near the target (the usual regime) with some exact ties (sign 0).
        let img: Vec<f32> = target
            .iter()
            .enumerate()
            .map(|(i, &t)| if i % 17 == 0 { t } else { (t + rng.gen_range(-0.2..0.2f32)).clamp(0.0, 1.0) })
            .collect();
        let want = loss::loss_and_grad(&img, &target, w, h, lambda).unwrap();
        let grid = TileGrid::new(w, h);
        let di = g.ctx.buffer_from("img", &img).unwrap();
        let dt = g.ctx.buffer_from("target", &target).unwrap();
        let dg = g.ctx.buffer("grad", 4 * img.len() as u64).unwrap();
        let scratch = LossScratch::new(&g.ctx, &grid).unwrap();
        g.ctx.run(|r| g.k.loss(r, &di, &dt, &grid, lambda, &scratch, &dg)).unwrap();
        let res: Vec<f32> = g.ctx.download(&scratch.result, 3).unwrap();
        // Scalars: 1e-5 absolute (f32 per-tile sums vs the CPU's f64 sums).
        for (name, got, want) in
            [("loss", res[0], want.loss), ("l1", res[1], want.l1), ("ssim", res[2], want.ssim)]
        {
            assert!((got - want).abs() < 1e-5, "{w}x{h} {name}: GPU {got} vs CPU {want}");
        }
        let grad: Vec<f32> = g.ctx.download(&dg, img.len()).unwrap();
        // Gradient: same arithmetic order; 1e-3 relative plus 1e-4 of the largest magnitude.
        assert_grad_close("loss gradient", &grad, &want.grad, 1e-3, 1e-4);
    }
}

#[test]
fn adam_matches_cpu_with_split_sh_learning_rates() {
    let Some(g) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(71);
    let cfg = AdamConfig::default();
    for (n, sh) in [(1000usize, false), (48 * 300, true)] {
        let mut params: Vec<f32> = (0..n).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let dp = g.ctx.buffer_from("params", &params).unwrap();
        let dgr = g.ctx.buffer("grads", 4 * n as u64).unwrap();
        let dm = g.ctx.buffer_from("m", &vec![0.0f32; n]).unwrap();
        let dv = g.ctx.buffer_from("v", &vec![0.0f32; n]).unwrap();
        let mut st = AdamState::new(n);
        for step in 1..=3u64 {
            let grads: Vec<f32> =
                (0..n).map(|_| rng.gen_range(-1.0..1.0) * 10f32.powi(rng.gen_range(-6..2))).collect();
            g.ctx.upload(&dgr, &grads).unwrap();
            let lrs = sh.then_some((2.5e-3, 1.25e-4));
            st.update(&mut params, &grads, &cfg, |i| match lrs {
                Some((dc, rest)) => {
                    if i % SH_STRIDE < 3 {
                        dc
                    } else {
                        rest
                    }
                }
                None => 0.05,
            });
            g.ctx.run(|r| g.k.adam(r, [&dp, &dgr, &dm, &dv], n, &cfg, step, 0.05, lrs)).unwrap();
        }
        // Same update rule; sqrt/division may differ by an ulp: 1e-5 relative + 1e-7.
        assert_close("params", &g.ctx.download::<f32>(&dp, n).unwrap(), &params, 1e-5, 1e-7);
        assert_close("m", &g.ctx.download::<f32>(&dm, n).unwrap(), &st.m, 1e-5, 1e-12);
        assert_close("v", &g.ctx.download::<f32>(&dv, n).unwrap(), &st.v, 1e-5, 1e-15);
    }
}

/// Fraction of elements outside `|a - b| <= abs`, and the largest error.
fn error_stats(got: &[f32], want: &[f32], abs: f32) -> (f64, f32) {
    let mut bad = 0usize;
    let mut worst = 0.0f32;
    for (&a, &b) in got.iter().zip(want) {
        let e = (a - b).abs();
        if !(e <= abs) && a != b {
            bad += 1;
        }
        if e > worst {
            worst = e;
        }
    }
    (bad as f64 / want.len().max(1) as f64, worst)
}

#[test]
fn renderer_forward_and_backward_match_the_cpu_renderer() {
    let Some(g) = gpu() else { return };
    let (w, h) = (100u32, 70u32);
    let cam = camera(w, h, 90.0, [0.6, -2.4, 1.2]);
    let opts = RenderOptions { background: [0.2, 0.1, 0.4], ..Default::default() };
    let scene = random_scene(81, 2500, 0.8, (-4.0, -2.3), 0.2);
    let want = render::render(&scene, &cam, &opts).unwrap();
    let mut rr = VulkanRenderer::new(&g.ctx, &scene).unwrap();
    assert!(matches!(rr.backward(&[]), Err(VulkanError::NoForwardPass)));
    let m = rr.render(&cam, &opts).unwrap();
    let got = rr.download_render().unwrap();
    // The GPU projects too, so tile tests near their cut-off may go either way: the
    // intersection count agrees to 0.1 % and the image to 1e-4 on all but 0.1 % of the values
    // (a contribution right at alpha_min may flip), never by more than 2e-2.
    let m_cpu = want.intersections.len();
    assert!((m as f64 - m_cpu as f64).abs() <= 1e-3 * m_cpu as f64, "{m} vs {m_cpu} intersections");
    let (frac, worst) = error_stats(&got.raster.image, &want.raster.image, 1e-4);
    assert!(frac <= 1e-3 && worst <= 2e-2, "image: {frac} off, worst {worst}");
    assert_eq!(rr.image().unwrap(), got.raster.image);
    // Backward of a random image gradient.
    let mut rng = ChaCha8Rng::seed_from_u64(82);
    let v_image: Vec<f32> = (0..3 * w * h).map(|_| rng.gen_range(-1.0..1.0)).collect();
    assert!(rr.backward(&v_image[1..]).is_err());
    let gw = render::backward(&scene, &cam, &opts, &want, &v_image).unwrap();
    rr.backward(&v_image).unwrap();
    let gg = rr.grads().unwrap();
    // Gradients: 1e-3 relative plus 1e-3 of each buffer's largest magnitude, on all but 0.5 %
    // of the values (Gaussians touching a flipped contribution).
    for (name, a, b) in [
        ("positions", &gg.positions, &gw.positions),
        ("log_scales", &gg.log_scales, &gw.log_scales),
        ("rotations", &gg.rotations, &gw.rotations),
        ("opacity_logits", &gg.opacity_logits, &gw.opacity_logits),
        ("sh", &gg.sh, &gw.sh),
        ("means2d", &gg.means2d, &gw.means2d),
    ] {
        assert_grads_close(name, a, b);
    }
}

#[test]
fn train_step_equals_its_parts_and_reduces_the_loss() {
    let Some(g) = gpu() else { return };
    let (w, h) = (64u32, 48u32);
    let cam = camera(w, h, 60.0, [0.6, -2.4, 1.2]);
    let opts = RenderOptions::default();
    let truth = random_scene(91, 600, 0.6, (-3.5, -2.5), 0.1);
    let target = render::render(&truth, &cam, &opts).unwrap().raster.image;
    // Start from a perturbed copy.
    let mut start = truth.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(92);
    for v in start.positions.iter_mut() {
        *v += rng.gen_range(-0.03..0.03);
    }
    for v in start.sh.iter_mut().step_by(3) {
        *v += rng.gen_range(-0.5..0.5);
    }
    let cfg = AdamConfig::default();
    let lr = LearningRates { position: 1e-3, ..Default::default() };
    // Parts: render, loss, backward, adam.
    let mut a = VulkanRenderer::new(&g.ctx, &start).unwrap();
    a.render(&cam, &opts).unwrap();
    let parts_loss = a.loss(&target, LAMBDA_DSSIM).unwrap();
    a.backward_loss().unwrap();
    a.adam_step(&cfg, &lr).unwrap();
    // Fused step.
    let mut b = VulkanRenderer::new(&g.ctx, &start).unwrap();
    let s = b.train_step(&cam, &opts, &target, LAMBDA_DSSIM, &cfg, &lr).unwrap();
    assert_eq!([s.loss, s.l1, s.ssim], parts_loss);
    // Bitwise (the scene holds NaN positions, which `==` would reject).
    let bits = |g: &Gaussians| -> Vec<u32> {
        [&g.positions, &g.log_scales, &g.rotations, &g.opacity_logits, &g.sh]
            .iter()
            .flat_map(|v| v.iter().map(|x| x.to_bits()))
            .collect()
    };
    assert!(bits(&a.model().unwrap()) == bits(&b.model().unwrap()), "fused step differs from its parts");
    assert_eq!(a.adam_state(ParamGroup::Sh).unwrap(), b.adam_state(ParamGroup::Sh).unwrap());
    // The loss matches the CPU loss of the same image.
    let cpu = loss::loss_and_grad(
        &render::render(&start, &cam, &opts).unwrap().raster.image,
        &target,
        w,
        h,
        LAMBDA_DSSIM,
    )
    .unwrap();
    assert!((s.loss - cpu.loss).abs() < 1e-3 * cpu.loss, "{} vs {}", s.loss, cpu.loss);
    // Thirty more steps reduce the loss by a third.
    let mut last = s.loss;
    for _ in 0..30 {
        last = b.train_step(&cam, &opts, &target, LAMBDA_DSSIM, &cfg, &lr).unwrap().loss;
    }
    assert!(last < 0.67 * s.loss, "loss {} -> {last}", s.loss);
    assert!(
        b.backward(&vec![0.0; target.len()]).is_err(),
        "no backward after an update without a forward pass"
    );
}

/// Milliseconds per call of `f`, mean over `reps` calls after one warm-up call.
fn time_ms(reps: u32, mut f: impl FnMut()) -> f64 {
    f();
    let t = std::time::Instant::now();
    for _ in 0..reps {
        f();
    }
    t.elapsed().as_secs_f64() * 1e3 / reps as f64
}

#[test]
#[ignore = "benchmark: cargo test --release --test vulkan_kernels -- --ignored --nocapture bench"]
fn bench_training_step_320x240() {
    let Some(g) = gpu() else { return };
    let (w, h) = (320u32, 240u32);
    let cam = camera(w, h, 288.0, [0.6, -2.4, 1.2]);
    let opts = RenderOptions::default();
    let cfg = AdamConfig::default();
    let lr = LearningRates::default();
    eprintln!("device: {}", g.ctx.info());
    for n in [5_000usize, 20_000] {
        let scene = random_scene(1000 + n as u64, n, 1.1, (-4.2, -3.0), 0.1);
        let target = render::render(&random_scene(2000 + n as u64, n, 1.1, (-4.2, -3.0), 0.1), &cam, &opts)
            .unwrap()
            .raster
            .image;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let v_image: Vec<f32> = (0..target.len()).map(|_| rng.gen_range(-1e-5..1e-5)).collect();
        // GPU: forward + backward (upload of v_image, 4-byte readback), then full train steps.
        let mut rr = VulkanRenderer::new(&g.ctx, &scene).unwrap();
        let gpu_fb = time_ms(5, || {
            rr.render(&cam, &opts).unwrap();
            rr.backward(&v_image).unwrap();
        });
        let mut stats = Vec::new();
        let gpu_step =
            time_ms(5, || stats.push(rr.train_step(&cam, &opts, &target, LAMBDA_DSSIM, &cfg, &lr).unwrap()));
        // CPU reference, same process (WHEAT_BENCH_GPU_ONLY=1 skips it, for kernel tuning).
        if std::env::var("WHEAT_BENCH_GPU_ONLY").as_deref() == Ok("1") {
            let stages: Vec<String> =
                stats.last().unwrap().timings.marks.iter().map(|(l, ms)| format!("{l} {ms:.1}")).collect();
            eprintln!(
                "N={n}: GPU forward+backward {gpu_fb:.1} ms, train step {gpu_step:.1} ms | {}",
                stages.join(", ")
            );
            continue;
        }
        let cpu_fb = time_ms(2, || {
            let f = render::render(&scene, &cam, &opts).unwrap();
            render::backward(&scene, &cam, &opts, &f, &v_image).unwrap();
        });
        let mut model = scene.clone();
        let mut adam = wheat3dgs::splat::adam::GaussianAdam::new(n, cfg, lr);
        let cpu_step = time_ms(2, || {
            let f = render::render(&model, &cam, &opts).unwrap();
            let l = loss::loss_and_grad(f.image(), &target, w, h, LAMBDA_DSSIM).unwrap();
            let gr = render::backward(&model, &cam, &opts, &f, &l.grad).unwrap();
            adam.step(&mut model, &gr).unwrap();
        });
        let last = stats.last().unwrap();
        let stages: Vec<String> = last.timings.marks.iter().map(|(l, ms)| format!("{l} {ms:.1}")).collect();
        eprintln!(
            "N={n} {w}x{h}: {} intersections | forward+backward: GPU {gpu_fb:.1} ms, CPU {cpu_fb:.1} ms ({:.1}x) | \
             train step (+loss, Adam): GPU {gpu_step:.1} ms = {:.2} steps/s, CPU {cpu_step:.1} ms ({:.1}x) | GPU stages (ms): {}",
            last.intersections,
            cpu_fb / gpu_fb,
            1e3 / gpu_step,
            cpu_step / gpu_step,
            stages.join(", ")
        );
        assert!(last.loss.is_finite());
    }
}

#[test]
fn densify_stats_match_cpu_add_view() {
    use wheat3dgs::splat::train::DensifyStats;
    use wheat3dgs::splat::vulkan::kernels::DeviceDensifyStats;
    let Some(g) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(101);
    let n = 3000;
    let (w, h) = (96u32, 80u32);
    // Start from non-zero statistics; a third of the Gaussians are invisible (radius 0).
    let mut want = DensifyStats {
        grad_accum: (0..n).map(|_| rng.gen_range(0.0..1e-2)).collect(),
        denom: (0..n).map(|_| rng.gen_range(0..5)).collect(),
        max_radii: (0..n).map(|_| rng.gen_range(0..30)).collect(),
    };
    let dev = DeviceDensifyStats::upload(&g.ctx, &want).unwrap();
    for _view in 0..3 {
        let v_means2d: Vec<f32> = (0..2 * n).map(|_| rng.gen_range(-1e-4..1e-4)).collect();
        let radii: Vec<u32> = (0..n).map(|i| if i % 3 == 0 { 0 } else { rng.gen_range(1..60) }).collect();
        let norms: Vec<f32> = {
            let gg =
                wheat3dgs::splat::model::GaussianGrads { means2d: v_means2d.clone(), ..Default::default() };
            gg.viewspace_grad_norms(w, h)
        };
        want.add_view(&norms, &radii);
        let dv = g.ctx.buffer_from("v_means2d", &v_means2d).unwrap();
        let dr = g.ctx.buffer_from("radii", &radii).unwrap();
        g.ctx.run(|r| g.k.densify_stats(r, &dv, &dr, w, h, &dev)).unwrap();
    }
    let got = dev.download(&g.ctx).unwrap();
    // Counts exact; the norm sums 1e-6 relative (sqrt and the square may round differently).
    assert_eq!(got.denom, want.denom);
    assert_eq!(got.max_radii, want.max_radii);
    assert_close("grad_accum", &got.grad_accum, &want.grad_accum, 1e-6, 1e-12);
}

/// A perturbed copy of `truth` (positions +-3 cm, SH DC +-0.5) and the target image of `truth`.
fn perturbed_scene(seed: u64, n: usize, cam: &SplatCamera, opts: &RenderOptions) -> (Gaussians, Vec<f32>) {
    let truth = random_scene(seed, n, 0.6, (-3.5, -2.5), 0.1);
    let target = render::render(&truth, cam, opts).unwrap().raster.image;
    let mut start = truth.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
    for v in start.positions.iter_mut() {
        *v += rng.gen_range(-0.03..0.03);
    }
    for v in start.sh.iter_mut().step_by(3) {
        *v += rng.gen_range(-0.5..0.5);
    }
    (start, target)
}

#[test]
fn vulkan_backend_step_matches_the_cpu_backend() {
    use wheat3dgs::splat::train::{Backend, CpuBackend, VulkanBackend};
    let Some(g) = gpu() else { return };
    let (w, h) = (80u32, 64u32);
    let cam = camera(w, h, 70.0, [0.6, -2.4, 1.2]);
    let opts = RenderOptions { sh_degree: 1, ..Default::default() };
    let (start, target) = perturbed_scene(111, 800, &cam, &opts);
    let adam = AdamConfig::default();
    let lr = LearningRates { position: 1e-3, ..Default::default() };
    let mut cpu = CpuBackend::new(start.clone(), adam).unwrap();
    let mut vk = VulkanBackend::new(&g.ctx, start.clone(), adam).unwrap();
    assert_eq!((vk.name(), vk.len()), ("vulkan", 800));
    // Gradients of the fused step without the update (a densification step) against the CPU.
    let l_vk = vk.train_step(&cam, &opts, &target, LAMBDA_DSSIM, None).unwrap();
    let f = render::render(&start, &cam, &opts).unwrap();
    let l = loss::loss_and_grad(f.image(), &target, w, h, LAMBDA_DSSIM).unwrap();
    let gw = render::backward(&start, &cam, &opts, &f, &l.grad).unwrap();
    // Loss 1e-4 relative; gradients as the renderer test: 1e-3 relative + 1e-3 of each
    // buffer's largest magnitude on all but 0.5 % of the values.
    assert!((l_vk - l.loss).abs() <= 1e-4 * l.loss, "loss {l_vk} vs {}", l.loss);
    let gg = vk.renderer().grads().unwrap();
    for (name, a, b) in [
        ("positions", &gg.positions, &gw.positions),
        ("log_scales", &gg.log_scales, &gw.log_scales),
        ("rotations", &gg.rotations, &gw.rotations),
        ("opacity_logits", &gg.opacity_logits, &gw.opacity_logits),
        ("sh", &gg.sh, &gw.sh),
        ("means2d", &gg.means2d, &gw.means2d),
    ] {
        assert_grads_close(name, a, b);
    }
    // The statistics of that view: visibility identical on all but 0.5 %, norms as gradients.
    let (sv, sc) = (vk.stats().unwrap().into_owned(), {
        cpu.train_step(&cam, &opts, &target, LAMBDA_DSSIM, None).unwrap();
        cpu.stats().unwrap().into_owned()
    });
    let flips = sv.denom.iter().zip(&sc.denom).filter(|(a, b)| a != b).count();
    assert!(flips as f64 <= 5e-3 * 800.0, "{flips} visibility flips");
    let scale = sc.grad_accum.iter().fold(0.0f32, |m, v| m.max(*v));
    let bad = sv
        .grad_accum
        .iter()
        .zip(&sc.grad_accum)
        .filter(|(a, b)| (*a - *b).abs() > 1e-3 * b.abs() + 1e-3 * scale)
        .count();
    assert!(bad as f64 <= 5e-3 * 800.0, "grad_accum: {bad} outside tolerance");
    // One full step each from the same start: the first Adam update moves every element with
    // a clear gradient by ~lr in the gradient's direction, so where the CPU gradient exceeds
    // 1 % of its buffer's largest, the updated parameters agree to 1e-3 lr + 1e-6 |p|.
    let mut cpu = CpuBackend::new(start.clone(), adam).unwrap();
    let mut vk = VulkanBackend::new(&g.ctx, start.clone(), adam).unwrap();
    cpu.train_step(&cam, &opts, &target, LAMBDA_DSSIM, Some(&lr)).unwrap();
    vk.train_step(&cam, &opts, &target, LAMBDA_DSSIM, Some(&lr)).unwrap();
    let (pc, pv) = (cpu.gaussians().unwrap().into_owned(), vk.gaussians().unwrap().into_owned());
    let mut moved = 0usize;
    for (name, a, b, grad, rate) in [
        ("positions", &pv.positions, &pc.positions, &gw.positions, lr.position),
        ("log_scales", &pv.log_scales, &pc.log_scales, &gw.log_scales, lr.scaling),
        ("rotations", &pv.rotations, &pc.rotations, &gw.rotations, lr.rotation),
        ("opacity_logits", &pv.opacity_logits, &pc.opacity_logits, &gw.opacity_logits, lr.opacity),
    ] {
        let scale = max_abs(grad);
        for i in 0..b.len() {
            if grad[i].abs() > 1e-2 * scale && b[i].is_finite() {
                moved += 1;
                let tol = 1e-3 * rate + 1e-6 * b[i].abs();
                assert!(
                    (a[i] - b[i]).abs() <= tol,
                    "{name}[{i}]: GPU {} vs CPU {} (start {})",
                    a[i],
                    b[i],
                    grad[i]
                );
            }
        }
    }
    assert!(moved > 500, "only {moved} elements had a clear gradient");
    assert!(vk.step(&lr).is_err(), "a second step without gradients is refused");
    assert!(vk.memory_bytes() > 0);
}

#[test]
fn head_weighted_step_matches_the_cpu_backend_and_scales_masked_pixels() {
    use std::sync::Arc;
    use wheat3dgs::splat::train::weights::{HeadMask, PixelWeights};
    use wheat3dgs::splat::train::{Backend, CpuBackend, VulkanBackend};
    let Some(g) = gpu() else { return };
    let (w, h) = (80u32, 64u32);
    let cam = camera(w, h, 70.0, [0.6, -2.4, 1.2]);
    let opts = RenderOptions { sh_degree: 1, ..Default::default() };
    let (start, target) = perturbed_scene(112, 800, &cam, &opts);
    // A seeded random mask over a quarter of the pixels (a word boundary straddles each row).
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut mask = HeadMask { width: w, height: h, bits: vec![0; (w * h).div_ceil(32) as usize] };
    for word in mask.bits.iter_mut() {
        *word = rng.gen::<u32>() & rng.gen::<u32>();
    }
    let weights = PixelWeights { mask: Arc::new(mask), weight: 4.0 };
    let adam = AdamConfig::default();
    let mut cpu = CpuBackend::new(start.clone(), adam).unwrap();
    let mut vk = VulkanBackend::new(&g.ctx, start.clone(), adam).unwrap();
    cpu.set_pixel_weights(Some(weights.clone()));
    vk.set_pixel_weights(Some(weights.clone()));
    let l_vk = vk.train_step(&cam, &opts, &target, LAMBDA_DSSIM, None).unwrap();
    let l_cpu = cpu.train_step(&cam, &opts, &target, LAMBDA_DSSIM, None).unwrap();
    // The reported loss stays the unweighted one (1e-4 relative).
    assert!((l_vk - l_cpu).abs() <= 1e-4 * l_cpu, "loss {l_vk} vs {l_cpu}");
    // Reference: the CPU backward of the unweighted loss gradient with masked pixels x 4.
    let f = render::render(&start, &cam, &opts).unwrap();
    let mut l = loss::loss_and_grad(f.image(), &target, w, h, LAMBDA_DSSIM).unwrap();
    let unweighted = render::backward(&start, &cam, &opts, &f, &l.grad).unwrap();
    wheat3dgs::splat::train::weights::apply(&mut l.grad, &weights);
    let gw = render::backward(&start, &cam, &opts, &f, &l.grad).unwrap();
    assert_ne!(gw.positions, unweighted.positions, "the weighting must change the gradients");
    let gg = vk.renderer().grads().unwrap();
    // Same tolerance as the unweighted step test: 1e-3 relative + 1e-3 of the buffer's largest
    // magnitude on all but 0.5 % of the values.
    for (name, a, b) in [
        ("positions", &gg.positions, &gw.positions),
        ("opacity_logits", &gg.opacity_logits, &gw.opacity_logits),
        ("sh", &gg.sh, &gw.sh),
        ("means2d", &gg.means2d, &gw.means2d),
    ] {
        assert_grads_close(name, a, b);
    }
    // A mask of another size than the camera is refused, not read out of bounds.
    vk.set_pixel_weights(Some(PixelWeights { mask: Arc::new(HeadMask::empty(w, h + 1)), weight: 2.0 }));
    assert!(vk.train_step(&cam, &opts, &target, LAMBDA_DSSIM, None).is_err());
}

#[test]
fn vulkan_backend_replace_and_opacity_reset_keep_the_optimiser_state() {
    use wheat3dgs::splat::train::{Backend, VulkanBackend};
    let Some(g) = gpu() else { return };
    let (w, h) = (64u32, 48u32);
    let cam = camera(w, h, 60.0, [0.6, -2.4, 1.2]);
    let opts = RenderOptions::default();
    let (start, target) = perturbed_scene(121, 500, &cam, &opts);
    let lr = LearningRates::default();
    let mut vk = VulkanBackend::new(&g.ctx, start, AdamConfig::default()).unwrap();
    for _ in 0..3 {
        vk.train_step(&cam, &opts, &target, LAMBDA_DSSIM, Some(&lr)).unwrap();
    }
    assert_eq!(vk.stats().unwrap().denom.iter().max(), Some(&3));
    // Keep every other Gaussian, duplicate Gaussian 7 and add two new ones.
    let old = vk.gaussians().unwrap().into_owned();
    let mut sources: Vec<Option<u32>> = (0..500u32).step_by(2).map(Some).collect();
    sources.extend([Some(7), None, None]);
    let keep: Vec<u32> = sources.iter().map(|s| s.unwrap_or(0)).collect();
    let model = old.gather(&keep);
    let before: Vec<AdamState> = [ParamGroup::Positions, ParamGroup::Sh]
        .iter()
        .map(|&p| vk.renderer().adam_state(p).unwrap())
        .collect();
    vk.replace(model.clone(), &sources).unwrap();
    assert_eq!(vk.len(), 253);
    let bits = |g: &Gaussians| -> Vec<u32> {
        [&g.positions, &g.log_scales, &g.rotations, &g.opacity_logits, &g.sh]
            .iter()
            .flat_map(|v| v.iter().map(|x| x.to_bits()))
            .collect()
    };
    assert!(bits(&vk.gaussians().unwrap()) == bits(&model), "the replaced model is on the device");
    for (k, (group, per)) in [(ParamGroup::Positions, 3usize), (ParamGroup::Sh, SH_STRIDE)].iter().enumerate()
    {
        let got = vk.renderer().adam_state(*group).unwrap();
        assert_eq!(got, before[k].gather(&sources, *per), "{group:?} moments after replace");
    }
    assert!(vk.stats().unwrap().denom.iter().all(|&d| d == 0), "statistics restart at zero");
    assert!(vk.replace(model.clone(), &sources[1..]).is_err());
    let mut bad = sources.clone();
    bad[0] = Some(253);
    assert!(vk.replace(model.clone(), &bad).is_err(), "source past the old model");
    // Training continues, then the opacity reset caps opacities at 0.01 as the CPU rule.
    vk.train_step(&cam, &opts, &target, LAMBDA_DSSIM, Some(&lr)).unwrap();
    let pre = vk.gaussians().unwrap().into_owned();
    vk.reset_opacity(0.01).unwrap();
    let post = vk.gaussians().unwrap().into_owned();
    let cap = wheat3dgs::splat::model::inverse_sigmoid(0.01);
    for (a, b) in post.opacity_logits.iter().zip(&pre.opacity_logits) {
        let want = if wheat3dgs::splat::model::sigmoid(*b) > 0.01 { cap } else { *b };
        assert_eq!(a.to_bits(), want.to_bits());
    }
    let st = vk.renderer().adam_state(ParamGroup::OpacityLogits).unwrap();
    assert!(st.m.iter().chain(&st.v).all(|&x| x == 0.0), "opacity moments zeroed");
    assert!(vk.renderer().adam_state(ParamGroup::Positions).unwrap().v.iter().any(|&v| v > 0.0));
}
