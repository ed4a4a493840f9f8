//! `wheatd cameras`: discover, list and test-trigger the configured cameras.

use std::path::PathBuf;
use std::process::ExitCode;

use wheat3dgs::config::Config;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// The TOML config file.
    #[arg(long)]
    pub config: PathBuf,
    /// Test triggers per camera, and synchronized rounds across all cameras.
    #[arg(long, default_value_t = 10)]
    pub triggers: u32,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let cfg = Config::load(&a.config).map_err(|e| usage(e.to_string()))?;
    let report = wheat3dgs::cameras::cameras_command(&cfg, a.triggers)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", wheat3dgs::cameras::format_report(&report));
    }
    let failed = report.cameras.iter().filter(|c| c.frames < c.triggers).count();
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} configured cameras did not deliver every test frame",
            report.cameras.len()
        );
    }
    Ok(ExitCode::SUCCESS)
}
