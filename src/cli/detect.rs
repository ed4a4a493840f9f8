//! `wheatd detect`: 2D wheat head detection and segmentation of every view into
//! `DATASET/masks/<view>.json`, scored against `gt/masks` when the dataset has them.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// The dataset folder (images/, sparse/0).
    pub dataset: PathBuf,
    /// Detector: classical (no model files) or yolov5-onnx (needs --model).
    #[arg(long)]
    pub detector: Option<String>,
    /// YOLOv5 ONNX export (input `images` 1x3xSxS, output 1xNx(5+classes)).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Segmenter: classical or sam-onnx (needs --encoder and --decoder).
    #[arg(long)]
    pub segmenter: Option<String>,
    /// SAM image encoder ONNX (1x3x1024x1024 -> 1x256x64x64).
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// SAM decoder ONNX in the official export layout (also MobileSAM's).
    #[arg(long)]
    pub decoder: Option<PathBuf>,
    /// TOML file with a [perceive] table (thresholds, tiling, runtime); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// libonnxruntime.so to load (default: ORT_DYLIB_PATH, then the system library path).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// ONNX Runtime execution providers in order, comma-separated: cpu, cuda, tensorrt.
    #[arg(long, value_delimiter = ',')]
    pub ep: Vec<String>,
    /// Flip test-time augmentation of the YOLOv5 detector (4 passes per tile).
    #[arg(long)]
    pub tta: bool,
    /// Do not write overlay PNGs.
    #[arg(long)]
    pub no_overlay: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Output folder: write `masks/`, overlays and `masks.coco.json` here instead of into the
    /// dataset (which is then only read).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Do not detect: write `masks/<view>.json` from this COCO file (CVAT's or Label Studio's
    /// export with RLE masks, or a `masks.coco.json` of ours); images are matched to views by
    /// file name.
    #[arg(long, conflicts_with_all = ["detector", "model", "segmenter", "encoder", "decoder", "config", "tta", "out", "downscale", "max_resolution"])]
    pub import_coco: Option<PathBuf>,
    #[command(flatten)]
    pub resolution: wheat3dgs::pipeline::cli::ResolutionArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Args {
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
        out,
        import_coco,
        resolution,
    } = args;
    let resolution = resolution.resolve(wheat3dgs::geometry::Resolution::FULL).map_err(usage)?;
    if let Some(coco) = import_coco {
        let (views, instances) = wheat3dgs::perceive::import_coco(&dataset, &coco)
            .with_context(|| format!("importing {} into {}", coco.display(), dataset.display()))?;
        println!(
            "{}: {views} views, {instances} instances imported from {}",
            dataset.display(),
            coco.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    let out = out.unwrap_or_else(|| dataset.clone());
    detect(
        &dataset, &out, detector, model, segmenter, encoder, decoder, config, ort_lib, ep, tta, no_overlay,
        json, resolution,
    )
}

fn detect(
    dataset: &Path,
    out: &Path,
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
    resolution: wheat3dgs::geometry::Resolution,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::perceive::{detect_into, PerceiveConfig, PerceiveError};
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
    let ds = wheat3dgs::store::dataset::Dataset::open(dataset)
        .with_context(|| format!("detecting heads in {}", dataset.display()))?
        .with_resolution(resolution);
    let report = match detect_into(&ds, out, &cfg) {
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
