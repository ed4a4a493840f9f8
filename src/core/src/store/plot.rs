//! `plot.json`: the plot's id, bounds and seeding rows (index, genotype, x-range).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::atomic::{read_json, write_json};
use super::error::{Result, StoreError};

/// One seeding row of a plot; every row is one genotype.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowInfo {
    /// 1-based row index, increasing with x.
    pub index: u32,
    pub genotype: String,
    /// Extent of the row across the plot, metres in the plot frame: `[x_min, x_max]`.
    pub x_range: [f64; 2],
}

/// Axis-aligned bounds of the plot volume, metres in the plot frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Contents of `plot.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotInfo {
    pub plot_id: String,
    pub bounds: Bounds,
    pub rows: Vec<RowInfo>,
}

impl PlotInfo {
    /// Checks the plot: non-empty id, finite bounds with `min < max` on every axis, at least one
    /// row, each row with a non-empty genotype and a finite `x_min < x_max`, rows listed by
    /// strictly increasing index and ordered along x without overlap. `Err` says what is wrong.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.plot_id.trim().is_empty() {
            return Err("plot_id is empty".into());
        }
        for axis in 0..3 {
            let (lo, hi) = (self.bounds.min[axis], self.bounds.max[axis]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!(
                    "bounds on axis {}: expected finite min < max, found {lo} and {hi}",
                    ["x", "y", "z"][axis]
                ));
            }
        }
        if self.rows.is_empty() {
            return Err("rows is empty, expected at least one row".into());
        }
        for (i, r) in self.rows.iter().enumerate() {
            let at = format!("rows[{i}] (index {})", r.index);
            let [lo, hi] = r.x_range;
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!("{at}: x_range must be finite and increasing, found [{lo}, {hi}]"));
            }
            if r.genotype.trim().is_empty() {
                return Err(format!("{at}: genotype is empty"));
            }
            if i > 0 {
                let prev = &self.rows[i - 1];
                if r.index <= prev.index {
                    return Err(format!(
                        "{at}: row indices must increase, previous row has index {}",
                        prev.index
                    ));
                }
                if lo < prev.x_range[1] {
                    return Err(format!(
                        "{at}: x_range [{lo}, {hi}] starts before the previous row ends ({}); rows must be ordered along x without overlap",
                        prev.x_range[1]
                    ));
                }
            }
        }
        Ok(())
    }

    /// Reads and validates `plot.json`.
    pub fn read(path: impl AsRef<Path>) -> Result<PlotInfo> {
        let path = path.as_ref();
        let plot: PlotInfo = read_json(path)?;
        plot.validate().map_err(|e| StoreError::invalid(path, e))?;
        Ok(plot)
    }

    /// Validates and writes `plot.json` atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.validate().map_err(|e| StoreError::invalid(path, format!("refusing to write: {e}")))?;
        write_json(path, self)
    }

    /// The row whose x-range contains `x`, else the nearest row; `None` only when there are no rows.
    pub fn row_of(&self, x: f64) -> Option<&RowInfo> {
        self.rows.iter().find(|r| x >= r.x_range[0] && x < r.x_range[1]).or_else(|| {
            self.rows.iter().min_by(|a, b| {
                let da = (x - 0.5 * (a.x_range[0] + a.x_range[1])).abs();
                let db = (x - 0.5 * (b.x_range[0] + b.x_range[1])).abs();
                da.total_cmp(&db)
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PlotInfo {
        PlotInfo {
            plot_id: "FPWW0340".into(),
            bounds: Bounds { min: [0.0, 0.0, -0.05], max: [1.5, 1.1, 1.2] },
            rows: (1..=3)
                .map(|i| RowInfo {
                    index: i,
                    genotype: format!("G{i}"),
                    x_range: [0.5 * (i - 1) as f64, 0.5 * i as f64 - 0.1],
                })
                .collect(),
        }
    }

    #[test]
    fn plot_json_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("plot.json");
        sample().write(&p).unwrap();
        assert_eq!(PlotInfo::read(&p).unwrap(), sample());
        let first = std::fs::read(&p).unwrap();
        sample().write(&p).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), first, "byte-deterministic");
    }

    #[test]
    fn row_of_finds_containing_or_nearest_row() {
        let p = sample();
        assert_eq!(p.row_of(0.6).map(|r| r.index), Some(2));
        assert_eq!(p.row_of(0.42).map(|r| r.index), Some(1), "gap between rows: nearest centre");
        assert_eq!(p.row_of(9.0).map(|r| r.index), Some(3));
    }

    #[test]
    fn invalid_plots_are_rejected_with_the_reason() {
        let mut no_rows = sample();
        no_rows.rows.clear();
        let mut reversed = sample();
        reversed.rows[1].x_range = [0.9, 0.5];
        let mut overlap = sample();
        overlap.rows[2].x_range[0] = 0.8;
        let mut order = sample();
        order.rows[2].index = 2;
        let mut bounds = sample();
        bounds.bounds.max[2] = -1.0;
        let cases = [
            (no_rows, "rows is empty"),
            (reversed, "rows[1] (index 2): x_range must be finite and increasing, found [0.9, 0.5]"),
            (overlap, "rows[2] (index 3): x_range [0.8, 1.4] starts before the previous row ends (0.9)"),
            (order, "rows[2] (index 2): row indices must increase"),
            (bounds, "bounds on axis z"),
        ];
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("plot.json");
        for (plot, fragment) in cases {
            std::fs::write(&p, serde_json::to_vec(&plot).unwrap()).unwrap();
            let msg = PlotInfo::read(&p).unwrap_err().to_string();
            assert!(msg.contains("plot.json") && msg.contains(fragment), "expected {fragment:?} in {msg:?}");
            assert!(plot.write(&p).is_err());
        }
        std::fs::write(&p, r#"{"plot_id":"a","bounds":{"min":[0,0,0],"max":[1,1,1]},"rows":[],"extra":1}"#)
            .unwrap();
        let msg = PlotInfo::read(&p).unwrap_err().to_string();
        assert!(msg.contains("plot.json: malformed JSON: unknown field `extra`"), "{msg}");
    }
}
