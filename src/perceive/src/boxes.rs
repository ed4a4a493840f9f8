//! Axis-aligned boxes in pixel coordinates and the operations detection needs on them: IoU,
//! intersection over the smaller box (IoS), YOLOv5's non-maximum suppression and the greedy
//! merging of detections of overlapping tiles.
//!
//! Boxes are `[x0, y0, x1, y1]` with `x0 <= x1`, `y0 <= y1`, in pixel-edge coordinates (pixel `i`
//! covers `[i, i + 1)`), as YOLOv5's `xyxy`.

use std::cmp::Ordering;

/// A box `[x0, y0, x1, y1]` (pixel edges).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BBox {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
}

impl BBox {
    pub fn new(x0: f32, y0: f32, x1: f32, y1: f32) -> Self {
        Self { x0, y0, x1, y1 }
    }

    /// From YOLO's centre/size form.
    pub fn from_cxcywh(cx: f32, cy: f32, w: f32, h: f32) -> Self {
        Self::new(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0)
    }

    pub fn width(&self) -> f32 {
        (self.x1 - self.x0).max(0.0)
    }

    pub fn height(&self) -> f32 {
        (self.y1 - self.y0).max(0.0)
    }

    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }

    pub fn intersection(&self, o: &BBox) -> f32 {
        let w = (self.x1.min(o.x1) - self.x0.max(o.x0)).max(0.0);
        let h = (self.y1.min(o.y1) - self.y0.max(o.y0)).max(0.0);
        w * h
    }

    /// Intersection over union (0 when both are empty).
    pub fn iou(&self, o: &BBox) -> f32 {
        let i = self.intersection(o);
        let u = self.area() + o.area() - i;
        if u > 0.0 {
            i / u
        } else {
            0.0
        }
    }

    /// Intersection over the area of the smaller box (0 when either is empty).
    pub fn ios(&self, o: &BBox) -> f32 {
        let m = self.area().min(o.area());
        if m > 0.0 {
            self.intersection(o) / m
        } else {
            0.0
        }
    }

    /// The smallest box holding both.
    pub fn union(&self, o: &BBox) -> BBox {
        BBox::new(self.x0.min(o.x0), self.y0.min(o.y0), self.x1.max(o.x1), self.y1.max(o.y1))
    }

    /// Clipped to `[0, w] x [0, h]`.
    pub fn clip(&self, w: f32, h: f32) -> BBox {
        BBox::new(self.x0.clamp(0.0, w), self.y0.clamp(0.0, h), self.x1.clamp(0.0, w), self.y1.clamp(0.0, h))
    }

    /// Shifted by `(dx, dy)`.
    pub fn translate(&self, dx: f32, dy: f32) -> BBox {
        BBox::new(self.x0 + dx, self.y0 + dy, self.x1 + dx, self.y1 + dy)
    }

    /// COCO `[x, y, width, height]`.
    pub fn to_xywh(&self) -> [f64; 4] {
        [f64::from(self.x0), f64::from(self.y0), f64::from(self.width()), f64::from(self.height())]
    }

    /// Integer pixel range `[x0, x1) x [y0, y1)` of the pixels whose centres lie inside, clipped
    /// to a `w x h` image.
    pub fn pixel_range(&self, w: u32, h: u32) -> (u32, u32, u32, u32) {
        let lo = |v: f32, n: u32| ((v - 0.5).ceil().max(0.0) as u32).min(n);
        let hi = |v: f32, n: u32| (((v - 0.5).ceil()).max(0.0) as u32).min(n);
        (lo(self.x0, w), lo(self.y0, h), hi(self.x1, w), hi(self.y1, h))
    }
}

/// One scored box of one class.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScoredBox {
    pub bbox: BBox,
    pub score: f32,
    pub class: u32,
}

/// Descending score; ties broken by position so the order is total and deterministic.
fn by_score_desc(a: &ScoredBox, b: &ScoredBox) -> Ordering {
    b.score
        .total_cmp(&a.score)
        .then(a.bbox.y0.total_cmp(&b.bbox.y0))
        .then(a.bbox.x0.total_cmp(&b.bbox.x0))
        .then(a.bbox.y1.total_cmp(&b.bbox.y1))
        .then(a.bbox.x1.total_cmp(&b.bbox.x1))
        .then(a.class.cmp(&b.class))
}

/// Greedy non-maximum suppression as YOLOv5's `non_max_suppression` (torchvision `nms` per
/// class): visit boxes by descending score, keep one unless a kept box **of the same class**
/// (all classes when `agnostic`) overlaps it with IoU `> iou_threshold`; at most `max_keep` kept.
/// Returns the kept boxes by descending score.
pub fn nms(boxes: &[ScoredBox], iou_threshold: f32, agnostic: bool, max_keep: usize) -> Vec<ScoredBox> {
    let mut sorted = boxes.to_vec();
    sorted.sort_by(by_score_desc);
    let mut kept: Vec<ScoredBox> = Vec::new();
    for b in sorted {
        if kept.len() >= max_keep {
            break;
        }
        let suppressed =
            kept.iter().any(|k| (agnostic || k.class == b.class) && k.bbox.iou(&b.bbox) > iou_threshold);
        if !suppressed {
            kept.push(b);
        }
    }
    kept
}

/// A detection of one tile: its box in frame coordinates and the tile it came from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TileBox {
    pub b: ScoredBox,
    pub tile: usize,
}

/// Merges the detections of overlapping tiles (SAHI's greedy non-maximum merging): visit boxes
/// by descending score; a box of the same class from a **different** tile that overlaps a kept
/// box with IoU `> iou_threshold` or intersection-over-smaller `> ios_threshold` is merged into
/// it (the kept box grows to the union of both, keeps its score). Boxes of the same tile were
/// already suppressed against each other and are never merged. At most `max_keep` kept.
///
/// The IoS criterion catches a head cut by a tile border: the cut box lies mostly inside the
/// whole box of the neighbouring tile while their IoU can be small.
pub fn merge_tiles(
    boxes: &[TileBox],
    iou_threshold: f32,
    ios_threshold: f32,
    max_keep: usize,
) -> Vec<ScoredBox> {
    let mut sorted = boxes.to_vec();
    sorted.sort_by(|a, b| by_score_desc(&a.b, &b.b).then(a.tile.cmp(&b.tile)));
    let mut kept: Vec<(ScoredBox, Vec<usize>)> = Vec::new();
    for tb in sorted {
        let target = kept.iter().position(|(k, tiles)| {
            k.class == tb.b.class
                && !tiles.contains(&tb.tile)
                && (k.bbox.iou(&tb.b.bbox) > iou_threshold || k.bbox.ios(&tb.b.bbox) > ios_threshold)
        });
        match target {
            Some(i) => {
                let (k, tiles) = &mut kept[i];
                k.bbox = k.bbox.union(&tb.b.bbox);
                tiles.push(tb.tile);
            }
            None if kept.len() < max_keep => kept.push((tb.b, vec![tb.tile])),
            None => {}
        }
    }
    kept.into_iter().map(|(k, _)| k).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sb(x0: f32, y0: f32, x1: f32, y1: f32, score: f32, class: u32) -> ScoredBox {
        ScoredBox { bbox: BBox::new(x0, y0, x1, y1), score, class }
    }

    #[test]
    fn iou_ios_hand_computed() {
        let a = BBox::new(0.0, 0.0, 10.0, 10.0);
        let b = BBox::new(5.0, 0.0, 15.0, 10.0);
        // Intersection 5 x 10 = 50, union 150.
        assert_eq!(a.intersection(&b), 50.0);
        assert!((a.iou(&b) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(a.ios(&b), 0.5);
        let inner = BBox::new(2.0, 2.0, 4.0, 4.0);
        assert_eq!(a.ios(&inner), 1.0);
        assert!((a.iou(&inner) - 0.04).abs() < 1e-6);
        let far = BBox::new(20.0, 20.0, 30.0, 30.0);
        assert_eq!(a.iou(&far), 0.0);
        let empty = BBox::new(3.0, 3.0, 3.0, 3.0);
        assert_eq!((empty.iou(&empty), empty.ios(&a)), (0.0, 0.0));
        assert_eq!(BBox::from_cxcywh(28.0, 20.0, 8.0, 4.0), BBox::new(24.0, 18.0, 32.0, 22.0));
        assert_eq!(a.union(&far), BBox::new(0.0, 0.0, 30.0, 30.0));
        assert_eq!(BBox::new(-3.0, 2.0, 12.0, 40.0).clip(10.0, 20.0), BBox::new(0.0, 2.0, 10.0, 20.0));
        assert_eq!(a.to_xywh(), [0.0, 0.0, 10.0, 10.0]);
    }

    #[test]
    fn pixel_range_uses_pixel_centres() {
        // Centres 2.5, 3.5, 4.5 lie in [2.2, 5.0): pixels 2..5.
        assert_eq!(BBox::new(2.2, 0.0, 5.0, 1.0).pixel_range(10, 10), (2, 0, 5, 1));
        // Centre 2.5 is not inside [2.6, ...).
        assert_eq!(BBox::new(2.6, 0.0, 4.4, 0.4).pixel_range(10, 10), (3, 0, 4, 0));
        assert_eq!(BBox::new(-4.0, -1.0, 40.0, 3.0).pixel_range(10, 2), (0, 0, 10, 2));
    }

    #[test]
    fn nms_hand_computed() {
        let boxes = [
            sb(0.0, 0.0, 10.0, 10.0, 0.9, 0),
            // IoU with the first = 50 / 150 = 0.333: kept at 0.45.
            sb(5.0, 0.0, 15.0, 10.0, 0.8, 0),
            // IoU with the first = 80 / 120 = 0.667: suppressed.
            sb(2.0, 0.0, 12.0, 10.0, 0.7, 0),
            // Same box as the first but another class: kept unless agnostic.
            sb(0.0, 0.0, 10.0, 10.0, 0.6, 1),
        ];
        let kept = nms(&boxes, 0.45, false, 1000);
        assert_eq!(kept, vec![boxes[0], boxes[1], boxes[3]]);
        let kept = nms(&boxes, 0.45, true, 1000);
        assert_eq!(kept, vec![boxes[0], boxes[1]]);
        // At IoU threshold 0.3 the second is suppressed too (0.333 > 0.3).
        assert_eq!(nms(&boxes, 0.3, true, 1000), vec![boxes[0]]);
        // max_keep keeps the best.
        assert_eq!(nms(&boxes, 0.45, false, 2), vec![boxes[0], boxes[1]]);
        // Input order does not matter.
        let mut rev = boxes;
        rev.reverse();
        assert_eq!(nms(&rev, 0.45, false, 1000), vec![boxes[0], boxes[1], boxes[3]]);
    }

    #[test]
    fn merge_tiles_joins_a_box_cut_by_a_tile_border() {
        // Tile 0 sees the whole head [40, 10, 70, 20]; tile 1 starts at x = 60 and sees the cut
        // part [60, 10, 70, 20]: IoU = 100 / 300 = 0.33, IoS = 1.
        let whole = TileBox { b: sb(40.0, 10.0, 70.0, 20.0, 0.9, 0), tile: 0 };
        let cut = TileBox { b: sb(60.0, 10.0, 70.0, 20.0, 0.7, 0), tile: 1 };
        // Another head beside it in tile 0 only, touching: IoU and IoS 0.
        let other = TileBox { b: sb(70.0, 10.0, 90.0, 20.0, 0.8, 0), tile: 0 };
        let merged = merge_tiles(&[cut, other, whole], 0.45, 0.6, 1000);
        assert_eq!(merged, vec![whole.b, other.b]);
        // A cut box that reaches further than the whole one grows it to the union.
        let wider = TileBox { b: sb(60.0, 8.0, 72.0, 20.0, 0.7, 0), tile: 1 };
        let merged = merge_tiles(&[whole, wider], 0.45, 0.6, 1000);
        assert_eq!(merged, vec![sb(40.0, 8.0, 72.0, 20.0, 0.9, 0)]);
        // Boxes of the same tile are never merged (NMS already decided about them).
        let same_tile = TileBox { b: sb(60.0, 10.0, 70.0, 20.0, 0.7, 0), tile: 0 };
        assert_eq!(merge_tiles(&[whole, same_tile], 0.45, 0.6, 1000).len(), 2);
        // Different classes are never merged.
        let other_class = TileBox { b: sb(60.0, 10.0, 70.0, 20.0, 0.7, 1), tile: 1 };
        assert_eq!(merge_tiles(&[whole, other_class], 0.45, 0.6, 1000).len(), 2);
        // The same box seen by two tiles becomes one.
        let twin = TileBox { b: sb(40.0, 10.0, 70.0, 20.0, 0.85, 0), tile: 1 };
        assert_eq!(merge_tiles(&[twin, whole], 0.45, 0.6, 1000), vec![whole.b]);
    }
}
