//! `heads.csv`: one row per wheat head (DESIGN.md §4). Used for results and for the simulator's
//! ground truth (`gt/heads.csv`), with the same columns.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::atomic::{read_bytes, write_atomic};
use super::error::{Result, StoreError};

/// Column header of `heads.csv`, in order (contract).
pub const HEADS_CSV_HEADER: &str =
    "id,row,genotype,x,y,z,length_cm,width_cm,volume_cm3,curvature,inclination_deg,n_points,n_views";

/// One wheat head. Traits are `None` when they could not be measured (written as empty cells).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadRecord {
    pub id: u32,
    pub row: u32,
    pub genotype: String,
    /// Centre in the plot frame, metres.
    pub centre: [f64; 3],
    pub length_cm: Option<f64>,
    pub width_cm: Option<f64>,
    pub volume_cm3: Option<f64>,
    /// Arc length / chord (>= 1).
    pub curvature: Option<f64>,
    /// Angle between the head's main axis and the vertical, degrees.
    pub inclination_deg: Option<f64>,
    pub n_points: u32,
    pub n_views: u32,
}

/// Cells of one record, in [`HEADS_CSV_HEADER`] order.
fn cells(h: &HeadRecord) -> [String; 13] {
    let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    [
        h.id.to_string(),
        h.row.to_string(),
        h.genotype.clone(),
        h.centre[0].to_string(),
        h.centre[1].to_string(),
        h.centre[2].to_string(),
        opt(h.length_cm),
        opt(h.width_cm),
        opt(h.volume_cm3),
        opt(h.curvature),
        opt(h.inclination_deg),
        h.n_points.to_string(),
        h.n_views.to_string(),
    ]
}

/// The CSV text of `heads`: header line, one line per head, `\n` line ends, numbers in Rust's
/// shortest round-trip form, `None` as an empty cell, genotypes quoted when they need it.
pub fn heads_csv_string(heads: &[HeadRecord]) -> String {
    let mut w = csv::WriterBuilder::new().terminator(csv::Terminator::Any(b'\n')).from_writer(Vec::new());
    let header: Vec<&str> = HEADS_CSV_HEADER.split(',').collect();
    // Writing into a Vec cannot fail.
    w.write_record(&header).expect("write to Vec");
    for h in heads {
        w.write_record(cells(h)).expect("write to Vec");
    }
    let bytes = w.into_inner().expect("flush to Vec");
    String::from_utf8(bytes).expect("all cells are UTF-8")
}

/// Writes `heads.csv` atomically.
pub fn write_heads_csv(path: impl AsRef<Path>, heads: &[HeadRecord]) -> Result<()> {
    write_atomic(path, heads_csv_string(heads).as_bytes())
}

/// Reads `heads.csv`. The header must be exactly [`HEADS_CSV_HEADER`]; errors name the line
/// and column.
pub fn read_heads_csv(path: impl AsRef<Path>) -> Result<Vec<HeadRecord>> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    parse_heads_csv(path, &bytes)
}

fn parse_heads_csv(path: &Path, bytes: &[u8]) -> Result<Vec<HeadRecord>> {
    let columns: Vec<&str> = HEADS_CSV_HEADER.split(',').collect();
    let mut r = csv::ReaderBuilder::new().has_headers(false).flexible(true).from_reader(bytes);
    let mut records = r.records();
    let csv_err = |e: csv::Error| {
        let line = e.position().map_or(0, |p| p.line() as usize);
        StoreError::line(path, line, format!("unreadable CSV: {e}"))
    };
    let header = match records.next() {
        None => {
            return Err(StoreError::invalid(
                path,
                format!("empty file, expected the header {HEADS_CSV_HEADER}"),
            ))
        }
        Some(h) => h.map_err(csv_err)?,
    };
    let found: Vec<&str> = header.iter().collect();
    if found != columns {
        return Err(StoreError::line(
            path,
            1,
            format!(
                "expected header {HEADS_CSV_HEADER}, found {}",
                crate::text::escape_controls(&found.join(","))
            ),
        ));
    }
    let mut heads = Vec::new();
    for rec in records {
        let rec = rec.map_err(csv_err)?;
        let line = rec.position().map_or(0, |p| p.line() as usize);
        if rec.len() != columns.len() {
            return Err(StoreError::line(
                path,
                line,
                format!("expected {} columns, found {}", columns.len(), rec.len()),
            ));
        }
        let cell = |i: usize| rec.get(i).unwrap_or("");
        let bad = |i: usize, what: &str| {
            StoreError::line(
                path,
                line,
                format!("column {}: expected {what}, found {:?}", columns[i], cell(i)),
            )
        };
        let int = |i: usize| cell(i).trim().parse::<u32>().map_err(|_| bad(i, "a non-negative integer"));
        let num = |i: usize| cell(i).trim().parse::<f64>().map_err(|_| bad(i, "a number"));
        let opt = |i: usize| {
            let c = cell(i).trim();
            if c.is_empty() {
                Ok(None)
            } else {
                c.parse::<f64>().map(Some).map_err(|_| bad(i, "a number or an empty cell"))
            }
        };
        heads.push(HeadRecord {
            id: int(0)?,
            row: int(1)?,
            genotype: cell(2).to_string(),
            centre: [num(3)?, num(4)?, num(5)?],
            length_cm: opt(6)?,
            width_cm: opt(7)?,
            volume_cm3: opt(8)?,
            curvature: opt(9)?,
            inclination_deg: opt(10)?,
            n_points: int(11)?,
            n_views: int(12)?,
        });
    }
    Ok(heads)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<HeadRecord> {
        vec![
            HeadRecord {
                id: 1,
                row: 2,
                genotype: "CH Claro".into(),
                centre: [0.1, -0.25, 0.8123456789012345],
                length_cm: Some(8.25),
                width_cm: Some(1.1),
                volume_cm3: Some(3.0),
                curvature: Some(1.02),
                inclination_deg: Some(12.5),
                n_points: 812,
                n_views: 9,
            },
            HeadRecord {
                id: 17,
                row: 3,
                genotype: "line \"7\", early".into(),
                centre: [1.0 / 3.0, 2e-7, 0.0],
                length_cm: None,
                width_cm: Some(0.9),
                volume_cm3: None,
                curvature: None,
                inclination_deg: None,
                n_points: 0,
                n_views: 1,
            },
        ]
    }

    #[test]
    fn heads_csv_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("heads.csv");
        write_heads_csv(&p, &sample()).unwrap();
        assert_eq!(read_heads_csv(&p).unwrap(), sample());
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], HEADS_CSV_HEADER);
        assert_eq!(lines[1], "1,2,CH Claro,0.1,-0.25,0.8123456789012345,8.25,1.1,3,1.02,12.5,812,9");
        assert_eq!(lines[2], "17,3,\"line \"\"7\"\", early\",0.3333333333333333,0.0000002,0,,0.9,,,,0,1");
        assert!(!text.contains('\r'));
    }

    #[test]
    fn empty_table_has_only_the_header() {
        assert_eq!(heads_csv_string(&[]), format!("{HEADS_CSV_HEADER}\n"));
        assert_eq!(parse_heads_csv(Path::new("h.csv"), heads_csv_string(&[]).as_bytes()).unwrap(), vec![]);
    }

    #[test]
    fn bad_heads_csv_names_line_and_column() {
        let good = heads_csv_string(&sample());
        let cases = [
            (good.replacen("length_cm", "len_cm", 1), "h.csv line 1: expected header id,row,genotype"),
            (
                good.replace(",8.25,", ",abc,"),
                "h.csv line 2: column length_cm: expected a number or an empty cell, found \"abc\"",
            ),
            (
                good.replace("17,3,", "17,-3,"),
                "h.csv line 3: column row: expected a non-negative integer, found \"-3\"",
            ),
            (
                good.replace(",0.1,-0.25,", ",,-0.25,"),
                "h.csv line 2: column x: expected a number, found \"\"",
            ),
            (good.replace(",812,9", ",812"), "h.csv line 2: expected 13 columns, found 12"),
            (String::new(), "h.csv: empty file"),
            // Found by `cargo fuzz run heads_csv`: a quoted header cell holding a line break.
            (format!("\"i\nd\",{}", &good[3..]), "found i\\nd,row"),
        ];
        for (text, fragment) in cases {
            let msg = parse_heads_csv(Path::new("h.csv"), text.as_bytes()).unwrap_err().to_string();
            assert!(msg.contains(fragment), "expected {fragment:?} in {msg:?}");
            assert!(!msg.contains('\n'), "{msg}");
        }
    }
}
