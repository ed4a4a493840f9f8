//! The batch scripts `sbatch` runs: one plot (`plot_script`) or a job array of many
//! (`array_script`, one staged folder per line of `tasks.txt`). A staged folder holds
//! `dataset/` + `dataset.sha256`, `pipeline.toml` and `job.json`; the job checks the dataset's
//! checksums, runs `wheatd process`, and leaves `result/` + `result.sha256` (renamed into place
//! last, so a result with its manifest is a finished one).

use std::path::Path;

use crate::SlurmConfig;

/// `s` as one single-quoted shell word.
pub fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn header(cfg: &SlurmConfig, name: &str, output: &str) -> String {
    let mut s = String::from("#!/bin/bash\n");
    s += &format!("#SBATCH --job-name={name}\n");
    s += &format!("#SBATCH --output={output}\n");
    s += &format!("#SBATCH --time={}\n", cfg.time);
    s += &format!("#SBATCH --mem={}\n", cfg.mem);
    s += &format!("#SBATCH --cpus-per-task={}\n", cfg.cpus);
    if let Some(p) = &cfg.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(a) = &cfg.account {
        s += &format!("#SBATCH --account={a}\n");
    }
    if cfg.gpus > 0 {
        s += &format!("#SBATCH --gres=gpu:{}\n", cfg.gpus);
    }
    s += &format!("# wheat3dgs processing job, written by wheatd {}\n", env!("CARGO_PKG_VERSION"));
    s += "set -euo pipefail\n";
    if let Some(m) = &cfg.module {
        s += m;
        s += "\n";
    }
    s
}

/// `wheatd` as the node runs it: quoted, behind the configured container prefix if any.
fn wheatd_command(cfg: &SlurmConfig, wheatd: &Path) -> String {
    let w = shell_quote(&wheatd.to_string_lossy());
    match &cfg.container {
        Some(c) => format!("{c} {w}"),
        None => w,
    }
}

/// The body run in a staged folder `$STAGE`.
fn body(cfg: &SlurmConfig, wheatd: &Path) -> String {
    let run = wheatd_command(cfg, wheatd);
    format!(
        r#"cd "$STAGE"
echo "wheat3dgs: job ${{SLURM_JOB_ID:-?}} on $(hostname) in $STAGE"
(cd dataset && sha256sum --quiet --strict -c ../dataset.sha256)
rm -rf .result.partial result result.sha256 .result.sha256.partial
mkdir .result.partial
{run} process dataset --out .result.partial --config pipeline.toml --job job.json
(cd .result.partial && find . -type f -print0 | sort -z | xargs -0 -r sha256sum) > .result.sha256.partial
mv .result.partial result
mv .result.sha256.partial result.sha256
echo "wheat3dgs: done"
"#
    )
}

/// The script of one staged plot folder `stage`; its output goes to `stage/slurm-<job>.out`.
pub fn plot_script(cfg: &SlurmConfig, wheatd: &Path, stage: &Path, job_name: &str) -> String {
    let stage_s = stage.to_string_lossy();
    let mut s = header(cfg, job_name, &format!("{stage_s}/slurm-%j.out"));
    s += &format!("STAGE={}\n", shell_quote(&stage_s));
    s += &body(cfg, wheatd);
    s
}

/// The script of a job array over `tasks` (a file with one staged folder per line; task `k`
/// takes line `k + 1`); each task's output goes to its own folder's `slurm-<array>_<task>.out`
/// (Slurm writes it to `run_dir` first, where the script cannot know the folder yet).
pub fn array_script(
    cfg: &SlurmConfig,
    wheatd: &Path,
    run_dir: &Path,
    tasks: &Path,
    job_name: &str,
) -> String {
    let mut s = header(cfg, job_name, &format!("{}/slurm-%A_%a.out", run_dir.to_string_lossy()));
    s += &format!(
        "STAGE=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {})\n",
        shell_quote(&tasks.to_string_lossy())
    );
    s += "test -n \"$STAGE\" || { echo \"wheat3dgs: no task $SLURM_ARRAY_TASK_ID\" >&2; exit 2; }\n";
    s += &body(cfg, wheatd);
    s
}

/// The test job of `wheatd cluster check`: the same account, partition, module and container
/// as a plot job, but one CPU, 200 MB and 5 minutes; it runs `wheatd --version` on the node and
/// writes what it printed to `dir/version.txt`.
pub fn check_script(cfg: &SlurmConfig, wheatd: &Path, dir: &Path) -> String {
    let mut small = cfg.clone();
    small.cpus = 1;
    small.mem = "200M".into();
    small.time = "5".into();
    small.gpus = 0;
    let d = dir.to_string_lossy();
    let mut s = header(&small, "wheat3dgs-check", &format!("{d}/slurm-%j.out"));
    let run = wheatd_command(cfg, wheatd);
    s += &format!(
        "cd {}
",
        shell_quote(&d)
    );
    s += &format!(
        "{run} --version > version.txt.partial
"
    );
    s += "hostname >> version.txt.partial
mv version.txt.partial version.txt
";
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SlurmConfig {
        serde_json::from_str(
            r#"{"shared_dir": "/shared", "partition": "gpu", "gpus": 1, "module": "module load cuda/12",
                "container": "apptainer exec --nv /img/wheatd.sif", "account": "plants"}"#,
        )
        .unwrap()
    }

    #[test]
    fn plot_script_asks_for_what_the_config_says_and_checks_before_and_after() {
        let s = plot_script(&cfg(), Path::new("/opt/wheatd"), Path::new("/shared/rig/it's"), "wheat3dgs-p1");
        for line in [
            "#SBATCH --partition=gpu\n",
            "#SBATCH --account=plants\n",
            "#SBATCH --gres=gpu:1\n",
            "#SBATCH --time=02:00:00\n",
            "#SBATCH --mem=16G\n",
            "#SBATCH --cpus-per-task=8\n",
            "#SBATCH --output=/shared/rig/it's/slurm-%j.out\n",
            "module load cuda/12\n",
            "STAGE='/shared/rig/it'\\''s'\n",
            "sha256sum --quiet --strict -c ../dataset.sha256",
            "apptainer exec --nv /img/wheatd.sif '/opt/wheatd' process dataset --out .result.partial --config pipeline.toml --job job.json\n",
        ] {
            assert!(s.contains(line), "missing {line:?} in\n{s}");
        }
        // The manifest is renamed into place last: a result with a manifest is complete.
        let (a, b) =
            (s.find("mv .result.partial result\n").unwrap(), s.find("mv .result.sha256.partial").unwrap());
        assert!(a < b);
    }

    #[test]
    fn without_gpus_no_gres_line() {
        let mut c = cfg();
        c.gpus = 0;
        c.partition = None;
        let s = plot_script(&c, Path::new("wheatd"), Path::new("/s"), "j");
        assert!(!s.contains("--gres") && !s.contains("--partition"), "{s}");
    }

    #[test]
    fn shell_quote_survives_the_shell() {
        for word in ["plain", "with space", "it's", "$(rm -rf /)", "a\"b"] {
            let out = std::process::Command::new("sh")
                .arg("-c")
                .arg(format!("printf %s {}", shell_quote(word)))
                .output()
                .unwrap();
            assert_eq!(String::from_utf8(out.stdout).unwrap(), word);
        }
    }
}
