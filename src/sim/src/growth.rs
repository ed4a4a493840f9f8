//! The season: a seeded growth model per genotype, and the exact truth trajectory of a plot
//! over nights.
//!
//! Model (all times in nights, night 0 = the first night of the season):
//!
//! - Every genotype has a **heading night** `H` (when its first heads emerge) and a growth
//!   **time constant** `tau`. The heading nights of the `n` genotypes are spread evenly over
//!   `0..=HEADING_SPAN_NIGHTS` (4 nights), each jittered by `±HEADING_JITTER_NIGHTS` (0.25) and
//!   clamped at 0, and assigned to rows in a seeded order; `tau` is uniform in
//!   `TAU_NIGHTS` (1.2..2.2). Both come from their own random stream (6), so nothing the mature
//!   plot draws moves.
//! - Every head emerges at `e = H + j`, `j` uniform in `[0, EMERGENCE_SPREAD_NIGHTS)` (1.5
//!   nights), drawn in head-id order from another stream (8). On night `N` its age is
//!   `a = N - e`; a head with `a < 0` has not emerged and is **absent** from that night's scene
//!   (no mesh, no awns, not in the truth; its stem and leaves, like all clutter, are there).
//! - An emerged head has the plateau size drawn for the mature plot (`Scene::generate`) scaled
//!   by saturating fractions of its age: length `fL(a) = 1 - (1 - F0) exp(-a / tau)`, width
//!   `fW(a) = 1 - (1 - F0) exp(-a / (WIDTH_LAG tau))` with `F0 = AT_EMERGENCE` (0.4) and
//!   `WIDTH_LAG` 1.25 (width fills a little later than length). Both rise monotonically from
//!   0.4 at emergence and are within 1 % of the plateau after `4.1 tau` (length) and
//!   `5.1 tau` (width) nights: every head of every genotype is, from night 18 on.
//!
//! See `Scene::generate_night` for how a grown head is built, and [`NightTruth`] for the
//! per-genotype trajectory.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::scene::{HeadTruth, Scene};
use super::Preset;

/// Heading nights of the genotypes are spread over `0..=HEADING_SPAN_NIGHTS`.
pub const HEADING_SPAN_NIGHTS: f64 = 4.0;
/// Jitter of every genotype's heading night around its even spread, ± nights.
pub const HEADING_JITTER_NIGHTS: f64 = 0.25;
/// Range of the genotypes' growth time constants, nights.
pub const TAU_NIGHTS: (f64, f64) = (1.2, 2.2);
/// Heads of a genotype emerge uniformly over this many nights from its heading night.
pub const EMERGENCE_SPREAD_NIGHTS: f64 = 1.5;
/// Fraction of the plateau length and width a head has when it emerges.
pub const AT_EMERGENCE: f64 = 0.4;
/// Width's time constant in units of length's.
pub const WIDTH_LAG: f64 = 1.25;

/// The growth parameters of one genotype.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Growth {
    /// When the genotype's first heads emerge, nights from night 0 (heads emerge over
    /// `heading_night .. heading_night + EMERGENCE_SPREAD_NIGHTS`).
    pub heading_night: f64,
    /// Time constant of length growth, nights (width: `WIDTH_LAG` times this).
    pub tau_nights: f64,
}

impl Growth {
    /// Fraction of its plateau length a head has `age_nights` after emerging (0 before).
    pub fn length_fraction(&self, age_nights: f64) -> f64 {
        growth_fraction(age_nights, self.tau_nights)
    }

    /// Fraction of its plateau width a head has `age_nights` after emerging (0 before).
    pub fn width_fraction(&self, age_nights: f64) -> f64 {
        growth_fraction(age_nights, WIDTH_LAG * self.tau_nights)
    }
}

/// `1 - (1 - AT_EMERGENCE) exp(-age / tau)` for `age >= 0`, 0 before emergence (`age < 0` or
/// NaN); a non-positive or NaN `tau` jumps straight to the plateau (1) at emergence.
pub fn growth_fraction(age_nights: f64, tau_nights: f64) -> f64 {
    if age_nights.is_nan() || age_nights < 0.0 {
        0.0
    } else if tau_nights.is_nan() || tau_nights <= 0.0 {
        1.0
    } else {
        1.0 - (1.0 - AT_EMERGENCE) * (-age_nights / tau_nights).exp()
    }
}

/// The growth parameters of `n` genotypes in row order (see the module doc).
pub(crate) fn genotype_growth(n: usize, rng: &mut ChaCha8Rng) -> Vec<Growth> {
    let mut heading: Vec<f64> = (0..n)
        .map(|i| {
            let t = if n <= 1 { 0.5 } else { i as f64 / (n - 1) as f64 };
            (HEADING_SPAN_NIGHTS * t + rng.gen_range(-HEADING_JITTER_NIGHTS..HEADING_JITTER_NIGHTS)).max(0.0)
        })
        .collect();
    // Seeded Fisher-Yates shuffle.
    for i in (1..n).rev() {
        heading.swap(i, rng.gen_range(0..=i));
    }
    heading
        .into_iter()
        .map(|heading_night| Growth { heading_night, tau_nights: rng.gen_range(TAU_NIGHTS.0..TAU_NIGHTS.1) })
        .collect()
}

/// Mean and sample standard deviation of a trait over some heads.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraitStats {
    /// `None` without heads.
    pub mean: Option<f64>,
    /// Sample standard deviation (denominator `n - 1`); `None` for fewer than two heads.
    pub sd: Option<f64>,
}

impl TraitStats {
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self { mean: None, sd: None };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let sd = (n >= 2)
            .then(|| (values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
        Self { mean: Some(mean), sd }
    }
}

/// The true heads of one genotype (row) on one night.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GenotypeNightTruth {
    /// 1-based row index.
    pub row: u32,
    pub genotype: String,
    pub heading_night: f64,
    pub tau_nights: f64,
    /// Heads emerged by this night (present in its scene).
    pub n_heads: usize,
    /// Spine arc length, cm.
    pub length_cm: TraitStats,
    /// Largest ring diameter, cm.
    pub width_cm: TraitStats,
    /// Enclosed mesh volume, cm³.
    pub volume_cm3: TraitStats,
}

/// Ground truth of one night's scene, per genotype in row order (units as in `gt/heads.csv`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NightTruth {
    /// The scene's night (`None` for the mature plot of `Scene::generate`).
    pub night: Option<u32>,
    pub genotypes: Vec<GenotypeNightTruth>,
}

impl NightTruth {
    /// Summarises the true heads of `scene`.
    pub fn of_scene(scene: &Scene) -> NightTruth {
        let genotypes = scene
            .genotypes
            .iter()
            .zip(&scene.plot.rows)
            .map(|(g, r)| {
                let heads: Vec<&HeadTruth> = scene.heads.iter().filter(|h| h.row == r.index).collect();
                let stats = |f: &dyn Fn(&HeadTruth) -> f64| {
                    TraitStats::of(&heads.iter().map(|h| f(h)).collect::<Vec<_>>())
                };
                GenotypeNightTruth {
                    row: r.index,
                    genotype: g.name.clone(),
                    heading_night: g.growth.heading_night,
                    tau_nights: g.growth.tau_nights,
                    n_heads: heads.len(),
                    length_cm: stats(&|h| 100.0 * h.length_m),
                    width_cm: stats(&|h| 100.0 * h.width_m),
                    volume_cm3: stats(&|h| 1e6 * h.volume_m3),
                }
            })
            .collect();
        NightTruth { night: scene.night, genotypes }
    }
}

impl Scene {
    /// The exact truth of `(preset, seed)` on each of `nights` (in the order given): the heads
    /// of `Scene::generate_night`, built without the clutter meshes and never rendered.
    pub fn truth_trajectory(preset: Preset, seed: u64, nights: &[u32]) -> Vec<NightTruth> {
        nights.iter().map(|&n| NightTruth::of_scene(&Scene::build(preset, seed, Some(n), false))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Renderer;
    use crate::rig;
    use crate::scene::tests::scene_digest;
    use crate::scene::VisibilityTally;
    use std::collections::BTreeSet;

    /// Every head of every genotype is within 1 % of its plateau length and width by then.
    const LATE_NIGHT: u32 = 18;

    #[test]
    fn growth_fraction_table() {
        let e = std::f64::consts::E;
        for (age, tau, want) in [
            (-1.0, 1.5, 0.0),
            (-1e-9, 1.5, 0.0),
            (f64::NAN, 1.5, 0.0),
            (f64::NEG_INFINITY, 1.5, 0.0),
            (0.0, 1.5, AT_EMERGENCE),
            (1.0, 1.0, 1.0 - 0.6 / e),
            (2.0, 1.0, 1.0 - 0.6 / (e * e)),
            (f64::INFINITY, 1.5, 1.0),
            (0.0, 0.0, 1.0),
            (3.0, -1.0, 1.0),
            (3.0, f64::NAN, 1.0),
        ] {
            let got = growth_fraction(age, tau);
            assert!((got - want).abs() < 1e-15, "growth_fraction({age}, {tau}) = {got}, want {want}");
        }
        let g = Growth { heading_night: 1.0, tau_nights: 2.0 };
        assert_eq!(g.length_fraction(3.0), growth_fraction(3.0, 2.0));
        assert_eq!(g.width_fraction(3.0), growth_fraction(3.0, 2.5));
        // Width lags length; both are within 1 % after ln(60) time constants.
        assert!(g.width_fraction(1.0) < g.length_fraction(1.0));
        let k = (60.0f64).ln();
        assert!(g.length_fraction(k * 2.0) >= 0.99 && g.width_fraction(k * 2.5) >= 0.99);
        // Smooth and monotone.
        let mut last = 0.0;
        for i in 0..400 {
            let f = g.length_fraction(i as f64 * 0.05);
            assert!(f >= last && f <= 1.0);
            last = f;
        }
    }

    #[test]
    fn trait_stats_of_known_values() {
        assert_eq!(TraitStats::of(&[]), TraitStats { mean: None, sd: None });
        assert_eq!(TraitStats::of(&[2.0]), TraitStats { mean: Some(2.0), sd: None });
        let s = TraitStats::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.mean, Some(2.5));
        assert!((s.sd.unwrap() - (5.0f64 / 3.0).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn genotypes_head_on_different_nights() {
        for (preset, seed) in [(Preset::Small, 7), (Preset::Tiny, 3), (Preset::Tiny, 1234), (Preset::Plot, 1)]
        {
            let s = Scene::generate(preset, seed);
            let mut h: Vec<f64> = s.genotypes.iter().map(|g| g.growth.heading_night).collect();
            for g in &s.genotypes {
                let (t, lo, hi) = (g.growth.tau_nights, TAU_NIGHTS.0, TAU_NIGHTS.1);
                assert!((lo..hi).contains(&t), "{preset} {seed}: tau {t}");
            }
            h.sort_by(f64::total_cmp);
            eprintln!("{preset} seed {seed}: heading nights {h:.2?}");
            assert!(h[0] >= 0.0 && h[h.len() - 1] <= HEADING_SPAN_NIGHTS + HEADING_JITTER_NIGHTS);
            assert!(h[h.len() - 1] - h[0] >= 3.0, "{preset} {seed}: heading nights {h:?}");
            // Evenly spread (0.8 nights apart for six genotypes) less twice the jitter.
            assert!(h.windows(2).all(|w| w[1] - w[0] >= 0.29), "{preset} {seed}: {h:?}");
            // Rows get them in a seeded order, not sorted.
            let by_row: Vec<f64> = s.genotypes.iter().map(|g| g.growth.heading_night).collect();
            assert_ne!(by_row, h, "{preset} {seed}");
        }
        // Different seeds, different growth.
        let a = Scene::generate(Preset::Tiny, 1).genotypes;
        let b = Scene::generate(Preset::Tiny, 2).genotypes;
        assert_ne!(
            a.iter().map(|g| g.growth).collect::<Vec<_>>(),
            b.iter().map(|g| g.growth).collect::<Vec<_>>()
        );
    }

    #[test]
    fn same_seed_and_night_give_identical_scenes() {
        for (preset, seed, night) in [(Preset::Tiny, 9, 3), (Preset::Small, 7, 4), (Preset::Tiny, 9, 30)] {
            let a = Scene::generate_night(preset, seed, night);
            let b = Scene::generate_night(preset, seed, night);
            assert_eq!(a.night, Some(night));
            assert_eq!(scene_digest(&a), scene_digest(&b), "{preset} {seed} night {night}");
            assert_ne!(scene_digest(&a), scene_digest(&Scene::generate_night(preset, seed + 1, night)));
        }
        let d = |n| scene_digest(&Scene::generate_night(Preset::Tiny, 9, n));
        assert_ne!(d(3), d(4));
        // Extreme nights do not panic; far past the plateau every head is there.
        let late = Scene::generate_night(Preset::Tiny, 9, u32::MAX);
        assert_eq!(late.heads.len(), Scene::generate(Preset::Tiny, 9).heads.len());
    }

    /// Per night, the scene's heads and the mature plot's: same ids, rows, bases, emergence.
    #[test]
    fn layout_is_the_mature_plots_on_every_night() {
        for (preset, seed) in [(Preset::Tiny, 5), (Preset::Small, 7)] {
            let mature = Scene::generate(preset, seed);
            for night in 0..=LATE_NIGHT + 2 {
                let s = Scene::generate_night(preset, seed, night);
                assert_eq!(s.plot, mature.plot);
                assert_eq!(s.genotypes, mature.genotypes);
                assert_eq!(s.lighting, mature.lighting);
                assert_eq!(s.clutter.len(), mature.clutter.len());
                assert!(s
                    .clutter
                    .iter()
                    .zip(&mature.clutter)
                    .all(|(a, b)| a.mesh.vertices == b.mesh.vertices));
                let mut m = mature.heads.iter();
                for h in &s.heads {
                    // Heads keep their ids: the night's are a subsequence of the mature plot's.
                    let mh = m.find(|m| m.id == h.id).expect("a night's head is a head of the mature plot");
                    assert_eq!((h.row, &h.genotype), (mh.row, &mh.genotype));
                    assert_eq!(h.spine.points[0], mh.spine.points[0], "head {} base moved", h.id);
                    assert_eq!(h.emergence_night, mh.emergence_night);
                    assert!(h.emergence_night <= night as f64);
                    assert_eq!(h.surface.instance, h.id);
                    assert_eq!(h.awns.is_some(), mh.awns.is_some());
                    // Same shape: curvature and inclination of the mature head.
                    assert!((h.curvature - mh.curvature).abs() < 1e-9);
                    assert!((h.inclination_deg - mh.inclination_deg).abs() < 1e-9);
                }
                // And the heads missing are exactly those not emerged yet.
                let emerged = mature.heads.iter().filter(|h| h.emergence_night <= night as f64).count();
                assert_eq!(s.heads.len(), emerged, "{preset} {seed} night {night}");
            }
        }
    }

    #[test]
    fn heads_grow_monotonically_to_their_plateau() {
        for (preset, seed) in [(Preset::Tiny, 5), (Preset::Small, 7)] {
            let mature = Scene::generate(preset, seed);
            let n = mature.heads.len();
            let plateau = |id: u32| &mature.heads[id as usize - 1];
            // Last (length, width, volume) per head id.
            let mut last: Vec<Option<[f64; 3]>> = vec![None; n + 1];
            for night in 0..=LATE_NIGHT + 4 {
                let s = Scene::generate_night(preset, seed, night);
                for h in &s.heads {
                    let p = plateau(h.id);
                    let g = &s.genotypes[h.row as usize - 1].growth;
                    let age = night as f64 - h.emergence_night;
                    let [fl, fw] = h.growth_fraction;
                    assert_eq!(fl, g.length_fraction(age));
                    assert_eq!(fw, g.width_fraction(age));
                    assert!((AT_EMERGENCE..=1.0).contains(&fl) && (AT_EMERGENCE..=1.0).contains(&fw));
                    // Exact truth of the grown mesh: length and width are the plateau's scaled.
                    assert!((h.length_m - fl * p.length_m).abs() < 1e-12, "head {} length", h.id);
                    assert!((h.width_m - fw * p.width_m).abs() < 1e-12, "head {} width", h.id);
                    assert!(h.surface.mesh.is_closed() && h.volume_m3 > 0.0);
                    let now = [h.length_m, h.width_m, h.volume_m3];
                    if let Some(prev) = last[h.id as usize] {
                        assert!((0..3).all(|k| now[k] >= prev[k]), "head {} shrank on night {night}", h.id);
                    }
                    assert!(h.volume_m3 <= p.volume_m3 * (1.0 + 1e-9));
                    last[h.id as usize] = Some(now);
                    if night >= LATE_NIGHT {
                        assert!(fl >= 0.99 && fw >= 0.99, "head {} at {fl} {fw} on night {night}", h.id);
                        assert!(h.length_m >= 0.99 * p.length_m && h.width_m >= 0.99 * p.width_m);
                        assert!(h.volume_m3 >= 0.97 * p.volume_m3);
                    }
                }
                if night >= LATE_NIGHT {
                    assert_eq!(s.heads.len(), n, "every head is out by night {night}");
                }
            }
        }
    }

    #[test]
    fn no_heads_before_a_genotypes_heading_night() {
        for (preset, seed) in [(Preset::Tiny, 5), (Preset::Small, 7), (Preset::Tiny, 77)] {
            let mature = Scene::generate(preset, seed);
            let mut partial_nights = 0;
            for night in 0..=8u32 {
                let s = Scene::generate_night(preset, seed, night);
                for (g, r) in s.genotypes.iter().zip(&s.plot.rows) {
                    let k = s.heads.iter().filter(|h| h.row == r.index).count();
                    let all = mature.heads.iter().filter(|h| h.row == r.index).count();
                    let nf = night as f64;
                    if nf < g.growth.heading_night {
                        assert_eq!(k, 0, "{preset} {seed}: {} has heads on night {night}", g.name);
                    } else if nf >= g.growth.heading_night + EMERGENCE_SPREAD_NIGHTS {
                        assert_eq!(k, all, "{preset} {seed}: {} not all out on night {night}", g.name);
                    } else if 0 < k && k < all {
                        partial_nights += 1;
                    }
                }
            }
            // Emergence is spread: some genotype is caught half out on some night.
            assert!(partial_nights > 0, "{preset} {seed}");
        }
    }

    #[test]
    fn trajectory_matches_the_night_scenes_exactly() {
        for (preset, seed) in [(Preset::Tiny, 5), (Preset::Small, 7)] {
            let nights: Vec<u32> = vec![0, 1, 2, 3, 4, 5, 6, 8, 12, LATE_NIGHT, 2, 40];
            let traj = Scene::truth_trajectory(preset, seed, &nights);
            assert_eq!(traj.len(), nights.len());
            for (t, &night) in traj.iter().zip(&nights) {
                let s = Scene::generate_night(preset, seed, night);
                assert_eq!(*t, NightTruth::of_scene(&s), "{preset} {seed} night {night}");
                assert_eq!(t.night, Some(night));
                // Recomputed from the heads' records of gt/heads.csv.
                let records = s.head_records(&VisibilityTally::default());
                assert_eq!(t.genotypes.len(), s.plot.rows.len());
                for gt in &t.genotypes {
                    let rows: Vec<_> = records.iter().filter(|r| r.row == gt.row).collect();
                    assert_eq!(gt.n_heads, rows.len());
                    assert_eq!(gt.genotype, s.plot.rows[gt.row as usize - 1].genotype);
                    let check =
                        |st: &TraitStats, f: &dyn Fn(&wheat3dgs_core::store::heads::HeadRecord) -> f64| {
                            let v: Vec<f64> = rows.iter().map(|r| f(r)).collect();
                            let n = v.len() as f64;
                            let mean = v.iter().sum::<f64>() / n;
                            match (st.mean, st.sd) {
                                (None, None) => assert!(v.is_empty()),
                                (Some(m), sd) => {
                                    assert!((m - mean).abs() <= 1e-12 * mean.abs());
                                    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
                                    match sd {
                                        Some(sd) => assert!((sd - var.sqrt()).abs() <= 1e-12 * mean.abs()),
                                        None => assert_eq!(v.len(), 1),
                                    }
                                }
                                (None, Some(_)) => panic!("sd without a mean"),
                            }
                        };
                    check(&gt.length_cm, &|r| r.length_cm.unwrap());
                    check(&gt.width_cm, &|r| r.width_cm.unwrap());
                    check(&gt.volume_cm3, &|r| r.volume_cm3.unwrap());
                }
            }
            // Serialises (the daemon writes it as JSON) and reads back.
            let json = serde_json::to_string(&traj).unwrap();
            let back: Vec<NightTruth> = serde_json::from_str(&json).unwrap();
            assert_eq!(back.len(), traj.len());
            for (b, t) in back.iter().zip(&traj) {
                assert_eq!(b.night, t.night);
                for (bg, tg) in b.genotypes.iter().zip(&t.genotypes) {
                    assert_eq!((bg.row, &bg.genotype, bg.n_heads), (tg.row, &tg.genotype, tg.n_heads));
                    // serde_json's float parsing may be off by an ulp.
                    let close = |x: Option<f64>, y: Option<f64>| match (x, y) {
                        (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * y.abs().max(1.0),
                        (x, y) => x.is_none() && y.is_none(),
                    };
                    assert!(close(Some(bg.heading_night), Some(tg.heading_night)));
                    assert!(
                        close(bg.length_cm.mean, tg.length_cm.mean)
                            && close(bg.volume_cm3.sd, tg.volume_cm3.sd)
                    );
                }
            }
            // Means grow over the season.
            let mean_len = |t: &NightTruth| t.genotypes.iter().filter_map(|g| g.length_cm.mean).sum::<f64>();
            assert!(mean_len(&traj[9]) > mean_len(&traj[4]));
        }
    }

    /// A night's render labels only the heads emerged by then, and those it labels are visible.
    #[test]
    fn a_night_renders_with_only_the_emerged_heads() {
        let (preset, seed) = (Preset::Tiny, 5);
        let mature = Scene::generate(preset, seed);
        // A night on which some, not all, heads are out.
        let night = (0..10u32)
            .find(|&n| {
                let k = mature.heads.iter().filter(|h| h.emergence_night <= n as f64).count();
                k * 3 >= mature.heads.len() && k < mature.heads.len()
            })
            .expect("a night with part of the heads out");
        let s = Scene::generate_night(preset, seed, night);
        let present: BTreeSet<u32> = s.heads.iter().map(|h| h.id).collect();
        let absent: BTreeSet<u32> =
            mature.heads.iter().map(|h| h.id).filter(|id| !present.contains(id)).collect();
        assert!(!absent.is_empty() && !present.is_empty());
        let view = rig::views(preset, &s.plot).into_iter().find(|v| v.name == "p2_c01").unwrap();
        let r = Renderer::new(&s).render(&view, seed);
        let labelled: BTreeSet<u32> = r.labels.iter().copied().filter(|&l| l != 0).collect();
        eprintln!(
            "night {night}: {} of {} heads out, {} labelled",
            present.len(),
            mature.heads.len(),
            labelled.len()
        );
        assert!(
            labelled.is_subset(&present),
            "labels of heads not yet emerged: {:?}",
            labelled.difference(&present)
        );
        assert!(
            labelled.len() * 2 >= present.len(),
            "only {} of {} emerged heads seen",
            labelled.len(),
            present.len()
        );
        assert_eq!(r.visibility.len(), s.heads.len());
        for v in &r.visibility {
            assert!(present.contains(&v.id));
            assert_eq!(v.visible_px > 0, labelled.contains(&v.id), "head {}", v.id);
            let px = r.labels.iter().filter(|&&l| l == v.id).count() as u64;
            assert_eq!(v.visible_px, px, "head {} visible pixels", v.id);
        }
        // The same view of the mature plot sees heads that are not out yet on this night.
        let rm = Renderer::new(&mature).render(&view, seed);
        assert!(rm.labels.iter().any(|l| absent.contains(l)));
    }
}
