//! `wheatd`: the command-line edge of wheat3dgs — a thin clap layer over the library.
//!
//! Exit codes (DESIGN.md §5): 0 ok, 1 runtime failure, 2 bad usage or bad config. Errors print as
//! one line (`{:#}` of the anyhow chain), never a panic or a backtrace.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use wheat3dgs::config::Config;
use wheat3dgs::sim::Preset;

#[derive(Parser)]
#[command(
    name = "wheatd",
    version,
    about = "Edge daemon of a wheat phenotyping rig: capture, 3D Gaussian Splatting, wheat head traits, MQTT"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a synthetic plot dataset with exact ground truth (same seed, same bytes).
    Simulate {
        /// Size preset: tiny, small, plot or full.
        #[arg(long, default_value = "small")]
        preset: String,
        /// Output dataset folder (created; existing files are overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the plot, the images' noise and every other random draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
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
        Command::Simulate { preset, out, seed } => simulate(&preset, &out, seed),
    }
}

fn simulate(preset: &str, out: &std::path::Path, seed: u64) -> anyhow::Result<ExitCode> {
    let preset: Preset = preset.parse().map_err(|e: wheat3dgs::sim::SimError| usage(e.to_string()))?;
    let summary = wheat3dgs::sim::write_dataset(preset, seed, out)
        .with_context(|| format!("simulating preset {preset} into {}", out.display()))?;
    let i = &summary.info;
    let t = &summary.timings;
    println!(
        "{}: preset {} seed {}: {} heads ({} seen), {} views {}x{}, {} visible head instances, {} sparse points",
        out.display(),
        i.preset,
        i.seed,
        i.n_heads,
        i.heads_seen,
        i.n_views,
        i.width,
        i.height,
        i.visible_instances,
        i.n_points3d
    );
    println!(
        "time: {:.2} s total ({:.2} s scene, {:.2} s shadows, {:.2} s per view)",
        t.total_s,
        t.generate_s,
        t.shadow_map_s,
        t.mean_render_s()
    );
    Ok(ExitCode::SUCCESS)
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
