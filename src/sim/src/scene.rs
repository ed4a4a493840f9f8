//! The procedural plot: genotypes (one per row, each with its own trait distributions), heads
//! with exact ground truth, stems, leaves, awns and soil as clutter, and the lighting.
//!
//! Random streams: genotypes, head layout, leaves and soil each draw from their own
//! `ChaCha8Rng` seeded from `(seed, stream)`, so changing e.g. the number of leaves does not move
//! a head. Streams: 1 genotypes, 2 head layout, shape, stems and awns, 3 leaves, 4 soil,
//! 5 lighting, 6 the genotypes' growth (heading night, time constant), 8 the heads' emergence
//! (one draw per placed head in id order), 1000 + id surface samples, 7000 + view sparse points.
//!
//! Growth over the season ([`crate::growth`]): [`Scene::generate_night`] runs exactly the
//! mature plot's generation (every draw of streams 1 to 5 as in [`Scene::generate`], which is
//! guarded by digests), placing every head with its plateau size, so the layout, ids, stems,
//! leaves, soil and lighting are the same on every night. A head emerged by the night (its
//! emergence night `<= night`) is then rebuilt grown: its spine is the mature one scaled about
//! the head base by the length fraction `fL` (same shape, curvature, inclination; exact length
//! `fL` times the plateau's), its radius profile scaled by the width fraction `fW`, its awns
//! drawn again from the mature head's awn draws with the awn length scaled by `fL`; truth
//! (length, width, volume, centre, ...) is measured on that grown mesh. A head not emerged yet is
//! absent: no surface, no awns, not in the truth (its stem and leaves stay), so a night's head
//! ids have gaps and an emerging head never renumbers the others.

use std::f64::consts::{PI, TAU};

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::growth::{genotype_growth, Growth, EMERGENCE_SPREAD_NIGHTS};
use super::mesh::TriMesh;
use super::plant::{leaf_blade, spindle, tube, OrganMesh, Spine};
use super::render::Render;
use super::{Preset, PresetParams};
use wheat3dgs_core::store::heads::HeadRecord;
use wheat3dgs_core::store::plot::{Bounds, PlotInfo, RowInfo};

/// Points along every head spine (32 segments).
pub const SPINE_POINTS: usize = 33;
/// Vertices around every ring of a head mesh (even, so the ring diameter is a vertex pair).
pub const HEAD_SEGMENTS: usize = 16;

/// How a surface is textured and lit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    Soil,
    Stem,
    /// Single-layered, lit from both sides (with some transmission).
    Leaf,
    Head,
    /// Thin bristles of awned heads; thin tubes, lit from both sides like leaves.
    Awn,
    /// Untextured Lambertian surface (calibration targets, renderer tests).
    Flat,
}

/// A mesh ready to render: geometry, per-vertex normals, linear albedo and texture coordinates.
#[derive(Clone, Debug)]
pub struct SceneMesh {
    pub mesh: TriMesh,
    pub normals: Vec<Vector3<f64>>,
    /// Linear RGB albedo per vertex, 0..1.
    pub albedo: Vec<[f32; 3]>,
    /// Texture coordinates per vertex (`u` along the organ).
    pub uv: Vec<[f32; 2]>,
    pub material: Material,
    /// Head id for head surfaces, 0 for everything else.
    pub instance: u32,
    /// Spatial frequency of the material's pattern (spikelets per head for heads).
    pub pattern: f32,
}

impl SceneMesh {
    /// Builds a mesh with vertex normals from the winding and a uniform albedo.
    pub fn new(organ: OrganMesh, material: Material, instance: u32, albedo: [f32; 3]) -> Self {
        let normals = organ.mesh.vertex_normals();
        let albedo = vec![albedo; organ.mesh.vertices.len()];
        let mut uv = organ.uv;
        uv.resize(organ.mesh.vertices.len(), [0.0, 0.0]);
        Self { mesh: organ.mesh, normals, albedo, uv, material, instance, pattern: 1.0 }
    }
}

/// The trait distributions of one genotype (= one row).
#[derive(Clone, Debug, PartialEq)]
pub struct Genotype {
    pub name: String,
    /// Head length: mean and standard deviation, cm.
    pub length_cm: (f64, f64),
    /// Head width (largest diameter): mean and standard deviation, cm.
    pub width_cm: (f64, f64),
    /// Height of the head base above the soil: mean, sd, metres.
    pub height_m: (f64, f64),
    /// Tilt of the head's base direction from vertical: mean, sd, degrees.
    pub tilt_deg: (f64, f64),
    /// Mean total bend of the spine from base to tip, radians.
    pub bend_rad: f64,
    /// Exponent of the radius profile `sin(pi t)^p` (smaller = blunter, more oblong heads).
    pub profile_exponent: f64,
    /// Awn length (cm) for awned genotypes.
    pub awn_length_cm: Option<f64>,
    /// Linear albedo of the heads.
    pub head_albedo: [f32; 3],
    /// Heading night and growth time constant over the season (`Scene::generate_night`).
    pub growth: Growth,
}

/// One wheat head with its exact ground truth.
#[derive(Clone, Debug)]
pub struct HeadTruth {
    /// 1..=N in placement order (0 is the background in label images).
    pub id: u32,
    /// 1-based row index.
    pub row: u32,
    pub genotype: String,
    pub spine: Spine,
    /// Closed head surface (instance = id).
    pub surface: SceneMesh,
    /// The head's awns (instance 0), if its genotype is awned.
    pub awns: Option<SceneMesh>,
    /// Spine arc length, metres.
    pub length_m: f64,
    /// Largest ring diameter of the mesh, metres.
    pub width_m: f64,
    /// Enclosed mesh volume, cubic metres.
    pub volume_m3: f64,
    /// Centroid of the enclosed solid, plot frame, metres.
    pub centre: Vector3<f64>,
    /// Length / chord.
    pub curvature: f64,
    /// Angle of the chord from the vertical, degrees.
    pub inclination_deg: f64,
    /// When the head emerges, nights (drawn for every head, also of the mature plot).
    pub emergence_night: f64,
    /// Fractions of the plateau length and width the head has grown to: both 1 in the mature
    /// plot of `Scene::generate`, `Growth::{length,width}_fraction` of its age in a night's.
    pub growth_fraction: [f64; 2],
}

impl HeadTruth {
    /// Dense area-weighted surface samples (metres), seeded by `seed`; `n` points.
    pub fn surface_samples(&self, n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(stream(seed, 1000 + self.id as u64));
        self.surface
            .mesh
            .sample_surface(n, &mut rng)
            .into_iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect()
    }
}

/// Sun and sky.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// Unit vector towards the sun.
    pub sun_dir: Vector3<f64>,
    /// Sun irradiance (linear RGB, scaled so that a white Lambertian surface facing the sun
    /// reflects this much).
    pub sun: [f32; 3],
    /// Sky irradiance on an upward surface, linear RGB.
    pub sky: [f32; 3],
    /// Height of the top of the canopy; ambient light falls off below it inside the plot.
    pub canopy_top: f64,
    /// Plot footprint `[x0, y0, x1, y1]` in which the canopy darkens the ambient light.
    pub canopy_xy: [f64; 4],
}

/// A generated plot.
#[derive(Clone, Debug)]
pub struct Scene {
    pub preset: Preset,
    pub seed: u64,
    /// The night of the season (`Scene::generate_night`); `None` for the mature plot of
    /// `Scene::generate`.
    pub night: Option<u32>,
    pub params: PresetParams,
    pub plot: PlotInfo,
    /// One genotype per row, in row order.
    pub genotypes: Vec<Genotype>,
    pub heads: Vec<HeadTruth>,
    /// Stems, leaves and soil.
    pub clutter: Vec<SceneMesh>,
    pub lighting: Lighting,
}

/// Counts, per head, the views in which it is visible (at least one pixel carries its id).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VisibilityTally {
    /// Indexed by head id (entry 0 unused).
    pub views: Vec<u32>,
}

impl VisibilityTally {
    pub fn add(&mut self, render: &Render) {
        for v in &render.visibility {
            let i = v.id as usize;
            if self.views.len() <= i {
                self.views.resize(i + 1, 0);
            }
            if v.visible_px > 0 {
                self.views[i] += 1;
            }
        }
    }

    pub fn views_of(&self, id: u32) -> u32 {
        self.views.get(id as usize).copied().unwrap_or(0)
    }
}

/// Mixes a seed and a stream number into an independent 64-bit seed (SplitMix64 finaliser).
pub(crate) fn stream(seed: u64, k: u64) -> u64 {
    let mut z = seed ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn normal(rng: &mut ChaCha8Rng, mean: f64, sd: f64) -> f64 {
    // sd is a positive literal or derived from one: Normal::new cannot fail.
    Normal::new(mean, sd.abs().max(1e-12)).map(|d| d.sample(rng)).unwrap_or(mean)
}

/// A normal draw clipped to `mean ± k sd`.
fn clipped_normal(rng: &mut ChaCha8Rng, mean: f64, sd: f64, k: f64) -> f64 {
    normal(rng, mean, sd).clamp(mean - k * sd, mean + k * sd)
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Six (or `n`) genotypes whose mean lengths are spread over 6.5..11.5 cm and mean widths over
/// 0.9..1.7 cm, each assigned to rows in a seeded order, so neighbouring rows differ.
/// Their growth parameters come from `rng_growth` (see [`crate::growth`]).
fn genotypes(n: u32, rng: &mut ChaCha8Rng, rng_growth: &mut ChaCha8Rng) -> Vec<Genotype> {
    let n = n.max(1) as usize;
    let spread = |lo: f64, hi: f64, rng: &mut ChaCha8Rng| -> Vec<f64> {
        let mut v: Vec<f64> = (0..n)
            .map(|i| {
                let t = if n == 1 { 0.5 } else { i as f64 / (n - 1) as f64 };
                lo + (hi - lo) * t + rng.gen_range(-0.1..0.1) * (hi - lo) / n as f64
            })
            .collect();
        // Seeded Fisher-Yates shuffle.
        for i in (1..n).rev() {
            v.swap(i, rng.gen_range(0..=i));
        }
        v
    };
    let lengths = spread(6.5, 11.5, rng);
    let widths = spread(0.9, 1.7, rng);
    let palette: [[f32; 3]; 6] = [
        [0.42, 0.40, 0.16], // green-gold
        [0.55, 0.45, 0.20], // golden
        [0.45, 0.30, 0.16], // red-brown chaff
        [0.55, 0.52, 0.32], // pale straw
        [0.30, 0.38, 0.14], // still green
        [0.50, 0.40, 0.26], // buff
    ];
    let growth = genotype_growth(n, rng_growth);
    (0..n)
        .map(|i| {
            let awned = rng.gen_bool(0.5);
            Genotype {
                name: format!("G{:02}", i + 1),
                length_cm: (lengths[i], 0.075 * lengths[i]),
                width_cm: (widths[i], 0.07 * widths[i]),
                height_m: (rng.gen_range(0.62..0.80), 0.035),
                tilt_deg: (rng.gen_range(8.0..30.0), 8.0),
                bend_rad: rng.gen_range(0.1..0.45),
                profile_exponent: rng.gen_range(0.35..0.7),
                awn_length_cm: awned.then(|| rng.gen_range(4.0..8.0)),
                head_albedo: palette[i % palette.len()],
                growth: growth[i],
            }
        })
        .collect()
}

/// Closest distance between segments `p0 p1` and `q0 q1` (Ericson 5.1.9).
fn segment_distance(p0: &Vector3<f64>, p1: &Vector3<f64>, q0: &Vector3<f64>, q1: &Vector3<f64>) -> f64 {
    let d1 = p1 - p0;
    let d2 = q1 - q0;
    let r = p0 - q0;
    let a = d1.dot(&d1);
    let e = d2.dot(&d2);
    let f = d2.dot(&r);
    let (s, t) = if a <= 1e-18 && e <= 1e-18 {
        (0.0, 0.0)
    } else if a <= 1e-18 {
        (0.0, (f / e).clamp(0.0, 1.0))
    } else {
        let c = d1.dot(&r);
        if e <= 1e-18 {
            ((-c / a).clamp(0.0, 1.0), 0.0)
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s = if denom > 1e-18 { ((b * f - c * e) / denom).clamp(0.0, 1.0) } else { 0.0 };
            let mut t = (b * s + f) / e;
            if t < 0.0 {
                t = 0.0;
                s = (-c / a).clamp(0.0, 1.0);
            } else if t > 1.0 {
                t = 1.0;
                s = ((b - c) / a).clamp(0.0, 1.0);
            }
            (s, t)
        }
    };
    (p0 + d1 * s - (q0 + d2 * t)).norm()
}

/// Coarse capsule chain of a placed head, for overlap tests.
struct Capsules {
    points: Vec<Vector3<f64>>,
    radius: f64,
    centre: Vector3<f64>,
    reach: f64,
}

impl Capsules {
    fn new(spine: &Spine, radius: f64) -> Self {
        let points: Vec<_> = spine.points.iter().step_by(4).copied().collect();
        let centre = points.iter().sum::<Vector3<f64>>() / points.len().max(1) as f64;
        let reach = points.iter().map(|p| (p - centre).norm()).fold(0.0, f64::max) + radius;
        Self { points, radius, centre, reach }
    }

    fn too_close(&self, other: &Capsules, margin: f64) -> bool {
        if (self.centre - other.centre).norm() > self.reach + other.reach + margin {
            return false;
        }
        let limit = self.radius + other.radius + margin;
        self.points
            .windows(2)
            .any(|a| other.points.windows(2).any(|b| segment_distance(&a[0], &a[1], &b[0], &b[1]) < limit))
    }
}

/// Radius profile of a head: `sin(pi t')^p` with `t'` warping the widest point slightly below
/// the middle, scaled so that the largest radius is `width / 2`.
fn head_profile(width: f64, exponent: f64, warp: f64) -> impl Fn(f64) -> f64 {
    move |t: f64| 0.5 * width * (PI * t.clamp(0.0, 1.0).powf(warp)).sin().max(0.0).powf(exponent)
}

/// A quadratic Bezier polyline from `a` to `c` with control point `b`, `n` points.
fn bezier(a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>, n: usize) -> Vec<Vector3<f64>> {
    (0..n)
        .map(|i| {
            let t = i as f64 / (n - 1) as f64;
            a * (1.0 - t) * (1.0 - t) + b * 2.0 * t * (1.0 - t) + c * t * t
        })
        .collect()
}

/// Horizontal unit vector at azimuth `phi`.
fn horizontal(phi: f64) -> Vector3<f64> {
    Vector3::new(phi.cos(), phi.sin(), 0.0)
}

/// A drooping leaf from `base`, leaving at azimuth `phi` and elevation `elev` (radians).
fn leaf(
    base: Vector3<f64>,
    phi: f64,
    elev: f64,
    length: f64,
    width: f64,
    droop: f64,
    twist: f64,
    albedo: [f32; 3],
) -> SceneMesh {
    let h = horizontal(phi);
    let dir = h * elev.cos() + Vector3::z() * elev.sin();
    let axis = Vector3::z().cross(&h);
    let spine = Spine::bent(base, dir, axis, length, droop, 1.6, 12);
    let n = spine.points.len();
    let params = spine.arc_params();
    let widths: Vec<f64> =
        params.iter().map(|&t| width * (PI * (0.12 + 0.88 * t)).sin().max(0.0).powf(0.6)).collect();
    let lateral: Vec<Vector3<f64>> = (0..n)
        .map(|i| {
            let t = if i + 1 < n {
                spine.points[i + 1] - spine.points[i]
            } else {
                spine.points[i] - spine.points[i - 1]
            };
            let t = t.normalize();
            let a =
                nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(t), twist * params[i]);
            (a * axis).normalize()
        })
        .collect();
    let mut m = SceneMesh::new(leaf_blade(&spine.points, &widths, &lateral, 0.12), Material::Leaf, 0, albedo);
    m.pattern = 14.0;
    m
}

/// A head's closed surface along `spine` with the largest diameter `width`, coloured like its
/// genotype (`shade` scales the albedo), and its ring radii.
fn head_surface(
    spine: &Spine,
    width: f64,
    g: &Genotype,
    warp: f64,
    id: u32,
    shade: f32,
    spikelets: f32,
) -> (SceneMesh, Vec<f64>) {
    let (organ, radii) = spindle(spine, head_profile(width, g.profile_exponent, warp), HEAD_SEGMENTS);
    let mut surface = SceneMesh::new(organ, Material::Head, id, scale(g.head_albedo, shade));
    // Tips and bases a little paler, like drying glumes.
    for (a, uv) in surface.albedo.iter_mut().zip(&surface.uv) {
        let edge = (2.0 * uv[0] - 1.0).abs().powi(4);
        *a = mix(*a, [0.62, 0.58, 0.40], 0.35 * edge);
    }
    surface.pattern = spikelets;
    (surface, radii)
}

/// The ground truth of a head built from `spine`, `surface` (ring radii `radii`) and `awns`.
#[allow(clippy::too_many_arguments)]
fn head_truth(
    id: u32,
    row: u32,
    g: &Genotype,
    spine: Spine,
    surface: SceneMesh,
    radii: &[f64],
    awns: Option<SceneMesh>,
    emergence_night: f64,
    growth_fraction: [f64; 2],
) -> HeadTruth {
    let length_m = spine.arc_length();
    let width_m = 2.0 * radii.iter().cloned().fold(0.0, f64::max);
    let volume_m3 = surface.mesh.volume();
    let centre = surface.mesh.solid_centroid().unwrap_or(spine.points[SPINE_POINTS / 2]);
    HeadTruth {
        id,
        row,
        genotype: g.name.clone(),
        curvature: spine.curvature(),
        inclination_deg: spine.inclination_deg(),
        spine,
        surface,
        awns,
        length_m,
        width_m,
        volume_m3,
        centre,
        emergence_night,
        growth_fraction,
    }
}

impl Scene {
    /// Generates the mature plot of `preset` from `seed` (deterministic): every head at its
    /// plateau size.
    pub fn generate(preset: Preset, seed: u64) -> Scene {
        Scene::build(preset, seed, None, true)
    }

    /// The plot of `(preset, seed)` on `night` of the season (deterministic), grown by the
    /// model of [`crate::growth`]. The layout is that of [`Scene::generate`] on every night:
    /// heads are placed (collision-checked) at their plateau size, keep their ids and stem
    /// positions, and only their surface, spine and awns are built at the grown size; heads
    /// that have not emerged by `night` are absent (so ids have gaps). Clutter (stems, leaves,
    /// soil), the lighting and the plot (bounds included) are the mature plot's.
    pub fn generate_night(preset: Preset, seed: u64, night: u32) -> Scene {
        Scene::build(preset, seed, Some(night), true)
    }

    /// The plot, mature (`night` None) or on `night`; `with_clutter` false leaves out the
    /// stem, leaf and soil meshes (for the truth alone: no head depends on them).
    pub(crate) fn build(preset: Preset, seed: u64, night: Option<u32>, with_clutter: bool) -> Scene {
        let params = preset.params();
        let [px, py] = params.plot_size;
        let mut rng_geno = ChaCha8Rng::seed_from_u64(stream(seed, 1));
        let mut rng_growth = ChaCha8Rng::seed_from_u64(stream(seed, 6));
        let genotypes = genotypes(params.rows, &mut rng_geno, &mut rng_growth);
        let row_width = px / params.rows as f64;
        let rows: Vec<RowInfo> = genotypes
            .iter()
            .enumerate()
            .map(|(i, g)| RowInfo {
                index: i as u32 + 1,
                genotype: g.name.clone(),
                x_range: [i as f64 * row_width, (i + 1) as f64 * row_width],
            })
            .collect();

        let mut rng = ChaCha8Rng::seed_from_u64(stream(seed, 2));
        let mut rng_leaf = ChaCha8Rng::seed_from_u64(stream(seed, 3));
        let mut rng_emerge = ChaCha8Rng::seed_from_u64(stream(seed, 8));
        let mut heads: Vec<HeadTruth> = Vec::new();
        let mut placed_heads = 0u32;
        // Highest point of the mature heads: the canopy top on every night.
        let mut mature_top = 0.0f64;
        let mut capsules: Vec<Capsules> = Vec::new();
        let mut clutter: Vec<SceneMesh> = Vec::new();
        let n = params.heads_per_row.max(1);
        for (r, g) in genotypes.iter().enumerate() {
            let xc = (r as f64 + 0.5) * row_width;
            for i in 0..n {
                let mut placed = None;
                for _attempt in 0..40 {
                    let y = ((i as f64 + 0.5 + rng.gen_range(-0.45..0.45)) * py / n as f64)
                        .clamp(0.03, py - 0.03);
                    let stem_base = Vector3::new(xc + clipped_normal(&mut rng, 0.0, 0.012, 2.5), y, 0.0);
                    let top = Vector3::new(
                        xc + clipped_normal(&mut rng, 0.0, 0.025, 2.2),
                        (y + clipped_normal(&mut rng, 0.0, 0.03, 2.5)).clamp(0.02, py - 0.02),
                        clipped_normal(&mut rng, g.height_m.0, g.height_m.1, 2.5),
                    );
                    let length = 0.01 * clipped_normal(&mut rng, g.length_cm.0, g.length_cm.1, 2.5);
                    let width = 0.01 * clipped_normal(&mut rng, g.width_cm.0, g.width_cm.1, 2.5);
                    let tilt = clipped_normal(&mut rng, g.tilt_deg.0, g.tilt_deg.1, 2.5)
                        .clamp(0.0, 60.0)
                        .to_radians();
                    let phi = rng.gen_range(0.0..TAU);
                    let h = horizontal(phi);
                    let dir = h * tilt.sin() + Vector3::z() * tilt.cos();
                    let bend = g.bend_rad * rng.gen_range(0.4..1.6);
                    let exponent = rng.gen_range(1.0..2.2);
                    let warp = rng.gen_range(0.9..1.1);
                    let spine =
                        Spine::bent(top, dir, Vector3::z().cross(&h), length, bend, exponent, SPINE_POINTS);
                    let cap = Capsules::new(&spine, 0.5 * width);
                    if capsules.iter().any(|c| c.too_close(&cap, 0.002)) {
                        continue;
                    }
                    placed = Some((stem_base, top, dir, spine, cap, width, warp, length, phi));
                    break;
                }
                let Some((stem_base, top, dir, spine, cap, width, warp, length, phi)) = placed else {
                    continue;
                };
                placed_heads += 1;
                let id = placed_heads;
                let emergence = g.growth.heading_night + rng_emerge.gen_range(0.0..EMERGENCE_SPREAD_NIGHTS);
                let shade = rng.gen_range(0.85..1.12) as f32;
                let spikelets = (length / 0.0045).round().clamp(10.0, 30.0) as f32;
                let (surface, radii) = head_surface(&spine, width, g, warp, id, shade, spikelets);
                // A grown head's awns repeat the mature head's draws (same spikelets).
                let rng_awns = rng.clone();
                let awns = g.awn_length_cm.map(|al| {
                    awns_mesh(&spine, &radii, spikelets as usize, 0.01 * al, phi, &mut rng, g.head_albedo)
                });
                // Stem (peduncle) from the soil to the head base, tangent to the head at the top.
                let stem_len = (top - stem_base).norm();
                let ctrl = top - dir * (0.35 * stem_len);
                let stem_r = rng.gen_range(0.0014..0.0022);
                if with_clutter {
                    let line = bezier(stem_base, ctrl, top, 12);
                    let mut stem = SceneMesh::new(
                        tube(&line, |t| stem_r * (1.0 - 0.25 * t), 6, true),
                        Material::Stem,
                        0,
                        [0.2, 0.32, 0.08],
                    );
                    for (a, uv) in stem.albedo.iter_mut().zip(&stem.uv) {
                        *a = mix(*a, [0.45, 0.42, 0.18], uv[0].powi(3));
                    }
                    clutter.push(stem);
                    for k in 0..params.leaves_per_tiller {
                        let frac =
                            if k == 0 { rng_leaf.gen_range(0.62..0.8) } else { rng_leaf.gen_range(0.3..0.6) };
                        let base = bezier(stem_base, ctrl, top, 40)[(frac * 39.0) as usize];
                        let senescence =
                            if k == 0 { rng_leaf.gen_range(0.0..0.25) } else { rng_leaf.gen_range(0.1..0.7) };
                        let albedo = mix([0.075, 0.17, 0.045], [0.34, 0.29, 0.10], senescence as f32);
                        clutter.push(leaf(
                            base,
                            rng_leaf.gen_range(0.0..TAU),
                            rng_leaf.gen_range(0.6..1.3),
                            rng_leaf.gen_range(0.12..0.22),
                            rng_leaf.gen_range(0.009..0.016),
                            rng_leaf.gen_range(0.6..1.8),
                            rng_leaf.gen_range(-1.2..1.2),
                            albedo,
                        ));
                    }
                }
                if let Some((_, hi)) = surface.mesh.bounds() {
                    mature_top = mature_top.max(hi.z);
                }
                let row = r as u32 + 1;
                match night {
                    None => {
                        heads.push(head_truth(
                            id,
                            row,
                            g,
                            spine,
                            surface,
                            &radii,
                            awns,
                            emergence,
                            [1.0, 1.0],
                        ));
                    }
                    Some(n) => {
                        let age = n as f64 - emergence;
                        if age >= 0.0 {
                            let fl = g.growth.length_fraction(age);
                            let fw = g.growth.width_fraction(age);
                            // The grown head: the mature spine scaled about its base by fl (same
                            // shape, curvature and inclination), the profile's width scaled by fw.
                            let grown =
                                Spine { points: spine.points.iter().map(|p| top + (p - top) * fl).collect() };
                            let (surface, radii) =
                                head_surface(&grown, fw * width, g, warp, id, shade, spikelets);
                            let awns = g.awn_length_cm.map(|al| {
                                let mut rng_awns = rng_awns.clone();
                                let (sp, al) = (spikelets as usize, 0.01 * al * fl);
                                awns_mesh(&grown, &radii, sp, al, phi, &mut rng_awns, g.head_albedo)
                            });
                            heads.push(head_truth(
                                id,
                                row,
                                g,
                                grown,
                                surface,
                                &radii,
                                awns,
                                emergence,
                                [fl, fw],
                            ));
                        }
                    }
                }
                capsules.push(cap);
            }
            // Lower canopy: leaves of non-heading tillers and basal leaves.
            for _ in 0..if with_clutter { params.filler_leaves_per_row } else { 0 } {
                let base = Vector3::new(
                    xc + clipped_normal(&mut rng_leaf, 0.0, 0.02, 2.5),
                    rng_leaf.gen_range(0.0..py),
                    rng_leaf.gen_range(0.03..0.45),
                );
                let senescence = rng_leaf.gen_range(0.0..1.0f32).powf(0.7);
                let albedo = mix([0.075, 0.165, 0.045], [0.33, 0.27, 0.10], senescence);
                clutter.push(leaf(
                    base,
                    rng_leaf.gen_range(0.0..TAU),
                    rng_leaf.gen_range(0.3..1.2),
                    rng_leaf.gen_range(0.14..0.3),
                    rng_leaf.gen_range(0.008..0.015),
                    rng_leaf.gen_range(0.8..2.2),
                    rng_leaf.gen_range(-1.5..1.5),
                    albedo,
                ));
            }
        }
        if with_clutter {
            let mut rng_soil = ChaCha8Rng::seed_from_u64(stream(seed, 4));
            clutter.push(soil(px, py, &mut rng_soil));
        }

        let top_z = mature_top.max(0.3);
        let mut rng_light = ChaCha8Rng::seed_from_u64(stream(seed, 5));
        let elev = rng_light.gen_range(40.0f64..62.0).to_radians();
        let az = rng_light.gen_range(0.0..TAU);
        let lighting = Lighting {
            sun_dir: horizontal(az) * elev.cos() + Vector3::z() * elev.sin(),
            sun: [1.25, 1.2, 1.1],
            sky: [0.30, 0.34, 0.42],
            canopy_top: top_z,
            canopy_xy: [0.0, 0.0, px, py],
        };
        let plot = PlotInfo {
            plot_id: format!("sim-{}-{}", preset.name(), seed),
            bounds: Bounds { min: [0.0, 0.0, 0.0], max: [px, py, (top_z + 0.02).max(0.5)] },
            rows,
        };
        Scene { preset, seed, night, params, plot, genotypes, heads, clutter, lighting }
    }

    /// Every mesh to draw, heads first (surfaces, then awns), then clutter.
    pub fn meshes(&self) -> Vec<&SceneMesh> {
        let mut out: Vec<&SceneMesh> = self.heads.iter().map(|h| &h.surface).collect();
        out.extend(self.heads.iter().filter_map(|h| h.awns.as_ref()));
        out.extend(self.clutter.iter());
        out
    }

    /// Ground-truth rows of `gt/heads.csv`: traits in cm / cm³ / degrees, `n_points` = surface
    /// samples per head, `n_views` = views in which the head is visible according to `tally`.
    pub fn head_records(&self, tally: &VisibilityTally) -> Vec<HeadRecord> {
        self.heads
            .iter()
            .map(|h| HeadRecord {
                id: h.id,
                row: h.row,
                genotype: h.genotype.clone(),
                centre: [h.centre.x, h.centre.y, h.centre.z],
                length_cm: Some(100.0 * h.length_m),
                width_cm: Some(100.0 * h.width_m),
                volume_cm3: Some(1e6 * h.volume_m3),
                curvature: Some(h.curvature),
                inclination_deg: Some(h.inclination_deg),
                n_points: self.params.samples_per_head as u32,
                n_views: tally.views_of(h.id),
            })
            .collect()
    }
}

/// Awns: thin three-sided tubes from the spikelets on two opposite sides of the head.
fn awns_mesh(
    spine: &Spine,
    radii: &[f64],
    spikelets: usize,
    awn_length: f64,
    phi: f64,
    rng: &mut ChaCha8Rng,
    head_albedo: [f32; 3],
) -> SceneMesh {
    let mut organ = OrganMesh::default();
    let pts = &spine.points;
    let k = pts.len();
    // Reference direction around the spine: horizontal, perpendicular to the tilt azimuth.
    let side = horizontal(phi + 0.5 * PI);
    for s in 0..spikelets {
        let t = 0.15 + 0.85 * (s as f64 + 0.5) / spikelets as f64;
        let i = ((t * (k - 1) as f64).round() as usize).clamp(1, k - 2);
        let tan = (pts[i + 1] - pts[i - 1]).normalize();
        let sign = if s % 2 == 0 { 1.0 } else { -1.0 };
        let radial = (side - tan * tan.dot(&side)).normalize() * sign;
        let radial = nalgebra::Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(tan),
            rng.gen_range(-0.4..0.4),
        ) * radial;
        let r = radii.get(i - 1).copied().unwrap_or(0.0);
        let root = pts[i] + radial * (0.8 * r);
        let spread = (0.45 - 0.3 * t) * rng.gen_range(0.7..1.3);
        let dir = (tan * spread.cos() + radial * spread.sin()).normalize();
        let len = awn_length * (0.6 + 0.4 * t) * rng.gen_range(0.8..1.1);
        let mid = root + dir * (0.5 * len) - Vector3::z() * (0.03 * len);
        let end = root + dir * len - Vector3::z() * (0.1 * len);
        organ_append(&mut organ, &tube(&[root, mid, end], |t| 0.00028 * (1.0 - 0.7 * t), 3, false));
    }
    let albedo = mix(head_albedo, [0.62, 0.58, 0.40], 0.4);
    SceneMesh::new(organ, Material::Awn, 0, albedo)
}

fn organ_append(dst: &mut OrganMesh, src: &OrganMesh) {
    dst.mesh.append(&src.mesh);
    dst.uv.extend_from_slice(&src.uv);
}

/// Soil: a gently undulating height field well beyond the plot (so every view is filled), with
/// per-vertex albedo variation (moisture, organic matter); fine texture comes from the shader.
fn soil(px: f64, py: f64, rng: &mut ChaCha8Rng) -> SceneMesh {
    let margin = 2.5;
    let cell = 0.05;
    let (x0, y0) = (-margin, -margin);
    let nx = ((px + 2.0 * margin) / cell).ceil() as u32;
    let ny = ((py + 2.0 * margin) / cell).ceil() as u32;
    let phases: [f64; 4] =
        [rng.gen_range(0.0..TAU), rng.gen_range(0.0..TAU), rng.gen_range(0.0..TAU), rng.gen_range(0.0..TAU)];
    let mut mesh = TriMesh::default();
    let mut uv = Vec::new();
    let mut albedo = Vec::new();
    for j in 0..=ny {
        for i in 0..=nx {
            let x = x0 + i as f64 * cell;
            let y = y0 + j as f64 * cell;
            let z = 0.006 * ((x * 7.0 + phases[0]).sin() * (y * 5.0 + phases[1]).cos())
                + 0.003 * (x * 23.0 + y * 17.0 + phases[2]).sin()
                + rng.gen_range(-0.002..0.002);
            mesh.vertices.push(Vector3::new(x, y, z - 0.006));
            uv.push([x as f32, y as f32]);
            let moist = 0.5 + 0.5 * ((x * 3.1 + phases[3]).sin() * (y * 2.3 - phases[0]).sin()) as f32;
            let var = rng.gen_range(0.9..1.1f32);
            albedo.push(scale(mix([0.30, 0.23, 0.16], [0.20, 0.15, 0.10], moist), var));
        }
    }
    let v = |i: u32, j: u32| j * (nx + 1) + i;
    for j in 0..ny {
        for i in 0..nx {
            mesh.triangles.push([v(i, j), v(i + 1, j), v(i + 1, j + 1)]);
            mesh.triangles.push([v(i, j), v(i + 1, j + 1), v(i, j + 1)]);
        }
    }
    let normals = mesh.vertex_normals();
    SceneMesh { mesh, normals, albedo, uv, material: Material::Soil, instance: 0, pattern: 1.0 }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// One-way ANOVA F statistic of `groups`.
    fn anova_f(groups: &[Vec<f64>]) -> f64 {
        let all: Vec<f64> = groups.iter().flatten().copied().collect();
        let n = all.len() as f64;
        let k = groups.len() as f64;
        let grand = all.iter().sum::<f64>() / n;
        let mut ssb = 0.0;
        let mut ssw = 0.0;
        for g in groups {
            let m = g.iter().sum::<f64>() / g.len() as f64;
            ssb += g.len() as f64 * (m - grand).powi(2);
            ssw += g.iter().map(|x| (x - m).powi(2)).sum::<f64>();
        }
        (ssb / (k - 1.0)) / (ssw / (n - k))
    }

    #[test]
    fn anova_f_of_known_groups() {
        // Groups {1,2,3}, {4,5,6}: SSB = 13.5 (df 1), SSW = 4 (df 4) -> F = 13.5.
        let f = anova_f(&[vec![1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0]]);
        assert!((f - 13.5).abs() < 1e-12);
    }

    #[test]
    fn rows_differ_in_length_and_width_small_preset() {
        let s = Scene::generate(Preset::Small, 7);
        assert_eq!(s.plot.rows.len(), 6);
        assert!((100..=125).contains(&s.heads.len()), "{} heads", s.heads.len());
        let by_row = |f: &dyn Fn(&HeadTruth) -> f64| -> Vec<Vec<f64>> {
            (1..=6).map(|r| s.heads.iter().filter(|h| h.row == r).map(f).collect()).collect()
        };
        let lengths = by_row(&|h| h.length_m * 100.0);
        let widths = by_row(&|h| h.width_m * 100.0);
        for g in &lengths {
            assert!(g.len() >= 15, "row with {} heads", g.len());
        }
        // F(5, ~114) critical value at p = 0.001 is about 4.4; the genotypes differ by far more.
        let fl = anova_f(&lengths);
        let fw = anova_f(&widths);
        eprintln!("small preset, seed 7: ANOVA F length = {fl:.1}, width = {fw:.1}");
        assert!(fl > 50.0, "length F = {fl}");
        assert!(fw > 20.0, "width F = {fw}");
        // Genotype means lie in the documented ranges.
        for g in &s.genotypes {
            assert!((6.0..=12.0).contains(&g.length_cm.0) && (0.8..=1.8).contains(&g.width_cm.0), "{g:?}");
        }
    }

    #[test]
    fn head_truth_is_consistent_with_its_mesh() {
        let s = Scene::generate(Preset::Tiny, 3);
        assert!(s.heads.len() >= 30, "{} heads", s.heads.len());
        for (i, h) in s.heads.iter().enumerate() {
            assert_eq!(h.id as usize, i + 1);
            assert!(h.surface.mesh.is_closed(), "head {} mesh not closed", h.id);
            assert!(h.volume_m3 > 0.0);
            assert!((0.04..0.14).contains(&h.length_m), "length {}", h.length_m);
            assert!((0.006..0.02).contains(&h.width_m), "width {}", h.width_m);
            assert!(h.curvature >= 1.0 && h.curvature < 1.2);
            assert!((0.0..=90.0).contains(&h.inclination_deg));
            // The volume lies between those of the inscribed and circumscribed cylinders' bounds:
            // below a cylinder of the same length and width, above 20 % of it.
            let cyl = PI * (0.5 * h.width_m).powi(2) * h.length_m;
            assert!(
                h.volume_m3 < cyl && h.volume_m3 > 0.2 * cyl,
                "volume {} vs cylinder {}",
                h.volume_m3,
                cyl
            );
            // The solid centroid is inside the head's bounds, near the spine middle.
            let (lo, hi) = h.surface.mesh.bounds().unwrap();
            assert!((0..3).all(|k| h.centre[k] >= lo[k] && h.centre[k] <= hi[k]));
            let row = &s.plot.rows[h.row as usize - 1];
            assert_eq!(row.genotype, h.genotype);
        }
    }

    #[test]
    fn heads_do_not_intersect() {
        let s = Scene::generate(Preset::Small, 11);
        let caps: Vec<Capsules> = s.heads.iter().map(|h| Capsules::new(&h.spine, 0.5 * h.width_m)).collect();
        for i in 0..caps.len() {
            for j in i + 1..caps.len() {
                assert!(!caps[i].too_close(&caps[j], 0.0), "heads {} and {} overlap", i + 1, j + 1);
            }
        }
    }

    #[test]
    fn surface_samples_are_seeded_and_on_the_head() {
        let s = Scene::generate(Preset::Tiny, 5);
        let h = &s.heads[0];
        let a = h.surface_samples(300, 5);
        assert_eq!(a, h.surface_samples(300, 5));
        assert_ne!(a, h.surface_samples(300, 6));
        for p in &a {
            let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            assert!(h.surface.mesh.distance_to(&p) < 1e-6);
        }
    }

    /// FNV-1a over the bits of everything `Scene::generate` draws: every head's truth, spine,
    /// surface and awn meshes (vertices, normals, albedo, uv, triangles), the clutter meshes,
    /// lighting and plot bounds.
    pub(crate) fn scene_digest(s: &Scene) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |x: u64| {
            for b in x.to_le_bytes() {
                h ^= b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        fn mesh(eat: &mut impl FnMut(u64), m: &SceneMesh) {
            eat(m.instance as u64);
            eat(m.pattern.to_bits() as u64);
            eat(m.mesh.vertices.len() as u64);
            for v in &m.mesh.vertices {
                (0..3).for_each(|k| eat(v[k].to_bits()));
            }
            for n in &m.normals {
                (0..3).for_each(|k| eat(n[k].to_bits()));
            }
            for a in &m.albedo {
                a.iter().for_each(|x| eat(x.to_bits() as u64));
            }
            for u in &m.uv {
                u.iter().for_each(|x| eat(x.to_bits() as u64));
            }
            for t in &m.mesh.triangles {
                t.iter().for_each(|&i| eat(i as u64));
            }
        }
        eat(s.heads.len() as u64);
        for hd in &s.heads {
            eat(hd.id as u64);
            eat(hd.row as u64);
            for x in [hd.length_m, hd.width_m, hd.volume_m3, hd.curvature, hd.inclination_deg] {
                eat(x.to_bits());
            }
            (0..3).for_each(|k| eat(hd.centre[k].to_bits()));
            for p in &hd.spine.points {
                (0..3).for_each(|k| eat(p[k].to_bits()));
            }
            mesh(&mut eat, &hd.surface);
            if let Some(a) = &hd.awns {
                mesh(&mut eat, a);
            }
        }
        eat(s.clutter.len() as u64);
        for m in &s.clutter {
            mesh(&mut eat, m);
        }
        let l = &s.lighting;
        (0..3).for_each(|k| eat(l.sun_dir[k].to_bits()));
        eat(l.canopy_top.to_bits());
        for x in s.plot.bounds.max {
            eat(x.to_bits());
        }
        h
    }

    /// `Scene::generate` (the mature plot) is bit for bit what it was before the season's growth
    /// model: digests computed on main (0b72a86) before it was added. A change here moves
    /// every published dataset and figure: do not update the digests lightly.
    #[test]
    fn generate_is_unchanged_digest() {
        for (preset, seed, want) in [
            (Preset::Tiny, 3, 0xafc1_601e_13bd_4a22u64),
            (Preset::Tiny, 9, 0x6ce2_2ad5_dc50_ba47),
            (Preset::Small, 7, 0xe7cc_84bc_1135_230d),
            (Preset::Plot, 1, 0x0bb1_bacb_be21_ac4a),
        ] {
            let s = Scene::generate(preset, seed);
            assert_eq!(s.night, None);
            assert!(s.heads.iter().all(|h| h.growth_fraction == [1.0, 1.0]));
            let d = scene_digest(&s);
            assert_eq!(d, want, "{preset} seed {seed}: digest {d:#018x}");
        }
    }

    #[test]
    fn generation_is_deterministic() {
        let a = Scene::generate(Preset::Tiny, 9);
        let b = Scene::generate(Preset::Tiny, 9);
        let c = Scene::generate(Preset::Tiny, 10);
        let key =
            |s: &Scene| s.heads.iter().map(|h| (h.length_m, h.width_m, h.volume_m3)).collect::<Vec<_>>();
        assert_eq!(key(&a), key(&b));
        assert_eq!(a.clutter.len(), b.clutter.len());
        assert_ne!(key(&a), key(&c));
    }
}
