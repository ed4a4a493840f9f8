//! The report of a result folder: `report.html`, one self-contained page that can be mailed
//! on its own (no scripts, no external resources; every figure embedded as a
//! `data:image/png;base64,` image), and its figures, also written beside it as `report-*.png`:
//! - `report-rows.png`: per-row distributions of length, width and volume (box + points), each
//!   row named by its genotype with the number of heads of each box, ground truth beside the
//!   estimates for simulated plots, and a legend;
//! - `report-gt.png` (simulated plots): estimate against ground truth per trait, with y = x;
//! - `report-heldout-<view>.png`: each held-out render with its rendered instance masks, beside
//!   the photo with the ground-truth masks (or the bare photo);
//! - `report-timings.png`: seconds per stage;
//! - tables of the summary, rows, stage timings, quality and accuracy in the page, with units in
//!   the headers (`length (cm)`), p-values as `p < 0.001` or to 3 significant digits, and the
//!   reason when an ANOVA cannot be computed.
//!
//! The capture time (UTC in `summary.json`) is shown in the machine's time zone (`TZ`, else
//! `/etc/localtime`, else UTC) with its abbreviation and offset. The same inputs in the same
//! zone give the same bytes.
//!
//! Owns the figures ([`plots`]) and the page ([`write_result_report`]); reads only the files
//! of the result folder (DESIGN.md §4) and the dataset.

pub mod plots;
pub mod season;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine as _;
use jiff::tz::TimeZone;
use time::format_description::well_known::Rfc3339;
use time::{OffsetDateTime, UtcOffset};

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

/// Escapes text for HTML.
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

/// `x` to `digits` significant digits ([`wheat3dgs_core::text::significant`]); `–` when not
/// finite.
pub fn format_sig(x: f64, digits: usize) -> String {
    if x.is_finite() {
        wheat3dgs_core::text::significant(x, digits)
    } else {
        "–".to_string()
    }
}

/// A p-value as a breeder reads it: `p < 0.001` below 0.001, else `p = ` and 3 significant
/// digits; `–` when it is not a probability.
pub fn format_p(p: f64) -> String {
    if !p.is_finite() || p < 0.0 {
        "–".to_string()
    } else if p < 0.001 {
        "p < 0.001".to_string()
    } else {
        format!("p = {}", format_sig(p, 3))
    }
}

/// The time zone the report shows times in: the machine's (`TZ`, else `/etc/localtime`, via
/// jiff, which is safe in threaded programs unlike `time`'s local offset), else UTC.
pub fn system_zone() -> TimeZone {
    TimeZone::try_system().unwrap_or(TimeZone::UTC)
}

/// `t` as local time in `tz` with the zone: `2026-06-12 03:00 CEST (UTC+02:00)`, or
/// `2026-06-12 01:00 UTC` in UTC. Zones without an abbreviation show the offset only.
pub fn format_local_time(t: OffsetDateTime, tz: &TimeZone) -> String {
    let Ok(ts) = jiff::Timestamp::from_second(t.unix_timestamp()) else {
        // Outside jiff's range (years beyond ±9999): the UTC value as stored.
        return t.to_string();
    };
    let z = ts.to_zoned_datetime(tz.clone());
    let local = z.strftime("%Y-%m-%d %H:%M").to_string();
    let abbr = z.strftime("%Z").to_string();
    let offset = z.strftime("%:z").to_string();
    let numeric = abbr.is_empty() || abbr.starts_with(['+', '-']) || abbr.contains('/');
    if offset == "+00:00" && (numeric || abbr == "UTC") {
        format!("{local} UTC")
    } else if numeric {
        format!("{local} UTC{offset}")
    } else {
        format!("{local} {abbr} (UTC{offset})")
    }
}

/// Why the ANOVA of `t` across rows is missing from the summary, in the terms of its rule
/// (`wheat3dgs_phenotype::rows::anova_by_trait` over the same `heads.csv`: the rows with a
/// measured value are the groups; it needs two such rows, more heads than rows, and not
/// every value equal).
fn anova_missing_reason(heads: &[HeadRecord], t: Trait) -> String {
    let mut groups: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    for h in heads {
        if let Some(v) = t.of(h) {
            groups.entry(h.row).or_default().push(v);
        }
    }
    let k = groups.len();
    let n: usize = groups.values().map(Vec::len).sum();
    let mut values = groups.values().flatten();
    let first = values.clone().next().copied();
    if k == 0 {
        "not computable: no head has a measured value".to_string()
    } else if k == 1 {
        "not computable: heads were measured in only one row; comparing rows needs at least two".to_string()
    } else if n <= k {
        format!(
            "not computable: each of the {k} rows has a single measured head; at least one row needs \
             two or more to estimate the variation within rows"
        )
    } else if values.clone().any(|v| !v.is_finite()) {
        "not computable: some measured values are not finite numbers".to_string()
    } else if values.all(|&v| Some(v) == first) {
        "not computable: every head has the same value, so there is no variation to compare".to_string()
    } else {
        "not computable: the F test gave no finite p-value".to_string()
    }
}

/// An embedded figure: `<img src="data:image/png;base64,...">` of `png`.
fn figure(h: &mut String, png: &[u8], alt: &str) {
    let _ =
        writeln!(h, "<p><img src=\"data:image/png;base64,{}\" alt=\"{}\"></p>", BASE64.encode(png), esc(alt));
}

/// The title and the table of the scan: capture time in `tz`, views, heads, quality, ids;
/// then the summary's warnings.
fn summary_section(h: &mut String, summary: &PlotSummary, tz: &TimeZone) {
    let title = format!("Plot {} — scan {}", summary.plot_id, summary.scan_id);
    let _ = writeln!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n<h1>{}</h1>",
        esc(&title),
        esc(&title)
    );
    let q = &summary.quality;
    let utc = summary
        .captured_at
        .to_offset(UtcOffset::UTC)
        .format(&Rfc3339)
        .unwrap_or_else(|_| summary.captured_at.to_string());
    let _ = writeln!(
        h,
        "<table><tr><th>captured</th><td><time datetime=\"{}\">{}</time></td></tr>\
         <tr><th>views</th><td>{} ({} used for training)</td></tr>\
         <tr><th>heads measured</th><td>{}</td></tr><tr><th>novel-view PSNR / SSIM</th><td>{} dB / {}</td></tr>\
         <tr><th>cameras missing</th><td>{}</td></tr><tr><th>msg_id</th><td>{}</td></tr></table>",
        esc(&utc),
        esc(&format_local_time(summary.captured_at, tz)),
        summary.n_views,
        q.views_used,
        summary.n_heads,
        num(q.psnr, 2),
        num(q.ssim, 3),
        if q.cameras_missing.is_empty() {
            "none".to_string()
        } else {
            q.cameras_missing.iter().map(u32::to_string).collect::<Vec<_>>().join(", ")
        },
        esc(&summary.msg_id)
    );
    for w in &summary.warnings {
        let _ = writeln!(h, "<p class=\"warn\">warning: {}</p>", esc(w));
    }
}

/// The rows table (units in the headers), the ANOVA across rows (F and p to 3 significant
/// digits, the reason when missing) and the per-row figure (written to `rows_png`, embedded).
fn rows_section(
    h: &mut String,
    summary: &PlotSummary,
    heads: &[HeadRecord],
    gt: Option<&[HeadRecord]>,
    rows_png: &Path,
) -> Result<(), ReportError> {
    h.push_str(
        "<h2>Traits per row</h2>\n<table><tr><th rowspan=\"2\">row</th><th rowspan=\"2\">genotype</th>\
         <th rowspan=\"2\">heads (n)</th>",
    );
    for t in Trait::ALL {
        let _ = write!(h, "<th colspan=\"3\">{}</th>", esc(plots::unit(t)));
    }
    h.push_str("</tr>\n<tr>");
    for _ in Trait::ALL {
        h.push_str("<th>mean</th><th>sd</th><th>median</th>");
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
    h.push_str(
        "</table>\n<table><tr><th>one-way ANOVA across rows (genotypes)</th><th>F</th><th>p-value</th></tr>\n",
    );
    for (t, a) in [
        (Trait::Length, &summary.anova.length_cm),
        (Trait::Width, &summary.anova.width_cm),
        (Trait::Volume, &summary.anova.volume_cm3),
    ] {
        let name = esc(plots::unit(t));
        match a {
            Some(a) => {
                // F is null in the summary when infinite: every row constant, means differ.
                let f = a.f.map_or_else(|| "∞".to_string(), |f| format_sig(f, 3));
                let _ = writeln!(h, "<tr><td>{name}</td><td>{f}</td><td>{}</td></tr>", esc(&format_p(a.p)));
            }
            None => {
                let _ = writeln!(
                    h,
                    "<tr><td>{name}</td><td colspan=\"2\">{}</td></tr>",
                    esc(&anova_missing_reason(heads, t))
                );
            }
        }
    }
    h.push_str("</table>\n");
    let genotypes: BTreeMap<u32, String> = summary.rows.iter().map(|r| (r.row, r.genotype.clone())).collect();
    let png = plots::trait_rows_png(rows_png, heads, gt, &genotypes)?;
    figure(h, &png, "per-row trait distributions");
    Ok(())
}

/// Writes `report.html` and its PNGs into the result folder `out` of dataset `ds`, times in the
/// machine's zone ([`system_zone`]); needs `heads.csv`, `summary.json` and `metrics.json`
/// there. Returns the written files, relative to `out`.
pub fn write_result_report(ds: &Dataset, out: &Path) -> Result<Vec<String>, ReportError> {
    write_result_report_in(ds, out, &system_zone())
}

/// [`write_result_report`] with times shown in `tz`.
pub fn write_result_report_in(ds: &Dataset, out: &Path, tz: &TimeZone) -> Result<Vec<String>, ReportError> {
    let heads = read_heads_csv(out.join("heads.csv"))?;
    let summary =
        PlotSummary::read(out.join("summary.json")).map_err(|e| ReportError::Input(e.to_string()))?;
    let metrics: PipelineMetrics = read_json(out.join("metrics.json"))?;
    let gt = ds.gt_heads()?;
    let mut files = Vec::new();
    let mut h = String::new();
    summary_section(&mut h, &summary, tz);

    // Rows.
    rows_section(&mut h, &summary, &heads, gt.as_deref(), &out.join("report-rows.png"))?;
    files.push("report-rows.png".to_string());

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
            "<table><tr><th>trait</th><th>heads n</th><th>ρ</th><th>MAE (trait’s unit)</th><th>MAPE (%)</th><th>rows n</th>\
             <th>row ρ</th><th>row MAE (trait’s unit)</th><th>row MAPE (%)</th></tr>\n",
        );
        let mut panels = Vec::new();
        for ta in &acc.traits.traits {
            let (i, r) = (&ta.all.per_instance, &ta.all.per_row);
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(plots::unit(ta.trait_)),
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
                    plots::unit(ta.trait_),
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
        let png = plots::gt_scatter_png(&out.join("report-gt.png"), &panels)?;
        files.push("report-gt.png".to_string());
        figure(&mut h, &png, "traits against ground truth");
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
        // Files hold full-resolution masks; the render is at the working resolution.
        let inst = ds.masks_to_working(&ViewMasks::read(&masks_path)?)?;
        let photo = ds.load_image(&v.name).ok();
        let gtm = ds.gt_masks(&v.name)?;
        let name = format!("report-heldout-{}.png", v.name);
        let png = plots::heldout_png(&out.join(&name), &render, &inst, photo.as_ref(), gtm.as_ref())?;
        let _ = writeln!(held, "<h3>{}</h3>", esc(&v.name));
        figure(&mut held, &png, &format!("held-out view {}", v.name));
        files.push(name);
    }
    if !held.is_empty() {
        h.push_str(
            "<h2>Held-out views</h2>\n<p>Left: the model rendered from a camera it was not trained on, with its \
             3D instances (rendered masks) over it. Right: the photo",
        );
        h.push_str(if gt.is_some() { " with the ground-truth head masks.</p>\n" } else { ".</p>\n" });
        h.push_str(&held);
        h.push_str("<table><tr><th>view</th><th>PSNR (dB)</th><th>SSIM</th></tr>\n");
        for s in &metrics.nvs.views {
            let _ =
                writeln!(h, "<tr><td>{}</td><td>{:.2}</td><td>{:.3}</td></tr>", esc(&s.view), s.psnr, s.ssim);
        }
        h.push_str("</table>\n");
    }

    // Timings.
    h.push_str("<h2>Stages</h2>\n<table><tr><th>stage</th><th>time (s)</th><th></th></tr>\n");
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
    let png = plots::timings_png(&out.join("report-timings.png"), &stages)?;
    files.push("report-timings.png".to_string());
    figure(&mut h, &png, "seconds per stage");
    h.push_str("</body></html>\n");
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

    fn genotypes(n: u32) -> BTreeMap<u32, String> {
        (1..=n).map(|r| (r, format!("G{r}"))).collect()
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
        plots::trait_rows_png(&p, &est, Some(&gt), &genotypes(3)).unwrap();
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
        plots::trait_rows_png(&p, &[], None, &BTreeMap::new()).unwrap();
        is_png(&p);
    }

    #[test]
    fn figures_are_deterministic() {
        let dir = tempfile::tempdir().unwrap();
        let est: Vec<HeadRecord> = (0..9).map(|i| rec(i, 1 + i % 3, 5.0 + f64::from(i))).collect();
        let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
        plots::trait_rows_png(&a, &est, None, &genotypes(3)).unwrap();
        plots::trait_rows_png(&b, &est, None, &genotypes(3)).unwrap();
        assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    }

    #[test]
    fn p_values_and_f_read_as_a_breeder_expects() {
        for (p, want) in [
            (0.0, "p < 0.001"),
            (1e-12, "p < 0.001"),
            (0.000_999_6, "p < 0.001"),
            (0.001, "p = 0.00100"),
            (0.012_345, "p = 0.0123"),
            (0.049_96, "p = 0.0500"),
            (0.5, "p = 0.500"),
            (0.999_99, "p = 1.00"),
            (1.0, "p = 1.00"),
            (f64::NAN, "–"),
            (f64::INFINITY, "–"),
            (-0.1, "–"),
        ] {
            assert_eq!(format_p(p), want, "p = {p}");
        }
        for (x, want) in [
            (12.345, "12.3"),
            (1234.5, "1230"),
            (150.26, "150"),
            (9.996, "10.0"),
            (0.0, "0"),
            (-4.5678, "-4.57"),
            (0.000_123_45, "0.000123"),
            (1.234e-5, "1.23e-5"),
            (2.5e7, "2.50e7"),
            (f64::NAN, "–"),
        ] {
            assert_eq!(format_sig(x, 3), want, "x = {x}");
        }
    }

    #[test]
    fn capture_time_is_local_with_its_zone() {
        let summer = time::macros::datetime!(2026-06-12 01:00 UTC);
        let winter = time::macros::datetime!(2026-01-12 01:00 UTC);
        // Zurich's rule as a POSIX TZ string: no time zone database needed.
        let cet = TimeZone::posix("CET-1CEST,M3.5.0,M10.5.0/3").unwrap();
        let india = TimeZone::posix("<+0530>-5:30").unwrap();
        let fixed = TimeZone::fixed(jiff::tz::Offset::from_seconds(-3 * 3600).unwrap());
        for (t, tz, want) in [
            (summer, &cet, "2026-06-12 03:00 CEST (UTC+02:00)"),
            (winter, &cet, "2026-01-12 02:00 CET (UTC+01:00)"),
            (summer, &TimeZone::UTC, "2026-06-12 01:00 UTC"),
            (summer, &TimeZone::unknown(), "2026-06-12 01:00 UTC"),
            (summer, &india, "2026-06-12 06:30 UTC+05:30"),
            (summer, &fixed, "2026-06-11 22:00 UTC-03:00"),
        ] {
            assert_eq!(format_local_time(t, tz), want, "{tz:?}");
        }
        // The same instant stored with another offset shows the same local time.
        let shifted = summer.to_offset(time::UtcOffset::from_hms(9, 0, 0).unwrap());
        assert_eq!(format_local_time(shifted, &cet), "2026-06-12 03:00 CEST (UTC+02:00)");
        // With a time zone database the IANA zone agrees with its rule.
        if let Ok(zurich) = TimeZone::get("Europe/Zurich") {
            assert_eq!(format_local_time(summer, &zurich), "2026-06-12 03:00 CEST (UTC+02:00)");
        }
    }

    /// A head of `row` with length `l`, width `w` and volume `v` (absent when `None`).
    fn head(id: u32, row: u32, genotype: &str, l: f64, w: Option<f64>, v: Option<f64>) -> HeadRecord {
        HeadRecord {
            id,
            row,
            genotype: genotype.to_string(),
            centre: [0.3 * f64::from(row), 0.5, 0.6],
            length_cm: Some(l),
            width_cm: w,
            volume_cm3: v,
            curvature: Some(1.02),
            inclination_deg: Some(15.0),
            n_points: 500,
            n_views: 3,
        }
    }

    #[test]
    fn missing_anova_says_which_rule_it_fails() {
        let one_row: Vec<HeadRecord> =
            (0..4).map(|i| head(i, 1, "A", 6.0 + f64::from(i), None, None)).collect();
        let singles: Vec<HeadRecord> =
            (0..3).map(|i| head(i, i + 1, "A", 6.0 + f64::from(i), None, None)).collect();
        let equal: Vec<HeadRecord> = (0..6).map(|i| head(i, 1 + i % 2, "A", 6.0, Some(1.0), None)).collect();
        for (heads, t, want) in [
            (&[][..], Trait::Length, "no head has a measured value"),
            (&equal[..], Trait::Volume, "no head has a measured value"),
            (&one_row[..], Trait::Length, "only one row"),
            (&singles[..], Trait::Length, "each of the 3 rows has a single measured head"),
            (&equal[..], Trait::Length, "every head has the same value"),
            (&equal[..], Trait::Width, "every head has the same value"),
        ] {
            let why = anova_missing_reason(heads, t);
            assert!(why.starts_with("not computable: ") && why.contains(want), "{t:?}: {why}");
        }
        // The rule is the phenotype crate's: where it gives no ANOVA, a reason is found; where
        // it gives one, the cases above do not apply.
        for heads in [&one_row[..], &singles[..], &equal[..]] {
            let a = wheat3dgs_phenotype::rows::anova_by_trait(heads);
            assert!(a.length_cm.is_none() && a.width_cm.is_none() && a.volume_cm3.is_none());
        }
    }

    /// A dataset of one view and a result folder with heads, summary and metrics: two rows with
    /// clearly different lengths (ANOVA p < 0.001), equal widths (no ANOVA) and overlapping
    /// volumes (an ordinary p), genotype names that need escaping.
    fn result_folder(root: &Path) -> (Dataset, std::path::PathBuf, PlotSummary) {
        use wheat3dgs_core::geometry::{Intrinsics, Pose, View};
        use wheat3dgs_core::store::dataset::DatasetWriter;
        let w = DatasetWriter::create(root.join("ds")).unwrap();
        w.write_image("p1_c01", &image::RgbImage::from_pixel(8, 6, image::Rgb([90, 120, 60]))).unwrap();
        let view = View {
            name: "p1_c01".into(),
            camera: 1,
            position: 1,
            intrinsics: Intrinsics::from_hfov(8, 6, 60.0),
            pose: Pose::identity(),
        };
        w.write_cameras(&[view], &[]).unwrap();
        let ds = Dataset::open(root.join("ds")).unwrap();
        let out = root.join("out");
        std::fs::create_dir_all(&out).unwrap();
        let mut heads = Vec::new();
        for i in 0..5u32 {
            let k = f64::from(i);
            heads.push(head(i, 1, "CH Nara", 6.0 + 0.1 * k, Some(1.0), Some(5.0 + k)));
            heads.push(head(10 + i, 2, "Arina & <Co>", 9.0 + 0.1 * k, Some(1.0), Some(5.5 + k)));
        }
        wheat3dgs_core::store::heads::write_heads_csv(out.join("heads.csv"), &heads).unwrap();
        let rows = wheat3dgs_phenotype::rows::row_summaries(&heads, None);
        let anova = wheat3dgs_phenotype::rows::anova_by_trait(&heads);
        let summary = PlotSummary::new(crate::summary::SummaryInput {
            rig_id: "fip-1",
            scan_id: "20260612T0100Z",
            plot_id: "plot_07",
            captured_at: time::macros::datetime!(2026-06-12 01:00 UTC),
            n_views: 1,
            rows: &rows,
            anova: &anova,
            quality: crate::summary::Quality::default(),
            warnings: vec![],
        })
        .unwrap();
        summary.write_json(out.join("summary.json")).unwrap();
        use wheat3dgs_splat::train::{CacheReport, DensifyCounts, ScheduleReport, Timings, TrainMetrics};
        let train = TrainMetrics {
            backend: "cpu".into(),
            device: None,
            driver: None,
            gpu_fallback: None,
            seed: 1,
            steps: 10,
            psnr: None,
            ssim: None,
            held_out: vec![],
            eval_split: String::new(),
            resolution: Default::default(),
            train_views: 1,
            gaussians: 100,
            initial_gaussians: 100,
            init: "points".into(),
            max_gaussians: None,
            final_loss: 0.1,
            time_s: Timings::default(),
            steps_per_s: 10.0,
            peak_rss_bytes: None,
            peak_backend_bytes: 0,
            densify: DensifyCounts::default(),
            scene_extent: 1.0,
            schedule: ScheduleReport {
                densify_from: 0,
                densify_until: 0,
                densify_interval: 1,
                opacity_reset_interval: 1,
                sh_degree_interval: 1,
                position_lr_steps: 10,
            },
            image_cache: CacheReport { budget_bytes: 0, peak_bytes: 0, hits: 0, misses: 0 },
        };
        let metrics = PipelineMetrics {
            schema: crate::metrics::METRICS_SCHEMA.into(),
            nvs: crate::metrics::Nvs::default(),
            counts: crate::metrics::Counts::default(),
            timings: vec![crate::metrics::StageTiming { stage: "train".into(), seconds: 1.5, reused: false }],
            total_s: 1.5,
            train,
            accuracy: None,
        };
        wheat3dgs_core::store::atomic::write_json(out.join("metrics.json"), &metrics).unwrap();
        (ds, out, summary)
    }

    #[test]
    fn report_is_one_mailable_page_a_breeder_reads() {
        let dir = tempfile::tempdir().unwrap();
        let (ds, out, summary) = result_folder(dir.path());
        let (length, volume) = (summary.anova.length_cm.unwrap(), summary.anova.volume_cm3.unwrap());
        assert!(
            length.p < 0.001 && volume.p >= 0.001 && summary.anova.width_cm.is_none(),
            "{:?}",
            summary.anova
        );
        let cet = TimeZone::posix("CET-1CEST,M3.5.0,M10.5.0/3").unwrap();
        let files = write_result_report_in(&ds, &out, &cet).unwrap();
        assert_eq!(files, ["report-rows.png", "report-timings.png", "report.html"]);
        let html = std::fs::read_to_string(out.join("report.html")).unwrap();

        // Genotype names, escaped; units in the headers.
        assert!(html.contains("<td>CH Nara</td>") && html.contains("<td>Arina &amp; &lt;Co&gt;</td>"));
        assert!(!html.contains("Arina & <Co>"));
        for unit in ["length (cm)", "width (cm)", "volume (cm³)"] {
            assert!(html.contains(&format!("<th colspan=\"3\">{unit}</th>")), "{unit} header");
            assert!(html.contains(&format!("<tr><td>{unit}</td>")), "{unit} ANOVA row");
        }
        // p-values: below 0.001 as such, else 3 significant digits; F to 3 significant digits.
        let anova_row = |unit: &str| {
            let start = html.find(&format!("<tr><td>{unit}</td>")).unwrap();
            html[start..].lines().next().unwrap().to_string()
        };
        assert!(anova_row("length (cm)").contains("<td>p &lt; 0.001</td>"), "{}", anova_row("length (cm)"));
        let v = anova_row("volume (cm³)");
        let p = format_p(volume.p);
        assert!(p.starts_with("p = 0.") && v.contains(&format!("<td>{p}</td>")), "{v}");
        let digits: String = p.trim_start_matches("p = 0.").trim_start_matches('0').to_string();
        assert_eq!(digits.len(), 3, "3 significant digits: {p}");
        let f = format_sig(volume.f.unwrap(), 3);
        assert!(v.contains(&format!("<td>{f}</td>")), "{v}");
        // The missing ANOVA says why.
        assert!(
            anova_row("width (cm)").contains(
                "not computable: every head has the same value, so there is no variation to compare"
            ),
            "{}",
            anova_row("width (cm)")
        );
        // Local time with its zone; the stored UTC instant kept machine-readable.
        assert!(
            html.contains("<time datetime=\"2026-06-12T01:00:00Z\">2026-06-12 03:00 CEST (UTC+02:00)</time>"),
            "{}",
            &html[..html.find("<h2>").unwrap_or(0)]
        );

        // Self-contained: every figure embedded, none linked, and the embedded bytes are the
        // PNGs written beside the page.
        assert!(!html.contains("src=\"report-") && !html.contains("href="), "a linked file");
        let embedded: Vec<Vec<u8>> = html
            .split("src=\"data:image/png;base64,")
            .skip(1)
            .map(|s| BASE64.decode(s.split('"').next().unwrap()).unwrap())
            .collect();
        assert_eq!(html.matches("src=\"").count(), embedded.len());
        assert_eq!(embedded.len(), 2);
        assert_eq!(embedded[0], std::fs::read(out.join("report-rows.png")).unwrap());
        assert_eq!(embedded[1], std::fs::read(out.join("report-timings.png")).unwrap());

        // Deterministic: the same inputs in the same zone give the same bytes.
        write_result_report_in(&ds, &out, &cet).unwrap();
        assert_eq!(std::fs::read_to_string(out.join("report.html")).unwrap(), html);
        // Another zone changes only the time shown.
        write_result_report_in(&ds, &out, &TimeZone::UTC).unwrap();
        let utc = std::fs::read_to_string(out.join("report.html")).unwrap();
        assert!(utc.contains(">2026-06-12 01:00 UTC</time>"));
        assert!(utc.replace("2026-06-12 01:00 UTC", "2026-06-12 03:00 CEST (UTC+02:00)") == html);
    }

    #[test]
    fn rows_figure_has_a_legend_and_its_rows_labelled() {
        let dir = tempfile::tempdir().unwrap();
        let est: Vec<HeadRecord> = (0..12).map(|i| rec(i, 1 + i % 3, 6.0 + f64::from(i) * 0.3)).collect();
        let gt: Vec<HeadRecord> = (0..12).map(|i| rec(i, 1 + i % 3, 6.2 + f64::from(i) * 0.28)).collect();
        let p = dir.path().join("rows.png");
        let png = plots::trait_rows_png(&p, &est, Some(&gt), &genotypes(3)).unwrap();
        assert_eq!(png, std::fs::read(&p).unwrap(), "returned bytes are the file");
        // The legend's swatches: both series colours in the title strip (formerly text only).
        let img = image::load_from_memory(&png).unwrap().into_rgb8();
        let in_strip = |c: [u8; 3]| (0..img.width()).any(|x| (0..36).any(|y| img.get_pixel(x, y).0 == c));
        assert!(in_strip([31, 119, 180]) && in_strip([255, 127, 14]), "legend swatches");
        // Names on the axis: other genotype names draw another figure.
        let other: BTreeMap<u32, String> = (1..=3).map(|r| (r, format!("Variety {r}"))).collect();
        let q = dir.path().join("rows2.png");
        assert_ne!(plots::trait_rows_png(&q, &est, Some(&gt), &other).unwrap(), png);
        // A row of the summary without heads is shown (n = 0), so the figure changes too.
        let mut four = genotypes(3);
        four.insert(4, "G4".into());
        assert_ne!(plots::trait_rows_png(&q, &est, Some(&gt), &four).unwrap(), png);
    }

    #[test]
    fn html_escapes_text() {
        assert_eq!(esc("<a href=\"x\">&</a>"), "&lt;a href=&quot;x&quot;&gt;&amp;&lt;/a&gt;");
        assert_eq!(num(None, 2), "–");
        assert_eq!(num(Some(f64::NAN), 2), "–");
        assert_eq!(num(Some(1.23456), 2), "1.23");
    }
}
