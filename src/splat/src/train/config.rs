//! [`TrainConfig`]: every parameter of the trainer, with the reference's defaults
//! (reference-notes.md, 3DGS section), and the compression of the step schedules for runs
//! shorter than the reference's 15 000 steps.
//!
//! # Short runs
//!
//! The reference's schedules are tied to its 15 000 steps (densify from 500 to 11 000 every 100,
//! opacity reset every 3 000, one SH degree more every 1 000, position learning rate decaying
//! over 30 000). [`TrainConfig::for_steps`] keeps all of them for `steps >= 15 000`; for a
//! shorter run it multiplies five of these step counts by `steps / 15 000` (rounded, at least
//! 1): densification start and end, opacity reset interval, SH degree interval and the position
//! learning-rate decay, so the run goes through the same phases in the same proportions.
//! `--steps 2000` densifies from step 67 to 1 467, resets opacity every 400 steps, reaches SH
//! degree 3 at step 400 and decays the position learning rate over 4 000 steps (ending, like the
//! reference, at a tenth of its initial value).
//!
//! The densification **interval stays at 100 steps**: it is the number of views whose
//! gradients each densification decision averages (about 3 epochs of 30 views), not a phase of
//! the run. Compressing it too was tried: at 300 steps it densified every 2 steps, on gradients
//! of an unconverged model averaged over 2 views, and grew the tiny preset's 5 400 initial
//! Gaussians to 139 000 (on 160x121 images). A short run therefore densifies fewer times
//! (`--steps 2000`: 14 rounds instead of 105) and ends with fewer Gaussians.
//! Learning rates, thresholds and every other value are not step counts and stay as they are.
//!
//! An **opacity reset** only pays off when densification rounds follow it (it pushes every
//! opacity down to 0.01 and lets pruning remove what does not come back): the compressed reset
//! interval is therefore at least [`MIN_ROUNDS_PER_RESET`] densification intervals (200 steps),
//! and the trainer skips a reset with no densification round after it before densification
//! ends. A run shorter than that never resets, so any step count improves on its first step
//! (a 20-step run once reset three times and ended below its first step's held-out PSNR).
//! From 1 000 steps on the schedule is unchanged by this rule.

use crate::adam::{AdamConfig, LearningRates};
use crate::render::RenderOptions;

use super::TrainError;

/// A compressed opacity-reset interval is at least this many densification intervals (module
/// docs, "Short runs").
pub const MIN_ROUNDS_PER_RESET: u64 = 2;

/// Steps of the reference run; [`TrainConfig::for_steps`] compresses schedules relative to it.
pub const REFERENCE_STEPS: u64 = 15_000;

/// Adaptive density control (reference: `densify_and_prune` of the original 3DGS trainer).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DensifyConfig {
    /// Densify at steps `> from_step` (500) ...
    pub from_step: u64,
    /// ... and `< until_step` (11 000); statistics are accumulated only before `until_step`.
    pub until_step: u64,
    /// ... that are multiples of `interval` (100).
    pub interval: u64,
    /// Mean view-space (NDC) gradient norm at or above which a Gaussian is densified (2e-4).
    pub grad_threshold: f32,
    /// Gaussians whose largest scale is at most this fraction of the scene extent are cloned,
    /// larger ones split (0.01).
    pub percent_dense: f32,
    /// Opacities are reset every this many steps (3 000), while densifying.
    pub opacity_reset_interval: u64,
    /// The opacity reset caps opacities at this value (0.01).
    pub opacity_reset_value: f32,
    /// Gaussians with opacity below this are pruned at every densification (0.005).
    pub min_opacity: f32,
    /// After the first opacity reset, Gaussians whose 3-sigma screen radius reached more than
    /// this many pixels since the last densification are pruned (20; `None` disables). The
    /// original code zeroes its radii before this test, so there only the world-space test
    /// below acts; here the radii seen since the last densification are used, as intended.
    pub max_screen_size: Option<f32>,
    /// After the first opacity reset, Gaussians whose largest scale exceeds this fraction of
    /// the scene extent are pruned (0.1).
    pub max_world_size: f32,
    /// Children of a split (2).
    pub split_count: u32,
    /// Children get the parent's scales divided by this (1.6 = 0.8 x 2, as the reference).
    pub split_scale_divisor: f32,
}

impl Default for DensifyConfig {
    fn default() -> Self {
        Self {
            from_step: 500,
            until_step: 11_000,
            interval: 100,
            grad_threshold: 2e-4,
            percent_dense: 0.01,
            opacity_reset_interval: 3_000,
            opacity_reset_value: 0.01,
            min_opacity: 0.005,
            max_screen_size: Some(20.0),
            max_world_size: 0.1,
            split_count: 2,
            split_scale_divisor: 1.6,
        }
    }
}

/// Every parameter of a training run. `Default` is the reference configuration
/// ([`TrainConfig::reference`]).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainConfig {
    /// Training steps (one view each).
    pub steps: u64,
    /// Seed of the random initial points, the view order and the split samples.
    pub seed: u64,
    /// Learning rates; `position` is the initial position rate before scaling by the scene
    /// extent (1.6e-4), decaying to `position_lr_final` (1.6e-6) over `position_lr_steps`.
    pub lr: LearningRates,
    pub position_lr_final: f32,
    /// Steps over which the position learning rate decays (30 000).
    pub position_lr_steps: u64,
    pub adam: AdamConfig,
    /// Weight of D-SSIM in the loss (0.2).
    pub lambda_dssim: f32,
    /// Highest SH degree (3) and steps per degree (1 000): degree `min(max, step / interval)`.
    pub max_sh_degree: u32,
    pub sh_degree_interval: u64,
    pub densify: DensifyConfig,
    /// Hard cap on the number of Gaussians (`None`: unbounded, as the reference). When
    /// densification would exceed it, the highest-gradient candidates are kept.
    pub max_gaussians: Option<usize>,
    /// Random initial points when the dataset has no sparse points (100 000, as the
    /// reference's random initialisation), drawn uniformly inside the plot bounds.
    pub random_init_points: usize,
    /// Initial opacity of every Gaussian (0.1).
    pub init_opacity: f32,
    /// Byte budget of the decoded-image cache (1 GiB); the least recently used images are
    /// dropped past it (at least one image is always held).
    pub image_cache_bytes: u64,
    /// Renderer options; `sh_degree` is set by the SH schedule at every step.
    pub render: RenderOptions,
    /// Scene extent in metres; `None` computes the reference's (1.1 x the largest distance of
    /// a training camera from their mean), falling back to the half-diagonal of the initial
    /// points' bounding box when that is zero.
    pub scene_extent: Option<f64>,
    /// Factor of the loss gradient inside the views' head masks (`masks/<view>.json`, see
    /// [`super::weights`]); 1 = the reference's unweighted loss.
    pub head_weight: f32,
    /// Weight with the detector's recall-oriented masks (`masks/weight/<view>.json`) where a
    /// view has them, else with `masks/<view>.json` (true); false: `masks/` only.
    pub weight_masks: bool,
    /// Initial points of a dataset without sparse points: seeded random in the plot bounds
    /// (the reference) or plane-sweep stereo on the calibrated views.
    pub no_points_init: super::init::NoPointsInit,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self::reference()
    }
}

impl TrainConfig {
    /// The reference's configuration, 15 000 steps, seed 0.
    pub fn reference() -> Self {
        Self {
            steps: REFERENCE_STEPS,
            seed: 0,
            lr: LearningRates::default(),
            position_lr_final: 1.6e-6,
            position_lr_steps: 30_000,
            adam: AdamConfig::default(),
            lambda_dssim: crate::loss::LAMBDA_DSSIM,
            max_sh_degree: crate::model::MAX_SH_DEGREE,
            sh_degree_interval: 1_000,
            densify: DensifyConfig::default(),
            max_gaussians: None,
            random_init_points: 100_000,
            init_opacity: 0.1,
            image_cache_bytes: 1 << 30,
            render: RenderOptions::default(),
            scene_extent: None,
            head_weight: 1.0,
            weight_masks: true,
            no_points_init: super::init::NoPointsInit::Random,
        }
    }

    /// The reference configuration for a run of `steps` steps: schedules compressed by
    /// `steps / 15 000` when shorter (module docs), unchanged otherwise.
    pub fn for_steps(steps: u64) -> Self {
        let mut c = Self { steps, ..Self::reference() };
        if steps < REFERENCE_STEPS {
            c.scale_schedule(steps as f64 / REFERENCE_STEPS as f64);
        }
        c
    }

    /// This configuration for a run of `steps` steps: the schedules of
    /// [`for_steps`](Self::for_steps)`(steps)` (densification window and interval, opacity-reset,
    /// SH-degree and position-decay lengths), every other setting kept (seed, budget, loss
    /// weighting, initialisation, caches, learning rates).
    pub fn with_steps(&self, steps: u64) -> Self {
        let fresh = Self::for_steps(steps);
        let mut c = self.clone();
        c.steps = steps;
        c.position_lr_steps = fresh.position_lr_steps;
        c.sh_degree_interval = fresh.sh_degree_interval;
        c.densify.from_step = fresh.densify.from_step;
        c.densify.until_step = fresh.densify.until_step;
        c.densify.interval = fresh.densify.interval;
        c.densify.opacity_reset_interval = fresh.densify.opacity_reset_interval;
        c
    }

    /// Multiplies the phase lengths of the schedules by `factor` (rounded, at least 1):
    /// densification start and end, opacity reset interval, SH degree interval and the
    /// position learning-rate decay; not the densification interval (module docs).
    pub fn scale_schedule(&mut self, factor: f64) {
        let s = |v: u64| ((v as f64 * factor).round() as u64).max(1);
        let d = &mut self.densify;
        d.from_step = s(d.from_step);
        d.until_step = s(d.until_step);
        // A reset is only worth its cost when densification rounds follow to recover from it
        // (the reference runs 30 between two resets): never fewer than MIN_ROUNDS_PER_RESET.
        d.opacity_reset_interval = s(d.opacity_reset_interval).max(MIN_ROUNDS_PER_RESET * d.interval);
        self.sh_degree_interval = s(self.sh_degree_interval);
        self.position_lr_steps = s(self.position_lr_steps);
    }

    /// Active SH degree at (1-based) `step`: one more every `sh_degree_interval` steps.
    pub fn sh_degree_at(&self, step: u64) -> u32 {
        let d = step / self.sh_degree_interval.max(1);
        d.min(self.max_sh_degree as u64) as u32
    }

    /// Checks every value; the error names the field, what was expected and what was found.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field: &str, want: &str, found: String| {
            Err(TrainError::Config(format!("{field}: expected {want}, found {found}")))
        };
        let pos = |v: f32| v > 0.0 && v.is_finite();
        if self.steps == 0 {
            return bad("steps", "at least 1", "0".into());
        }
        let lr = &self.lr;
        for (name, v) in [
            ("lr.position", lr.position),
            ("lr.sh_dc", lr.sh_dc),
            ("lr.sh_rest", lr.sh_rest),
            ("lr.opacity", lr.opacity),
            ("lr.scaling", lr.scaling),
            ("lr.rotation", lr.rotation),
            ("position_lr_final", self.position_lr_final),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(name, "a finite learning rate >= 0", v.to_string());
            }
        }
        if !pos(self.head_weight) {
            return bad("head_weight", "a finite factor > 0 (1 = unweighted)", self.head_weight.to_string());
        }
        if !(0.0..=1.0).contains(&self.lambda_dssim) {
            return bad("lambda_dssim", "0..=1", self.lambda_dssim.to_string());
        }
        if self.max_sh_degree > crate::model::MAX_SH_DEGREE {
            return bad("max_sh_degree", "0..=3", self.max_sh_degree.to_string());
        }
        let d = &self.densify;
        for (name, v) in [
            ("sh_degree_interval", self.sh_degree_interval),
            ("position_lr_steps", self.position_lr_steps),
            ("densify.interval", d.interval),
            ("densify.opacity_reset_interval", d.opacity_reset_interval),
        ] {
            if v == 0 {
                return bad(name, "at least 1", "0".into());
            }
        }
        if !(d.grad_threshold >= 0.0 && d.grad_threshold.is_finite()) {
            return bad("densify.grad_threshold", "a finite value >= 0", d.grad_threshold.to_string());
        }
        if !(pos(d.percent_dense) && pos(d.max_world_size)) {
            return bad(
                "densify.percent_dense / max_world_size",
                "positive fractions of the scene extent",
                format!("{} / {}", d.percent_dense, d.max_world_size),
            );
        }
        for (name, v) in [
            ("densify.min_opacity", d.min_opacity),
            ("densify.opacity_reset_value", d.opacity_reset_value),
            ("init_opacity", self.init_opacity),
        ] {
            if !(v > 0.0 && v < 1.0) {
                return bad(name, "an opacity strictly between 0 and 1", v.to_string());
            }
        }
        if let Some(px) = d.max_screen_size {
            if !pos(px) {
                return bad("densify.max_screen_size", "a positive number of pixels", px.to_string());
            }
        }
        if d.split_count < 1 {
            return bad("densify.split_count", "at least 1", "0".into());
        }
        if !(d.split_scale_divisor >= 1.0 && d.split_scale_divisor.is_finite()) {
            return bad(
                "densify.split_scale_divisor",
                "a finite value >= 1",
                d.split_scale_divisor.to_string(),
            );
        }
        if self.max_gaussians == Some(0) {
            return bad("max_gaussians", "at least 1 (or no cap)", "0".into());
        }
        if self.random_init_points == 0 {
            return bad("random_init_points", "at least 1", "0".into());
        }
        if let Some(e) = self.scene_extent {
            if !(e > 0.0 && e.is_finite()) {
                return bad("scene_extent", "a positive finite length in metres", e.to_string());
            }
        }
        self.render.validate().map_err(|e| TrainError::Config(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn with_steps_changes_the_schedule_and_nothing_else() {
        let mut c = TrainConfig::for_steps(7000);
        c.head_weight = 3.0;
        c.seed = 9;
        c.max_gaussians = Some(50_000);
        c.densify.grad_threshold = 3e-4;
        let short = c.with_steps(500);
        let want = TrainConfig::for_steps(500);
        assert_eq!(short.steps, 500);
        assert_eq!(
            (short.densify.from_step, short.densify.until_step, short.densify.opacity_reset_interval),
            (want.densify.from_step, want.densify.until_step, want.densify.opacity_reset_interval)
        );
        assert_eq!(
            (short.sh_degree_interval, short.position_lr_steps),
            (want.sh_degree_interval, want.position_lr_steps)
        );
        assert_eq!((short.head_weight, short.seed, short.max_gaussians), (3.0, 9, Some(50_000)));
        assert_eq!(short.densify.grad_threshold, 3e-4);
        assert_eq!(c.with_steps(7000), c, "the same step count is the same config");
    }

    #[test]
    fn reference_values() {
        let c = TrainConfig::reference();
        assert_eq!(c.steps, 15_000);
        let d = c.densify;
        assert_eq!(
            (d.from_step, d.until_step, d.interval, d.opacity_reset_interval),
            (500, 11_000, 100, 3_000)
        );
        assert_eq!((d.grad_threshold, d.percent_dense, d.min_opacity), (2e-4, 0.01, 0.005));
        assert_eq!(d.max_screen_size, Some(20.0));
        assert_eq!((c.sh_degree_interval, c.position_lr_steps), (1_000, 30_000));
        assert_eq!(c.init_opacity, 0.1);
        assert!(c.validate().is_ok());
        assert_eq!(TrainConfig::for_steps(30_000).densify, d);
    }

    #[test]
    fn short_runs_compress_every_schedule_proportionally() {
        let c = TrainConfig::for_steps(2_000);
        let d = c.densify;
        assert_eq!((d.from_step, d.until_step, d.interval, d.opacity_reset_interval), (67, 1_467, 100, 400));
        assert_eq!((c.sh_degree_interval, c.position_lr_steps), (133, 4_000));
        // Not step counts: unchanged.
        assert_eq!(d.grad_threshold, 2e-4);
        assert_eq!(d.max_screen_size, Some(20.0));
        // Very short runs never get a zero step count, and reset opacity no more often than
        // every two densification intervals.
        let c = TrainConfig::for_steps(3);
        assert_eq!(
            (c.densify.from_step, c.densify.opacity_reset_interval, c.sh_degree_interval),
            (1, 200, 1)
        );
        assert_eq!(TrainConfig::for_steps(1_000).densify.opacity_reset_interval, 200);
        assert_eq!(TrainConfig::for_steps(500).densify.opacity_reset_interval, 200);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn sh_degree_rises_one_per_interval_up_to_the_max() {
        let c = TrainConfig::reference();
        let got: Vec<u32> =
            [1, 999, 1_000, 1_999, 2_000, 3_000, 9_000].iter().map(|&s| c.sh_degree_at(s)).collect();
        assert_eq!(got, [0, 0, 1, 1, 2, 3, 3]);
        let c = TrainConfig { max_sh_degree: 1, ..TrainConfig::reference() };
        assert_eq!(c.sh_degree_at(5_000), 1);
    }

    #[test]
    fn validate_names_the_field() {
        let cases: Vec<(TrainConfig, &str)> = vec![
            (TrainConfig { steps: 0, ..Default::default() }, "steps: expected at least 1, found 0"),
            (
                TrainConfig { head_weight: 0.0, ..Default::default() },
                "head_weight: expected a finite factor > 0",
            ),
            (
                TrainConfig { max_gaussians: Some(0), ..Default::default() },
                "max_gaussians: expected at least 1",
            ),
            (
                TrainConfig { lambda_dssim: 1.5, ..Default::default() },
                "lambda_dssim: expected 0..=1, found 1.5",
            ),
            (
                TrainConfig { scene_extent: Some(-1.0), ..Default::default() },
                "scene_extent: expected a positive",
            ),
            (
                {
                    let mut c = TrainConfig::default();
                    c.densify.min_opacity = 0.0;
                    c
                },
                "densify.min_opacity: expected an opacity strictly between 0 and 1, found 0",
            ),
            (
                {
                    let mut c = TrainConfig::default();
                    c.densify.interval = 0;
                    c
                },
                "densify.interval: expected at least 1, found 0",
            ),
        ];
        for (c, want) in cases {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "got `{e}`, expected `{want}`");
        }
    }
}
