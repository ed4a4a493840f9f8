//! `wheatd segment`: 3D wheat head instances from per-view masks and `RESULT/gaussians.ply`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// The dataset folder (sparse/0, masks/ or gt/masks/).
    pub dataset: PathBuf,
    /// The result folder holding the trained gaussians.ply.
    pub result: PathBuf,
    /// Masks to lift: detected (DATASET/masks/, from `wheatd detect`) or gt (DATASET/gt/masks/).
    #[arg(long, default_value = "detected")]
    pub masks: String,
    /// Match criterion: iou (the reference code) or precision (the paper's text).
    #[arg(long, default_value = "iou")]
    pub criterion: String,
    /// Threshold of the criterion (default 0.6 for iou, 0.8 for precision).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// FlashSplat background bias, -1 < bias < 1 (the reference: 0).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub background_bias: f32,
    /// Seed of the order in which masks are visited.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Backend of the contribution accumulation: cpu (the reference) or vulkan (without a
    /// device it falls back to cpu with a warning).
    #[arg(long, default_value = "cpu")]
    pub backend: String,
    /// Vulkan device for `--backend vulkan` (an error with `cpu`): auto (the default), an index
    /// or a name substring.
    #[arg(long)]
    pub device: Option<String>,
    /// Print segmentation.json instead of the summary.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Args { dataset, result, masks, criterion, threshold, background_bias, seed, backend, device, json } =
        args;
    segment(&dataset, &result, &masks, &criterion, threshold, background_bias, seed, &backend, device, json)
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
    device: Option<String>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::segment3d::{segment_result_dir_on, SegmentParams};
    let mut params = SegmentParams::from_cli(masks, criterion, threshold, background_bias, seed)
        .map_err(|e| usage(e.to_string()))?;
    params.backend = backend.parse().map_err(|e: wheat3dgs::segment3d::SegmentError| usage(e.to_string()))?;
    let device = super::vulkan_device(params.backend.name(), device.as_deref())?;
    let seg = segment_result_dir_on(dataset, result, &params, &device)
        .with_context(|| format!("segmenting {} into {}", dataset.display(), result.display()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&seg.report())?);
    } else {
        seg.summary_lines(result).iter().for_each(|l| println!("{l}"));
    }
    Ok(ExitCode::SUCCESS)
}
