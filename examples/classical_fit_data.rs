//! Training samples of the classical detector for `scripts/fit_classical.py` (see
//! `wheat3dgs::perceive::classical::fit`), written as NumPy `.npy` files.
//!
//! ```text
//! classical_fit_data pixels  OUT.npy SEED DATASET...
//! classical_fit_data regions OUT.npy MODEL.json DATASET...
//! ```
//! Every view of each dataset with `gt/masks` is used.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use wheat3dgs::perceive::classical::filters::PIXEL_FEATURES;
use wheat3dgs::perceive::classical::{fit, ClassicalConfig, ClassicalModel, REGION_FEATURES};
use wheat3dgs::store::dataset::Dataset;

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn views(ds: &Dataset) -> Vec<String> {
    ds.views.iter().map(|v| v.name.clone()).collect()
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 4 {
        bail!("usage: classical_fit_data pixels OUT.npy SEED DATASET... | regions OUT.npy MODEL.json DATASET...");
    }
    let (mode, out) = (args[0].as_str(), PathBuf::from(&args[1]));
    let cfg = ClassicalConfig::default();
    let mut rows = Vec::new();
    let mut n_views = 0u64;
    let datasets = &args[3..];
    let (cols, model) = match mode {
        "pixels" => (PIXEL_FEATURES + 1, None),
        "regions" => (REGION_FEATURES + 1, Some(ClassicalModel::load(Path::new(&args[2]))?)),
        m => bail!("mode must be `pixels` or `regions`, found `{m}`"),
    };
    let seed: u64 = if mode == "pixels" { args[2].parse().context("SEED must be an integer")? } else { 0 };
    for root in datasets {
        let ds = Dataset::open(root).with_context(|| format!("dataset {root}"))?;
        for v in views(&ds) {
            let Some(gt) = ds.gt_masks(&v)? else { continue };
            let img = ds.load_image(&v)?;
            let r = match &model {
                None => fit::pixel_rows(&img, &gt, &cfg, seed, n_views, 4.0)?,
                Some(m) => fit::region_rows(&m.pixel, &img, &gt, &cfg)?,
            };
            rows.extend(r);
            n_views += 1;
        }
        eprintln!("{root}: {} rows so far", rows.len() / cols);
    }
    if n_views == 0 {
        bail!("no view with gt/masks in {datasets:?}");
    }
    fit::write_npy(&out, &rows, cols).with_context(|| format!("writing {}", out.display()))?;
    eprintln!("{}: {} rows of {cols} from {n_views} views", out.display(), rows.len() / cols);
    Ok(())
}
