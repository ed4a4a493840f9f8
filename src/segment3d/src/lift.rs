//! Lifting 2D masks to Gaussians in closed form (FlashSplat, paper §3.3).
//!
//! With the label of every Gaussian as the rendered feature (`x_k = W_k` in eq. 1), the
//! mask-rendering error is linear in the labels, and the optimum of the binary problem is a
//! per-Gaussian vote: Gaussian `i` is foreground iff its blending weight over foreground pixels,
//! `A_fg[i] = Σ_{views} Σ_{p in mask} α_i T_i(p)`, beats its weight over background pixels
//! `A_bg[i]`. The optional **background bias** `γ` (FlashSplat's noise robustness term) first
//! normalises `(A_bg, A_fg)` to unit length and adds `γ` to the background entry:
//! foreground iff `A_fg / n > A_bg / n + γ`, `n = |(A_bg, A_fg)|` (ties go to background, as
//! `argmax` does). `γ = 0` is the reference's setting and reduces to `A_fg > A_bg`.
//!
//! Multi-instance ([`lift_instances`]): with labels `0` (background) and instance ids, Gaussian
//! `i` takes the label `k` with the largest `A_k[i]` when `A_k` wins the binary vote against the
//! sum over all other labels (`A_k` vs `Σ_{l≠k} A_l`, with the same bias); otherwise, or when
//! `k = 0`, it stays 0. A Gaussian no labelled pixel sees stays 0.
//!
//! The binary problem of association ([`ViewContribs`], [`lift_mask_set`]) uses per-mask weight
//! vectors computed once per view by kernel S1: `A_fg = Σ_masks F_m`,
//! `A_bg = Σ_views W_v - Σ_masks F_m` with `W_v` the view's total weight per Gaussian, so
//! re-solving for a new set of matched masks costs sparse sums only, never a render.

use super::kernels::LabelContribs;

/// FlashSplat's binary decision with background bias `bias` (module docs).
pub fn is_foreground(fg: f32, bg: f32, bias: f32) -> bool {
    let (fg, bg) = (fg.max(0.0), bg.max(0.0));
    let n = (fg * fg + bg * bg).sqrt().max(1e-12);
    fg / n > bg / n + bias
}

/// A sparse vector: ascending ids and their values.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sparse {
    pub ids: Vec<u32>,
    pub values: Vec<f32>,
}

impl Sparse {
    /// Value at `id` (0 when absent).
    pub fn get(&self, id: u32) -> f32 {
        self.ids.binary_search(&id).map_or(0.0, |k| self.values[k])
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    fn from_slices(ids: &[u32], values: &[f32]) -> Self {
        Self { ids: ids.to_vec(), values: values.to_vec() }
    }

    /// Sums `(id, value)` pairs: stable sort by id, runs summed in the given order.
    fn from_pairs(mut p: Vec<(u32, f32)>) -> Self {
        p.sort_by_key(|&(i, _)| i);
        let mut out = Sparse::default();
        for (i, v) in p {
            if out.ids.last() == Some(&i) {
                if let Some(last) = out.values.last_mut() {
                    *last += v;
                }
            } else {
                out.ids.push(i);
                out.values.push(v);
            }
        }
        out
    }
}

/// The weights one view contributes to association's binary problems: the total per Gaussian
/// over the whole image and, per mask, the sum over the mask's pixels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ViewContribs {
    /// `W_v`: summed `α T` of each Gaussian over every pixel of the view.
    pub total: Sparse,
    /// `F_m` of the view's masks, in their order.
    pub masks: Vec<Sparse>,
}

impl ViewContribs {
    /// From the S1 outputs of a view's label layers (see [`super::masks::label_layers`]: mask
    /// `k` is label `k + 1`, layer 0 labels all other pixels 0).
    pub fn from_layers(layers: &[LabelContribs], n_masks: usize) -> Self {
        let mut masks = vec![Sparse::default(); n_masks];
        for c in layers {
            for (k, &l) in c.labels.iter().enumerate() {
                if l == 0 || l as usize > n_masks {
                    continue;
                }
                let r = c.offsets[k]..c.offsets[k + 1];
                masks[l as usize - 1] = Sparse::from_slices(&c.ids[r.clone()], &c.weights[r]);
            }
        }
        let total = match layers.first() {
            Some(c) => Sparse::from_pairs(c.ids.iter().copied().zip(c.weights.iter().copied()).collect()),
            None => Sparse::default(),
        };
        Self { total, masks }
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        8 * (self.total.len() + self.masks.iter().map(Sparse::len).sum::<usize>())
    }
}

/// Solves the binary problem for a set of masks `(view, mask)` (indices into `views` and the
/// view's masks): the ascending ids of the foreground Gaussians. When `seed_filter` is given,
/// the **first** mask's foreground weight of every Gaussian `i` with `seed_filter[i]` is
/// dropped (the seed-view height filter; its background weight stays). Views are counted once
/// however many of the set's masks they hold.
pub fn lift_mask_set(
    views: &[&ViewContribs],
    set: &[(usize, usize)],
    seed_filter: Option<&[bool]>,
    bias: f32,
) -> Vec<u32> {
    // (id, filtered foreground, unfiltered foreground), summed in set order.
    let mut trip: Vec<(u32, f32, f32)> = Vec::new();
    for (n, &(v, k)) in set.iter().enumerate() {
        let m = &views[v].masks[k];
        let filter = if n == 0 { seed_filter } else { None };
        for (&i, &w) in m.ids.iter().zip(&m.values) {
            let fg = match filter {
                Some(f) if f[i as usize] => 0.0,
                _ => w,
            };
            trip.push((i, fg, w));
        }
    }
    trip.sort_by_key(|&(i, _, _)| i);
    let mut distinct_views: Vec<usize> = Vec::new();
    for &(v, _) in set {
        if !distinct_views.contains(&v) {
            distinct_views.push(v);
        }
    }
    let mut out = Vec::new();
    let mut k = 0;
    while k < trip.len() {
        let i = trip[k].0;
        let (mut fg, mut full) = (0.0f32, 0.0f32);
        while k < trip.len() && trip[k].0 == i {
            fg += trip[k].1;
            full += trip[k].2;
            k += 1;
        }
        if fg <= 0.0 {
            continue;
        }
        let total: f32 = distinct_views.iter().map(|&v| views[v].total.get(i)).sum();
        if is_foreground(fg, (total - full).max(0.0), bias) {
            out.push(i);
        }
    }
    out
}

/// Multi-instance lifting (module docs): the label of each of `n` Gaussians from the S1 sums of
/// any number of views whose label images share instance ids (0 = background).
pub fn lift_instances(views: &[LabelContribs], n: usize, bias: f32) -> Vec<u32> {
    let mut trip: Vec<(u32, u32, f32)> = Vec::new();
    for c in views {
        for (k, &l) in c.labels.iter().enumerate() {
            for j in c.offsets[k]..c.offsets[k + 1] {
                trip.push((c.ids[j], l, c.weights[j]));
            }
        }
    }
    trip.sort_by_key(|&(i, l, _)| (i, l));
    let mut out = vec![0u32; n];
    let mut k = 0;
    while k < trip.len() {
        let i = trip[k].0;
        let mut total = 0.0f32;
        let (mut best, mut best_w) = (0u32, f32::NEG_INFINITY);
        while k < trip.len() && trip[k].0 == i {
            let l = trip[k].1;
            let mut s = 0.0f32;
            while k < trip.len() && trip[k].0 == i && trip[k].1 == l {
                s += trip[k].2;
                k += 1;
            }
            total += s;
            if s > best_w {
                best = l;
                best_w = s;
            }
        }
        if best != 0 && (i as usize) < n && is_foreground(best_w, total - best_w, bias) {
            out[i as usize] = best;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contribs(t: Vec<(u32, u32, f32)>) -> LabelContribs {
        LabelContribs::from_triplets(t)
    }

    #[test]
    fn binary_rule_and_background_bias() {
        // (fg, bg, bias, expected)
        for (fg, bg, bias, want) in [
            (2.0, 1.0, 0.0, true),
            (1.0, 1.0, 0.0, false), // a tie goes to background
            (1.0, 2.0, 0.0, false),
            (0.0, 0.0, 0.0, false),
            (3.0, 0.0, 0.5, true),  // normalised (0, 1): 1 > 0.5
            (2.0, 1.0, 0.5, false), // normalised (0.447, 0.894): 0.894 < 0.947
            (2.0, 1.0, 0.4, true),  // 0.894 > 0.847
            (1.0, 1.2, -0.2, true), // a negative bias favours foreground
        ] {
            assert_eq!(is_foreground(fg, bg, bias), want, "fg {fg} bg {bg} bias {bias}");
        }
    }

    #[test]
    fn instances_need_a_majority_over_all_other_labels() {
        // Gaussian 0: label 5 wins 3 vs 1. Gaussian 1: 5 has 2, 6 has 1.5, bg 1 -> 2 < 2.5, stays 0.
        // Gaussian 2: background wins. Gaussian 3: seen by nothing.
        let a = contribs(vec![(5, 0, 2.0), (0, 0, 1.0), (5, 1, 2.0), (6, 1, 1.5), (0, 2, 3.0), (5, 2, 1.0)]);
        let b = contribs(vec![(5, 0, 1.0), (0, 1, 1.0)]);
        assert_eq!(lift_instances(&[a.clone(), b.clone()], 4, 0.0), vec![5, 0, 0, 0]);
        // A negative bias lets Gaussian 1's plurality through.
        assert_eq!(lift_instances(&[a, b], 4, -0.3), vec![5, 5, 0, 0]);
    }

    #[test]
    fn mask_sets_count_each_view_once_and_filter_only_the_seed() {
        // View 0: total 1.0 for Gaussians 0..3; mask 0 holds 0.8 of G0, 0.4 of G1, 0.75 of G2.
        // View 1: total 1.0; mask 0 holds 0.9 of G1 and 0.6 of G2.
        let v0 = ViewContribs {
            total: Sparse { ids: vec![0, 1, 2], values: vec![1.0; 3] },
            masks: vec![Sparse { ids: vec![0, 1, 2], values: vec![0.8, 0.4, 0.75] }],
        };
        let v1 = ViewContribs {
            total: Sparse { ids: vec![0, 1, 2], values: vec![1.0; 3] },
            masks: vec![Sparse { ids: vec![1, 2], values: vec![0.9, 0.6] }],
        };
        let views = [&v0, &v1];
        assert_eq!(lift_mask_set(&views, &[(0, 0)], None, 0.0), vec![0, 2]);
        // G0: 0.8 vs 1.2 (two views' totals), G1: 1.3 vs 0.7, G2: 1.35 vs 0.65.
        assert_eq!(lift_mask_set(&views, &[(0, 0), (1, 0)], None, 0.0), vec![1, 2]);
        // Filtering G2 in the seed drops its seed foreground: 0.6 vs 0.65.
        let filter = [false, false, true];
        assert_eq!(lift_mask_set(&views, &[(0, 0), (1, 0)], Some(&filter), 0.0), vec![1]);
        // The filter applies to the first mask only: 0.75 vs 0.65.
        assert_eq!(lift_mask_set(&views, &[(1, 0), (0, 0)], Some(&filter), 0.0), vec![1, 2]);
    }

    #[test]
    fn view_contribs_split_layers_into_masks_and_a_total() {
        let layer0 = contribs(vec![(0, 0, 0.5), (1, 0, 0.25), (2, 1, 0.5), (0, 1, 0.1)]);
        let layer1 = contribs(vec![(3, 0, 0.125)]);
        let v = ViewContribs::from_layers(&[layer0, layer1], 3);
        assert_eq!(v.total, Sparse { ids: vec![0, 1], values: vec![0.75, 0.6] });
        assert_eq!(v.masks[0], Sparse { ids: vec![0], values: vec![0.25] });
        assert_eq!(v.masks[1], Sparse { ids: vec![1], values: vec![0.5] });
        assert_eq!(v.masks[2], Sparse { ids: vec![0], values: vec![0.125] });
    }
}
