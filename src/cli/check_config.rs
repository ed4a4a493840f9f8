//! `wheatd check-config`: validate a config file; every error names its key path (exit 2 on errors).

use std::path::PathBuf;
use std::process::ExitCode;

use wheat3dgs::config::Config;

#[derive(clap::Args)]
pub struct Args {
    /// The TOML config file.
    pub file: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Args { file } = args;
    check_config(&file)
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
