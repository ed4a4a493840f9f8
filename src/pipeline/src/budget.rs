//! The error budget of a simulated plot (`wheatd eval budget`): the same plot measured with
//! ground truth substituted stage by stage, so each stage's share of the trait error is seen.
//!
//! | stage | cloud of each head | heads found by |
//! |---|---|---|
//! | `a_surface` | the simulator's exact surface samples (`gt/heads/<id>.ply`) | ground truth (matched by id) |
//! | `b_gt_model` | Gaussians built from the ground truth ([`standin_model`]), lifted with `gt/masks` | the 3D association |
//! | `c_trained_gt_masks` | the trained model (`train/gaussians.ply`) lifted with `gt/masks` | the 3D association |
//! | `d_pipeline` | the trained model's heads from the detected masks (`gaussians.ply` of the result) | detector + association |
//!
//! Every stage is measured with each trait method asked for ([`TraitMethod`]), heads matched
//! with ground truth by centre within [`MATCH_TOLERANCE_M`] (by id in stage a). For each:
//! heads recovered (of those visible in >= 3 views), precision, and per trait the median signed
//! error, MAPE and Pearson rho; per row the error of the row mean.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wheat3dgs_core::store::atomic::{read_json, write_json};
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::heads::{write_heads_csv, HeadRecord};
use wheat3dgs_core::store::StoreError;
use wheat3dgs_phenotype::agreement::{match_heads, MatchBy, Metrics};
use wheat3dgs_phenotype::stats::median;
use wheat3dgs_phenotype::{batch, Trait, TraitMethod, TraitParams};
use wheat3dgs_segment3d::{MaskSource, SegmentationReport};
use wheat3dgs_splat::model::{inverse_sigmoid, Gaussian, Gaussians};
use wheat3dgs_splat::ply::load_ply;
use wheat3dgs_splat::sh::rgb_to_sh_dc;

use super::metrics::MATCH_TOLERANCE_M;
use super::{head_clouds, PipelineError, ProcessOptions};

/// Schema id of `budget.json`.
pub const BUDGET_SCHEMA: &str = "wheat3dgs.error-budget/1";
/// Heads visible in at least this many views count towards recall.
pub const MIN_VIEWS: u32 = 3;
/// Slices per head of the ground-truth model of stage b.
pub const STANDIN_SLICES: usize = 8;

/// What the budget runs on.
#[derive(Clone, Debug)]
pub struct BudgetOptions {
    /// A `wheatd process` result folder of the dataset; `None`: the pipeline runs into
    /// `OUT/result` with `process`.
    pub result: Option<PathBuf>,
    pub process: ProcessOptions,
    /// Trait methods to measure every stage with.
    pub methods: Vec<TraitMethod>,
}

/// Agreement of one trait in one stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraitBudget {
    #[serde(rename = "trait")]
    pub trait_: Trait,
    /// Matched heads with this trait on both sides.
    pub n: usize,
    /// Median of (estimate / truth - 1), percent.
    pub median_bias_pct: Option<f64>,
    pub mape: Option<f64>,
    pub rho: Option<f64>,
}

/// One row's mean against the truth's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RowBudget {
    pub row: u32,
    pub genotype: String,
    pub n_heads: usize,
    pub n_truth: usize,
    /// (mean of the row's estimates / mean of its true heads - 1), percent, per trait.
    pub length_err_pct: Option<f64>,
    pub width_err_pct: Option<f64>,
    pub volume_err_pct: Option<f64>,
}

/// One stage measured with one trait method.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageBudget {
    pub stage: String,
    pub method: TraitMethod,
    /// Estimated heads (with or without traits).
    pub heads: usize,
    /// Heads with traits.
    pub measured: usize,
    /// Ground-truth heads, and those visible in >= [`MIN_VIEWS`] views.
    pub gt_heads: usize,
    pub gt_visible: usize,
    /// Estimated heads matched to a ground-truth head.
    pub matched: usize,
    /// Matched heads among the visible ones / visible ones.
    pub recall: f64,
    /// Matched / estimated heads.
    pub precision: f64,
    pub traits: Vec<TraitBudget>,
    pub rows: Vec<RowBudget>,
    /// Seconds this stage took (segmentation and measuring).
    pub seconds: f64,
}

/// `budget.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BudgetReport {
    pub schema: String,
    pub dataset: PathBuf,
    pub result: PathBuf,
    pub stages: Vec<StageBudget>,
    /// Seconds of `process` when the budget ran it (0 when it measured a given result).
    pub process_s: f64,
}

impl BudgetReport {
    /// The table `wheatd eval budget` prints.
    pub fn table(&self) -> Vec<String> {
        let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:+.d$}"));
        let u = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:.d$}"));
        let mut out = vec![format!(
            "{:<20} {:<9} {:>5} {:>6} {:>6} | {:>7} {:>6} {:>5} | {:>7} {:>6} {:>5} | {:>7} {:>6} {:>5} | {:>6}",
            "stage", "method", "heads", "recall", "prec", "L bias", "L MAPE", "L rho", "W bias", "W MAPE",
            "W rho", "V bias", "V MAPE", "V rho", "rows L"
        )];
        for s in &self.stages {
            let t = |tr: Trait| s.traits.iter().find(|t| t.trait_ == tr);
            let mut line = format!(
                "{:<20} {:<9} {:>5} {:>6.3} {:>6.3}",
                s.stage,
                s.method.name(),
                s.heads,
                s.recall,
                s.precision
            );
            for tr in [Trait::Length, Trait::Width, Trait::Volume] {
                let b = t(tr);
                line.push_str(&format!(
                    " | {:>7} {:>6} {:>5}",
                    f(b.and_then(|b| b.median_bias_pct), 1),
                    u(b.and_then(|b| b.mape), 1),
                    u(b.and_then(|b| b.rho), 2)
                ));
            }
            let worst = s
                .rows
                .iter()
                .filter_map(|r| r.length_err_pct)
                .map(f64::abs)
                .fold(None, |a: Option<f64>, v| Some(a.map_or(v, |a| a.max(v))));
            line.push_str(&format!(" | {:>6}", u(worst, 1)));
            out.push(line);
        }
        out.push("bias: median (estimate/truth - 1) %; MAPE %; rho: Pearson; rows L: worst |row mean length error| %".into());
        out
    }
}

/// Runs the budget on the simulated dataset at `dataset`; writes `OUT/budget.json`,
/// `OUT/<stage>-<method>/heads.csv` and (for stage b and c) the segmentation reports.
pub fn budget(dataset: &Path, out: &Path, opts: &BudgetOptions) -> Result<BudgetReport, PipelineError> {
    // As `process` opens it: the same held-out views and working resolution.
    let ds = super::open_dataset(dataset, &opts.process)?;
    let Some(gt) = ds.gt_heads().map_err(PipelineError::Dataset)? else {
        return Err(PipelineError::Options(format!(
            "{}: not a simulated dataset (no gt/heads.csv): the error budget needs the simulator's ground truth",
            dataset.display()
        )));
    };
    if opts.methods.is_empty() {
        return Err(PipelineError::Options("--method: at least one trait method".into()));
    }
    std::fs::create_dir_all(out).map_err(|e| StoreError::io(out, "cannot create", e))?;
    let mut process_s = 0.0;
    let result = match &opts.result {
        Some(r) => r.clone(),
        None => {
            let r = out.join("result");
            let t = Instant::now();
            super::process(dataset, &r, &opts.process)?;
            process_s = t.elapsed().as_secs_f64();
            r
        }
    };
    let trained = result.join("train/gaussians.ply");
    let labelled = result.join("gaussians.ply");
    for p in [&trained, &labelled] {
        if !p.is_file() {
            return Err(PipelineError::Options(format!(
                "{}: not a `wheatd process` result ({} is missing)",
                result.display(),
                p.display()
            )));
        }
    }
    let plot = ds.plot.as_ref();
    let seed = opts.process.seed;
    let mut seg_params = opts.process.segment;
    seg_params.masks = MaskSource::GroundTruth;

    let mut stages = Vec::new();
    let mut record = |name: &str,
                      method: TraitMethod,
                      est: Vec<HeadRecord>,
                      by: MatchBy,
                      secs: f64|
     -> Result<(), PipelineError> {
        let dir = out.join(format!("{name}-{}", method.name()));
        write_heads_csv(dir.join("heads.csv"), &est)?;
        stages.push(score(name, method, &gt, &est, by, plot.map(|p| &p.rows[..]), secs)?);
        Ok(())
    };
    let params_for = |m: TraitMethod| TraitParams { method: m, ..opts.process.traits.clone() };
    // One carving of a labelled model's heads, measured with every method: (method, heads,
    // seconds of the carving and that measurement).
    let measure_methods = |g: &wheat3dgs_splat::Gaussians,
                           labels: &[u32],
                           model: &Path,
                           seg: Option<&SegmentationReport>|
     -> Result<Vec<(TraitMethod, Vec<HeadRecord>, f64)>, PipelineError> {
        let t = Instant::now();
        let clouds =
            head_clouds(g, labels, model, opts.process.head_cloud, Some(&ds), &opts.process.traits, seed)?;
        let clouds_s = t.elapsed().as_secs_f64();
        opts.methods
            .iter()
            .map(|&m| {
                let t = Instant::now();
                let heads = clouds.measure(&params_for(m), plot, seed, seg)?;
                Ok((m, heads.into_iter().map(|h| h.record).collect(), clouds_s + t.elapsed().as_secs_f64()))
            })
            .collect()
    };

    // a: exact surfaces.
    for &m in &opts.methods {
        let t = Instant::now();
        let heads = batch::measure_folder(&dataset.join("gt/heads"), &params_for(m), plot, seed)?;
        let est = heads.into_iter().map(|h| h.record).collect();
        record("a_surface", m, est, MatchBy::Id, t.elapsed().as_secs_f64())?;
    }
    // b and c: a model lifted with gt masks.
    let standin = standin_model(&ds, STANDIN_SLICES)?;
    let trained_model = load_ply(&trained).map_err(wheat3dgs_segment3d::SegmentError::from)?.gaussians;
    for (name, g, path) in [
        ("b_gt_model", &standin, out.join("b_gt_model.ply")),
        ("c_trained_gt_masks", &trained_model, trained.clone()),
    ] {
        let t = Instant::now();
        let seg = wheat3dgs_segment3d::segment(&ds, g, &seg_params)?;
        let seg_s = t.elapsed().as_secs_f64();
        let report = seg.report();
        write_json(out.join(format!("{name}-segmentation.json")), &report)?;
        for (m, est, secs) in measure_methods(g, &seg.labels, &path, Some(&report))? {
            record(name, m, est, MatchBy::Centre, seg_s + secs)?;
        }
    }
    // d: the pipeline's own heads.
    let ply = load_ply(&labelled).map_err(wheat3dgs_segment3d::SegmentError::from)?;
    let labels = ply.instances.map(|i| i.labels).ok_or_else(|| {
        PipelineError::Options(format!("{}: has no `instance` property (not segmented)", labelled.display()))
    })?;
    let seg_json = result.join("segmentation.json");
    let seg: Option<SegmentationReport> = if seg_json.is_file() { Some(read_json(&seg_json)?) } else { None };
    for (m, est, secs) in measure_methods(&ply.gaussians, &labels, &labelled, seg.as_ref())? {
        record("d_pipeline", m, est, MatchBy::Centre, secs)?;
    }
    let report = BudgetReport {
        schema: BUDGET_SCHEMA.into(),
        dataset: dataset.to_path_buf(),
        result: result.clone(),
        stages,
        process_s,
    };
    write_json(out.join("budget.json"), &report)?;
    // The result's report shows the budget.
    write_json(result.join("budget.json"), &report)?;
    super::report::write_result_report(&ds, &result)?;
    Ok(report)
}

/// Scores the estimated heads `est` of one stage against ground truth.
pub fn score(
    stage: &str,
    method: TraitMethod,
    gt: &[HeadRecord],
    est: &[HeadRecord],
    by: MatchBy,
    rows: Option<&[wheat3dgs_core::store::plot::RowInfo]>,
    seconds: f64,
) -> Result<StageBudget, PipelineError> {
    let pairs = match_heads(gt, est, by, MATCH_TOLERANCE_M)?;
    let visible: Vec<bool> = gt.iter().map(|h| h.n_views >= MIN_VIEWS).collect();
    let gt_visible = visible.iter().filter(|&&v| v).count();
    let matched_visible = pairs.iter().filter(|(r, _, _)| visible[*r]).count();
    let traits = [Trait::Length, Trait::Width, Trait::Volume]
        .into_iter()
        .map(|tr| {
            let v: Vec<(f64, f64)> =
                pairs.iter().filter_map(|&(r, e, _)| Some((tr.of(&gt[r])?, tr.of(&est[e])?))).collect();
            let rel: Vec<f64> =
                v.iter().filter(|(r, _)| *r > 0.0).map(|(r, e)| 100.0 * (e / r - 1.0)).collect();
            let m = Metrics::of(&v);
            TraitBudget { trait_: tr, n: v.len(), median_bias_pct: median(&rel), mape: m.mape, rho: m.rho }
        })
        .collect();
    // Row means: every measured estimate of the row against every true head of the row.
    let mut by_row: BTreeMap<u32, (Vec<&HeadRecord>, Vec<&HeadRecord>)> = BTreeMap::new();
    for h in gt {
        by_row.entry(h.row).or_default().1.push(h);
    }
    for h in est {
        by_row.entry(h.row).or_default().0.push(h);
    }
    let genotype: HashMap<u32, String> =
        rows.map(|rs| rs.iter().map(|r| (r.index, r.genotype.clone())).collect()).unwrap_or_default();
    let mean = |hs: &[&HeadRecord], tr: Trait| {
        let v: Vec<f64> = hs.iter().filter_map(|h| tr.of(h)).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let rows = by_row
        .into_iter()
        .filter(|(row, _)| *row != 0)
        .map(|(row, (e, t))| {
            let err = |tr| match (mean(&e, tr), mean(&t, tr)) {
                (Some(a), Some(b)) if b > 0.0 => Some(100.0 * (a / b - 1.0)),
                _ => None,
            };
            RowBudget {
                row,
                genotype: genotype.get(&row).cloned().unwrap_or_default(),
                n_heads: e.iter().filter(|h| h.length_cm.is_some()).count(),
                n_truth: t.len(),
                length_err_pct: err(Trait::Length),
                width_err_pct: err(Trait::Width),
                volume_err_pct: err(Trait::Volume),
            }
        })
        .collect();
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    Ok(StageBudget {
        stage: stage.into(),
        method,
        heads: est.len(),
        measured: est.iter().filter(|h| h.length_cm.is_some()).count(),
        gt_heads: gt.len(),
        gt_visible,
        matched: pairs.len(),
        recall: ratio(matched_visible, gt_visible),
        precision: ratio(pairs.len(), est.len()),
        traits,
        rows,
        seconds,
    })
}

/// A stand-in for a trained model of a simulated dataset, built from the ground truth: every
/// head's surface samples (`gt/heads/<id>.ply`) are cut into `slices` slices along their
/// principal axis and each slice becomes one Gaussian with the slice's mean and covariance
/// (opacity 0.95) — a solid head, as a trained model at this resolution represents it — plus
/// the dataset's sparse points that are not on a head as clutter (leaves, stems, awns, soil;
/// 8 mm, opacity 0.7), coloured by their point colour.
pub fn standin_model(ds: &Dataset, slices: usize) -> Result<Gaussians, PipelineError> {
    use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
    let no_gt = || PipelineError::Options(format!("{}: no ground-truth heads", ds.root.display()));
    let mut g = Gaussians::default();
    let push = |g: &mut Gaussians, p: [f32; 3], scale: [f32; 3], q: [f32; 4], op: f32, rgb: [f32; 3]| {
        let mut one = Gaussian {
            position: p,
            log_scale: scale.map(f32::ln),
            rotation: q,
            opacity_logit: inverse_sigmoid(op),
            ..Default::default()
        };
        for c in 0..3 {
            one.sh[c] = rgb_to_sh_dc(rgb[c]);
        }
        g.push(&one);
    };
    let stats = |pts: &[Vector3<f64>]| {
        let n = pts.len() as f64;
        let mean = pts.iter().sum::<Vector3<f64>>() / n;
        let cov = pts.iter().map(|p| (p - mean) * (p - mean).transpose()).sum::<Matrix3<f64>>() / n;
        (mean, cov)
    };
    for h in ds.gt_heads().map_err(PipelineError::Dataset)?.ok_or_else(no_gt)? {
        let pts: Vec<Vector3<f64>> = ds
            .gt_head_samples(h.id)
            .map_err(PipelineError::Dataset)?
            .unwrap_or_default()
            .iter()
            .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .collect();
        if pts.len() < slices.max(1) {
            continue;
        }
        let (mean, cov) = stats(&pts);
        let e = cov.symmetric_eigen();
        let axis = e.eigenvectors.column(e.eigenvalues.imax()).into_owned();
        let mut order: Vec<(f64, usize)> =
            pts.iter().enumerate().map(|(i, p)| ((p - mean).dot(&axis), i)).collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        for c in order.chunks(order.len().div_ceil(slices.max(1))) {
            let slice: Vec<Vector3<f64>> = c.iter().map(|&(_, i)| pts[i]).collect();
            let (m, cov) = stats(&slice);
            let e = cov.symmetric_eigen();
            let mut r = e.eigenvectors;
            if r.determinant() < 0.0 {
                r.column_mut(2).neg_mut();
            }
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            let scale = e.eigenvalues.map(|v| v.max(0.0).sqrt().max(5e-4) as f32);
            push(
                &mut g,
                [m.x as f32, m.y as f32, m.z as f32],
                [scale[0], scale[1], scale[2]],
                [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                0.95,
                [0.75, 0.65, 0.35],
            );
        }
    }
    let mut probe = Gaussians::default();
    for p in &ds.points3d {
        let xyz = [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32];
        push(&mut probe, xyz, [0.01; 3], [1.0, 0.0, 0.0, 0.0], 0.5, [0.0; 3]);
    }
    let near = nearest_gt_head(ds, &probe)?;
    for (p, &h) in ds.points3d.iter().zip(&near) {
        if h == 0 {
            let xyz = [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32];
            push(&mut g, xyz, [0.008; 3], [1.0, 0.0, 0.0, 0.0], 0.7, p.rgb.map(|c| c as f32 / 255.0));
        }
    }
    Ok(g)
}

/// Ground-truth head of every Gaussian: the head whose surface samples (`gt/heads/<id>.ply`)
/// lie within one 1 cm grid cell of it, 0 for none.
pub fn nearest_gt_head(ds: &Dataset, g: &Gaussians) -> Result<Vec<u32>, PipelineError> {
    let cell = 0.01f32;
    let key = |p: &[f32]| {
        ((p[0] / cell).floor() as i32, (p[1] / cell).floor() as i32, (p[2] / cell).floor() as i32)
    };
    let mut grid: HashMap<(i32, i32, i32), u32> = HashMap::new();
    for h in ds.gt_heads().map_err(PipelineError::Dataset)?.unwrap_or_default() {
        for p in ds.gt_head_samples(h.id).map_err(PipelineError::Dataset)?.unwrap_or_default() {
            grid.insert(key(&p), h.id);
        }
    }
    Ok((0..g.len())
        .map(|i| {
            let c = key(&g.positions[3 * i..3 * i + 3]);
            (-1..=1)
                .flat_map(|dx| {
                    (-1..=1).flat_map(move |dy| (-1..=1).map(move |dz| (c.0 + dx, c.1 + dy, c.2 + dz)))
                })
                .find_map(|k| grid.get(&k).copied())
                .unwrap_or(0)
        })
        .collect())
}
