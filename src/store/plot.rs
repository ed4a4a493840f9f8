//! `plot.json`: the plot's id, bounds and seeding rows (index, genotype, x-range).

use serde::{Deserialize, Serialize};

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
    /// The row whose x-range contains `x`, else the nearest row; `None` only when there are no rows.
    pub fn row_of(&self, x: f64) -> Option<&RowInfo> {
        self.rows
            .iter()
            .find(|r| x >= r.x_range[0] && x < r.x_range[1])
            .or_else(|| {
                self.rows.iter().min_by(|a, b| {
                    let da = (x - 0.5 * (a.x_range[0] + a.x_range[1])).abs();
                    let db = (x - 0.5 * (b.x_range[0] + b.x_range[1])).abs();
                    da.total_cmp(&db)
                })
            })
    }
}
