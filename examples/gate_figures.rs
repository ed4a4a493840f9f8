//! The capture quality gate's figures (issue 20): its metrics on clean simulated frames (what
//! the defaults of `[capture.quality]` were set from), its detection and false-alarm rates on
//! seeded injected faults, and the time it adds per position.
//!
//! ```sh
//! cargo run --example gate_figures -- calibrate 1,2,3,4      # clean frames of tiny and small
//! cargo run --example gate_figures -- evaluate 11,12,13 200  # faults, seeds not used above
//! cargo run --example gate_figures -- time                   # ms per position, tiny/small/plot
//! ```
//!
//! Frames are the simulator's renders of all 36 views of a plot; each camera's burst partner is
//! the same view rendered with another sensor-noise seed (a still scene: identical up to
//! noise). Faults are the mock camera's own (`wheat3dgs_hal::mock::image_faults`), one kind or
//! none per burst, drawn uniformly by a seeded ChaCha8: blur and exposure strike both frames of
//! the burst (they are camera states), wind displaces the first against the second. The focus
//! and level references are the medians of the 12 cameras fired together (clean frames), what
//! a first scan of a plot has.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use wheat3dgs::config::QualityConfig;
use wheat3dgs::daemon::gate::{
    frame_metrics, judge, median, BrightnessReference, FocusReference, FrameMetrics, ReferenceKind,
};
use wheat3dgs::sim::{render, rig, Preset, Scene};
use wheat3dgs_hal::mock::image_faults;
use wheat3dgs_hal::FrameData;

/// Mixed into the noise seed of a burst's second frame.
const PARTNER: u64 = 0x00b0_0057;

/// (position, camera, frame, burst partner) of every view of `preset` seed `seed`.
fn frames(preset: Preset, seed: u64) -> Vec<(u32, u32, image::RgbImage, image::RgbImage)> {
    let scene = Scene::generate(preset, seed);
    rig::views(preset, &scene.plot)
        .iter()
        .map(|v| (v.position, v.camera, render(&scene, v, seed).rgb, render(&scene, v, seed ^ PARTNER).rgb))
        .collect()
}

fn parse_seeds(s: Option<&String>, default: &[u64]) -> Vec<u64> {
    s.map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
}

fn calibrate(seeds: &[u64]) {
    println!(
        "preset seed  min focus ratio (vs cameras)  max |level| stops (vs cameras)  max clipped %  max dark %  max motion px  max noise DN"
    );
    for preset in [Preset::Tiny, Preset::Small] {
        for &seed in seeds {
            let all = frames(preset, seed);
            let metrics: Vec<(u32, FrameMetrics)> =
                all.iter().map(|(p, _, a, b)| (*p, frame_metrics(a, Some(b)))).collect();
            let (mut min_ratio, mut max_stops) = (f64::INFINITY, 0.0f64);
            for pos in 1..=3 {
                let at: Vec<&FrameMetrics> =
                    metrics.iter().filter(|(p, _)| *p == pos).map(|(_, m)| m).collect();
                let f: Vec<f64> = at.iter().map(|m| m.focus).collect();
                let med = median(&f).unwrap_or(1.0);
                for v in f {
                    min_ratio = min_ratio.min(v / med);
                }
                let b: Vec<f64> = at.iter().map(|m| m.brightness).collect();
                let med = median(&b).unwrap_or(1.0);
                for v in b {
                    max_stops = max_stops.max((v / med).log2().abs());
                }
            }
            let max = |g: fn(&FrameMetrics) -> f64| metrics.iter().map(|(_, m)| g(m)).fold(0.0, f64::max);
            println!(
                "{:6} {seed:4}  {min_ratio:.3}  {max_stops:.3}  {:.3}  {:.3}  {:.3}  {:.2}",
                preset.name(),
                max(|m| m.clipped) * 100.0,
                max(|m| m.dark) * 100.0,
                max(|m| m.motion_px.unwrap_or(0.0)),
                max(|m| m.noise_dn)
            );
        }
    }
}

#[derive(Default, Clone, Copy)]
struct Tally {
    faulty: u32,
    detected: u32,
    /// Detected with the reason of its own kind among the reasons.
    named: u32,
}

fn inject(rgb: &image::RgbImage, kind: usize, q: &Level, angle: f64) -> image::RgbImage {
    let mut f = FrameData::from_rgb_image(rgb.clone());
    match kind {
        0 => image_faults::blur(&mut f, q.blur_sigma),
        1 => image_faults::gain(&mut f, q.over_gain),
        2 => image_faults::gain(&mut f, q.under_gain),
        _ => image_faults::shift(&mut f, q.wind_px * angle.cos(), q.wind_px * angle.sin()),
    }
    f.to_rgb_image().unwrap_or_else(|_| rgb.clone())
}

struct Level {
    blur_sigma: f64,
    over_gain: f64,
    under_gain: f64,
    wind_px: f64,
}

const KINDS: [&str; 4] = ["blur", "overexposed", "underexposed", "wind"];

fn evaluate(seeds: &[u64], trials: u32) {
    let cfg = QualityConfig::default();
    let levels = [
        (
            "mock defaults (blur 2 px, gain 4 / 0.1, wind 2 px)",
            Level { blur_sigma: 2.0, over_gain: 4.0, under_gain: 0.1, wind_px: 2.0 },
        ),
        (
            "mild (blur 1 px, gain 2 / 0.25, wind 1 px)",
            Level { blur_sigma: 1.0, over_gain: 2.0, under_gain: 0.25, wind_px: 1.0 },
        ),
        (
            "slight (blur 0.6 px, gain 1.5 / 0.5, wind 0.5 px)",
            Level { blur_sigma: 0.6, over_gain: 1.5, under_gain: 0.5, wind_px: 0.5 },
        ),
    ];
    for (name, level) in &levels {
        for preset in [Preset::Tiny, Preset::Small] {
            let mut tally = [Tally::default(); 4];
            let (mut clean, mut false_alarms) = (0u32, 0u32);
            for &seed in seeds {
                let all = frames(preset, seed);
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4741_5445);
                for pos in 1..=3 {
                    let at: Vec<_> = all.iter().filter(|(p, ..)| *p == pos).collect();
                    let clean_metrics: Vec<FrameMetrics> =
                        at.iter().map(|(_, _, a, _)| frame_metrics(a, None)).collect();
                    let focus: Vec<f64> = clean_metrics.iter().map(|m| m.focus).collect();
                    let reference =
                        median(&focus).map(|f| FocusReference { kind: ReferenceKind::Cameras, focus: f });
                    let levels: Vec<f64> = clean_metrics.iter().map(|m| m.brightness).collect();
                    let level_reference = median(&levels)
                        .map(|brightness| BrightnessReference { kind: ReferenceKind::Cameras, brightness });
                    for _ in 0..trials / 3 {
                        let (_, _, a, b) = at[rng.gen_range(0..at.len())];
                        // One kind per burst, or none. Blur and exposure are camera states: both
                        // frames of the burst carry them; wind moves the canopy between them.
                        let kind = rng.gen_range(0..5usize);
                        let angle = rng.gen::<f64>() * std::f64::consts::TAU;
                        let (ia, ib) = match kind {
                            0..=2 => (inject(a, kind, level, angle), inject(b, kind, level, angle)),
                            3 => (inject(a, kind, level, angle), b.clone()),
                            _ => (a.clone(), b.clone()),
                        };
                        let reasons = judge(&frame_metrics(&ia, Some(&ib)), reference, level_reference, &cfg);
                        if kind == 4 {
                            clean += 1;
                            if !reasons.is_empty() {
                                false_alarms += 1;
                            }
                            continue;
                        }
                        tally[kind].faulty += 1;
                        if !reasons.is_empty() {
                            tally[kind].detected += 1;
                        }
                        if reasons.iter().any(|r| r.starts_with(KINDS[kind])) {
                            tally[kind].named += 1;
                        }
                    }
                }
            }
            println!("{} {name}, seeds {seeds:?}:", preset.name());
            for k in 0..4 {
                let t = tally[k];
                let rate = |x: u32| if t.faulty == 0 { 0.0 } else { f64::from(x) / f64::from(t.faulty) };
                println!(
                    "  {:12} frames {:4}  detected {:.3}  named as {:.3}",
                    KINDS[k],
                    t.faulty,
                    rate(t.detected),
                    rate(t.named)
                );
            }
            println!(
                "  clean bursts {clean}: false alarms {false_alarms} ({:.4})",
                if clean == 0 { 0.0 } else { f64::from(false_alarms) / f64::from(clean) }
            );
        }
    }
}

fn time() {
    for preset in [Preset::Tiny, Preset::Small, Preset::Plot] {
        let scene = Scene::generate(preset, 21);
        let views = rig::views(preset, &scene.plot);
        let v = &views[0];
        let (a, b) = (render(&scene, v, 21).rgb, render(&scene, v, 21 ^ PARTNER).rgb);
        let reps = 3;
        let t = Instant::now();
        for _ in 0..reps {
            // One position: 12 cameras, each frame with its burst partner.
            let m: Vec<FrameMetrics> = (0..12).map(|_| frame_metrics(&a, Some(&b))).collect();
            std::hint::black_box(m);
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / f64::from(reps);
        println!(
            "{:6} {}x{}: metrics of 12 bursts {ms:.1} ms per position (one thread)",
            preset.name(),
            a.width(),
            a.height()
        );
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("calibrate") => calibrate(&parse_seeds(args.get(2), &[1, 2, 3, 4])),
        Some("evaluate") => {
            let trials = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(300);
            evaluate(&parse_seeds(args.get(2), &[11, 12, 13]), trials)
        }
        Some("time") => time(),
        _ => eprintln!("usage: gate_figures calibrate [SEEDS] | evaluate [SEEDS] [TRIALS] | time"),
    }
}
