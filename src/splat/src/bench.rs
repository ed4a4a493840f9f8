//! Training-step benchmark of the two backends on the same synthetic scene (`wheatd
//! bench-splat`): steps/s, peak memory, and the Vulkan backend's GPU time per stage.
//!
//! The scene is `n` random Gaussians in a 2.2 m cube seen from 2.7 m (seeded), trained
//! towards the image of another random scene of the same size, one fixed camera. Both
//! backends run [`Backend::train_step`] with Adam; the first step of each is a warm-up and is
//! not timed. Wall-clock figures are for reports only, never asserted.
//!
//! [`run_scene`] benchmarks a dataset folder instead (`bench-splat --scene DIR`): the real
//! training loop (initial points, every training view in turn, densification, held-out
//! evaluation) for a given number of steps on each backend, with its steps/s, held-out PSNR and
//! peak memory.

use std::time::Instant;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::adam::{AdamConfig, LearningRates};
use crate::camera::SplatCamera;
use crate::loss::LAMBDA_DSSIM;
use crate::model::{Gaussian, Gaussians, SH_STRIDE};
use crate::render::{render, RenderError, RenderOptions};
use crate::sh::rgb_to_sh_dc;
use crate::train::{Backend, BackendError, CpuBackend, VulkanBackend};
use crate::vulkan::{VulkanContext, VulkanError};
use wheat3dgs_core::geometry::{Intrinsics, Pose};

/// Error of a benchmark run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("render: {0}")]
    Render(#[from] RenderError),
    #[error("backend: {0}")]
    Backend(#[from] BackendError),
    #[error("vulkan: {0}")]
    Vulkan(#[from] VulkanError),
    #[error("bench: {0}")]
    Config(&'static str),
}

/// Figures of one backend on one scene.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BenchRow {
    pub backend: String,
    pub gaussians: usize,
    pub width: u32,
    pub height: u32,
    pub steps: u32,
    pub ms_per_step: f64,
    pub steps_per_s: f64,
    /// Peak training state of the backend (device allocations for Vulkan), bytes.
    pub peak_backend_bytes: u64,
    /// Mean GPU milliseconds per stage and step (Vulkan; empty for the CPU).
    pub stages_ms: Vec<(String, f64)>,
    pub final_loss: f32,
    /// Held-out PSNR after the run, dB (`--scene` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub psnr: Option<f32>,
}

/// `n` random Gaussians (seeded), sizes and colours in the range of a plot scene.
pub fn random_scene(seed: u64, n: usize) -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    for _ in 0..n {
        let mut one = Gaussian {
            position: [rng.gen_range(-1.1..1.1), rng.gen_range(-1.1..1.1), rng.gen_range(-1.1..1.1)],
            log_scale: [rng.gen_range(-4.2..-3.0), rng.gen_range(-4.2..-3.0), rng.gen_range(-4.2..-3.0)],
            rotation: [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 1.0],
            opacity_logit: rng.gen_range(-2.0..3.0),
            sh: [0.0; SH_STRIDE],
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(rng.gen_range(0.1..0.9));
        }
        for k in 3..SH_STRIDE {
            one.sh[k] = rng.gen_range(-0.1..0.1);
        }
        g.push(&one);
    }
    g
}

/// The benchmark camera: `w x h`, 0.9 w focal length, looking at the scene centre.
pub fn bench_camera(w: u32, h: u32) -> Result<SplatCamera, RenderError> {
    let k = Intrinsics {
        width: w,
        height: h,
        fx: 0.9 * w as f64,
        fy: 0.9 * w as f64,
        cx: w as f64 / 2.0,
        cy: h as f64 / 2.0,
        dist: [0.0; 5],
    };
    let pose = Pose::look_at(Vector3::new(0.6, -2.4, 1.2), Vector3::new(0.0, 0.0, 0.1), Vector3::z());
    SplatCamera::new(&k, &pose)
}

fn time_steps(
    b: &mut dyn Backend,
    cam: &SplatCamera,
    opts: &RenderOptions,
    target: &[f32],
    steps: u32,
) -> Result<(f64, f32), BenchError> {
    let lr = LearningRates::default();
    b.train_step(cam, opts, target, LAMBDA_DSSIM, Some(&lr))?;
    let t = Instant::now();
    let mut loss = 0.0;
    for _ in 0..steps {
        loss = b.train_step(cam, opts, target, LAMBDA_DSSIM, Some(&lr))?;
    }
    Ok((t.elapsed().as_secs_f64() * 1e3 / steps as f64, loss))
}

/// Benchmarks `steps` training steps of the CPU backend (when `cpu`) and of the Vulkan backend
/// on `ctx` (when given) on a scene of `n` Gaussians at `w x h`.
pub fn bench_scene(
    ctx: Option<&VulkanContext>,
    cpu: bool,
    n: usize,
    w: u32,
    h: u32,
    steps: u32,
) -> Result<Vec<BenchRow>, BenchError> {
    if steps == 0 || n == 0 {
        return Err(BenchError::Config("steps and gaussians must be at least 1"));
    }
    let cam = bench_camera(w, h)?;
    let opts = RenderOptions::default();
    let scene = random_scene(1000 + n as u64, n);
    let target = render(&random_scene(2000 + n as u64, n), &cam, &opts)?.raster.image;
    let adam = AdamConfig::default();
    let mut rows = Vec::new();
    if let Some(ctx) = ctx {
        let mut vk = VulkanBackend::new(ctx, scene.clone(), adam)?;
        let (ms, loss) = time_steps(&mut vk, &cam, &opts, &target, steps)?;
        // Per-stage GPU time: a few more steps with timestamps.
        let lr = LearningRates::default();
        let reps = steps.clamp(1, 5);
        let mut stages: Vec<(String, f64)> = Vec::new();
        for _ in 0..reps {
            let s =
                vk.renderer_mut().fused_step(&cam, &opts, &target, LAMBDA_DSSIM, Some((&adam, &lr)), None)?;
            for (label, t) in s.timings.marks {
                match stages.iter_mut().find(|(l, _)| l == label) {
                    Some((_, acc)) => *acc += t / reps as f64,
                    None => stages.push((label.to_string(), t / reps as f64)),
                }
            }
        }
        rows.push(BenchRow {
            backend: format!("vulkan ({})", vk.device().name),
            gaussians: n,
            width: w,
            height: h,
            steps,
            ms_per_step: ms,
            steps_per_s: 1e3 / ms,
            peak_backend_bytes: vk.peak_device_bytes(),
            stages_ms: stages,
            final_loss: loss,
            psnr: None,
        });
    }
    if cpu {
        let mut b = CpuBackend::new(scene, adam)?;
        let (ms, loss) = time_steps(&mut b, &cam, &opts, &target, steps)?;
        rows.push(BenchRow {
            backend: "cpu".into(),
            gaussians: n,
            width: w,
            height: h,
            steps,
            ms_per_step: ms,
            steps_per_s: 1e3 / ms,
            peak_backend_bytes: b.memory_bytes(),
            stages_ms: Vec::new(),
            final_loss: loss,
            psnr: None,
        });
    }
    Ok(rows)
}

/// What `wheatd bench-splat` measured: the device (or why there is none), every row, the
/// process's peak memory. Its `Display` is the command's output.
#[derive(Clone, Debug)]
pub struct BenchReport {
    /// The Vulkan device used, or why none could be opened (the CPU then runs alone).
    pub device: Result<String, String>,
    pub rows: Vec<BenchRow>,
    pub peak_rss_bytes: Option<u64>,
}

/// `bench-splat --json`: `{"device": name | null, "device_error": why | null, "rows": [...],
/// "peak_rss_bytes"}`.
impl Serialize for BenchReport {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Json<'a> {
            device: Option<&'a str>,
            device_error: Option<&'a str>,
            rows: &'a [BenchRow],
            peak_rss_bytes: Option<u64>,
        }
        Json {
            device: self.device.as_deref().ok(),
            device_error: self.device.as_ref().err().map(String::as_str),
            rows: &self.rows,
            peak_rss_bytes: self.peak_rss_bytes,
        }
        .serialize(s)
    }
}

/// `wheatd bench-splat`: runs [`bench_scene`] for every count in `gaussians`. Without a Vulkan
/// device it runs the CPU only (the report says why).
pub fn run(
    gaussians: &[usize],
    w: u32,
    h: u32,
    steps: u32,
    device: &str,
    cpu: bool,
) -> Result<BenchReport, BenchError> {
    let sel: crate::vulkan::DeviceSelector = device.parse().unwrap_or_default();
    let ctx = VulkanContext::new(&sel);
    let device = match &ctx {
        Ok(c) => Ok(c.info().to_string()),
        Err(e) => Err(e.to_string()),
    };
    let mut rows = Vec::new();
    for &n in gaussians {
        tracing::info!("benchmarking {w}x{h} with {n} Gaussians");
        rows.extend(bench_scene(ctx.as_ref().ok(), cpu, n, w, h, steps)?);
    }
    Ok(BenchReport { device, rows, peak_rss_bytes: crate::train::memory::peak_rss_bytes() })
}

/// `wheatd bench-splat --scene DIR`: `steps` steps of the training of the dataset at `dir`
/// (COLMAP or nerfstudio) on the Vulkan device `device` picks and (when `cpu`) on the CPU, each
/// into a scratch folder that is removed afterwards. Without a Vulkan device the CPU runs alone
/// (the report says why).
pub fn run_scene(
    dir: &std::path::Path,
    steps: u32,
    max_gaussians: Option<usize>,
    device: &str,
    cpu: bool,
) -> Result<BenchReport, BenchSceneError> {
    use crate::train::{train_on, BackendKind, TrainConfig};
    if steps == 0 {
        return Err(BenchSceneError::Config("steps must be at least 1"));
    }
    let sel: crate::vulkan::DeviceSelector = device.parse().unwrap_or_default();
    let device = match VulkanContext::new(&sel) {
        Ok(c) => Ok(c.info().to_string()),
        Err(e) => Err(e.to_string()),
    };
    let mut config = TrainConfig::default().with_steps(u64::from(steps));
    config.max_gaussians = max_gaussians;
    let mut kinds = Vec::new();
    if device.is_ok() {
        kinds.push(BackendKind::Vulkan);
    }
    if cpu {
        kinds.push(BackendKind::Cpu);
    }
    let mut rows = Vec::new();
    for kind in kinds {
        let scratch = std::env::temp_dir().join(format!("wheatd-bench-{}-{kind:?}", std::process::id()));
        tracing::info!("benchmarking {} steps of {} with {kind:?}", steps, dir.display());
        let m = train_on(dir, &scratch, &config, kind, &sel, |_| {});
        let _ = std::fs::remove_dir_all(&scratch);
        let m = m?;
        let (w, h) = (m.resolution.working[0], m.resolution.working[1]);
        rows.push(BenchRow {
            backend: match &m.device {
                Some(d) => format!("vulkan ({d})"),
                None => m.backend.clone(),
            },
            gaussians: m.gaussians,
            width: w,
            height: h,
            steps,
            ms_per_step: 1e3 / m.steps_per_s,
            steps_per_s: m.steps_per_s,
            peak_backend_bytes: m.peak_backend_bytes,
            stages_ms: Vec::new(),
            final_loss: m.final_loss,
            psnr: m.psnr,
        });
    }
    Ok(BenchReport { device, rows, peak_rss_bytes: crate::train::memory::peak_rss_bytes() })
}

/// Error of [`run_scene`].
#[derive(Debug, thiserror::Error)]
pub enum BenchSceneError {
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
    #[error("bench: {0}")]
    Config(&'static str),
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.device {
            Ok(d) => writeln!(f, "device: {d}")?,
            Err(e) => writeln!(f, "no Vulkan backend: {e}")?,
        }
        let mut i = 0;
        while i < self.rows.len() {
            let (n, w, h) = (self.rows[i].gaussians, self.rows[i].width, self.rows[i].height);
            let scene: Vec<&BenchRow> =
                self.rows[i..].iter().take_while(|r| (r.gaussians, r.width, r.height) == (n, w, h)).collect();
            for r in &scene {
                writeln!(
                    f,
                    "{w}x{h} {n} Gaussians, {}: {:.1} ms/step = {:.2} steps/s, peak backend memory {}, loss {}{}",
                    r.backend,
                    r.ms_per_step,
                    r.steps_per_s,
                    crate::train::memory::human_bytes(r.peak_backend_bytes),
                    wheat3dgs_core::text::significant(f64::from(r.final_loss), 4),
                    r.psnr.map_or(String::new(), |p| format!(", held-out PSNR {p:.2} dB"))
                )?;
                if !r.stages_ms.is_empty() {
                    let st: Vec<String> = r.stages_ms.iter().map(|(l, t)| format!("{l} {t:.1}")).collect();
                    writeln!(f, "  GPU ms per stage: {}", st.join(", "))?;
                }
            }
            if let [a, b] = scene.as_slice() {
                writeln!(
                    f,
                    "  speed-up of {} over {}: {:.2}x",
                    a.backend,
                    b.backend,
                    b.ms_per_step / a.ms_per_step
                )?;
            }
            i += scene.len();
        }
        if let Some(p) = self.peak_rss_bytes {
            writeln!(f, "peak resident memory of the process: {}", crate::train::memory::human_bytes(p))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_bench_runs_and_reports_finite_figures() {
        let rows = bench_scene(None, true, 200, 48, 32, 2).unwrap();
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!((r.backend.as_str(), r.gaussians, r.steps), ("cpu", 200, 2));
        assert!(r.ms_per_step > 0.0 && r.steps_per_s.is_finite() && r.final_loss.is_finite());
        assert!(r.peak_backend_bytes > 0);
        assert!(bench_scene(None, true, 200, 48, 32, 0).is_err());
        // Seeded: the same scene twice.
        assert_eq!(random_scene(3, 50), random_scene(3, 50));
    }
}
