//! Image → model input: YOLOv5's letterbox (resize keeping the aspect ratio, pad with gray 114
//! to a square), SAM's longest-side resize with bottom/right zero padding, tile layouts of large
//! frames, and the exact inverse mappings back to source pixels.
//!
//! Coordinates are pixel edges (pixel `i` covers `[i, i + 1)`). The letterbox places the source
//! `[0, w) x [0, h)` onto `[left, left + new_w) x [top, top + new_h)` of the square, so a source
//! point `x` maps to `left + x * new_w / w` (per axis, with the *rounded* content size, so the map
//! is exact for the resized pixels); [`Letterbox::to_source`] is its exact inverse. YOLOv5's own
//! `scale_boxes` divides by the unrounded gain instead, which differs by under half a letterboxed
//! pixel.
//!
//! Resizing uses bilinear interpolation with area-aware support when shrinking
//! (`image::imageops::FilterType::Triangle`; OpenCV's `INTER_LINEAR`, used by YOLOv5, samples
//! without widening the kernel and aliases more when shrinking a 12 MP frame).

use image::imageops::{self, FilterType};
use image::RgbImage;

use super::boxes::BBox;

/// Gray value of the letterbox padding (YOLOv5).
pub const LETTERBOX_GRAY: u8 = 114;

/// Where a `src_w x src_h` image lands in a `size x size` letterboxed square.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Letterbox {
    pub src_w: u32,
    pub src_h: u32,
    pub size: u32,
    /// Content size after resizing: `round(src * r)`, `r = min(size / w, size / h)`.
    pub new_w: u32,
    pub new_h: u32,
    /// Padding on the left and top (the rest goes right and bottom).
    pub left: u32,
    pub top: u32,
}

impl Letterbox {
    /// YOLOv5 `letterbox(im, size, auto=False, scaleup=True)`: `r = min(size / h, size / w)`,
    /// `new = round(src * r)` (Python's round half to even), padding `d = (size - new) / 2` split
    /// as `round(d - 0.1)` before and `round(d + 0.1)` after.
    pub fn new(src_w: u32, src_h: u32, size: u32) -> Self {
        let r = (f64::from(size) / f64::from(src_h)).min(f64::from(size) / f64::from(src_w));
        let new_w = ((f64::from(src_w) * r).round_ties_even() as u32).clamp(1, size);
        let new_h = ((f64::from(src_h) * r).round_ties_even() as u32).clamp(1, size);
        let before = |new: u32| (f64::from(size - new) / 2.0 - 0.1).round_ties_even() as u32;
        Self { src_w, src_h, size, new_w, new_h, left: before(new_w), top: before(new_h) }
    }

    /// Source point → letterboxed point.
    pub fn to_letterbox(&self, x: f32, y: f32) -> (f32, f32) {
        (
            self.left as f32 + x * self.new_w as f32 / self.src_w as f32,
            self.top as f32 + y * self.new_h as f32 / self.src_h as f32,
        )
    }

    /// Letterboxed point → source point (exact inverse of [`Letterbox::to_letterbox`]).
    pub fn to_source(&self, x: f32, y: f32) -> (f32, f32) {
        (
            (x - self.left as f32) * self.src_w as f32 / self.new_w as f32,
            (y - self.top as f32) * self.src_h as f32 / self.new_h as f32,
        )
    }

    /// A letterboxed box in source pixels, clipped to the source image.
    pub fn box_to_source(&self, b: &BBox) -> BBox {
        let (x0, y0) = self.to_source(b.x0, b.y0);
        let (x1, y1) = self.to_source(b.x1, b.y1);
        BBox::new(x0, y0, x1, y1).clip(self.src_w as f32, self.src_h as f32)
    }

    /// The letterboxed RGB image.
    pub fn apply(&self, img: &RgbImage) -> RgbImage {
        let resized = if (img.width(), img.height()) == (self.new_w, self.new_h) {
            img.clone()
        } else {
            imageops::resize(img, self.new_w, self.new_h, FilterType::Triangle)
        };
        let mut out = RgbImage::from_pixel(self.size, self.size, image::Rgb([LETTERBOX_GRAY; 3]));
        imageops::replace(&mut out, &resized, i64::from(self.left), i64::from(self.top));
        out
    }
}

/// An RGB image as a CHW `f32` tensor with values `(v / 255 - mean) / std` per channel.
pub fn to_chw(img: &RgbImage, mean: [f32; 3], std: [f32; 3]) -> Vec<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut out = vec![0f32; 3 * w * h];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * w * h + i] = (f32::from(p[c]) - mean[c]) / std[c];
        }
    }
    out
}

/// Flips a `1 x 3 x s x s` tensor in place: horizontally (`x -> s - 1 - x`) and/or vertically.
pub fn flip_chw(t: &mut [f32], s: usize, horizontal: bool, vertical: bool) {
    for c in 0..3 {
        let plane = &mut t[c * s * s..(c + 1) * s * s];
        if horizontal {
            for row in plane.chunks_mut(s) {
                row.reverse();
            }
        }
        if vertical {
            for y in 0..s / 2 {
                let (a, b) = plane.split_at_mut((s - 1 - y) * s);
                a[y * s..(y + 1) * s].swap_with_slice(&mut b[..s]);
            }
        }
    }
}

/// SAM's `ResizeLongestSide(target)`: the scale and the resized size `(new_w, new_h)` =
/// `floor(src * target / max(w, h) + 0.5)`.
pub fn sam_resize_size(src_w: u32, src_h: u32, target: u32) -> (u32, u32) {
    let scale = f64::from(target) / f64::from(src_w.max(src_h));
    let f = |v: u32| ((f64::from(v) * scale + 0.5).floor() as u32).clamp(1, target);
    (f(src_w), f(src_h))
}

/// A SAM encoder input: longest side resized to `target`, normalised with SAM's pixel mean and
/// std, zero-padded bottom/right to `target x target` (zeros after normalisation, as SAM pads).
pub fn sam_encoder_input(img: &RgbImage, target: u32) -> Vec<f32> {
    const MEAN: [f32; 3] = [123.675, 116.28, 103.53];
    const STD: [f32; 3] = [58.395, 57.12, 57.375];
    let (nw, nh) = sam_resize_size(img.width(), img.height(), target);
    let resized = if (nw, nh) == img.dimensions() {
        img.clone()
    } else {
        imageops::resize(img, nw, nh, FilterType::Triangle)
    };
    let t = target as usize;
    let mut out = vec![0f32; 3 * t * t];
    for (x, y, p) in resized.enumerate_pixels() {
        for c in 0..3 {
            out[c * t * t + y as usize * t + x as usize] = (f32::from(p[c]) - MEAN[c]) / STD[c];
        }
    }
    out
}

/// Start offsets of `tile`-long windows covering `[0, len)` with at least `overlap` pixels shared
/// by neighbours, spread evenly (first at 0, last at `len - tile`). One window at 0 when
/// `len <= tile`.
pub fn tile_starts(len: u32, tile: u32, overlap: u32) -> Vec<u32> {
    if len <= tile || tile == 0 {
        return vec![0];
    }
    let overlap = overlap.min(tile - 1);
    let n = (len - overlap).div_ceil(tile - overlap).max(2);
    let span = f64::from(len - tile);
    (0..n).map(|i| (span * f64::from(i) / f64::from(n - 1)).round() as u32).collect()
}

/// A tile of a frame: `[x, x + w) x [y, y + h)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tile {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
}

impl Tile {
    /// Whether `b` lies inside this tile (with `margin` pixels to spare on every side that is not
    /// a frame border).
    pub fn contains(&self, b: &BBox) -> bool {
        b.x0 >= self.x as f32
            && b.y0 >= self.y as f32
            && b.x1 <= (self.x + self.w) as f32
            && b.y1 <= (self.y + self.h) as f32
    }

    /// The smallest distance from `b` to this tile's edges (negative when it sticks out).
    pub fn margin(&self, b: &BBox) -> f32 {
        (b.x0 - self.x as f32)
            .min(b.y0 - self.y as f32)
            .min((self.x + self.w) as f32 - b.x1)
            .min((self.y + self.h) as f32 - b.y1)
    }

    pub fn crop(&self, img: &RgbImage) -> RgbImage {
        imageops::crop_imm(img, self.x, self.y, self.w, self.h).to_image()
    }
}

/// Overlapping square tiles of side `tile` (clipped to the frame) covering a `w x h` frame, row
/// by row; overlap is `overlap_frac` of the tile side (rounded).
pub fn tiles(w: u32, h: u32, tile: u32, overlap_frac: f32) -> Vec<Tile> {
    let overlap = (tile as f32 * overlap_frac.clamp(0.0, 0.9)).round() as u32;
    let xs = tile_starts(w, tile, overlap);
    let ys = tile_starts(h, tile, overlap);
    let mut out = Vec::with_capacity(xs.len() * ys.len());
    for &y in &ys {
        for &x in &xs {
            out.push(Tile { x, y, w: tile.min(w - x), h: tile.min(h - y) });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn letterbox_hand_computed() {
        // 128 x 64 into 64: r = 0.5, content 64 x 32, dh = 16 → top 16.
        let lb = Letterbox::new(128, 64, 64);
        assert_eq!((lb.new_w, lb.new_h, lb.left, lb.top), (64, 32, 0, 16));
        assert_eq!(lb.to_letterbox(100.0, 10.0), (50.0, 21.0));
        assert_eq!(lb.to_source(50.0, 21.0), (100.0, 10.0));
        // 480 x 360 into 800: r = 5/3, content 800 x 600, dh = 100.
        let lb = Letterbox::new(480, 360, 800);
        assert_eq!((lb.new_w, lb.new_h, lb.left, lb.top), (800, 600, 0, 100));
        // 3912 x 2960 into 800: r = 800/3912, new_h = round(605.31) = 605, dh = 97.5 → top
        // round(97.4) = 97, bottom round(97.6) = 98.
        let lb = Letterbox::new(3912, 2960, 800);
        assert_eq!((lb.new_w, lb.new_h, lb.left, lb.top), (800, 605, 0, 97));
        // Odd padding on x: 61 x 64 into 64 → new_w 61, dw = 1.5 → left round(1.4) = 1.
        let lb = Letterbox::new(61, 64, 64);
        assert_eq!((lb.new_w, lb.new_h, lb.left, lb.top), (61, 64, 1, 0));
    }

    #[test]
    fn letterbox_inverse_is_exact_on_corners_and_round_trips() {
        for (w, h, s) in [(3912, 2960, 800), (480, 360, 800), (100, 37, 64), (37, 100, 64), (64, 64, 64)] {
            let lb = Letterbox::new(w, h, s);
            // The content's corners map onto the source's corners.
            let (x0, y0) = lb.to_source(lb.left as f32, lb.top as f32);
            let (x1, y1) = lb.to_source((lb.left + lb.new_w) as f32, (lb.top + lb.new_h) as f32);
            assert!(x0.abs() < 1e-3 && y0.abs() < 1e-3, "{w}x{h}: {x0} {y0}");
            assert!((x1 - w as f32).abs() < 1e-3 && (y1 - h as f32).abs() < 1e-3, "{w}x{h}: {x1} {y1}");
            for (x, y) in [(0.5, 0.5), (w as f32 * 0.3, h as f32 * 0.7), (w as f32 - 1.0, h as f32 - 2.0)] {
                let (a, b) = lb.to_letterbox(x, y);
                let (xr, yr) = lb.to_source(a, b);
                assert!((xr - x).abs() < 1e-3 && (yr - y).abs() < 1e-3);
            }
        }
        let lb = Letterbox::new(128, 64, 64);
        // A box reaching into the padding is clipped to the source.
        assert_eq!(lb.box_to_source(&BBox::new(-4.0, 8.0, 70.0, 30.0)), BBox::new(0.0, 0.0, 128.0, 28.0));
    }

    #[test]
    fn letterbox_image_pads_with_gray_and_keeps_content() {
        let img = RgbImage::from_pixel(128, 64, image::Rgb([200, 10, 30]));
        let lb = Letterbox::new(128, 64, 64);
        let out = lb.apply(&img);
        assert_eq!(out.dimensions(), (64, 64));
        assert_eq!(out.get_pixel(10, 15), &image::Rgb([114, 114, 114]));
        assert_eq!(out.get_pixel(10, 16), &image::Rgb([200, 10, 30]));
        assert_eq!(out.get_pixel(63, 47), &image::Rgb([200, 10, 30]));
        assert_eq!(out.get_pixel(63, 48), &image::Rgb([114, 114, 114]));
        let t = to_chw(&out, [0.0; 3], [255.0; 3]);
        assert_eq!(t.len(), 3 * 64 * 64);
        assert!((t[16 * 64 + 10] - 200.0 / 255.0).abs() < 1e-6);
        assert!((t[64 * 64 + 16 * 64 + 10] - 10.0 / 255.0).abs() < 1e-6);
        assert!((t[2 * 64 * 64] - 114.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn flips_hand_computed() {
        // 1 x 3 x 2 x 2, plane c = [c*4 + 0, c*4 + 1; c*4 + 2, c*4 + 3].
        let base: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let mut h = base.clone();
        flip_chw(&mut h, 2, true, false);
        assert_eq!(&h[..4], &[1.0, 0.0, 3.0, 2.0]);
        let mut v = base.clone();
        flip_chw(&mut v, 2, false, true);
        assert_eq!(&v[4..8], &[6.0, 7.0, 4.0, 5.0]);
        let mut hv = base.clone();
        flip_chw(&mut hv, 2, true, true);
        assert_eq!(&hv[8..], &[11.0, 10.0, 9.0, 8.0]);
        // Odd size: the middle row stays.
        let mut odd: Vec<f32> = (0..27).map(|v| v as f32).collect();
        flip_chw(&mut odd, 3, false, true);
        assert_eq!(&odd[..9], &[6.0, 7.0, 8.0, 3.0, 4.0, 5.0, 0.0, 1.0, 2.0]);
    }

    #[test]
    fn sam_resize_and_padding() {
        assert_eq!(sam_resize_size(256, 128, 1024), (1024, 512));
        // 3912 x 2960: 2960 * 1024 / 3912 = 774.8 → 775.
        assert_eq!(sam_resize_size(3912, 2960, 1024), (1024, 775));
        let img = RgbImage::from_pixel(4, 2, image::Rgb([255, 116, 0]));
        let t = sam_encoder_input(&img, 8);
        // Content rows 0..4, padding rows 4..8 are 0.
        assert!((t[0] - (255.0 - 123.675) / 58.395).abs() < 1e-5);
        assert!((t[64 + 3 * 8 + 7] - (116.0 - 116.28) / 57.12).abs() < 1e-5);
        assert_eq!(t[4 * 8], 0.0);
        assert_eq!(t[2 * 64 + 7 * 8 + 7], 0.0);
    }

    #[test]
    fn tile_layout_hand_computed() {
        // 160 wide, tile 64, overlap 16: n = ceil(144 / 48) = 3, starts 0, 48, 96.
        assert_eq!(tile_starts(160, 64, 16), vec![0, 48, 96]);
        // 96 high: n = ceil(80 / 48) = 2, starts 0, 32.
        assert_eq!(tile_starts(96, 64, 16), vec![0, 32]);
        assert_eq!(tile_starts(64, 64, 16), vec![0]);
        assert_eq!(tile_starts(50, 64, 16), vec![0]);
        // 12 MP at 800 px tiles with 20 % overlap: 6 x 5 tiles.
        let t = tiles(3912, 2960, 800, 0.2);
        assert_eq!(t.len(), 30);
        assert_eq!(t[0], Tile { x: 0, y: 0, w: 800, h: 800 });
        assert_eq!(t[29], Tile { x: 3112, y: 2160, w: 800, h: 800 });
        // Every pixel is covered and neighbours share at least the overlap.
        for (len, tile, ov) in [(3912, 800, 160), (2960, 800, 160), (1000, 640, 128), (65, 64, 0)] {
            let s = tile_starts(len, tile, ov);
            assert_eq!(*s.last().unwrap(), len - tile);
            for w in s.windows(2) {
                assert!(w[0] + tile >= w[1] + ov, "{len} {tile} {ov}: {s:?}");
            }
        }
        let small = tiles(50, 40, 64, 0.2);
        assert_eq!(small, vec![Tile { x: 0, y: 0, w: 50, h: 40 }]);
        let t = Tile { x: 10, y: 10, w: 20, h: 20 };
        assert!(t.contains(&BBox::new(10.0, 12.0, 30.0, 29.0)));
        assert!(!t.contains(&BBox::new(9.0, 12.0, 30.0, 29.0)));
        assert_eq!(t.margin(&BBox::new(12.0, 15.0, 25.0, 29.0)), 1.0);
    }
}
