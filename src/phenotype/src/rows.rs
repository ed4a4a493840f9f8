//! Per-row (= per-genotype) statistics: row assignment from `plot.json`, per-row summaries
//! (n, mean, sd, median of each trait), `rows.csv`, and one-way ANOVA of each trait across
//! rows.
//!
//! `rows.csv` columns: `row,genotype,n`, then for each trait `length_cm`, `width_cm`,
//! `volume_cm3`: `<trait>_mean,<trait>_sd,<trait>_median`. `n` is the number of heads of the row
//! with at least one measured trait (degenerate heads are left out); each statistic uses the
//! heads where that trait is present. Statistics that need more heads than the row has (sd
//! with fewer than 2) are empty cells. Numbers are in Rust's shortest round-trip form.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::stats::{mean, median, one_way_anova, sample_sd, Anova};
use super::Result;
use wheat3dgs_core::store::atomic::write_atomic;
use wheat3dgs_core::store::heads::HeadRecord;
use wheat3dgs_core::store::plot::PlotInfo;

/// The traits summarised per row, with their `heads.csv` column names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Trait {
    #[serde(rename = "length_cm")]
    Length,
    #[serde(rename = "width_cm")]
    Width,
    #[serde(rename = "volume_cm3")]
    Volume,
}

impl Trait {
    /// All summarised traits, in column order.
    pub const ALL: [Trait; 3] = [Trait::Length, Trait::Width, Trait::Volume];

    /// The `heads.csv` column (and unit) of the trait.
    pub fn column(self) -> &'static str {
        match self {
            Trait::Length => "length_cm",
            Trait::Width => "width_cm",
            Trait::Volume => "volume_cm3",
        }
    }

    /// The trait's value in a record.
    pub fn of(self, h: &HeadRecord) -> Option<f64> {
        match self {
            Trait::Length => h.length_cm,
            Trait::Width => h.width_cm,
            Trait::Volume => h.volume_cm3,
        }
    }
}

/// Sets `row` and `genotype` of every record from the row whose x-range holds its centre (else
/// the nearest row, see [`PlotInfo::row_of`]). Records are left as they are when the plot has
/// no rows.
pub fn assign_rows(records: &mut [HeadRecord], plot: &PlotInfo) {
    for r in records {
        if let Some(row) = plot.row_of(r.centre[0]) {
            r.row = row.index;
            r.genotype = row.genotype.clone();
        }
    }
}

/// n, mean, sample sd and median of one trait in one row.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TraitSummary {
    pub n: usize,
    pub mean: Option<f64>,
    pub sd: Option<f64>,
    pub median: Option<f64>,
}

impl TraitSummary {
    /// Summary of `values`.
    pub fn of(values: &[f64]) -> Self {
        Self { n: values.len(), mean: mean(values), sd: sample_sd(values), median: median(values) }
    }
}

/// One line of `rows.csv`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RowSummary {
    pub row: u32,
    pub genotype: String,
    /// Heads of the row with at least one measured trait.
    pub n: usize,
    pub length_cm: TraitSummary,
    pub width_cm: TraitSummary,
    pub volume_cm3: TraitSummary,
}

impl RowSummary {
    /// The summary of `t`.
    pub fn trait_summary(&self, t: Trait) -> &TraitSummary {
        match t {
            Trait::Length => &self.length_cm,
            Trait::Width => &self.width_cm,
            Trait::Volume => &self.volume_cm3,
        }
    }
}

fn measured(h: &HeadRecord) -> bool {
    Trait::ALL.iter().any(|t| t.of(h).is_some())
}

/// Per-row summaries, ordered by row index. With `plot`, every row of the plot is listed (rows
/// without heads get n = 0) and genotypes come from the plot; rows that only appear in the
/// records follow in index order with the genotype of their first record.
pub fn row_summaries(records: &[HeadRecord], plot: Option<&PlotInfo>) -> Vec<RowSummary> {
    let mut by_row: BTreeMap<u32, (String, Vec<&HeadRecord>)> = BTreeMap::new();
    if let Some(p) = plot {
        for r in &p.rows {
            by_row.entry(r.index).or_insert_with(|| (r.genotype.clone(), Vec::new()));
        }
    }
    for h in records {
        by_row.entry(h.row).or_insert_with(|| (h.genotype.clone(), Vec::new())).1.push(h);
    }
    by_row
        .into_iter()
        .map(|(row, (genotype, heads))| {
            let values = |t: Trait| heads.iter().filter_map(|h| t.of(h)).collect::<Vec<f64>>();
            RowSummary {
                row,
                genotype,
                n: heads.iter().filter(|h| measured(h)).count(),
                length_cm: TraitSummary::of(&values(Trait::Length)),
                width_cm: TraitSummary::of(&values(Trait::Width)),
                volume_cm3: TraitSummary::of(&values(Trait::Volume)),
            }
        })
        .collect()
}

/// Column header of `rows.csv`.
pub fn rows_csv_header() -> Vec<String> {
    let mut h = vec!["row".to_string(), "genotype".to_string(), "n".to_string()];
    for t in Trait::ALL {
        for s in ["mean", "sd", "median"] {
            h.push(format!("{}_{s}", t.column()));
        }
    }
    h
}

/// The `rows.csv` text of `rows` (header line, `\n` line ends, empty cells for missing values).
pub fn rows_csv_string(rows: &[RowSummary]) -> String {
    let mut w = csv::WriterBuilder::new().terminator(csv::Terminator::Any(b'\n')).from_writer(Vec::new());
    let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    let mut lines: Vec<Vec<String>> = vec![rows_csv_header()];
    for r in rows {
        let mut cells = vec![r.row.to_string(), r.genotype.clone(), r.n.to_string()];
        for t in Trait::ALL {
            let s = r.trait_summary(t);
            cells.extend([opt(s.mean), opt(s.sd), opt(s.median)]);
        }
        lines.push(cells);
    }
    for l in &lines {
        // Writing into a Vec cannot fail.
        w.write_record(l).expect("write to Vec");
    }
    let bytes = w.into_inner().expect("flush to Vec");
    String::from_utf8(bytes).expect("CSV of UTF-8 strings is UTF-8")
}

/// Writes `rows.csv` atomically.
pub fn write_rows_csv(path: impl AsRef<Path>, rows: &[RowSummary]) -> Result<()> {
    write_atomic(path, rows_csv_string(rows).as_bytes())?;
    Ok(())
}

/// One-way ANOVA of each trait across rows; `None` for a trait when it cannot be computed
/// (fewer than 2 rows with values, no more heads than rows, or all values equal).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AnovaByTrait {
    pub length_cm: Option<Anova>,
    pub width_cm: Option<Anova>,
    pub volume_cm3: Option<Anova>,
}

impl AnovaByTrait {
    /// The ANOVA of `t`.
    pub fn get(&self, t: Trait) -> Option<&Anova> {
        match t {
            Trait::Length => self.length_cm.as_ref(),
            Trait::Width => self.width_cm.as_ref(),
            Trait::Volume => self.volume_cm3.as_ref(),
        }
    }
}

/// ANOVA of each trait with the rows (genotypes) as groups.
pub fn anova_by_trait(records: &[HeadRecord]) -> AnovaByTrait {
    let one = |t: Trait| {
        let mut groups: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
        for h in records {
            if let Some(v) = t.of(h) {
                groups.entry(h.row).or_default().push(v);
            }
        }
        let groups: Vec<Vec<f64>> = groups.into_values().collect();
        // All values equal: F = 0/0 says nothing; report no ANOVA rather than NaN.
        one_way_anova(&groups).ok().filter(|a| !a.f.is_nan())
    };
    AnovaByTrait {
        length_cm: one(Trait::Length),
        width_cm: one(Trait::Width),
        volume_cm3: one(Trait::Volume),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::plot::{Bounds, RowInfo};

    pub(crate) fn rec(id: u32, x: f64, l: Option<f64>, w: Option<f64>, v: Option<f64>) -> HeadRecord {
        HeadRecord {
            id,
            row: 0,
            genotype: String::new(),
            centre: [x, 0.5, 0.6],
            length_cm: l,
            width_cm: w,
            volume_cm3: v,
            curvature: l.map(|_| 1.01),
            inclination_deg: l.map(|_| 20.0),
            n_points: 100,
            n_views: 0,
        }
    }

    fn plot() -> PlotInfo {
        PlotInfo {
            plot_id: "p1".into(),
            bounds: Bounds { min: [0.0, 0.0, 0.0], max: [0.9, 1.0, 1.0] },
            rows: vec![
                RowInfo { index: 1, genotype: "CH Nara".into(), x_range: [0.0, 0.3] },
                RowInfo { index: 2, genotype: "Arina, \"old\"".into(), x_range: [0.3, 0.6] },
                RowInfo { index: 3, genotype: "empty".into(), x_range: [0.6, 0.9] },
            ],
        }
    }

    #[test]
    fn rows_are_assigned_by_centre_x_and_nearest_outside() {
        let mut r = vec![
            rec(1, 0.1, None, None, None),
            rec(2, 0.45, None, None, None),
            rec(3, -0.2, None, None, None),
        ];
        assign_rows(&mut r, &plot());
        assert_eq!((r[0].row, r[0].genotype.as_str()), (1, "CH Nara"));
        assert_eq!((r[1].row, r[1].genotype.as_str()), (2, "Arina, \"old\""));
        assert_eq!(r[2].row, 1, "outside the plot: nearest row");
    }

    #[test]
    fn summaries_and_rows_csv() {
        let mut r = vec![
            rec(1, 0.1, Some(8.0), Some(1.0), Some(4.0)),
            rec(2, 0.2, Some(10.0), Some(1.2), Some(6.0)),
            rec(3, 0.25, Some(9.0), Some(1.1), Some(5.0)),
            rec(4, 0.4, Some(7.0), Some(0.9), Some(3.0)),
            rec(5, 0.5, None, None, None),
        ];
        assign_rows(&mut r, &plot());
        let s = row_summaries(&r, Some(&plot()));
        assert_eq!(s.len(), 3);
        assert_eq!((s[0].row, s[0].n), (1, 3));
        assert_eq!(s[0].length_cm, TraitSummary { n: 3, mean: Some(9.0), sd: Some(1.0), median: Some(9.0) });
        assert_eq!(
            (s[1].n, s[1].length_cm.n, s[1].length_cm.sd),
            (1, 1, None),
            "degenerate head not counted"
        );
        assert_eq!((s[2].n, s[2].genotype.as_str()), (0, "empty"));

        let csv = rows_csv_string(&s);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "row,genotype,n,length_cm_mean,length_cm_sd,length_cm_median,width_cm_mean,width_cm_sd,\
             width_cm_median,volume_cm3_mean,volume_cm3_sd,volume_cm3_median"
        );
        assert_eq!(lines[1], "1,CH Nara,3,9,1,9,1.1,0.09999999999999998,1.1,5,1,5");
        assert_eq!(lines[2], "2,\"Arina, \"\"old\"\"\",1,7,,7,0.9,,0.9,3,,3");
        assert_eq!(lines[3], "3,empty,0,,,,,,,,,");
        assert_eq!(lines.len(), 4);

        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rows.csv");
        write_rows_csv(&p, &s).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), csv);
    }

    #[test]
    fn summaries_without_plot_follow_the_records() {
        let mut a = rec(1, 0.0, Some(1.0), None, None);
        a.row = 7;
        a.genotype = "G7".into();
        let s = row_summaries(&[a], None);
        assert_eq!((s.len(), s[0].row, s[0].genotype.as_str(), s[0].n), (1, 7, "G7", 1));
    }

    #[test]
    fn anova_per_trait_across_rows() {
        // Length groups as the textbook example of stats::tests (F = 8 with df 2, 12).
        let mut r = Vec::new();
        let mut id = 0;
        for (row, vals) in [
            (1u32, [1.0, 2.0, 3.0, 4.0, 5.0]),
            (2, [3.0, 4.0, 5.0, 6.0, 7.0]),
            (3, [5.0, 6.0, 7.0, 8.0, 9.0]),
        ] {
            for v in vals {
                id += 1;
                let mut h = rec(id, 0.0, Some(v), Some(1.0), None);
                h.row = row;
                r.push(h);
            }
        }
        let a = anova_by_trait(&r);
        let l = a.length_cm.unwrap();
        assert!((l.f - 8.0).abs() < 1e-12 && (l.df_between, l.df_within) == (2, 12));
        // Width constant everywhere: F = 0/0, no ANOVA.
        assert_eq!(a.width_cm, None);
        assert_eq!(a.volume_cm3, None, "no values");
        assert_eq!(a.get(Trait::Length), Some(&l));
        let json = serde_json::to_value(a).unwrap();
        assert_eq!(json["length_cm"]["F"], 8.0);
    }
}
