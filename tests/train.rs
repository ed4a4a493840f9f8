//! `wheatd train` and the trainer on the simulator's `tiny` preset (36 views of 160x121, 5 400
//! sparse points): the loss falls and held-out views reach a stated PSNR, the Gaussian budget
//! holds, two runs give byte-identical PLY files, and the CLI writes its three outputs with
//! one-line errors for bad input.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use wheat3dgs::sim::Preset;
use wheat3dgs::splat::loss::psnr;
use wheat3dgs::splat::train::{
    images::to_f32, initial_gaussians, Backend, CpuBackend, TrainConfig, Trainer, VulkanBackend,
};
use wheat3dgs::splat::vulkan::{DeviceKind, DeviceSelector, VulkanContext};
use wheat3dgs::store::dataset::Dataset;
use wheat3dgs::store::masks::ViewMasks;

#[path = "files/mod.rs"]
mod files;

/// The tiny dataset (seed 1), generated once per test run into cargo's temp folder for
/// integration tests (rewritten each run; the simulator is byte-deterministic).
fn tiny() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join("train-tiny-seed1");
        wheat3dgs::sim::write_dataset(Preset::Tiny, 1, &p).unwrap();
        p
    })
}

fn trainer(cfg: &TrainConfig) -> Trainer<CpuBackend> {
    let ds = Dataset::open(tiny()).unwrap();
    let init = initial_gaussians(&ds, cfg).unwrap();
    Trainer::new(ds, cfg.clone(), CpuBackend::new(init.gaussians, cfg.adam).unwrap()).unwrap()
}

#[test]
fn training_on_tiny_lowers_the_loss_and_reaches_the_stated_held_out_psnr() {
    // 300 steps (2 densification rounds, no opacity reset since the schedule keeps one only
    // with densification to follow: 27.49 dB with the 3 resets of before). Measured on this
    // dataset (seed 1): held-out PSNR 28.33 dB, loss 0.231 (first epoch) -> 0.069 (last); a constant image of each
    // view's mean colour scores 23.70 dB. Asserted: PSNR >= 25 dB and >= 2 dB above the
    // constant image, and the last epoch's loss below 60 % of the first's.
    let cfg = TrainConfig { seed: 1, ..TrainConfig::for_steps(300) };
    let mut t = trainer(&cfg);
    let mut losses = vec![];
    t.run(|s| losses.push(s.loss)).unwrap();
    let first = losses[..30].iter().sum::<f32>() / 30.0;
    let last = t.recent_loss();
    assert!(last < 0.6 * first, "loss {first} -> {last}");
    let evals = t.evaluate().unwrap();
    assert_eq!(evals.len(), 6);
    let mean_psnr = evals.iter().map(|(q, _)| q.psnr).sum::<f32>() / 6.0;
    let ds = t.dataset().clone();
    let mut constant = 0.0;
    for (q, _) in &evals {
        let img = to_f32(&ds.load_image(&q.view).unwrap());
        let n = (img.len() / 3) as f32;
        let mean: Vec<f32> = (0..3).map(|c| img.iter().skip(c).step_by(3).sum::<f32>() / n).collect();
        let flat: Vec<f32> = (0..img.len()).map(|i| mean[i % 3]).collect();
        constant += psnr(&flat, &img, 160, 121).unwrap() / 6.0;
    }
    eprintln!(
        "held-out PSNR {mean_psnr:.2} dB (constant colour {constant:.2} dB), loss {first:.4} -> {last:.4}"
    );
    assert!(mean_psnr >= 25.0 && mean_psnr >= constant + 2.0, "PSNR {mean_psnr} (constant {constant})");
}

/// Guards issue 18 (4): a run of any length ends better than its first step. A 20-step run
/// once reset opacity three times (the compressed reset interval was 4 steps) and ended at
/// held-out PSNR 7.60 against 10.69 after one step; the compressed schedule now resets only
/// with densification rounds to follow (`MIN_ROUNDS_PER_RESET`). Asserted for 5 to 300 steps:
/// held-out PSNR above the 1-step run's, and the last epoch's mean loss below the first step's.
#[test]
fn short_runs_end_better_than_their_first_step() {
    let run = |steps: u64| {
        let cfg = TrainConfig { seed: 1, ..TrainConfig::for_steps(steps) };
        let mut t = trainer(&cfg);
        let mut first = None;
        t.run(|s| {
            first.get_or_insert(s.loss);
        })
        .unwrap();
        let evals = t.evaluate().unwrap();
        let psnr = evals.iter().map(|(q, _)| q.psnr).sum::<f32>() / evals.len() as f32;
        (psnr, first.unwrap(), t.recent_loss(), t.densify_totals().opacity_resets)
    };
    let (psnr_1, loss_1, _, _) = run(1);
    for steps in [5, 20, 50, 300] {
        let (psnr, _, recent, resets) = run(steps);
        eprintln!("{steps} steps: held-out PSNR {psnr:.2} dB (1 step: {psnr_1:.2}), loss {loss_1:.4} -> {recent:.4}, {resets} opacity resets");
        assert!(psnr > psnr_1, "{steps} steps: PSNR {psnr} not above 1 step's {psnr_1}");
        assert!(recent < loss_1, "{steps} steps: loss {recent} not below the first step's {loss_1}");
    }
}

/// `false` (with a note) when `WHEAT_SKIP_VULKAN=1`, as in `tests/vulkan_kernels.rs`.
fn vulkan_wanted() -> bool {
    if std::env::var("WHEAT_SKIP_VULKAN").as_deref() == Ok("1") {
        eprintln!("note: WHEAT_SKIP_VULKAN=1, skipping this Vulkan training test");
        return false;
    }
    true
}

#[test]
fn vulkan_training_on_tiny_lowers_the_loss_and_reaches_the_stated_held_out_psnr() {
    // The CPU test's run (300 steps, seed 1) on the Vulkan backend (lavapipe in CI): the same
    // thresholds. Measured on lavapipe: held-out PSNR 28.30 dB, loss 0.2311 -> 0.0698, 14 498
    // Gaussians (CPU: 28.33 dB, 0.231 -> 0.069; they differ by float summation order only).
    if !vulkan_wanted() {
        return;
    }
    let cfg = TrainConfig { seed: 1, ..TrainConfig::for_steps(300) };
    let ds = Dataset::open(tiny()).unwrap();
    let init = initial_gaussians(&ds, &cfg).unwrap();
    let ctx = VulkanContext::new(&DeviceSelector::Auto).expect("a Vulkan device (lavapipe) for this test");
    let b = VulkanBackend::new(&ctx, init.gaussians, cfg.adam).unwrap();
    let mut t = Trainer::new(ds, cfg.clone(), b).unwrap();
    let mut losses = vec![];
    t.run(|s| losses.push(s.loss)).unwrap();
    let first = losses[..30].iter().sum::<f32>() / 30.0;
    let last = t.recent_loss();
    assert!(t.densify_totals().rounds == 2, "{:?}", t.densify_totals());
    let evals = t.evaluate().unwrap();
    let mean_psnr = evals.iter().map(|(q, _)| q.psnr).sum::<f32>() / evals.len() as f32;
    eprintln!(
        "vulkan: held-out PSNR {mean_psnr:.2} dB, loss {first:.4} -> {last:.4}, {} Gaussians",
        t.backend().len()
    );
    assert!(last < 0.6 * first, "loss {first} -> {last}");
    assert!(mean_psnr >= 25.0, "PSNR {mean_psnr}");
}

#[test]
fn cli_trains_with_the_vulkan_backend() {
    if !vulkan_wanted() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("vk");
    let o = wheatd(&[
        "train",
        tiny().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "20",
        "--backend",
        "vulkan",
        "--device",
        "auto",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["backend"], "vulkan");
    assert!(m["device"].as_str().is_some_and(|d| !d.is_empty()), "{m}");
    assert!(m["peak_backend_bytes"].as_u64().unwrap() > 0 && m["psnr"].as_f64().unwrap() > 0.0);
    assert!(out.join("gaussians.ply").exists());
}

/// `--backend auto` on this machine (lavapipe, no GPU): trains on the CPU; `--backend vulkan`
/// on lavapipe trains there and records device and driver; auto with `--device` naming
/// lavapipe is a one-line error. On a machine with a GPU, auto must pick it instead.
#[test]
fn backend_auto_counts_lavapipe_as_no_gpu_and_vulkan_trains_on_it_when_asked() {
    use wheat3dgs::splat::train::{resolve_backend, BackendKind};
    use wheat3dgs::splat::vulkan::devices;
    if !vulkan_wanted() {
        return;
    }
    let list = devices().expect("a Vulkan loader and device (lavapipe) for this test");
    let gpu = list.iter().find(|d| d.kind.is_gpu() && d.unsuitable.is_none());
    let (auto, sel) = resolve_backend(BackendKind::Auto, &DeviceSelector::Auto).unwrap();
    match gpu {
        None => assert_eq!((auto, sel), (BackendKind::Cpu, DeviceSelector::Auto), "{list:?}"),
        Some(g) => assert_eq!((auto, sel), (BackendKind::Vulkan, DeviceSelector::Index(g.index)), "{list:?}"),
    }
    let Some(lavapipe) = list.iter().find(|d| d.kind == DeviceKind::Cpu && d.unsuitable.is_none()) else {
        eprintln!("note: no CPU Vulkan device (lavapipe) here; only auto was checked");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let metrics = |out: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap()
    };
    let t = tiny().to_str().unwrap();
    let index = lavapipe.index.to_string();
    // The default backend is auto.
    let out = dir.path().join("auto");
    let o = wheatd(&["train", t, "--out", out.to_str().unwrap(), "--steps", "3", "-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = metrics(&out);
    if gpu.is_none() {
        assert_eq!(
            (&m["backend"], &m["device"], &m["driver"]),
            (&"cpu".into(), &None::<String>.into(), &None::<String>.into()),
            "{m}"
        );
    }
    let out = dir.path().join("vulkan");
    let o = wheatd(&[
        "train",
        t,
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "3",
        "--backend",
        "vulkan",
        "--device",
        &index,
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = metrics(&out);
    assert_eq!(
        (m["backend"].as_str(), m["device"].as_str()),
        (Some("vulkan"), Some(lavapipe.name.as_str())),
        "{m}"
    );
    assert_eq!(m["driver"].as_str(), Some(lavapipe.driver.as_str()), "{m}");
    assert!(!lavapipe.driver.is_empty(), "lavapipe reports its driver (Vulkan 1.2+): {lavapipe}");
    let out = dir.path().join("auto-lavapipe");
    let o = wheatd(&[
        "train",
        t,
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "3",
        "--backend",
        "auto",
        "--device",
        &index,
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("not a GPU") && err.contains("--backend vulkan"), "{err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1, "{err}");
    assert!(!out.join("gaussians.ply").exists());
}

/// A Vulkan device lost mid-training (injected after a few submissions): the trainer stops
/// at that step with the typed error, the device stays lost, and `wheatd train` says so in
/// one line and writes no model (the pipeline's CPU retraining is in tests/process.rs).
#[test]
fn a_lost_vulkan_device_stops_training_at_its_step_with_a_one_line_error() {
    use wheat3dgs::splat::train::TrainError;
    if !vulkan_wanted() {
        return;
    }
    let cfg = TrainConfig { seed: 1, ..TrainConfig::for_steps(30) };
    let ds = Dataset::open(tiny()).unwrap();
    let init = initial_gaussians(&ds, &cfg).unwrap();
    let ctx = VulkanContext::new(&DeviceSelector::Auto).expect("a Vulkan device (lavapipe) for this test");
    let b = VulkanBackend::new(&ctx, init.gaussians, cfg.adam).unwrap();
    let mut t = Trainer::new(ds, cfg.clone(), b).unwrap();
    for _ in 0..3 {
        t.step().unwrap();
    }
    assert!(ctx.submissions() >= 3, "{} submissions in 3 steps", ctx.submissions());
    ctx.inject_device_lost_after(0);
    for step in [4, 5] {
        let e = t.step().unwrap_err();
        assert!(e.is_device_lost(), "{e}");
        assert!(matches!(e, TrainError::Backend { step: s, .. } if s == step), "{e:?}");
        assert!(e.to_string().contains("ERROR_DEVICE_LOST"), "{e}");
    }
    // Other errors are not a lost device.
    assert!(!TrainError::Diverged { step: 3, what: "loss".into() }.is_device_lost());

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lost");
    let run = |fault: &str| {
        Command::new(env!("CARGO_BIN_EXE_wheatd"))
            .args(["train", tiny().to_str().unwrap(), "--out", out.to_str().unwrap(), "--steps", "20"])
            .args(["--backend", "vulkan", "-q"])
            .env("WHEAT3DGS_VK_FAULT", fault)
            .env("RUST_LOG", "error")
            .output()
            .unwrap()
    };
    let o = run("device_lost_after_submits:10");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("training step ")
            && err.contains("on Vulkan device")
            && err.contains("ERROR_DEVICE_LOST"),
        "{err}"
    );
    assert!(!out.join("gaussians.ply").exists());
    // A malformed value is refused, not ignored.
    let o = run("device_lost_after:10");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("WHEAT3DGS_VK_FAULT: expected device_lost_after_submits:N"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
}

#[test]
fn head_weighted_training_reads_the_view_masks_and_rejects_masks_of_another_size() {
    // A copy of `tiny` whose masks/ are the simulator's ground-truth masks.
    let dir = tempfile::tempdir().unwrap();
    let ds_dir = dir.path().join("tiny");
    files::copy_dir(tiny(), &ds_dir);
    files::copy_dir(&ds_dir.join("gt/masks"), &ds_dir.join("masks"));
    let cfg = TrainConfig { seed: 1, head_weight: 4.0, ..TrainConfig::for_steps(20) };
    let open = |cfg: &TrainConfig| {
        let ds = Dataset::open(&ds_dir).unwrap();
        let init = initial_gaussians(&ds, cfg).unwrap();
        Trainer::new(ds, cfg.clone(), CpuBackend::new(init.gaussians, cfg.adam).unwrap())
    };
    let mut t = open(&cfg).unwrap();
    assert_eq!(t.head_weighted_views(), 30, "every training view has masks");
    t.run(|_| {}).unwrap();
    assert!(t.recent_loss().is_finite());
    // Unweighted (the reference): masks are not read.
    let plain = open(&TrainConfig { head_weight: 1.0, ..cfg.clone() }).unwrap();
    assert_eq!(plain.head_weighted_views(), 0);
    // The detector's recall-oriented masks (`masks/weight/`) replace a view's masks where
    // present: an empty set there takes that view's head pixels out of the weighting, unless
    // `weight_masks` is off.
    let all = t.head_weighted_pixels();
    let data = Dataset::open(&ds_dir).unwrap();
    let view = data.masks("p1_c01").unwrap().unwrap();
    let mut covered = vec![false; (view.width * view.height) as usize];
    for inst in &view.instances {
        for (i, inside) in inst.segmentation.decode().unwrap().into_iter().enumerate() {
            covered[i] |= inside;
        }
    }
    let of_view = covered.iter().filter(|&&c| c).count() as u64;
    assert!(of_view > 0);
    ViewMasks { instances: Vec::new(), ..view }.write(ds_dir.join("masks/weight/p1_c01.json")).unwrap();
    let w = open(&cfg).unwrap();
    assert_eq!((w.head_weighted_views(), w.head_weighted_pixels()), (30, all - of_view));
    let off = open(&TrainConfig { weight_masks: false, ..cfg.clone() }).unwrap();
    assert_eq!(off.head_weighted_pixels(), all);
    std::fs::remove_dir_all(ds_dir.join("masks/weight")).unwrap();
    // A mask file of another size than its view: an error naming the file and the sizes.
    let path = ds_dir.join("masks/p1_c03.json");
    let text = std::fs::read_to_string(&path).unwrap().replacen("\"width\": 160", "\"width\": 161", 1);
    std::fs::write(&path, text).unwrap();
    let err = match open(&cfg) {
        Ok(_) => panic!("a 161-wide mask of a 160-wide view was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("p1_c03.json") && err.contains("161") && !err.contains('\n'), "{err}");
}

#[test]
fn stereo_initialisation_puts_points_on_the_surfaces_of_a_scan_without_sparse_points() {
    use wheat3dgs::splat::train::init::{InitSource, NoPointsInit};
    // `tiny` without its sparse points, as the rig's own scans are. Surface proxy: the
    // simulator's sparse points (exact surface samples, ~1.5 cm apart). Measured: 6 280 stereo
    // points, median distance to the nearest surface sample 2.7 cm (random box points: 8.0 cm;
    // a 160 px view's pixel is ~4 mm at the canopy). Asserted: at least 1 000 points, median
    // below 3.5 cm and below 1/2.5 of random's.
    let dir = tempfile::tempdir().unwrap();
    let ds_dir = dir.path().join("tiny");
    files::copy_dir(tiny(), &ds_dir);
    let surface: Vec<[f64; 3]> = Dataset::open(&ds_dir).unwrap().points3d.iter().map(|p| p.xyz).collect();
    std::fs::write(ds_dir.join("sparse/0/points3D.txt"), "# no points\n").unwrap();
    let ds = Dataset::open(&ds_dir).unwrap();
    assert!(ds.points3d.is_empty());
    let median_distance = |g: &wheat3dgs::splat::Gaussians| {
        let mut d: Vec<f64> = g
            .positions
            .chunks_exact(3)
            .map(|p| {
                surface
                    .iter()
                    .map(|q| (0..3).map(|a| (f64::from(p[a]) - q[a]).powi(2)).sum::<f64>())
                    .fold(f64::INFINITY, f64::min)
                    .sqrt()
            })
            .collect();
        d.sort_by(|a, b| a.total_cmp(b));
        d[d.len() / 2]
    };
    let stereo_cfg =
        TrainConfig { seed: 1, no_points_init: NoPointsInit::Stereo, ..TrainConfig::for_steps(10) };
    let stereo = initial_gaussians(&ds, &stereo_cfg).unwrap();
    assert_eq!(stereo.source, InitSource::Stereo);
    let random_cfg =
        TrainConfig { max_gaussians: Some(5000), no_points_init: NoPointsInit::Random, ..stereo_cfg.clone() };
    let random = initial_gaussians(&ds, &random_cfg).unwrap();
    assert_eq!(random.source, InitSource::Random);
    let (ms, mr) = (median_distance(&stereo.gaussians), median_distance(&random.gaussians));
    eprintln!("stereo: {} points, median distance {:.4} m; random: {:.4} m", stereo.gaussians.len(), ms, mr);
    assert!(stereo.gaussians.len() >= 1000, "{} stereo points", stereo.gaussians.len());
    assert!(ms < 0.035 && ms < mr / 2.5, "median distance to the surface: stereo {ms} m, random {mr} m");
    // Seeded: the same points again.
    assert_eq!(initial_gaussians(&ds, &stereo_cfg).unwrap().gaussians, stereo.gaussians);
}

#[test]
fn the_gaussian_budget_is_never_exceeded() {
    // 5 400 initial points, cap 6 000: the densification round at step 100 wants thousands more.
    let cfg = TrainConfig { seed: 2, max_gaussians: Some(6_000), ..TrainConfig::for_steps(150) };
    let mut t = trainer(&cfg);
    let mut max_n = 0;
    t.run(|s| {
        assert!(s.gaussians <= 6_000, "step {}: {} Gaussians", s.step, s.gaussians);
        max_n = max_n.max(s.gaussians);
    })
    .unwrap();
    assert!(t.densify_totals().over_budget > 0, "the budget never bound: {:?}", t.densify_totals());
    assert!(max_n > 5_400, "densification added nothing");
    // A cap below the sparse point count subsamples the initial points.
    let cfg = TrainConfig { max_gaussians: Some(1_000), ..TrainConfig::for_steps(10) };
    assert_eq!(trainer(&cfg).backend().len(), 1_000);
}

#[test]
fn two_runs_give_byte_identical_ply_files_whatever_the_thread_count() {
    // 150 steps: one densification round at step 100 (splits draw random samples) and opacity
    // resets (densification ends at step 110, resets every 30 steps); once on one thread, once
    // on three.
    let dir = tempfile::tempdir().unwrap();
    let mut plys = vec![];
    for threads in ["1", "3"] {
        let out = dir.path().join(threads);
        let o = Command::new(env!("CARGO_BIN_EXE_wheatd"))
            .args([
                "train",
                tiny().to_str().unwrap(),
                "--steps",
                "150",
                "--seed",
                "3",
                "--backend",
                "cpu",
                "--out",
            ])
            .arg(&out)
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        assert_eq!(m["densify"]["rounds"], 1);
        plys.push(std::fs::read(out.join("gaussians.ply")).unwrap());
    }
    assert!(plys[0] == plys[1], "the two PLY files differ");
}

fn wheatd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wheatd")).args(args).output().unwrap()
}

#[test]
fn cli_writes_the_ply_the_metrics_and_the_held_out_renders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("result");
    let o = wheatd(&[
        "train",
        tiny().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "20",
        "--seed",
        "5",
        "--backend",
        "cpu",
        "--max-gaussians",
        "3000",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("20 steps (cpu backend, seed 5)") && stdout.contains("3000 Gaussians"),
        "{stdout}"
    );
    let ply = wheat3dgs::splat::ply::load_ply(out.join("gaussians.ply")).unwrap();
    assert_eq!(ply.gaussians.len(), 3000);
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["steps"], 20);
    assert_eq!(m["backend"], "cpu");
    assert_eq!(m["seed"], 5);
    assert_eq!(m["gaussians"], 3000);
    assert_eq!(m["held_out"].as_array().unwrap().len(), 6);
    assert_eq!(m["eval_split"], "rig cameras 11 and 12 at every position");
    assert!(
        stdout.contains("held out (rig cameras 11 and 12 at every position): 6 of 36 views: p1_c11"),
        "{stdout}"
    );
    assert!(m["psnr"].as_f64().unwrap() > 0.0 && m["ssim"].as_f64().is_some());
    assert!(m["peak_rss_bytes"].as_u64().unwrap() > 0 && m["final_loss"].as_f64().is_some());
    for p in 1..=3 {
        for c in [11, 12] {
            let img = image::open(out.join(format!("renders/p{p}_c{c}.png"))).unwrap();
            assert_eq!((img.width(), img.height()), (160, 121));
        }
    }
    // Stderr is not a terminal: no bar, but a log line at every tenth of the run.
    let err = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| l.contains("steps/s")).collect();
    assert_eq!(lines.len(), 10, "{err}");
    assert!(lines[9].contains("step 20/20: loss ") && lines[9].contains("3000 Gaussians"), "{err}");
    assert!(!err.contains("[="), "{err}");
}

#[test]
fn cli_trains_at_a_lower_resolution_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("result");
    let (ds, o) = (tiny().to_str().unwrap(), out.to_str().unwrap());
    let run = wheatd(&["train", ds, "--out", o, "--steps", "5", "--max-resolution", "80"]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert!(stdout.contains("working at at most 80 px: 80x61 of 160x121"), "{stdout}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["resolution"]["working"], serde_json::json!([80, 61]));
    assert_eq!(m["resolution"]["native"], serde_json::json!([160, 121]));
    assert_eq!(m["resolution"]["max_resolution"], 80);
    let img = image::open(out.join("renders/p1_c11.png")).unwrap();
    assert_eq!((img.width(), img.height()), (80, 61));
    // Bad values are usage errors naming the flag.
    for (args, flag) in
        [(["--downscale", "0.5"], "--downscale"), (["--max-resolution", "4"], "--max-resolution")]
    {
        let bad = wheatd(&[&["train", ds, "--out", o, "--steps", "5"][..], &args[..]].concat());
        let err = String::from_utf8_lossy(&bad.stderr);
        assert_eq!(bad.status.code(), Some(2), "{err}");
        assert!(err.starts_with(&format!("error: {flag}: ")), "{err}");
    }
}

/// A copy of `tiny` as a COLMAP folder that no rig wrote: images named `IMG_<n>.png` with `n`
/// running backwards (so name order is not the model's listing order).
fn foreign_copy(to: &Path) {
    files::copy_dir(tiny(), to);
    let images = to.join("sparse/0/images.txt");
    let mut text = std::fs::read_to_string(&images).unwrap();
    let ds = Dataset::open(tiny()).unwrap();
    for (i, v) in ds.views.iter().enumerate() {
        let new = format!("IMG_{:04}.png", 100 - i);
        text = text.replace(&format!(" {}.png", v.name), &format!(" {new}"));
        std::fs::rename(to.join(format!("images/{}.png", v.name)), to.join("images").join(&new)).unwrap();
    }
    std::fs::write(&images, text).unwrap();
    for f in ["transforms.json", "plot.json"] {
        let _ = std::fs::remove_file(to.join(f));
    }
    std::fs::remove_dir_all(to.join("gt")).unwrap();
}

/// Guards issue 18 (2): a dataset with foreign view names holds out one view in 8 by name (it
/// once held out the 11th and 12th of the listing, silently), `--eval-every N` sets the
/// interval, and the rule and the held-out names are printed and written into metrics.json.
#[test]
fn eval_split_of_a_foreign_colmap_folder_is_every_nth_by_name_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let ds_dir = dir.path().join("foreign");
    foreign_copy(&ds_dir);
    let ds = Dataset::open(&ds_dir).unwrap();
    let mut names: Vec<String> = ds.views.iter().map(|v| v.name.clone()).collect();
    names.sort();
    for (every, flag) in [(8, None), (6, Some("6"))] {
        let out = dir.path().join(format!("r{every}"));
        let mut args =
            vec!["train", ds_dir.to_str().unwrap(), "--out", out.to_str().unwrap(), "--steps", "2"];
        if let Some(f) = flag {
            args.extend(["--eval-every", f]);
        }
        let o = wheatd(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let by_name: Vec<&str> = names.iter().step_by(every).map(String::as_str).collect();
        // Listed (and evaluated) in the dataset's order.
        let want: Vec<&str> =
            ds.views.iter().map(|v| v.name.as_str()).filter(|n| by_name.contains(n)).collect();
        let rule = format!("one view in {every} by name, starting with the first");
        let stdout = String::from_utf8_lossy(&o.stdout);
        let line = format!("held out ({rule}): {} of 36 views: {}", want.len(), want.join(" "));
        assert!(stdout.contains(&line), "{stdout}\nwanted: {line}");
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        assert_eq!(m["eval_split"], rule.as_str());
        let held: Vec<&str> =
            m["held_out"].as_array().unwrap().iter().map(|q| q["view"].as_str().unwrap()).collect();
        assert_eq!(held, want);
        assert_eq!(m["train_views"], 36 - want.len());
    }
    let o = wheatd(&[
        "train",
        ds_dir.to_str().unwrap(),
        "--out",
        dir.path().join("x").to_str().unwrap(),
        "--eval-every",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--eval-every: expected an interval of at least 2 views, found 1"), "{err}");
}

/// Guards issue 18 (1): a nerfstudio folder that no one here wrote by hand — `transforms.json`
/// (training frames, `ply_file_path`), `transforms_val.json` (held-out frames), `images/` and no
/// `sparse/0` — trains: the val frames are the held-out views, and the model starts from the
/// PLY's points (in nerfstudio's world: an `applied_transform` moves them, and is undone).
#[test]
fn nerfstudio_folder_trains_with_its_val_frames_held_out_and_its_ply_points() {
    use wheat3dgs::geometry::nerfstudio::Transforms;
    let dir = tempfile::tempdir().unwrap();
    let ns = dir.path().join("ns");
    let ds = Dataset::open(tiny()).unwrap();
    std::fs::create_dir_all(ns.join("images")).unwrap();
    for v in &ds.views {
        std::fs::copy(ds.image_path(&v.name), ns.join(format!("images/{}.png", v.name))).unwrap();
    }
    let train: Vec<_> = ds.training_views().cloned().collect();
    let val: Vec<_> = ds.held_out_views().cloned().collect();
    // nerfstudio's own convention: world_ns = A * world, poses and points both in world_ns.
    let a = [[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -0.25], [0.0, 0.0, 1.0, 2.0]];
    let move_ns = |t: &mut Transforms| {
        for f in &mut t.frames {
            let m = f.transform_matrix;
            let mut out = [[0.0; 4]; 4];
            for i in 0..3 {
                for j in 0..4 {
                    out[i][j] =
                        (0..3).map(|k| a[i][k] * m[k][j]).sum::<f64>() + if j == 3 { a[i][3] } else { 0.0 };
                }
            }
            out[3] = m[3];
            f.transform_matrix = out;
        }
        t.applied_transform = Some(a);
    };
    let mut t = Transforms::from_views(&train);
    move_ns(&mut t);
    t.ply_file_path = Some("sparse_pc.ply".into());
    std::fs::write(ns.join("transforms.json"), serde_json::to_vec_pretty(&t).unwrap()).unwrap();
    let mut tv = Transforms::from_views(&val);
    move_ns(&mut tv);
    std::fs::write(ns.join("transforms_val.json"), serde_json::to_vec_pretty(&tv).unwrap()).unwrap();
    let mut ply = format!("ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n", ds.points3d.len());
    for p in &ds.points3d {
        let q: Vec<f64> = (0..3).map(|i| (0..3).map(|k| a[i][k] * p.xyz[k]).sum::<f64>() + a[i][3]).collect();
        ply.push_str(&format!("{} {} {}\n", q[0], q[1], q[2]));
    }
    std::fs::write(ns.join("sparse_pc.ply"), ply).unwrap();

    // Read back: the same cameras and points as the COLMAP dataset.
    let back = Dataset::open(&ns).unwrap();
    assert_eq!(back.views.len(), 36);
    assert_eq!(back.eval_split().to_string(), "the frames of transforms_val.json");
    let held: Vec<&str> = back.held_out_views().map(|v| v.name.as_str()).collect();
    let want: Vec<&str> = val.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(held, want);
    assert_eq!(back.points3d.len(), ds.points3d.len());
    for (p, q) in back.points3d.iter().zip(&ds.points3d) {
        let d = (0..3).map(|i| (p.xyz[i] - q.xyz[i]).abs()).fold(0.0, f64::max);
        assert!(d < 1e-5, "point {:?} vs {:?}", p.xyz, q.xyz);
    }
    for v in &back.views {
        let w = ds.view(&v.name).unwrap();
        let c = v.pose.translation - w.pose.translation;
        assert!(c.norm() < 1e-9, "{}: pose differs by {c}", v.name);
    }

    let out = dir.path().join("r");
    let o = wheatd(&["train", ns.to_str().unwrap(), "--out", out.to_str().unwrap(), "--steps", "20"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("held out (the frames of transforms_val.json): 6 of 36 views"), "{stdout}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["init"], "points3d");
    assert_eq!(m["initial_gaussians"], ds.points3d.len());
    let held: Vec<&str> =
        m["held_out"].as_array().unwrap().iter().map(|q| q["view"].as_str().unwrap()).collect();
    assert_eq!(held, want);
}

#[test]
fn cli_errors_are_one_line_with_usage_errors_exiting_2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    let out = out.to_str().unwrap();
    let missing = dir.path().join("nope");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let t = tiny().to_str().unwrap();
    let cases: Vec<(Vec<&str>, i32, String)> = vec![
        (vec!["train", missing.to_str().unwrap(), "--out", out], 1, "dataset folder does not exist".into()),
        (
            vec!["train", empty.to_str().unwrap(), "--out", out],
            1,
            "missing: a dataset needs a COLMAP model in sparse/0".into(),
        ),
        (
            vec!["train", t, "--out", out, "--backend", "metal"],
            2,
            "unknown backend \"metal\": expected one of: cpu, vulkan".into(),
        ),
        (
            vec!["train", t, "--out", out, "--backend", "vulkan", "--device", "no-such-gpu-xyz"],
            1,
            "no Vulkan device matches --device \"no-such-gpu-xyz\"".into(),
        ),
        (vec!["train", t, "--out", out, "--steps", "0"], 2, "steps: expected at least 1, found 0".into()),
        (
            vec!["train", t, "--out", out, "--max-gaussians", "0"],
            2,
            "max_gaussians: expected at least 1".into(),
        ),
    ];
    for (args, code, want) in cases {
        let o = wheatd(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {err}");
        assert!(err.contains(&want), "{args:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
    }
    assert!(!Path::new(out).exists());
}
