//! The report of a result folder: `report.html` (one self-contained page, no scripts, no
//! external resources; PNGs linked by relative path) and its figures `report-*.png`:
//! - `report-rows.png`: per-row distributions of length, width and volume (box + points),
//!   ground truth beside the estimates for simulated plots;
//! - `report-gt.png` (simulated plots): estimate against ground truth per trait, with y = x;
//! - `report-heldout-<view>.png`: each held-out render with its rendered instance masks, beside
//!   the photo with the ground-truth masks (or the bare photo);
//! - `report-timings.png`: seconds per stage;
//! - tables of the summary, rows, stage timings, quality and accuracy in the page.
//!
//! Owns the figures ([`plots`]) and the page ([`write_result_report`]); reads only the files
//! of the result folder (DESIGN.md §4) and the dataset.

pub mod plots;

use std::fmt::Write as _;
use std::path::Path;

use crate::metrics::PipelineMetrics;
use crate::summary::PlotSummary;
use wheat3dgs_core::store::atomic::{read_json, write_atomic};
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::heads::{read_heads_csv, HeadRecord};
use wheat3dgs_core::store::masks::ViewMasks;
use wheat3dgs_core::store::StoreError;
use wheat3dgs_phenotype::Trait;

/// Error while writing the report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("drawing a figure: {0}")]
    Draw(String),
    #[error("{0}")]
    Input(String),
}

/// Escapes text for HTML.
/// The error budget (`wheatd eval budget`) as a table: one row per stage and trait method.
fn budget_section(h: &mut String, b: &crate::budget::BudgetReport) {
    use wheat3dgs_phenotype::Trait;
    h.push_str("<h2>Error budget (ground truth substituted stage by stage)</h2>\n<table><tr><th>stage</th><th>method</th><th>heads</th><th>recall</th><th>precision</th>");
    for t in ["length", "width", "volume"] {
        let _ = write!(h, "<th>{t} bias %</th><th>{t} MAPE %</th><th>{t} &rho;</th>");
    }
    h.push_str("</tr>\n");
    let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:.d$}"));
    for s in &b.stages {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td>",
            esc(&s.stage),
            s.method.name(),
            s.heads,
            s.recall,
            s.precision
        );
        for tr in [Trait::Length, Trait::Width, Trait::Volume] {
            let t = s.traits.iter().find(|t| t.trait_ == tr);
            let _ = write!(
                h,
                "<td>{}</td><td>{}</td><td>{}</td>",
                f(t.and_then(|t| t.median_bias_pct), 1),
                f(t.and_then(|t| t.mape), 1),
                f(t.and_then(|t| t.rho), 2)
            );
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</table>\n<p>bias: median of estimate / truth - 1. Stage a measures the simulator's exact surfaces, b a model built from the ground truth lifted with gt masks, c the trained model lifted with gt masks, d the pipeline's own heads.</p>\n");
}

pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn num(v: Option<f64>, digits: usize) -> String {
    v.filter(|x| x.is_finite()).map_or_else(|| "–".to_string(), |x| format!("{x:.digits$}"))
}

const STYLE: &str = "body{font-family:sans-serif;max-width:1500px;margin:1em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}\
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}\
.warn{color:#a40}";

/// Writes `report.html` and its PNGs into the result folder `out` of dataset `ds`; needs
/// `heads.csv`, `summary.json` and `metrics.json` there. Returns the written files, relative
/// to `out`.
pub fn write_result_report(ds: &Dataset, out: &Path) -> Result<Vec<String>, ReportError> {
    let heads = read_heads_csv(out.join("heads.csv"))?;
    let summary =
        PlotSummary::read(out.join("summary.json")).map_err(|e| ReportError::Input(e.to_string()))?;
    let metrics: PipelineMetrics = read_json(out.join("metrics.json"))?;
    let gt = ds.gt_heads()?;
    let mut files = Vec::new();
    let mut h = String::new();
    let title = format!("Plot {} — scan {}", summary.plot_id, summary.scan_id);
    let _ = writeln!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n<h1>{}</h1>",
        esc(&title),
        esc(&title)
    );
    let q = &summary.quality;
    let _ = writeln!(
        h,
        "<table><tr><th>captured</th><td>{}</td></tr><tr><th>views</th><td>{} ({} used for training)</td></tr>\
         <tr><th>heads measured</th><td>{}</td></tr><tr><th>novel-view PSNR / SSIM</th><td>{} dB / {}</td></tr>\
         <tr><th>cameras missing</th><td>{}</td></tr><tr><th>msg_id</th><td>{}</td></tr></table>",
        esc(&summary.captured_at.to_string()),
        summary.n_views,
        q.views_used,
        summary.n_heads,
        num(q.psnr, 2),
        num(q.ssim, 3),
        if q.cameras_missing.is_empty() { "none".to_string() } else { format!("{:?}", q.cameras_missing) },
        esc(&summary.msg_id)
    );
    for w in &summary.warnings {
        let _ = writeln!(h, "<p class=\"warn\">warning: {}</p>", esc(w));
    }

    // Rows.
    h.push_str("<h2>Traits per row</h2>\n<table><tr><th>row</th><th>genotype</th><th>heads</th>");
    for t in Trait::ALL {
        let _ = write!(h, "<th>{} mean</th><th>sd</th><th>median</th>", t.column());
    }
    h.push_str("</tr>\n");
    for r in &summary.rows {
        let _ = write!(h, "<tr><td>{}</td><td>{}</td><td>{}</td>", r.row, esc(&r.genotype), r.n_heads);
        for s in [&r.length_cm, &r.width_cm, &r.volume_cm3] {
            let _ = write!(
                h,
                "<td>{}</td><td>{}</td><td>{}</td>",
                num(s.mean, 2),
                num(s.sd, 2),
                num(s.median, 2)
            );
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</table>\n<table><tr><th>ANOVA across rows</th><th>F</th><th>p</th></tr>\n");
    for (name, a) in [
        ("length_cm", &summary.anova.length_cm),
        ("width_cm", &summary.anova.width_cm),
        ("volume_cm3", &summary.anova.volume_cm3),
    ] {
        match a {
            Some(a) => {
                let _ = writeln!(h, "<tr><td>{name}</td><td>{}</td><td>{:.3e}</td></tr>", num(a.f, 2), a.p);
            }
            None => {
                let _ = writeln!(h, "<tr><td>{name}</td><td colspan=\"2\">not computable</td></tr>");
            }
        }
    }
    h.push_str("</table>\n");
    plots::trait_rows_png(&out.join("report-rows.png"), &heads, gt.as_deref())?;
    files.push("report-rows.png".to_string());
    h.push_str("<p><img src=\"report-rows.png\" alt=\"per-row trait distributions\"></p>\n");

    // Accuracy against ground truth.
    if let (Some(acc), Some(gt)) = (&metrics.accuracy, &gt) {
        let _ = write!(
            h,
            "<h2>Against ground truth (simulated plot)</h2>\n<p>{} heads estimated; ground truth has {} heads{}; \
             {} pairs matched by centre within {} cm.</p>\n",
            acc.heads,
            acc.gt_heads,
            acc.gt_heads_seen.map_or_else(String::new, |s| format!(" ({s} visible in some view)")),
            acc.traits.pairs.len(),
            crate::metrics::MATCH_TOLERANCE_M * 100.0
        );
        h.push_str(
            "<table><tr><th>trait</th><th>n</th><th>ρ</th><th>MAE</th><th>MAPE %</th><th>rows n</th>\
             <th>row ρ</th><th>row MAE</th><th>row MAPE %</th></tr>\n",
        );
        let mut panels = Vec::new();
        for ta in &acc.traits.traits {
            let (i, r) = (&ta.all.per_instance, &ta.all.per_row);
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                ta.trait_.column(),
                i.n,
                num(i.rho, 3),
                num(i.mae, 3),
                num(i.mape, 1),
                r.n,
                num(r.rho, 3),
                num(r.mae, 3),
                num(r.mape, 1)
            );
            let pairs = matched_values(&acc.traits.pairs, gt, &heads, ta.trait_);
            panels.push(plots::ScatterPanel {
                trait_: ta.trait_,
                pairs,
                caption: format!(
                    "{}: ρ = {}, MAPE = {} %",
                    ta.trait_.column(),
                    num(i.rho, 2),
                    num(i.mape, 1)
                ),
            });
        }
        h.push_str("</table>\n");
        if let Some(d) = &acc.detection {
            let (tp, fp, fn_) = (d.tp as u64, d.fp as u64, d.fn_ as u64);
            let ratio = |a: u64, b: u64| if b == 0 { None } else { Some(a as f64 / b as f64) };
            let _ = writeln!(
                h,
                "<p>2D detection against gt/masks: precision {}, recall {} (tp {tp}, fp {fp}, fn {fn_}).</p>",
                num(ratio(tp, tp + fp), 3),
                num(ratio(tp, tp + fn_), 3)
            );
        }
        match (&acc.masks, &acc.masks_error) {
            (Some(m), _) => {
                let _ = writeln!(
                    h,
                    "<p>Held-out instance masks against gt/masks: pixel IoU {:.3} (precision {:.3}, recall {:.3}); \
                     instances precision {:.3}, recall {:.3} at IoU ≥ {}; heads found {} of {} ({} merged, {} split).</p>",
                    m.pixel.iou,
                    m.pixel.precision,
                    m.pixel.recall,
                    m.instances.precision,
                    m.instances.recall,
                    m.iou_threshold,
                    m.heads.found,
                    m.heads.ground_truth,
                    m.heads.merged,
                    m.heads.split
                );
            }
            (None, Some(e)) => {
                let _ =
                    writeln!(h, "<p class=\"warn\">held-out mask evaluation not available: {}</p>", esc(e));
            }
            (None, None) => {}
        }
        plots::gt_scatter_png(&out.join("report-gt.png"), &panels)?;
        files.push("report-gt.png".to_string());
        h.push_str("<p><img src=\"report-gt.png\" alt=\"traits against ground truth\"></p>\n");
    }

    // Held-out views.
    let mut held = String::new();
    for v in ds.held_out_views() {
        let render_path = out.join("train/renders").join(format!("{}.png", v.name));
        let masks_path = out.join("instance_masks").join(format!("{}.json", v.name));
        if !render_path.is_file() || !masks_path.is_file() {
            continue;
        }
        let render = image::open(&render_path)
            .map_err(|err| StoreError::Image { path: render_path.clone(), err })?
            .into_rgb8();
        let inst = ViewMasks::read(&masks_path)?;
        let photo = ds.load_image(&v.name).ok();
        let gtm = ds.gt_masks(&v.name)?;
        let name = format!("report-heldout-{}.png", v.name);
        plots::heldout_png(&out.join(&name), &render, &inst, photo.as_ref(), gtm.as_ref())?;
        let _ = writeln!(
            held,
            "<h3>{}</h3><p><img src=\"{}\" alt=\"held-out view {}\"></p>",
            esc(&v.name),
            esc(&name),
            esc(&v.name)
        );
        files.push(name);
    }
    if !held.is_empty() {
        h.push_str(
            "<h2>Held-out views</h2>\n<p>Left: the model rendered from a camera it was not trained on, with its \
             3D instances (rendered masks) over it. Right: the photo",
        );
        h.push_str(if gt.is_some() { " with the ground-truth head masks.</p>\n" } else { ".</p>\n" });
        h.push_str(&held);
        h.push_str("<table><tr><th>view</th><th>PSNR dB</th><th>SSIM</th></tr>\n");
        for s in &metrics.nvs.views {
            let _ =
                writeln!(h, "<tr><td>{}</td><td>{:.2}</td><td>{:.3}</td></tr>", esc(&s.view), s.psnr, s.ssim);
        }
        h.push_str("</table>\n");
    }

    // Timings.
    h.push_str("<h2>Stages</h2>\n<table><tr><th>stage</th><th>seconds</th><th></th></tr>\n");
    for t in &metrics.timings {
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td>{:.2}</td><td>{}</td></tr>",
            esc(&t.stage),
            t.seconds,
            if t.reused { "kept from an earlier run" } else { "" }
        );
    }
    let _ = writeln!(h, "<tr><th>total</th><th>{:.2}</th><th></th></tr></table>", metrics.total_s);
    let c = &metrics.counts;
    let _ = writeln!(
        h,
        "<p>{} Gaussians ({} labelled as heads), {} heads, {} measured; detector instances: {}.</p>",
        c.gaussians,
        c.labelled_gaussians,
        c.heads,
        c.measured_heads,
        c.detected_instances.map_or_else(|| "masks reused".to_string(), |n| n.to_string())
    );
    let budget_path = out.join("budget.json");
    if budget_path.is_file() {
        let b: crate::budget::BudgetReport = read_json(&budget_path)?;
        budget_section(&mut h, &b);
    }
    let stages: Vec<(String, f64)> = metrics.timings.iter().map(|t| (t.stage.clone(), t.seconds)).collect();
    plots::timings_png(&out.join("report-timings.png"), &stages)?;
    files.push("report-timings.png".to_string());
    h.push_str("<p><img src=\"report-timings.png\" alt=\"seconds per stage\"></p>\n</body></html>\n");
    write_atomic(out.join("report.html"), h.as_bytes())?;
    files.push("report.html".to_string());
    Ok(files)
}

/// (ground truth, estimate) values of trait `t` for matched pairs.
fn matched_values(
    pairs: &[wheat3dgs_phenotype::agreement::MatchedPair],
    gt: &[HeadRecord],
    est: &[HeadRecord],
    t: Trait,
) -> Vec<(f64, f64)> {
    pairs
        .iter()
        .filter_map(|p| {
            let g = gt.iter().find(|h| h.id == p.reference_id)?;
            let e = est.iter().find(|h| h.id == p.estimate_id)?;
            Some((t.of(g)?, t.of(e)?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(id: u32, row: u32, l: f64) -> HeadRecord {
        HeadRecord {
            id,
            row,
            genotype: format!("G{row}"),
            centre: [0.1 * f64::from(row), 0.5, 0.6],
            length_cm: Some(l),
            width_cm: Some(l / 8.0),
            volume_cm3: Some(l * 0.6),
            curvature: Some(1.02),
            inclination_deg: Some(15.0),
            n_points: 500,
            n_views: 3,
        }
    }

    fn is_png(path: &Path) -> (u32, u32) {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
        let img = image::load_from_memory(&bytes).unwrap();
        (img.width(), img.height())
    }

    #[test]
    fn figures_are_valid_pngs_with_text_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let est: Vec<HeadRecord> = (0..12).map(|i| rec(i, 1 + i % 3, 6.0 + f64::from(i) * 0.3)).collect();
        let gt: Vec<HeadRecord> = (0..12).map(|i| rec(i, 1 + i % 3, 6.2 + f64::from(i) * 0.28)).collect();
        let p = dir.path().join("rows.png");
        plots::trait_rows_png(&p, &est, Some(&gt)).unwrap();
        assert_eq!(is_png(&p), (1500, 480));
        // Text and marks: the image is not blank and has both series colours.
        let img = image::open(&p).unwrap().into_rgb8();
        let dark = img.pixels().filter(|px| px.0.iter().all(|&c| c < 80)).count();
        assert!(dark > 500, "too few dark (text/axis) pixels: {dark}");
        let has = |c: [u8; 3]| img.pixels().any(|px| px.0 == c);
        assert!(has([31, 119, 180]) && has([255, 127, 14]), "both series drawn");

        let panels: Vec<plots::ScatterPanel> = Trait::ALL
            .iter()
            .map(|&t| plots::ScatterPanel {
                trait_: t,
                pairs: est.iter().zip(&gt).map(|(e, g)| (t.of(g).unwrap(), t.of(e).unwrap())).collect(),
                caption: t.column().to_string(),
            })
            .collect();
        let p = dir.path().join("gt.png");
        plots::gt_scatter_png(&p, &panels).unwrap();
        assert_eq!(is_png(&p), (1500, 500));
        let p = dir.path().join("t.png");
        plots::timings_png(&p, &[("train".into(), 3.0), ("detect".into(), 0.5)]).unwrap();
        assert_eq!(is_png(&p), (800, 128));
        // No data: still a valid figure saying so.
        let p = dir.path().join("empty.png");
        plots::trait_rows_png(&p, &[], None).unwrap();
        is_png(&p);
    }

    #[test]
    fn figures_are_deterministic() {
        let dir = tempfile::tempdir().unwrap();
        let est: Vec<HeadRecord> = (0..9).map(|i| rec(i, 1 + i % 3, 5.0 + f64::from(i))).collect();
        let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
        plots::trait_rows_png(&a, &est, None).unwrap();
        plots::trait_rows_png(&b, &est, None).unwrap();
        assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    }

    #[test]
    fn html_escapes_text() {
        assert_eq!(esc("<a href=\"x\">&</a>"), "&lt;a href=&quot;x&quot;&gt;&amp;&lt;/a&gt;");
        assert_eq!(num(None, 2), "–");
        assert_eq!(num(Some(f64::NAN), 2), "–");
        assert_eq!(num(Some(1.23456), 2), "1.23");
    }
}
