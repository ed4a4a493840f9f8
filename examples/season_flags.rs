//! How often the season's `jump` flag catches a faulty night, and how often it flags a good one
//! (issue 20's figures; not run by CI):
//!
//! ```text
//! cargo run --release --example season_flags -- [SEEDS=20] [NIGHTS=12]
//! ```
//!
//! For `tiny` and `small` plots of seeds 100.. (never used to choose the thresholds, which were
//! set from the growth model's shape: heads emerge at 40 % of their size), each night's heads
//! are the simulator's true heads of that night "measured" with a seeded error: each head found
//! with probability 0.8, its length and width multiplied by 1 + N(0, 0.08) (volume by the
//! product, as length x width²). On one night of each season (not the first) every head of the
//! plot is read `f` times its size, f in {0.65, 0.8, 1.25, 1.5} (a fogged lens, a focus or
//! calibration fault, merged heads). Detection rate: faulty (row, trait) points flagged; false
//! alarms: good points flagged, per point judged; and the same per night (the night's own
//! `jump` flag).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use time::OffsetDateTime;
use wheat3dgs::phenotype::Trait;
use wheat3dgs::pipeline::season::{Flag, NightInput, NightResult, PlotSeason};
use wheat3dgs::pipeline::summary::{PlotSummary, Quality, SummaryInput};
use wheat3dgs::sim::{Preset, Scene};

fn night_summary(scene: &Scene, night: u32, factor: f64, rng: &mut ChaCha8Rng) -> PlotSummary {
    let noise = Normal::new(0.0, 0.08).expect("sd > 0");
    let mut heads = scene.head_records(&wheat3dgs::sim::scene::VisibilityTally::default());
    heads.retain(|_| rng.gen::<f64>() < 0.8);
    for h in heads.iter_mut() {
        let (el, ew) = (1.0 + noise.sample(rng), 1.0 + noise.sample(rng));
        h.length_cm = h.length_cm.map(|v| v * el * factor);
        h.width_cm = h.width_cm.map(|v| v * ew * factor);
        h.volume_cm3 = h.volume_cm3.map(|v| v * el * ew * ew * factor.powi(3));
    }
    let rows = wheat3dgs::phenotype::rows::row_summaries(&heads, Some(&scene.plot));
    let anova = wheat3dgs::phenotype::rows::anova_by_trait(&heads);
    PlotSummary::new(SummaryInput {
        rig_id: "rig",
        scan_id: &format!("n{night:02}"),
        plot_id: "p",
        captured_at: OffsetDateTime::UNIX_EPOCH + time::Duration::days(i64::from(night)),
        n_views: 36,
        rows: &rows,
        anova: &anova,
        quality: Quality::default(),
        warnings: vec![],
    })
    .expect("valid ids")
}

fn main() {
    let args: Vec<u32> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let seeds = args.first().copied().unwrap_or(20);
    let nights = args.get(1).copied().unwrap_or(12);
    println!("preset  fault  trait   detected        false alarms (good points flagged)");
    for preset in [Preset::Tiny, Preset::Small] {
        let scenes: Vec<Vec<Scene>> = (0..seeds)
            .map(|s| (0..nights).map(|n| Scene::generate_night(preset, 100 + u64::from(s), n)).collect())
            .collect();
        for factor in [0.65, 0.8, 1.25, 1.5] {
            let mut found = [0usize; 3];
            let mut faulty = [0usize; 3];
            let mut alarms = [0usize; 3];
            let mut judged = [0usize; 3];
            let (mut nights_found, mut night_alarms, mut nights_good) = (0usize, 0usize, 0usize);
            for (s, season_scenes) in scenes.iter().enumerate() {
                let mut rng = ChaCha8Rng::seed_from_u64(1000 + s as u64);
                let bad = rng.gen_range(1..nights);
                let inputs: Vec<NightInput> = season_scenes
                    .iter()
                    .enumerate()
                    .map(|(n, scene)| {
                        let f = if n as u32 == bad { factor } else { 1.0 };
                        NightInput {
                            scan_id: format!("n{n:02}"),
                            started_at: OffsetDateTime::UNIX_EPOCH + time::Duration::days(n as i64),
                            trigger: "schedule".into(),
                            result: NightResult::Measured(Box::new(night_summary(
                                scene, n as u32, f, &mut rng,
                            ))),
                        }
                    })
                    .collect();
                let season = PlotSeason::build("rig", "p", &inputs).expect("valid ids");
                for n in &season.nights {
                    let jump = n.flags.contains(&Flag::Jump);
                    if n.night == bad + 1 {
                        nights_found += usize::from(jump);
                    } else {
                        nights_good += 1;
                        night_alarms += usize::from(jump);
                    }
                }
                for (k, t) in Trait::ALL.into_iter().enumerate() {
                    for r in &season.rows {
                        for p in r.points(t) {
                            if p.expected.is_none() && !p.flags.contains(&Flag::Jump) {
                                continue; // not judged (first night, too few, heads emerging)
                            }
                            let jump = p.flags.contains(&Flag::Jump);
                            if p.night == bad + 1 {
                                faulty[k] += 1;
                                found[k] += usize::from(jump);
                            } else {
                                judged[k] += 1;
                                alarms[k] += usize::from(jump);
                            }
                        }
                    }
                }
            }
            for (k, t) in Trait::ALL.into_iter().enumerate() {
                println!(
                    "{:<7} {:<6} {:<7} {:>4}/{:<4} {:>5.1} %   {:>4}/{:<5} {:>5.2} %",
                    preset.to_string(),
                    factor,
                    t.column(),
                    found[k],
                    faulty[k],
                    100.0 * found[k] as f64 / faulty[k].max(1) as f64,
                    alarms[k],
                    judged[k],
                    100.0 * alarms[k] as f64 / judged[k].max(1) as f64
                );
            }
            println!(
                "{:<7} {:<6} nights  {:>4}/{:<4} {:>5.1} %   {:>4}/{:<5} {:>5.2} %",
                preset.to_string(),
                factor,
                nights_found,
                seeds,
                100.0 * nights_found as f64 / f64::from(seeds),
                night_alarms,
                nights_good,
                100.0 * night_alarms as f64 / nights_good.max(1) as f64
            );
        }
    }
}
