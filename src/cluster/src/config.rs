//! `[processing.slurm]`: where the cluster is, how a job asks for resources, how long to wait.

use std::path::PathBuf;

use serde::Deserialize;
use wheat3dgs_core::ConfigIssue;

/// `[processing.slurm]` of the daemon config.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmConfig {
    /// A folder both this computer and the cluster's nodes see at the same path (NFS, Lustre,
    /// BeeGFS). Datasets are staged under `<shared_dir>/<rig_id>/...`.
    pub shared_dir: PathBuf,
    /// `sbatch --partition` (default: the cluster's default partition).
    #[serde(default)]
    pub partition: Option<String>,
    /// `sbatch --time`, Slurm's format (`MM`, `HH:MM:SS`, `D-HH`); default 02:00:00.
    #[serde(default = "default_time")]
    pub time: String,
    /// `sbatch --mem` (e.g. `16G`); default 16G.
    #[serde(default = "default_mem")]
    pub mem: String,
    /// `sbatch --cpus-per-task`; default 8.
    #[serde(default = "default_cpus")]
    pub cpus: u32,
    /// `sbatch --gres=gpu:N`; default 0 (no GPU asked for).
    #[serde(default)]
    pub gpus: u32,
    /// `sbatch --account`.
    #[serde(default)]
    pub account: Option<String>,
    /// A line the job script runs before `wheatd` (e.g. `module load cuda/12.4`).
    #[serde(default)]
    pub module: Option<String>,
    /// A command prefix `wheatd` runs under on the node (e.g. `apptainer exec --nv /images/wheatd.sif`).
    #[serde(default)]
    pub container: Option<String>,
    /// The `wheatd` executable as the nodes see it (default: this daemon's own executable,
    /// right for a local Slurm client or a binary on the shared file system).
    #[serde(default)]
    pub wheatd: Option<PathBuf>,
    /// How the Slurm commands are reached: empty runs them here (a Slurm client on this
    /// computer); e.g. `["ssh", "-o", "BatchMode=yes", "wheat@login1"]` runs them on a login node.
    #[serde(default)]
    pub command_prefix: Vec<String>,
    /// Seconds between two looks at a running job; default 15.
    #[serde(default = "default_poll")]
    pub poll_interval_s: f64,
    /// Seconds one Slurm command may take before it counts as unreachable; default 60.
    #[serde(default = "default_command_timeout")]
    pub command_timeout_s: f64,
    /// Submissions of one plot before it is reported failed (a failed, cancelled or timed-out
    /// job is submitted again); default 3.
    #[serde(default = "default_attempts")]
    pub max_attempts: u32,
    /// The local backend takes over a plot when the cluster has been unreachable this long
    /// (seconds); default 1800.
    #[serde(default = "default_fallback")]
    pub fallback_after_s: f64,
    /// At most this many tasks of a `wheatd reprocess` job array run at once (`--array=...%N`); default 8.
    #[serde(default = "default_array_parallel")]
    pub array_parallel: u32,
}

fn default_time() -> String {
    "02:00:00".into()
}
fn default_mem() -> String {
    "16G".into()
}
fn default_cpus() -> u32 {
    8
}
fn default_poll() -> f64 {
    15.0
}
fn default_command_timeout() -> f64 {
    60.0
}
fn default_attempts() -> u32 {
    3
}
fn default_fallback() -> f64 {
    1800.0
}
fn default_array_parallel() -> u32 {
    8
}

/// A Slurm time limit: `M`, `M:S`, `H:M:S`, `D-H`, `D-H:M`, `D-H:M:S` (sbatch(1)).
fn valid_time(t: &str) -> bool {
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (Some(d), r),
        None => (None, t),
    };
    let num = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if days.is_some_and(|d| !num(d)) {
        return false;
    }
    let parts: Vec<&str> = rest.split(':').collect();
    !parts.is_empty() && parts.len() <= 3 && parts.iter().all(|p| num(p))
}

/// `16G`, `800M`, `4096` (megabytes), as sbatch's `--mem`.
fn valid_mem(m: &str) -> bool {
    let digits = m.trim_end_matches(['K', 'M', 'G', 'T']);
    !digits.is_empty() && digits.len() + 1 >= m.len() && digits.bytes().all(|b| b.is_ascii_digit())
}

impl SlurmConfig {
    /// Every problem, with key paths relative to `[processing.slurm]`.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut out = Vec::new();
        if !self.shared_dir.is_absolute() {
            out.push(ConfigIssue::new(
                "shared_dir",
                format!("{:?} must be an absolute path (the nodes see it at the same path)", self.shared_dir),
            ));
        }
        if !valid_time(&self.time) {
            out.push(ConfigIssue::new(
                "time",
                format!("{:?} is not a Slurm time limit (e.g. \"90\", \"02:00:00\", \"1-00\")", self.time),
            ));
        }
        if !valid_mem(&self.mem) {
            out.push(ConfigIssue::new(
                "mem",
                format!("{:?} is not a memory size (e.g. \"16G\", \"800M\")", self.mem),
            ));
        }
        if self.cpus == 0 {
            out.push(ConfigIssue::new("cpus", "must be at least 1"));
        }
        if self.max_attempts == 0 {
            out.push(ConfigIssue::new("max_attempts", "must be at least 1"));
        }
        if self.array_parallel == 0 {
            out.push(ConfigIssue::new("array_parallel", "must be at least 1"));
        }
        for (key, v, min) in [
            ("poll_interval_s", self.poll_interval_s, 0.05),
            ("command_timeout_s", self.command_timeout_s, 1.0),
            ("fallback_after_s", self.fallback_after_s, 0.0),
        ] {
            if !(v.is_finite() && v >= min) {
                out.push(ConfigIssue::new(key, format!("{v} must be a number of seconds >= {min}")));
            }
        }
        for (key, v) in [("partition", &self.partition), ("account", &self.account)] {
            if let Some(v) = v {
                if v.is_empty() || !v.bytes().all(|b| b.is_ascii_alphanumeric() || b"_-.".contains(&b)) {
                    out.push(ConfigIssue::new(
                        key,
                        format!("{v:?}: expected letters, digits, '_', '-' or '.'"),
                    ));
                }
            }
        }
        for (key, v) in [("module", &self.module), ("container", &self.container)] {
            if v.as_deref().is_some_and(|s| s.contains('\n') || s.contains('\r')) {
                out.push(ConfigIssue::new(key, "must be one line"));
            }
        }
        if self.command_prefix.iter().any(|s| s.is_empty()) {
            out.push(ConfigIssue::new("command_prefix", "has an empty word"));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The crate has no TOML parser; serde_json reads the same shape.
    fn parse(json: &str) -> SlurmConfig {
        serde_json::from_str(json).unwrap()
    }

    #[test]
    fn defaults_are_valid_and_what_the_readme_says() {
        let c = parse(r#"{"shared_dir": "/cluster/wheat"}"#);
        assert!(c.validate().is_empty(), "{:?}", c.validate());
        assert_eq!(
            (c.time.as_str(), c.mem.as_str(), c.cpus, c.gpus, c.max_attempts),
            ("02:00:00", "16G", 8, 0, 3)
        );
        assert_eq!((c.poll_interval_s, c.fallback_after_s), (15.0, 1800.0));
    }

    #[test]
    fn every_bad_key_is_named() {
        let c = parse(
            r#"{"shared_dir": "rel/dir", "time": "2h", "mem": "lots", "cpus": 0, "max_attempts": 0,
                "poll_interval_s": -1, "partition": "gpu;rm", "module": "a\nb", "command_prefix": ["ssh", ""]}"#,
        );
        let keys: Vec<String> = c.validate().into_iter().map(|i| i.path).collect();
        for k in [
            "shared_dir",
            "time",
            "mem",
            "cpus",
            "max_attempts",
            "poll_interval_s",
            "partition",
            "module",
            "command_prefix",
        ] {
            assert!(keys.iter().any(|x| x == k), "{k} not reported in {keys:?}");
        }
    }

    #[test]
    fn slurm_time_and_memory_formats() {
        for t in ["90", "30:00", "02:00:00", "1-00", "1-12:30", "2-00:00:00"] {
            assert!(valid_time(t), "{t}");
        }
        for t in ["", "2h", "1:2:3:4", "-1", "a-00"] {
            assert!(!valid_time(t), "{t}");
        }
        for m in ["16G", "800M", "4096", "1T"] {
            assert!(valid_mem(m), "{m}");
        }
        for m in ["", "G", "16GB", "x"] {
            assert!(!valid_mem(m), "{m}");
        }
    }
}
