//! The CPU renderer: RGB, per-pixel head ids and depth of one view, and per-head visibility.
//!
//! Pipeline per view: project every mesh (near-plane clipping), bin triangles into 32 x 32 px
//! tiles, rasterize each tile into a 9-sample z-buffer (edge functions, top-left rule), shade
//! each triangle covering a pixel once at the centroid of its samples (MSAA: procedural texture,
//! sun with shadow map, sky with canopy occlusion), weight it by its sample coverage
//! (anti-aliasing), then apply the sensor (vignetting, shot and read noise, sRGB, 8 bit).
//! Bands of tile rows run in parallel on rayon; each tile's noise comes from its own
//! `ChaCha8Rng` seeded by `(seed, view name, tile index)` and drawn in pixel order, so images
//! are byte-identical whatever the scheduling.
//!
//! Labels and depth are those of the pixel centre sample: `labels[j * width + i]` is the head id
//! seen through `(i + 0.5, j + 0.5)` (0 for anything else: soil, leaves, stems, awns), and
//! `depth` its camera z in metres (`f32::INFINITY` where nothing is hit).
//!
//! Visibility of head k in a view = pixels labelled k / pixels whose centre head k covers when
//! rendered alone. The silhouette is counted over the head's own bounding box, also outside the
//! image, so a head cut by the image border is only partly visible.

use image::RgbImage;
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::raster::{
    bin, centre_coverage, project, raster_tile, Projected, TileBuffer, EMPTY, N_SAMPLES, SAMPLES, TILE,
};
use super::scene::{stream, Scene, SceneMesh};
use super::shade::{encode_u8, shade, Sensor, ShadowMap};
use wheat3dgs_core::geometry::View;
use wheat3dgs_core::store::masks::ViewMasks;

/// Visible and unoccluded pixel counts of one head in one view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeadVisibility {
    pub id: u32,
    /// Pixels labelled with this head.
    pub visible_px: u64,
    /// Pixels of its silhouette when rendered alone (also counted outside the image).
    pub silhouette_px: u64,
}

impl HeadVisibility {
    /// `visible_px / silhouette_px` (0 for an empty silhouette).
    pub fn fraction(&self) -> f64 {
        if self.silhouette_px == 0 {
            0.0
        } else {
            self.visible_px as f64 / self.silhouette_px as f64
        }
    }
}

/// One rendered view.
#[derive(Clone, Debug)]
pub struct Render {
    pub view: String,
    pub width: u32,
    pub height: u32,
    pub rgb: RgbImage,
    /// Head id per pixel, row-major, 0 = no head.
    pub labels: Vec<u32>,
    /// Camera z per pixel in metres, `f32::INFINITY` where nothing is hit.
    pub depth: Vec<f32>,
    /// One entry per head of the scene, in id order.
    pub visibility: Vec<HeadVisibility>,
}

impl Render {
    /// World point seen through the centre of pixel `(x, y)` of `view`; `None` for background
    /// or outside the image.
    pub fn back_project(&self, view: &View, x: u32, y: u32) -> Option<Vector3<f64>> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let z = self.depth[(y * self.width + x) as usize];
        if !z.is_finite() {
            return None;
        }
        let ray = view.intrinsics.unproject(x as f64 + 0.5, y as f64 + 0.5);
        Some(view.pose.cam_to_world(&(ray * z as f64)))
    }
}

/// Switches for the parts of the image model (all on for datasets).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RenderOptions {
    /// Shot and read noise of the sensor.
    pub noise: bool,
    /// cos^4 fall-off towards the image corners.
    pub vignetting: bool,
    /// Sun shadows.
    pub shadows: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { noise: true, vignetting: true, shadows: true }
    }
}

/// A renderer for one scene: holds the draw list and the sun's shadow map, which all views
/// share.
pub struct Renderer<'a> {
    scene: &'a Scene,
    meshes: Vec<&'a SceneMesh>,
    shadow: SharedShadow,
    sensor: Sensor,
}

/// The sun's shadow map of one scene, shareable between renderers of that scene (building it
/// is the expensive part of [`Renderer::new`]).
#[derive(Clone)]
pub struct SharedShadow(std::sync::Arc<ShadowMap>);

impl std::fmt::Debug for SharedShadow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SharedShadow")
    }
}

impl std::fmt::Debug for Renderer<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer").field("meshes", &self.meshes.len()).field("sensor", &self.sensor).finish()
    }
}

/// FNV-1a of a view name, to derive per-view noise streams.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

impl<'a> Renderer<'a> {
    pub fn new(scene: &'a Scene) -> Self {
        let meshes = scene.meshes();
        let b = &scene.plot.bounds;
        let margin = 0.3;
        let lo = Vector3::new(b.min[0] - margin, b.min[1] - margin, b.min[2] - 0.02);
        let hi = Vector3::new(b.max[0] + margin, b.max[1] + margin, b.max[2] + 0.05);
        let shadow = ShadowMap::build(&meshes, &scene.lighting, lo, hi, scene.params.shadow_map_size);
        Self { scene, meshes, shadow: SharedShadow(std::sync::Arc::new(shadow)), sensor: Sensor::default() }
    }

    /// A renderer of `scene` reusing `shadow`, which must come from [`Renderer::shadow`] of a
    /// renderer of the same scene.
    pub fn with_shadow(scene: &'a Scene, shadow: SharedShadow) -> Self {
        Self { scene, meshes: scene.meshes(), shadow, sensor: Sensor::default() }
    }

    /// The shadow map, to build further renderers of the same scene cheaply.
    pub fn shadow(&self) -> SharedShadow {
        self.shadow.clone()
    }

    /// Renders `view` with the full image model; `seed` drives the sensor noise.
    pub fn render(&self, view: &View, seed: u64) -> Render {
        self.render_with(view, seed, RenderOptions::default())
    }

    /// Renders `view` with the parts of the image model selected by `opts`.
    pub fn render_with(&self, view: &View, seed: u64, opts: RenderOptions) -> Render {
        let k = view.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        if w == 0 || h == 0 {
            return Render {
                view: view.name.clone(),
                width: k.width,
                height: k.height,
                rgb: RgbImage::new(k.width, k.height),
                labels: Vec::new(),
                depth: Vec::new(),
                visibility: Vec::new(),
            };
        }
        let tri_meshes: Vec<_> = self.meshes.iter().map(|m| &m.mesh).collect();
        let proj = project(&tri_meshes, view);
        let bins = bin(&proj.tris, 0..proj.tris.len(), w, h);
        let eye = view.pose.centre();
        let light = &self.scene.lighting;
        let shadow = opts.shadows.then_some(&*self.shadow.0);
        let noise_seed = stream(seed, name_hash(&view.name));
        let sensor = self.sensor;
        let mut rgb = vec![0u8; w * h * 3];
        let mut labels = vec![0u32; w * h];
        let mut depth = vec![f32::INFINITY; w * h];
        let tiles_x = bins.tiles_x;
        rgb.par_chunks_mut(w * TILE * 3)
            .zip(labels.par_chunks_mut(w * TILE))
            .zip(depth.par_chunks_mut(w * TILE))
            .enumerate()
            .for_each(|(ty, ((rgb_band, label_band), depth_band))| {
                let rows = label_band.len() / w;
                let mut buf = TileBuffer::new();
                for tx in 0..tiles_x {
                    let x0 = tx * TILE;
                    let tw = TILE.min(w - x0);
                    let y0 = ty * TILE;
                    raster_tile(&proj.tris, &bins.bins[ty * tiles_x + tx], x0, y0, tw, rows, &mut buf);
                    let mut rng = ChaCha8Rng::seed_from_u64(stream(noise_seed, (ty * tiles_x + tx) as u64));
                    for y in 0..rows {
                        for x in 0..tw {
                            let (px, py) = (x0 + x, y0 + y);
                            // Group the samples by triangle (MSAA): each triangle is shaded
                            // once, at the centroid of its samples, weighted by their count.
                            let mut groups = [(EMPTY, 0u32, 0.0f64, 0.0f64); N_SAMPLES];
                            let mut n_groups = 0;
                            for (s, off) in SAMPLES.iter().enumerate() {
                                let ti = buf.tri[buf.at(x, y, s)];
                                if ti == EMPTY {
                                    continue;
                                }
                                let g = match groups[..n_groups].iter().position(|g| g.0 == ti) {
                                    Some(g) => g,
                                    None => {
                                        groups[n_groups].0 = ti;
                                        n_groups += 1;
                                        n_groups - 1
                                    }
                                };
                                groups[g].1 += 1;
                                groups[g].2 += off[0];
                                groups[g].3 += off[1];
                            }
                            let mut acc = [0.0f32; 3];
                            for &(ti, count, sx, sy) in &groups[..n_groups] {
                                let t = &proj.tris[ti as usize];
                                let q = [px as f64 + sx / count as f64, py as f64 + sy / count as f64];
                                let b = t.source_bary(&t.bary(q), &proj.clip);
                                let c = shade(
                                    self.meshes[t.mesh as usize],
                                    t.tri as usize,
                                    b,
                                    &eye,
                                    light,
                                    shadow,
                                );
                                for c2 in 0..3 {
                                    acc[c2] += c[c2] * count as f32;
                                }
                            }
                            let i = y * w + px;
                            let centre = buf.tri[buf.at(x, y, 0)];
                            if centre != EMPTY {
                                let t = &proj.tris[centre as usize];
                                label_band[i] = self.meshes[t.mesh as usize].instance;
                                depth_band[i] = buf.depth[buf.at(x, y, 0)];
                            }
                            let mut gain = sensor.exposure / N_SAMPLES as f32;
                            if opts.vignetting {
                                let rx = (px as f64 + 0.5 - k.cx) / k.fx;
                                let ry = (py as f64 + 0.5 - k.cy) / k.fy;
                                gain *= (1.0 / (1.0 + rx * rx + ry * ry)).powi(2) as f32;
                            }
                            for c2 in 0..3 {
                                let v = acc[c2] * gain;
                                let n: f32 = StandardNormal.sample(&mut rng);
                                let v = if opts.noise {
                                    let sigma = (sensor.read_sigma * sensor.read_sigma
                                        + sensor.shot_gain * v.max(0.0))
                                    .sqrt();
                                    v + sigma * n
                                } else {
                                    v
                                };
                                rgb_band[3 * i + c2] = encode_u8(v);
                            }
                        }
                    }
                }
            });
        let visibility = self.visibility(&proj, &labels, w, h);
        let rgb =
            RgbImage::from_raw(k.width, k.height, rgb).unwrap_or_else(|| RgbImage::new(k.width, k.height));
        Render { view: view.name.clone(), width: k.width, height: k.height, rgb, labels, depth, visibility }
    }

    fn visibility(
        &self,
        proj: &Projected,
        labels: &[u32],
        width: usize,
        height: usize,
    ) -> Vec<HeadVisibility> {
        let heads = &self.scene.heads;
        // Ids have gaps in a night's scene (heads not yet emerged): index by id.
        let max_id = heads.iter().map(|h| h.id as usize).max().unwrap_or(0);
        let mut visible = vec![0u64; max_id + 1];
        for &l in labels {
            if let Some(v) = visible.get_mut(l as usize) {
                *v += 1;
            }
        }
        // Heads' surfaces are the first meshes of the draw list, in id order.
        (0..heads.len())
            .into_par_iter()
            .map(|i| HeadVisibility {
                id: heads[i].id,
                visible_px: visible.get(heads[i].id as usize).copied().unwrap_or(0),
                silhouette_px: centre_coverage(&proj.tris, proj.ranges[i].clone(), width, height),
            })
            .collect()
    }
}

/// Renders one view of `scene` (builds the shadow map each call; use [`Renderer`] for many
/// views).
pub fn render(scene: &Scene, view: &View, seed: u64) -> Render {
    Renderer::new(scene).render(view, seed)
}

/// Ground-truth instance masks of a render: one instance per visible head (id = head id,
/// score 1, COCO RLE), with its visibility fraction.
pub fn render_masks(render: &Render) -> ViewMasks {
    let mut masks = ViewMasks::from_labels(render.view.clone(), render.width, render.height, &render.labels);
    for inst in &mut masks.instances {
        inst.visibility = render.visibility.iter().find(|v| v.id == inst.id).map(|v| v.fraction());
    }
    masks
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{uv_sphere, TriMesh};
    use crate::plant::OrganMesh;
    use crate::rig;
    use crate::scene::{Lighting, Material};
    use crate::shade::srgb_decode;
    use crate::Preset;
    use wheat3dgs_core::geometry::{Intrinsics, Pose};

    fn test_view(w: u32, h: u32, f: f64, pose: Pose) -> View {
        View {
            name: "test".into(),
            camera: 1,
            position: 1,
            intrinsics: Intrinsics {
                width: w,
                height: h,
                fx: f,
                fy: f,
                cx: w as f64 / 2.0,
                cy: h as f64 / 2.0,
                dist: [0.0; 5],
            },
            pose,
        }
    }

    /// A scene holding only `meshes`, lit head-on from `sun`, no canopy darkening.
    fn bare_scene(meshes: Vec<SceneMesh>, sun: Vector3<f64>) -> Scene {
        let mut s = Scene::generate(Preset::Tiny, 0);
        s.heads.clear();
        s.clutter = meshes;
        s.lighting = Lighting {
            sun_dir: sun.normalize(),
            sun: [1.0, 1.0, 1.0],
            sky: [0.2, 0.2, 0.2],
            canopy_top: 0.0,
            canopy_xy: [100.0, 100.0, 101.0, 101.0],
        };
        s
    }

    fn flat(mesh: TriMesh, instance: u32) -> SceneMesh {
        SceneMesh::new(OrganMesh { mesh, uv: vec![] }, Material::Flat, instance, [0.5, 0.5, 0.5])
    }

    const PLAIN: RenderOptions = RenderOptions { noise: false, vignetting: false, shadows: false };

    #[test]
    fn sphere_silhouette_matches_projected_ellipse_area() {
        // A sphere of radius r at camera-frame centre c projects to an ellipse of area
        // pi f^2 r^2 sqrt(|c|^2 - r^2) / (c_z^2 - r^2)^(3/2). Pixel count within 1 %.
        let pose = Pose::look_at(Vector3::new(0.2, -0.3, 3.0), Vector3::new(0.0, 0.0, 0.0), Vector3::x());
        let f = 600.0;
        let view = test_view(400, 300, f, pose);
        for (cam_centre, r) in [(Vector3::new(0.0, 0.0, 2.5), 0.1), (Vector3::new(0.35, -0.2, 2.2), 0.08)] {
            let world = pose.cam_to_world(&cam_centre);
            let scene = bare_scene(vec![flat(uv_sphere(world, r, 128, 256), 1)], Vector3::z());
            let out = Renderer::new(&scene).render_with(&view, 0, PLAIN);
            let count = out.labels.iter().filter(|&&l| l == 1).count() as f64;
            let d2 = cam_centre.norm_squared();
            let cz2 = cam_centre.z * cam_centre.z;
            let area = std::f64::consts::PI * f * f * r * r * (d2 - r * r).sqrt() / (cz2 - r * r).powf(1.5);
            let rel = (count - area) / area;
            assert!(
                rel.abs() < 0.01,
                "sphere at {cam_centre:?}: {count} px vs {area:.1} analytic ({rel:+.4})"
            );
        }
    }

    #[test]
    fn plane_depth_is_exact_at_every_pixel() {
        // The ground plane z = 0 seen by an oblique camera: every pixel centre's depth equals the
        // analytic ray-plane intersection to 2e-6 relative (f32 storage).
        let big = 20.0;
        let ground = TriMesh {
            vertices: vec![
                Vector3::new(-big, -big, 0.0),
                Vector3::new(big, -big, 0.0),
                Vector3::new(big, big, 0.0),
                Vector3::new(-big, big, 0.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        let pose = Pose::look_at(Vector3::new(0.4, -1.0, 2.5), Vector3::new(0.0, 0.3, 0.0), Vector3::y());
        let view = test_view(96, 72, 90.0, pose);
        let scene = bare_scene(vec![flat(ground, 0)], Vector3::z());
        let out = Renderer::new(&scene).render_with(&view, 0, PLAIN);
        let c = pose.centre();
        for y in 0..72u32 {
            for x in 0..96u32 {
                let ray_cam = view.intrinsics.unproject(x as f64 + 0.5, y as f64 + 0.5);
                let ray_world = pose.rotation.inverse() * ray_cam;
                let t = -c.z / ray_world.z; // camera z of the hit, since ray_cam.z = 1
                let got = out.depth[(y * 96 + x) as usize] as f64;
                assert!(((got - t) / t).abs() < 2e-6, "pixel ({x}, {y}): depth {got} vs {t}");
            }
        }
    }

    #[test]
    fn edge_pixels_are_covered_in_proportion() {
        // A camera-facing plane whose right edge sits at x = 20 + f in pixel coordinates; the
        // pixel straddling the edge has a value proportional to the covered fraction f. The
        // 9-sample pattern resolves coverage to within 0.1 (u8 quantisation included).
        let (w, h, focal, z) = (40u32, 20u32, 100.0, 1.0);
        let mut prev = -1.0;
        for frac in [0.1, 0.3, 0.5, 0.7, 0.9] {
            let x_edge = 20.0 + frac; // pixel coordinates
            let xe = (x_edge - w as f64 / 2.0) / focal * z;
            let mesh = TriMesh {
                vertices: vec![
                    Vector3::new(-5.0, -5.0, z),
                    Vector3::new(xe, -5.0, z),
                    Vector3::new(xe, 5.0, z),
                    Vector3::new(-5.0, 5.0, z),
                ],
                triangles: vec![[0, 2, 1], [0, 3, 2]],
            };
            let mut m = flat(mesh, 0);
            m.normals = vec![-Vector3::z(); 4];
            let scene = bare_scene(vec![m], -Vector3::z());
            let out = Renderer::new(&scene).render_with(&test_view(w, h, focal, Pose::identity()), 0, PLAIN);
            let lin = |x: u32| srgb_decode(out.rgb.get_pixel(x, 10)[0] as f32 / 255.0) as f64;
            let inside = lin(10);
            assert!(inside > 0.2);
            assert_eq!(lin(30), 0.0);
            let coverage = lin(20) / inside;
            assert!((coverage - frac).abs() < 0.1, "edge at +{frac}: coverage {coverage:.3}");
            assert!(coverage > prev, "coverage must grow with the covered fraction");
            prev = coverage;
        }
    }

    #[test]
    fn mask_pixels_back_project_onto_their_head() {
        // Every pixel labelled k lies on head k's mesh: distance below 0.05 mm (f32 depth at
        // about 4 m is good to ~1e-6 m).
        let scene = Scene::generate(Preset::Tiny, 21);
        let views = rig::views(Preset::Tiny, &scene.plot);
        let renderer = Renderer::new(&scene);
        let mut checked = 0;
        for view in [&views[0], &views[19], &views[34]] {
            let out = renderer.render(view, 1);
            for y in 0..out.height {
                for x in 0..out.width {
                    let k = out.labels[(y * out.width + x) as usize];
                    if k == 0 {
                        continue;
                    }
                    let p = out.back_project(view, x, y).expect("labelled pixel has depth");
                    let d = scene.heads[k as usize - 1].surface.mesh.distance_to(&p);
                    assert!(d < 5e-5, "{}: pixel ({x}, {y}) of head {k} is {d} m off its mesh", view.name);
                    checked += 1;
                }
            }
        }
        assert!(checked > 100, "only {checked} head pixels");
    }

    #[test]
    fn visibility_is_one_alone_and_drops_when_occluded() {
        let mut scene = Scene::generate(Preset::Tiny, 4);
        scene.heads.truncate(1);
        scene.heads[0].awns = None; // awns would occlude parts of their own head
        scene.clutter.clear();
        let h = &scene.heads[0];
        let c = h.centre;
        // Camera 0.6 m to the side of the head, looking at it horizontally; the image spans
        // 0.24 x 0.18 m there, more than any head.
        let pose = Pose::look_at(c + Vector3::new(0.6, 0.0, 0.0), c, Vector3::z());
        let view = test_view(120, 90, 300.0, pose);
        let alone = Renderer::new(&scene).render_with(&view, 0, PLAIN);
        let v = alone.visibility[0];
        assert!(v.silhouette_px > 50, "{v:?}");
        assert_eq!(v.visible_px, v.silhouette_px);
        assert_eq!(v.fraction(), 1.0);
        // An opaque sheet between camera and head covering the half-space x_cam < 0.
        let cam_to_world = |p: Vector3<f64>| pose.cam_to_world(&p);
        let z = 0.2;
        let sheet = TriMesh {
            vertices: vec![
                cam_to_world(Vector3::new(-1.0, -1.0, z)),
                cam_to_world(Vector3::new(0.0, -1.0, z)),
                cam_to_world(Vector3::new(0.0, 1.0, z)),
                cam_to_world(Vector3::new(-1.0, 1.0, z)),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        scene.clutter.push(flat(sheet, 0));
        let occluded = Renderer::new(&scene).render_with(&view, 0, PLAIN);
        let o = occluded.visibility[0];
        assert_eq!(o.silhouette_px, v.silhouette_px);
        assert!(o.fraction() > 0.05 && o.fraction() < 0.95, "{o:?}");
        let masks = render_masks(&occluded);
        assert_eq!(masks.instances.len(), 1);
        assert_eq!(masks.instances[0].area, o.visible_px);
        assert_eq!(masks.instances[0].visibility, Some(o.fraction()));
    }

    #[test]
    fn renders_are_deterministic_per_seed() {
        let scene = Scene::generate(Preset::Tiny, 8);
        let views = rig::views(Preset::Tiny, &scene.plot);
        let r = Renderer::new(&scene);
        let a = r.render(&views[5], 3);
        let b = r.render(&views[5], 3);
        assert_eq!(a.rgb.as_raw(), b.rgb.as_raw());
        assert_eq!(a.labels, b.labels);
        assert_eq!(
            a.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
            b.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(a.visibility, b.visibility);
        // Another seed changes the sensor noise only.
        let c = r.render(&views[5], 4);
        assert_ne!(a.rgb.as_raw(), c.rgb.as_raw());
        assert_eq!(a.labels, c.labels);
        // A fresh renderer of a regenerated scene gives the same bytes.
        let scene2 = Scene::generate(Preset::Tiny, 8);
        let d = render(&scene2, &views[5], 3);
        assert_eq!(a.rgb.as_raw(), d.rgb.as_raw());
    }

    #[test]
    fn tiny_preset_renders_all_36_views_with_heads_visible() {
        let scene = Scene::generate(Preset::Tiny, 1);
        let views = rig::views(Preset::Tiny, &scene.plot);
        assert_eq!(views.len(), 36);
        let renderer = Renderer::new(&scene);
        let n = scene.heads.len();
        let mut seen_by_held_out = vec![false; n];
        for view in &views {
            let out = renderer.render(view, 1);
            assert_eq!(out.labels.len(), (out.width * out.height) as usize);
            assert!(out.depth.iter().all(|d| d.is_finite()), "{}: background visible", view.name);
            for v in &out.visibility {
                assert!(v.visible_px <= v.silhouette_px, "{}: {v:?}", view.name);
            }
            let visible = out.visibility.iter().filter(|v| v.visible_px > 0).count();
            assert!(visible * 10 >= n * 7, "{}: only {visible} of {n} heads visible", view.name);
            if view.on_held_out_camera() {
                for v in &out.visibility {
                    seen_by_held_out[v.id as usize - 1] |= v.visible_px > 0;
                }
            }
            // The image is not flat: heads, leaves and soil give contrast.
            let lum: Vec<f64> = out.rgb.pixels().map(|p| p[1] as f64).collect();
            let mean = lum.iter().sum::<f64>() / lum.len() as f64;
            let sd = (lum.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lum.len() as f64).sqrt();
            assert!(mean > 30.0 && mean < 220.0 && sd > 5.0, "{}: mean {mean:.1}, sd {sd:.1}", view.name);
        }
        assert!(seen_by_held_out.iter().filter(|&&s| s).count() * 10 >= n * 8);
    }
}
