//! What `wheatd process` needs beyond [`super::process`]: turning its flags (and an optional
//! config file's `[pipeline]` table) into [`ProcessOptions`], and the lines it prints.

use std::path::{Path, PathBuf};

use time::OffsetDateTime;

use super::{PipelineError, ProcessOptions, ProcessOutcome, StageStatus};
use crate::config::PipelineConfig;
use wheat3dgs_splat::train::BackendKind;

/// The flags of `wheatd process` (all optional; flags override the config file). The binary
/// flattens them into its `process` subcommand, so the help texts below are the CLI's.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ProcessArgs {
    /// TOML file whose [pipeline] table (and rig.id) gives the settings; flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Training steps (default: the config's pipeline.steps, 7000 when it has none; without
    /// --config 2000, short enough for the CPU backend used then; the reference trains 15000).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Training backend: `auto` (a GPU if the machine has one, else cpu; lavapipe counts as
    /// none), `cpu` or `vulkan` (any Vulkan device, lavapipe included). Default: the config's
    /// pipeline.splat_backend, else auto.
    #[arg(long)]
    pub backend: Option<String>,
    /// Vulkan device of the vulkan and auto backends (an error with cpu): `auto` (the default;
    /// prefers a discrete GPU), an index or a name substring (with auto it must be a GPU).
    #[arg(long)]
    pub device: Option<String>,
    /// Hard cap on the number of Gaussians.
    #[arg(long)]
    pub max_gaussians: Option<usize>,
    /// Seed of every stage (default: the config's pipeline.seed, else 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// 2D detector: classical or yolov5-onnx (models from the config's [pipeline.perceive]).
    #[arg(long)]
    pub detector: Option<String>,
    /// Keep the dataset's masks when every training view has some.
    #[arg(long)]
    pub reuse_masks: bool,
    /// Segment from the simulator's gt/masks (isolates the detector; simulated datasets only).
    #[arg(long)]
    pub gt_masks: bool,
    /// Hold out one view in N (by name, starting with the first) for evaluation, as Brush and
    /// gsplat do (`pipeline.eval_every`). Default: cameras 11 and 12 of every rig position for
    /// rig view names (`p<pos>_c<cam>`), else one view in 8.
    #[arg(long)]
    pub eval_every: Option<u32>,
    /// Redo every stage.
    #[arg(long)]
    pub force: bool,
    /// Rig id of the summary's msg_id (default: the config's rig.id, else "local").
    #[arg(long)]
    pub rig_id: Option<String>,
    /// Scan id (default: the dataset folder's name).
    #[arg(long)]
    pub scan_id: Option<String>,
    /// Capture time, RFC 3339 (default: the newest image's modification time).
    #[arg(long)]
    pub captured_at: Option<String>,
    /// The scan's `job.json` (`wheat3dgs.process-job/1`, what the daemon writes for a cluster
    /// job): rig and scan ids, capture time, missing cameras, rejected frames, warnings and the
    /// result version of a reprocessing run.
    #[arg(long, conflicts_with_all = ["rig_id", "scan_id", "captured_at"])]
    pub job: Option<PathBuf>,
    #[command(flatten)]
    pub resolution: ResolutionArgs,
}

/// `--downscale F` and `--max-resolution PX`, shared by `train`, `detect` and `process`.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ResolutionArgs {
    /// Work at the cameras' resolution divided by F (e.g. 4 for the rig's 12 MP frames):
    /// images are scaled once when read; masks and results are written at full resolution,
    /// and the scale goes into metrics.json (`pipeline.downscale`; default 1).
    #[arg(long, value_name = "F")]
    pub downscale: Option<f64>,
    /// Work with at most PX pixels on an image's longer side, as Brush's --max-resolution
    /// (`pipeline.max_resolution`; default: no limit). With --downscale, the stronger applies.
    #[arg(long, value_name = "PX")]
    pub max_resolution: Option<u32>,
}

impl ResolutionArgs {
    /// The resolution these flags ask for over `base` (a config's); errors name the flag.
    pub fn resolve(
        &self,
        base: wheat3dgs_core::geometry::Resolution,
    ) -> Result<wheat3dgs_core::geometry::Resolution, String> {
        let downscale = self.downscale.unwrap_or(base.downscale);
        let max_side = self.max_resolution.or(base.max_side);
        wheat3dgs_core::geometry::Resolution::new(downscale, max_side).map_err(|e| {
            let flag = if self.downscale.is_some() && !(downscale.is_finite() && downscale >= 1.0) {
                "--downscale"
            } else {
                "--max-resolution"
            };
            format!("{flag}: {e}")
        })
    }
}

fn opt_err(msg: String) -> PipelineError {
    PipelineError::Options(msg)
}

/// Reads the `[pipeline]` table (and `rig.id`) of a TOML file; errors name the file and key path.
pub fn read_pipeline_table(path: &Path) -> Result<(PipelineConfig, Option<String>), PipelineError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| opt_err(format!("{}: cannot read: {e}", path.display())))?;
    let table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| opt_err(format!("{}: {}", path.display(), one_line(&e))))?;
    let rig_id = table.get("rig").and_then(|r| r.get("id")).and_then(|v| v.as_str()).map(str::to_string);
    let Some(p) = table.get("pipeline") else {
        return Err(opt_err(format!("{}: expected a [pipeline] table, found none", path.display())));
    };
    let p: PipelineConfig = serde_path_to_error::deserialize(p.clone()).map_err(|e| {
        let key = e.path().to_string();
        opt_err(format!("{}: pipeline.{key}: {}", path.display(), one_line(e.inner())))
    })?;
    Ok((p, rig_id))
}

fn one_line(e: &impl std::fmt::Display) -> String {
    e.to_string().lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join("; ")
}

/// The options the flags ask for. Errors are usage errors (exit code 2).
pub fn options_from_args(a: &ProcessArgs) -> Result<ProcessOptions, PipelineError> {
    let mut o = match &a.config {
        Some(path) => {
            let (p, rig_id) = read_pipeline_table(path)?;
            let mut o = ProcessOptions::from_pipeline_config(&p)
                .map_err(|e| opt_err(format!("{}: {e}", path.display())))?;
            if let Some(r) = rig_id {
                o.rig_id = r;
            }
            o
        }
        // Without a config: 2000 steps on a GPU if there is one, else the CPU reference.
        None => ProcessOptions { backend: BackendKind::Auto, ..ProcessOptions::new(2000, 0) },
    };
    if let Some(s) = a.seed {
        o.seed = s;
        o.train.seed = s;
        o.segment.associate.seed = s;
    }
    if let Some(steps) = a.steps {
        if steps == 0 {
            return Err(opt_err("--steps must be at least 1".into()));
        }
        // Only the schedule follows the step count: the config's loss weighting
        // (`head_weight`, `masks/weight/`), initialisation and budget stay.
        o.train = o.train.with_steps(steps);
    }
    if let Some(b) = &a.backend {
        o.backend =
            b.parse().map_err(|e: wheat3dgs_splat::train::TrainError| opt_err(format!("--backend: {e}")))?;
    }
    if let Some(d) = &a.device {
        if o.backend == BackendKind::Cpu {
            return Err(opt_err("--device applies to the vulkan backend; --backend cpu was chosen".into()));
        }
        o.device = d.parse().unwrap_or_else(|e: std::convert::Infallible| match e {});
    }
    if let Some(m) = a.max_gaussians {
        if m == 0 {
            return Err(opt_err("--max-gaussians must be at least 1".into()));
        }
        o.train.max_gaussians = Some(m);
    }
    if let Some(d) = &a.detector {
        o.perceive.detector = d.parse().map_err(|e: String| opt_err(format!("--detector: {e}")))?;
    }
    o.reuse_masks |= a.reuse_masks;
    if a.gt_masks {
        o.segment.masks = wheat3dgs_segment3d::MaskSource::GroundTruth;
    }
    if let Some(n) = a.eval_every {
        o.eval_split = Some(
            wheat3dgs_core::geometry::EvalSplit::every(n)
                .map_err(|e| opt_err(format!("--eval-every: {e}")))?,
        );
    }
    o.resolution = a.resolution.resolve(o.resolution).map_err(opt_err)?;
    o.force = a.force;
    if let Some(r) = &a.rig_id {
        o.rig_id = r.clone();
    }
    if let Some(s) = &a.scan_id {
        wheat3dgs_core::ids::check_id("--scan-id", s).map_err(|e| opt_err(e.to_string()))?;
        o.scan_id = Some(s.clone());
    }
    if let Some(j) = &a.job {
        super::job::JobFile::read(j)?.apply(&mut o);
    }
    wheat3dgs_core::ids::check_id("rig id", &o.rig_id).map_err(|e| opt_err(e.to_string()))?;
    if let Some(t) = &a.captured_at {
        let t = OffsetDateTime::parse(t, &time::format_description::well_known::Rfc3339).map_err(|e| {
            opt_err(format!("--captured-at: expected RFC 3339 (2026-06-01T22:00:00Z), found {t:?}: {e}"))
        })?;
        o.captured_at = Some(t);
    }
    Ok(o)
}

/// The lines `wheatd process` prints for an outcome.
pub fn outcome_lines(o: &ProcessOutcome) -> Vec<String> {
    let mut v = Vec::new();
    for s in &o.stages {
        v.push(match s.status {
            StageStatus::Ran => format!("  {:<9} {:>8.2} s", s.stage.name(), s.seconds),
            StageStatus::Reused => {
                format!("  {:<9}   (kept: outputs current, {:.2} s when made)", s.stage.name(), s.seconds)
            }
        });
    }
    let s = &o.summary;
    let f = |x: Option<f64>, d: usize| x.map_or_else(|| "n/a".to_string(), |x| format!("{x:.d$}"));
    v.push(format!(
        "{}: plot {}, {} heads measured in {} rows; held-out PSNR {} dB, SSIM {}; total {:.1} s",
        o.result_dir.display(),
        s.plot_id,
        s.n_heads,
        s.rows.len(),
        f(s.quality.psnr, 2),
        f(s.quality.ssim, 3),
        o.metrics.total_s
    ));
    let nvs = &o.metrics.nvs;
    let held: Vec<&str> = nvs.views.iter().map(|v| v.view.as_str()).collect();
    v.push(format!("held out ({}): {}", nvs.eval_split, held.join(" ")));
    if let Some(a) = &o.metrics.accuracy {
        v.push(format!(
            "against ground truth: {} heads estimated, {} in gt ({} visible), {} matched within {} cm",
            a.heads,
            a.gt_heads,
            a.gt_heads_seen.map_or_else(|| "?".into(), |n| n.to_string()),
            a.traits.pairs.len(),
            super::metrics::MATCH_TOLERANCE_M * 100.0
        ));
        for t in &a.traits.traits {
            let m = &t.all.per_instance;
            v.push(format!(
                "  {:<11} n={:<4} rho={:<6} MAPE={}%  (per row: rho={}, MAPE={}%)",
                t.trait_.column(),
                m.n,
                f(m.rho, 3),
                f(m.mape, 1),
                f(t.all.per_row.rho, 3),
                f(t.all.per_row.mape, 1)
            ));
        }
        if let Some(m) = &a.masks {
            v.push(format!(
                "  held-out masks: pixel IoU {:.3}, instance precision {:.3} recall {:.3}",
                m.pixel.iou, m.instances.precision, m.instances.recall
            ));
        }
    }
    for w in &s.warnings {
        v.push(format!("warning: {w}"));
    }
    v.push(format!("report: {}", o.result_dir.join("report.html").display()));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_flags_are_one_line_errors_naming_the_flag() {
        let cases: [(ProcessArgs, &str); 5] = [
            (ProcessArgs { steps: Some(0), ..Default::default() }, "--steps"),
            (ProcessArgs { backend: Some("metal".into()), ..Default::default() }, "--backend"),
            (ProcessArgs { detector: Some("yolo9".into()), ..Default::default() }, "--detector"),
            (ProcessArgs { captured_at: Some("yesterday".into()), ..Default::default() }, "--captured-at"),
            (ProcessArgs { scan_id: Some("a/b".into()), ..Default::default() }, "--scan-id"),
        ];
        for (a, want) in cases {
            let e = options_from_args(&a).unwrap_err().to_string();
            assert!(e.contains(want) && !e.contains('\n'), "{e}");
        }
    }

    /// `auto` is the backend without a config, of a config without `splat_backend`, and
    /// parses from both; `--device` goes with auto and vulkan, not with cpu.
    #[test]
    fn the_default_backend_is_auto_and_takes_a_device() {
        assert_eq!(options_from_args(&ProcessArgs::default()).unwrap().backend, BackendKind::Auto);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        for (table, want) in [
            ("[pipeline]\nsteps = 10\n", BackendKind::Auto),
            ("[pipeline]\nsplat_backend = \"auto\"\n", BackendKind::Auto),
            ("[pipeline]\nsplat_backend = \"vulkan\"\n", BackendKind::Vulkan),
            ("[pipeline]\nsplat_backend = \"cpu\"\n", BackendKind::Cpu),
        ] {
            std::fs::write(&p, table).unwrap();
            let o =
                options_from_args(&ProcessArgs { config: Some(p.clone()), ..Default::default() }).unwrap();
            assert_eq!(o.backend, want, "{table}");
        }
        let with = |backend: &str| ProcessArgs {
            backend: Some(backend.into()),
            device: Some("1".into()),
            ..Default::default()
        };
        let dev = wheat3dgs_splat::vulkan::DeviceSelector::Index(1);
        assert_eq!(options_from_args(&with("auto")).unwrap().device, dev);
        assert_eq!(options_from_args(&with("vulkan")).unwrap().device, dev);
        assert!(options_from_args(&with("cpu")).unwrap_err().to_string().starts_with("--device applies"));
    }

    /// Regression: `--steps` rebuilt the training config from the reference, so every run
    /// given a step count trained unweighted (`head_weight` 1) whatever the config said.
    #[test]
    fn steps_flag_keeps_the_configs_loss_weighting_and_initialisation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[pipeline]\nsteps = 7000\nhead_weight = 2.5\ninit_without_points = \"random\"\n")
            .unwrap();
        let base = options_from_args(&ProcessArgs { config: Some(p.clone()), ..Default::default() }).unwrap();
        let short =
            options_from_args(&ProcessArgs { config: Some(p), steps: Some(2000), ..Default::default() })
                .unwrap();
        assert_eq!((base.train.head_weight, short.train.head_weight), (2.5, 2.5));
        assert_eq!(short.train.no_points_init, base.train.no_points_init);
        assert_eq!(short.train.weight_masks, base.train.weight_masks);
        let want = wheat3dgs_splat::train::TrainConfig::for_steps(2000);
        assert_eq!((short.train.steps, short.train.densify.until_step), (2000, want.densify.until_step));
        assert_eq!(short.train.sh_degree_interval, want.sh_degree_interval);
        // Without a config the default weighting stays too.
        let o = options_from_args(&ProcessArgs { steps: Some(300), ..Default::default() }).unwrap();
        assert_eq!(o.train.head_weight, crate::DEFAULT_HEAD_WEIGHT);
    }

    #[test]
    fn config_pipeline_table_is_read_with_key_paths() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[rig]\nid = \"rig-7\"\n[pipeline]\nsplat_backend = \"cpu\"\nsteps = 300\nmax_gaussians = 9000\nseed = 4\n")
            .unwrap();
        let o = options_from_args(&ProcessArgs { config: Some(p.clone()), ..Default::default() }).unwrap();
        assert_eq!((o.train.steps, o.train.max_gaussians, o.seed, o.train.seed), (300, Some(9000), 4, 4));
        assert_eq!(o.rig_id, "rig-7");
        assert_eq!(o.backend.name(), "cpu");
        let o = options_from_args(&ProcessArgs {
            config: Some(p.clone()),
            steps: Some(50),
            ..Default::default()
        })
        .unwrap();
        assert_eq!((o.train.steps, o.train.max_gaussians), (50, Some(9000)));
        std::fs::write(&p, "[pipeline]\nsteps = \"many\"\n").unwrap();
        let e =
            options_from_args(&ProcessArgs { config: Some(p.clone()), ..Default::default() }).unwrap_err();
        assert!(e.to_string().contains("pipeline.steps"), "{e}");
        std::fs::write(&p, "[pipeline]\nsteps = 0\n").unwrap();
        let e =
            options_from_args(&ProcessArgs { config: Some(p.clone()), ..Default::default() }).unwrap_err();
        assert!(e.to_string().contains("pipeline.steps: must be > 0"), "{e}");
        std::fs::write(&p, "[pipeline.traits]\nno_such_key = 1\n").unwrap();
        let e =
            options_from_args(&ProcessArgs { config: Some(p.clone()), ..Default::default() }).unwrap_err();
        assert!(e.to_string().contains("pipeline.traits"), "{e}");
        std::fs::write(&p, "[rig]\nid = \"x\"\n").unwrap();
        let e = options_from_args(&ProcessArgs { config: Some(p), ..Default::default() }).unwrap_err();
        assert!(e.to_string().contains("[pipeline]"), "{e}");
    }
}
