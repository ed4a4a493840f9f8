//! Evaluation of a segmentation against ground-truth masks on held-out views (behind
//! `wheatd eval`): the instance masks rendered from the labelled model (kernel S3) are compared
//! with the ground-truth visible masks of the same views.
//!
//! - **Pixel level** (the paper's Table 2): foreground = any head. Per view and summed over all
//!   views (`pixel`, micro average) and averaged over views (`pixel_view_mean`): IoU
//!   `tp / (tp + fp + fn)`, precision `tp / (tp + fp)`, recall `tp / (tp + fn)`, F1.
//! - **Instance level**, per view: a rendered head mask and a ground-truth head mask match when
//!   their IoU is at least `iou_threshold` (0.5; pairs are taken greedily by IoU, one-to-one).
//!   Precision = matched / rendered instances, recall = matched / ground-truth instances, summed
//!   over views. A rendered instance is **merged** when it covers at least `cover_fraction`
//!   (half) of each of two or more ground-truth heads; a ground-truth head is **split** when two
//!   or more rendered instances each lie at least `cover_fraction` inside it.
//! - **Head level**: the same matches counted per distinct head id across the views: a
//!   ground-truth head seen in some held-out view is found when it matches in at least one; a
//!   predicted head is correct when it matches in at least one view it appears in; merged and
//!   split heads are distinct ids merged or split in at least one view.
//!
//! Ground-truth instances smaller than `min_gt_area` pixels (0) are ignored, with their pixels
//! still counted in the pixel-level foreground.

use std::collections::BTreeSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::masks::ViewMasks;
use wheat3dgs_splat::camera::SplatCamera;
use wheat3dgs_splat::model::Gaussians;
use wheat3dgs_splat::ply::load_ply;
use wheat3dgs_splat::render::RenderOptions;

use super::kernels::{render_instance_labels, ViewBuffers};
use super::masks::MaskBits;
use super::SegmentError;

/// Parameters of the evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalParams {
    /// IoU at which a rendered head matches a ground-truth head (0.5).
    pub iou_threshold: f64,
    /// Fraction used by the merge and split counts (0.5).
    pub cover_fraction: f64,
    /// Ground-truth instances with fewer pixels are ignored at the instance level (0).
    pub min_gt_area: u64,
    /// A pixel belongs to the head whose rendered weight exceeds this (0.5).
    pub alpha_threshold: f32,
    pub render: RenderOptions,
}

impl Default for EvalParams {
    fn default() -> Self {
        Self {
            iou_threshold: 0.5,
            cover_fraction: 0.5,
            min_gt_area: 0,
            alpha_threshold: 0.5,
            render: RenderOptions { sh_degree: 0, ..Default::default() },
        }
    }
}

/// Pixel-level foreground/background scores.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PixelMetrics {
    pub tp: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
    pub iou: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

fn f1(p: f64, r: f64) -> f64 {
    if p + r == 0.0 {
        0.0
    } else {
        2.0 * p * r / (p + r)
    }
}

impl PixelMetrics {
    pub fn from_counts(tp: u64, fp: u64, fn_: u64) -> Self {
        let precision = ratio(tp, tp + fp);
        let recall = ratio(tp, tp + fn_);
        Self { tp, fp, fn_, iou: ratio(tp, tp + fp + fn_), precision, recall, f1: f1(precision, recall) }
    }
}

/// Instance-level counts and scores.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct InstanceMetrics {
    pub predicted: u64,
    pub ground_truth: u64,
    pub matched: u64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub merged: u64,
    pub split: u64,
}

impl InstanceMetrics {
    fn finish(mut self) -> Self {
        self.precision = ratio(self.matched, self.predicted);
        self.recall = ratio(self.matched, self.ground_truth);
        self.f1 = f1(self.precision, self.recall);
        self
    }
}

/// Distinct-head counts across the evaluated views.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeadMetrics {
    /// Predicted heads seen in some view, and those matched in at least one.
    pub predicted: u64,
    pub predicted_matched: u64,
    /// Ground-truth heads seen in some view, and those found in at least one.
    pub ground_truth: u64,
    pub found: u64,
    pub precision: f64,
    pub recall: f64,
    pub merged: u64,
    pub split: u64,
}

/// Scores of one view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewEval {
    pub view: String,
    pub pixel: PixelMetrics,
    pub instances: InstanceMetrics,
}

/// The evaluation report (`--json` prints it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub views: Vec<ViewEval>,
    /// Counts summed over views.
    pub pixel: PixelMetrics,
    /// Scores averaged over views (counts summed).
    pub pixel_view_mean: PixelMetrics,
    pub instances: InstanceMetrics,
    pub heads: HeadMetrics,
    pub iou_threshold: f64,
    pub cover_fraction: f64,
}

impl EvalReport {
    /// The summary `wheatd eval masks` prints: pixel scores (summed over views and averaged
    /// per view), instance and head scores, one line each, then one line per view.
    pub fn summary_lines(&self) -> Vec<String> {
        let px = |m: &PixelMetrics| {
            format!("IoU {:.3}, precision {:.3}, recall {:.3}, F1 {:.3}", m.iou, m.precision, m.recall, m.f1)
        };
        let i = &self.instances;
        let h = &self.heads;
        let mut out = vec![
            format!("held-out views: {}; pixels (all views): {}", self.views.len(), px(&self.pixel)),
            format!("pixels (mean over views): {}", px(&self.pixel_view_mean)),
            format!(
                "instances (IoU >= {}): precision {:.3}, recall {:.3}, F1 {:.3} \
                 ({} matched of {} rendered, {} ground truth); merged {}, split {}",
                self.iou_threshold,
                i.precision,
                i.recall,
                i.f1,
                i.matched,
                i.predicted,
                i.ground_truth,
                i.merged,
                i.split
            ),
            format!(
                "heads: precision {:.3} ({} of {} rendered heads matched), \
                 recall {:.3} ({} of {} seen heads found); merged {}, split {}",
                h.precision,
                h.predicted_matched,
                h.predicted,
                h.recall,
                h.found,
                h.ground_truth,
                h.merged,
                h.split
            ),
        ];
        for v in &self.views {
            out.push(format!(
                "  {}: {}; instances P {:.3} R {:.3}",
                v.view,
                px(&v.pixel),
                v.instances.precision,
                v.instances.recall
            ));
        }
        out
    }
}

/// Per-view instance matching result (for the head-level tally).
struct ViewMatch {
    eval: ViewEval,
    pred_ids: Vec<u32>,
    gt_ids: Vec<u32>,
    matched: Vec<(u32, u32)>,
    merged: Vec<u32>,
    split: Vec<u32>,
}

fn eval_view(
    name: &str,
    pred: &[u32],
    width: u32,
    gt: &ViewMasks,
    p: &EvalParams,
) -> Result<ViewMatch, SegmentError> {
    let bad = |msg: String| SegmentError::Masks { view: name.to_string(), msg };
    if (gt.width, gt.height) != (width, pred.len() as u32 / width.max(1))
        || pred.len() != (gt.width * gt.height) as usize
    {
        return Err(bad(format!(
            "ground truth is {}x{}, the rendered view has {} pixels {} wide",
            gt.width,
            gt.height,
            pred.len(),
            width
        )));
    }
    let mut gt_fg = vec![false; pred.len()];
    let mut gts: Vec<(u32, MaskBits)> = Vec::new();
    for inst in &gt.instances {
        let m =
            MaskBits::from_rle(&inst.segmentation).map_err(|e| bad(format!("instance {}: {e}", inst.id)))?;
        for y in 0..m.h {
            for x in 0..m.w {
                if m.bits[(y * m.w + x) as usize] {
                    gt_fg[((m.y0 + y) * width + m.x0 + x) as usize] = true;
                }
            }
        }
        if m.area > 0 && m.area >= p.min_gt_area {
            gts.push((inst.id, m));
        }
    }
    let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
    for (&l, &g) in pred.iter().zip(&gt_fg) {
        match (l != 0, g) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fn_ += 1,
            (false, false) => {}
        }
    }
    let preds = MaskBits::split_labels(pred, width);
    // Intersections of box-overlapping pairs.
    let mut pairs: Vec<(usize, usize, u64, f64)> = Vec::new();
    for (a, (_, pm)) in preds.iter().enumerate() {
        for (b, (_, gm)) in gts.iter().enumerate() {
            if pm.boxes_overlap(gm) {
                let i = pm.intersection(gm);
                if i > 0 {
                    let iou = i as f64 / (pm.area + gm.area - i) as f64;
                    pairs.push((a, b, i, iou));
                }
            }
        }
    }
    let mut by_iou: Vec<&(usize, usize, u64, f64)> =
        pairs.iter().filter(|q| q.3 >= p.iou_threshold).collect();
    by_iou.sort_by(|x, y| y.3.total_cmp(&x.3).then((x.0, x.1).cmp(&(y.0, y.1))));
    let (mut used_p, mut used_g) = (vec![false; preds.len()], vec![false; gts.len()]);
    let mut matched = Vec::new();
    for &&(a, b, _, _) in &by_iou {
        if !used_p[a] && !used_g[b] {
            used_p[a] = true;
            used_g[b] = true;
            matched.push((preds[a].0, gts[b].0));
        }
    }
    let mut merged = Vec::new();
    for (a, (id, _)) in preds.iter().enumerate() {
        let covered = pairs
            .iter()
            .filter(|q| q.0 == a && q.2 as f64 >= p.cover_fraction * gts[q.1].1.area as f64)
            .count();
        if covered >= 2 {
            merged.push(*id);
        }
    }
    let mut split = Vec::new();
    for (b, (id, _)) in gts.iter().enumerate() {
        let inside = pairs
            .iter()
            .filter(|q| q.1 == b && q.2 as f64 >= p.cover_fraction * preds[q.0].1.area as f64)
            .count();
        if inside >= 2 {
            split.push(*id);
        }
    }
    let instances = InstanceMetrics {
        predicted: preds.len() as u64,
        ground_truth: gts.len() as u64,
        matched: matched.len() as u64,
        merged: merged.len() as u64,
        split: split.len() as u64,
        ..Default::default()
    }
    .finish();
    Ok(ViewMatch {
        eval: ViewEval { view: name.to_string(), pixel: PixelMetrics::from_counts(tp, fp, fn_), instances },
        pred_ids: preds.iter().map(|(l, _)| *l).collect(),
        gt_ids: gts.iter().map(|(l, _)| *l).collect(),
        matched,
        merged,
        split,
    })
}

/// Scores rendered instance label images (`(view name, width, labels)`, row-major, 0 = none)
/// against ground-truth masks of the same views, in the same order.
pub fn evaluate_label_images(
    pred: &[(String, u32, Vec<u32>)],
    gt: &[ViewMasks],
    p: &EvalParams,
) -> Result<EvalReport, SegmentError> {
    if pred.len() != gt.len() {
        return Err(SegmentError::Input(format!(
            "evaluation: expected one ground-truth masks file per rendered view ({}), found {}",
            pred.len(),
            gt.len()
        )));
    }
    let mut views = Vec::new();
    let (mut tp, mut fp, mut fn_) = (0, 0, 0);
    let mut inst = InstanceMetrics::default();
    let mut sets: [BTreeSet<u32>; 6] = Default::default();
    let [pred_seen, pred_ok, gt_seen, gt_ok, merged, split] = &mut sets;
    let set = |s: &mut BTreeSet<u32>, it: &[u32]| s.extend(it.iter().copied());
    for ((name, w, labels), g) in pred.iter().zip(gt) {
        let m = eval_view(name, labels, *w, g, p)?;
        tp += m.eval.pixel.tp;
        fp += m.eval.pixel.fp;
        fn_ += m.eval.pixel.fn_;
        let e = &m.eval.instances;
        inst.predicted += e.predicted;
        inst.ground_truth += e.ground_truth;
        inst.matched += e.matched;
        inst.merged += e.merged;
        inst.split += e.split;
        set(pred_seen, &m.pred_ids);
        set(gt_seen, &m.gt_ids);
        set(pred_ok, &m.matched.iter().map(|x| x.0).collect::<Vec<_>>());
        set(gt_ok, &m.matched.iter().map(|x| x.1).collect::<Vec<_>>());
        set(merged, &m.merged);
        set(split, &m.split);
        views.push(m.eval);
    }
    let nv = views.len().max(1) as f64;
    let mean = |f: fn(&PixelMetrics) -> f64| views.iter().map(|v| f(&v.pixel)).sum::<f64>() / nv;
    let pixel_view_mean = PixelMetrics {
        tp,
        fp,
        fn_,
        iou: mean(|m| m.iou),
        precision: mean(|m| m.precision),
        recall: mean(|m| m.recall),
        f1: mean(|m| m.f1),
    };
    let heads = HeadMetrics {
        predicted: pred_seen.len() as u64,
        predicted_matched: pred_ok.len() as u64,
        ground_truth: gt_seen.len() as u64,
        found: gt_ok.len() as u64,
        precision: ratio(pred_ok.len() as u64, pred_seen.len() as u64),
        recall: ratio(gt_ok.len() as u64, gt_seen.len() as u64),
        merged: merged.len() as u64,
        split: split.len() as u64,
    };
    Ok(EvalReport {
        views,
        pixel: PixelMetrics::from_counts(tp, fp, fn_),
        pixel_view_mean,
        instances: inst.finish(),
        heads,
        iou_threshold: p.iou_threshold,
        cover_fraction: p.cover_fraction,
    })
}

/// Renders the instance label image of `cam` for a model labelled `labels` (kernel S3).
pub fn render_labels(
    g: &Gaussians,
    labels: &[u32],
    cam: &SplatCamera,
    render: &RenderOptions,
    alpha_threshold: f32,
) -> Result<Vec<u32>, SegmentError> {
    if labels.len() != g.len() {
        return Err(SegmentError::Input(format!(
            "instance labels: expected {} (one per Gaussian), found {}",
            g.len(),
            labels.len()
        )));
    }
    let vb = ViewBuffers::new(g, cam, render).map_err(SegmentError::Model)?;
    Ok(render_instance_labels(&vb, labels, render, alpha_threshold))
}

/// Renders every held-out view of `ds` (cameras 11 and 12) that has ground-truth masks and
/// scores it (module docs). Fails when no held-out view has ground truth.
pub fn evaluate(
    ds: &Dataset,
    g: &Gaussians,
    labels: &[u32],
    p: &EvalParams,
) -> Result<EvalReport, SegmentError> {
    let mut pred = Vec::new();
    let mut gts = Vec::new();
    for v in ds.held_out_views() {
        let Some(gt) = ds.gt_masks(&v.name)? else { continue };
        let cam =
            SplatCamera::from_view(v).map_err(|err| SegmentError::Camera { view: v.name.clone(), err })?;
        let img = render_labels(g, labels, &cam, &p.render, p.alpha_threshold)?;
        pred.push((v.name.clone(), cam.width, img));
        gts.push(gt);
    }
    if pred.is_empty() {
        return Err(SegmentError::Input(format!(
            "{}: no held-out view (cameras 11, 12) has ground-truth masks in gt/masks/",
            ds.root.display()
        )));
    }
    evaluate_label_images(&pred, &gts, p)
}

/// [`evaluate`] of a result folder: reads `<result>/gaussians.ply`, whose `instance` attribute
/// holds the labels (an error when it has none).
pub fn evaluate_result_dir(
    dataset: &Path,
    result: &Path,
    p: &EvalParams,
) -> Result<EvalReport, SegmentError> {
    let ds = Dataset::open(dataset)?;
    let path = result.join("gaussians.ply");
    let ply = load_ply(&path).map_err(|err| SegmentError::PlyFile { path: path.clone(), err })?;
    let Some(inst) = ply.instances else {
        return Err(SegmentError::Input(format!(
            "{}: expected an `instance` property (run `wheatd segment` first), found none",
            path.display()
        )));
    };
    evaluate(&ds, &ply.gaussians, &inst.labels, p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt_of(labels: &[u32], w: u32) -> ViewMasks {
        ViewMasks::from_labels("v", w, labels.len() as u32 / w, labels)
    }

    #[test]
    fn pixel_and_instance_scores_on_a_hand_made_view() {
        // 6x4 image. Ground truth heads 10 (left block), 20 (right block), 30 (tiny, bottom).
        #[rustfmt::skip]
        let gt = [
            10, 10, 0, 20, 20, 0,
            10, 10, 0, 20, 20, 0,
            0,  0,  0, 0,  0,  0,
            0,  0,  0, 0,  0,  30,
        ];
        // Prediction: head 1 = head 10 exactly, head 2 covers 20 and a stray column.
        #[rustfmt::skip]
        let pred = [
            1, 1, 0, 2, 2, 2,
            1, 1, 0, 2, 2, 2,
            0, 0, 0, 0, 0, 0,
            0, 0, 0, 0, 0, 0,
        ];
        let r = evaluate_label_images(
            &[("v".into(), 6, pred.to_vec())],
            &[gt_of(&gt, 6)],
            &EvalParams::default(),
        )
        .unwrap();
        // tp 8, fp 2, fn 1.
        assert_eq!((r.pixel.tp, r.pixel.fp, r.pixel.fn_), (8, 2, 1));
        assert!((r.pixel.iou - 8.0 / 11.0).abs() < 1e-12);
        assert!((r.pixel.precision - 0.8).abs() < 1e-12);
        assert!((r.pixel.recall - 8.0 / 9.0).abs() < 1e-12);
        // Head 2's IoU with 20 is 4/6 >= 0.5: both match; head 30 is missed.
        assert_eq!((r.instances.predicted, r.instances.ground_truth, r.instances.matched), (2, 3, 2));
        assert!((r.instances.recall - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!((r.instances.merged, r.instances.split), (0, 0));
        assert_eq!((r.heads.found, r.heads.ground_truth, r.heads.predicted_matched), (2, 3, 2));
        // Ignoring tiny ground truth: recall 1.
        let p = EvalParams { min_gt_area: 2, ..Default::default() };
        let r = evaluate_label_images(&[("v".into(), 6, pred.to_vec())], &[gt_of(&gt, 6)], &p).unwrap();
        assert_eq!(r.instances.ground_truth, 2);
        assert_eq!(r.pixel.fn_, 1, "ignored instances still count as foreground pixels");
    }

    #[test]
    fn merged_and_split_heads_are_counted() {
        #[rustfmt::skip]
        let gt = [
            1, 1, 0, 2, 2,
            1, 1, 0, 2, 2,
            3, 3, 3, 3, 0,
        ];
        // Prediction 7 covers heads 1 and 2 (merge); head 3 is split into 8 and 9.
        #[rustfmt::skip]
        let pred = [
            7, 7, 7, 7, 7,
            7, 7, 7, 7, 7,
            8, 8, 9, 9, 0,
        ];
        let r = evaluate_label_images(
            &[("v".into(), 5, pred.to_vec())],
            &[gt_of(&gt, 5)],
            &EvalParams::default(),
        )
        .unwrap();
        assert_eq!(r.instances.merged, 1);
        assert_eq!(r.instances.split, 1);
        assert_eq!(r.instances.matched, 1, "8 and 9 each have IoU 0.5 with head 3: one is matched");
        assert_eq!((r.heads.merged, r.heads.split), (1, 1));
    }

    #[test]
    fn mismatched_sizes_are_an_error_naming_the_view() {
        let gt = gt_of(&[0, 1, 1, 0], 2);
        let e = evaluate_label_images(&[("p1_c11".into(), 3, vec![0; 6])], &[gt], &EvalParams::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("p1_c11") && e.contains("2x2"), "{e}");
    }
}
