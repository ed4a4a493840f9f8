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
    /// Measure every per-head point cloud (`<id>.ply` or `<id>.txt` xyz, metres) of a folder.
    Traits {
        /// Folder of per-head point clouds.
        heads_dir: PathBuf,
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
        /// Compute backend; `cpu` (the reference implementation) is the only one today.
        #[arg(long, default_value = "cpu")]
        backend: String,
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
    /// Validate a config file; every error names its key path (exit 2 on errors).
    CheckConfig {
        /// The TOML config file.
        file: PathBuf,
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
}

/// An error that maps to exit code 2 (bad usage or bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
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
        Command::Train { dataset, out, steps, backend, max_gaussians, seed, image_cache_mb } => {
            train(&dataset, &out, steps, &backend, max_gaussians, seed, image_cache_mb)
        }
        Command::Traits { heads_dir, out, plot, rows, seed } => traits(&heads_dir, &out, plot, rows, seed),
        Command::Eval { what: EvalCommand::Traits { pred, reference, match_by, tolerance_cm, json } } => {
            eval_traits(&pred, &reference, &match_by, tolerance_cm, json)
        }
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
    let measured = batch::measure_folder(heads_dir, &TraitParams::default(), plot.as_ref(), seed)?;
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
    max_gaussians: Option<usize>,
    seed: u64,
    image_cache_mb: u64,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::splat::train::{self, BackendKind, TrainConfig, TrainProgress};
    let backend: BackendKind = backend.parse().map_err(|e: train::TrainError| usage(e.to_string()))?;
    let config = TrainConfig {
        seed,
        max_gaussians,
        image_cache_bytes: image_cache_mb.saturating_mul(1 << 20),
        ..TrainConfig::for_steps(steps)
    };
    config.validate().map_err(|e| usage(e.to_string()))?;
    let mut progress = TrainProgress::new(steps);
    let result = train::train(dataset, out, &config, backend, |s| progress.update(s));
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

fn usage(msg: impl Into<String>) -> anyhow::Error {
    UsageError(msg.into()).into()
}
