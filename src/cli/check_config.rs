//! `wheatd check-config`: validate a config file; every error names its key path (exit 2 on errors).

use std::path::PathBuf;
use std::process::ExitCode;

use wheat3dgs::config::Config;

#[derive(clap::Args)]
pub struct Args {
    /// The TOML config file.
    pub file: PathBuf,
    /// Print `{"file", "valid", "errors": [{"path", "message"}], "rig", "cameras", "plots"}`
    /// (the last three `null` when not valid); the exit code is the same.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Args { file, json } = args;
    if json {
        return check_config_json(&file);
    }
    check_config(&file)
}

fn check_config_json(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    let (cfg, issues) = match Config::load(file) {
        Ok(cfg) => (Some(cfg), Vec::new()),
        Err(e) => (None, e.issues),
    };
    let errors: Vec<_> =
        issues.iter().map(|i| serde_json::json!({ "path": i.path, "message": i.message })).collect();
    super::print_json(&serde_json::json!({
        "file": file,
        "valid": cfg.is_some(),
        "errors": errors,
        "rig": cfg.as_ref().map(|c| &c.rig.id),
        "cameras": cfg.as_ref().map(|c| c.rig.cameras.len()),
        "plots": cfg.as_ref().map(|c| c.plots.len()),
    }))?;
    Ok(if cfg.is_some() { ExitCode::SUCCESS } else { ExitCode::from(2) })
}

fn check_config(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    match Config::load(file) {
        Ok(cfg) => {
            println!(
                "{}: ok (rig {}, {} cameras, {} plots)",
                file.display(),
                cfg.rig.id,
                cfg.rig.cameras.len(),
                cfg.plots.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            for issue in &e.issues {
                println!("{}: {issue}", file.display());
            }
            Ok(ExitCode::from(2))
        }
    }
}
