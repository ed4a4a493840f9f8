//! Overlay images for inspection: each instance's mask tinted in its own colour over the view,
//! its mask outline and box drawn, written as `masks/overlay/<view>.png`.

use std::path::Path;

use image::{Rgb, RgbImage};

use wheat3dgs_core::store::atomic::write_atomic;
use wheat3dgs_core::store::masks::ViewMasks;
use wheat3dgs_core::store::StoreError;

/// A well-spread colour for instance `i` (golden-angle hues, full saturation).
pub fn colour(i: usize) -> Rgb<u8> {
    let h = (i as f64 * 137.507_764) % 360.0;
    let x = 1.0 - ((h / 60.0) % 2.0 - 1.0).abs();
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    Rgb([(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8])
}

/// The overlay of `masks` on `img` (same size): masks blended at 45 %, outlines and boxes opaque.
pub fn render_overlay(img: &RgbImage, masks: &ViewMasks) -> RgbImage {
    let mut out = img.clone();
    let (w, h) = img.dimensions();
    for (i, inst) in masks.instances.iter().enumerate() {
        let Ok(bits) = inst.segmentation.decode() else { continue };
        if bits.len() != w as usize * h as usize {
            continue;
        }
        let c = colour(i);
        let at = |x: i64, y: i64| {
            x >= 0 && y >= 0 && x < i64::from(w) && y < i64::from(h) && bits[(y * i64::from(w) + x) as usize]
        };
        let [bx, by, bw, bh] = inst.bbox.map(|v| v as i64);
        for y in by.max(0)..(by + bh).min(i64::from(h)) {
            for x in bx.max(0)..(bx + bw).min(i64::from(w)) {
                if !at(x, y) {
                    continue;
                }
                let edge = !at(x - 1, y) || !at(x + 1, y) || !at(x, y - 1) || !at(x, y + 1);
                let p = out.get_pixel_mut(x as u32, y as u32);
                for k in 0..3 {
                    p[k] =
                        if edge { c[k] } else { ((f32::from(p[k]) * 0.55) + f32::from(c[k]) * 0.45) as u8 };
                }
            }
        }
        // Box outline one pixel outside the mask's box.
        let (x0, y0, x1, y1) = (bx - 1, by - 1, bx + bw, by + bh);
        let mut put = |x: i64, y: i64| {
            if x >= 0 && y >= 0 && x < i64::from(w) && y < i64::from(h) {
                out.put_pixel(x as u32, y as u32, c);
            }
        };
        for x in x0..=x1 {
            put(x, y0);
            put(x, y1);
        }
        for y in y0..=y1 {
            put(x0, y);
            put(x1, y);
        }
    }
    out
}

/// Renders and writes the overlay PNG atomically.
pub fn write_overlay(path: &Path, img: &RgbImage, masks: &ViewMasks) -> Result<(), StoreError> {
    let ov = render_overlay(img, masks);
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        ov.as_raw(),
        ov.width(),
        ov.height(),
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|err| StoreError::Image { path: path.to_path_buf(), err })?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::masks::{Instance, Rle};

    #[test]
    fn overlay_tints_mask_and_draws_box() {
        let img = RgbImage::from_pixel(12, 10, Rgb([100, 100, 100]));
        let rle = Rle::from_fn(12, 10, |x, y| (3..8).contains(&x) && (3..7).contains(&y));
        let vm = ViewMasks {
            view: "v".into(),
            width: 12,
            height: 10,
            instances: vec![Instance::from_rle(1, rle, 0.9)],
        };
        let ov = render_overlay(&img, &vm);
        let c = colour(0);
        assert_eq!(c, Rgb([255, 0, 0]));
        // Interior blended, mask edge and box outline in the colour, outside untouched.
        assert_eq!(ov.get_pixel(5, 5), &Rgb([(100.0 * 0.55 + 255.0 * 0.45) as u8, 55, 55]));
        assert_eq!(ov.get_pixel(3, 3), &c);
        assert_eq!(ov.get_pixel(2, 2), &c);
        assert_eq!(ov.get_pixel(8, 7), &c);
        assert_eq!(ov.get_pixel(0, 0), &Rgb([100, 100, 100]));
        assert_eq!(ov.get_pixel(10, 5), &Rgb([100, 100, 100]));
        assert_ne!(colour(1), colour(2));
    }
}
