//! `wheatd`: the command-line edge of wheat3dgs — a thin clap layer over the library.
//!
//! Exit codes (DESIGN.md §5): 0 ok, 1 runtime failure, 2 bad usage or bad config. Errors print as
//! one line (`{:#}` of the anyhow chain), never a panic or a backtrace.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use wheat3dgs::config::Config;

#[derive(Parser)]
#[command(name = "wheatd", version, about = "Edge daemon of a wheat phenotyping rig: capture, 3D Gaussian Splatting, wheat head traits, MQTT")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Validate a config file; every error names its key path (exit 2 on errors).
    CheckConfig {
        /// The TOML config file.
        file: PathBuf,
    },
}

/// An error that maps to exit code 2 (bad usage or bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::CheckConfig { file } => check_config(&file),
    }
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

fn usage(msg: impl Into<String>) -> anyhow::Error {
    UsageError(msg.into()).into()
}
