//! `wheatd`: the command-line edge of wheat3dgs — a thin clap layer over the library.
//!
//! Exit codes (DESIGN.md §5): 0 ok, 1 runtime failure, 2 bad usage or bad config. Errors print as
//! one line (`{:#}` of the anyhow chain), never a panic or a backtrace.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use wheat3dgs::config::Config;
use wheat3dgs::sim::Preset;

#[derive(Parser)]
#[command(
    name = "wheatd",
    version,
    about = "Edge daemon of a wheat phenotyping rig: capture, 3D Gaussian Splatting, wheat head traits, MQTT"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a synthetic plot dataset with exact ground truth (same seed, same bytes).
    Simulate {
        /// Size preset: tiny, small, plot or full.
        #[arg(long, default_value = "small")]
        preset: String,
        /// Output dataset folder (created; existing files are overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the plot, the images' noise and every other random draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Measure every per-head point cloud (`<id>.ply` or `<id>.txt` xyz, metres) of a folder, or
    /// every head of a segmented `gaussians.ply` (its `instance` property).
    Traits {
        /// Folder of per-head point clouds, or a `gaussians.ply` with instance labels.
        heads_dir: PathBuf,
        /// For a `gaussians.ply`: each head's cloud is its Gaussian centres (`centres`, the
        /// reference), points drawn from its splats (`splats`), or `auto` (centres when there
        /// are enough for the clustering).
        #[arg(long, value_enum, default_value_t = wheat3dgs::phenotype::HeadCloud::Auto)]
        head_cloud: wheat3dgs::phenotype::HeadCloud,
        /// Output `heads.csv`.
        #[arg(long)]
        out: PathBuf,
        /// `plot.json` for row/genotype assignment (rows.csv and ANOVA need it).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Output `rows.csv` (default: `rows.csv` beside `--out`; written only with `--plot`).
        #[arg(long)]
        rows: Option<PathBuf>,
        /// Seed of the per-head subsampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Metrics against a reference (ground truth or another measurement).
    Eval {
        #[command(subcommand)]
        what: EvalCommand,
    },
    /// Train 3D Gaussian Splatting on a dataset: writes gaussians.ply, metrics.json (held-out
    /// PSNR/SSIM, time, memory) and renders/<view>.png of the held-out views (cameras 11, 12).
    Train {
        /// The dataset folder (images/, sparse/0, optional plot.json).
        dataset: PathBuf,
        /// Output folder (created; existing files are overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Training steps (the reference trains 15000). Shorter runs compress the schedules'
        /// phases by steps/15000 (densification window, opacity-reset and SH-degree intervals,
        /// position learning-rate decay); densification stays every 100 steps.
        #[arg(long, default_value_t = wheat3dgs::splat::train::REFERENCE_STEPS)]
        steps: u64,
        /// Compute backend: `cpu` (the reference implementation) or `vulkan` (the whole step on
        /// a Vulkan device; without one it falls back to `cpu` with a warning).
        #[arg(long, default_value = "cpu")]
        backend: String,
        /// Vulkan device for `--backend vulkan`: `auto` (prefers a discrete GPU), an index or a
        /// name substring as listed in the error for a wrong value.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Hard cap on the number of Gaussians (edge memory budget); densification keeps the
        /// highest-gradient candidates that fit. No cap by default.
        #[arg(long)]
        max_gaussians: Option<usize>,
        /// Seed of the random initial points, the view order and the split samples.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// RAM budget for decoded training images, MiB (least recently used ones are dropped).
        #[arg(long, default_value_t = 1024)]
        image_cache_mb: u64,
    },
    /// Benchmark of 3DGS training steps, Vulkan and CPU backends on the same synthetic scenes:
    /// steps/s, peak memory and GPU time per stage (release builds only give useful figures).
    BenchSplat {
        /// Gaussian counts to run, comma-separated.
        #[arg(long, default_value = "5000,20000", value_delimiter = ',')]
        gaussians: Vec<usize>,
        /// Image width and height.
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        /// Timed steps per backend and scene (after one warm-up step).
        #[arg(long, default_value_t = 10)]
        steps: u32,
        /// Vulkan device: auto, an index or a name substring.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Skip the CPU backend.
        #[arg(long)]
        no_cpu: bool,
    },
    /// 2D wheat head detection and segmentation of every view: writes DATASET/masks/<view>.json
    /// (COCO RLE, bbox, score) and DATASET/masks/overlay/<view>.png; scores against gt/masks when
    /// the dataset has them (simulator).
    Detect {
        /// The dataset folder (images/, sparse/0).
        dataset: PathBuf,
        /// Detector: classical (no model files) or yolov5-onnx (needs --model).
        #[arg(long)]
        detector: Option<String>,
        /// YOLOv5 ONNX export (input `images` 1x3xSxS, output 1xNx(5+classes)).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Segmenter: classical or sam-onnx (needs --encoder and --decoder).
        #[arg(long)]
        segmenter: Option<String>,
        /// SAM image encoder ONNX (1x3x1024x1024 -> 1x256x64x64).
        #[arg(long)]
        encoder: Option<PathBuf>,
        /// SAM decoder ONNX in the official export layout (also MobileSAM's).
        #[arg(long)]
        decoder: Option<PathBuf>,
        /// TOML file with a [perceive] table (thresholds, tiling, runtime); flags override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// libonnxruntime.so to load (default: ORT_DYLIB_PATH, then the system library path).
        #[arg(long)]
        ort_lib: Option<PathBuf>,
        /// ONNX Runtime execution providers in order, comma-separated: cpu, cuda, tensorrt.
        #[arg(long, value_delimiter = ',')]
        ep: Vec<String>,
        /// Flip test-time augmentation of the YOLOv5 detector (4 passes per tile).
        #[arg(long)]
        tta: bool,
        /// Do not write overlay PNGs.
        #[arg(long)]
        no_overlay: bool,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// 3D wheat head instances from per-view masks and RESULT/gaussians.ply (FlashSplat lifting,
    /// match-and-fine-tune association): rewrites RESULT/gaussians.ply with `instance` and writes
    /// heads/<id>.ply, instance_masks/<view>.json (held-out views), segmentation.csv and .json.
    Segment {
        /// The dataset folder (sparse/0, masks/ or gt/masks/).
        dataset: PathBuf,
        /// The result folder holding the trained gaussians.ply.
        result: PathBuf,
        /// Masks to lift: detected (DATASET/masks/, from `wheatd detect`) or gt (DATASET/gt/masks/).
        #[arg(long, default_value = "detected")]
        masks: String,
        /// Match criterion: iou (the reference code) or precision (the paper's text).
        #[arg(long, default_value = "iou")]
        criterion: String,
        /// Threshold of the criterion (default 0.6 for iou, 0.8 for precision).
        #[arg(long)]
        threshold: Option<f64>,
        /// FlashSplat background bias, -1 < bias < 1 (the reference: 0).
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        background_bias: f32,
        /// Seed of the order in which masks are visited.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Backend of the contribution accumulation: cpu (the reference) or vulkan (without a
        /// device it falls back to cpu with a warning).
        #[arg(long, default_value = "cpu")]
        backend: String,
        /// Vulkan device for `--backend vulkan`: auto, an index or a name substring.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Print segmentation.json instead of the summary.
        #[arg(long)]
        json: bool,
    },
    /// The whole pipeline on a dataset: detection -> splats -> instances -> traits -> report.
    /// Writes the result folder (gaussians.ply, heads/, heads.csv, rows.csv, summary.json,
    /// metrics.json, report.html); stages whose outputs are current are not redone.
    Process {
        /// The dataset folder (images/, sparse/0, plot.json; gt/ for simulated plots).
        dataset: PathBuf,
        /// Result folder (created).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        args: wheat3dgs::pipeline::cli::ProcessArgs,
    },
    /// The daemon (what systemd starts): nightly scans on the schedule, processing, MQTT.
    Run {
        /// The TOML config file.
        #[arg(long)]
        config: PathBuf,
        /// Broker URL overriding mqtt.url, e.g. mqtt://127.0.0.1:18830.
        #[arg(long)]
        mqtt: Option<String>,
    },
    /// One scan now (every plot, or --plot), its processing and publishing, then exit.
    Scan {
        /// The TOML config file.
        #[arg(long)]
        config: PathBuf,
        /// Scan only this plot id.
        #[arg(long)]
        plot: Option<String>,
        /// Broker URL overriding mqtt.url.
        #[arg(long)]
        mqtt: Option<String>,
    },
    /// A simulated night of one `small` plot (mock rig and cameras), published over MQTT
    /// (embedded broker unless --mqtt), with a table of per-row traits against ground truth.
    Demo {
        /// Broker URL; default: the embedded broker (cargo feature `embedded-broker`).
        #[arg(long)]
        mqtt: Option<String>,
        /// Keep the storage root (scans, results, state) in this folder.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Training steps (default 500; a real night uses the config's pipeline.steps).
        #[arg(long)]
        steps: Option<u32>,
    },
    /// Validate a config file; every error names its key path (exit 2 on errors).
    CheckConfig {
        /// The TOML config file.
        file: PathBuf,
    },
    /// Discover and list cameras (Aravis, V4L2), test-trigger each configured camera and print the
    /// trigger-to-frame latency and the timestamp spread across cameras.
    Cameras {
        /// The TOML config file.
        #[arg(long)]
        config: PathBuf,
        /// Test triggers per camera, and synchronized rounds across all cameras.
        #[arg(long, default_value_t = 10)]
        triggers: u32,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Agreement of per-head traits with a reference: Pearson rho (p), MAE, MAPE per instance
    /// and per row average, before and after the MCD failure-case filter.
    Traits {
        /// Estimated `heads.csv`.
        #[arg(long = "pred")]
        pred: PathBuf,
        /// Reference `heads.csv` (e.g. the simulator's `gt/heads.csv`).
        #[arg(long = "ref")]
        reference: PathBuf,
        /// Pair heads by `id` or by nearest `centre`.
        #[arg(long = "match", default_value = "centre", value_parser = ["id", "centre"])]
        match_by: String,
        /// Largest centre distance of a match, cm (`--match centre`).
        #[arg(long, default_value_t = 2.0)]
        tolerance_cm: f64,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Novel-view instance masks against ground truth on the held-out views (cameras 11, 12):
    /// pixel IoU/precision/recall/F1, instance precision/recall, merged and split heads.
    Masks {
        /// The dataset folder (with gt/masks/).
        dataset: PathBuf,
        /// The result folder whose gaussians.ply has `instance` (from `wheatd segment`).
        result: PathBuf,
        /// IoU at which a rendered head matches a ground-truth head.
        #[arg(long, default_value_t = 0.5)]
        iou: f64,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// An error that maps to exit code 2 (bad usage or bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

/// The log filter: `RUST_LOG` if set, else `[logging] level` of the config that `run` / `scan` are
/// given (a config that does not load is reported by the command itself), else the default.
fn log_filter(cli: &Cli) -> tracing_subscriber::EnvFilter {
    if let Ok(f) = tracing_subscriber::EnvFilter::try_from_default_env() {
        return f;
    }
    let config = match &cli.command {
        Command::Run { config, .. } | Command::Scan { config, .. } => Some(config),
        _ => None,
    };
    config
        .and_then(|path| Config::load(path).ok())
        .and_then(|cfg| cfg.logging.filter().ok())
        .unwrap_or_else(|| tracing_subscriber::EnvFilter::new(wheat3dgs::config::DEFAULT_LOG_FILTER))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(log_filter(&cli))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::CheckConfig { file } => check_config(&file),
        Command::Cameras { config, triggers, json } => {
            let cfg = Config::load(&config).map_err(|e| usage(e.to_string()))?;
            let report = wheat3dgs::cameras::cameras_command(&cfg, triggers)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", wheat3dgs::cameras::format_report(&report));
            }
            let failed = report.cameras.iter().filter(|c| c.frames < c.triggers).count();
            if failed > 0 {
                anyhow::bail!(
                    "{failed} of {} configured cameras did not deliver every test frame",
                    report.cameras.len()
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Process { dataset, out, args } => {
            use wheat3dgs::pipeline::{self, cli};
            let opts = cli::options_from_args(&args).map_err(|e| usage(e.to_string()))?;
            let outcome = pipeline::process(&dataset, &out, &opts).map_err(|e| match e {
                e @ pipeline::PipelineError::Options(_) => usage(e.to_string()),
                e => anyhow::Error::new(e).context(format!("processing {}", dataset.display())),
            })?;
            for line in cli::outcome_lines(&outcome) {
                println!("{line}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Run { config, mqtt } => daemon_cmd(wheat3dgs::daemon::cli_run(&config, mqtt)),
        Command::Scan { config, plot, mqtt } => daemon_cmd(wheat3dgs::daemon::cli_scan(&config, plot, mqtt)),
        Command::Demo { mqtt, out, steps } => {
            daemon_cmd(wheat3dgs::daemon::demo::demo_blocking(wheat3dgs::daemon::demo::DemoOptions {
                mqtt_url: mqtt,
                out,
                steps,
            }))
        }
        Command::Detect {
            dataset,
            detector,
            model,
            segmenter,
            encoder,
            decoder,
            config,
            ort_lib,
            ep,
            tta,
            no_overlay,
            json,
        } => detect(
            &dataset, detector, model, segmenter, encoder, decoder, config, ort_lib, ep, tta, no_overlay,
            json,
        ),
        Command::Simulate { preset, out, seed } => simulate(&preset, &out, seed),
        Command::BenchSplat { gaussians, width, height, steps, device, no_cpu } => {
            wheat3dgs::splat::bench::run_cli(&gaussians, width, height, steps, &device, !no_cpu)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Train { dataset, out, steps, backend, device, max_gaussians, seed, image_cache_mb } => {
            train(&dataset, &out, steps, &backend, &device, max_gaussians, seed, image_cache_mb)
        }
        Command::Traits { heads_dir, head_cloud, out, plot, rows, seed } => {
            traits(&heads_dir, head_cloud, &out, plot, rows, seed)
        }
        Command::Eval { what: EvalCommand::Traits { pred, reference, match_by, tolerance_cm, json } } => {
            eval_traits(&pred, &reference, &match_by, tolerance_cm, json)
        }
        Command::Eval { what: EvalCommand::Masks { dataset, result, iou, json } } => {
            eval_masks(&dataset, &result, iou, json)
        }
        Command::Segment {
            dataset,
            result,
            masks,
            criterion,
            threshold,
            background_bias,
            seed,
            backend,
            device,
            json,
        } => segment(
            &dataset,
            &result,
            &masks,
            &criterion,
            threshold,
            background_bias,
            seed,
            &backend,
            &device,
            json,
        ),
    }
}

fn simulate(preset: &str, out: &std::path::Path, seed: u64) -> anyhow::Result<ExitCode> {
    let preset: Preset = preset.parse().map_err(|e: wheat3dgs::sim::SimError| usage(e.to_string()))?;
    let summary = wheat3dgs::sim::write_dataset(preset, seed, out)
        .with_context(|| format!("simulating preset {preset} into {}", out.display()))?;
    let i = &summary.info;
    let t = &summary.timings;
    println!(
        "{}: preset {} seed {}: {} heads ({} seen), {} views {}x{}, {} visible head instances, {} sparse points",
        out.display(),
        i.preset,
        i.seed,
        i.n_heads,
        i.heads_seen,
        i.n_views,
        i.width,
        i.height,
        i.visible_instances,
        i.n_points3d
    );
    println!(
        "time: {:.2} s total ({:.2} s scene, {:.2} s shadows, {:.2} s per view)",
        t.total_s,
        t.generate_s,
        t.shadow_map_s,
        t.mean_render_s()
    );
    Ok(ExitCode::SUCCESS)
}

fn traits(
    heads_dir: &Path,
    head_cloud: wheat3dgs::phenotype::HeadCloud,
    out: &Path,
    plot: Option<PathBuf>,
    rows: Option<PathBuf>,
    seed: u64,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::phenotype::{batch, rows as prow, TraitParams};
    if rows.is_some() && plot.is_none() {
        return Err(usage("--rows needs --plot (rows come from plot.json)"));
    }
    let plot = plot.map(|p| wheat3dgs::store::plot::PlotInfo::read(&p)).transpose()?;
    let t = std::time::Instant::now();
    let params = TraitParams::default();
    let measured = if heads_dir.is_file() {
        let ply = wheat3dgs::splat::ply::load_ply(heads_dir)?;
        let Some(inst) = ply.instances else {
            anyhow::bail!(
                "{}: expected an `instance` property (a model labelled by `wheatd segment`), found none",
                heads_dir.display()
            );
        };
        batch::measure_gaussian_heads(
            &ply.gaussians,
            &inst.labels,
            head_cloud,
            &params,
            plot.as_ref(),
            seed,
            heads_dir,
        )?
        .into_iter()
        .map(|(m, _)| m)
        .collect()
    } else {
        batch::measure_folder(heads_dir, &params, plot.as_ref(), seed)?
    };
    let records: Vec<_> = measured.iter().map(|m| m.record.clone()).collect();
    wheat3dgs::store::heads::write_heads_csv(out, &records)?;
    let ok = measured.iter().filter(|m| m.reason().is_none()).count();
    println!(
        "{}: {} heads, {} measured, in {:.2} s",
        out.display(),
        measured.len(),
        ok,
        t.elapsed().as_secs_f64()
    );
    for m in measured.iter().filter(|m| m.reason().is_some()) {
        println!("  head {}: no traits: {}", m.record.id, m.reason().unwrap_or_default());
    }
    if let Some(plot) = &plot {
        let rows_path = rows.unwrap_or_else(|| out.with_file_name("rows.csv"));
        let summaries = prow::row_summaries(&records, Some(plot));
        prow::write_rows_csv(&rows_path, &summaries)?;
        let anova = prow::anova_by_trait(&records);
        println!("{}: {} rows", rows_path.display(), summaries.len());
        for tr in [prow::Trait::Length, prow::Trait::Width, prow::Trait::Volume] {
            match anova.get(tr) {
                Some(a) => println!("  ANOVA {}: F = {:.2}, p = {:.3e}", tr.column(), a.f, a.p),
                None => println!("  ANOVA {}: not computable", tr.column()),
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn eval_traits(
    pred: &Path,
    reference: &Path,
    match_by: &str,
    tolerance_cm: f64,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::phenotype::agreement::{agreement, AgreementParams, MatchBy, Metrics};
    if !(tolerance_cm > 0.0 && tolerance_cm.is_finite()) {
        return Err(usage(format!("--tolerance-cm must be > 0, found {tolerance_cm}")));
    }
    let est = wheat3dgs::store::heads::read_heads_csv(pred)?;
    let refs = wheat3dgs::store::heads::read_heads_csv(reference)?;
    let params = AgreementParams {
        match_by: if match_by == "id" { MatchBy::Id } else { MatchBy::Centre },
        tolerance_m: tolerance_cm / 100.0,
        ..Default::default()
    };
    let report = agreement(&refs, &est, &params)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "matched {} of {} reference and {} estimated heads ({} unmatched reference, {} unmatched estimated)",
        report.pairs.len(),
        report.n_reference,
        report.n_estimate,
        report.unmatched_reference_ids.len(),
        report.unmatched_estimate_ids.len()
    );
    let f = |x: Option<f64>, prec: usize| x.map_or("-".to_string(), |v| format!("{v:.prec$}"));
    let line = |name: &str, m: &Metrics| {
        println!(
            "  {name:<22} n={:<4} rho={:<7} p={:<9} MAE={:<8} MAPE={}%",
            m.n,
            f(m.rho, 3),
            m.p.map_or("-".into(), |p| format!("{p:.2e}")),
            f(m.mae, 3),
            f(m.mape, 1)
        )
    };
    for t in &report.traits {
        println!("{}:", t.trait_.column());
        line("per instance", &t.all.per_instance);
        line("per row", &t.all.per_row);
        match &t.filtered {
            Some(fm) => {
                line("per instance, MCD", &fm.per_instance);
                line("per row, MCD", &fm.per_row);
                println!("  MCD filter dropped {} pairs", t.dropped_reference_ids.len());
            }
            None => println!("  MCD filter not applied: {}", t.filter_error.as_deref().unwrap_or("unknown")),
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn train(
    dataset: &std::path::Path,
    out: &std::path::Path,
    steps: u64,
    backend: &str,
    device: &str,
    max_gaussians: Option<usize>,
    seed: u64,
    image_cache_mb: u64,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::splat::train::{self, BackendKind, TrainConfig, TrainProgress};
    let backend: BackendKind = backend.parse().map_err(|e: train::TrainError| usage(e.to_string()))?;
    let device: wheat3dgs::splat::vulkan::DeviceSelector =
        device.parse().map_err(|e| usage(format!("--device: {e}")))?;
    let config = TrainConfig {
        seed,
        max_gaussians,
        image_cache_bytes: image_cache_mb.saturating_mul(1 << 20),
        ..TrainConfig::for_steps(steps)
    };
    config.validate().map_err(|e| usage(e.to_string()))?;
    let mut progress = TrainProgress::new(steps);
    let result = train::train_on(dataset, out, &config, backend, &device, |s| progress.update(s));
    progress.finish();
    let m = result.with_context(|| format!("training on {}", dataset.display()))?;
    let fmt = |v: Option<f32>, d: usize| v.map_or_else(|| "n/a".to_string(), |x| format!("{x:.d$}"));
    println!(
        "{}: {} steps ({} backend, seed {}) in {:.1} s ({:.2} steps/s): {} Gaussians, final loss {:.4}, \
         held-out PSNR {} dB SSIM {}, peak memory {}",
        out.display(),
        m.steps,
        m.backend,
        m.seed,
        m.time_s.train_s,
        m.steps_per_s,
        m.gaussians,
        m.final_loss,
        fmt(m.psnr, 2),
        fmt(m.ssim, 3),
        m.peak_rss_bytes.map_or_else(|| "n/a".to_string(), train::memory::human_bytes)
    );
    Ok(ExitCode::SUCCESS)
}

fn detect(
    dataset: &Path,
    detector: Option<String>,
    model: Option<PathBuf>,
    segmenter: Option<String>,
    encoder: Option<PathBuf>,
    decoder: Option<PathBuf>,
    config: Option<PathBuf>,
    ort_lib: Option<PathBuf>,
    ep: Vec<String>,
    tta: bool,
    no_overlay: bool,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::perceive::{detect_dataset, PerceiveConfig, PerceiveError};
    let mut cfg = match &config {
        Some(p) => PerceiveConfig::load(p).map_err(|e| usage(e.to_string()))?,
        None => PerceiveConfig::default(),
    };
    if let Some(d) = detector {
        cfg.detector = d.parse().map_err(usage)?;
    }
    if let Some(s) = segmenter {
        cfg.segmenter = s.parse().map_err(usage)?;
    }
    cfg.yolo.model = model.or(cfg.yolo.model);
    cfg.sam.encoder = encoder.or(cfg.sam.encoder);
    cfg.sam.decoder = decoder.or(cfg.sam.decoder);
    cfg.runtime.library = ort_lib.or(cfg.runtime.library);
    if !ep.is_empty() {
        cfg.runtime.execution_providers =
            ep.iter().map(|e| e.parse()).collect::<Result<_, _>>().map_err(usage)?;
    }
    cfg.yolo.tta |= tta;
    cfg.overlay &= !no_overlay;
    let report = match detect_dataset(dataset, &cfg) {
        Ok(r) => r,
        Err(e @ PerceiveError::Config(_)) => return Err(usage(e.to_string())),
        Err(e) => {
            return Err(anyhow::Error::new(e).context(format!("detecting heads in {}", dataset.display())))
        }
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    let n = report.views.len().max(1) as f64;
    let (det_s, seg_s): (f64, f64) =
        report.views.iter().fold((0.0, 0.0), |a, v| (a.0 + v.timings.detect_s, a.1 + v.timings.segment_s));
    println!(
        "{}: {} views, {} instances ({} + {}) in {:.2} s ({:.3} s detect + {:.3} s segment per view)",
        dataset.display(),
        report.views.len(),
        report.views.iter().map(|v| v.n_instances).sum::<usize>(),
        report.detector,
        report.segmenter,
        report.total_s,
        det_s / n,
        seg_s / n
    );
    if let Some(s) = &report.score {
        println!(
            "against gt/masks (heads >= {:.0}% visible, mask IoU >= {}): precision {:.3}, recall {:.3}, mean IoU {:.3} (tp {}, fp {}, fn {}, {} on hidden heads)",
            wheat3dgs::perceive::eval::MIN_VISIBILITY * 100.0,
            wheat3dgs::perceive::eval::IOU_MATCH,
            s.precision(),
            s.recall(),
            s.mean_iou(),
            s.tp,
            s.fp,
            s.fn_,
            s.ignored
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn segment(
    dataset: &Path,
    result: &Path,
    masks: &str,
    criterion: &str,
    threshold: Option<f64>,
    background_bias: f32,
    seed: u64,
    backend: &str,
    device: &str,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::segment3d::{segment_result_dir_on, SegmentParams};
    let mut params = SegmentParams::from_cli(masks, criterion, threshold, background_bias, seed)
        .map_err(|e| usage(e.to_string()))?;
    params.backend = backend.parse().map_err(|e: wheat3dgs::segment3d::SegmentError| usage(e.to_string()))?;
    let device: wheat3dgs::splat::vulkan::DeviceSelector =
        device.parse().map_err(|e| usage(format!("--device: {e}")))?;
    let seg = segment_result_dir_on(dataset, result, &params, &device)
        .with_context(|| format!("segmenting {} into {}", dataset.display(), result.display()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&seg.report())?);
    } else {
        seg.summary_lines(result).iter().for_each(|l| println!("{l}"));
    }
    Ok(ExitCode::SUCCESS)
}

fn eval_masks(dataset: &Path, result: &Path, iou: f64, json: bool) -> anyhow::Result<ExitCode> {
    use wheat3dgs::segment3d::{evaluate_result_dir, EvalParams};
    if !(iou > 0.0 && iou <= 1.0) {
        return Err(usage(format!("--iou: expected 0 < iou <= 1, found {iou}")));
    }
    let params = EvalParams { iou_threshold: iou, ..Default::default() };
    let report = evaluate_result_dir(dataset, result, &params).with_context(|| {
        format!("evaluating the masks of {} against {}", result.display(), dataset.display())
    })?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        report.summary_lines().iter().for_each(|l| println!("{l}"));
    }
    Ok(ExitCode::SUCCESS)
}

fn check_config(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    match Config::load(file) {
        Ok(cfg) => {
            println!(
                "{}: ok (rig {}, {} cameras, {} plots)",
                file.display(),
                cfg.rig.id,
                cfg.rig.cameras.len(),
                cfg.plots.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            for issue in &e.issues {
                println!("{}: {issue}", file.display());
            }
            Ok(ExitCode::from(2))
        }
    }
}

/// Maps a daemon result to the exit codes (config and usage errors: 2).
fn daemon_cmd(r: Result<(), wheat3dgs::daemon::DaemonError>) -> anyhow::Result<ExitCode> {
    match r {
        Ok(()) => Ok(ExitCode::SUCCESS),
        Err(e) if e.is_usage() => Err(usage(e.to_string())),
        Err(e) => Err(e.into()),
    }
}

fn usage(msg: impl Into<String>) -> anyhow::Error {
    UsageError(msg.into()).into()
}
