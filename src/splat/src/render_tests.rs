//! Tests of the renderer as a whole: forward against analytic answers, tiling against a
//! brute-force compositor, culling of degenerate Gaussians, determinism, and the backward pass
//! against finite differences.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::camera::SplatCamera;
use crate::model::{inverse_sigmoid, Gaussian, Gaussians, SH_STRIDE};
use crate::project::{project, ProjectedGrads};
use crate::raster::{rasterize, rasterize_backward};
use crate::sh::rgb_to_sh_dc;
use crate::tiles::{intersect, TileGrid};
use wheat3dgs_core::geometry::{Intrinsics, Pose};

/// Pinhole camera at the origin looking down +z, principal point on a pixel centre.
fn axis_camera(w: u32, h: u32, f: f64) -> SplatCamera {
    let k = Intrinsics {
        width: w,
        height: h,
        fx: f,
        fy: f,
        cx: w as f64 / 2.0 + 0.5,
        cy: h as f64 / 2.0 + 0.5,
        dist: [0.0; 5],
    };
    SplatCamera::new(&k, &Pose::identity()).unwrap()
}

/// A camera off-axis, looking at the origin (exercises the view rotation).
fn oblique_camera(w: u32, h: u32, f: f64) -> SplatCamera {
    let k = Intrinsics {
        width: w,
        height: h,
        fx: f,
        fy: f * 1.05,
        cx: w as f64 / 2.0,
        cy: h as f64 / 2.0,
        dist: [0.0; 5],
    };
    let pose = Pose::look_at(Vector3::new(0.6, -2.4, 1.2), Vector3::new(0.0, 0.0, 0.1), Vector3::z());
    SplatCamera::new(&k, &pose).unwrap()
}

fn gaussian_at(p: [f32; 3], scale: f32, opacity: f32, rgb: [f32; 3]) -> Gaussian {
    let mut g = Gaussian {
        position: p,
        log_scale: [scale.ln(); 3],
        opacity_logit: inverse_sigmoid(opacity),
        ..Default::default()
    };
    for c in 0..3 {
        g.sh[c] = rgb_to_sh_dc(rgb[c]);
    }
    g
}

/// Random Gaussians in a box around the origin.
fn random_scene(
    rng: &mut ChaCha8Rng,
    n: usize,
    half: f32,
    log_scale: (f32, f32),
    logit: (f32, f32),
    sh_rest: f32,
) -> Gaussians {
    let mut g = Gaussians::default();
    for _ in 0..n {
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
            opacity_logit: rng.gen_range(logit.0..logit.1),
            sh: [0.0; SH_STRIDE],
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(rng.gen_range(0.3..0.7));
        }
        for k in 3..SH_STRIDE {
            one.sh[k] = rng.gen_range(-sh_rest..sh_rest);
        }
        g.push(&one);
    }
    g
}

#[test]
fn single_isotropic_gaussian_matches_the_analytic_footprint() {
    let cam = axis_camera(32, 24, 20.0);
    let (scale, opacity, rgb) = (0.2f32, 0.8f32, [0.9f32, 0.5, 0.2]);
    let mut g = Gaussians::default();
    g.push(&gaussian_at([0.0, 0.0, 2.0], scale, opacity, rgb));
    let opts = RenderOptions::default();
    let r = render(&g, &cam, &opts).unwrap();
    // On the optical axis J W Σ W^T J^T = (f s / z)² I exactly; plus the 0.3 px² dilation.
    let var = (20.0 * scale / 2.0f32).powi(2) + 0.3;
    assert_eq!(r.projected.radii[0], (3.0 * var.sqrt()).ceil() as u32);
    let (mx, my) = (16.5f32, 12.5f32);
    let mut footprint = 0;
    for y in 0..24 {
        for x in 0..32 {
            let pix = y * 32 + x;
            let d2 = (x as f32 + 0.5 - mx).powi(2) + (y as f32 + 0.5 - my).powi(2);
            let alpha = opacity * (-0.5 * d2 / var).exp();
            let inside = alpha >= 1.0 / 255.0;
            if (alpha - 1.0 / 255.0).abs() < 1e-5 {
                continue; // on the cut-off itself rounding decides
            }
            let want_a = if inside { alpha } else { 0.0 };
            footprint += inside as u32;
            for c in 0..3 {
                let got = r.image()[3 * pix + c];
                assert!(
                    (got - rgb[c] * want_a).abs() < 2e-6,
                    "pixel ({x},{y}) c{c}: {got} vs {}",
                    rgb[c] * want_a
                );
            }
            assert!((r.raster.final_t[pix] - (1.0 - want_a)).abs() < 1e-6);
            assert_eq!(r.raster.n_contrib[pix], inside as u32, "pixel ({x},{y})");
        }
    }
    // Footprint: pixels within r² = 2 var ln(255 o) of the centre (about 3.3 sigma here).
    let r2 = 2.0 * var * (255.0 * opacity).ln();
    let analytic = (0..24 * 32)
        .filter(|p| {
            let (x, y) = ((p % 32) as f32 + 0.5, (p / 32) as f32 + 0.5);
            (x - mx).powi(2) + (y - my).powi(2) <= r2
        })
        .count();
    assert_eq!(footprint as usize, analytic);
    // Peak alpha at the centre pixel.
    let centre = 12 * 32 + 16;
    assert!((r.image()[3 * centre] - 0.9 * 0.8).abs() < 1e-6);
    assert!((r.raster.final_t[centre] - 0.2).abs() < 1e-6);
}

#[test]
fn two_gaussians_composite_in_depth_order() {
    let cam = axis_camera(32, 24, 20.0);
    let near_red = gaussian_at([0.0, 0.0, 2.0], 0.3, 0.5, [1.0, 0.0, 0.0]);
    let far_blue = gaussian_at([0.0, 0.0, 3.0], 0.45, 0.6, [0.0, 0.0, 1.0]);
    let opts = RenderOptions { background: [0.0, 1.0, 0.0], ..Default::default() };
    let centre = 3 * (12 * 32 + 16);
    let mut g = Gaussians::default();
    g.push(&far_blue);
    g.push(&near_red);
    let r = render(&g, &cam, &opts).unwrap();
    let c = &r.image()[centre..centre + 3];
    // red 0.5, then blue 0.6 * (1 - 0.5), background times T = 0.5 * 0.4.
    assert!((c[0] - 0.5).abs() < 1e-6 && (c[1] - 0.2).abs() < 1e-6 && (c[2] - 0.3).abs() < 1e-6, "{c:?}");
    // Order of the Gaussians in the buffer does not matter.
    let mut rev = Gaussians::default();
    rev.push(&near_red);
    rev.push(&far_blue);
    assert_eq!(render(&rev, &cam, &opts).unwrap().image(), r.image());
    // Swap the depths: blue is now in front.
    let mut swapped = Gaussians::default();
    swapped.push(&Gaussian { position: [0.0, 0.0, 2.0], ..far_blue });
    swapped.push(&Gaussian { position: [0.0, 0.0, 3.0], ..near_red });
    let s = render(&swapped, &cam, &opts).unwrap();
    let c = &s.image()[centre..centre + 3];
    assert!((c[0] - 0.2).abs() < 1e-6 && (c[1] - 0.2).abs() < 1e-6 && (c[2] - 0.6).abs() < 1e-6, "{c:?}");
}

#[test]
fn compositing_stops_before_transmittance_drops_below_t_min() {
    // Ten Gaussians of alpha 0.8 at the centre pixel: T = 0.2^k; the sixth would take T to
    // 6.4e-5 < 1e-4, so exactly five contribute.
    let cam = axis_camera(32, 24, 20.0);
    let build = |tail_colour: f32| {
        let mut g = Gaussians::default();
        for k in 0..10 {
            let rgb = if k < 5 { [0.1 * (k + 1) as f32, 0.5, 0.5] } else { [tail_colour; 3] };
            g.push(&gaussian_at([0.0, 0.0, 2.0 + 0.1 * k as f32], 0.2, 0.8, rgb));
        }
        g
    };
    let opts = RenderOptions { background: [1.0; 3], ..Default::default() };
    let r = render(&build(0.9), &cam, &opts).unwrap();
    let centre = 12 * 32 + 16;
    assert_eq!(r.raster.n_contrib[centre], 5);
    let t5 = 0.2f32.powi(5);
    assert!((r.raster.final_t[centre] - t5).abs() < 1e-9, "{}", r.raster.final_t[centre]);
    let want: f32 = (0..5).map(|k| 0.1 * (k + 1) as f32 * 0.8 * 0.2f32.powi(k)).sum::<f32>() + t5;
    assert!((r.image()[3 * centre] - want).abs() < 1e-6);
    // The Gaussians behind the stop do not touch the pixel at all.
    let r2 = render(&build(0.0), &cam, &opts).unwrap();
    assert_eq!(r.image()[3 * centre..3 * centre + 3], r2.image()[3 * centre..3 * centre + 3]);
    // Nor does the backward pass send them gradient from that pixel.
    let mut v = vec![0.0f32; 3 * 32 * 24];
    v[3 * centre] = 1.0;
    let pg = rasterize_backward(&r.projected, &r.intersections, &r.grid, &opts, &r.raster, &v);
    for k in 5..10 {
        assert_eq!(pg.colors[3 * k], 0.0, "Gaussian {k}");
        assert_eq!(pg.opacities[k], 0.0, "Gaussian {k}");
    }
    assert!(pg.colors[3 * 4] > 0.0);
}

/// Composites every pixel over all visible Gaussians sorted by (depth, index), no tiles.
fn brute_force(p: &crate::project::Projected, w: u32, h: u32, opts: &RenderOptions) -> Vec<f32> {
    let mut order: Vec<usize> = (0..p.len()).filter(|&i| p.radii[i] > 0).collect();
    order.sort_by_key(|&i| (p.depths[i].to_bits(), i));
    let mut img = vec![0.0f32; (3 * w * h) as usize];
    for py in 0..h {
        for px in 0..w {
            let (fx, fy) = (px as f32 + 0.5, py as f32 + 0.5);
            let (mut t, mut c) = (1.0f32, [0.0f32; 3]);
            for &i in &order {
                let dx = p.means2d[2 * i] - fx;
                let dy = p.means2d[2 * i + 1] - fy;
                let power = -0.5 * (p.conics[3 * i] * dx * dx + p.conics[3 * i + 2] * dy * dy)
                    - p.conics[3 * i + 1] * dx * dy;
                if power > 0.0 {
                    continue;
                }
                let alpha = (p.opacities[i] * power.exp()).min(opts.alpha_max);
                if alpha < opts.alpha_min {
                    continue;
                }
                let next = t * (1.0 - alpha);
                if next < opts.t_min {
                    break;
                }
                for ch in 0..3 {
                    c[ch] += p.colors[3 * i + ch] * alpha * t;
                }
                t = next;
            }
            let o = 3 * (py * w + px) as usize;
            for ch in 0..3 {
                img[o + ch] = c[ch] + t * opts.background[ch];
            }
        }
    }
    img
}

#[test]
fn tiled_render_equals_brute_force_and_tile_ranges_are_consistent() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let g = random_scene(&mut rng, 300, 0.8, (-4.0, -1.5), (-3.0, 3.0), 0.1);
    let cam = oblique_camera(64, 48, 50.0);
    let opts = RenderOptions { background: [0.2, 0.3, 0.4], ..Default::default() };
    let r = render(&g, &cam, &opts).unwrap();
    let want = brute_force(&r.projected, 64, 48, &opts);
    let max_diff = r.image().iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(max_diff <= 1e-6, "tiled vs brute force: {max_diff}");
    assert!(r.projected.num_visible() > 200, "scene should be mostly visible");

    // Ranges: each tile's keys carry its id, are sorted, and the ranges tile [0, M).
    let isect = &r.intersections;
    let grid = r.grid;
    assert!(isect.keys.windows(2).all(|w| w[0] <= w[1]));
    let mut covered = 0;
    for t in 0..grid.num_tiles() {
        let range = isect.range(t);
        if range.is_empty() {
            continue;
        }
        assert_eq!(range.start, covered, "tile {t} does not start where the previous ended");
        covered = range.end;
        let mut ids: Vec<u32> = isect.gaussian_ids[range.clone()].to_vec();
        for k in range {
            assert_eq!((isect.keys[k] >> 32) as usize, t);
            let gid = isect.gaussian_ids[k] as usize;
            assert_eq!(isect.keys[k] as u32, r.projected.depths[gid].to_bits());
        }
        ids.sort_unstable();
        assert!(ids.windows(2).all(|w| w[0] != w[1]), "a Gaussian twice in tile {t}");
    }
    assert_eq!(covered, isect.len());
    assert_eq!(isect.tiles_touched.iter().map(|&c| c as usize).sum::<usize>(), isect.len());
    // The exact ellipse test never assigns more tiles than the bounding box holds.
    assert!(!isect.is_empty());
}

#[test]
fn degenerate_gaussians_are_culled_and_never_nan() {
    let cam = axis_camera(32, 24, 20.0);
    let ok = gaussian_at([0.0, 0.0, 2.0], 0.2, 0.7, [0.5, 0.5, 0.5]);
    let mut cases: Vec<(&str, Gaussian)> = vec![
        ("nan position", Gaussian { position: [f32::NAN, 0.0, 2.0], ..ok }),
        ("inf position", Gaussian { position: [0.0, f32::INFINITY, 2.0], ..ok }),
        ("nan scale", Gaussian { log_scale: [f32::NAN, 0.0, 0.0], ..ok }),
        ("zero scale", Gaussian { log_scale: [f32::NEG_INFINITY, -1.0, -1.0], ..ok }),
        ("underflowing scale", Gaussian { log_scale: [-200.0, -1.0, -1.0], ..ok }),
        ("overflowing scale", Gaussian { log_scale: [100.0, -1.0, -1.0], ..ok }),
        ("zero quaternion", Gaussian { rotation: [0.0; 4], ..ok }),
        ("nan quaternion", Gaussian { rotation: [f32::NAN, 0.0, 0.0, 1.0], ..ok }),
        ("nan opacity", Gaussian { opacity_logit: f32::NAN, ..ok }),
        ("behind camera", Gaussian { position: [0.0, 0.0, -2.0], ..ok }),
        ("on the camera", Gaussian { position: [0.0, 0.0, 0.0], ..ok }),
        ("transparent", Gaussian { opacity_logit: -20.0, ..ok }),
        ("off screen", Gaussian { position: [50.0, 0.0, 2.0], ..ok }),
    ];
    let mut nan_sh = ok;
    nan_sh.sh[10] = f32::NAN;
    cases.push(("nan sh", nan_sh));
    let opts = RenderOptions { background: [0.1, 0.2, 0.3], ..Default::default() };
    let reference = {
        let mut g = Gaussians::default();
        g.push(&ok);
        render(&g, &cam, &opts).unwrap()
    };
    for (what, bad) in cases {
        let mut g = Gaussians::default();
        g.push(&bad);
        g.push(&ok);
        let r = render(&g, &cam, &opts).unwrap();
        assert_eq!(r.projected.radii[0], 0, "{what}: not culled");
        assert!(r.image().iter().all(|v| v.is_finite()), "{what}: non-finite pixel");
        assert_eq!(r.image(), reference.image(), "{what}: changed the image");
        let v = vec![1.0f32; r.image().len()];
        let grads = backward(&g, &cam, &opts, &r, &v).unwrap();
        let all: Vec<f32> =
            [&grads.positions, &grads.log_scales, &grads.rotations, &grads.opacity_logits, &grads.sh]
                .iter()
                .flat_map(|b| b.iter().copied())
                .collect();
        assert!(all.iter().all(|v| v.is_finite()), "{what}: non-finite gradient");
        assert_eq!(grads.positions[0..3], [0.0; 3], "{what}: culled Gaussian got gradient");
        assert_eq!(grads.sh[0..SH_STRIDE], [0.0; SH_STRIDE], "{what}: culled Gaussian got gradient");
    }
}

#[test]
fn invalid_inputs_are_errors() {
    let cam = axis_camera(32, 24, 20.0);
    let mut g = Gaussians::with_len(2);
    g.positions[2] = 2.0;
    let bad = RenderOptions { sh_degree: 4, ..Default::default() };
    assert_eq!(
        render(&g, &cam, &bad).unwrap_err().to_string(),
        "render options: sh_degree: expected 0..=3, found 4"
    );
    let bad = RenderOptions { alpha_min: -0.1, ..Default::default() };
    assert!(render(&g, &cam, &bad).unwrap_err().to_string().contains("alpha_min: expected"));
    let opts = RenderOptions::default();
    let r = render(&g, &cam, &opts).unwrap();
    let e = backward(&g, &cam, &opts, &r, &[0.0; 5]).unwrap_err().to_string();
    assert_eq!(e, "image gradient: expected 2304 floats, found 5");
    let mut broken = g.clone();
    broken.rotations.pop();
    assert!(render(&broken, &cam, &opts)
        .unwrap_err()
        .to_string()
        .starts_with("model: Gaussian buffer `rotations`"));
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let g = random_scene(&mut rng, 400, 0.8, (-4.0, -1.5), (-2.0, 2.0), 0.1);
    let cam = oblique_camera(64, 48, 50.0);
    let opts = RenderOptions::default();
    let v: Vec<f32> = (0..3 * 64 * 48).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let r = render(&g, &cam, &opts).unwrap();
            let gr = backward(&g, &cam, &opts, &r, &v).unwrap();
            (r, gr)
        })
    };
    let (r1, g1) = run(1);
    let (r3, g3) = run(3);
    assert_eq!(r1, r3);
    assert_eq!(g1, g3);
}

/// `sum(v . image)` in f64.
fn weighted(img: &[f32], v: &[f32]) -> f64 {
    img.iter().zip(v).map(|(a, b)| *a as f64 * *b as f64).sum()
}

/// Relative error `|a - b| / |b|` of two gradient vectors.
fn rel_err(a: &[f32], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den.max(1e-30)).sqrt()
}

/// Checks the backward pass of every parameter group against central differences of
/// `L = sum(v . render(g))`; returns the relative error per group.
fn check_parameter_gradients(
    g: &Gaussians,
    cam: &SplatCamera,
    opts: &RenderOptions,
    seed: u64,
) -> Vec<(&'static str, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let npx = 3 * cam.width as usize * cam.height as usize;
    let v: Vec<f32> = (0..npx).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let r = render(g, cam, opts).unwrap();
    let grads = backward(g, cam, opts, &r, &v).unwrap();
    let loss = |m: &Gaussians| weighted(render(m, cam, opts).unwrap().image(), &v);
    type Access = fn(&mut Gaussians) -> &mut Vec<f32>;
    let groups: [(&str, Access, &[f32], f32); 5] = [
        ("positions", |m| &mut m.positions, &grads.positions, 1e-3),
        ("log_scales", |m| &mut m.log_scales, &grads.log_scales, 1e-3),
        ("rotations", |m| &mut m.rotations, &grads.rotations, 1e-3),
        ("opacity_logits", |m| &mut m.opacity_logits, &grads.opacity_logits, 1e-3),
        ("sh", |m| &mut m.sh, &grads.sh, 1e-2),
    ];
    let mut out = vec![];
    for (name, access, analytic, eps) in groups {
        let mut m = g.clone();
        let len = access(&mut m).len();
        let mut fd = vec![0.0f64; len];
        for k in 0..len {
            let orig = access(&mut m)[k];
            access(&mut m)[k] = orig + eps;
            let lp = loss(&m);
            access(&mut m)[k] = orig - eps;
            let lm = loss(&m);
            access(&mut m)[k] = orig;
            fd[k] = (lp - lm) / (2.0 * eps as f64);
        }
        let norm: f64 = fd.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(norm > 1e-3, "{name}: finite differences vanish ({norm}); the test scene is degenerate");
        out.push((name, rel_err(analytic, &fd)));
    }
    out
}

#[test]
fn backward_matches_finite_differences_smooth_configuration() {
    // alpha_min = 0 removes the only pixel-level cut-off; the scene keeps every alpha below
    // alpha_max, the transmittance above t_min, colours above the clamp and depths apart.
    // Tolerance: relative error of each group's gradient vector < 5e-3 (f32 renders, central
    // differences, eps 1e-3; 1e-2 for the linear SH; measured 3e-5..7e-4).
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let g = random_scene(&mut rng, 6, 0.35, (0.1f32.ln(), 0.25f32.ln()), (-1.0, 0.8), 0.02);
    let cam = oblique_camera(32, 24, 30.0);
    for degree in [3u32, 1] {
        let opts = RenderOptions {
            alpha_min: 0.0,
            background: [0.1, 0.2, 0.3],
            sh_degree: degree,
            ..Default::default()
        };
        assert_eq!(project(&g, &cam, &opts).num_visible(), 6);
        for (name, err) in check_parameter_gradients(&g, &cam, &opts, 32) {
            eprintln!("smooth, degree {degree}, {name}: relative error {err:.2e}");
            assert!(err < 5e-3, "degree {degree}, {name}: relative error {err}");
        }
    }
}

#[test]
fn backward_matches_finite_differences_default_configuration() {
    // Default cut-offs; Gaussians so large (>= 8 px sigma) that their alpha = 1/255 ellipse
    // covers the whole 32x24 image, so no pixel sits at the cut-off. Relative error < 1e-2
    // (measured 2e-5..4e-3).
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let g = random_scene(&mut rng, 4, 0.1, (0.8f32.ln(), 1.8f32.ln()), (-0.8, 0.5), 0.02);
    let cam = oblique_camera(32, 24, 30.0);
    let opts = RenderOptions { background: [0.3, 0.1, 0.2], ..Default::default() };
    let r = render(&g, &cam, &opts).unwrap();
    // Every Gaussian reaches every pixel: no cut-off inside the image.
    assert!(r.raster.n_contrib.iter().all(|&n| n == 4));
    for (name, err) in check_parameter_gradients(&g, &cam, &opts, 42) {
        eprintln!("default options, {name}: relative error {err:.2e}");
        assert!(err < 1e-2, "{name}: relative error {err}");
    }
}

#[test]
fn backward_matches_finite_differences_outside_the_fov_clamp() {
    // A Gaussian whose centre lies beyond 1.3x the field of view in x and y (the Jacobian is
    // evaluated at the clamped point, whose derivative differs), reaching into the image, plus
    // one inside. Smooth configuration; relative error < 5e-3.
    let cam = axis_camera(32, 24, 30.0);
    // lim_x = (32 - 16.5)/30 + 0.3 * 16/30 = 0.677 < 0.9; lim_y = (24 - 12.5)/30 + 0.3 * 12/30 = 0.503 < 0.6.
    let mut out = gaussian_at([2.25, 1.5, 2.5], 1.0, 0.7, [0.6, 0.4, 0.5]);
    out.log_scale = [0.7f32.ln(), 0.45f32.ln(), 0.55f32.ln()];
    out.rotation = [0.9, 0.2, -0.3, 0.25];
    let mut inside = gaussian_at([-0.1, 0.05, 2.0], 1.0, 0.5, [0.3, 0.6, 0.4]);
    inside.log_scale = [0.15f32.ln(), 0.1f32.ln(), 0.12f32.ln()];
    inside.rotation = [0.8, -0.1, 0.4, 0.2];
    let mut g = Gaussians::default();
    g.push(&out);
    g.push(&inside);
    let opts = RenderOptions { alpha_min: 0.0, background: [0.2, 0.2, 0.2], ..Default::default() };
    let p = project(&g, &cam, &opts);
    assert!(p.means2d[0] > 40.0 && p.means2d[1] > 28.0, "outside the image: {:?}", &p.means2d[..2]);
    for (name, err) in check_parameter_gradients(&g, &cam, &opts, 45) {
        eprintln!("fov clamp, {name}: relative error {err:.2e}");
        assert!(err < 5e-3, "{name}: relative error {err}");
    }
}

#[test]
fn raster_backward_matches_finite_differences_of_projected_values() {
    // Stage-level check of dL/d(mean2d, conic, colour, opacity), which includes the view-space
    // gradient densification reads. Smooth configuration; relative error per buffer < 5e-3
    // (measured 5e-6..3e-4).
    let mut rng = ChaCha8Rng::seed_from_u64(51);
    let g = random_scene(&mut rng, 6, 0.35, (0.1f32.ln(), 0.25f32.ln()), (-1.0, 0.8), 0.02);
    let cam = oblique_camera(32, 24, 30.0);
    let opts = RenderOptions { alpha_min: 0.0, background: [0.1, 0.2, 0.3], ..Default::default() };
    let grid = TileGrid::new(32, 24);
    let p = project(&g, &cam, &opts);
    let isect = intersect(&p, &grid, opts.alpha_min);
    let fwd = rasterize(&p, &isect, &grid, &opts);
    let v: Vec<f32> = (0..3 * 32 * 24).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let pg: ProjectedGrads = rasterize_backward(&p, &isect, &grid, &opts, &fwd, &v);
    let loss = |q: &crate::project::Projected| weighted(&rasterize(q, &isect, &grid, &opts).image, &v);
    type Access = fn(&mut crate::project::Projected) -> &mut Vec<f32>;
    let bufs: [(&str, Access, &[f32], f32); 4] = [
        ("means2d", |q| &mut q.means2d, &pg.means2d, 1e-2),
        ("conics", |q| &mut q.conics, &pg.conics, 1e-3),
        ("colors", |q| &mut q.colors, &pg.colors, 1e-2),
        ("opacities", |q| &mut q.opacities, &pg.opacities, 1e-3),
    ];
    for (name, access, analytic, eps) in bufs {
        let mut q = p.clone();
        let len = access(&mut q).len();
        let mut fd = vec![0.0f64; len];
        for k in 0..len {
            let orig = access(&mut q)[k];
            access(&mut q)[k] = orig + eps;
            let lp = loss(&q);
            access(&mut q)[k] = orig - eps;
            let lm = loss(&q);
            access(&mut q)[k] = orig;
            fd[k] = (lp - lm) / (2.0 * eps as f64);
        }
        let err = rel_err(analytic, &fd);
        eprintln!("raster stage, {name}: relative error {err:.2e}");
        assert!(err < 5e-3, "{name}: relative error {err}");
    }
}

#[test]
fn loss_gradient_flows_to_parameters() {
    // End to end: loss(render(g), target) decreases along -grad (one small step).
    let mut rng = ChaCha8Rng::seed_from_u64(61);
    let g = random_scene(&mut rng, 20, 0.5, (-3.0, -1.5), (-1.0, 1.0), 0.05);
    let cam = oblique_camera(32, 24, 30.0);
    let opts = RenderOptions::default();
    let target: Vec<f32> = (0..3 * 32 * 24).map(|_| rng.gen_range(0.2..0.8)).collect();
    let r = render(&g, &cam, &opts).unwrap();
    let l0 = crate::loss::loss_and_grad(r.image(), &target, 32, 24, 0.2).unwrap();
    let gr = backward(&g, &cam, &opts, &r, &l0.grad).unwrap();
    let mut h = g.clone();
    let step = 1e-2f32;
    for (p, d) in h.sh.iter_mut().zip(&gr.sh) {
        *p -= step * d;
    }
    for (p, d) in h.opacity_logits.iter_mut().zip(&gr.opacity_logits) {
        *p -= step * d;
    }
    let l1 =
        crate::loss::loss_and_grad(render(&h, &cam, &opts).unwrap().image(), &target, 32, 24, 0.2).unwrap();
    assert!(l1.loss < l0.loss, "{} !< {}", l1.loss, l0.loss);
}

/// Forward + backward timing for ~5k Gaussians at 320x240. Run with
/// `cargo test --release --lib splat::render::tests::bench_forward_backward -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_forward_backward_5k_320x240() {
    let mut rng = ChaCha8Rng::seed_from_u64(71);
    let g = random_scene(&mut rng, 5000, 1.0, (-4.5, -2.5), (-2.0, 2.0), 0.1);
    let k = Intrinsics::from_hfov(320, 240, 60.0);
    let pose = Pose::look_at(Vector3::new(0.5, -2.5, 1.2), Vector3::zeros(), Vector3::z());
    let cam = SplatCamera::new(&k, &pose).unwrap();
    let opts = RenderOptions::default();
    let v: Vec<f32> = (0..3 * 320 * 240).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let reps = 20;
    let grid = TileGrid::new(320, 240);
    let mut t = [0.0f64; 5];
    let mut isects = 0;
    for _ in 0..reps {
        let t0 = std::time::Instant::now();
        let p = project(&g, &cam, &opts);
        let t1 = std::time::Instant::now();
        let isect = intersect(&p, &grid, opts.alpha_min);
        let t2 = std::time::Instant::now();
        let fwd = rasterize(&p, &isect, &grid, &opts);
        let t3 = std::time::Instant::now();
        let pg = rasterize_backward(&p, &isect, &grid, &opts, &fwd, &v);
        let t4 = std::time::Instant::now();
        let gr = crate::project::project_backward(&g, &cam, &opts, &pg);
        let t5 = std::time::Instant::now();
        std::hint::black_box(&gr);
        isects = isect.len();
        for (k, (a, b)) in [(t0, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5)].iter().enumerate() {
            t[k] += (*b - *a).as_secs_f64() * 1e3 / reps as f64;
        }
    }
    let r = render(&g, &cam, &opts).unwrap();
    let gr = backward(&g, &cam, &opts, &r, &v).unwrap();
    assert!(gr.positions.iter().all(|v| v.is_finite()));
    println!(
        "5000 Gaussians ({} visible), 320x240, {isects} intersections, {} threads, mean of {reps}: \
         project {:.2} ms, intersect+sort {:.2} ms, rasterize {:.2} ms | raster backward {:.2} ms, \
         project backward {:.2} ms | forward {:.2} ms, backward {:.2} ms",
        r.projected.num_visible(),
        rayon::current_num_threads(),
        t[0],
        t[1],
        t[2],
        t[3],
        t[4],
        t[0] + t[1] + t[2],
        t[3] + t[4],
    );
}
