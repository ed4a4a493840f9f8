//! Adam over the parameter groups of a [`Gaussians`] model (PyTorch's update rule, as the
//! reference trainer uses it), per-group learning rates, and the reference's exponential
//! position learning-rate schedule.
//!
//! One [`AdamState`] (first and second moments, step count) per group, in the group's buffer
//! layout (see [`super::model`]); the SH buffer is one state with two learning rates, `sh_dc`
//! for `k = 0` and `sh_rest` for `k >= 1` (the reference's `f_dc` and `f_rest` groups). The
//! update is element-wise, so the rayon loop is deterministic.

use rayon::prelude::*;

use super::model::{GaussianGrads, Gaussians, ModelError, SH_STRIDE};

/// Adam hyper-parameters (reference: 0.9, 0.999, 1e-15).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-15 }
    }
}

/// Learning rate of each group. `position` is overwritten every step from the
/// [`PositionLrSchedule`] by the trainer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LearningRates {
    pub position: f32,
    pub sh_dc: f32,
    pub sh_rest: f32,
    pub opacity: f32,
    pub scaling: f32,
    pub rotation: f32,
}

impl Default for LearningRates {
    /// The reference's values (reference-notes.md): position 1.6e-4 (before scaling by the
    /// scene extent), SH DC 2.5e-3, SH rest 2.5e-3 / 20, opacity 0.05, scaling 5e-3,
    /// rotation 1e-3.
    fn default() -> Self {
        Self {
            position: 1.6e-4,
            sh_dc: 2.5e-3,
            sh_rest: 2.5e-3 / 20.0,
            opacity: 0.05,
            scaling: 5e-3,
            rotation: 1e-3,
        }
    }
}

/// Moments and step count of one parameter buffer.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AdamState {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    /// Updates applied so far.
    pub step: u64,
}

impl AdamState {
    pub fn new(len: usize) -> Self {
        Self { m: vec![0.0; len], v: vec![0.0; len], step: 0 }
    }

    /// One Adam update of `params` with `grads`; `lr(i)` is the learning rate of element `i`.
    /// Lengths must match (checked by the callers in this module).
    pub fn update(
        &mut self,
        params: &mut [f32],
        grads: &[f32],
        cfg: &AdamConfig,
        lr: impl Fn(usize) -> f32 + Sync,
    ) {
        debug_assert!(params.len() == grads.len() && grads.len() == self.m.len());
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - cfg.beta1.powi(t);
        let bc2_sqrt = (1.0 - cfg.beta2.powi(t)).sqrt();
        let (b1, b2, eps) = (cfg.beta1, cfg.beta2, cfg.eps);
        params
            .par_iter_mut()
            .zip(grads)
            .zip(self.m.par_iter_mut().zip(self.v.par_iter_mut()))
            .enumerate()
            .for_each(|(i, ((p, &g), (m, v)))| {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                let denom = v.sqrt() / bc2_sqrt + eps;
                *p -= lr(i) / bc1 * *m / denom;
            });
    }

    /// New state for a re-indexed buffer of `per` floats per item: item `j` takes the moments of
    /// old item `sources[j]`, or zeros for `None` (a new Gaussian). The step count is kept.
    pub fn gather(&self, sources: &[Option<u32>], per: usize) -> Self {
        let mut out = Self {
            m: Vec::with_capacity(sources.len() * per),
            v: Vec::with_capacity(sources.len() * per),
            step: self.step,
        };
        for s in sources {
            match s {
                Some(i) => {
                    let r = *i as usize * per..(*i as usize + 1) * per;
                    out.m.extend_from_slice(&self.m[r.clone()]);
                    out.v.extend_from_slice(&self.v[r]);
                }
                None => {
                    out.m.resize(out.m.len() + per, 0.0);
                    out.v.resize(out.v.len() + per, 0.0);
                }
            }
        }
        out
    }

    fn reset(&mut self) {
        self.m.fill(0.0);
        self.v.fill(0.0);
    }
}

/// A parameter group of the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamGroup {
    Positions,
    LogScales,
    Rotations,
    OpacityLogits,
    Sh,
}

/// Adam for a whole [`Gaussians`] model.
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianAdam {
    pub config: AdamConfig,
    pub lr: LearningRates,
    positions: AdamState,
    log_scales: AdamState,
    rotations: AdamState,
    opacity_logits: AdamState,
    sh: AdamState,
}

impl GaussianAdam {
    /// Fresh (zero) state for `n` Gaussians.
    pub fn new(n: usize, config: AdamConfig, lr: LearningRates) -> Self {
        Self {
            config,
            lr,
            positions: AdamState::new(3 * n),
            log_scales: AdamState::new(3 * n),
            rotations: AdamState::new(4 * n),
            opacity_logits: AdamState::new(n),
            sh: AdamState::new(SH_STRIDE * n),
        }
    }

    /// Number of Gaussians the state is for.
    pub fn len(&self) -> usize {
        self.opacity_logits.m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn state(&self, group: ParamGroup) -> &AdamState {
        match group {
            ParamGroup::Positions => &self.positions,
            ParamGroup::LogScales => &self.log_scales,
            ParamGroup::Rotations => &self.rotations,
            ParamGroup::OpacityLogits => &self.opacity_logits,
            ParamGroup::Sh => &self.sh,
        }
    }

    /// One update of every group.
    pub fn step(&mut self, params: &mut Gaussians, grads: &GaussianGrads) -> Result<(), ModelError> {
        params.validate()?;
        grads.validate()?;
        let n = self.len();
        for (name, len) in [("model", params.len()), ("gradients", grads.len())] {
            if len != n {
                return Err(ModelError::BufferLength { buffer: name, expected: n, found: len, n, per: 1 });
            }
        }
        let (cfg, lr) = (self.config, self.lr);
        self.positions.update(&mut params.positions, &grads.positions, &cfg, |_| lr.position);
        self.log_scales.update(&mut params.log_scales, &grads.log_scales, &cfg, |_| lr.scaling);
        self.rotations.update(&mut params.rotations, &grads.rotations, &cfg, |_| lr.rotation);
        self.opacity_logits.update(&mut params.opacity_logits, &grads.opacity_logits, &cfg, |_| lr.opacity);
        self.sh.update(&mut params.sh, &grads.sh, &cfg, |i| {
            if i % SH_STRIDE < 3 {
                lr.sh_dc
            } else {
                lr.sh_rest
            }
        });
        Ok(())
    }

    /// Re-indexes the state after densification or pruning: Gaussian `j` of the new model takes
    /// the moments of old Gaussian `sources[j]`, or zero moments for `None` (as the reference
    /// does for cloned and split Gaussians). Indices must be `< len()`.
    pub fn gather(&mut self, sources: &[Option<u32>]) {
        self.positions = self.positions.gather(sources, 3);
        self.log_scales = self.log_scales.gather(sources, 3);
        self.rotations = self.rotations.gather(sources, 4);
        self.opacity_logits = self.opacity_logits.gather(sources, 1);
        self.sh = self.sh.gather(sources, SH_STRIDE);
    }

    /// Zeroes a group's moments (the reference does this to opacity after an opacity reset).
    pub fn reset_group(&mut self, group: ParamGroup) {
        match group {
            ParamGroup::Positions => self.positions.reset(),
            ParamGroup::LogScales => self.log_scales.reset(),
            ParamGroup::Rotations => self.rotations.reset(),
            ParamGroup::OpacityLogits => self.opacity_logits.reset(),
            ParamGroup::Sh => self.sh.reset(),
        }
    }
}

/// The reference's `get_expon_lr_func`: log-linear from `lr_init` to `lr_final` over
/// `max_steps`, optionally with a sine warm-up over `delay_steps` starting at `delay_mult`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PositionLrSchedule {
    pub lr_init: f64,
    pub lr_final: f64,
    pub max_steps: u64,
    pub delay_steps: u64,
    pub delay_mult: f64,
}

impl PositionLrSchedule {
    /// The reference's position schedule: 1.6e-4 → 1.6e-6 times the scene extent, over
    /// `max_steps` (30 000 in the reference), no warm-up.
    pub fn reference(scene_extent: f64, max_steps: u64) -> Self {
        Self {
            lr_init: 1.6e-4 * scene_extent,
            lr_final: 1.6e-6 * scene_extent,
            max_steps,
            delay_steps: 0,
            delay_mult: 0.01,
        }
    }

    /// Learning rate at `step`; constant `lr_final` after `max_steps`.
    pub fn lr(&self, step: u64) -> f32 {
        if self.lr_init == 0.0 && self.lr_final == 0.0 {
            return 0.0;
        }
        let delay = if self.delay_steps > 0 {
            let x = (step as f64 / self.delay_steps as f64).clamp(0.0, 1.0);
            self.delay_mult + (1.0 - self.delay_mult) * (0.5 * std::f64::consts::PI * x).sin()
        } else {
            1.0
        };
        let t = if self.max_steps == 0 { 1.0 } else { (step as f64 / self.max_steps as f64).clamp(0.0, 1.0) };
        (delay * (self.lr_init.ln() * (1.0 - t) + self.lr_final.ln() * t).exp()) as f32
    }
}

/// The reference's scene extent (`getNerfppNorm`): 1.1 times the largest distance of a camera
/// centre from the mean of the centres. Zero cameras give 0; a single camera gives 0 too, so
/// callers should fall back to a configured extent then.
pub fn scene_extent(camera_centres: &[[f64; 3]]) -> f64 {
    if camera_centres.is_empty() {
        return 0.0;
    }
    let n = camera_centres.len() as f64;
    let mut mean = [0.0; 3];
    for c in camera_centres {
        for a in 0..3 {
            mean[a] += c[a] / n;
        }
    }
    let max = camera_centres
        .iter()
        .map(|c| ((c[0] - mean[0]).powi(2) + (c[1] - mean[1]).powi(2) + (c[2] - mean[2]).powi(2)).sqrt())
        .fold(0.0, f64::max);
    1.1 * max
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_steps_match_the_pytorch_rule() {
        // Hand-computed: step 1 moves by lr * g / (|g| + eps) (bias correction cancels);
        // step 2 with g2: m = 0.09 g1 + 0.1 g2 ... computed in f64 below.
        let cfg = AdamConfig::default();
        let mut st = AdamState::new(2);
        let mut p = [1.0f32, -2.0];
        st.update(&mut p, &[0.5, -3.0], &cfg, |_| 0.1);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6, "{p:?}");
        st.update(&mut p, &[-1.0, -3.0], &cfg, |_| 0.1);
        let (g1, g2) = (0.5f64, -1.0f64);
        let m = 0.9 * 0.1 * g1 + 0.1 * g2;
        let v = 0.999 * 0.001 * g1 * g1 + 0.001 * g2 * g2;
        let want = 0.9 - 0.1 / (1.0 - 0.81) * m / (v.sqrt() / (1.0f64 - 0.999 * 0.999).sqrt() + 1e-15);
        assert!((p[0] as f64 - want).abs() < 1e-6, "{} vs {want}", p[0]);
        assert!((p[1] + 1.8).abs() < 1e-5, "{}", p[1]); // constant gradient: lr per step
        assert_eq!(st.step, 2);
    }

    #[test]
    fn groups_use_their_learning_rates() {
        let mut g = Gaussians::with_len(2);
        let mut grads = GaussianGrads::zeros(2);
        grads.positions.fill(1.0);
        grads.log_scales.fill(1.0);
        grads.rotations.fill(1.0);
        grads.opacity_logits.fill(1.0);
        grads.sh.fill(1.0);
        let lr = LearningRates::default();
        let mut adam = GaussianAdam::new(2, AdamConfig::default(), lr);
        let before = g.clone();
        adam.step(&mut g, &grads).unwrap();
        let moved = |a: f32, b: f32| b - a;
        assert!((moved(g.positions[0], before.positions[0]) - lr.position).abs() < 1e-9);
        assert!((moved(g.log_scales[4], before.log_scales[4]) - lr.scaling).abs() < 1e-8);
        assert!((moved(g.rotations[7], before.rotations[7]) - lr.rotation).abs() < 1e-7);
        assert!((moved(g.opacity_logits[1], before.opacity_logits[1]) - lr.opacity).abs() < 1e-7);
        assert!((moved(g.sh[SH_STRIDE + 2], before.sh[SH_STRIDE + 2]) - lr.sh_dc).abs() < 1e-8);
        assert!((moved(g.sh[SH_STRIDE + 3], before.sh[SH_STRIDE + 3]) - lr.sh_rest).abs() < 1e-9);
        // Wrong sizes are an error, not a panic.
        let mut small = Gaussians::with_len(1);
        assert!(adam.step(&mut small, &grads).is_err());
    }

    #[test]
    fn gather_keeps_moments_of_survivors_and_zeroes_new_ones() {
        let mut g = Gaussians::with_len(3);
        let mut grads = GaussianGrads::zeros(3);
        grads.opacity_logits.copy_from_slice(&[1.0, 2.0, 3.0]);
        let mut adam = GaussianAdam::new(3, AdamConfig::default(), LearningRates::default());
        adam.step(&mut g, &grads).unwrap();
        adam.gather(&[Some(2), None, Some(0)]);
        assert_eq!(adam.len(), 3);
        let st = adam.state(ParamGroup::OpacityLogits);
        assert!((st.m[0] - 0.3).abs() < 1e-7 && st.m[1] == 0.0 && (st.m[2] - 0.1).abs() < 1e-7);
        assert_eq!(st.step, 1);
        adam.reset_group(ParamGroup::OpacityLogits);
        assert!(adam.state(ParamGroup::OpacityLogits).v.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn position_schedule_is_log_linear() {
        let s = PositionLrSchedule::reference(2.0, 30_000);
        assert!((s.lr(0) as f64 - 3.2e-4).abs() < 1e-10);
        assert!((s.lr(30_000) as f64 - 3.2e-6).abs() < 1e-12);
        assert!((s.lr(60_000) as f64 - 3.2e-6).abs() < 1e-12);
        // Half way: geometric mean.
        assert!((s.lr(15_000) as f64 - 3.2e-5).abs() < 1e-10);
        let warm = PositionLrSchedule { delay_steps: 100, ..s };
        assert!((warm.lr(0) as f64 - 0.01 * 3.2e-4).abs() < 1e-10);
    }

    #[test]
    fn scene_extent_is_1_1_times_the_max_radius() {
        let c = [[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [1.0, 0.0, 1.0]];
        assert!((scene_extent(&c) - 1.1).abs() < 1e-12);
        assert_eq!(scene_extent(&[]), 0.0);
    }
}
