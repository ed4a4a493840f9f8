//! `wheatd season`: the trajectories of every genotype over the nights the daemon has scanned,
//! read from its state database (the same documents it publishes on `plot/<id>/season`).

use std::path::PathBuf;
use std::process::ExitCode;

use wheat3dgs::config::Config;
use wheat3dgs::phenotype::Trait;
use wheat3dgs::pipeline::season::{Flag, NightStatus, PlotSeason};

use super::{sig4, usage};

#[derive(clap::Args)]
pub struct Args {
    /// The daemon's TOML config file (its `storage.root` holds the state database).
    #[arg(long)]
    pub config: PathBuf,
    /// Only this plot (default: every plot scanned).
    #[arg(long)]
    pub plot: Option<String>,
    /// Print the season documents (`wheat3dgs.plot-season/1`) as one JSON array.
    #[arg(long, conflicts_with = "csv")]
    pub json: bool,
    /// Print one CSV line per plot, row, trait and night.
    #[arg(long)]
    pub csv: bool,
    /// Also write the season report into this folder: `season.html` (one self-contained
    /// page per run of the command, all plots) and its figures as `season-<plot>-*.png`.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let cfg = Config::load(&a.config).map_err(|e| usage(e.to_string()))?;
    let seasons = wheat3dgs::daemon::ops::seasons(&cfg, a.plot.as_deref())?;
    if let Some(dir) = &a.report {
        let files = wheat3dgs::pipeline::report::season::write_season_report(&seasons, dir)?;
        eprintln!("season report: {}", files.join(", "));
    }
    if a.json {
        super::print_json(&seasons)?;
    } else if a.csv {
        for (i, s) in seasons.iter().enumerate() {
            let text = s.to_csv();
            let mut lines = text.lines();
            let header = lines.next().unwrap_or_default();
            if i == 0 {
                println!("plot_id,{header}");
            }
            for l in lines {
                println!("{},{l}", s.plot_id);
            }
        }
    } else {
        for s in &seasons {
            print!("{}", table(s));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The season as text: the nights, then per trait one line per row with its mean per night
/// (`*` jump, `d` degraded, `-` skipped).
fn table(s: &PlotSeason) -> String {
    let mut out = format!("plot {} — {} nights\n", s.plot_id, s.nights.len() + s.omitted_nights as usize);
    for n in &s.nights {
        let status = match n.status {
            NightStatus::Measured => "measured",
            NightStatus::Degraded => "degraded",
            NightStatus::Skipped => "skipped",
        };
        let jump = if n.flags.contains(&Flag::Jump) { " (head count jumps)" } else { "" };
        let heads = n.n_heads.map_or("-".into(), |h| h.to_string());
        out += &format!(
            "  night {:>3}  {}  {:<8} {:>5} heads{jump}{}\n",
            n.night,
            n.scan_id,
            status,
            heads,
            if n.reasons.is_empty() { String::new() } else { format!("  {}", n.reasons.join("; ")) }
        );
    }
    for t in Trait::ALL {
        out += &format!("  {} (mean per night)\n", wheat3dgs::pipeline::report::plots::unit(t));
        for r in &s.rows {
            let cells: Vec<String> = r
                .points(t)
                .iter()
                .map(|p| {
                    let mark = if p.flags.contains(&Flag::Jump) {
                        "*"
                    } else if p.flags.contains(&Flag::Degraded) {
                        "d"
                    } else {
                        ""
                    };
                    match p.mean {
                        Some(m) => format!("{:>7}", format!("{}{mark}", sig4(m))),
                        None => format!("{:>7}", "-"),
                    }
                })
                .collect();
            out += &format!("    {:>2} {:<14} {}\n", r.row, r.genotype, cells.join(""));
        }
    }
    out
}
