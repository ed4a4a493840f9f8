//! Trainer tests on a small hand-made dataset: 12 cameras on a ring (11 and 12 held out) around
//! a few dozen coloured Gaussians, images rendered by the CPU renderer itself.

use std::borrow::Cow;
use std::path::Path;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::adam::{LearningRates, ParamGroup};
use crate::model::{inverse_sigmoid, Gaussian};
use crate::render::render;
use wheat3dgs_core::geometry::colmap::Point3D;
use wheat3dgs_core::geometry::{view_name, Intrinsics, Pose, View};
use wheat3dgs_core::store::dataset::DatasetWriter;
use wheat3dgs_core::store::plot::{Bounds, PlotInfo, RowInfo};

const W: u32 = 40;
const H: u32 = 30;

/// The scene the images show: 30 Gaussians in a 0.3 m cube at the origin.
fn truth() -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut g = Gaussians::default();
    for _ in 0..30 {
        let mut gi = Gaussian {
            position: [0; 3].map(|_| rng.gen_range(-0.15..0.15)),
            log_scale: [0; 3].map(|_| rng.gen_range(0.02f32..0.05).ln()),
            opacity_logit: inverse_sigmoid(0.9),
            ..Gaussian::default()
        };
        for c in 0..3 {
            gi.sh[c] = crate::sh::rgb_to_sh_dc(rng.gen_range(0.1..0.9));
        }
        g.push(&gi);
    }
    g
}

fn views() -> Vec<View> {
    (1..=12)
        .map(|c| {
            let a = c as f64 * std::f64::consts::TAU / 12.0;
            let centre = Vector3::new(0.8 * a.cos(), 0.8 * a.sin(), 0.5);
            View {
                name: view_name(1, c),
                camera: c,
                position: 1,
                intrinsics: Intrinsics::from_hfov(W, H, 50.0),
                pose: Pose::look_at(centre, Vector3::zeros(), Vector3::z()),
            }
        })
        .collect()
}

/// Writes the dataset; `points`: whether `points3D` lists the (jittered) centres.
fn write_scene(dir: &Path, points: bool, plot: bool) {
    let g = truth();
    let w = DatasetWriter::create(dir).unwrap();
    let vs = views();
    let opts = RenderOptions { sh_degree: 0, ..RenderOptions::default() };
    for v in &vs {
        let r = render(&g, &SplatCamera::from_view(v).unwrap(), &opts).unwrap();
        let bytes: Vec<u8> = r.image().iter().map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
        w.write_image(&v.name, &image::RgbImage::from_raw(W, H, bytes).unwrap()).unwrap();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let pts: Vec<Point3D> = if points {
        (0..g.len())
            .map(|i| Point3D {
                id: i as u64 + 1,
                xyz: [0, 1, 2].map(|a| (g.positions[3 * i + a] + rng.gen_range(-0.02..0.02)) as f64),
                rgb: [128, 128, 128],
                error: 0.0,
            })
            .collect()
    } else {
        vec![]
    };
    w.write_cameras(&vs, &pts).unwrap();
    if plot {
        w.write_plot(&PlotInfo {
            plot_id: "test".into(),
            bounds: Bounds { min: [-0.2, -0.2, -0.2], max: [0.2, 0.2, 0.2] },
            rows: vec![RowInfo { index: 1, genotype: "G".into(), x_range: [-0.2, 0.2] }],
        })
        .unwrap();
    }
}

fn scene(points: bool, plot: bool) -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    write_scene(dir.path(), points, plot);
    let ds = Dataset::open(dir.path()).unwrap();
    (dir, ds)
}

fn trainer(ds: &Dataset, cfg: &TrainConfig) -> Trainer<CpuBackend> {
    let init = initial_gaussians(ds, cfg).unwrap();
    Trainer::new(ds.clone(), cfg.clone(), CpuBackend::new(init.gaussians, cfg.adam).unwrap()).unwrap()
}

#[test]
fn views_are_split_and_each_epoch_visits_every_training_view_once() {
    let (_d, ds) = scene(true, true);
    let cfg = TrainConfig::for_steps(30);
    let mut t = trainer(&ds, &cfg);
    assert_eq!(t.train_views(), &(0..10).collect::<Vec<_>>()[..]);
    assert_eq!(t.held_out_views(), &[10, 11]);
    let mut epochs = vec![vec![]; 3];
    t.run(|s| epochs[(s.step as usize - 1) / 10].push(s.view)).unwrap();
    for e in &mut epochs {
        e.sort();
        assert_eq!(*e, (0..10).collect::<Vec<_>>());
    }
}

#[test]
fn training_lowers_the_loss_and_raises_held_out_psnr() {
    // 300 steps from jittered grey points (mostly black background, so the initial model
    // already scores 20.4 dB). Measured: loss 0.145 (first epoch) -> 0.033 (last), held-out PSNR 20.4 -> 25.1 dB. Asserted with margin:
    // the loss halves, PSNR > 23 dB and at least 3 dB above the initial model's.
    let (_d, ds) = scene(true, true);
    let cfg = TrainConfig::for_steps(300);
    let mut t = trainer(&ds, &cfg);
    let psnr0: f32 = t.evaluate().unwrap().iter().map(|(q, _)| q.psnr).sum::<f32>() / 2.0;
    let mut losses = vec![];
    t.run(|s| losses.push(s.loss)).unwrap();
    let first: f32 = losses[..10].iter().sum::<f32>() / 10.0;
    let last = t.recent_loss();
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    let psnr: f32 = t.evaluate().unwrap().iter().map(|(q, _)| q.psnr).sum::<f32>() / 2.0;
    assert!(psnr > 23.0 && psnr > psnr0 + 3.0, "held-out PSNR {psnr0} -> {psnr}");
    assert!(t.densify_totals().rounds > 0);
}

#[test]
fn sh_degree_follows_the_compressed_schedule() {
    let (_d, ds) = scene(true, true);
    let mut cfg = TrainConfig::for_steps(40);
    cfg.sh_degree_interval = 10;
    let mut t = trainer(&ds, &cfg);
    let mut degrees = vec![];
    t.run(|s| degrees.push(s.sh_degree)).unwrap();
    let want: Vec<u32> = (1..=40).map(|s: u32| (s / 10).min(3)).collect();
    assert_eq!(degrees, want);
}

#[test]
fn opacity_reset_caps_opacities_and_zeroes_their_moments() {
    let (_d, ds) = scene(true, true);
    let mut cfg = TrainConfig::for_steps(20);
    cfg.densify = DensifyConfig {
        from_step: 100,
        until_step: 100,
        interval: 10,
        opacity_reset_interval: 7,
        ..cfg.densify
    };
    cfg.init_opacity = 0.5;
    let mut t = trainer(&ds, &cfg);
    for _ in 0..6 {
        assert!(!t.step().unwrap().opacity_reset);
    }
    let g = t.backend().gaussians().unwrap();
    assert!(g.opacity_logits.iter().all(|&l| sigmoid_of(l) > 0.3));
    drop(g);
    let s = t.step().unwrap();
    assert!(s.opacity_reset && s.densified.is_none());
    let g = t.backend().gaussians().unwrap();
    assert!(g.opacity_logits.iter().all(|&l| sigmoid_of(l) <= 0.01 + 1e-7));
    let st = t.backend().adam().state(ParamGroup::OpacityLogits);
    assert!(st.m.iter().chain(&st.v).all(|&v| v == 0.0));
    // Other groups keep their moments.
    assert!(t.backend().adam().state(ParamGroup::Positions).v.iter().any(|&v| v > 0.0));
    assert_eq!(t.densify_totals().opacity_resets, 1);
}

fn sigmoid_of(l: f32) -> f32 {
    crate::model::sigmoid(l)
}

#[test]
fn densification_steps_replace_the_optimiser_step_and_respect_the_budget() {
    let (_d, ds) = scene(true, true);
    let mut cfg = TrainConfig::for_steps(60);
    cfg.densify =
        DensifyConfig { from_step: 2, until_step: 60, interval: 4, grad_threshold: 0.0, ..cfg.densify };
    cfg.max_gaussians = Some(45);
    let mut t = trainer(&ds, &cfg);
    let mut rounds = 0;
    let mut max_n = 0;
    t.run(|s| {
        max_n = max_n.max(s.gaussians);
        if let Some(c) = s.densified {
            assert!(s.step > 2 && s.step < 60 && s.step % 4 == 0, "densified at {}", s.step);
            rounds += c.rounds;
        } else {
            assert!(s.step <= 2 || s.step >= 60 || s.step % 4 != 0, "no densification at {}", s.step);
        }
    })
    .unwrap();
    assert_eq!(rounds, 14);
    // Threshold 0: everything is a candidate, so the cap is reached and binds.
    assert_eq!(max_n, 45);
    assert!(t.densify_totals().over_budget > 0);
}

#[test]
fn initial_points_over_budget_are_subsampled() {
    let (_d, ds) = scene(true, true);
    let cfg = TrainConfig { max_gaussians: Some(12), ..TrainConfig::for_steps(10) };
    let init = initial_gaussians(&ds, &cfg).unwrap();
    assert_eq!((init.gaussians.len(), init.points_available, init.source), (12, 30, InitSource::Points3d));
    // A backend over budget is refused.
    let big = CpuBackend::new(Gaussians::with_len(13), cfg.adam).unwrap();
    let e = Trainer::new(ds, cfg, big).unwrap_err().to_string();
    assert_eq!(e, "13 initial Gaussians exceed the budget of 12");
}

#[test]
fn without_points_the_model_starts_random_inside_the_plot() {
    let (_d, ds) = scene(false, true);
    let cfg = TrainConfig { random_init_points: 500, ..TrainConfig::for_steps(10) };
    let init = initial_gaussians(&ds, &cfg).unwrap();
    assert_eq!((init.gaussians.len(), init.source), (500, InitSource::Random));
    assert!(init.gaussians.positions.iter().all(|&v| (-0.2..0.2).contains(&v)));
    assert_eq!(initial_gaussians(&ds, &cfg).unwrap(), init, "seeded");
    let other = initial_gaussians(&ds, &TrainConfig { seed: 1, ..cfg.clone() }).unwrap();
    assert_ne!(other.gaussians.positions, init.gaussians.positions);
    // Neither points nor plot bounds: a one-line error.
    let (_d2, bare) = scene(false, false);
    let e = initial_gaussians(&bare, &cfg).unwrap_err().to_string();
    assert!(e.ends_with("no plot.json bounds to draw random initial points in"), "{e}");
}

#[test]
fn all_views_held_out_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let w = DatasetWriter::create(dir.path()).unwrap();
    let vs: Vec<View> = views().into_iter().filter(|v| v.on_held_out_camera()).collect();
    for v in &vs {
        w.write_image(&v.name, &image::RgbImage::new(W, H)).unwrap();
    }
    let pts = vec![Point3D { id: 1, xyz: [0.0; 3], rgb: [0; 3], error: 0.0 }];
    w.write_cameras(&vs, &pts).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let cfg = TrainConfig::for_steps(5);
    let b = CpuBackend::new(initial_gaussians(&ds, &cfg).unwrap().gaussians, cfg.adam).unwrap();
    let e = Trainer::new(ds, cfg, b).unwrap_err().to_string();
    assert!(e.ends_with("no training views: all 2 views are held out (cameras 11 and 12)"), "{e}");
}

/// Wraps a backend and makes the render of step `poison_at` (1-based count of renders) NaN.
struct NanImage<B> {
    inner: B,
    renders: u64,
    poison_at: u64,
    buf: Vec<f32>,
}

impl<B: Backend> Backend for NanImage<B> {
    fn name(&self) -> &'static str {
        "nan-image"
    }
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn render(&mut self, cam: &SplatCamera, opts: &RenderOptions) -> Result<&[f32], BackendError> {
        self.renders += 1;
        self.buf = self.inner.render(cam, opts)?.to_vec();
        if self.renders == self.poison_at {
            self.buf[7] = f32::NAN;
        }
        Ok(&self.buf)
    }
    fn backward(&mut self, v: &[f32]) -> Result<(), BackendError> {
        self.inner.backward(v)
    }
    fn step(&mut self, lr: &LearningRates) -> Result<(), BackendError> {
        self.inner.step(lr)
    }
    fn set_pixel_weights(&mut self, w: Option<super::weights::PixelWeights>) {
        self.inner.set_pixel_weights(w)
    }
    fn pixel_weights(&self) -> Option<&super::weights::PixelWeights> {
        self.inner.pixel_weights()
    }
    fn gaussians(&self) -> Result<Cow<'_, Gaussians>, BackendError> {
        self.inner.gaussians()
    }
    fn stats(&self) -> Result<Cow<'_, DensifyStats>, BackendError> {
        self.inner.stats()
    }
    fn replace(&mut self, m: Gaussians, s: &[Option<u32>]) -> Result<(), BackendError> {
        self.inner.replace(m, s)
    }
    fn reset_opacity(&mut self, o: f32) -> Result<(), BackendError> {
        self.inner.reset_opacity(o)
    }
    fn memory_bytes(&self) -> u64 {
        self.inner.memory_bytes()
    }
}

#[test]
fn a_nan_loss_stops_training_naming_the_step() {
    let (_d, ds) = scene(true, true);
    let cfg = TrainConfig::for_steps(20);
    let init = initial_gaussians(&ds, &cfg).unwrap();
    let inner = CpuBackend::new(init.gaussians, cfg.adam).unwrap();
    let b = NanImage { inner, renders: 0, poison_at: 9, buf: vec![] };
    let mut t = Trainer::new(ds, cfg, b).unwrap();
    let e = t.run(|_| {}).unwrap_err();
    assert!(matches!(e, TrainError::Diverged { step: 9, .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.starts_with("training diverged at step 9: the loss is NaN (view p1_c"), "{msg}");
}

#[test]
fn a_nan_parameter_is_caught_at_the_next_check_and_before_saving() {
    let (_d, ds) = scene(true, true);
    let mut cfg = TrainConfig::for_steps(30);
    cfg.densify.interval = 10;
    let mut t = trainer(&ds, &cfg);
    for _ in 0..3 {
        t.step().unwrap();
    }
    // A NaN parameter is culled by the renderer, so the loss stays finite...
    t.backend_mut().model_mut().log_scales[3 * 4 + 1] = f32::NAN;
    for _ in 3..9 {
        assert!(t.step().unwrap().loss.is_finite());
    }
    // ... until the check at the next multiple of the interval.
    let e = t.step().unwrap_err().to_string();
    assert_eq!(e, "training diverged at step 10: parameter `log_scales` of Gaussian 4 is NaN");

    // Without a check during training (interval past the end), saving refuses the model.
    let out = tempfile::tempdir().unwrap();
    cfg.densify.interval = 1_000;
    let mut t = trainer(&ds, &cfg);
    t.backend_mut().model_mut().positions[0] = f32::INFINITY;
    let e = train_and_write(t, InitSource::Points3d, out.path(), Instant::now(), None, |_| {}).unwrap_err();
    assert_eq!(e.to_string(), "training diverged at step 30: parameter `positions` of Gaussian 0 is inf");
    assert!(!out.path().join("gaussians.ply").exists());
}

#[test]
fn backend_refuses_out_of_order_use() {
    let mut b = CpuBackend::new(Gaussians::with_len(2), Default::default()).unwrap();
    assert_eq!(b.step(&LearningRates::default()).unwrap_err(), BackendError::Order("step without gradients"));
    assert_eq!(b.backward(&[0.0; 3]).unwrap_err(), BackendError::Order("backward before render"));
    let e = b.replace(Gaussians::with_len(3), &[Some(0), None]).unwrap_err().to_string();
    assert!(e.contains("`sources` has 2 floats, expected 3"), "{e}");
    assert!(b.replace(Gaussians::with_len(1), &[Some(5)]).is_err());
    b.replace(Gaussians::with_len(3), &[Some(1), None, Some(0)]).unwrap();
    assert_eq!(b.len(), 3);
    assert_eq!(b.stats().unwrap().len(), 3);
}

#[test]
fn backend_kind_parses_cpu_vulkan_and_auto_only() {
    assert_eq!("cpu".parse::<BackendKind>().unwrap(), BackendKind::Cpu);
    assert_eq!(" CPU ".parse::<BackendKind>().unwrap(), BackendKind::Cpu);
    assert_eq!("Vulkan".parse::<BackendKind>().unwrap(), BackendKind::Vulkan);
    assert_eq!("auto".parse::<BackendKind>().unwrap(), BackendKind::Auto);
    let e = "cuda".parse::<BackendKind>().unwrap_err().to_string();
    assert_eq!(e, "unknown backend \"cuda\": expected one of: cpu, vulkan, auto");
}

#[test]
fn metrics_from_before_the_driver_and_the_fallback_still_read() {
    // A train/metrics.json of an earlier build: no `driver`, no `gpu_fallback`.
    let m = TrainMetrics {
        backend: "vulkan".into(),
        device: Some("llvmpipe".into()),
        driver: Some("llvmpipe Mesa".into()),
        gpu_fallback: None,
        ..serde_json::from_value(sample_metrics_json()).unwrap()
    };
    let mut v = serde_json::to_value(&m).unwrap();
    assert!(v.get("gpu_fallback").is_none(), "absent unless a device was lost: {v}");
    v.as_object_mut().unwrap().remove("driver");
    let old: TrainMetrics = serde_json::from_value(v).unwrap();
    assert_eq!((old.driver, old.gpu_fallback), (None, None));
    let lost = TrainMetrics {
        gpu_fallback: Some(GpuFallback { device: "NVIDIA".into(), step: 12, error: "lost".into() }),
        ..m
    };
    let back: TrainMetrics = serde_json::from_slice(&serde_json::to_vec(&lost).unwrap()).unwrap();
    assert_eq!((back.gpu_fallback, back.driver), (lost.gpu_fallback, lost.driver));
}

/// A whole `metrics.json` document as the CPU backend writes it.
fn sample_metrics_json() -> serde_json::Value {
    let (_d, ds) = scene(true, true);
    let out = tempfile::tempdir().unwrap();
    let m = train(&ds.root, out.path(), &TrainConfig::for_steps(2), BackendKind::Cpu, |_| {}).unwrap();
    serde_json::to_value(m).unwrap()
}

#[test]
fn outputs_are_written_and_the_ply_is_deterministic() {
    let (_d, ds) = scene(true, true);
    let cfg = TrainConfig::for_steps(40);
    let mut plys = vec![];
    for _ in 0..2 {
        let out = tempfile::tempdir().unwrap();
        let m = train(&ds.root, out.path(), &cfg, BackendKind::Cpu, |_| {}).unwrap();
        assert_eq!((m.steps, m.backend.as_str(), m.held_out.len()), (40, "cpu", 2));
        assert!(m.psnr.unwrap().is_finite() && m.final_loss.is_finite());
        for v in ["p1_c11", "p1_c12"] {
            let img = image::open(out.path().join(format!("renders/{v}.png"))).unwrap();
            assert_eq!((img.width(), img.height()), (W, H));
        }
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.path().join("metrics.json")).unwrap()).unwrap();
        assert_eq!(json["gaussians"].as_u64().unwrap() as usize, m.gaussians);
        plys.push(std::fs::read(out.path().join("gaussians.ply")).unwrap());
    }
    assert_eq!(plys[0], plys[1]);
}
