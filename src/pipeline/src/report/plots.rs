//! The PNG figures of the report, drawn with `plotters` on its bitmap backend into an RGB
//! buffer and encoded with `image` (so plotters' own encoder and a second `image` version are
//! not built). Text uses DejaVu Sans embedded from the `dejavu` crate through plotters'
//! `ab_glyph` feature: no fontconfig, no system fonts.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::OnceLock;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;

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

/// Encodes an RGB buffer as PNG and writes it atomically.
pub fn write_png(path: &Path, rgb: &[u8], width: u32, height: u32) -> Result<(), ReportError> {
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
    Ok(())
}

/// Draws `f` on a white `width` x `height` canvas and writes it as PNG.
fn canvas(
    path: &Path,
    width: u32,
    height: u32,
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), ReportError>,
) -> Result<(), ReportError> {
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

fn unit(t: Trait) -> &'static str {
    match t {
        Trait::Length => "length (cm)",
        Trait::Width => "width (cm)",
        Trait::Volume => "volume (cm³)",
    }
}

/// Per-row distributions of length, width and volume: a box (quartiles, median, min–max
/// whiskers) and every head as a point, estimates in blue and, when given, ground truth in
/// orange beside them. Points are spread sideways by a fixed sequence (no randomness).
pub fn trait_rows_png(path: &Path, est: &[HeadRecord], gt: Option<&[HeadRecord]>) -> Result<(), ReportError> {
    canvas(path, 1500, 480, |root| {
        let (top, body) = root.split_vertically(36);
        let legend = if gt.is_some() { "blue: this scan    orange: ground truth" } else { "blue: this scan" };
        top.draw_text(
            &format!("Traits per row (= genotype)    {legend}"),
            &(FONT, 18).into_text_style(&top),
            (12, 10),
        )
        .map_err(draw_err)?;
        let rows: Vec<u32> = est
            .iter()
            .chain(gt.unwrap_or(&[]))
            .map(|h| h.row)
            .collect::<BTreeSet<u32>>()
            .into_iter()
            .collect();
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
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(55)
                .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), lo..hi)
                .map_err(draw_err)?;
            let fmt = |x: &f64| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < rows.len() {
                    format!("row {}", rows[i as usize])
                } else {
                    String::new()
                }
            };
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(2 * n + 1)
                .x_label_formatter(&fmt)
                .y_desc(unit(t))
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .draw()
                .map_err(draw_err)?;
            for (i, &row) in rows.iter().enumerate() {
                let sets: [(Option<&[HeadRecord]>, RGBColor, f64); 2] =
                    [(Some(est), EST, if gt.is_some() { -0.18 } else { 0.0 }), (gt, GT, 0.18)];
                for (hs, colour, off) in sets {
                    let Some(hs) = hs else { continue };
                    let v = values(hs, row);
                    if v.is_empty() {
                        continue;
                    }
                    let x = i as f64 + off;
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

/// Estimated against ground-truth values, one panel per trait, with the line y = x.
pub fn gt_scatter_png(path: &Path, panels: &[ScatterPanel]) -> Result<(), ReportError> {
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

/// Horizontal bars of seconds per stage.
pub fn timings_png(path: &Path, stages: &[(String, f64)]) -> Result<(), ReportError> {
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
/// ground-truth masks (when given) or the bare photo.
pub fn heldout_png(
    path: &Path,
    render: &RgbImage,
    instances: &ViewMasks,
    photo: Option<&RgbImage>,
    gt: Option<&ViewMasks>,
) -> Result<(), ReportError> {
    let left = wheat3dgs_perceive::overlay::render_overlay(render, instances);
    let img = match (photo, gt) {
        (Some(p), Some(g)) => side_by_side(&left, &wheat3dgs_perceive::overlay::render_overlay(p, g)),
        (Some(p), None) => side_by_side(&left, p),
        _ => left,
    };
    write_png(path, img.as_raw(), img.width(), img.height())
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
}
