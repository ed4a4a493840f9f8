//! The PNG figures of the report, drawn with `plotters` on its bitmap backend into an RGB
//! buffer and encoded with `image` (so plotters' own encoder and a second `image` version are
//! not built). Text uses DejaVu Sans embedded from the `dejavu` crate through plotters'
//! `ab_glyph` feature: no fontconfig, no system fonts.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::OnceLock;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::ReportError;
use wheat3dgs_core::store::atomic::write_atomic;
use wheat3dgs_core::store::heads::HeadRecord;
use wheat3dgs_core::store::masks::ViewMasks;
use wheat3dgs_core::store::StoreError;
use wheat3dgs_phenotype::Trait;

const FONT: &str = "sans-serif";
const EST: RGBColor = RGBColor(31, 119, 180);
const GT: RGBColor = RGBColor(255, 127, 14);

/// Registers the embedded font once; plotters needs it before any text is drawn.
fn font() -> Result<(), ReportError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(ReportError::Draw("the embedded DejaVu Sans font cannot be parsed".into()))
    }
}

fn draw_err<E: std::fmt::Debug>(e: E) -> ReportError {
    ReportError::Draw(format!("{e:?}"))
}

/// Encodes an RGB buffer as PNG, writes it atomically and returns the PNG bytes (which the
/// page embeds).
pub fn write_png(path: &Path, rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, ReportError> {
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        rgb,
        width,
        height,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|err| StoreError::Image { path: path.to_path_buf(), err })?;
    write_atomic(path, &png)?;
    Ok(png)
}

/// Draws `f` on a white `width` x `height` canvas, writes it as PNG and returns the PNG bytes.
fn canvas(
    path: &Path,
    width: u32,
    height: u32,
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), ReportError>,
) -> Result<Vec<u8>, ReportError> {
    font()?;
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        f(&root)?;
        root.present().map_err(draw_err)?;
    }
    write_png(path, &buf, width, height)
}

/// Quantile `q` of sorted values, linear interpolation.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] + (sorted[j] - sorted[i]) * frac
}

/// Padded range of `values` (a unit range around a single value).
fn range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return None;
    }
    let pad = if hi > lo { 0.08 * (hi - lo) } else { 0.5f64.max(lo.abs() * 0.1) };
    Some((lo - pad, hi + pad))
}

/// The trait with its unit, as the report's axes and table headers name it: `length (cm)`.
pub fn unit(t: Trait) -> &'static str {
    match t {
        Trait::Length => "length (cm)",
        Trait::Width => "width (cm)",
        Trait::Volume => "volume (cm³)",
    }
}

/// `name` cut to at most `max` characters, with `…` when cut.
fn fit(name: &str, max: usize) -> String {
    if name.chars().count() <= max {
        name.to_string()
    } else {
        let mut s: String = name.chars().take(max.saturating_sub(1)).collect();
        s.push('…');
        s
    }
}

/// The x-axis name of a row: its genotype, or `row <n>` when the row has none.
fn row_label(row: u32, genotypes: &BTreeMap<u32, String>) -> String {
    match genotypes.get(&row).map(|g| g.trim()) {
        Some(g) if !g.is_empty() => g.to_string(),
        _ => format!("row {row}"),
    }
}

/// Draws the legend: per entry a swatch (a box with its median line and a head dot in the
/// series colour) and its label, left to right from `x`; returns the x after the last entry.
fn legend(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    entries: &[(RGBColor, &str)],
    mut x: i32,
    y: i32,
) -> Result<i32, ReportError> {
    let style = (FONT, 15).into_text_style(area);
    for &(colour, label) in entries {
        area.draw(&Rectangle::new([(x, y), (x + 24, y + 14)], colour.mix(0.18).filled()))
            .map_err(draw_err)?;
        area.draw(&Rectangle::new([(x, y), (x + 24, y + 14)], colour.stroke_width(1))).map_err(draw_err)?;
        area.draw(&PathElement::new(vec![(x, y + 7), (x + 24, y + 7)], colour.stroke_width(2)))
            .map_err(draw_err)?;
        area.draw(&Circle::new((x + 12, y + 7), 3, colour.filled())).map_err(draw_err)?;
        area.draw_text(label, &style, (x + 30, y)).map_err(draw_err)?;
        let (w, _) = area.estimate_text_size(label, &style).map_err(draw_err)?;
        x += 30 + i32::try_from(w).unwrap_or(200) + 28;
    }
    Ok(x)
}

/// Per-row distributions of length, width and volume: a box (quartiles, median, min–max
/// whiskers) and every head as a point, estimates in blue and, when given, ground truth in
/// orange beside them; the x axis names each row by its genotype (`genotypes`: row number →
/// genotype, from the summary; rows listed there without heads are shown with n = 0), the
/// number of heads of each box is written above it, and a legend names the colours. Points
/// are spread sideways by a fixed sequence (no randomness). Returns the PNG bytes.
pub fn trait_rows_png(
    path: &Path,
    est: &[HeadRecord],
    gt: Option<&[HeadRecord]>,
    genotypes: &BTreeMap<u32, String>,
) -> Result<Vec<u8>, ReportError> {
    canvas(path, 1500, 480, |root| {
        let (top, body) = root.split_vertically(36);
        let title_style = (FONT, 18).into_text_style(&top);
        let title = "Traits per row (genotype)";
        top.draw_text(title, &title_style, (12, 9)).map_err(draw_err)?;
        let (tw, _) = top.estimate_text_size(title, &title_style).map_err(draw_err)?;
        let mut entries = vec![(EST, "estimate (this scan)")];
        if gt.is_some() {
            entries.push((GT, "ground truth (simulated plot)"));
        }
        let x = legend(&top, &entries, 12 + i32::try_from(tw).unwrap_or(240) + 40, 11)?;
        top.draw_text(
            "box: quartiles, line: median, whiskers: min–max, dots: heads, n: heads in the box",
            &(FONT, 13).into_text_style(&top).color(&BLACK.mix(0.7)),
            (x, 12),
        )
        .map_err(draw_err)?;
        let rows: Vec<u32> = est
            .iter()
            .chain(gt.unwrap_or(&[]))
            .map(|h| h.row)
            .chain(genotypes.keys().copied())
            .collect::<BTreeSet<u32>>()
            .into_iter()
            .collect();
        let lines = if gt.is_some() { 2 } else { 1 };
        for (area, t) in body.split_evenly((1, 3)).iter().zip(Trait::ALL) {
            let values = |hs: &[HeadRecord], row: u32| {
                let mut v: Vec<f64> = hs.iter().filter(|h| h.row == row).filter_map(|h| t.of(h)).collect();
                v.sort_by(f64::total_cmp);
                v
            };
            let all = est.iter().chain(gt.unwrap_or(&[])).filter_map(|h| t.of(h));
            let Some((lo, hi)) = range(all) else {
                area.draw_text(
                    &format!("{}: no measured heads", unit(t)),
                    &(FONT, 16).into_text_style(area),
                    (20, 40),
                )
                .map_err(draw_err)?;
                continue;
            };
            let n = rows.len().max(1);
            let (margin, x_area, y_area) = (10u32, 44u32, 55u32);
            let (w_px, h_px) = area.dim_in_pixel();
            let plot_w = f64::from(w_px.saturating_sub(2 * margin + y_area).max(1));
            let plot_h = f64::from(h_px.saturating_sub(2 * margin + x_area).max(60));
            // Room above the data for the "n = k" lines (15 px each).
            let label_px = 15.0 * f64::from(lines) + 4.0;
            let hi = hi + (hi - lo) * label_px / (plot_h - label_px).max(1.0);
            let px_per_row = plot_w / n as f64;
            let max_chars = ((px_per_row / 7.5).floor() as usize).max(3);
            let names: Vec<String> = rows.iter().map(|&r| fit(&row_label(r, genotypes), max_chars)).collect();
            let mut chart = ChartBuilder::on(area)
                .margin(margin)
                .x_label_area_size(x_area)
                .y_label_area_size(y_area)
                .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), lo..hi)
                .map_err(draw_err)?;
            let fmt = |x: &f64| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < names.len() {
                    names[i as usize].clone()
                } else {
                    String::new()
                }
            };
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(2 * n + 1)
                .x_label_formatter(&fmt)
                .x_desc("genotype")
                .y_desc(unit(t))
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .draw()
                .map_err(draw_err)?;
            for (i, &row) in rows.iter().enumerate() {
                let sets: [(Option<&[HeadRecord]>, RGBColor, f64, i32); 2] =
                    [(Some(est), EST, if gt.is_some() { -0.18 } else { 0.0 }, 0), (gt, GT, 0.18, 1)];
                for (hs, colour, off, line) in sets {
                    let Some(hs) = hs else { continue };
                    let v = values(hs, row);
                    let x = i as f64 + off;
                    let count =
                        if px_per_row >= 48.0 { format!("n = {}", v.len()) } else { v.len().to_string() };
                    let style = (FONT, 12)
                        .into_text_style(area)
                        .color(&colour)
                        .pos(Pos::new(HPos::Center, VPos::Top));
                    chart
                        .draw_series(
                            [EmptyElement::at((x, hi)) + Text::new(count, (0, 2 + 15 * line), style)],
                        )
                        .map_err(draw_err)?;
                    if v.is_empty() {
                        continue;
                    }
                    let (q1, med, q3) = (quantile(&v, 0.25), quantile(&v, 0.5), quantile(&v, 0.75));
                    let (mn, mx) = (v[0], v[v.len() - 1]);
                    let bw = 0.13;
                    chart
                        .draw_series([
                            Rectangle::new([(x - bw, q1), (x + bw, q3)], colour.mix(0.18).filled()),
                            Rectangle::new([(x - bw, q1), (x + bw, q3)], colour.stroke_width(1)),
                        ])
                        .map_err(draw_err)?;
                    chart
                        .draw_series([
                            PathElement::new(vec![(x - bw, med), (x + bw, med)], colour.stroke_width(2)),
                            PathElement::new(vec![(x, q3), (x, mx)], colour.stroke_width(1)),
                            PathElement::new(vec![(x, q1), (x, mn)], colour.stroke_width(1)),
                            PathElement::new(
                                vec![(x - bw / 2.0, mx), (x + bw / 2.0, mx)],
                                colour.stroke_width(1),
                            ),
                            PathElement::new(
                                vec![(x - bw / 2.0, mn), (x + bw / 2.0, mn)],
                                colour.stroke_width(1),
                            ),
                        ])
                        .map_err(draw_err)?;
                    chart
                        .draw_series(v.iter().enumerate().map(|(k, &y)| {
                            // Golden-ratio sequence: evenly spread, deterministic offsets.
                            let dx = ((k as f64 * 0.618_034).fract() - 0.5) * 1.6 * bw;
                            Circle::new((x + dx, y), 2, colour.mix(0.7).filled())
                        }))
                        .map_err(draw_err)?;
                }
            }
        }
        Ok(())
    })
}

/// One panel of [`gt_scatter_png`]: a trait's (ground truth, estimate) pairs and a caption line.
#[derive(Clone, Debug)]
pub struct ScatterPanel {
    pub trait_: Trait,
    pub pairs: Vec<(f64, f64)>,
    pub caption: String,
}

/// Estimated against ground-truth values, one panel per trait, with the line y = x. Returns
/// the PNG bytes.
pub fn gt_scatter_png(path: &Path, panels: &[ScatterPanel]) -> Result<Vec<u8>, ReportError> {
    let n = panels.len().max(1);
    canvas(path, 500 * n as u32, 500, |root| {
        for (area, p) in root.split_evenly((1, n)).iter().zip(panels) {
            let Some((lo, hi)) = range(p.pairs.iter().flat_map(|&(a, b)| [a, b])) else {
                area.draw_text(
                    &format!("{}: no matched heads", unit(p.trait_)),
                    &(FONT, 16).into_text_style(area),
                    (20, 40),
                )
                .map_err(draw_err)?;
                continue;
            };
            let mut chart = ChartBuilder::on(area)
                .caption(&p.caption, (FONT, 15))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(lo..hi, lo..hi)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc(format!("ground truth {}", unit(p.trait_)))
                .y_desc(format!("estimate {}", unit(p.trait_)))
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .draw()
                .map_err(draw_err)?;
            chart
                .draw_series([PathElement::new(vec![(lo, lo), (hi, hi)], BLACK.mix(0.6).stroke_width(1))])
                .map_err(draw_err)?;
            chart
                .draw_series(p.pairs.iter().map(|&(g, e)| Circle::new((g, e), 3, EST.mix(0.75).filled())))
                .map_err(draw_err)?;
        }
        Ok(())
    })
}

/// Horizontal bars of seconds per stage. Returns the PNG bytes.
pub fn timings_png(path: &Path, stages: &[(String, f64)]) -> Result<Vec<u8>, ReportError> {
    let n = stages.len().max(1);
    canvas(path, 800, 60 + 34 * n as u32, |root| {
        let max = stages.iter().map(|s| s.1).fold(0.0f64, f64::max).max(1e-3) * 1.15;
        let mut chart = ChartBuilder::on(root)
            .caption("Seconds per stage", (FONT, 16))
            .margin(10)
            .x_label_area_size(28)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..max, -0.5f64..(n as f64 - 0.5))
            .map_err(draw_err)?;
        let fmt = |y: &f64| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < stages.len() {
                stages[stages.len() - 1 - i as usize].0.clone()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(2 * n + 1)
            .y_label_formatter(&fmt)
            .label_style((FONT, 13))
            .draw()
            .map_err(draw_err)?;
        chart
            .draw_series(stages.iter().rev().enumerate().map(|(i, s)| {
                Rectangle::new([(0.0, i as f64 - 0.35), (s.1, i as f64 + 0.35)], EST.mix(0.8).filled())
            }))
            .map_err(draw_err)?;
        Ok(())
    })
}

/// `left` and `right` side by side (heights may differ; the canvas is white elsewhere).
pub fn side_by_side(left: &RgbImage, right: &RgbImage) -> RgbImage {
    let gap = 8;
    let w = left.width() + gap + right.width();
    let h = left.height().max(right.height());
    let mut out = RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    image::imageops::replace(&mut out, left, 0, 0);
    image::imageops::replace(&mut out, right, i64::from(left.width() + gap), 0);
    out
}

/// A held-out render with its rendered instance masks over it, beside the photo with the
/// ground-truth masks (when given) or the bare photo. Returns the PNG bytes.
pub fn heldout_png(
    path: &Path,
    render: &RgbImage,
    instances: &ViewMasks,
    photo: Option<&RgbImage>,
    gt: Option<&ViewMasks>,
) -> Result<Vec<u8>, ReportError> {
    let left = wheat3dgs_perceive::overlay::render_overlay(render, instances);
    let img = match (photo, gt) {
        (Some(p), Some(g)) => side_by_side(&left, &wheat3dgs_perceive::overlay::render_overlay(p, g)),
        (Some(p), None) => side_by_side(&left, p),
        _ => left,
    };
    write_png(path, img.as_raw(), img.width(), img.height())
}

/// Colours of the genotypes in the season figure (Tableau 10).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The growth curves of a plot's season: one panel per trait, per genotype its nightly means
/// joined by a line within the band of their 95 % intervals; `jump` nights as a black cross,
/// `degraded` nights as a hollow ring, `skipped` nights as a grey vertical line; a legend names
/// the genotypes. Returns the PNG bytes.
pub fn season_png(path: &Path, season: &crate::season::PlotSeason) -> Result<Vec<u8>, ReportError> {
    use crate::season::Flag;
    canvas(path, 1500, 520, |root| {
        let (top, body) = root.split_vertically(60);
        let title = format!("Season of plot {}: mean per night with its 95 % interval", season.plot_id);
        top.draw_text(&title, &(FONT, 18).into_text_style(&top), (12, 6)).map_err(draw_err)?;
        let style = (FONT, 14).into_text_style(&top);
        let mut x = 12;
        for (i, r) in season.rows.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            top.draw(&PathElement::new(vec![(x, 41), (x + 22, 41)], c.stroke_width(3))).map_err(draw_err)?;
            let label = fit(&row_label(r.row, &BTreeMap::from([(r.row, r.genotype.clone())])), 24);
            top.draw_text(&label, &style, (x + 28, 34)).map_err(draw_err)?;
            let (w, _) = top.estimate_text_size(&label, &style).map_err(draw_err)?;
            x += 28 + i32::try_from(w).unwrap_or(150) + 24;
        }
        top.draw_text(
            "×: jump (likely fault)   ○: degraded night   grey line: skipped night",
            &(FONT, 13).into_text_style(&top).color(&BLACK.mix(0.7)),
            (x + 12, 35),
        )
        .map_err(draw_err)?;
        let nights: Vec<u32> = season.nights.iter().map(|n| n.night).collect();
        let (x0, x1) = match (nights.first(), nights.last()) {
            (Some(&a), Some(&b)) => (f64::from(a) - 0.5, f64::from(b) + 0.5),
            _ => (0.5, 1.5),
        };
        for (area, t) in body.split_evenly((1, 3)).iter().zip(Trait::ALL) {
            let values = season.rows.iter().flat_map(|r| {
                r.points(t)
                    .iter()
                    .flat_map(|p| [p.mean, p.ci95.map(|c| c[0]), p.ci95.map(|c| c[1])].into_iter().flatten())
            });
            let Some((lo, hi)) = range(values) else {
                area.draw_text(
                    &format!("{}: nothing measured", unit(t)),
                    &(FONT, 16).into_text_style(area),
                    (20, 40),
                )
                .map_err(draw_err)?;
                continue;
            };
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(x0..x1, lo..hi)
                .map_err(draw_err)?;
            let n = nights.len();
            chart
                .configure_mesh()
                .x_labels(n.clamp(2, 12))
                .x_label_formatter(&|x: &f64| {
                    if (x - x.round()).abs() < 1e-6 {
                        format!("{}", x.round())
                    } else {
                        String::new()
                    }
                })
                .x_desc("night")
                .y_desc(unit(t))
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .draw()
                .map_err(draw_err)?;
            for night in season.nights.iter().filter(|n| n.flags.contains(&Flag::Skipped)) {
                let x = f64::from(night.night);
                chart
                    .draw_series([PathElement::new(vec![(x, lo), (x, hi)], BLACK.mix(0.25).stroke_width(2))])
                    .map_err(draw_err)?;
            }
            for (i, r) in season.rows.iter().enumerate() {
                let c = PALETTE[i % PALETTE.len()];
                let pts = r.points(t);
                // The band: upper edge forward, lower edge back, over runs of nights with an interval.
                for run in pts.split(|p| p.ci95.is_none()).filter(|run| run.len() >= 2) {
                    let mut poly: Vec<(f64, f64)> =
                        run.iter().filter_map(|p| p.ci95.map(|c| (f64::from(p.night), c[1]))).collect();
                    poly.extend(run.iter().rev().filter_map(|p| p.ci95.map(|c| (f64::from(p.night), c[0]))));
                    chart.draw_series([Polygon::new(poly, c.mix(0.15).filled())]).map_err(draw_err)?;
                }
                let line: Vec<(f64, f64)> = pts
                    .iter()
                    .filter(|p| !p.flags.contains(&Flag::Jump))
                    .filter_map(|p| p.mean.map(|m| (f64::from(p.night), m)))
                    .collect();
                chart.draw_series([PathElement::new(line.clone(), c.stroke_width(2))]).map_err(draw_err)?;
                chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled()))).map_err(draw_err)?;
                for p in pts {
                    let Some(m) = p.mean else { continue };
                    let at = (f64::from(p.night), m);
                    if p.flags.contains(&Flag::Jump) {
                        chart.draw_series([Cross::new(at, 6, BLACK.stroke_width(2))]).map_err(draw_err)?;
                    }
                    if p.flags.contains(&Flag::Degraded) {
                        chart.draw_series([Circle::new(at, 7, c.stroke_width(2))]).map_err(draw_err)?;
                    }
                }
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 4.0);
        assert!((quantile(&v, 0.5) - 2.5).abs() < 1e-12);
        assert!((quantile(&v, 0.25) - 1.75).abs() < 1e-12);
        assert!(quantile(&[], 0.5).is_nan());
        assert_eq!(range([2.0, 2.0].into_iter()), Some((1.5, 2.5)));
        assert_eq!(range([f64::NAN].into_iter()), None);
    }

    #[test]
    fn rows_are_named_by_genotype_and_long_names_cut() {
        let g: BTreeMap<u32, String> = [(1, "CH Nara".to_string()), (2, "  ".to_string())].into();
        assert_eq!(row_label(1, &g), "CH Nara");
        assert_eq!(row_label(2, &g), "row 2", "blank genotype");
        assert_eq!(row_label(3, &g), "row 3", "row not in the summary");
        assert_eq!(fit("CH Nara", 7), "CH Nara");
        assert_eq!(fit("CH Claro Extra", 7), "CH Cla…");
        assert_eq!(fit("Ämmerli", 3), "Äm…");
    }
}
