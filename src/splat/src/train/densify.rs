//! Adaptive density control: clone, split and prune (the reference's `densify_and_prune`),
//! with an optional hard budget on the number of Gaussians.
//!
//! Per Gaussian `i`, with `g` its mean view-space gradient norm since the last densification
//! ([`DensifyStats::mean_grad`]) and `s` its largest scale:
//! - **clone** when `g >= grad_threshold` and `s <= percent_dense * extent`: an exact copy is
//!   appended;
//! - **split** when `g >= grad_threshold` and `s > percent_dense * extent`: the Gaussian is
//!   replaced by `split_count` children whose centres are sampled from it (`p + R (s ⊙ z)`,
//!   `z ~ N(0, I)`) and whose scales are divided by `split_scale_divisor` (1.6);
//! - **prune** when its opacity is below `min_opacity`, or, once `size_prune` is on (after the
//!   first opacity reset), when its screen radius exceeded `max_screen_size` or `s` exceeds
//!   `max_world_size * extent`.
//!
//! The reference clones and splits first and prunes the result. A clone is identical to its
//! parent and a child shares its parent's opacity, so here a Gaussian that would be pruned is
//! not cloned, and a split whose children would all be pruned is a prune. Without a budget
//! the result is the reference's. New Gaussians (clones, children) get zero optimiser moments.
//!
//! **Budget.** With `budget = Some(n)` the result never has more than `n` Gaussians. If the
//! pruned model alone is over budget (not reached by the trainer, which starts within budget),
//! the lowest-opacity Gaussians are pruned too. Then candidates are taken by decreasing
//! gradient (ties by index) while they fit: a clone costs 1, a split `split_count - 1` (or
//! `split_count` when its parent would have been pruned anyway); a candidate that does not fit
//! is skipped and later, cheaper ones may still be taken.
//!
//! **Order** (as the reference): surviving Gaussians in their old order, then the clones, then
//! the first child of every split, then the second, and so on. Split samples are drawn in that
//! order from the caller's RNG, so the result is deterministic for a seed.

use rand::Rng;
use rand_distr::StandardNormal;

use crate::model::{Gaussians, ModelError};

use super::backend::DensifyStats;
use super::config::DensifyConfig;

/// The densified model and what happened.
#[derive(Clone, Debug, PartialEq)]
pub struct DensifyOutcome {
    pub model: Gaussians,
    /// For each Gaussian of `model`, the old Gaussian whose optimiser state it keeps (`None`
    /// for clones and children): the argument of [`super::Backend::replace`].
    pub sources: Vec<Option<u32>>,
    pub cloned: usize,
    pub split: usize,
    /// Old Gaussians removed other than by splitting.
    pub pruned: usize,
    /// Candidates not densified because the budget was reached.
    pub over_budget: usize,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Action {
    Keep,
    Prune,
    Clone,
    Split,
}

/// One densification and pruning pass over `g` with statistics `stats` (same length).
pub fn densify_and_prune(
    g: &Gaussians,
    stats: &DensifyStats,
    cfg: &DensifyConfig,
    extent: f32,
    size_prune: bool,
    budget: Option<usize>,
    rng: &mut impl Rng,
) -> Result<DensifyOutcome, ModelError> {
    g.validate()?;
    let n = g.len();
    for (buffer, found) in [
        ("stats.grad_accum", stats.grad_accum.len()),
        ("stats.denom", stats.denom.len()),
        ("stats.max_radii", stats.max_radii.len()),
    ] {
        if found != n {
            return Err(ModelError::BufferLength { buffer, expected: n, found, n, per: 1 });
        }
    }
    let dense_limit = cfg.percent_dense * extent;
    let world_limit = cfg.max_world_size * extent;
    let max_scale = |i: usize| g.scale(i).into_iter().fold(f32::NEG_INFINITY, f32::max);
    let grads: Vec<f32> = (0..n).map(|i| stats.mean_grad(i)).collect();
    let opacity: Vec<f32> = (0..n).map(|i| g.opacity(i)).collect();

    // What happens without densification.
    let mut fallback: Vec<Action> = (0..n)
        .map(|i| {
            let low = opacity[i] < cfg.min_opacity;
            let big = size_prune
                && (cfg.max_screen_size.is_some_and(|px| stats.max_radii[i] as f32 > px)
                    || max_scale(i) > world_limit);
            if low || big {
                Action::Prune
            } else {
                Action::Keep
            }
        })
        .collect();
    if let Some(b) = budget {
        let kept = fallback.iter().filter(|a| **a == Action::Keep).count();
        if kept > b {
            let mut by_opacity: Vec<usize> = (0..n).filter(|&i| fallback[i] == Action::Keep).collect();
            by_opacity.sort_by(|&a, &c| opacity[a].total_cmp(&opacity[c]).then(a.cmp(&c)));
            for &i in &by_opacity[..kept - b] {
                fallback[i] = Action::Prune;
            }
        }
    }

    // Candidates: (index, action, cost over the fallback).
    let k = cfg.split_count as usize;
    let mut candidates: Vec<(usize, Action, usize)> = Vec::new();
    let mut actions = fallback.clone();
    for i in 0..n {
        if grads[i] < cfg.grad_threshold {
            continue;
        }
        let s = max_scale(i);
        let keep = fallback[i] == Action::Keep;
        if s <= dense_limit {
            if keep {
                candidates.push((i, Action::Clone, 1));
            }
        } else if s > dense_limit {
            let children_pruned =
                opacity[i] < cfg.min_opacity || (size_prune && s / cfg.split_scale_divisor > world_limit);
            if children_pruned {
                actions[i] = Action::Prune;
            } else {
                candidates.push((i, Action::Split, k - usize::from(keep)));
            }
        }
    }
    let mut over_budget = 0;
    match budget {
        None => candidates.iter().for_each(|&(i, a, _)| actions[i] = a),
        Some(b) => {
            let mut count = actions.iter().filter(|a| **a == Action::Keep).count();
            candidates.sort_by(|x, y| grads[y.0].total_cmp(&grads[x.0]).then(x.0.cmp(&y.0)));
            for &(i, a, cost) in &candidates {
                if count + cost <= b {
                    actions[i] = a;
                    count += cost;
                } else {
                    over_budget += 1;
                }
            }
        }
    }

    // Assemble in the reference's order.
    let survivors: Vec<u32> =
        (0..n).filter(|&i| matches!(actions[i], Action::Keep | Action::Clone)).map(|i| i as u32).collect();
    let clones: Vec<u32> = (0..n).filter(|&i| actions[i] == Action::Clone).map(|i| i as u32).collect();
    let splits: Vec<usize> = (0..n).filter(|&i| actions[i] == Action::Split).collect();
    let pruned = (0..n).filter(|&i| actions[i] == Action::Prune).count();
    let mut model = g.gather(&survivors);
    model.extend_from(&g.gather(&clones));
    model.reserve(k * splits.len());
    let ln_div = cfg.split_scale_divisor.ln();
    for _ in 0..k {
        for &i in &splits {
            let mut child = g.get(i);
            let s = g.scale(i);
            let z: [f32; 3] =
                [rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal)];
            let local = [s[0] * z[0], s[1] * z[1], s[2] * z[2]];
            let r = g.rotation_matrix(i).unwrap_or([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
            for a in 0..3 {
                child.position[a] += r[a][0] * local[0] + r[a][1] * local[1] + r[a][2] * local[2];
                child.log_scale[a] -= ln_div;
            }
            model.push(&child);
        }
    }
    let mut sources: Vec<Option<u32>> = survivors.iter().map(|&i| Some(i)).collect();
    sources.resize(model.len(), None);
    debug_assert!(budget.is_none_or(|b| model.len() <= b));
    Ok(DensifyOutcome { model, sources, cloned: clones.len(), split: splits.len(), pruned, over_budget })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{inverse_sigmoid, Gaussian};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const EXTENT: f32 = 1.0;

    /// A Gaussian at `x` with isotropic scale `s`, opacity `op`, a recognisable SH value.
    fn gauss(x: f32, s: f32, op: f32) -> Gaussian {
        let mut g = Gaussian {
            position: [x, 0.0, 0.0],
            log_scale: [s.ln(); 3],
            opacity_logit: inverse_sigmoid(op),
            ..Gaussian::default()
        };
        g.sh[0] = x;
        g
    }

    fn model(gs: &[Gaussian]) -> Gaussians {
        let mut m = Gaussians::default();
        gs.iter().for_each(|g| m.push(g));
        m
    }

    /// Statistics with mean gradient `grads[i]` over one view and radius `radii[i]`.
    fn stats(grads: &[f32], radii: &[u32]) -> DensifyStats {
        DensifyStats { grad_accum: grads.to_vec(), denom: vec![1; grads.len()], max_radii: radii.to_vec() }
    }

    fn run(m: &Gaussians, st: &DensifyStats, size_prune: bool, budget: Option<usize>) -> DensifyOutcome {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        densify_and_prune(m, st, &DensifyConfig::default(), EXTENT, size_prune, budget, &mut rng).unwrap()
    }

    #[test]
    fn small_high_gradient_gaussians_are_cloned_exactly() {
        // 0: small, high grad -> clone; 1: small, low grad -> keep; 2: at the threshold -> clone.
        let m = model(&[gauss(0.0, 0.005, 0.5), gauss(1.0, 0.005, 0.5), gauss(2.0, 0.009, 0.5)]);
        let out = run(&m, &stats(&[1e-3, 1e-4, 2e-4], &[5, 5, 5]), false, None);
        assert_eq!((out.cloned, out.split, out.pruned), (2, 0, 0));
        assert_eq!(out.model.len(), 5);
        assert_eq!(out.model.get(3), m.get(0));
        assert_eq!(out.model.get(4), m.get(2));
        assert_eq!(out.sources, [Some(0), Some(1), Some(2), None, None]);
    }

    #[test]
    fn large_high_gradient_gaussians_are_split_into_two_smaller_samples() {
        let mut big = gauss(0.0, 0.05, 0.7);
        big.log_scale = [0.05f32.ln(), 0.02f32.ln(), 0.01f32.ln()];
        big.rotation = [0.9, 0.1, -0.3, 0.2];
        let m = model(&[gauss(5.0, 0.005, 0.5), big]);
        let out = run(&m, &stats(&[0.0, 1e-3], &[3, 3]), false, None);
        assert_eq!((out.cloned, out.split, out.pruned), (0, 1, 0));
        assert_eq!(out.model.len(), 3);
        assert_eq!(out.sources, [Some(0), None, None]);
        assert_eq!(out.model.get(0), m.get(0));
        let parent = m.get(1);
        let r = m.rotation_matrix(1).unwrap();
        for c in 1..3 {
            let ch = out.model.get(c);
            for a in 0..3 {
                assert!((ch.log_scale[a] - (parent.log_scale[a] - 1.6f32.ln())).abs() < 1e-6);
            }
            assert_eq!(
                (ch.rotation, ch.opacity_logit, ch.sh),
                (parent.rotation, parent.opacity_logit, parent.sh)
            );
            // The offset, rotated into the Gaussian's frame, is within 5 sigma on each axis.
            let d: Vec<f32> = (0..3).map(|a| ch.position[a] - parent.position[a]).collect();
            let s = m.scale(1);
            for b in 0..3 {
                let local = r[0][b] * d[0] + r[1][b] * d[1] + r[2][b] * d[2];
                assert!(local.abs() <= 5.0 * s[b], "axis {b}: {local} vs sigma {}", s[b]);
            }
        }
        assert_ne!(out.model.get(1).position, out.model.get(2).position);
    }

    #[test]
    fn split_samples_follow_the_parent_distribution() {
        // 2000 splits (4000 samples) of one anisotropic Gaussian: sample means within 4 standard errors of the
        // centre, sample standard deviations within 5 % of the scales.
        let mut big = gauss(1.0, 0.05, 0.7);
        big.log_scale = [0.08f32.ln(), 0.04f32.ln(), 0.02f32.ln()];
        let n = 2000;
        let m = model(&vec![big; n]);
        let out = run(&m, &stats(&vec![1e-3; n], &vec![1; n]), false, None);
        assert_eq!(out.model.len(), 2 * n);
        for a in 0..3 {
            let v: Vec<f64> =
                (0..2 * n).map(|j| (out.model.positions[3 * j + a] - big.position[a]) as f64).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
            let sigma = (big.log_scale[a] as f64).exp();
            assert!(mean.abs() < 4.0 * sigma / (v.len() as f64).sqrt(), "axis {a}: mean {mean}");
            assert!((sd / sigma - 1.0).abs() < 0.05, "axis {a}: sd {sd} vs {sigma}");
        }
    }

    #[test]
    fn low_opacity_is_pruned_and_never_densified() {
        let m = model(&[gauss(0.0, 0.005, 0.004), gauss(1.0, 0.05, 0.004), gauss(2.0, 0.005, 0.006)]);
        let out = run(&m, &stats(&[1e-3, 1e-3, 0.0], &[1, 1, 1]), false, None);
        assert_eq!((out.cloned, out.split, out.pruned), (0, 0, 2));
        assert_eq!(out.model.len(), 1);
        assert_eq!(out.model.get(0), m.get(2));
        assert_eq!(out.sources, [Some(2)]);
    }

    #[test]
    fn size_pruning_only_after_the_first_reset() {
        // 0: 25 px on screen; 1: world scale 0.2 > 0.1 extent; 2: ordinary.
        let m = model(&[gauss(0.0, 0.005, 0.5), gauss(1.0, 0.2, 0.5), gauss(2.0, 0.005, 0.5)]);
        let st = stats(&[0.0; 3], &[25, 5, 20]);
        assert_eq!(run(&m, &st, false, None).model.len(), 3);
        let out = run(&m, &st, true, None);
        assert_eq!(out.pruned, 2);
        assert_eq!(out.sources, [Some(2)]);
        // A world-big Gaussian with a high gradient is split when its children are small enough
        // (0.15 / 1.6 < 0.1), pruned when they are not (0.3 / 1.6 > 0.1).
        let m = model(&[gauss(0.0, 0.15, 0.5), gauss(1.0, 0.3, 0.5)]);
        let out = run(&m, &stats(&[1e-3, 1e-3], &[1, 1]), true, None);
        assert_eq!((out.split, out.pruned, out.model.len()), (1, 1, 2));
    }

    #[test]
    fn unseen_gaussians_have_zero_gradient() {
        let m = model(&[gauss(0.0, 0.005, 0.5)]);
        let st = DensifyStats { grad_accum: vec![1.0], denom: vec![0], max_radii: vec![0] };
        let out = run(&m, &st, false, None);
        assert_eq!((out.cloned, out.split, out.model.len()), (0, 0, 1));
    }

    #[test]
    fn budget_is_never_exceeded_and_keeps_the_highest_gradients() {
        // 10 small (clone, cost 1) and 10 large (split, cost 1) candidates with distinct
        // gradients, one low-opacity Gaussian pruned; budget 25 from 21 -> 20 after the prune.
        let mut gs = Vec::new();
        let mut grads = Vec::new();
        for i in 0..20 {
            gs.push(gauss(i as f32, if i % 2 == 0 { 0.005 } else { 0.05 }, 0.5));
            grads.push(1e-3 * (1.0 + i as f32));
        }
        gs.push(gauss(99.0, 0.005, 0.001));
        grads.push(0.0);
        let m = model(&gs);
        let st = stats(&grads, &[1; 21]);
        let unbounded = run(&m, &st, false, None);
        assert_eq!(unbounded.model.len(), 20 + 10 + 10);
        assert_eq!(run(&m, &st, false, Some(1000)), unbounded);
        for b in [20, 21, 25, 33, 39] {
            let out = run(&m, &st, false, Some(b));
            assert_eq!(out.model.len(), b, "budget {b}");
            let taken = out.cloned + out.split;
            assert_eq!(taken, b - 20);
            assert_eq!(out.over_budget, 20 - taken);
            // The densified ones are the highest-gradient candidates: 19, 18, ...
            let cloned: Vec<usize> = (0..20).filter(|i| i % 2 == 0 && *i >= 20 - taken).collect();
            assert_eq!(out.cloned, cloned.len());
            let first_clone = 20 - out.split;
            for (j, &i) in cloned.iter().enumerate() {
                assert_eq!(out.model.get(first_clone + j), m.get(i));
            }
        }
        // Over budget before densifying: the lowest opacities go first.
        let m = model(&[gauss(0.0, 0.005, 0.3), gauss(1.0, 0.005, 0.2), gauss(2.0, 0.005, 0.9)]);
        let out = run(&m, &stats(&[0.0; 3], &[1; 3]), false, Some(2));
        assert_eq!(out.sources, [Some(0), Some(2)]);
    }

    #[test]
    fn split_costs_two_when_the_parent_would_be_pruned() {
        // World-big parent (pruned as it is) whose children fit: budget 1 cannot take the split.
        let m = model(&[gauss(0.0, 0.15, 0.5)]);
        let out = run(&m, &stats(&[1e-3], &[1]), true, Some(1));
        assert_eq!((out.split, out.pruned, out.over_budget, out.model.len()), (0, 1, 1, 0));
        let out = run(&m, &stats(&[1e-3], &[1]), true, Some(2));
        assert_eq!((out.split, out.model.len()), (1, 2));
    }

    #[test]
    fn mismatched_statistics_are_an_error() {
        let m = model(&[gauss(0.0, 0.005, 0.5)]);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let e = densify_and_prune(
            &m,
            &DensifyStats::zeros(2),
            &DensifyConfig::default(),
            1.0,
            false,
            None,
            &mut rng,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("stats.grad_accum"), "{e}");
    }
}
