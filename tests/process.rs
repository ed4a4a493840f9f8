//! `wheatd process`: the whole pipeline on the simulator's `tiny` preset — every contract file
//! of the result folder (DESIGN.md §4), the summary schema, plausibility against ground truth,
//! resumability (a stage whose outputs are intact is not redone) and bad input.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use wheat3dgs::pipeline::{self, ProcessOptions, ProcessOutcome, Stage, StageStatus};
use wheat3dgs::publish::PlotSummary;
use wheat3dgs::sim::Preset;

#[path = "files/mod.rs"]
mod files;

/// Training steps of the test runs: short, so the whole pipeline runs in seconds.
const STEPS: u64 = 200;

fn tmp_root() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir().unwrap()).path()
}

/// The `tiny` dataset (seed 1), simulated once per test binary.
fn tiny() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let p = tmp_root().join("tiny");
        wheat3dgs::sim::write_dataset(Preset::Tiny, 1, &p).unwrap();
        p
    })
}

fn opts() -> ProcessOptions {
    let mut o = ProcessOptions::new(STEPS, 1);
    o.scan_id = Some("scan-1".into());
    o.captured_at = Some(time::macros::datetime!(2026-06-01 22:00 UTC));
    o.rig_id = "test-rig".into();
    o
}

/// One full run on `tiny` (shared by the tests that only read it) into `result`.
fn first_run() -> &'static (PathBuf, ProcessOutcome) {
    static R: OnceLock<(PathBuf, ProcessOutcome)> = OnceLock::new();
    R.get_or_init(|| {
        let out = tmp_root().join("result");
        let o = pipeline::process(tiny(), &out, &opts()).unwrap();
        (out, o)
    })
}

fn statuses(o: &ProcessOutcome) -> Vec<(Stage, StageStatus)> {
    o.stages.iter().map(|s| (s.stage, s.status)).collect()
}

#[test]
fn process_on_tiny_writes_every_contract_file() {
    let (out, o) = first_run();
    assert!(o.stages.iter().all(|s| s.status == StageStatus::Ran), "{:?}", statuses(o));
    assert_eq!(o.stages.len(), Stage::ALL.len());
    for f in [
        "gaussians.ply",
        "heads.csv",
        "rows.csv",
        "summary.json",
        "metrics.json",
        "report.html",
        "masks.coco.json",
        "instance_masks.coco.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // heads/<id>.ply: one per head of heads.csv.
    let heads = wheat3dgs::store::heads::read_heads_csv(out.join("heads.csv")).unwrap();
    for h in &heads {
        assert!(out.join("heads").join(format!("{}.ply", h.id)).is_file(), "head {} cloud", h.id);
        assert!(h.n_views >= 1, "head {} has n_views {}", h.id, h.n_views);
    }
    let n_ply = std::fs::read_dir(out.join("heads")).unwrap().count();
    assert_eq!(n_ply, heads.len());
    // gaussians.ply carries the instance labels.
    let ply = wheat3dgs::splat::ply::load_ply(out.join("gaussians.ply")).unwrap();
    let inst = ply.instances.expect("instance property");
    assert_eq!(inst.labels.len(), ply.gaussians.len());
    assert_eq!(inst.labels.iter().any(|&l| l != 0), !heads.is_empty());

    // summary.json parses with the schema and matches what process returned.
    let s = PlotSummary::from_json(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s, o.summary);
    assert_eq!(s.schema, "wheat3dgs.plot-summary/1");
    assert_eq!(s.msg_id, format!("test-rig:scan-1:{}", s.plot_id));
    assert_eq!(s.scan_id, "scan-1");
    assert_eq!(s.n_views, 36);
    assert_eq!(s.quality.views_used, 30);
    assert!(s.quality.psnr.is_some_and(|p| p > 15.0), "PSNR {:?}", s.quality.psnr);
    let plot = wheat3dgs::store::plot::PlotInfo::read(tiny().join("plot.json")).unwrap();
    assert_eq!(s.rows.len(), plot.rows.len(), "every row of plot.json is listed");
    assert_eq!(s.n_heads, heads.iter().filter(|h| h.length_cm.is_some()).count());

    // metrics.json: NVS on the six held-out views, every stage before it timed.
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["schema"], "wheat3dgs.metrics/1");
    assert_eq!(m["nvs"]["views"].as_array().unwrap().len(), 6);
    assert_eq!(m["nvs"]["eval_split"], "rig cameras 11 and 12 at every position");
    let stages: Vec<&str> =
        m["timings"].as_array().unwrap().iter().map(|t| t["stage"].as_str().unwrap()).collect();
    assert_eq!(stages, ["detect", "train", "segment", "traits", "summary"]);
    assert!(m["accuracy"]["traits"]["traits"].as_array().is_some_and(|t| t.len() == 3));
}

/// Plausibility against the simulator's ground truth. Measured on `tiny` seed 1 with 200 CPU
/// steps (8 300 Gaussians, held-out PSNR 26.0 dB): the classical detector finds 209 instances
/// in 36 views of 160 x 121 px (85 true positives against gt/masks), and the 3D stage finds no
/// head — even from the ground-truth masks (`--gt-masks`): a model this short does not
/// reconstruct heads a few pixels wide. Trait accuracy is therefore measured on `small` with
/// longer training (the figures in the report), not here; this test checks that the
/// accuracy section is computed against the right ground truth and that the counts agree
/// with each other.
#[test]
fn heads_and_accuracy_are_consistent_with_ground_truth() {
    let (_, o) = first_run();
    let a = o.metrics.accuracy.as_ref().expect("simulated dataset: accuracy against gt");
    eprintln!(
        "heads {} (gt {}, {:?} seen), matched {}; detection {:?}",
        a.heads,
        a.gt_heads,
        a.gt_heads_seen,
        a.traits.pairs.len(),
        a.detection
    );
    let gt = wheat3dgs::store::heads::read_heads_csv(tiny().join("gt/heads.csv")).unwrap();
    assert_eq!(a.gt_heads, gt.len());
    assert!(a.gt_heads_seen.is_some_and(|s| s >= 1 && s as usize <= gt.len()));
    assert!(a.heads <= a.gt_heads, "{} heads for {} in gt", a.heads, a.gt_heads);
    assert_eq!(a.traits.n_reference, gt.len());
    assert_eq!(a.traits.n_estimate, a.heads);
    assert_eq!(a.traits.pairs.len() + a.traits.unmatched_reference_ids.len(), gt.len());
    // The detector was scored against gt/masks and found some true heads.
    let d = a.detection.as_ref().expect("detector scored against gt/masks");
    assert!(d.tp > 0, "{d:?}");
    // The held-out masks were evaluated (six held-out views with ground truth).
    let m = a.masks.as_ref().unwrap_or_else(|| panic!("{:?}", a.masks_error));
    assert_eq!(m.views.len(), 6);
    // Lengths of matched heads, when there are any, are within a factor of two of the truth.
    let len = a.traits.traits.iter().find(|t| t.trait_.column() == "length_cm").unwrap();
    if let Some(mape) = len.all.per_instance.mape {
        assert!(mape < 100.0, "length MAPE {mape} %");
    }
    // The summary says when no head was found.
    let warned = o.summary.warnings.iter().any(|w| w.contains("no wheat heads"));
    assert_eq!(warned, a.heads == 0, "{:?}", o.summary.warnings);
}

#[test]
fn report_is_one_self_contained_page_embedding_the_pngs_it_writes() {
    use base64::Engine as _;
    let (out, _) = first_run();
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.starts_with("<!DOCTYPE html>") && html.trim_end().ends_with("</html>"));
    assert!(!html.contains("href=") && !html.contains("http"), "no link leaves the page");
    let srcs: Vec<&str> = html.split("src=\"").skip(1).map(|s| s.split('"').next().unwrap()).collect();
    let embedded: Vec<Vec<u8>> = srcs
        .iter()
        .map(|s| {
            let b64 =
                s.strip_prefix("data:image/png;base64,").unwrap_or_else(|| panic!("not embedded: {s:.60}"));
            base64::engine::general_purpose::STANDARD.decode(b64).unwrap()
        })
        .collect();
    for want in ["report-rows.png", "report-gt.png", "report-timings.png", "report-heldout-p1_c11.png"] {
        let bytes = std::fs::read(out.join(want)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{want}");
        image::load_from_memory(&bytes).unwrap();
        assert!(embedded.contains(&bytes), "{want} is not the image embedded in the page");
    }
    // What a breeder reads: genotypes, units, p-values, a zone on the capture time.
    for label in ["length (cm)", "volume (cm³)", "genotype", "UTC"] {
        assert!(html.contains(label), "{label} missing");
    }
    // Each trait's ANOVA row shows a p-value or says why there is none.
    let anova =
        html.split("ANOVA across rows").nth(1).and_then(|t| t.split("</table>").next()).expect("ANOVA table");
    for t in ["length (cm)", "width (cm)", "volume (cm³)"] {
        let row =
            anova.split(&format!("<td>{t}</td>")).nth(1).and_then(|r| r.split("</tr>").next()).expect(t);
        assert!(
            row.contains("p &lt; 0.001") || row.contains("p = ") || row.contains("not computable: "),
            "{t}: {row}"
        );
    }
}

#[test]
fn a_downscaled_run_works_scaled_and_writes_full_resolution_files() {
    use wheat3dgs::geometry::Resolution;
    use wheat3dgs::store::masks::ViewMasks;
    let out = tmp_root().join("half");
    let mut o = opts();
    // 160 x 121 -> 128 x 97: heads in `tiny` are few pixels across, and the classical detector
    // (thresholds in pixels) still finds some at this size, not at half of it.
    o.resolution = Resolution::new(1.25, None).unwrap();
    let r = pipeline::process(tiny(), &out, &o).unwrap();
    let ds = wheat3dgs::store::dataset::Dataset::open(tiny()).unwrap();
    let k = ds.views[0].intrinsics;
    // The scale is in metrics.json (train's and the pipeline's).
    let res = &r.metrics.train.resolution;
    assert_eq!(res.native, [k.width, k.height]);
    assert_eq!(
        res.working,
        [(k.width as f64 / 1.25).round() as u32, (k.height as f64 / 1.25).round() as u32]
    );
    assert!((res.scale - 0.8).abs() < 0.01 && res.rule == "downscaled 1.25x", "{res:?}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["train"]["resolution"]["downscale"], 1.25);
    // Renders are at the working size; every mask file at the cameras' own.
    let render = image::open(out.join("train/renders/p1_c11.png")).unwrap();
    assert_eq!([render.width(), render.height()], res.working);
    let mut n = 0;
    for dir in ["masks", "instance_masks"] {
        for e in std::fs::read_dir(out.join(dir)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "json") {
                let vm = ViewMasks::read(&p).unwrap();
                assert_eq!((vm.width, vm.height), (k.width, k.height), "{}", p.display());
                n += 1;
            }
        }
    }
    assert!(n > ds.views.len(), "{n} mask files");
    let coco: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("masks.coco.json")).unwrap()).unwrap();
    assert!(coco["images"]
        .as_array()
        .unwrap()
        .iter()
        .all(|i| i["width"] == k.width && i["height"] == k.height));
    // The files map back onto what the stages worked with: each detection, taken to the
    // working size and back, keeps its outline (IoU with itself >= 0.7 for masks of 20 pixels
    // or more; a 1.25 factor aliases the smallest).
    let work = wheat3dgs::store::dataset::Dataset::open(tiny()).unwrap().with_resolution(o.resolution);
    let mut checked = 0;
    for v in &work.views {
        let native = ViewMasks::read(out.join("masks").join(format!("{}.json", v.name))).unwrap();
        let again = work.masks_to_working(&native).unwrap();
        assert_eq!((again.width, again.height), (v.intrinsics.width, v.intrinsics.height));
        let back = work.masks_to_native(&again).unwrap();
        for (a, b) in native.instances.iter().zip(&back.instances) {
            if a.area >= 20 {
                let iou = a.segmentation.iou(&b.segmentation).unwrap();
                assert!(iou >= 0.7, "{} instance {}: IoU {iou} after the round trip", v.name, a.id);
                checked += 1;
            }
        }
    }
    assert!(checked > 0, "the detector found heads at the working size");
    let (_, full) = first_run();
    assert!(r.summary.quality.psnr.is_some() && full.summary.quality.psnr.is_some());
    // Another resolution is another input: detection and training are redone, not reused.
    o.resolution = Resolution::FULL;
    let again = pipeline::process(tiny(), &out, &o).unwrap();
    assert!(again.stages.iter().all(|s| s.status == StageStatus::Ran), "{:?}", statuses(&again));
    assert_eq!(again.metrics.train.resolution.working, [k.width, k.height]);
}

#[test]
fn rerun_redoes_only_the_stage_whose_output_was_deleted() {
    let (out, _) = first_run();
    let copy = tmp_root().join("resume");
    files::copy_dir(out, &copy);
    let heads_before = std::fs::read(copy.join("heads.csv")).unwrap();
    let summary_before = std::fs::read(copy.join("summary.json")).unwrap();

    // Nothing changed: nothing is redone.
    let o = pipeline::process(tiny(), &copy, &opts()).unwrap();
    assert!(o.stages.iter().all(|s| s.status == StageStatus::Reused), "{:?}", statuses(&o));

    // heads.csv deleted: only the trait stage runs; it writes the same bytes, so the stages
    // after it (whose inputs are its outputs' checksums) are kept.
    std::fs::remove_file(copy.join("heads.csv")).unwrap();
    let o = pipeline::process(tiny(), &copy, &opts()).unwrap();
    let ran: Vec<Stage> = o.stages.iter().filter(|s| s.status == StageStatus::Ran).map(|s| s.stage).collect();
    assert_eq!(ran, [Stage::Traits], "{:?}", statuses(&o));
    assert_eq!(std::fs::read(copy.join("heads.csv")).unwrap(), heads_before, "deterministic traits");

    // A truncated report figure (a crash mid-write of a non-atomic writer): only the report.
    std::fs::write(copy.join("report-rows.png"), b"").unwrap();
    let o = pipeline::process(tiny(), &copy, &opts()).unwrap();
    let ran: Vec<Stage> = o.stages.iter().filter(|s| s.status == StageStatus::Ran).map(|s| s.stage).collect();
    assert_eq!(ran, [Stage::Report], "{:?}", statuses(&o));

    // A different scan id changes the summary's inputs: summary, metrics and report are redone.
    let mut other = opts();
    other.scan_id = Some("scan-2".into());
    let o = pipeline::process(tiny(), &copy, &other).unwrap();
    let ran: Vec<Stage> = o.stages.iter().filter(|s| s.status == StageStatus::Ran).map(|s| s.stage).collect();
    assert_eq!(ran, [Stage::Summary, Stage::Evaluate, Stage::Report], "{:?}", statuses(&o));
    assert_eq!(o.summary.scan_id, "scan-2");
    assert_ne!(std::fs::read(copy.join("summary.json")).unwrap(), summary_before);
}

/// Guards issue 18 (5): `process` only reads its input; its detections go into its own result
/// folder, so two results of one dataset (different detector settings) never see each other's
/// masks, and training and segmentation read the result's masks.
#[test]
fn process_never_writes_into_its_input_and_results_keep_their_own_masks() {
    let ds = tmp_root().join("read-only-input");
    wheat3dgs::sim::write_dataset(Preset::Tiny, 1, &ds).unwrap();
    let before = files::tree(&ds);
    let mut a = opts();
    a.train.steps = 20;
    let out_a = tmp_root().join("own-masks-a");
    pipeline::process(&ds, &out_a, &a).unwrap();
    assert_eq!(files::tree(&ds), before, "the dataset is unchanged");
    let dataset = wheat3dgs::store::dataset::Dataset::open(&ds).unwrap();
    for v in &dataset.views {
        assert!(out_a.join("masks").join(format!("{}.json", v.name)).is_file(), "{} detected", v.name);
    }
    let masks_a = files::tree(&out_a.join("masks"));
    // Another result with a stricter detector: its own masks, A's untouched, the input too.
    let mut b = a.clone();
    b.perceive.classical.min_score = 0.9;
    let out_b = tmp_root().join("own-masks-b");
    pipeline::process(&ds, &out_b, &b).unwrap();
    assert_eq!(files::tree(&ds), before, "the dataset is unchanged");
    assert_eq!(files::tree(&out_a.join("masks")), masks_a, "result A's masks are its own");
    assert_ne!(files::tree(&out_b.join("masks")), masks_a, "result B detected with its own settings");
    // A rerun of A finds its detections current and redoes nothing.
    let o = pipeline::process(&ds, &out_a, &a).unwrap();
    assert!(o.stages.iter().all(|s| s.status == StageStatus::Reused), "{:?}", statuses(&o));
}

#[test]
fn same_seed_gives_the_same_result_bytes() {
    let (out, _) = first_run();
    let again = tmp_root().join("again");
    let mut o = opts();
    o.force = true;
    pipeline::process(tiny(), &again, &o).unwrap();
    for f in ["gaussians.ply", "heads.csv", "rows.csv", "summary.json", "segmentation.csv"] {
        assert!(std::fs::read(out.join(f)).unwrap() == std::fs::read(again.join(f)).unwrap(), "{f} differs");
    }
}

/// The Vulkan device lost mid-training (injected through `WHEAT3DGS_VK_FAULT` into `wheatd
/// process --backend vulkan` on lavapipe): the plot is trained again from the start on the
/// CPU, and since the CPU backend is deterministic the result is the CPU run's byte for byte;
/// the summary carries a warning and `gpu_fallback`, metrics.json says the CPU trained.
#[test]
fn a_vulkan_device_lost_mid_training_retrains_the_plot_on_the_cpu_to_the_same_result() {
    if std::env::var("WHEAT_SKIP_VULKAN").as_deref() == Ok("1") {
        eprintln!("note: WHEAT_SKIP_VULKAN=1, skipping this Vulkan test");
        return;
    }
    let (cpu, cpu_outcome) = first_run();
    let out = tmp_root().join("device-lost");
    let o = Command::new(env!("CARGO_BIN_EXE_wheatd"))
        .args(["process", tiny().to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--steps", &STEPS.to_string(), "--seed", "1", "--backend", "vulkan", "-q"])
        .args(["--scan-id", "scan-1", "--rig-id", "test-rig", "--captured-at", "2026-06-01T22:00:00Z"])
        .env("WHEAT3DGS_VK_FAULT", "device_lost_after_submits:40")
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    // The one error line of the loss, then nothing else at level error.
    let lines: Vec<&str> = err.lines().filter(|l| l.contains("ERROR")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(
        lines[0].contains("ERROR_DEVICE_LOST")
            && lines[0].contains("training again from the start on the CPU backend"),
        "{err}"
    );
    for f in ["train/gaussians.ply", "gaussians.ply", "heads.csv", "rows.csv"] {
        assert!(
            std::fs::read(cpu.join(f)).unwrap() == std::fs::read(out.join(f)).unwrap(),
            "{f} differs from the CPU run's"
        );
    }
    let s = PlotSummary::read(out.join("summary.json")).unwrap();
    let f = s.gpu_fallback.as_ref().expect("summary.gpu_fallback");
    assert!(f.device.contains("llvmpipe") && f.step >= 1 && f.error.contains("ERROR_DEVICE_LOST"), "{f:?}");
    let want = format!(
        "Vulkan device {:?} lost at step {}: the plot was trained again on the cpu backend",
        f.device, f.step
    );
    assert_eq!(s.warnings.iter().filter(|w| **w == want).count(), 1, "{:?}", s.warnings);
    assert_eq!(
        (s.rows.clone(), s.quality.clone()),
        (cpu_outcome.summary.rows.clone(), cpu_outcome.summary.quality.clone())
    );
    let msg = s.gpu_fallback_message().unwrap();
    assert!(
        msg.starts_with("scan scan-1 of plot sim-tiny-1: Vulkan device")
            && msg.contains("trained again on the CPU"),
        "{msg}"
    );
    // The CPU run's summary has neither.
    assert!(
        cpu_outcome.summary.gpu_fallback.is_none() && cpu_outcome.summary.gpu_fallback_message().is_none()
    );
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(
        (&m["train"]["backend"], &m["train"]["device"]),
        (&"cpu".into(), &serde_json::Value::Null),
        "{m}"
    );
    assert_eq!(m["train"]["gpu_fallback"]["device"].as_str(), Some(f.device.as_str()), "{m}");
    assert!(!std::fs::read_to_string(cpu.join("summary.json")).unwrap().contains("gpu_fallback"));
}

fn wheatd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wheatd")).args(args).env("RUST_LOG", "error").output().unwrap()
}

#[test]
fn bad_datasets_and_flags_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope");
    let e = pipeline::process(&missing, &dir.path().join("r"), &opts()).unwrap_err().to_string();
    assert!(e.starts_with("dataset: ") && e.contains("nope") && e.contains("does not exist"), "{e}");
    // A folder without a camera model.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(empty.join("images")).unwrap();
    let e = pipeline::process(&empty, &dir.path().join("r"), &opts()).unwrap_err().to_string();
    assert!(e.contains("sparse/0"), "{e}");

    let o = wheatd(&["process", missing.to_str().unwrap(), "--out", dir.path().join("r").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("error: ") && err.contains("nope"), "{err}");

    let o = wheatd(&["process", missing.to_str().unwrap(), "--out", "x", "--backend", "metal"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--backend") && err.contains("metal"), "{err}");
}
