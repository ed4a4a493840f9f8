//! Gradient-boosted decision trees for binary classification (logistic loss), in the JSON layout
//! that `scripts/fit_classical.py` writes from scikit-learn's `HistGradientBoostingClassifier`:
//! per tree, parallel arrays `feature` (-1 for a leaf), `threshold`, `left`, `right`, `value`,
//! `missing_left`. A sample goes left when its feature is `<= threshold` (NaN goes where
//! `missing_left` says); the probability is the logistic function of `baseline` plus the leaf
//! values of all trees — exactly scikit-learn's `predict_proba`. Thresholds are stored as the
//! largest `f32` not above scikit-learn's `f64` threshold, so the comparison on `f32` features
//! decides exactly as scikit-learn does on the same values.

use serde::{Deserialize, Serialize};

/// One tree as stored in the model file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TreeFile {
    pub feature: Vec<i32>,
    pub threshold: Vec<f32>,
    pub left: Vec<u32>,
    pub right: Vec<u32>,
    pub value: Vec<f64>,
    pub missing_left: Vec<bool>,
}

/// A forest as stored in the model file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForestFile {
    pub n_features: usize,
    pub baseline: f64,
    pub trees: Vec<TreeFile>,
}

#[derive(Clone, Copy, Debug)]
struct Node {
    threshold: f32,
    /// Feature index; `u32::MAX` for a leaf.
    feature: u32,
    /// Absolute indices into [`Forest::nodes`]; the high bit of `left` is `missing_left`.
    left: u32,
    right: u32,
}

const MISSING_LEFT: u32 = 1 << 31;

/// A validated forest, ready for inference.
#[derive(Clone, Debug)]
pub struct Forest {
    n_features: usize,
    baseline: f64,
    nodes: Vec<Node>,
    /// Leaf value per node (0 for split nodes).
    values: Vec<f64>,
    roots: Vec<u32>,
    /// `rest[t]`: the most trees `t..` can add (sum of their largest positive leaves).
    rest: Vec<f64>,
    /// Depth of each tree (edges from the root to its deepest leaf).
    depth: Vec<u32>,
    /// The nodes again for [`Forest::raw_block`]: a leaf's children are itself, so a lane that
    /// reached its leaf stays there while the others descend.
    lockstep: Vec<Node>,
}

/// Samples evaluated together by [`Forest::raw_block`].
pub const BLOCK: usize = 8;

impl Forest {
    /// Checks the file's structure: equal array lengths, features below `n_features`, children
    /// after their parent (so every path ends at a leaf). `Err` says what was found.
    pub fn from_file(f: &ForestFile) -> Result<Forest, String> {
        let mut nodes = Vec::new();
        let mut values = Vec::new();
        let mut roots = Vec::with_capacity(f.trees.len());
        if !f.baseline.is_finite() {
            return Err(format!("baseline must be finite, found {}", f.baseline));
        }
        for (t, tree) in f.trees.iter().enumerate() {
            let n = tree.feature.len();
            let lens = [
                tree.threshold.len(),
                tree.left.len(),
                tree.right.len(),
                tree.value.len(),
                tree.missing_left.len(),
            ];
            if n == 0 || lens.iter().any(|&l| l != n) {
                return Err(format!("tree {t}: arrays of {n} nodes expected, found lengths {lens:?}"));
            }
            let base = nodes.len() as u32;
            roots.push(base);
            for i in 0..n {
                let leaf = tree.feature[i] < 0;
                if leaf {
                    if !tree.value[i].is_finite() {
                        return Err(format!("tree {t} node {i}: leaf value {} is not finite", tree.value[i]));
                    }
                } else {
                    let (fe, l, r) =
                        (tree.feature[i] as usize, tree.left[i] as usize, tree.right[i] as usize);
                    if fe >= f.n_features {
                        return Err(format!("tree {t} node {i}: feature {fe} of {} expected", f.n_features));
                    }
                    if l <= i || r <= i || l >= n || r >= n {
                        return Err(format!(
                            "tree {t} node {i}: children {l}, {r} must lie in {}..{n}",
                            i + 1
                        ));
                    }
                    if tree.threshold[i].is_nan() {
                        return Err(format!("tree {t} node {i}: threshold is NaN"));
                    }
                }
                if base as usize + n >= MISSING_LEFT as usize {
                    return Err(format!("more than {MISSING_LEFT} nodes"));
                }
                let missing = if tree.missing_left[i] { MISSING_LEFT } else { 0 };
                nodes.push(Node {
                    feature: if leaf { u32::MAX } else { tree.feature[i] as u32 },
                    threshold: tree.threshold[i],
                    left: (base + tree.left[i]) | missing,
                    right: base + tree.right[i],
                });
                values.push(if leaf { tree.value[i] } else { 0.0 });
            }
        }
        let mut rest = vec![0.0; f.trees.len() + 1];
        for (t, tree) in f.trees.iter().enumerate().rev() {
            let best = tree
                .feature
                .iter()
                .zip(&tree.value)
                .filter(|(fe, _)| **fe < 0)
                .map(|(_, v)| *v)
                .fold(0.0, f64::max);
            rest[t] = rest[t + 1] + best;
        }
        let mut depth = Vec::with_capacity(roots.len());
        for tree in &f.trees {
            let mut d = vec![0u32; tree.feature.len()];
            for i in 0..tree.feature.len() {
                if tree.feature[i] >= 0 {
                    d[tree.left[i] as usize] = d[i] + 1;
                    d[tree.right[i] as usize] = d[i] + 1;
                }
            }
            depth.push(d.into_iter().max().unwrap_or(0));
        }
        let lockstep = nodes
            .iter()
            .enumerate()
            .map(|(i, n)| {
                if n.feature == u32::MAX {
                    Node { threshold: f32::INFINITY, feature: 0, left: i as u32, right: i as u32 }
                } else {
                    Node { left: n.left & !MISSING_LEFT, ..*n }
                }
            })
            .collect();
        Ok(Forest {
            n_features: f.n_features,
            baseline: f.baseline,
            nodes,
            values,
            roots,
            rest,
            depth,
            lockstep,
        })
    }

    pub fn n_features(&self) -> usize {
        self.n_features
    }

    pub fn n_trees(&self) -> usize {
        self.roots.len()
    }

    /// Sum of `baseline` and the leaves reached by `x` (one value per feature).
    pub fn raw(&self, x: &[f32]) -> f64 {
        self.raw_or_below(x, f64::NEG_INFINITY)
    }

    /// [`Forest::raw`], or — as soon as the trees left cannot lift the sum to `floor` — a value
    /// below `floor` (the sum so far plus the most the rest could add). Exact for every
    /// decision of the form `raw >= floor`.
    pub fn raw_or_below(&self, x: &[f32], floor: f64) -> f64 {
        let mut sum = self.baseline;
        for (t, &root) in self.roots.iter().enumerate() {
            let bound = sum + self.rest[t];
            if bound < floor {
                return bound;
            }
            let mut i = root as usize;
            loop {
                let n = self.nodes[i];
                if n.feature == u32::MAX {
                    break;
                }
                let v = x[n.feature as usize];
                let go_left = if v.is_nan() { n.left & MISSING_LEFT != 0 } else { v <= n.threshold };
                i = if go_left { (n.left & !MISSING_LEFT) as usize } else { n.right as usize };
            }
            sum += self.values[i];
        }
        sum
    }

    /// [`Forest::raw_or_below`] of [`BLOCK`] samples at once (`xs`: `BLOCK` rows of
    /// `n_features`, row-major, no NaN), descending each tree in lockstep so the lanes' loads
    /// overlap. A lane stops adding once its bound is below `floor`; the block stops when every
    /// lane has. Same values as [`Forest::raw_or_below`] for finite features.
    pub fn raw_block(&self, xs: &[f32], floor: f64) -> [f64; BLOCK] {
        let nf = self.n_features;
        debug_assert_eq!(xs.len(), BLOCK * nf);
        let mut sum = [self.baseline; BLOCK];
        let mut done = [false; BLOCK];
        for (t, &root) in self.roots.iter().enumerate() {
            let mut all = true;
            for l in 0..BLOCK {
                if !done[l] {
                    let bound = sum[l] + self.rest[t];
                    if bound < floor {
                        sum[l] = bound;
                        done[l] = true;
                    } else {
                        all = false;
                    }
                }
            }
            if all {
                break;
            }
            let mut at = [root; BLOCK];
            for _ in 0..self.depth[t] {
                for l in 0..BLOCK {
                    let n = self.lockstep[at[l] as usize];
                    at[l] = if xs[l * nf + n.feature as usize] <= n.threshold { n.left } else { n.right };
                }
            }
            for l in 0..BLOCK {
                if !done[l] {
                    sum[l] += self.values[at[l] as usize];
                }
            }
        }
        sum
    }

    /// Probability of the positive class.
    pub fn prob(&self, x: &[f32]) -> f32 {
        sigmoid(self.raw(x))
    }
}

/// The logistic function.
pub fn sigmoid(z: f64) -> f32 {
    (1.0 / (1.0 + (-z).exp())) as f32
}

/// The raw score whose probability is `p` (the inverse of [`sigmoid`]).
pub fn logit(p: f32) -> f64 {
    let p = f64::from(p);
    (p / (1.0 - p)).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Stump on feature 1 at 0.5 (left -1, right +2) and a leaf-only tree (+0.5), baseline 0.25.
    fn file() -> ForestFile {
        ForestFile {
            n_features: 2,
            baseline: 0.25,
            trees: vec![
                TreeFile {
                    feature: vec![1, -1, -1],
                    threshold: vec![0.5, 0.0, 0.0],
                    left: vec![1, 0, 0],
                    right: vec![2, 0, 0],
                    value: vec![0.0, -1.0, 2.0],
                    missing_left: vec![false, false, false],
                },
                TreeFile {
                    feature: vec![-1],
                    threshold: vec![0.0],
                    left: vec![0],
                    right: vec![0],
                    value: vec![0.5],
                    missing_left: vec![false],
                },
            ],
        }
    }

    #[test]
    fn hand_computed_stump() {
        let f = Forest::from_file(&file()).unwrap();
        assert_eq!((f.n_trees(), f.n_features()), (2, 2));
        let x = [9.0f32, 0.5];
        // 0.5 <= 0.5 goes left: 0.25 - 1 + 0.5.
        assert!((f.raw(&x) + 0.25).abs() < 1e-12);
        let y = [0.0f32, 0.6];
        assert!((f.raw(&y) - 2.75).abs() < 1e-12);
        assert!((f.prob(&y) - 1.0 / (1.0 + (-2.75f32).exp())).abs() < 1e-6);
        // NaN follows missing_left (false: right).
        assert!((f.raw(&[0.0, f32::NAN]) - 2.75).abs() < 1e-12);
        assert!((f64::from(sigmoid(logit(0.7))) - 0.7).abs() < 1e-6);
    }

    #[test]
    fn early_exit_is_exact_for_decisions_at_the_floor() {
        // The most the trees can add is 2 + 0.5: below a floor of 3 - 0.25 the first tree is
        // not even evaluated.
        let f = Forest::from_file(&file()).unwrap();
        let x = [0.0f32, 0.6];
        assert!(f.raw_or_below(&x, 2.8) < 2.8);
        assert_eq!(f.raw_or_below(&x, 2.7), f.raw(&x));
        // A sample going left (raw -0.25) stops after the first tree for floor 1: -0.75 + 0.5.
        let l = [0.0f32, 0.1];
        let r = f.raw_or_below(&l, 1.0);
        assert!(r < 1.0 && (r + 0.25).abs() < 1e-12);
    }

    #[test]
    fn block_evaluation_matches_one_by_one() {
        let f = Forest::from_file(&file()).unwrap();
        let xs: Vec<f32> = (0..BLOCK * 2).map(|i| (i as f32 * 0.37).fract()).collect();
        for floor in [f64::NEG_INFINITY, 1.0, 2.7, 2.8] {
            let b = f.raw_block(&xs, floor);
            for l in 0..BLOCK {
                assert_eq!(b[l], f.raw_or_below(&xs[l * 2..l * 2 + 2], floor), "lane {l} floor {floor}");
            }
        }
    }

    #[test]
    fn malformed_forests_are_errors_naming_what_was_found() {
        let mut bad = file();
        bad.trees[0].feature[0] = 5;
        assert!(Forest::from_file(&bad).unwrap_err().contains("feature 5 of 2 expected"));
        let mut bad = file();
        bad.trees[0].left[0] = 0;
        assert!(Forest::from_file(&bad).unwrap_err().contains("children 0, 2"));
        let mut bad = file();
        bad.trees[1].value.push(1.0);
        assert!(Forest::from_file(&bad).unwrap_err().contains("tree 1: arrays of 1 nodes expected"));
        let mut bad = file();
        bad.trees[0].value[2] = f64::INFINITY;
        assert!(Forest::from_file(&bad).unwrap_err().contains("not finite"));
    }
}
