//! The season report (`wheatd season --report DIR`): `season.html`, one self-contained page
//! (figures embedded) with, per plot, the growth curves of every genotype with their 95 %
//! bands ([`super::plots::season_png`], also written as `season-<plot>.png`), the nights
//! (status, heads, reasons, flags), the night-to-night change of each genotype's mean length,
//! and the ranking of the genotypes by length over the nights.

use std::fmt::Write as _;
use std::path::Path;

use wheat3dgs_core::store::atomic::write_atomic;
use wheat3dgs_phenotype::Trait;

use super::{esc, figure, format_sig, plots, ReportError};
use crate::season::{Flag, NightStatus, PlotSeason};

fn flags(f: &[Flag]) -> String {
    f.iter()
        .map(|f| match f {
            Flag::Skipped => "skipped",
            Flag::Degraded => "degraded",
            Flag::Jump => "jump",
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Writes `season.html` and `season-<plot>.png` into `dir` (created if needed); returns the
/// file names written.
pub fn write_season_report(seasons: &[PlotSeason], dir: &Path) -> Result<Vec<String>, ReportError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| wheat3dgs_core::store::StoreError::io(dir, "create the report folder", e))?;
    let mut files = Vec::new();
    let mut h = String::from(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>Season</title><style>\
         body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}\
         td,th{border:1px solid #ccc;padding:2px 8px;text-align:right}th{background:#f4f4f4}\
         td.l{text-align:left}.flag{color:#b00}img{max-width:100%}</style></head><body>\n",
    );
    let _ = writeln!(h, "<h1>Season</h1>");
    if seasons.is_empty() {
        let _ = writeln!(h, "<p>No plot has been scanned yet.</p>");
    }
    for s in seasons {
        let _ = writeln!(h, "<h2>Plot {}</h2>", esc(&s.plot_id));
        if s.omitted_nights > 0 {
            let _ = writeln!(h, "<p>The first {} nights are not shown.</p>", s.omitted_nights);
        }
        let name = format!("season-{}.png", s.plot_id);
        let png = plots::season_png(&dir.join(&name), s)?;
        figure(&mut h, &png, &format!("growth curves of plot {}", s.plot_id));
        files.push(name);

        let _ = writeln!(
            h,
            "<h3>Nights</h3><table><tr><th>night</th><th>scan</th><th>trigger</th><th>status</th>\
             <th>heads</th><th>flags</th><th>reasons</th></tr>"
        );
        for n in &s.nights {
            let status = match n.status {
                NightStatus::Measured => "measured",
                NightStatus::Degraded => "degraded",
                NightStatus::Skipped => "skipped",
            };
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td class=l>{}</td><td class=l>{}</td><td class=l>{}</td><td>{}</td>\
                 <td class=\"l flag\">{}</td><td class=l>{}</td></tr>",
                n.night,
                esc(&n.scan_id),
                esc(&n.trigger),
                status,
                n.n_heads.map_or("–".into(), |c| c.to_string()),
                flags(&n.flags),
                esc(&n.reasons.join("; "))
            );
        }
        let _ = writeln!(h, "</table>");

        for (title, t) in
            [("length (cm)", Trait::Length), ("width (cm)", Trait::Width), ("volume (cm³)", Trait::Volume)]
        {
            let _ = writeln!(
                h,
                "<h3>Mean {title} per night: change from the previous measured night, rank</h3>\
                 <table><tr><th>genotype</th>"
            );
            for n in &s.nights {
                let _ = write!(h, "<th>{}</th>", n.night);
            }
            let _ = writeln!(h, "</tr>");
            for r in &s.rows {
                let _ = write!(h, "<tr><td class=l>{}</td>", esc(&r.genotype));
                for p in r.points(t) {
                    let cell = match p.mean {
                        Some(m) => {
                            let change = p.change.map_or(String::new(), |c| {
                                format!(
                                    "<br><small>{}{}</small>",
                                    if c >= 0.0 { "+" } else { "" },
                                    format_sig(c, 2)
                                )
                            });
                            let rank = p.rank.map_or(String::new(), |k| format!("<br><small>#{k}</small>"));
                            let flag = if p.flags.contains(&Flag::Jump) {
                                " <span class=flag>jump</span>"
                            } else {
                                ""
                            };
                            format!("{}{flag}{change}{rank}", format_sig(m, 3))
                        }
                        None => "–".into(),
                    };
                    let _ = write!(h, "<td>{cell}</td>");
                }
                let _ = writeln!(h, "</tr>");
            }
            let _ = writeln!(h, "</table>");
        }
    }
    let _ = writeln!(h, "</body></html>");
    write_atomic(dir.join("season.html"), h.as_bytes())?;
    files.insert(0, "season.html".into());
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::season::{NightInput, NightResult};
    use crate::summary::{AnovaTraits, PlotSummary, Quality, RowTraits, TraitStats, SUMMARY_SCHEMA};
    use time::OffsetDateTime;

    fn night(k: i64, len: f64, skipped: bool) -> NightInput {
        let at = OffsetDateTime::UNIX_EPOCH + time::Duration::days(k);
        let st = |m: f64| TraitStats { mean: Some(m), sd: Some(0.1 * m), median: Some(m) };
        let result = if skipped {
            NightResult::Skipped("failed: rig stuck".into())
        } else {
            NightResult::Measured(Box::new(PlotSummary {
                schema: SUMMARY_SCHEMA.into(),
                msg_id: format!("r:s{k}:p"),
                scan_id: format!("s{k}"),
                plot_id: "p".into(),
                captured_at: at,
                n_views: 36,
                n_heads: 20,
                rows: vec![RowTraits {
                    row: 1,
                    genotype: "CH <Nara>".into(),
                    n_heads: 20,
                    length_cm: st(len),
                    width_cm: st(0.15 * len),
                    volume_cm3: st(0.1 * len * len),
                }],
                anova: AnovaTraits::default(),
                quality: Quality::default(),
                warnings: vec![],
                result_version: None,
                gpu_fallback: None,
            }))
        };
        NightInput { scan_id: format!("s{k}"), started_at: at, trigger: "schedule".into(), result }
    }

    #[test]
    fn the_page_shows_every_night_its_flags_and_the_escaped_genotype() {
        let nights =
            vec![night(1, 5.0, false), night(2, 0.0, true), night(3, 6.0, false), night(4, 6.5, false)];
        let season = PlotSeason::build("r", "p", &nights).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let files = write_season_report(&[season], dir.path()).unwrap();
        assert_eq!(files, vec!["season.html".to_string(), "season-p.png".to_string()]);
        let html = std::fs::read_to_string(dir.path().join("season.html")).unwrap();
        assert!(html.contains("CH &lt;Nara&gt;"), "genotype escaped");
        assert!(html.contains("failed: rig stuck") && html.contains("skipped"));
        assert!(html.contains("data:image/png;base64,"));
        assert!(html.contains("+1.0") || html.contains("+1"), "change shown");
        let png = image::open(dir.path().join("season-p.png")).unwrap();
        assert_eq!((png.width(), png.height()), (1500, 520));
    }
}
