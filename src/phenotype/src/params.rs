//! [`TraitParams`]: the parameters of head-cloud cleaning and trait extraction.
//!
//! Defaults are those of the paper's public reference code (`wheatheadsmorphology`,
//! `config.yaml`), see `reference-notes.md` "Trait extraction", except the trait method:
//! `extent` by default, the paper's `reference` method with [`TraitParams::reference`] or
//! `method = "reference"`. Where this implementation interprets a reference parameter, the
//! field documentation says how.

use serde::{Deserialize, Serialize};
use wheat3dgs_core::ConfigIssue;

use super::{PhenotypeError, Result};

/// Parameters of cleaning and trait extraction (all lengths in metres).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TraitParams {
    /// Clouds with more points are randomly subsampled (seeded, without replacement) to this
    /// many points. Reference: 5000.
    pub subsample_max_points: usize,
    /// Run HDBSCAN and keep only its largest non-noise cluster. Reference: on.
    pub hdbscan_enabled: bool,
    /// HDBSCAN `min_cluster_size`. Reference: 250.
    pub hdbscan_min_cluster_size: usize,
    /// HDBSCAN `min_samples` as in the Python `hdbscan` package the reference uses: the core
    /// distance is the distance to the `min_samples`-th nearest *other* point (clamped to
    /// `n - 1`). Reference: 15.
    pub hdbscan_min_samples: usize,
    /// HDBSCAN `cluster_selection_epsilon`, metres. Reference: 0.015.
    pub hdbscan_epsilon_m: f64,
    /// HDBSCAN `allow_single_cluster`. Reference: true.
    pub hdbscan_allow_single_cluster: bool,
    /// Statistical outlier removal: number of neighbours (the point itself excluded). The filter
    /// runs only on clouds with more than this many points. Reference: 200.
    pub sor_k: usize,
    /// Statistical outlier removal: keep points whose mean k-NN distance is at most
    /// `median + sor_std_ratio * 1.4826 * MAD`. Reference: 3.
    pub sor_std_ratio: f64,
    /// Residual budget of the length curve, m² (scipy `splrep`'s `s`, unit weights): the
    /// smoothest curve y(x) in the PC1-PC2 plane whose sum of squared residuals is at most `s`.
    /// When the least-squares cubic polynomial meets the budget (always, for head-sized clouds
    /// with the reference's s = 1 m²) it is the answer, exactly as FITPACK returns it;
    /// otherwise a cubic smoothing spline (csaps) with its smoothing parameter solved so that
    /// the residual equals `s`. Reference: 1.
    pub spline_s: f64,
    /// Number of samples of the length curve. Reference: 1000.
    pub spline_samples: usize,
    /// The length curve is sampled between these percentiles of the PC1 coordinate (numpy's
    /// linear interpolation). Reference: [0.5, 99.5].
    pub length_percentiles: [f64; 2],
    /// Width = 2 × this percentile of |distance to the PC1-PC2 plane|. Reference: 99.
    pub width_percentile: f64,
    /// How length, width and volume are read from the cleaned cloud: `reference` (the
    /// paper's code: percentile-trimmed 2D curve, 2 x P99 |PC3|, convex hull) or `extent`
    /// (tip-to-tip 3D central curve, widest cross-section, sum of slice ellipses; see
    /// [`extent`](super::extent)). Default `extent` (on the simulator's exact surfaces it
    /// reaches both tips: length MAPE ~1 % where the reference's trimmed curve is ~9 % short);
    /// the paper's code: `reference`.
    pub method: TraitMethod,
    /// The cameras' mean viewing direction (world, unit), set by the pipeline for clouds whose
    /// extent along it is not observed (the `hull` head cloud): the `extent` method then reads
    /// each cross-section's width across the view and takes the section as round (see
    /// [`extent`](super::extent)). Not a config key.
    #[serde(skip)]
    pub view_axis: Option<[f64; 3]>,
}

/// How traits are read from a cleaned cloud; see [`TraitParams::method`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TraitMethod {
    /// The paper's public code.
    Reference,
    /// Whole extent along a 3D central curve ([`extent`](super::extent)); the default.
    #[default]
    Extent,
}

impl TraitMethod {
    pub fn name(self) -> &'static str {
        match self {
            TraitMethod::Reference => "reference",
            TraitMethod::Extent => "extent",
        }
    }
}

impl Default for TraitParams {
    fn default() -> Self {
        Self {
            subsample_max_points: 5000,
            hdbscan_enabled: true,
            hdbscan_min_cluster_size: 250,
            hdbscan_min_samples: 15,
            hdbscan_epsilon_m: 0.015,
            hdbscan_allow_single_cluster: true,
            sor_k: 200,
            sor_std_ratio: 3.0,
            spline_s: 1.0,
            spline_samples: 1000,
            length_percentiles: [0.5, 99.5],
            width_percentile: 99.0,
            method: TraitMethod::default(),
            view_axis: None,
        }
    }
}

impl TraitParams {
    /// The paper's reference code entire: its parameters and its trait method.
    pub fn reference() -> Self {
        TraitParams { method: TraitMethod::Reference, ..TraitParams::default() }
    }

    /// Every problem, key paths relative to this struct; empty when valid.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut issues = Vec::new();
        let mut push = |k: &str, m: String| issues.push(ConfigIssue::new(k, m));
        if self.subsample_max_points < 4 {
            push("subsample_max_points", format!("must be >= 4, found {}", self.subsample_max_points));
        }
        if self.hdbscan_min_cluster_size < 2 {
            push(
                "hdbscan_min_cluster_size",
                format!("must be >= 2, found {}", self.hdbscan_min_cluster_size),
            );
        }
        if self.hdbscan_min_samples < 1 {
            push("hdbscan_min_samples", format!("must be >= 1, found {}", self.hdbscan_min_samples));
        }
        if !(self.hdbscan_epsilon_m >= 0.0 && self.hdbscan_epsilon_m.is_finite()) {
            push("hdbscan_epsilon_m", format!("must be finite and >= 0, found {}", self.hdbscan_epsilon_m));
        }
        if self.sor_k < 1 {
            push("sor_k", format!("must be >= 1, found {}", self.sor_k));
        }
        if !(self.sor_std_ratio >= 0.0 && self.sor_std_ratio.is_finite()) {
            push("sor_std_ratio", format!("must be finite and >= 0, found {}", self.sor_std_ratio));
        }
        if !(self.spline_s >= 0.0 && self.spline_s.is_finite()) {
            push("spline_s", format!("must be finite and >= 0, found {}", self.spline_s));
        }
        if self.spline_samples < 2 {
            push("spline_samples", format!("must be >= 2, found {}", self.spline_samples));
        }
        let [lo, hi] = self.length_percentiles;
        if !(0.0..=100.0).contains(&lo) || !(0.0..=100.0).contains(&hi) || lo >= hi {
            push(
                "length_percentiles",
                format!("must be [lo, hi] with 0 <= lo < hi <= 100, found [{lo}, {hi}]"),
            );
        }
        if !(self.width_percentile > 0.0 && self.width_percentile <= 100.0) {
            push("width_percentile", format!("must be in (0, 100], found {}", self.width_percentile));
        }
        issues
    }

    /// [`TraitParams::validate`] as a `Result`: the first problem as [`PhenotypeError::InvalidParam`].
    pub fn check(&self) -> Result<()> {
        match self.validate().into_iter().next() {
            None => Ok(()),
            Some(ConfigIssue { path, message }) => Err(PhenotypeError::InvalidParam { key: path, message }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_reference_values_and_valid() {
        let p = TraitParams::default();
        assert_eq!(p.subsample_max_points, 5000);
        assert_eq!((p.hdbscan_min_cluster_size, p.hdbscan_min_samples), (250, 15));
        assert_eq!(p.hdbscan_epsilon_m, 0.015);
        assert!(p.hdbscan_allow_single_cluster && p.hdbscan_enabled);
        assert_eq!((p.sor_k, p.sor_std_ratio), (200, 3.0));
        assert_eq!((p.spline_s, p.spline_samples), (1.0, 1000));
        assert_eq!(p.length_percentiles, [0.5, 99.5]);
        assert_eq!(p.width_percentile, 99.0);
        assert_eq!(p.method, TraitMethod::Extent);
        assert!(p.validate().is_empty());
        p.check().unwrap();
        assert_eq!(TraitParams::reference(), TraitParams { method: TraitMethod::Reference, ..p });
    }

    #[test]
    fn deserialises_partially_and_rejects_unknown_keys() {
        let p: TraitParams = toml::from_str("sor_k = 50\nspline_s = 0.5").unwrap();
        assert_eq!((p.sor_k, p.spline_s), (50, 0.5));
        assert_eq!(p.hdbscan_min_cluster_size, 250);
        let err = toml::from_str::<TraitParams>("sor_kk = 50").unwrap_err().to_string();
        assert!(err.contains("sor_kk"), "{err}");
    }

    #[test]
    fn validate_names_every_bad_key() {
        let p = TraitParams {
            sor_k: 0,
            spline_s: f64::NAN,
            length_percentiles: [60.0, 40.0],
            width_percentile: 0.0,
            hdbscan_min_cluster_size: 1,
            ..TraitParams::default()
        };
        let keys: Vec<String> = p.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(
            keys,
            ["hdbscan_min_cluster_size", "sor_k", "spline_s", "length_percentiles", "width_percentile"]
        );
        let err = p.check().unwrap_err().to_string();
        assert!(err.contains("hdbscan_min_cluster_size") && err.contains("found 1"), "{err}");
    }
}
