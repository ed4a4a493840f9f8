//! Multi-view instance association: the match-and-fine-tune loop (paper §3.4, as the reference
//! code runs it; see `reference-notes.md`, "3D segmentation").
//!
//! 1. Every non-empty mask of every training view enters a pool; they are visited in a random
//!    order drawn from the seed (`ChaCha8Rng`), skipping masks that have left the pool.
//! 2. The seed mask is lifted alone ([`super::lift::lift_mask_set`]); with the **seed-view
//!    height filter** on, Gaussians below the mean height of the whole model get no foreground
//!    weight from the seed mask (the seed view looks down into the canopy, and the rays through
//!    a head reach leaves and soil behind it). No foreground Gaussian: the seed is dropped.
//! 3. The selection is rendered (kernel S2, restricted to the tiles its Gaussians touch) into
//!    every training view not yet matched; `alpha > alpha_threshold` (0.5) is the predicted mask.
//!    Among that view's candidate masks whose box overlaps the prediction's box, the one with
//!    the best IoU is taken, and accepted when the criterion holds: IoU > 0.6 (the reference
//!    code, default) or, as the paper's text says, precision > 0.8, where precision is the
//!    fraction of the candidate mask covered by the prediction (`|M̂ ∩ M| / |M|`: the paper
//!    picks precision because the rendered `M̂` is often stretched, so the 2D mask should lie
//!    inside it).
//! 4. All accepted masks join the head, the problem is re-solved over every matched mask
//!    (the seed keeps its height filter) and step 3 repeats over the still unmatched views,
//!    until a round adds nothing (at most `max_refine_rounds` = 99 re-solves).
//! 5. A seed that matched fewer than `min_matched_views` (1) other views makes no head; it is
//!    **retried once** after the first pass over the pool. First-pass candidates are the masks
//!    still in the pool (matched masks leave it); retry candidates are all masks, so a mask whose
//!    head was found from other views lifts, matches that head's masks and rejoins it through the
//!    merge check below. (The reference's retry is never reached: it visits its shuffled list
//!    once.)
//! 6. **Merge check** (the reference's `reset_label`): if more than `merge_overlap` (80 %) of the
//!    new head's Gaussians already belong to heads, and the most common of those heads holds at
//!    least `merge_intersection` (60 %) of them, the new head merges into it; otherwise it gets
//!    the next id. Either way its Gaussians take that id (overwriting earlier labels, as the
//!    reference), and its matched masks leave the pool.
//! 7. Heads left without Gaussians by later overwrites are dropped and ids are renumbered
//!    `1..=H` in creation order.
//!
//! Deterministic: the order comes from the seed, views are matched in parallel but collected
//! in view order, and every sum runs in a fixed order.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::splat::render::RenderOptions;

use super::kernels::{render_selection, ViewBuffers};
use super::lift::{lift_mask_set, ViewContribs};
use super::masks::MaskBits;

/// How a rendered selection is accepted as the same head as a view's best-IoU mask.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "threshold", rename_all = "snake_case")]
pub enum MatchCriterion {
    /// IoU above the threshold (the reference code: 0.6).
    Iou(f64),
    /// Precision `|M̂ ∩ M| / |M|` above the threshold (the paper's text: 0.8).
    Precision(f64),
}

impl MatchCriterion {
    /// The reference code's criterion, IoU > 0.6.
    pub const REFERENCE: MatchCriterion = MatchCriterion::Iou(0.6);
    /// The paper's criterion, precision > 0.8.
    pub const PAPER: MatchCriterion = MatchCriterion::Precision(0.8);

    fn threshold(&self) -> f64 {
        match *self {
            MatchCriterion::Iou(t) | MatchCriterion::Precision(t) => t,
        }
    }
}

impl Default for MatchCriterion {
    fn default() -> Self {
        Self::REFERENCE
    }
}

/// Parameters of the loop (module docs give the defaults' sources).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AssociateParams {
    /// Seed of the visiting order.
    pub seed: u64,
    pub criterion: MatchCriterion,
    /// FlashSplat's background bias γ (0).
    pub background_bias: f32,
    /// Keep Gaussians below the model's mean height out of the seed mask's foreground (true).
    pub seed_height_filter: bool,
    /// Re-solves after the first match round (99).
    pub max_refine_rounds: u32,
    /// Retry seeds that matched nothing once, after the first pass (true).
    pub retry_unmatched: bool,
    /// Other views a seed must match to make a head (1).
    pub min_matched_views: usize,
    /// Merge when more than this fraction of a new head's Gaussians already has a head (0.8) ...
    pub merge_overlap: f64,
    /// ... and the most common such head holds at least this fraction of them (0.6).
    pub merge_intersection: f64,
    /// A rendered selection's pixels with alpha above this form its mask (0.5).
    pub alpha_threshold: f32,
}

impl Default for AssociateParams {
    fn default() -> Self {
        Self {
            seed: 0,
            criterion: MatchCriterion::default(),
            background_bias: 0.0,
            seed_height_filter: true,
            max_refine_rounds: 99,
            retry_unmatched: true,
            min_matched_views: 1,
            merge_overlap: 0.8,
            merge_intersection: 0.6,
            alpha_threshold: 0.5,
        }
    }
}

impl AssociateParams {
    /// Checks ranges; the message names the field, what was expected and what was found.
    pub fn validate(&self) -> Result<(), String> {
        let t = self.criterion.threshold();
        if !(0.0..1.0).contains(&t) {
            return Err(format!("criterion threshold: expected 0 <= t < 1, found {t}"));
        }
        if !(self.background_bias.is_finite() && self.background_bias.abs() < 1.0) {
            return Err(format!("background_bias: expected -1 < bias < 1, found {}", self.background_bias));
        }
        for (name, v) in [("merge_overlap", self.merge_overlap), ("merge_intersection", self.merge_intersection)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name}: expected a fraction in 0..=1, found {v}"));
            }
        }
        if !(self.alpha_threshold > 0.0 && self.alpha_threshold < 1.0) {
            return Err(format!("alpha_threshold: expected 0 < t < 1, found {}", self.alpha_threshold));
        }
        Ok(())
    }
}

/// One training view as association reads it.
#[derive(Clone, Copy, Debug)]
pub struct AssocView<'a> {
    pub buffers: &'a ViewBuffers,
    /// The view's masks (empty ones never seed nor match).
    pub masks: &'a [MaskBits],
    /// S1 weights of those masks and the view's totals.
    pub contribs: &'a ViewContribs,
}

/// A head found by association.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AssocHead {
    /// 1-based, unique.
    pub id: u32,
    /// `(view, mask)` of the seed that created it.
    pub seed: (usize, usize),
    /// Every matched `(view, mask)`, seed first, including masks of seeds merged into it.
    pub masks: Vec<(usize, usize)>,
    /// Gaussians labelled with this head at the end.
    pub n_gaussians: usize,
    /// Match rounds of the seed that created it.
    pub rounds: u32,
    /// Later seeds merged into it.
    pub merged_seeds: u32,
}

impl AssocHead {
    /// Distinct views among its masks.
    pub fn n_views(&self) -> usize {
        let mut v: Vec<usize> = self.masks.iter().map(|m| m.0).collect();
        v.sort_unstable();
        v.dedup();
        v.len()
    }
}

/// Counts of what the loop did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AssociationStats {
    /// Non-empty masks in the pool at the start.
    pub masks: usize,
    /// Seeds lifted (first pass and retries).
    pub seeds: usize,
    /// Seeds whose lift selected no Gaussian.
    pub no_foreground: usize,
    /// First-pass seeds that matched too few views.
    pub unmatched: usize,
    /// Retries run, and those that made or joined a head.
    pub retried: usize,
    pub retry_matched: usize,
    /// Heads created, seeds merged into an existing head, heads dropped empty at the end.
    pub heads_created: usize,
    pub merged: usize,
    pub dropped_empty: usize,
    /// Masks that ended up matched to a head.
    pub masks_assigned: usize,
    /// Selection renders into views.
    pub renders: usize,
}

/// The result: a label per Gaussian (0 = none) and the heads.
#[derive(Clone, Debug, PartialEq)]
pub struct Association {
    pub labels: Vec<u32>,
    pub heads: Vec<AssocHead>,
    pub stats: AssociationStats,
}

/// A seed's grown head before the merge check.
struct Grown {
    masks: Vec<(usize, usize)>,
    selection: Vec<u32>,
    rounds: u32,
}

enum Outcome {
    NoForeground,
    Unmatched,
    Head(Grown),
}

struct Ctx<'a> {
    views: &'a [AssocView<'a>],
    contribs: Vec<&'a ViewContribs>,
    opts: &'a RenderOptions,
    p: &'a AssociateParams,
    low: Option<Vec<bool>>,
    /// `in_pool[v][k]`: mask `k` of view `v` has not been matched.
    in_pool: Vec<Vec<bool>>,
    flags: Vec<bool>,
    renders: usize,
}

impl Ctx<'_> {
    fn lift(&self, set: &[(usize, usize)]) -> Vec<u32> {
        lift_mask_set(&self.contribs, set, self.low.as_deref(), self.p.background_bias)
    }

    /// The best candidate of view `u` for the selection, if it passes the criterion.
    fn best_match(&self, u: usize, sel: &[u32], all_candidates: bool) -> Option<usize> {
        let v = &self.views[u];
        let rect = v.buffers.bounding_tiles(sel)?;
        let alpha = render_selection(v.buffers, &self.flags, self.opts, rect);
        let (x0, y0, w, h) = rect.pixels(&v.buffers.grid);
        let pred = MaskBits::from_threshold(&alpha, x0, y0, w, h, self.p.alpha_threshold);
        if pred.is_empty() {
            return None;
        }
        let mut best: Option<(usize, f64, u64)> = None;
        for (k, m) in v.masks.iter().enumerate() {
            if !(all_candidates || self.in_pool[u][k]) || !pred.boxes_overlap(m) {
                continue;
            }
            let inter = pred.intersection(m);
            let iou = inter as f64 / (pred.area + m.area - inter) as f64;
            if best.is_none_or(|b| iou > b.1) {
                best = Some((k, iou, inter));
            }
        }
        let (k, iou, inter) = best?;
        let ok = match self.p.criterion {
            MatchCriterion::Iou(t) => iou > t,
            MatchCriterion::Precision(t) => inter as f64 / v.masks[k].area as f64 > t,
        };
        ok.then_some(k)
    }

    fn set_flags(&mut self, sel: &[u32], on: bool) {
        for &i in sel {
            self.flags[i as usize] = on;
        }
    }

    fn grow(&mut self, seed: (usize, usize), all_candidates: bool) -> Outcome {
        let mut sel = self.lift(&[seed]);
        if sel.is_empty() {
            return Outcome::NoForeground;
        }
        let mut matched = vec![seed];
        let mut open: Vec<usize> = (0..self.views.len()).filter(|&u| u != seed.0).collect();
        let mut rounds = 0u32;
        loop {
            rounds += 1;
            self.set_flags(&sel, true);
            let this = &*self;
            let found: Vec<Option<usize>> =
                open.par_iter().map(|&u| this.best_match(u, &sel, all_candidates)).collect();
            self.renders += open.len();
            self.set_flags(&sel, false);
            let new: Vec<(usize, usize)> =
                open.iter().zip(&found).filter_map(|(&u, k)| k.map(|k| (u, k))).collect();
            if new.is_empty() {
                break;
            }
            open.retain(|u| !new.iter().any(|m| m.0 == *u));
            matched.extend_from_slice(&new);
            sel = self.lift(&matched);
            if rounds >= self.p.max_refine_rounds || open.is_empty() || sel.is_empty() {
                break;
            }
        }
        if matched.len() - 1 < self.p.min_matched_views || sel.is_empty() {
            return Outcome::Unmatched;
        }
        Outcome::Head(Grown { masks: matched, selection: sel, rounds })
    }
}

/// Runs the loop over `views` for a model of `positions.len() / 3` Gaussians (module docs).
pub fn associate(views: &[AssocView], positions: &[f32], opts: &RenderOptions, p: &AssociateParams) -> Association {
    let n = positions.len() / 3;
    let low = p.seed_height_filter.then(|| {
        let mean = if n == 0 { 0.0 } else { (0..n).map(|i| positions[3 * i + 2] as f64).sum::<f64>() / n as f64 };
        (0..n).map(|i| (positions[3 * i + 2] as f64) < mean).collect::<Vec<bool>>()
    });
    let mut ctx = Ctx {
        views,
        contribs: views.iter().map(|v| v.contribs).collect(),
        opts,
        p,
        low,
        in_pool: views.iter().map(|v| v.masks.iter().map(|m| !m.is_empty()).collect()).collect(),
        flags: vec![false; n],
        renders: 0,
    };
    let mut order: Vec<(usize, usize)> = views
        .iter()
        .enumerate()
        .flat_map(|(v, view)| view.masks.iter().enumerate().filter(|(_, m)| !m.is_empty()).map(move |(k, _)| (v, k)))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    order.shuffle(&mut rng);
    let mut stats = AssociationStats { masks: order.len(), ..Default::default() };
    let mut labels = vec![0u32; n];
    let mut heads: Vec<AssocHead> = Vec::new();
    let mut retry = Vec::new();
    for pass in 0..2 {
        let queue = if pass == 0 { order.clone() } else { std::mem::take(&mut retry) };
        let all_candidates = pass == 1;
        for seed in queue {
            if !ctx.in_pool[seed.0][seed.1] {
                continue;
            }
            stats.seeds += 1;
            if pass == 1 {
                stats.retried += 1;
            }
            match ctx.grow(seed, all_candidates) {
                Outcome::NoForeground => stats.no_foreground += 1,
                Outcome::Unmatched => {
                    if pass == 0 {
                        stats.unmatched += 1;
                        if p.retry_unmatched {
                            retry.push(seed);
                        }
                    }
                }
                Outcome::Head(g) => {
                    if pass == 1 {
                        stats.retry_matched += 1;
                    }
                    commit(&mut labels, &mut heads, &mut stats, &mut ctx.in_pool, seed, g, p);
                }
            }
        }
    }
    stats.renders = ctx.renders;
    // Drop heads left empty, renumber 1..=H in creation order.
    let mut counts = vec![0usize; heads.len() + 1];
    for &l in &labels {
        counts[l as usize] += 1;
    }
    let mut remap = vec![0u32; heads.len() + 1];
    let mut kept = Vec::new();
    for h in heads {
        let c = counts[h.id as usize];
        if c == 0 {
            stats.dropped_empty += 1;
            continue;
        }
        let id = kept.len() as u32 + 1;
        remap[h.id as usize] = id;
        kept.push(AssocHead { id, n_gaussians: c, ..h });
    }
    for l in &mut labels {
        *l = remap[*l as usize];
    }
    stats.masks_assigned = ctx.in_pool.iter().flatten().filter(|&&b| !b).count()
        - views.iter().flat_map(|v| v.masks.iter()).filter(|m| m.is_empty()).count();
    Association { labels, heads: kept, stats }
}

/// The merge check and the labelling of a grown head (module docs, step 6).
fn commit(
    labels: &mut [u32],
    heads: &mut Vec<AssocHead>,
    stats: &mut AssociationStats,
    in_pool: &mut [Vec<bool>],
    seed: (usize, usize),
    g: Grown,
    p: &AssociateParams,
) {
    let s = &g.selection;
    let labelled = s.iter().filter(|&&i| labels[i as usize] != 0).count();
    let mut target = None;
    if labelled as f64 > p.merge_overlap * s.len() as f64 {
        let mut ids: Vec<u32> = s.iter().map(|&i| labels[i as usize]).filter(|&l| l != 0).collect();
        ids.sort_unstable();
        // Most common head, smallest id on ties.
        let (mut best, mut best_n, mut k) = (0u32, 0usize, 0usize);
        while k < ids.len() {
            let l = ids[k];
            let start = k;
            while k < ids.len() && ids[k] == l {
                k += 1;
            }
            if k - start > best_n {
                best = l;
                best_n = k - start;
            }
        }
        if best_n as f64 >= p.merge_intersection * s.len() as f64 {
            target = Some(best);
        }
    }
    let id = match target {
        Some(h) => {
            stats.merged += 1;
            let head = &mut heads[h as usize - 1];
            head.merged_seeds += 1;
            for m in &g.masks {
                if !head.masks.contains(m) {
                    head.masks.push(*m);
                }
            }
            h
        }
        None => {
            stats.heads_created += 1;
            let id = heads.len() as u32 + 1;
            heads.push(AssocHead { id, seed, masks: g.masks.clone(), n_gaussians: 0, rounds: g.rounds, merged_seeds: 0 });
            id
        }
    };
    for &i in s {
        labels[i as usize] = id;
    }
    for &(v, k) in &g.masks {
        in_pool[v][k] = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grown(sel: std::ops::Range<u32>, masks: Vec<(usize, usize)>) -> Grown {
        Grown { masks, selection: sel.collect(), rounds: 1 }
    }

    #[test]
    fn merge_check_follows_the_reference_rule() {
        let p = AssociateParams::default();
        let mut labels = vec![0u32; 40];
        let mut heads = Vec::new();
        let mut stats = AssociationStats::default();
        let mut pool = vec![vec![true; 4]; 3];
        // Head 1: Gaussians 0..10.
        commit(&mut labels, &mut heads, &mut stats, &mut pool, (0, 0), grown(0..10, vec![(0, 0), (1, 0)]), &p);
        assert_eq!((heads.len(), stats.heads_created), (1, 1));
        assert!(!pool[0][0] && !pool[1][0] && pool[2][0]);
        // 10 of 11 (91 %) already head 1: merges, its masks join head 1, Gaussian 10 becomes 1.
        commit(&mut labels, &mut heads, &mut stats, &mut pool, (2, 0), grown(0..11, vec![(2, 0), (1, 0)]), &p);
        assert_eq!((heads.len(), stats.merged), (1, 1));
        assert_eq!(heads[0].masks, vec![(0, 0), (1, 0), (2, 0)]);
        assert_eq!(heads[0].merged_seeds, 1);
        assert!(labels[..11].iter().all(|&l| l == 1));
        // Half labelled: a new head 2 that takes over Gaussians 7..11 (overwrite, as the reference).
        commit(&mut labels, &mut heads, &mut stats, &mut pool, (0, 1), grown(7..15, vec![(0, 1), (1, 1)]), &p);
        assert_eq!(heads.len(), 2);
        assert!(labels[..7].iter().all(|&l| l == 1) && labels[7..15].iter().all(|&l| l == 2));
        // All labelled but split 5 / 5 between heads 1 and 2 (best 50 % < 60 %): a new head 3.
        commit(&mut labels, &mut heads, &mut stats, &mut pool, (0, 2), grown(2..12, vec![(0, 2)]), &p);
        assert_eq!(heads.len(), 3);
        assert_eq!(stats.merged, 1);
        assert!(labels[2..12].iter().all(|&l| l == 3) && labels[..2] == [1, 1]);
    }

    #[test]
    fn parameters_out_of_range_are_refused_by_name() {
        for (p, field) in [
            (AssociateParams { criterion: MatchCriterion::Iou(1.5), ..Default::default() }, "criterion"),
            (AssociateParams { background_bias: f32::NAN, ..Default::default() }, "background_bias"),
            (AssociateParams { merge_overlap: -0.1, ..Default::default() }, "merge_overlap"),
            (AssociateParams { alpha_threshold: 1.0, ..Default::default() }, "alpha_threshold"),
        ] {
            let e = p.validate().unwrap_err();
            assert!(e.starts_with(field), "{e}");
        }
        assert!(AssociateParams::default().validate().is_ok());
    }
}
