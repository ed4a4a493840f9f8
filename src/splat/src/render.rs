//! The CPU reference renderer: runs stages 1–5 forward ([`render`]) and stage 6 backward
//! ([`backward`]), checking inputs once at the top; the stage functions themselves
//! ([`super::project`], [`super::tiles`], [`super::raster`]) assume valid inputs, as GPU kernels
//! would.

use super::camera::SplatCamera;
use super::model::{GaussianGrads, Gaussians, ModelError, MAX_SH_DEGREE};
use super::project::{project, project_backward, Projected};
use super::raster::{rasterize, rasterize_backward, RasterOutput};
use super::tiles::{intersect, Intersections, TileGrid};

/// Renderer parameters. Defaults are the reference's (see `reference-notes.md`) except `near`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Active SH degree, 0..=3 (training raises it one step every 1 000 iterations).
    pub sh_degree: u32,
    /// Colour composited behind the Gaussians (RGB, linear 0..1).
    pub background: [f32; 3],
    /// Gaussians with camera-space `z <= near` are culled. Default 0.01 (gsplat's): the
    /// reference's 0.2 is in arbitrary COLMAP units, ours are metres and the rig's cameras can
    /// be closer than 0.2 m to the canopy.
    pub near: f32,
    /// Added to both diagonal entries of every 2D covariance, pixels² (0.3).
    pub dilation: f32,
    /// Contributions with smaller alpha are skipped (1/255). 0 gives the smooth configuration
    /// used by the finite-difference tests: every Gaussian reaches every pixel of the image.
    pub alpha_min: f32,
    /// Alpha is clamped to at most this (0.99).
    pub alpha_max: f32,
    /// Compositing stops before a Gaussian that would take the transmittance below this (1e-4).
    pub t_min: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            sh_degree: MAX_SH_DEGREE,
            background: [0.0; 3],
            near: 0.01,
            dilation: 0.3,
            alpha_min: 1.0 / 255.0,
            alpha_max: 0.99,
            t_min: 1e-4,
        }
    }
}

impl RenderOptions {
    /// Checks every field's range; the message names the field, the expected range and the value.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |field: &str, want: &str, v: f32| {
            Err(RenderError::Options(format!("{field}: expected {want}, found {v}")))
        };
        if self.sh_degree > MAX_SH_DEGREE {
            return Err(RenderError::Options(format!(
                "sh_degree: expected 0..={MAX_SH_DEGREE}, found {}",
                self.sh_degree
            )));
        }
        if let Some(&v) = self.background.iter().find(|v| !v.is_finite()) {
            return bad("background", "finite values", v);
        }
        if !(self.near > 0.0 && self.near.is_finite()) {
            return bad("near", "a positive finite distance", self.near);
        }
        if !(self.dilation >= 0.0 && self.dilation.is_finite()) {
            return bad("dilation", "a finite value >= 0", self.dilation);
        }
        if !(0.0..1.0).contains(&self.alpha_min) {
            return bad("alpha_min", "0 <= alpha_min < 1", self.alpha_min);
        }
        if !(self.alpha_max > self.alpha_min && self.alpha_max < 1.0) {
            return bad("alpha_max", "alpha_min < alpha_max < 1", self.alpha_max);
        }
        if !(0.0..1.0).contains(&self.t_min) {
            return bad("t_min", "0 <= t_min < 1", self.t_min);
        }
        Ok(())
    }
}

/// Error of the renderer's entry points (bad camera, options, model or gradient buffers).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    #[error("camera: {0}")]
    Camera(String),
    #[error("render options: {0}")]
    Options(String),
    #[error("model: {err}")]
    Model { err: ModelError },
    #[error("{what}: expected {expected} floats, found {found}")]
    Length { what: &'static str, expected: usize, found: usize },
}

impl From<ModelError> for RenderError {
    fn from(err: ModelError) -> Self {
        Self::Model { err }
    }
}

/// Everything the forward pass produced (the backward pass reads all of it).
#[derive(Clone, Debug, PartialEq)]
pub struct Render {
    pub grid: TileGrid,
    pub projected: Projected,
    pub intersections: Intersections,
    pub raster: RasterOutput,
}

impl Render {
    /// The rendered image, `[3 (y W + x) + c]`.
    pub fn image(&self) -> &[f32] {
        &self.raster.image
    }

    pub fn width(&self) -> u32 {
        self.grid.width
    }

    pub fn height(&self) -> u32 {
        self.grid.height
    }
}

/// Forward pass: projection, tile intersection, sort, ranges, rasterization.
pub fn render(g: &Gaussians, cam: &SplatCamera, opts: &RenderOptions) -> Result<Render, RenderError> {
    g.validate()?;
    cam.validate()?;
    opts.validate()?;
    let grid = TileGrid::new(cam.width, cam.height);
    let projected = project(g, cam, opts);
    let intersections = intersect(&projected, &grid, opts.alpha_min);
    let raster = rasterize(&projected, &intersections, &grid, opts);
    Ok(Render { grid, projected, intersections, raster })
}

/// Backward pass: gradients of a loss with respect to every parameter, given the forward pass
/// `fwd` of the same `g`, `cam` and `opts`, and `v_image` = dL/d(image) (`3 W H` floats).
pub fn backward(
    g: &Gaussians,
    cam: &SplatCamera,
    opts: &RenderOptions,
    fwd: &Render,
    v_image: &[f32],
) -> Result<GaussianGrads, RenderError> {
    g.validate()?;
    cam.validate()?;
    opts.validate()?;
    if fwd.projected.len() != g.len() {
        return Err(RenderError::Length {
            what: "forward pass (Gaussians)",
            expected: g.len(),
            found: fwd.projected.len(),
        });
    }
    if fwd.grid != TileGrid::new(cam.width, cam.height) {
        return Err(RenderError::Camera(format!(
            "expected the forward pass's {}x{} image, found {}x{}",
            fwd.grid.width, fwd.grid.height, cam.width, cam.height
        )));
    }
    let expected = 3 * cam.width as usize * cam.height as usize;
    if v_image.len() != expected {
        return Err(RenderError::Length { what: "image gradient", expected, found: v_image.len() });
    }
    let pg = rasterize_backward(&fwd.projected, &fwd.intersections, &fwd.grid, opts, &fwd.raster, v_image);
    Ok(project_backward(g, cam, opts, &pg))
}

#[cfg(test)]
#[path = "render_tests.rs"]
mod tests;
