//! Scoring predicted instance masks against ground truth (the simulator's `gt/masks`).
//!
//! Protocol: predictions are visited by descending score; each is matched to the unmatched
//! ground-truth instance with the highest mask IoU, if that IoU is `>= iou_threshold` (COCO's
//! greedy matching). Ground-truth heads with `visibility < min_visibility` (mostly hidden behind
//! leaves or other heads) are "ignore" regions: a prediction matching one counts neither as true
//! nor as false positive, and missing one is not a false negative. Instances without a
//! visibility count as fully visible.

use serde::{Deserialize, Serialize};

use wheat3dgs_core::store::masks::{MaskError, ViewMasks};

/// Heads at least this visible must be found (the "at least half visible").
pub const MIN_VISIBILITY: f64 = 0.5;
/// Mask IoU of a match.
pub const IOU_MATCH: f64 = 0.5;

/// Counts of one or more views.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MatchStats {
    /// Predictions matched to a required ground-truth head.
    pub tp: usize,
    /// Predictions matched to nothing.
    pub fp: usize,
    /// Required ground-truth heads matched by no prediction.
    pub fn_: usize,
    /// Predictions matched to an ignored (mostly hidden) head.
    pub ignored: usize,
    /// Sum of the IoUs of the true positives.
    pub iou_sum: f64,
}

impl MatchStats {
    pub fn add(&self, o: &MatchStats) -> MatchStats {
        MatchStats {
            tp: self.tp + o.tp,
            fp: self.fp + o.fp,
            fn_: self.fn_ + o.fn_,
            ignored: self.ignored + o.ignored,
            iou_sum: self.iou_sum + o.iou_sum,
        }
    }

    /// tp / (tp + fp); 1 when nothing was predicted.
    pub fn precision(&self) -> f64 {
        if self.tp + self.fp == 0 {
            1.0
        } else {
            self.tp as f64 / (self.tp + self.fp) as f64
        }
    }

    /// tp / (tp + fn); 1 when nothing was to be found.
    pub fn recall(&self) -> f64 {
        if self.tp + self.fn_ == 0 {
            1.0
        } else {
            self.tp as f64 / (self.tp + self.fn_) as f64
        }
    }

    /// Mean mask IoU of the true positives (0 without any).
    pub fn mean_iou(&self) -> f64 {
        if self.tp == 0 {
            0.0
        } else {
            self.iou_sum / self.tp as f64
        }
    }
}

fn boxes_overlap(a: &[f64; 4], b: &[f64; 4]) -> bool {
    a[0] < b[0] + b[2] && b[0] < a[0] + a[2] && a[1] < b[1] + b[3] && b[1] < a[1] + a[3]
}

/// Matches `pred` against `gt` (same view and size) as the module doc says.
pub fn match_view(
    pred: &ViewMasks,
    gt: &ViewMasks,
    min_visibility: f64,
    iou_threshold: f64,
) -> Result<MatchStats, MaskError> {
    let mut order: Vec<usize> = (0..pred.instances.len()).collect();
    order.sort_by(|&a, &b| pred.instances[b].score.total_cmp(&pred.instances[a].score).then(a.cmp(&b)));
    let mut taken = vec![false; gt.instances.len()];
    let mut s = MatchStats::default();
    for &p in &order {
        let pi = &pred.instances[p];
        let mut best: Option<(usize, f64)> = None;
        for (g, gi) in gt.instances.iter().enumerate() {
            if taken[g] || !boxes_overlap(&pi.bbox, &gi.bbox) {
                continue;
            }
            let iou = pi.segmentation.iou(&gi.segmentation)?;
            if iou >= iou_threshold && best.is_none_or(|(_, b)| iou > b) {
                best = Some((g, iou));
            }
        }
        match best {
            Some((g, iou)) => {
                taken[g] = true;
                if gt.instances[g].visibility.unwrap_or(1.0) >= min_visibility {
                    s.tp += 1;
                    s.iou_sum += iou;
                } else {
                    s.ignored += 1;
                }
            }
            None => s.fp += 1,
        }
    }
    s.fn_ = gt
        .instances
        .iter()
        .zip(&taken)
        .filter(|(g, &t)| !t && g.visibility.unwrap_or(1.0) >= min_visibility)
        .count();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::masks::{Instance, Rle};

    fn inst(id: u32, score: f64, vis: Option<f64>, f: impl FnMut(u32, u32) -> bool) -> Instance {
        Instance { visibility: vis, ..Instance::from_rle(id, Rle::from_fn(20, 10, f), score) }
    }

    fn view(instances: Vec<Instance>) -> ViewMasks {
        ViewMasks { view: "v".into(), width: 20, height: 10, instances }
    }

    #[test]
    fn hand_computed_matching() {
        let gt = view(vec![
            // Head 1: x 0..4, y 0..5 (20 px), fully visible.
            inst(1, 1.0, Some(1.0), |x, y| x < 4 && y < 5),
            // Head 2: x 10..14 (20 px), visibility 0.3: ignored.
            inst(2, 1.0, Some(0.3), |x, y| (10..14).contains(&x) && y < 5),
            // Head 3: x 16..20 (20 px), visible, not found.
            inst(3, 1.0, Some(0.6), |x, y| x >= 16 && y < 5),
        ]);
        let pred = view(vec![
            // IoU with head 1: 16 / 20 = 0.8 → TP.
            inst(1, 0.9, None, |x, y| x < 4 && y < 4),
            // A second prediction on head 1: head taken → FP.
            inst(2, 0.8, None, |x, y| x < 4 && y < 5),
            // On ignored head 2 → ignored.
            inst(3, 0.7, None, |x, y| (10..14).contains(&x) && y < 5),
            // On nothing → FP.
            inst(4, 0.6, None, |x, y| (5..8).contains(&x) && y >= 7),
        ]);
        let s = match_view(&pred, &gt, 0.5, 0.5).unwrap();
        assert_eq!((s.tp, s.fp, s.fn_, s.ignored), (1, 2, 1, 1));
        assert!((s.iou_sum - 0.8).abs() < 1e-12);
        assert!((s.precision() - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.recall() - 0.5).abs() < 1e-12);
        assert!((s.mean_iou() - 0.8).abs() < 1e-12);
        // Scores decide who gets head 1: the exact prediction first makes it the TP (IoU 1).
        let mut pred2 = pred.clone();
        pred2.instances[1].score = 0.95;
        let s2 = match_view(&pred2, &gt, 0.5, 0.5).unwrap();
        assert_eq!((s2.tp, s2.fp), (1, 2));
        assert!((s2.iou_sum - 1.0).abs() < 1e-12);
        // With min visibility 0.7, head 3 (0.6) is ignored too: no false negative left.
        let s3 = match_view(&pred, &gt, 0.7, 0.5).unwrap();
        assert_eq!((s3.tp, s3.fn_), (1, 0));
        let e = MatchStats::default();
        assert_eq!((e.precision(), e.recall(), e.mean_iou()), (1.0, 1.0, 0.0));
        assert_eq!(s.add(&s3).tp, 2);
    }
}
