//! Agreement of estimated head traits with a reference (paper Table 3 and supplement Table 6):
//! heads are matched one-to-one (by id, or by nearest centre within a tolerance), then for each
//! trait Pearson ρ (with p-value), MAE and MAPE are computed per instance and per row average,
//! before and after the MCD failure-case filter.
//!
//! Per-row averages group matched pairs by the *reference* head's row: the mean reference and
//! mean estimate of each row form one pair. After the filter, the rows are averaged over the
//! pairs that survived it. Units are those of `heads.csv` (cm, cm³).

use std::collections::BTreeMap;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};

use super::mcd::{mcd_filter, McdParams};
use super::rows::Trait;
use super::stats::{mae, mape, pearson};
use super::{PhenotypeError, Result};
use wheat3dgs_core::store::heads::HeadRecord;

/// How estimated heads are paired with reference heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatchBy {
    /// Same `id`.
    Id,
    /// Nearest centres within `tolerance_m`, one-to-one, closest pairs first.
    Centre,
}

/// Parameters of [`agreement`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgreementParams {
    pub match_by: MatchBy,
    /// Largest centre distance of a match (metres), for [`MatchBy::Centre`].
    pub tolerance_m: f64,
    /// Quantile of χ²₂ that bounds the MCD filter's ellipse (0.95 -> d² <= 5.991).
    pub chi2_quantile: f64,
    /// FastMCD parameters (seeded).
    pub mcd: McdParams,
}

impl Default for AgreementParams {
    fn default() -> Self {
        Self { match_by: MatchBy::Centre, tolerance_m: 0.02, chi2_quantile: 0.95, mcd: McdParams::default() }
    }
}

/// One matched pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MatchedPair {
    pub reference_id: u32,
    pub estimate_id: u32,
    /// Row of the reference head.
    pub row: u32,
    /// Centre distance, metres.
    pub distance_m: f64,
}

/// Agreement metrics of one set of (reference, estimate) pairs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Pairs (instances or rows).
    pub n: usize,
    /// Pearson correlation; `None` with fewer than 3 pairs or a constant side.
    pub rho: Option<f64>,
    /// Two-sided p-value of `rho`.
    pub p: Option<f64>,
    /// Mean absolute error (cm or cm³); `None` without pairs.
    pub mae: Option<f64>,
    /// Mean absolute percentage error, percent; `None` without pairs with a non-zero reference.
    pub mape: Option<f64>,
}

impl Metrics {
    /// Metrics of `pairs` = (reference, estimate).
    pub fn of(pairs: &[(f64, f64)]) -> Self {
        let r: Vec<f64> = pairs.iter().map(|p| p.0).collect();
        let e: Vec<f64> = pairs.iter().map(|p| p.1).collect();
        let pr = pearson(&r, &e).ok();
        Metrics {
            n: pairs.len(),
            rho: pr.map(|p| p.r),
            p: pr.map(|p| p.p),
            mae: mae(&e, &r).ok(),
            mape: mape(&e, &r).ok(),
        }
    }
}

/// Per-instance and per-row-average metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricSet {
    pub per_instance: Metrics,
    pub per_row: Metrics,
}

/// Agreement of one trait.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraitAgreement {
    #[serde(rename = "trait")]
    pub trait_: Trait,
    /// Before the MCD filter.
    pub all: MetricSet,
    /// After the MCD filter; `None` when it could not be fitted (see `filter_error`).
    pub filtered: Option<MetricSet>,
    /// Reference ids of the pairs the filter dropped.
    pub dropped_reference_ids: Vec<u32>,
    /// Why the filter could not run (too few pairs, degenerate data).
    pub filter_error: Option<String>,
}

/// The agreement report (serialisable, e.g. for `wheatd eval traits --json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgreementReport {
    pub match_by: MatchBy,
    pub tolerance_m: f64,
    pub n_reference: usize,
    pub n_estimate: usize,
    pub pairs: Vec<MatchedPair>,
    pub unmatched_reference_ids: Vec<u32>,
    pub unmatched_estimate_ids: Vec<u32>,
    pub traits: Vec<TraitAgreement>,
}

/// Pairs reference and estimated heads one-to-one. Returns indices `(reference, estimate,
/// distance)` ordered by reference index.
pub fn match_heads(
    reference: &[HeadRecord],
    estimate: &[HeadRecord],
    by: MatchBy,
    tolerance_m: f64,
) -> Result<Vec<(usize, usize, f64)>> {
    let dist = |a: &HeadRecord, b: &HeadRecord| {
        ((a.centre[0] - b.centre[0]).powi(2)
            + (a.centre[1] - b.centre[1]).powi(2)
            + (a.centre[2] - b.centre[2]).powi(2))
        .sqrt()
    };
    let mut out = Vec::new();
    match by {
        MatchBy::Id => {
            let mut by_id: BTreeMap<u32, usize> = BTreeMap::new();
            for (j, e) in estimate.iter().enumerate() {
                if by_id.insert(e.id, j).is_some() {
                    return Err(PhenotypeError::InvalidInput(format!("estimate has head id {} twice", e.id)));
                }
            }
            let mut seen = std::collections::BTreeSet::new();
            for (i, r) in reference.iter().enumerate() {
                if !seen.insert(r.id) {
                    return Err(PhenotypeError::InvalidInput(format!(
                        "reference has head id {} twice",
                        r.id
                    )));
                }
                if let Some(&j) = by_id.get(&r.id) {
                    out.push((i, j, dist(r, &estimate[j])));
                }
            }
        }
        MatchBy::Centre => {
            if !(tolerance_m > 0.0 && tolerance_m.is_finite()) {
                return Err(PhenotypeError::InvalidParam {
                    key: "tolerance_m".into(),
                    message: format!("must be finite and > 0, found {tolerance_m}"),
                });
            }
            if let Some(h) =
                reference.iter().chain(estimate).find(|h| h.centre.iter().any(|v| !v.is_finite()))
            {
                return Err(PhenotypeError::InvalidInput(format!("head {} has a non-finite centre", h.id)));
            }
            if estimate.is_empty() {
                return Ok(out);
            }
            let pts: Vec<[f64; 3]> = estimate.iter().map(|h| h.centre).collect();
            let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts);
            let mut cand: Vec<(f64, usize, usize)> = Vec::new();
            for (i, r) in reference.iter().enumerate() {
                for nb in tree.within_unsorted::<SquaredEuclidean>(&r.centre, tolerance_m * tolerance_m) {
                    let j = nb.item as usize;
                    cand.push((dist(r, &estimate[j]), i, j));
                }
            }
            // Closest pairs first; ties by indices for determinism.
            cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
            let (mut used_r, mut used_e) = (vec![false; reference.len()], vec![false; estimate.len()]);
            for (d, i, j) in cand {
                if d <= tolerance_m && !used_r[i] && !used_e[j] {
                    used_r[i] = true;
                    used_e[j] = true;
                    out.push((i, j, d));
                }
            }
            out.sort_by_key(|&(i, _, _)| i);
        }
    }
    Ok(out)
}

fn per_row(pairs: &[(u32, f64, f64)]) -> Vec<(f64, f64)> {
    let mut rows: BTreeMap<u32, (f64, f64, usize)> = BTreeMap::new();
    for &(row, r, e) in pairs {
        let s = rows.entry(row).or_insert((0.0, 0.0, 0));
        s.0 += r;
        s.1 += e;
        s.2 += 1;
    }
    rows.into_values().map(|(r, e, n)| (r / n as f64, e / n as f64)).collect()
}

fn metric_set(pairs: &[(u32, f64, f64)]) -> MetricSet {
    let inst: Vec<(f64, f64)> = pairs.iter().map(|p| (p.1, p.2)).collect();
    MetricSet { per_instance: Metrics::of(&inst), per_row: Metrics::of(&per_row(pairs)) }
}

/// Matches `estimate` to `reference` and computes the agreement of every trait.
///
/// Pairs where either side lacks the trait are left out of that trait's metrics.
pub fn agreement(
    reference: &[HeadRecord],
    estimate: &[HeadRecord],
    params: &AgreementParams,
) -> Result<AgreementReport> {
    let matches = match_heads(reference, estimate, params.match_by, params.tolerance_m)?;
    let pairs: Vec<MatchedPair> = matches
        .iter()
        .map(|&(i, j, d)| MatchedPair {
            reference_id: reference[i].id,
            estimate_id: estimate[j].id,
            row: reference[i].row,
            distance_m: d,
        })
        .collect();
    let (mut used_r, mut used_e) = (vec![false; reference.len()], vec![false; estimate.len()]);
    for &(i, j, _) in &matches {
        used_r[i] = true;
        used_e[j] = true;
    }
    let unmatched_reference_ids =
        reference.iter().zip(&used_r).filter(|(_, u)| !**u).map(|(h, _)| h.id).collect();
    let unmatched_estimate_ids =
        estimate.iter().zip(&used_e).filter(|(_, u)| !**u).map(|(h, _)| h.id).collect();

    let mut traits = Vec::new();
    for t in Trait::ALL {
        // (row, reference, estimate, reference id) of pairs with both values.
        let vals: Vec<(u32, f64, f64, u32)> = matches
            .iter()
            .filter_map(|&(i, j, _)| {
                Some((reference[i].row, t.of(&reference[i])?, t.of(&estimate[j])?, reference[i].id))
            })
            .filter(|v| v.1.is_finite() && v.2.is_finite())
            .collect();
        let triples: Vec<(u32, f64, f64)> = vals.iter().map(|v| (v.0, v.1, v.2)).collect();
        let all = metric_set(&triples);
        let pts: Vec<[f64; 2]> = vals.iter().map(|v| [v.1, v.2]).collect();
        let (filtered, dropped, filter_error) = match mcd_filter(&pts, params.chi2_quantile, &params.mcd) {
            Ok(f) => {
                let kept: Vec<(u32, f64, f64)> =
                    triples.iter().zip(&f.inlier).filter(|(_, k)| **k).map(|(v, _)| *v).collect();
                let dropped = vals.iter().zip(&f.inlier).filter(|(_, k)| !**k).map(|(v, _)| v.3).collect();
                (Some(metric_set(&kept)), dropped, None)
            }
            Err(PhenotypeError::InvalidParam { key, message }) => {
                return Err(PhenotypeError::InvalidParam { key, message });
            }
            Err(e) => (None, Vec::new(), Some(e.to_string())),
        };
        traits.push(TraitAgreement {
            trait_: t,
            all,
            filtered,
            dropped_reference_ids: dropped,
            filter_error,
        });
    }
    Ok(AgreementReport {
        match_by: params.match_by,
        tolerance_m: params.tolerance_m,
        n_reference: reference.len(),
        n_estimate: estimate.len(),
        pairs,
        unmatched_reference_ids,
        unmatched_estimate_ids,
        traits,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_chacha::rand_core::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn head(id: u32, row: u32, c: [f64; 3], l: Option<f64>, w: Option<f64>, v: Option<f64>) -> HeadRecord {
        HeadRecord {
            id,
            row,
            genotype: format!("G{row}"),
            centre: c,
            length_cm: l,
            width_cm: w,
            volume_cm3: v,
            curvature: None,
            inclination_deg: None,
            n_points: 0,
            n_views: 0,
        }
    }

    #[test]
    fn centre_matching_is_one_to_one_and_closest_first() {
        let r = vec![
            head(1, 1, [0.0, 0.0, 0.0], None, None, None),
            head(2, 1, [0.1, 0.0, 0.0], None, None, None),
        ];
        // Estimates 10 (5 mm) and 11 (8 mm) both fall within 2 cm of reference 1: the closer one
        // wins and 11 stays unmatched; reference 2 and estimate 12 have no partner in range.
        let e = vec![
            head(10, 0, [0.005, 0.0, 0.0], None, None, None),
            head(11, 0, [0.0, 0.008, 0.0], None, None, None),
            head(12, 0, [0.5, 0.0, 0.0], None, None, None),
        ];
        let m = match_heads(&r, &e, MatchBy::Centre, 0.02).unwrap();
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].0, m[0].1), (0, 0));
        assert!((m[0].2 - 0.005).abs() < 1e-12);
        // Id matching pairs equal ids only, and rejects duplicates.
        let e2 = vec![head(2, 0, [9.0; 3], None, None, None), head(7, 0, [0.0; 3], None, None, None)];
        assert_eq!(
            match_heads(&r, &e2, MatchBy::Id, 0.0).unwrap().iter().map(|m| (m.0, m.1)).collect::<Vec<_>>(),
            [(1, 0)]
        );
        let dup = vec![head(2, 0, [0.0; 3], None, None, None), head(2, 0, [0.0; 3], None, None, None)];
        assert!(match_heads(&r, &dup, MatchBy::Id, 0.0).is_err());
        assert!(match_heads(&r, &e, MatchBy::Centre, 0.0).is_err());
    }

    #[test]
    fn agreement_metrics_by_hand_and_filter_drops_failure_cases() {
        // 60 heads in 4 rows; estimate = reference + small row-independent error, except 4
        // failure cases whose length is off by +/- 60 %.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (mut r, mut e) = (Vec::new(), Vec::new());
        for i in 0..60u32 {
            let row = 1 + i % 4;
            let l = 7.0 + row as f64 * 0.5 + rng.gen_range(-0.8..0.8);
            let w = 1.0 + rng.gen_range(-0.1..0.1);
            let c = [i as f64 * 0.05, 0.0, 0.5];
            r.push(head(i, row, c, Some(l), Some(w), Some(4.0 * w)));
            let mut le = l * (1.0 + rng.gen_range(-0.05..0.05));
            if i % 15 == 7 {
                le = l * if i % 2 == 0 { 1.6 } else { 0.4 };
            }
            let ce = [c[0] + 0.003, c[1], c[2]];
            e.push(head(100 + i, 0, ce, Some(le), Some(w * 1.1), None));
        }
        let rep = agreement(&r, &e, &AgreementParams::default()).unwrap();
        assert_eq!(rep.pairs.len(), 60);
        assert!(rep.unmatched_reference_ids.is_empty() && rep.unmatched_estimate_ids.is_empty());
        assert_eq!(rep.pairs[3].estimate_id, 103);

        let len = &rep.traits[0];
        assert_eq!(len.trait_, Trait::Length);
        // MAE by hand over all 60 pairs.
        let mae_all: f64 =
            r.iter().zip(&e).map(|(a, b)| (a.length_cm.unwrap() - b.length_cm.unwrap()).abs()).sum::<f64>()
                / 60.0;
        assert!((len.all.per_instance.mae.unwrap() - mae_all).abs() < 1e-12);
        assert_eq!(len.all.per_row.n, 4);
        // The 4 failure cases (ids 7, 22, 37, 52) are exactly those dropped... at least those.
        for id in [7, 22, 37, 52] {
            assert!(
                len.dropped_reference_ids.contains(&id),
                "failure case {id} kept: {:?}",
                len.dropped_reference_ids
            );
        }
        assert!(len.dropped_reference_ids.len() <= 4 + 5, "{:?}", len.dropped_reference_ids);
        let f = len.filtered.as_ref().unwrap();
        assert!(f.per_instance.rho.unwrap() > len.all.per_instance.rho.unwrap());
        assert!(f.per_instance.mape.unwrap() < len.all.per_instance.mape.unwrap());
        assert!(f.per_instance.mape.unwrap() < 5.0, "clean pairs have <= 5 % error");

        // Width: estimate = 1.1 x reference: MAPE 10 %, rho 1 (p = 0), per-row likewise.
        let wd = &rep.traits[1];
        assert!((wd.all.per_instance.mape.unwrap() - 10.0).abs() < 1e-9);
        assert!((wd.all.per_instance.rho.unwrap() - 1.0).abs() < 1e-12);
        assert!((wd.all.per_row.mape.unwrap() - 10.0).abs() < 1e-9);
        // Volume is missing in the estimate: no pairs, no filter.
        let v = &rep.traits[2];
        assert_eq!((v.all.per_instance.n, v.all.per_instance.mae), (0, None));
        assert!(v.filtered.is_none() && v.filter_error.is_some());

        let json = serde_json::to_string(&rep).unwrap();
        assert!(json.contains("\"trait\":\"length_cm\""), "{json}");
    }

    #[test]
    fn per_row_average_by_hand() {
        // Row 1: refs 1, 3 -> 2; ests 2, 4 -> 3. Row 2: ref 10, est 8. Row 3: ref 5, est 5.
        let p = [(1u32, 1.0, 2.0), (1, 3.0, 4.0), (2, 10.0, 8.0), (3, 5.0, 5.0)];
        assert_eq!(per_row(&p), vec![(2.0, 3.0), (10.0, 8.0), (5.0, 5.0)]);
        let m = metric_set(&p).per_row;
        assert_eq!(m.n, 3);
        assert!((m.mae.unwrap() - (1.0 + 2.0 + 0.0) / 3.0).abs() < 1e-12);
        assert!((m.mape.unwrap() - 100.0 * (0.5 + 0.2 + 0.0) / 3.0).abs() < 1e-12);
    }
}
