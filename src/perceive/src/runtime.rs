//! ONNX Runtime through `ort` with `load-dynamic`: finding and loading the shared library once
//! per process, execution providers, opening a model file as a session, and checking a model's
//! inputs and outputs against the layout a stage expects.
//!
//! The library is the one the `onnxruntime` wheel from PyPI ships
//! (`site-packages/onnxruntime/capi/libonnxruntime.so.<version>`); this build of `ort`
//! (2.0.0-rc.13, API 28) is made for ONNX Runtime 1.28 and refuses older libraries. Where it is
//! found, in order: [`RuntimeConfig::library`] (config key `onnxruntime_library`), the
//! `ORT_DYLIB_PATH` environment variable, then `libonnxruntime.so` on the system library path.
//!
//! Execution providers ([`ExecutionProviderKind`]) are tried in the configured order; CPU is
//! always there. CUDA and TensorRT are passed through to ONNX Runtime as they are (device id
//! only): they work with a library built with them (the `onnxruntime-gpu` wheel with its CUDA /
//! TensorRT libraries on the loader path). This project tests only that asking for one the
//! library lacks is an error when nothing else is listed, and a warning otherwise.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::ep::{self, ExecutionProvider as _, ExecutionProviderDispatch};
use ort::session::Session;
use ort::value::{Outlet, TensorElementType, ValueType};
use serde::{Deserialize, Serialize};

use super::PerceiveError;

/// The `onnxruntime` wheel version this build is made for (`pip install onnxruntime==...`).
pub const ORT_WHEEL_VERSION: &str = "1.28.0";

/// An ONNX Runtime execution provider.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProviderKind {
    Cpu,
    Cuda,
    Tensorrt,
}

impl ExecutionProviderKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::Tensorrt => "tensorrt",
        }
    }
}

impl std::str::FromStr for ExecutionProviderKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            "tensorrt" => Ok(Self::Tensorrt),
            _ => Err(format!("unknown execution provider {s:?}: expected cpu, cuda or tensorrt")),
        }
    }
}

/// How to reach ONNX Runtime and run sessions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Path of `libonnxruntime.so*`; when unset, `ORT_DYLIB_PATH`, then the system library path.
    #[serde(rename = "onnxruntime_library")]
    pub library: Option<PathBuf>,
    /// Tried in this order; those the library lacks are skipped with a warning.
    pub execution_providers: Vec<ExecutionProviderKind>,
    /// GPU index for CUDA / TensorRT.
    pub device_id: i32,
    /// Intra-op threads per session; 0 = ONNX Runtime's default (one per core).
    pub intra_threads: usize,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            library: None,
            execution_providers: vec![ExecutionProviderKind::Cpu],
            device_id: 0,
            intra_threads: 0,
        }
    }
}

/// The library loaded in this process (ONNX Runtime can be loaded only once).
static LOADED: Mutex<Option<PathBuf>> = Mutex::new(None);

fn one_line(s: impl std::fmt::Display) -> String {
    s.to_string().split('\n').map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join("; ")
}

/// Where the library would be loaded from, and which setting said so.
pub fn library_location(cfg: &RuntimeConfig) -> (PathBuf, Option<&'static str>) {
    if let Some(p) = &cfg.library {
        return (p.clone(), Some("onnxruntime_library"));
    }
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => (PathBuf::from(p), Some("ORT_DYLIB_PATH")),
        _ => (PathBuf::from("libonnxruntime.so"), None),
    }
}

/// Loads ONNX Runtime (once per process) and returns the path it was loaded from.
pub fn load_runtime(cfg: &RuntimeConfig) -> Result<PathBuf, PerceiveError> {
    let mut loaded = LOADED.lock().unwrap_or_else(|e| e.into_inner());
    let (path, source) = library_location(cfg);
    if let Some(p) = &*loaded {
        if *p != path && source.is_some() {
            tracing::warn!(
                loaded = %p.display(),
                requested = %path.display(),
                "ONNX Runtime is already loaded in this process; keeping it"
            );
        }
        return Ok(p.clone());
    }
    if let Some(src) = source {
        if !path.is_file() {
            return Err(PerceiveError::RuntimeMissing {
                detail: format!("{} (from {src}) does not exist", path.display()),
            });
        }
    }
    match ort::init_from(&path) {
        Ok(env) => {
            env.with_name("wheat3dgs").commit();
        }
        Err(e) => {
            return Err(match source {
                None => PerceiveError::RuntimeMissing {
                    detail: format!(
                        "neither onnxruntime_library nor ORT_DYLIB_PATH is set and libonnxruntime.so is not on the library path ({})",
                        one_line(e)
                    ),
                },
                Some(_) => PerceiveError::RuntimeLoad { path: path.clone(), msg: one_line(e) },
            })
        }
    }
    tracing::debug!(path = %path.display(), "loaded ONNX Runtime");
    *loaded = Some(path.clone());
    Ok(path)
}

fn dispatch(kind: ExecutionProviderKind, device_id: i32) -> (ExecutionProviderDispatch, bool) {
    match kind {
        ExecutionProviderKind::Cpu => (ep::CPU::default().build(), true),
        ExecutionProviderKind::Cuda => {
            let e = ep::CUDA::default().with_device_id(device_id);
            let ok = e.is_available().unwrap_or(false);
            (e.build().error_on_failure(), ok)
        }
        ExecutionProviderKind::Tensorrt => {
            let e = ep::TensorRT::default().with_device_id(device_id);
            let ok = e.is_available().unwrap_or(false);
            (e.build().error_on_failure(), ok)
        }
    }
}

/// The execution providers of `cfg` that the loaded library has, in order.
fn execution_providers(cfg: &RuntimeConfig) -> Result<Vec<ExecutionProviderDispatch>, PerceiveError> {
    let mut out = Vec::new();
    let mut missing = Vec::new();
    for &kind in &cfg.execution_providers {
        let (d, ok) = dispatch(kind, cfg.device_id);
        if ok {
            out.push(d);
        } else {
            missing.push(kind.name());
        }
    }
    if out.is_empty() {
        return Err(PerceiveError::ExecutionProvider {
            requested: cfg.execution_providers.iter().map(|k| k.name()).collect::<Vec<_>>().join(", "),
            msg: if cfg.execution_providers.is_empty() {
                "no execution provider configured (use at least cpu)".into()
            } else {
                format!(
                    "this ONNX Runtime library lacks {}; install the onnxruntime-gpu wheel for CUDA/TensorRT or add cpu",
                    missing.join(", ")
                )
            },
        });
    }
    if !missing.is_empty() {
        tracing::warn!(missing = missing.join(", "), "execution providers not in this ONNX Runtime; skipped");
    }
    Ok(out)
}

/// An opened model: its session plus what errors need to name it.
pub struct Model {
    pub session: Session,
    pub path: PathBuf,
    pub role: &'static str,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model").field("role", &self.role).field("path", &self.path).finish()
    }
}

impl Model {
    /// Opens `path` as a session (loading the runtime first). `role` names the model in errors
    /// (`detector`, `SAM encoder`, ...).
    pub fn open(role: &'static str, path: &Path, cfg: &RuntimeConfig) -> Result<Model, PerceiveError> {
        if !path.is_file() {
            return Err(PerceiveError::ModelMissing { role, path: path.to_path_buf() });
        }
        load_runtime(cfg)?;
        let eps = execution_providers(cfg)?;
        let load = |msg: String| PerceiveError::ModelLoad { role, path: path.to_path_buf(), msg };
        let mut b = Session::builder().map_err(|e| load(one_line(e)))?;
        if cfg.intra_threads > 0 {
            b = b.with_intra_threads(cfg.intra_threads).map_err(|e| load(one_line(e)))?;
        }
        b = b.with_execution_providers(eps).map_err(|e| load(one_line(e)))?;
        let session = b.commit_from_file(path).map_err(|e| load(one_line(e)))?;
        Ok(Model { session, path: path.to_path_buf(), role })
    }

    /// An error of a run of this model.
    pub fn run_error(&self, e: impl std::fmt::Display) -> PerceiveError {
        run_error(self.role, &self.path, e)
    }

    /// A signature mismatch of this model.
    pub fn mismatch(&self, what: &'static str, expected: impl Into<String>) -> PerceiveError {
        let found = match what {
            "outputs" => describe(self.session.outputs()),
            _ => describe(self.session.inputs()),
        };
        PerceiveError::Signature {
            role: self.role,
            path: self.path.clone(),
            what,
            expected: expected.into(),
            found,
        }
    }
}

/// An error of a run of the model `role` at `path`.
pub fn run_error(role: &'static str, path: &Path, e: impl std::fmt::Display) -> PerceiveError {
    PerceiveError::Inference { role, path: path.to_path_buf(), msg: one_line(e) }
}

/// A tensor outlet as `(name, element type, shape)`; `None` for non-tensors. Dynamic
/// dimensions are `-1`.
pub fn tensor_sig(o: &Outlet) -> Option<(&str, TensorElementType, Vec<i64>)> {
    match o.dtype() {
        ValueType::Tensor { ty, shape, .. } => Some((o.name(), *ty, shape.iter().copied().collect())),
        _ => None,
    }
}

fn type_name(t: TensorElementType) -> String {
    match t {
        TensorElementType::Float32 => "f32".into(),
        TensorElementType::Float64 => "f64".into(),
        TensorElementType::Int64 => "i64".into(),
        TensorElementType::Int32 => "i32".into(),
        TensorElementType::Uint8 => "u8".into(),
        other => format!("{other:?}").to_lowercase(),
    }
}

/// `name: f32[1,3,?,?]` for every outlet, comma-separated.
pub fn describe(outlets: &[Outlet]) -> String {
    let parts: Vec<String> = outlets
        .iter()
        .map(|o| match tensor_sig(o) {
            Some((name, ty, shape)) => {
                let dims: Vec<String> =
                    shape.iter().map(|&d| if d < 0 { "?".to_string() } else { d.to_string() }).collect();
                format!("{name}: {}[{}]", type_name(ty), dims.join(","))
            }
            None => format!("{}: not a tensor", o.name()),
        })
        .collect();
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(", ")
    }
}

/// Whether a model's shape fits `expected` (`None` = any size; a dynamic model dimension fits
/// anything).
pub fn shape_fits(found: &[i64], expected: &[Option<i64>]) -> bool {
    found.len() == expected.len()
        && found.iter().zip(expected).all(|(&f, e)| f < 0 || e.is_none_or(|e| e == f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_fit_with_dynamic_dims() {
        assert!(shape_fits(&[1, 3, 800, 800], &[Some(1), Some(3), None, None]));
        assert!(shape_fits(&[-1, 3, -1, -1], &[Some(1), Some(3), None, None]));
        assert!(!shape_fits(&[1, 4, 800, 800], &[Some(1), Some(3), None, None]));
        assert!(!shape_fits(&[1, 3, 800], &[Some(1), Some(3), None, None]));
    }

    #[test]
    fn messages_are_one_line() {
        assert_eq!(one_line("a\n  b\n\nc"), "a; b; c");
    }

    #[test]
    fn library_location_order() {
        let cfg = RuntimeConfig { library: Some("/x/lib.so".into()), ..Default::default() };
        assert_eq!(library_location(&cfg), (PathBuf::from("/x/lib.so"), Some("onnxruntime_library")));
        assert_eq!("tensorrt".parse::<ExecutionProviderKind>(), Ok(ExecutionProviderKind::Tensorrt));
        assert!("gpu"
            .parse::<ExecutionProviderKind>()
            .unwrap_err()
            .contains("expected cpu, cuda or tensorrt"));
    }
}
