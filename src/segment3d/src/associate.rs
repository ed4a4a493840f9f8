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
//!    Among that view's masks whose box overlaps the prediction's box — all of them, including
//!    masks already matched to other heads, as the reference's `find_match` — the one with the
//!    best IoU is taken, and accepted when the criterion holds: IoU > 0.6 (the reference code,
//!    default) or, as the paper's text says, precision > 0.8, where precision is the fraction of
//!    the candidate mask covered by the prediction (`|M̂ ∩ M| / |M|`: the paper picks precision
//!    because the rendered `M̂` is often stretched, so the 2D mask should lie inside it).
//! 4. All accepted masks join the head, the problem is re-solved over every matched mask
//!    (the seed keeps its height filter) and step 3 repeats over the still unmatched views,
//!    until a round adds nothing (at most `max_refine_rounds` = 99 re-solves).
//! 5. A seed that matched fewer than `min_matched_views` (1) other views makes no head (as the
//!    reference) and is **retried once** after the first pass, if still unmatched by then: its
//!    lift alone goes through the Gaussian merge check of step 6, so a mask of a head already
//!    found from other views (one too occluded or too small in its view to pass the match
//!    criterion) joins that head. (The reference's retry is never reached: it visits its
//!    shuffled list once.)
//! 6. **Merge check** (the reference's `reset_label`): if more than `merge_overlap` (80 %) of
//!    the new head's Gaussians already belong to heads, and the most common of those heads holds
//!    at least `merge_intersection` (60 %) of them, it merges into that head. Otherwise it gets
//!    the next id. Either way its Gaussians take that id (overwriting earlier labels, as the
//!    reference) and its masks leave the pool. Optional, off by default (`merge_shared_masks`,
//!    an addition): before that, a head that matched masks already matched to an existing head
//!    — at least the given fraction of its masks besides the seed — merges into the head sharing
//!    most. It only helps where a head's Gaussians form a thin shell, so that masks from
//!    different sides lift disjoint Gaussians the Gaussian rule never merges (on a `small`
//!    stand-in model of 2.5 mm surface Gaussians, heads were split three to four ways with or
//!    without it: 367 to 451 heads for 120 across the variants tried). On solid heads it changed
//!    nothing on a trained model and added 4 split heads on `small` (120 → 124 heads),
//!    so the reference's behaviour stays the default.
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

use wheat3dgs_splat::render::RenderOptions;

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

    /// The criterion named `iou` (default threshold 0.6) or `precision` (0.8), with `threshold`
    /// replacing the default; the error names what was expected and what was found.
    pub fn from_name(name: &str, threshold: Option<f64>) -> Result<Self, String> {
        let c = match name.trim().to_ascii_lowercase().as_str() {
            "iou" => MatchCriterion::Iou(threshold.unwrap_or(Self::REFERENCE.threshold())),
            "precision" => MatchCriterion::Precision(threshold.unwrap_or(Self::PAPER.threshold())),
            _ => return Err(format!("criterion: expected `iou` or `precision`, found `{name}`")),
        };
        let t = c.threshold();
        if !(0.0..1.0).contains(&t) {
            return Err(format!("criterion threshold: expected 0 <= t < 1, found {t}"));
        }
        Ok(c)
    }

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
    /// Merge a head into an existing one that already holds at least this fraction of its
    /// matched masks besides the seed (`None`, the reference: off; see the module docs).
    pub merge_shared_masks: Option<f64>,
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
            merge_shared_masks: None,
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
        if let Some(f) = self.merge_shared_masks {
            if !(0.0..=1.0).contains(&f) {
                return Err(format!("merge_shared_masks: expected a fraction in 0..=1, found {f}"));
            }
        }
        for (name, v) in
            [("merge_overlap", self.merge_overlap), ("merge_intersection", self.merge_intersection)]
        {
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
    /// Retries run, and those that joined a head.
    pub retried: usize,
    pub retry_joined: usize,
    /// Heads created; seeds merged into an existing head by shared masks and by shared
    /// Gaussians; heads dropped empty at the end.
    pub heads_created: usize,
    pub merged_by_masks: usize,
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
    fn best_match(&self, u: usize, sel: &[u32]) -> Option<usize> {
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
            if !pred.boxes_overlap(m) {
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

    fn grow(&mut self, seed: (usize, usize)) -> Outcome {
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
            let found: Vec<Option<usize>> = open.par_iter().map(|&u| this.best_match(u, &sel)).collect();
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
pub fn associate(
    views: &[AssocView],
    positions: &[f32],
    opts: &RenderOptions,
    p: &AssociateParams,
) -> Association {
    let n = positions.len() / 3;
    let low = p.seed_height_filter.then(|| {
        let mean =
            if n == 0 { 0.0 } else { (0..n).map(|i| positions[3 * i + 2] as f64).sum::<f64>() / n as f64 };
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
        .flat_map(|(v, view)| {
            view.masks.iter().enumerate().filter(|(_, m)| !m.is_empty()).map(move |(k, _)| (v, k))
        })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    order.shuffle(&mut rng);
    let mut stats = AssociationStats { masks: order.len(), ..Default::default() };
    let mut labels = vec![0u32; n];
    let mut heads: Vec<AssocHead> = Vec::new();
    let mut retry = Vec::new();
    let mut owner: Vec<Vec<u32>> = views.iter().map(|v| vec![0; v.masks.len()]).collect();
    for &seed in &order {
        if !ctx.in_pool[seed.0][seed.1] {
            continue;
        }
        stats.seeds += 1;
        match ctx.grow(seed) {
            Outcome::NoForeground => stats.no_foreground += 1,
            Outcome::Unmatched => {
                stats.unmatched += 1;
                if p.retry_unmatched {
                    retry.push(seed);
                }
            }
            Outcome::Head(g) => {
                commit(&mut labels, &mut heads, &mut owner, &mut stats, &mut ctx.in_pool, seed, g, p)
            }
        }
    }
    for seed in retry {
        if !ctx.in_pool[seed.0][seed.1] {
            continue;
        }
        stats.retried += 1;
        let sel = ctx.lift(&[seed]);
        if let Some(h) = gaussian_merge_target(&labels, &sel, p) {
            stats.retry_joined += 1;
            let g = Grown { masks: vec![seed], selection: sel, rounds: 0 };
            join(&mut labels, &mut heads, &mut owner, &mut ctx.in_pool, h, &g);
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

/// The reference's merge target: the head holding most of `sel` when more than `merge_overlap`
/// of `sel` is labelled and that head holds at least `merge_intersection` of it.
fn gaussian_merge_target(labels: &[u32], sel: &[u32], p: &AssociateParams) -> Option<u32> {
    let labelled = sel.iter().filter(|&&i| labels[i as usize] != 0).count();
    if sel.is_empty() || labelled as f64 <= p.merge_overlap * sel.len() as f64 {
        return None;
    }
    let mut ids: Vec<u32> = sel.iter().map(|&i| labels[i as usize]).filter(|&l| l != 0).collect();
    ids.sort_unstable();
    most_common(&ids).filter(|&(_, n)| n as f64 >= p.merge_intersection * sel.len() as f64).map(|(h, _)| h)
}

/// Most common value of a sorted list and its count (smallest value on ties).
fn most_common(sorted: &[u32]) -> Option<(u32, usize)> {
    let mut best: Option<(u32, usize)> = None;
    let mut k = 0;
    while k < sorted.len() {
        let l = sorted[k];
        let start = k;
        while k < sorted.len() && sorted[k] == l {
            k += 1;
        }
        if best.is_none_or(|b| k - start > b.1) {
            best = Some((l, k - start));
        }
    }
    best
}

/// Adds a grown head's masks and Gaussians to head `h`.
fn join(
    labels: &mut [u32],
    heads: &mut [AssocHead],
    owner: &mut [Vec<u32>],
    in_pool: &mut [Vec<bool>],
    h: u32,
    g: &Grown,
) {
    let head = &mut heads[h as usize - 1];
    head.merged_seeds += 1;
    for m in &g.masks {
        if !head.masks.contains(m) {
            head.masks.push(*m);
        }
    }
    for &i in &g.selection {
        labels[i as usize] = h;
    }
    for &(v, k) in &g.masks {
        in_pool[v][k] = false;
        if owner[v][k] == 0 {
            owner[v][k] = h;
        }
    }
}

/// The merge check and the labelling of a grown head (module docs, step 6). `owner[v][k]` is
/// the head that first matched mask `k` of view `v` (0: none).
fn commit(
    labels: &mut [u32],
    heads: &mut Vec<AssocHead>,
    owner: &mut [Vec<u32>],
    stats: &mut AssociationStats,
    in_pool: &mut [Vec<bool>],
    seed: (usize, usize),
    g: Grown,
    p: &AssociateParams,
) {
    // Shared masks (the seed is unmatched, so only the others can be shared).
    let mut owners: Vec<u32> = g.masks[1..].iter().map(|&(v, k)| owner[v][k]).filter(|&h| h != 0).collect();
    owners.sort_unstable();
    let by_masks = p.merge_shared_masks.and_then(|f| {
        most_common(&owners)
            .filter(|&(_, n)| n > 0 && n as f64 >= f * (g.masks.len() - 1) as f64)
            .map(|(h, _)| h)
    });
    let target = match by_masks {
        Some(h) => {
            stats.merged_by_masks += 1;
            Some(h)
        }
        None => {
            let t = gaussian_merge_target(labels, &g.selection, p);
            if t.is_some() {
                stats.merged += 1;
            }
            t
        }
    };
    match target {
        Some(h) => join(labels, heads, owner, in_pool, h, &g),
        None => {
            stats.heads_created += 1;
            let id = heads.len() as u32 + 1;
            heads.push(AssocHead {
                id,
                seed,
                masks: g.masks.clone(),
                n_gaussians: 0,
                rounds: g.rounds,
                merged_seeds: 0,
            });
            for &i in &g.selection {
                labels[i as usize] = id;
            }
            for &(v, k) in &g.masks {
                in_pool[v][k] = false;
                if owner[v][k] == 0 {
                    owner[v][k] = id;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grown(sel: std::ops::Range<u32>, masks: Vec<(usize, usize)>) -> Grown {
        Grown { masks, selection: sel.collect(), rounds: 1 }
    }

    struct State {
        labels: Vec<u32>,
        heads: Vec<AssocHead>,
        owner: Vec<Vec<u32>>,
        stats: AssociationStats,
        pool: Vec<Vec<bool>>,
    }

    impl State {
        fn new() -> Self {
            Self {
                labels: vec![0; 40],
                heads: Vec::new(),
                owner: vec![vec![0; 4]; 4],
                stats: AssociationStats::default(),
                pool: vec![vec![true; 4]; 4],
            }
        }

        fn commit(&mut self, seed: (usize, usize), g: Grown, p: &AssociateParams) {
            commit(
                &mut self.labels,
                &mut self.heads,
                &mut self.owner,
                &mut self.stats,
                &mut self.pool,
                seed,
                g,
                p,
            );
        }
    }

    #[test]
    fn gaussian_merge_check_follows_the_reference_rule() {
        let p = AssociateParams::default();
        let mut s = State::new();
        // Head 1: Gaussians 0..10.
        s.commit((0, 0), grown(0..10, vec![(0, 0), (1, 0)]), &p);
        assert_eq!((s.heads.len(), s.stats.heads_created), (1, 1));
        assert!(!s.pool[0][0] && !s.pool[1][0] && s.pool[2][0]);
        assert_eq!((s.owner[0][0], s.owner[1][0]), (1, 1));
        // 10 of 11 (91 %) already head 1: merges, its masks join head 1, Gaussian 10 becomes 1.
        s.commit((2, 0), grown(0..11, vec![(2, 0), (3, 0)]), &p);
        assert_eq!((s.heads.len(), s.stats.merged), (1, 1));
        assert_eq!(s.heads[0].masks, vec![(0, 0), (1, 0), (2, 0), (3, 0)]);
        assert_eq!(s.heads[0].merged_seeds, 1);
        assert!(s.labels[..11].iter().all(|&l| l == 1));
        // Half labelled: a new head 2 that takes over Gaussians 7..11 (overwrite, as the reference).
        s.commit((0, 1), grown(7..15, vec![(0, 1), (1, 1)]), &p);
        assert_eq!(s.heads.len(), 2);
        assert!(s.labels[..7].iter().all(|&l| l == 1) && s.labels[7..15].iter().all(|&l| l == 2));
        // All labelled but split 5 / 5 between heads 1 and 2 (best 50 % < 60 %): a new head 3.
        s.commit((0, 2), grown(2..12, vec![(0, 2), (2, 2)]), &p);
        assert_eq!(s.heads.len(), 3);
        assert_eq!(s.stats.merged, 1);
        assert!(s.labels[2..12].iter().all(|&l| l == 3) && s.labels[..2] == [1, 1]);
        assert_eq!(s.stats.merged_by_masks, 0);
    }

    #[test]
    fn heads_sharing_matched_masks_merge() {
        let p = AssociateParams { merge_shared_masks: Some(0.5), ..Default::default() };
        let mut s = State::new();
        s.commit((0, 0), grown(0..10, vec![(0, 0), (1, 0), (2, 0)]), &p);
        // Disjoint Gaussians (another side of the same head) but it matched head 1's masks in
        // views 1 and 2 (2 of its 3 other masks): merged.
        s.commit((3, 0), grown(20..30, vec![(3, 0), (1, 0), (2, 0), (0, 3)]), &p);
        assert_eq!((s.heads.len(), s.stats.merged_by_masks), (1, 1));
        assert!(s.labels[20..30].iter().all(|&l| l == 1));
        assert_eq!(s.heads[0].masks, vec![(0, 0), (1, 0), (2, 0), (3, 0), (0, 3)]);
        assert_eq!(s.owner[0][3], 1);
        // One shared mask of three others (33 % < 50 %): a new head.
        s.commit((3, 1), grown(30..35, vec![(3, 1), (1, 0), (1, 1), (2, 1)]), &p);
        assert_eq!(s.heads.len(), 2);
        // Disabled: no merge by masks.
        let off = AssociateParams { merge_shared_masks: None, ..p };
        s.commit((3, 2), grown(35..38, vec![(3, 2), (1, 1), (2, 1)]), &off);
        assert_eq!(s.heads.len(), 3);
    }

    #[test]
    fn criteria_by_name_take_the_sources_defaults() {
        assert_eq!(MatchCriterion::from_name("iou", None), Ok(MatchCriterion::Iou(0.6)));
        assert_eq!(MatchCriterion::from_name("Precision", None), Ok(MatchCriterion::Precision(0.8)));
        assert_eq!(MatchCriterion::from_name("iou", Some(0.5)), Ok(MatchCriterion::Iou(0.5)));
        let e = MatchCriterion::from_name("dice", None).unwrap_err();
        assert!(e.contains("`iou` or `precision`") && e.contains("dice"), "{e}");
        let e = MatchCriterion::from_name("precision", Some(1.2)).unwrap_err();
        assert!(e.starts_with("criterion threshold") && e.contains("1.2"), "{e}");
    }

    #[test]
    fn most_common_prefers_the_smallest_value_on_ties() {
        assert_eq!(most_common(&[]), None);
        assert_eq!(most_common(&[2, 2, 3, 3, 5]), Some((2, 2)));
        assert_eq!(most_common(&[1, 4, 4, 4]), Some((4, 3)));
    }

    #[test]
    fn parameters_out_of_range_are_refused_by_name() {
        for (p, field) in [
            (AssociateParams { criterion: MatchCriterion::Iou(1.5), ..Default::default() }, "criterion"),
            (AssociateParams { background_bias: f32::NAN, ..Default::default() }, "background_bias"),
            (AssociateParams { merge_overlap: -0.1, ..Default::default() }, "merge_overlap"),
            (
                AssociateParams { merge_shared_masks: Some(f64::NAN), ..Default::default() },
                "merge_shared_masks",
            ),
            (AssociateParams { alpha_threshold: 1.0, ..Default::default() }, "alpha_threshold"),
        ] {
            let e = p.validate().unwrap_err();
            assert!(e.starts_with(field), "{e}");
        }
        assert!(AssociateParams::default().validate().is_ok());
    }
}
