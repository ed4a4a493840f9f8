//! Daemon configuration (TOML): rig, plots, schedule, capture, pipeline, mqtt, storage.
//!
//! Owns the schema of `config/*.toml` and its validation. Parsing rejects unknown keys and names
//! the key path of the first syntax or type error (`rig.cameras[3].intrinsics.fx: invalid type`);
//! [`Config::validate`] then lists every semantic problem, one per key path. `wheatd check-config`
//! prints those lines and exits 2.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use wheat3dgs_hal::{MockCameraFaults, MockRigConfig, PixelFormat};

use crate::geometry::{Intrinsics, Pose};
use crate::store::plot::{Bounds, PlotInfo, RowInfo};

pub use wheat3dgs_core::ConfigIssue;
pub use wheat3dgs_pipeline::config::{PipelineConfig, SplatBackend, DEFAULT_HEAD_WEIGHT};

/// Why a config could not be used: every issue found, each naming its key path.
#[derive(Debug, thiserror::Error)]
pub struct ConfigError {
    pub file: PathBuf,
    pub issues: Vec<ConfigIssue>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.issues.len();
        write!(f, "{}: {} error{}", self.file.display(), n, if n == 1 { "" } else { "s" })?;
        for i in &self.issues {
            write!(f, "; {i}")?;
        }
        Ok(())
    }
}

/// The whole daemon configuration.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub rig: RigConfig,
    #[serde(default)]
    pub plots: Vec<PlotConfig>,
    pub schedule: ScheduleConfig,
    #[serde(default)]
    pub capture: CaptureConfig,
    #[serde(default)]
    pub pipeline: PipelineConfig,
    #[serde(default)]
    pub mqtt: MqttConfig,
    pub storage: StorageConfig,
    /// The simulated plot that `mock` cameras see (daemon module); absent: a test pattern.
    #[serde(default)]
    pub simulation: Option<SimulationConfig>,
    #[serde(default)]
    pub logging: LoggingConfig,
    /// Where captured plots are processed: here, or on a Slurm cluster.
    #[serde(default)]
    pub processing: ProcessingConfig,
    /// The `[pipeline]` table as it was written (TOML), for the `pipeline.toml` of a cluster
    /// job; empty for a config built in code (the cluster job then gets the defaults).
    #[serde(skip)]
    pub pipeline_toml: String,
}

/// `processing.backend`: where `wheatd process` runs for the daemon.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProcessingBackend {
    /// On this computer (the default).
    #[default]
    Local,
    /// Submitted to a Slurm cluster (`[processing.slurm]`), the local backend taking over
    /// when the cluster is unreachable for `fallback_after_s`.
    Slurm,
}

/// `[processing]`.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessingConfig {
    #[serde(default)]
    pub backend: ProcessingBackend,
    /// Required with `backend = "slurm"`; also what `wheatd cluster check` and `wheatd
    /// reprocess --backend slurm` use.
    #[serde(default)]
    pub slurm: Option<wheat3dgs_cluster::SlurmConfig>,
}

/// `[logging]`: what `wheatd run` / `scan` log. `RUST_LOG`, when set, overrides it.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoggingConfig {
    /// A `tracing` filter: a level (`error`, `warn`, `info`, `debug`, `trace`) or directives such as
    /// `info,wheat3dgs::daemon=debug`.
    #[serde(default = "default_log_level")]
    pub level: String,
}

/// The filter used when neither `RUST_LOG` nor `[logging] level` says otherwise; the embedded demo
/// broker's own logs (rumqttd) are off: a broker problem shows up as our client's errors anyway.
pub const DEFAULT_LOG_FILTER: &str = "info,rumqttd=off";

fn default_log_level() -> String {
    DEFAULT_LOG_FILTER.to_string()
}

impl Default for LoggingConfig {
    fn default() -> Self {
        LoggingConfig { level: default_log_level() }
    }
}

impl LoggingConfig {
    /// The filter these settings describe, or why the directive string is not one.
    pub fn filter(&self) -> Result<tracing_subscriber::EnvFilter, String> {
        tracing_subscriber::EnvFilter::builder().parse(&self.level).map_err(|e| {
            format!(
                "expected a tracing filter such as \"info\" or \"info,wheat3dgs=debug\", found {:?} ({e})",
                self.level
            )
        })
    }
}

/// What the mock cameras of a simulated rig look at: `sim::Scene::generate(preset, seed)`, or
/// one night of its season (`night`, `advance_nightly`).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulationConfig {
    /// Simulator preset: tiny, small, plot or full (the cameras' intrinsics must match it).
    pub preset: String,
    /// Seed of the simulated plot and its sensor noise.
    #[serde(default)]
    pub seed: u64,
    /// The night of the simulated season the plot shows (`sim::Scene::generate_night`: heads
    /// emerge and grow towards their plateau); absent: the mature plot.
    #[serde(default)]
    pub night: Option<u32>,
    /// Every run shows the plot one night older than the run before: night = `night` (0 when
    /// absent) + the number of runs started before it. A simulated season.
    #[serde(default)]
    pub advance_nightly: bool,
}

impl SimulationConfig {
    /// The simulated night of a run that has `runs_before` runs before it; `None`: the mature
    /// plot.
    pub fn night_of_run(&self, runs_before: u32) -> Option<u32> {
        match (self.night, self.advance_nightly) {
            (n, true) => Some(n.unwrap_or(0).saturating_add(runs_before)),
            (n, false) => n,
        }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    /// Rig id; part of the MQTT prefix `wheat3dgs/<id>`.
    pub id: String,
    pub cameras: Vec<CameraConfig>,
    pub motion: MotionConfig,
}

/// Camera backends that exist in this build.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraBackend {
    /// Simulated camera; frames come from the simulator. Faults from `faults`.
    Mock,
    /// Serves the frames of a dataset folder (`replay_dir`).
    Replay,
    /// GigE Vision / USB3 Vision camera through libaravis (`aravis` table; cargo feature `aravis`).
    Aravis,
    /// UVC webcam or other Video4Linux2 capture device (`v4l2` table; cargo feature `v4l2`).
    V4l2,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Camera number on the rig head, 1-based; views are named `p<position>_c<number>`.
    pub number: u32,
    pub backend: CameraBackend,
    pub serial: String,
    #[serde(default)]
    pub model: Option<String>,
    pub intrinsics: Intrinsics,
    /// Pose of the camera in the rig frame (rig-to-camera, COLMAP convention).
    pub pose: PoseConfig,
    /// Fault injection, `mock` backend only.
    #[serde(default)]
    pub faults: Option<MockCameraFaults>,
    /// Dataset folder to serve, `replay` backend only.
    #[serde(default)]
    pub replay_dir: Option<PathBuf>,
    /// Device, sensor format, GigE packet size/delay, buffers, trigger: `aravis` backend only.
    #[serde(default)]
    pub aravis: Option<wheat3dgs_hal::aravis::AravisSettings>,
    /// Device, payload format and size, frame rate, buffers, exposure mode: `v4l2` backend only.
    #[serde(default)]
    pub v4l2: Option<wheat3dgs_hal::v4l2::V4l2Settings>,
}

/// A rigid transform as a unit quaternion `(w, x, y, z)` and a translation in metres.
#[derive(Clone, Copy, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseConfig {
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
}

impl PoseConfig {
    pub fn to_pose(&self) -> Pose {
        Pose::from_quaternion_wxyz(self.rotation_wxyz, self.translation.into())
    }

    pub fn from_pose(p: &Pose) -> Self {
        Self { rotation_wxyz: p.quaternion_wxyz(), translation: p.translation.into() }
    }
}

/// Rig motion backends that exist in this build.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MotionBackend {
    /// Simulated rig motion with fault injection from `faults`.
    Mock,
    /// The controller is driven over MQTT (`mqtt` table): goal topic out, arrival topic in.
    Mqtt,
    /// The controller is driven by running an executable (`command` table).
    Command,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionConfig {
    pub backend: MotionBackend,
    /// Arrival tolerance, metres.
    #[serde(default = "default_tolerance_m")]
    pub tolerance_m: f64,
    /// Give up on a move after this many seconds.
    #[serde(default = "default_move_timeout_s")]
    pub timeout_s: f64,
    /// Wait after arrival before triggering, milliseconds.
    #[serde(default = "default_settle_ms")]
    pub settle_ms: u64,
    /// Behaviour and faults of the simulated motion, `mock` backend only.
    #[serde(default)]
    pub mock: Option<MockRigConfig>,
    /// Broker, topics and travel box of the MQTT motion bridge, `mqtt` backend only.
    #[serde(default)]
    pub mqtt: Option<crate::rig::MqttRigSettings>,
    /// Executable and travel box of the command motion bridge, `command` backend only.
    #[serde(default)]
    pub command: Option<crate::rig::CommandRigSettings>,
}

fn default_tolerance_m() -> f64 {
    0.01
}
fn default_move_timeout_s() -> f64 {
    120.0
}
fn default_settle_ms() -> u64 {
    500
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotConfig {
    pub id: String,
    pub bounds: Bounds,
    pub rows: Vec<RowInfo>,
    /// The three rig positions (rig origin in the plot frame, metres), visited in order.
    pub positions: Vec<[f64; 3]>,
}

impl PlotConfig {
    pub fn plot_info(&self) -> PlotInfo {
        PlotInfo { plot_id: self.id.clone(), bounds: self.bounds, rows: self.rows.clone() }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Five-field cron expression (minute hour day-of-month month day-of-week) of scan starts.
    pub cron: String,
    /// IANA time zone name the cron expression is read in, e.g. `Europe/Zurich`.
    pub timezone: String,
    /// Local time `HH:MM` at which the night window closes; no scan starts after it.
    pub window_end: String,
    /// Run a scan missed while powered off when the daemon starts inside the window.
    #[serde(default = "yes")]
    pub catch_up: bool,
}

fn yes() -> bool {
    true
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureConfig {
    pub exposure_us: f64,
    pub gain_db: f64,
    /// `rgb8` or `mono8`.
    pub pixel_format: PixelFormat,
    /// Per-frame grab timeout, milliseconds.
    pub timeout_ms: u64,
    /// Re-trigger attempts for a camera that timed out.
    pub retries: u32,
    /// A scan proceeds (degraded) while at least this many cameras deliver; fewer fails it.
    pub min_cameras: u32,
    /// A camera without a frame for this long (seconds) is offline (event `camera_lost`).
    pub offline_after_s: f64,
    /// First delay between reconnect attempts of an offline camera, seconds; doubles per failure.
    pub reconnect_min_s: f64,
    /// Longest delay between reconnect attempts, seconds.
    pub reconnect_max_s: f64,
    /// Upper bound of one whole position capture (arm, trigger, all grabs and retries), seconds.
    pub position_timeout_s: f64,
    /// The capture quality gate (`[capture.quality]`).
    pub quality: QualityConfig,
}

/// `[capture.quality]`: the quality gate run on every frame after each position's capture,
/// before the rig moves on (`daemon::gate` measures, `daemon::capture` re-shoots). A frame that
/// fails is re-shot at the same position up to `max_retries` times; one that still fails is
/// left out of the dataset (kept under `rejected/` of the scan folder) and the plot is marked
/// degraded.
///
/// The defaults pass every clean frame the simulator renders for `tiny` and `small` (seeds 1-4,
/// all 36 views each, each frame's burst partner rendered with independent sensor noise;
/// `cargo run --example gate_figures -- calibrate`) with a margin: the lowest focus ratio
/// against the median of the cameras fired together was 0.84 (`min_focus_ratio_cameras` 0.3:
/// x2.8 below it; `min_focus_ratio` 0.5 applies to a camera's own reference from earlier
/// scans, which the simulator renders identically — ratio 1 — so that one is a judgement for
/// the field, not a measurement); clipped pixels 0 % (limit 2 %); dark pixels at most 0.011 % (limit 20 %); burst
/// motion 0.000 px (limit 0.5 px); the mean level of a camera at most 0.052 stops from the median of
/// the cameras fired together (`max_exposure_stops_cameras` 1.5 and `max_exposure_stops` 1 are
/// judgements for the field, where cameras over soil and over canopy, vignetting and the lamps'
/// geometry part their levels far more than the simulator's homogeneous plot does).
#[derive(Clone, Debug, PartialEq, serde::Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QualityConfig {
    /// Run the gate (default true). Off: one frame per camera and no checks, as before.
    pub enabled: bool,
    /// Re-shoots of a failing camera at the same position (default 2; at most 10).
    pub max_retries: u32,
    /// A frame fails as blurred when its focus (variance of the Laplacian over the variance of
    /// the luma) is below this
    /// fraction of the camera's own reference: the median of its passing frames at the same
    /// plot and position in the last `reference_scans` scans (default 0.5).
    pub min_focus_ratio: f64,
    /// Without an own reference (a camera's first scan of a plot), below this fraction of the
    /// median focus of the cameras fired together (default 0.3: cameras see different parts
    /// of the plot, so their focus differs more than one camera's between nights).
    pub min_focus_ratio_cameras: f64,
    /// A frame fails as overexposed above this fraction of pixels with a channel at 255
    /// (default 0.02).
    pub max_clipped_fraction: f64,
    /// A frame fails as underexposed above this fraction of pixels with every channel <= 16
    /// (default 0.2).
    pub max_dark_fraction: f64,
    /// A frame fails for wind above this RMS motion, in pixels, between the two frames of its
    /// burst (default 0.5).
    pub max_motion_px: f64,
    /// A frame fails as over- or underexposed when its mean level is more than this many stops
    /// (`|log2|` of the ratio) from the camera's own reference: the median level of its passing
    /// frames at the same plot and position in the last `reference_scans` scans (default 1).
    pub max_exposure_stops: f64,
    /// Without an own reference, more than this many stops from the median level of the
    /// cameras fired together (default 1.5: they see different parts of the plot).
    pub max_exposure_stops_cameras: f64,
    /// Time between the two frames of each camera's burst, milliseconds (default 50).
    pub burst_interval_ms: u64,
    /// Scans of a plot whose passing frames make a camera's own focus reference (default 5).
    pub reference_scans: u32,
}

impl Default for QualityConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            max_retries: 2,
            min_focus_ratio: 0.5,
            min_focus_ratio_cameras: 0.3,
            max_clipped_fraction: 0.02,
            max_dark_fraction: 0.2,
            max_motion_px: 0.5,
            max_exposure_stops: 1.0,
            max_exposure_stops_cameras: 1.5,
            burst_interval_ms: 50,
            reference_scans: 5,
        }
    }
}

impl QualityConfig {
    /// Every problem, keys relative to `[capture.quality]`.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut issues = Vec::new();
        if self.max_retries > 10 {
            issues
                .push(ConfigIssue::new("max_retries", format!("must be 0..=10, found {}", self.max_retries)));
        }
        for (key, v) in [
            ("min_focus_ratio", self.min_focus_ratio),
            ("min_focus_ratio_cameras", self.min_focus_ratio_cameras),
            ("max_clipped_fraction", self.max_clipped_fraction),
            ("max_dark_fraction", self.max_dark_fraction),
        ] {
            if !(0.0..=1.0).contains(&v) {
                issues.push(ConfigIssue::new(key, format!("must be a fraction in [0, 1], found {v}")));
            }
        }
        if !(self.max_motion_px.is_finite() && self.max_motion_px > 0.0) {
            issues.push(ConfigIssue::new(
                "max_motion_px",
                format!("must be > 0 pixels, found {}", self.max_motion_px),
            ));
        }
        for (key, v) in [
            ("max_exposure_stops", self.max_exposure_stops),
            ("max_exposure_stops_cameras", self.max_exposure_stops_cameras),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 10.0) {
                issues.push(ConfigIssue::new(key, format!("must be in (0, 10] stops, found {v}")));
            }
        }
        if self.burst_interval_ms > 10_000 {
            issues.push(ConfigIssue::new(
                "burst_interval_ms",
                format!("must be at most 10000 ms, found {}", self.burst_interval_ms),
            ));
        }
        if self.reference_scans == 0 || self.reference_scans > 100 {
            issues.push(ConfigIssue::new(
                "reference_scans",
                format!("must be 1..=100, found {}", self.reference_scans),
            ));
        }
        issues
    }
}

impl CaptureConfig {
    /// The settings every camera is configured with before a capture.
    pub fn camera_config(&self) -> wheat3dgs_hal::CameraConfig {
        wheat3dgs_hal::CameraConfig {
            exposure_us: self.exposure_us,
            gain_db: self.gain_db,
            pixel_format: self.pixel_format,
            roi: None,
        }
    }
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            exposure_us: 2000.0,
            gain_db: 0.0,
            pixel_format: PixelFormat::Rgb8,
            timeout_ms: 2000,
            retries: 2,
            min_cameras: 9,
            offline_after_s: 10.0,
            reconnect_min_s: 1.0,
            reconnect_max_s: 60.0,
            position_timeout_s: 120.0,
            quality: QualityConfig::default(),
        }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MqttConfig {
    /// Broker URL, `mqtt://host:port`.
    pub url: String,
    /// Topic prefix; `<rig_id>` is replaced by the rig id.
    pub prefix: String,
    pub client_id: String,
    pub keepalive_s: u64,
    /// MQTT user name (the password is never in the config: see `password_file`).
    pub username: Option<String>,
    /// File holding the MQTT password; default `$CREDENTIALS_DIRECTORY/mqtt-password` (systemd
    /// `LoadCredential=`) when that exists.
    pub password_file: Option<PathBuf>,
    /// Largest `cmd/scan` payload taken, bytes (default 64 KiB, at most 16 MiB); larger ones
    /// are rejected with a `command_rejected` event.
    pub max_command_bytes: usize,
    /// Home Assistant MQTT discovery (`[mqtt.homeassistant]`), off by default.
    pub homeassistant: HomeAssistantConfig,
}

/// `[mqtt.homeassistant]`: retained discovery documents for the rig's status and each plot's
/// per-row means ([`crate::publish::homeassistant`]).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HomeAssistantConfig {
    pub enabled: bool,
    /// Home Assistant's discovery prefix (its own default `homeassistant`).
    pub discovery_prefix: String,
}

impl Default for HomeAssistantConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            discovery_prefix: crate::publish::homeassistant::DEFAULT_DISCOVERY_PREFIX.into(),
        }
    }
}

impl Default for MqttConfig {
    fn default() -> Self {
        Self {
            url: "mqtt://127.0.0.1:1883".into(),
            prefix: "wheat3dgs/<rig_id>".into(),
            client_id: "wheatd".into(),
            keepalive_s: 30,
            username: None,
            password_file: None,
            max_command_bytes: crate::publish::command::DEFAULT_MAX_COMMAND_BYTES,
            homeassistant: HomeAssistantConfig::default(),
        }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StorageConfig {
    /// Root folder for scans, results and state.
    pub root: PathBuf,
    /// Refuse to start a scan with less free space than this, GiB.
    #[serde(default = "default_min_free_gb")]
    pub min_free_gb: f64,
    /// Keep raw images of this many nights (results are kept forever).
    #[serde(default = "default_keep_nights")]
    pub keep_nights: u32,
    /// Raw captures are pruned, oldest processed first, while they take more than this, GiB.
    #[serde(default)]
    pub raw_budget_gb: Option<f64>,
}

fn default_min_free_gb() -> f64 {
    5.0
}
fn default_keep_nights() -> u32 {
    14
}

impl Config {
    /// Reads and fully validates a config file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let err = |issues| ConfigError { file: path.to_path_buf(), issues };
        let text = std::fs::read_to_string(path).map_err(|e| {
            err(vec![ConfigIssue { path: String::new(), message: format!("cannot read: {e}") }])
        })?;
        let cfg = Self::parse(&text).map_err(|i| err(vec![i]))?;
        let issues = cfg.validate();
        if issues.is_empty() {
            Ok(cfg)
        } else {
            Err(err(issues))
        }
    }

    /// Parses TOML text; the error names the key path and the line.
    pub fn parse(text: &str) -> Result<Config, ConfigIssue> {
        let mut cfg = Self::parse_only(text)?;
        // Parsed above, so the text is valid TOML; the table is re-serialized on its own.
        if let Ok(table) = text.parse::<toml::Table>() {
            if let Some(p) = table.get("pipeline").and_then(|p| p.as_table()) {
                let mut t = toml::Table::new();
                t.insert("pipeline".into(), toml::Value::Table(p.clone()));
                cfg.pipeline_toml = toml::to_string(&t).unwrap_or_default();
            }
        }
        Ok(cfg)
    }

    fn parse_only(text: &str) -> Result<Config, ConfigIssue> {
        let de = toml::Deserializer::new(text);
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| text[..s.start.min(text.len())].lines().count().max(1));
            let mut message = inner.message().trim().replace('\n', " ");
            if let Some(l) = line {
                message = format!("{message} (line {l})");
            }
            // Errors of the TOML syntax itself (an integer beyond i64, a bad string) come
            // without a serde path: name the key from the text at the error instead.
            let path = match (path.as_str(), inner.span()) {
                (".", Some(span)) | ("", Some(span)) => key_path_at(text, span.start).unwrap_or_default(),
                (".", None) => String::new(),
                _ => path,
            };
            ConfigIssue { path, message }
        })
    }

    /// Every semantic problem, one per key path. Empty means the config is usable.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        let mut push = |path: String, message: String| v.push(ConfigIssue { path, message });

        if let Err(e) = self.logging.filter() {
            push("logging.level".into(), e);
        }

        if let Err(e) = wheat3dgs_core::ids::check_id("rig id", &self.rig.id) {
            push("rig.id".into(), format!("{}, found {:?}", e.reason, self.rig.id));
        }
        if self.rig.cameras.is_empty() {
            push("rig.cameras".into(), "at least one camera is required".into());
        }
        for (i, c) in self.rig.cameras.iter().enumerate() {
            let p = format!("rig.cameras[{i}]");
            if c.number == 0 {
                push(format!("{p}.number"), "camera numbers start at 1".into());
            }
            if let Some(j) = self.rig.cameras[..i].iter().position(|o| o.number == c.number) {
                push(
                    format!("{p}.number"),
                    format!("camera number {} already used by rig.cameras[{j}]", c.number),
                );
            }
            if let Some(j) = self.rig.cameras[..i].iter().position(|o| o.serial == c.serial) {
                push(
                    format!("{p}.serial"),
                    format!("serial {:?} already used by rig.cameras[{j}]", c.serial),
                );
            }
            validate_intrinsics(&format!("{p}.intrinsics"), &c.intrinsics, &mut push);
            let q = c.pose.rotation_wxyz;
            let qn = q.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !(qn - 1.0).abs().lt(&1e-3) {
                push(format!("{p}.pose.rotation_wxyz"), format!("must be a unit quaternion, norm is {qn}"));
            }
            if c.pose.translation.iter().any(|x| !x.is_finite()) {
                push(format!("{p}.pose.translation"), "must be finite".into());
            }
            match c.backend {
                CameraBackend::Mock => {
                    if c.replay_dir.is_some() {
                        push(format!("{p}.replay_dir"), "only for backend \"replay\"".into());
                    }
                    if let Some(f) = &c.faults {
                        for i in f.validate() {
                            push(format!("{p}.faults.{}", i.path), i.message);
                        }
                    }
                }
                CameraBackend::Replay => {
                    if c.faults.is_some() {
                        push(format!("{p}.faults"), "only for backend \"mock\"".into());
                    }
                    match &c.replay_dir {
                        None => push(format!("{p}.replay_dir"), "required for backend \"replay\"".into()),
                        Some(d) if !d.join("images").is_dir() => {
                            push(format!("{p}.replay_dir"), format!("{} has no images/ folder", d.display()))
                        }
                        Some(_) => {}
                    }
                }
                CameraBackend::Aravis | CameraBackend::V4l2 => {
                    if c.faults.is_some() {
                        push(format!("{p}.faults"), "only for backend \"mock\"".into());
                    }
                    if c.replay_dir.is_some() {
                        push(format!("{p}.replay_dir"), "only for backend \"replay\"".into());
                    }
                }
            }
            crate::cameras::validate_camera_hardware(&p, c, c.backend == CameraBackend::Aravis, &mut push);
        }
        let m = &self.rig.motion;
        let motion_backend = match m.backend {
            MotionBackend::Mock => "mock",
            MotionBackend::Mqtt => "mqtt",
            MotionBackend::Command => "command",
        };
        crate::cameras::validate_motion_bridges(m, motion_backend, &mut push);
        if !(m.tolerance_m > 0.0 && m.tolerance_m.is_finite()) {
            push("rig.motion.tolerance_m".into(), format!("must be > 0, found {}", m.tolerance_m));
        }
        if !(m.timeout_s > 0.0 && m.timeout_s.is_finite()) {
            push("rig.motion.timeout_s".into(), format!("must be > 0, found {}", m.timeout_s));
        }
        if let Some(f) = &m.mock {
            for i in f.validate() {
                push(format!("rig.motion.mock.{}", i.path), i.message);
            }
        }

        if self.plots.is_empty() {
            push("plots".into(), "at least one [[plots]] entry is required".into());
        }
        for (i, pl) in self.plots.iter().enumerate() {
            let p = format!("plots[{i}]");
            if let Err(e) = wheat3dgs_core::ids::check_id("plot id", &pl.id) {
                push(format!("{p}.id"), format!("{}, found {:?}", e.reason, pl.id));
            }
            if let Some(j) = self.plots[..i].iter().position(|o| o.id == pl.id) {
                push(format!("{p}.id"), format!("plot id {:?} already used by plots[{j}]", pl.id));
            }
            for a in 0..3 {
                if !(pl.bounds.min[a] < pl.bounds.max[a]) {
                    push(
                        format!("{p}.bounds"),
                        format!(
                            "min must be below max on every axis, axis {a}: {} >= {}",
                            pl.bounds.min[a], pl.bounds.max[a]
                        ),
                    );
                    break;
                }
            }
            if pl.rows.is_empty() {
                push(format!("{p}.rows"), "at least one row is required".into());
            }
            for (j, r) in pl.rows.iter().enumerate() {
                let rp = format!("{p}.rows[{j}]");
                if r.genotype.is_empty() {
                    push(format!("{rp}.genotype"), "must not be empty".into());
                }
                if !(r.x_range[0] < r.x_range[1]) {
                    push(format!("{rp}.x_range"), format!("must be increasing, found {:?}", r.x_range));
                }
                if pl.rows[..j].iter().any(|o| o.index == r.index) {
                    push(format!("{rp}.index"), format!("row index {} used twice", r.index));
                }
            }
            if pl.positions.len() != 3 {
                push(
                    format!("{p}.positions"),
                    format!("expected 3 rig positions, found {}", pl.positions.len()),
                );
            }
            for (j, pos) in pl.positions.iter().enumerate() {
                if pos.iter().any(|x| !x.is_finite()) {
                    push(format!("{p}.positions[{j}]"), "must be finite".into());
                }
            }
        }

        for i in crate::daemon::schedule::validate(&self.schedule) {
            push(i.key.into(), i.message);
        }

        let c = &self.capture;
        for i in c.camera_config().validate() {
            push(format!("capture.{}", i.path), i.message);
        }
        for i in c.quality.validate() {
            push(format!("capture.quality.{}", i.path), i.message);
        }
        if c.timeout_ms == 0 {
            push("capture.timeout_ms".into(), "must be > 0".into());
        }
        if c.min_cameras == 0 || c.min_cameras as usize > self.rig.cameras.len().max(1) {
            push(
                "capture.min_cameras".into(),
                format!(
                    "must be 1..={} (the cameras configured), found {}",
                    self.rig.cameras.len(),
                    c.min_cameras
                ),
            );
        }
        for (key, v) in [
            ("offline_after_s", c.offline_after_s),
            ("reconnect_min_s", c.reconnect_min_s),
            ("reconnect_max_s", c.reconnect_max_s),
            ("position_timeout_s", c.position_timeout_s),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                push(format!("capture.{key}"), format!("must be > 0 seconds, found {v}"));
            }
        }
        if c.reconnect_max_s < c.reconnect_min_s {
            push(
                "capture.reconnect_max_s".into(),
                format!(
                    "must be >= capture.reconnect_min_s ({}), found {}",
                    c.reconnect_min_s, c.reconnect_max_s
                ),
            );
        }
        if let Some(sim) = &self.simulation {
            if sim.preset.parse::<crate::sim::Preset>().is_err() {
                push(
                    "simulation.preset".into(),
                    format!("expected one of tiny, small, plot, full, found {:?}", sim.preset),
                );
            }
        }

        for i in self.pipeline.validate() {
            let i = i.under("pipeline");
            push(i.path, i.message);
        }
        match (&self.processing.backend, &self.processing.slurm) {
            (ProcessingBackend::Slurm, None) => push(
                "processing.slurm".into(),
                "required with processing.backend = \"slurm\" (at least shared_dir)".into(),
            ),
            (_, Some(s)) => {
                for i in s.validate() {
                    let i = i.under("processing.slurm");
                    push(i.path, i.message);
                }
            }
            _ => {}
        }

        let mq = &self.mqtt;
        let shown_url = crate::publish::broker::redact_userinfo(&mq.url);
        if shown_url != mq.url {
            push(
                "mqtt.url".into(),
                format!(
                    "credentials do not belong in the URL ({shown_url:?}): set mqtt.username and mqtt.password_file"
                ),
            );
        } else if !(mq.url.starts_with("mqtt://") || mq.url.starts_with("mqtts://")) {
            push("mqtt.url".into(), format!("expected mqtt://host:port, found {:?}", mq.url));
        }
        if mq.prefix.is_empty() || mq.prefix.contains('#') || mq.prefix.contains('+') {
            push(
                "mqtt.prefix".into(),
                format!("must be a non-empty topic without wildcards, found {:?}", mq.prefix),
            );
        }

        if let Err(e) =
            crate::publish::homeassistant::check_discovery_prefix(&mq.homeassistant.discovery_prefix)
        {
            push("mqtt.homeassistant.discovery_prefix".into(), e);
        }

        let limit = crate::publish::client::MAX_COMMAND_BYTES_LIMIT;
        if !(1..=limit).contains(&mq.max_command_bytes) {
            push(
                "mqtt.max_command_bytes".into(),
                format!("must be 1..={limit}, found {}", mq.max_command_bytes),
            );
        }

        let st = &self.storage;
        if st.root.as_os_str().is_empty() {
            push("storage.root".into(), "must not be empty".into());
        }
        if !(st.min_free_gb >= 0.0) {
            push("storage.min_free_gb".into(), format!("must be >= 0, found {}", st.min_free_gb));
        }
        if let Some(b) = st.raw_budget_gb {
            if !(b > 0.0 && b.is_finite()) {
                push("storage.raw_budget_gb".into(), format!("must be > 0, found {b}"));
            }
        }
        if mq.username.as_deref().is_some_and(str::is_empty) {
            push("mqtt.username".into(), "must not be empty (leave it out for anonymous access)".into());
        }
        // A referenced file that cannot be read is a configuration error found now, not a
        // daemon that fails at every start (its contents are never shown).
        if let Some(f) = &mq.password_file {
            match std::fs::read(f) {
                Err(e) => push("mqtt.password_file".into(), format!("cannot read {}: {e}", f.display())),
                Ok(b) if b.iter().all(|c| c.is_ascii_whitespace()) => {
                    push("mqtt.password_file".into(), format!("{} is empty", f.display()))
                }
                Ok(_) if mq.username.is_none() => {
                    push("mqtt.username".into(), "required when mqtt.password_file is set".into())
                }
                Ok(_) => {}
            }
        }
        v
    }
}

/// The dotted key path of the `key = value` line holding byte `offset` of a TOML `text`
/// (`pipeline.steps`), from the `[table]` / `[[array]]` header above it; `None` off such a line.
fn key_path_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or_default();
    let (key, _) = line.split_once('=')?;
    let key = key.trim().trim_matches('"');
    if key.is_empty() || key.starts_with('#') || key.starts_with('[') {
        return None;
    }
    let table = text[..line_start].lines().rev().find_map(|l| {
        let l = l.trim();
        let inner = l.strip_prefix("[[").and_then(|r| r.split_once("]]")).map(|(t, _)| t);
        let inner = inner.or_else(|| l.strip_prefix('[').and_then(|r| r.split_once(']')).map(|(t, _)| t));
        inner.map(|t| t.trim().to_string())
    });
    Some(match table {
        Some(t) if !t.is_empty() => format!("{t}.{key}"),
        _ => key.to_string(),
    })
}

fn validate_intrinsics(p: &str, k: &Intrinsics, push: &mut impl FnMut(String, String)) {
    if k.width == 0 || k.height == 0 {
        push(format!("{p}.width"), format!("image size must be non-zero, found {}x{}", k.width, k.height));
    }
    for (name, v) in [("fx", k.fx), ("fy", k.fy)] {
        if !(v > 0.0 && v.is_finite()) {
            push(format!("{p}.{name}"), format!("must be > 0, found {v}"));
        }
    }
    if !(k.cx >= 0.0 && k.cx <= k.width as f64) {
        push(format!("{p}.cx"), format!("must lie inside the image (0..{}), found {}", k.width, k.cx));
    }
    if !(k.cy >= 0.0 && k.cy <= k.height as f64) {
        push(format!("{p}.cy"), format!("must lie inside the image (0..{}), found {}", k.height, k.cy));
    }
    if k.dist.iter().any(|d| !d.is_finite()) {
        push(format!("{p}.dist"), "must be finite".into());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_configs_are_valid() {
        for f in ["config/demo.toml", "config/fip.toml", "config/fake-gige.toml"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(f);
            if let Err(e) = Config::load(&path) {
                panic!("{e}");
            }
        }
    }
}
