//! The season of a plot (`wheat3dgs.plot-season/1`): every night's per-row results put side
//! by side, what `wheatd season` prints, the season report draws and the daemon publishes
//! (retained) on `plot/<plot_id>/season` after each night (DESIGN.md §6, round 2).
//!
//! One type for every reader and writer ([`PlotSeason`]), built by [`PlotSeason::build`] from
//! the nights the daemon's state database holds ([`NightInput`]: one per run that asked for
//! the plot, with its summary or the reason it has none).
//!
//! What a night is: one scan run of the plot. The schedule runs once a night, so a season of
//! scheduled runs has one entry per night; a manual scan is a night of its own (its `trigger`
//! says so). Nights are numbered 1, 2, … in the order the runs started.
//!
//! Per row (= genotype) and trait, one [`SeasonPoint`] per night:
//! - `mean`, `sd`, `n_heads` from the night's summary; `se = sd / sqrt(n)` and the 95 %
//!   confidence interval of the mean (Student t with n - 1 degrees of freedom);
//! - `change`: the mean minus the previous measured night's mean, with its standard error;
//! - `rank`: the row's place among the rows measured that night (1 = largest mean);
//! - `expected`: the value nearest this night's that its neighbouring nights allow (see
//!   `jump`), and `flags`.
//!
//! Flags:
//! - `skipped` — the run has no result for the plot (not scanned, capture or processing
//!   failed); its points have no mean;
//! - `degraded` — the night was measured with cameras missing or frames the capture quality
//!   gate rejected (`quality.cameras_missing`, `quality.frames_rejected`, `quality.degraded`);
//! - `jump` — heads only grow, so a night's mean lies between those of the nearest earlier
//!   and later nights (the latest night: at or above the earlier one and below it plus twice
//!   the last night-to-night growth, as growth slows after emergence). A night outside that
//!   range by more than [`JUMP_Z`] combined standard errors *and* more than [`JUMP_REL`] of
//!   the range's bound (twice that for volume and the head count) is a jump: a likely capture
//!   or processing fault, not growth, however fast the heads grow. Only nights of the same
//!   heads are compared ([`SAME_POPULATION`]: heads emerge at a fraction of their final size,
//!   so many new heads lower a row's mean without any fault); the first night is not judged.
//!   Found worst first, one at a time, each jump left out of the judging of the others; a
//!   series needs [`JUMP_MIN_NIGHTS`] measured nights. A night whose head count jumps so (count
//!   se: its square root), or on which at least half the rows measured (two or more) jump, is
//!   flagged in [`SeasonNight::flags`]: one fault moves every row. Only means of at least
//!   [`JUMP_MIN_HEADS`] heads are judged or judge others.

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, StudentsT};
use time::OffsetDateTime;
use wheat3dgs_core::ids::check_id;
use wheat3dgs_phenotype::Trait;

use crate::summary::{PlotSummary, RowTraits, SummaryError, TraitStats};

/// The `schema` value of every season document this build writes.
pub const SEASON_SCHEMA: &str = "wheat3dgs.plot-season/1";

/// A night's mean is a `jump` when it is this many combined standard errors from the curve…
pub const JUMP_Z: f64 = 4.0;
/// … and at the same time this fraction of the expected value away from it (length, width);
/// twice that for volume, which moves about twice as much for the same fault (it scales as
/// length x width²), and for the head count.
pub const JUMP_REL: f64 = 0.15;
/// Measured nights a curve needs before any of them can be a jump.
pub const JUMP_MIN_NIGHTS: usize = 3;
/// Heads a row's night needs to be judged or to judge others: the mean of one or two heads
/// has no usable standard error.
pub const JUMP_MIN_HEADS: usize = 3;

/// What one run gave for the plot.
#[derive(Clone, Debug, PartialEq)]
pub enum NightResult {
    /// Processed: its summary.
    Measured(Box<PlotSummary>),
    /// No result, and why (one line).
    Skipped(String),
}

/// One run that asked for the plot, as the state database records it.
#[derive(Clone, Debug, PartialEq)]
pub struct NightInput {
    pub scan_id: String,
    /// When the run started.
    pub started_at: OffsetDateTime,
    /// `schedule`, `catch_up`, `manual`, …
    pub trigger: String,
    pub result: NightResult,
}

/// How a night went.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NightStatus {
    Measured,
    Degraded,
    Skipped,
}

/// A flag on a night or a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Flag {
    Skipped,
    Degraded,
    Jump,
}

/// One night of the season.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeasonNight {
    /// 1-based, in the order the runs started.
    pub night: u32,
    pub scan_id: String,
    pub trigger: String,
    #[serde(with = "time::serde::rfc3339")]
    pub started_at: OffsetDateTime,
    /// The first frame's time; `null` for a skipped night.
    #[serde(with = "time::serde::rfc3339::option")]
    pub captured_at: Option<OffsetDateTime>,
    pub status: NightStatus,
    /// Heads measured on the plot; `null` for a skipped night.
    pub n_heads: Option<usize>,
    /// Why the night is skipped or degraded.
    pub reasons: Vec<String>,
    /// `skipped`, `degraded`, and `jump` when the head count jumps or at least half the rows
    /// measured (two or more) jump that night.
    pub flags: Vec<Flag>,
}

/// One night of one row's trait.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeasonPoint {
    pub night: u32,
    #[serde(with = "time::serde::rfc3339::option")]
    pub captured_at: Option<OffsetDateTime>,
    pub n_heads: usize,
    #[serde(serialize_with = "sig6")]
    pub mean: Option<f64>,
    #[serde(serialize_with = "sig6")]
    pub sd: Option<f64>,
    /// Standard error of the mean, `sd / sqrt(n)`.
    #[serde(serialize_with = "sig6")]
    pub se: Option<f64>,
    /// 95 % confidence interval of the mean (Student t).
    #[serde(serialize_with = "sig6_pair")]
    pub ci95: Option<[f64; 2]>,
    /// Mean minus the previous measured night's mean.
    #[serde(serialize_with = "sig6")]
    pub change: Option<f64>,
    /// Standard error of `change`.
    #[serde(serialize_with = "sig6")]
    pub change_se: Option<f64>,
    /// Place among the rows measured that night, 1 = largest mean.
    pub rank: Option<u32>,
    /// The curve of the row's other nights at this night (see the module docs).
    #[serde(serialize_with = "sig6")]
    pub expected: Option<f64>,
    pub flags: Vec<Flag>,
}

/// The three traits of one row over the season.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowSeason {
    pub row: u32,
    pub genotype: String,
    pub length_cm: Vec<SeasonPoint>,
    pub width_cm: Vec<SeasonPoint>,
    pub volume_cm3: Vec<SeasonPoint>,
}

impl RowSeason {
    /// The points of trait `t`.
    pub fn points(&self, t: Trait) -> &[SeasonPoint] {
        match t {
            Trait::Length => &self.length_cm,
            Trait::Width => &self.width_cm,
            Trait::Volume => &self.volume_cm3,
        }
    }

    fn points_mut(&mut self, t: Trait) -> &mut Vec<SeasonPoint> {
        match t {
            Trait::Length => &mut self.length_cm,
            Trait::Width => &mut self.width_cm,
            Trait::Volume => &mut self.volume_cm3,
        }
    }
}

/// The `plot/<plot_id>/season` payload, schema `wheat3dgs.plot-season/1`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSeason {
    /// Always [`SEASON_SCHEMA`].
    pub schema: String,
    /// `<rig_id>:<scan_id>:<plot_id>:season`, the scan being the latest night's: one id per
    /// update, so a consumer de-duplicating on `msg_id` keeps each.
    pub msg_id: String,
    pub rig_id: String,
    pub plot_id: String,
    /// Earliest nights left out of this document to keep it within a size
    /// ([`PlotSeason::latest_within`]); 0 when it holds the whole season.
    #[serde(default)]
    pub omitted_nights: u32,
    pub nights: Vec<SeasonNight>,
    /// Rows in row order.
    pub rows: Vec<RowSeason>,
}

/// `x` to 6 significant digits: the document's numbers carry the measurement, not float noise,
/// and stay short enough for a season of nights in one MQTT message.
fn round6(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let scale = 10f64.powi(5 - x.abs().log10().floor() as i32);
    (x * scale).round() / scale
}

fn sig6<S: serde::Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    v.map(round6).serialize(s)
}

fn sig6_pair<S: serde::Serializer>(v: &Option<[f64; 2]>, s: S) -> Result<S::Ok, S::Error> {
    v.map(|[a, b]| [round6(a), round6(b)]).serialize(s)
}

fn stats_of(r: &RowTraits, t: Trait) -> &TraitStats {
    match t {
        Trait::Length => &r.length_cm,
        Trait::Width => &r.width_cm,
        Trait::Volume => &r.volume_cm3,
    }
}

/// 95 % two-sided Student t quantile for `df` degrees of freedom.
fn t975(df: usize) -> Option<f64> {
    let t = StudentsT::new(0.0, 1.0, df as f64).ok()?;
    Some(t.inverse_cdf(0.975))
}

/// Why a measured night counts as degraded (empty: it does not).
fn degraded_reasons(s: &PlotSummary) -> Vec<String> {
    let q = &s.quality;
    let mut out = Vec::new();
    if !q.cameras_missing.is_empty() {
        out.push(format!("cameras {:?} delivered no frames", q.cameras_missing));
    }
    for f in &q.frames_rejected {
        out.push(format!("{} left out by the quality gate: {}", f.view, f.reasons.join("; ")));
    }
    if q.degraded && out.is_empty() {
        out.push("the capture was degraded".into());
    }
    out
}

/// Heads a night must share with a neighbouring night, as a fraction of its count, for the two
/// to be compared: heads emerge at a fraction of their final size, so a row joined by many new
/// heads has a lower mean without any fault.
pub const SAME_POPULATION: f64 = 0.2;

/// One measured night of a series: night number, value, its standard error and the heads it
/// is the mean of (`NaN`: a count, compared whatever its size).
#[derive(Clone, Copy, Debug)]
struct Obs {
    x: f64,
    y: f64,
    se: f64,
    n: f64,
}

fn same_population(a: &Obs, b: &Obs) -> bool {
    a.n.is_nan() || b.n.is_nan() || (a.n - b.n).abs() <= SAME_POPULATION * a.n.max(b.n).max(1.0)
}

/// What the neighbours of `i` among `kept` allow for it: `(lo, se_lo, hi, se_hi)`, or `None`
/// when it cannot be judged (no earlier night of the same heads).
///
/// Heads only grow: a night lies between the nearest earlier and later nights of the same
/// heads (in either order, for noise), or — the latest night — at or above the earlier one and
/// below it plus twice the last night-to-night growth (growth slows after emergence).
fn allowed(values: &[Obs], kept: &[usize], i: usize) -> Option<(f64, f64, f64, f64)> {
    let v = values[i];
    let before: Vec<&Obs> = kept.iter().filter(|&&j| values[j].x < v.x).map(|&j| &values[j]).collect();
    let prev = before.last()?;
    if !same_population(&v, prev) {
        return None;
    }
    let next = kept.iter().map(|&j| &values[j]).find(|o| o.x > v.x).filter(|o| same_population(&v, o));
    match next {
        Some(nx) => {
            let prev: &Obs = prev;
            let (lo, hi) = if prev.y <= nx.y { (prev, nx) } else { (nx, prev) };
            Some((lo.y, lo.se, hi.y, hi.se))
        }
        None => {
            let hi = match before.len().checked_sub(2).map(|k| before[k]) {
                Some(p2) if same_population(prev, p2) => prev.y + 2.0 * (prev.y - p2.y).max(0.0),
                _ => f64::INFINITY,
            };
            Some((prev.y, prev.se, hi, prev.se))
        }
    }
}

/// Marks jumps among `values` (see the module docs) and returns per index the nearest value its
/// neighbours allow (`None` where it cannot be judged) and whether it is a jump. Worst first,
/// one at a time, each jump left out of the judging of the others; the first night is never
/// judged and at least [`JUMP_MIN_NIGHTS`] unflagged nights are needed.
fn find_jumps(values: &[Obs], rel: f64) -> Vec<(Option<f64>, bool)> {
    let usable: Vec<bool> = values.iter().map(|o| o.y > 0.0 && o.y.is_finite()).collect();
    let mut jump = vec![false; values.len()];
    let kept =
        |jump: &[bool]| -> Vec<usize> { (0..values.len()).filter(|&i| !jump[i] && usable[i]).collect() };
    // Deviation (log ratio to the nearest allowed value) and its z score.
    let judge = |k: &[usize], i: usize| -> Option<(f64, f64, f64)> {
        let (lo, se_lo, hi, se_hi) = allowed(values, k, i)?;
        let v = values[i];
        let (bound, se_b) = if v.y < lo {
            (lo, se_lo)
        } else if v.y > hi {
            (hi, se_hi)
        } else {
            return Some((v.y, 0.0, 0.0));
        };
        let dev = (v.y / bound).ln().abs();
        let s = ((v.se / v.y).powi(2) + (se_b / bound).powi(2)).sqrt();
        Some((bound, dev, if s > 0.0 { dev / s } else { f64::INFINITY }))
    };
    loop {
        let k = kept(&jump);
        if k.len() < JUMP_MIN_NIGHTS {
            break;
        }
        let worst = k
            .iter()
            .skip(1)
            .filter_map(|&i| {
                let others: Vec<usize> = k.iter().copied().filter(|&j| j != i).collect();
                judge(&others, i).map(|(_, dev, z)| (i, dev, z))
            })
            .filter(|&(_, dev, z)| z > JUMP_Z && dev > rel.ln_1p())
            .max_by(|a, b| a.2.total_cmp(&b.2));
        match worst {
            Some((i, _, _)) => jump[i] = true,
            None => break,
        }
    }
    let k = kept(&jump);
    (0..values.len())
        .map(|i| {
            if !usable[i] || k.len() + usize::from(jump[i]) < JUMP_MIN_NIGHTS || Some(&i) == k.first() {
                return (None, jump[i]);
            }
            let others: Vec<usize> = k.iter().copied().filter(|&j| j != i).collect();
            (judge(&others, i).map(|(b, _, _)| b), jump[i])
        })
        .collect()
}

impl PlotSeason {
    /// The season of `plot_id` from its nights (any order; sorted by start time here).
    ///
    /// Errors when an id is not usable in a topic or `msg_id`.
    pub fn build(rig_id: &str, plot_id: &str, nights: &[NightInput]) -> Result<PlotSeason, SummaryError> {
        check_id("rig id", rig_id)?;
        check_id("plot id", plot_id)?;
        let mut order: Vec<&NightInput> = nights.iter().collect();
        order.sort_by(|a, b| a.started_at.cmp(&b.started_at).then_with(|| a.scan_id.cmp(&b.scan_id)));

        let mut season_nights = Vec::new();
        for (k, n) in order.iter().enumerate() {
            let night = k as u32 + 1;
            let (captured_at, status, n_heads, reasons, flags) = match &n.result {
                NightResult::Measured(s) => {
                    let reasons = degraded_reasons(s);
                    if reasons.is_empty() {
                        (Some(s.captured_at), NightStatus::Measured, Some(s.n_heads), reasons, vec![])
                    } else {
                        (
                            Some(s.captured_at),
                            NightStatus::Degraded,
                            Some(s.n_heads),
                            reasons,
                            vec![Flag::Degraded],
                        )
                    }
                }
                NightResult::Skipped(why) => {
                    (None, NightStatus::Skipped, None, vec![why.clone()], vec![Flag::Skipped])
                }
            };
            season_nights.push(SeasonNight {
                night,
                scan_id: n.scan_id.clone(),
                trigger: n.trigger.clone(),
                started_at: n.started_at,
                captured_at,
                status,
                n_heads,
                reasons,
                flags,
            });
        }

        // Head-count jumps (Poisson standard error).
        let counts: Vec<(usize, (f64, f64, f64))> = season_nights
            .iter()
            .enumerate()
            .filter_map(|(i, n)| {
                n.n_heads.map(|c| (i, (n.night as f64, c as f64, (c as f64).max(1.0).sqrt())))
            })
            .collect();
        let values: Vec<Obs> = counts.iter().map(|&(_, (x, y, se))| Obs { x, y, se, n: f64::NAN }).collect();
        for ((i, _), (_, jump)) in counts.iter().zip(find_jumps(&values, 2.0 * JUMP_REL)) {
            if jump {
                season_nights[*i].flags.push(Flag::Jump);
            }
        }

        // Rows: every row any night measured, named by the latest night that has it.
        let mut rows: Vec<RowSeason> = Vec::new();
        for n in &order {
            if let NightResult::Measured(s) = &n.result {
                for r in &s.rows {
                    match rows.iter_mut().find(|x| x.row == r.row) {
                        Some(x) => x.genotype = r.genotype.clone(),
                        None => rows.push(RowSeason {
                            row: r.row,
                            genotype: r.genotype.clone(),
                            length_cm: vec![],
                            width_cm: vec![],
                            volume_cm3: vec![],
                        }),
                    }
                }
            }
        }
        rows.sort_by_key(|r| r.row);

        for t in Trait::ALL {
            for row in rows.iter_mut() {
                let mut points = Vec::new();
                for (night, n) in season_nights.iter().zip(&order) {
                    let (stats, n_heads) = match &n.result {
                        NightResult::Measured(s) => match s.rows.iter().find(|r| r.row == row.row) {
                            Some(r) => (*stats_of(r, t), r.n_heads),
                            None => (TraitStats::default(), 0),
                        },
                        NightResult::Skipped(_) => (TraitStats::default(), 0),
                    };
                    let se = match (stats.sd, n_heads) {
                        (Some(sd), n) if n >= 2 => Some(sd / (n as f64).sqrt()),
                        _ => None,
                    };
                    let ci95 = match (stats.mean, se) {
                        (Some(m), Some(se)) => t975(n_heads - 1).map(|q| [m - q * se, m + q * se]),
                        _ => None,
                    };
                    let flags: Vec<Flag> = night.flags.iter().copied().filter(|f| *f != Flag::Jump).collect();
                    points.push(SeasonPoint {
                        night: night.night,
                        captured_at: night.captured_at,
                        n_heads,
                        mean: stats.mean,
                        sd: stats.sd,
                        se,
                        ci95,
                        change: None,
                        change_se: None,
                        rank: None,
                        expected: None,
                        flags,
                    });
                }
                // Night-to-night change against the previous measured night.
                let mut prev: Option<(f64, Option<f64>)> = None;
                for p in points.iter_mut() {
                    if let Some(m) = p.mean {
                        if let Some((pm, pse)) = prev {
                            p.change = Some(m - pm);
                            p.change_se = match (p.se, pse) {
                                (Some(a), Some(b)) => Some((a * a + b * b).sqrt()),
                                _ => None,
                            };
                        }
                        prev = Some((m, p.se));
                    }
                }
                // Jumps against the row's curve, among the means of enough heads.
                let idx: Vec<usize> = (0..points.len())
                    .filter(|&i| {
                        points[i].mean.is_some()
                            && points[i].se.is_some()
                            && points[i].n_heads >= JUMP_MIN_HEADS
                    })
                    .collect();
                let values: Vec<Obs> = idx
                    .iter()
                    .map(|&i| Obs {
                        x: points[i].night as f64,
                        y: points[i].mean.unwrap_or(0.0),
                        se: points[i].se.unwrap_or(0.0),
                        n: points[i].n_heads as f64,
                    })
                    .collect();
                let rel = if t == Trait::Volume { 2.0 * JUMP_REL } else { JUMP_REL };
                for (&i, (expected, jump)) in idx.iter().zip(find_jumps(&values, rel)) {
                    points[i].expected = expected;
                    if jump {
                        points[i].flags.push(Flag::Jump);
                    }
                }
                *row.points_mut(t) = points;
            }
            // Ranks per night among the rows measured that night.
            for k in 0..season_nights.len() {
                let mut measured: Vec<(usize, f64)> = rows
                    .iter()
                    .enumerate()
                    .filter_map(|(r, row)| row.points(t)[k].mean.map(|m| (r, m)))
                    .collect();
                measured.sort_by(|a, b| b.1.total_cmp(&a.1));
                for (rank, (r, _)) in measured.into_iter().enumerate() {
                    rows[r].points_mut(t)[k].rank = Some(rank as u32 + 1);
                }
            }
        }

        // A night on which at least half the rows measured (and two or more) jump is itself a
        // jump: one fault of the capture or processing moves every row.
        for (k, night) in season_nights.iter_mut().enumerate() {
            let measured = rows.iter().filter(|r| r.length_cm[k].mean.is_some()).count();
            let jumping = rows
                .iter()
                .filter(|r| Trait::ALL.iter().any(|&t| r.points(t)[k].flags.contains(&Flag::Jump)))
                .count();
            if jumping >= 2 && 2 * jumping >= measured && !night.flags.contains(&Flag::Jump) {
                night.flags.push(Flag::Jump);
            }
        }

        let last = season_nights.last().map_or("none", |n| n.scan_id.as_str());
        Ok(PlotSeason {
            schema: SEASON_SCHEMA.to_string(),
            msg_id: format!("{rig_id}:{last}:{plot_id}:season"),
            rig_id: rig_id.to_string(),
            plot_id: plot_id.to_string(),
            omitted_nights: 0,
            nights: season_nights,
            rows,
        })
    }

    /// The MQTT payload: compact JSON.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("season serializes")
    }

    /// This season, or its latest nights whose JSON fits in `max_bytes` (the earliest left out
    /// and counted in `omitted_nights`); the latest night is always kept.
    pub fn latest_within(&self, max_bytes: usize) -> PlotSeason {
        let mut s = self.clone();
        while s.nights.len() > 1 && s.to_json().len() > max_bytes {
            // Drop about a tenth at a time: a long season fits in a few rounds.
            let k = (s.nights.len() / 10).max(1).min(s.nights.len() - 1);
            s.nights.drain(..k);
            for r in s.rows.iter_mut() {
                for t in Trait::ALL {
                    let p = r.points_mut(t);
                    p.drain(..k.min(p.len()));
                }
            }
            s.omitted_nights += k as u32;
        }
        s
    }

    /// Parses a payload and checks its schema id.
    pub fn from_json(bytes: &[u8]) -> Result<PlotSeason, SummaryError> {
        let bad = |reason: String| SummaryError::BadPayload { what: "plot season", reason };
        let s: PlotSeason = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
        if s.schema != SEASON_SCHEMA {
            return Err(bad(format!("schema must be {SEASON_SCHEMA:?}, found {:?}", s.schema)));
        }
        Ok(s)
    }

    /// One CSV line per row, trait and night (header first): `night, scan_id, captured_at,
    /// status, row, genotype, trait, n_heads, mean, sd, ci95_low, ci95_high, change, rank,
    /// flags` (flags joined by `;`).
    pub fn to_csv(&self) -> String {
        let mut w = csv::Writer::from_writer(Vec::new());
        let _ = w.write_record([
            "night",
            "scan_id",
            "captured_at",
            "status",
            "row",
            "genotype",
            "trait",
            "n_heads",
            "mean",
            "sd",
            "ci95_low",
            "ci95_high",
            "change",
            "rank",
            "flags",
        ]);
        let f = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x}"));
        let time = |t: Option<OffsetDateTime>| {
            t.and_then(|t| t.format(&time::format_description::well_known::Rfc3339).ok()).unwrap_or_default()
        };
        for t in Trait::ALL {
            for row in &self.rows {
                for (p, n) in row.points(t).iter().zip(&self.nights) {
                    let status = match n.status {
                        NightStatus::Measured => "measured",
                        NightStatus::Degraded => "degraded",
                        NightStatus::Skipped => "skipped",
                    };
                    let flags: Vec<&str> = p
                        .flags
                        .iter()
                        .map(|f| match f {
                            Flag::Skipped => "skipped",
                            Flag::Degraded => "degraded",
                            Flag::Jump => "jump",
                        })
                        .collect();
                    let _ = w.write_record([
                        p.night.to_string(),
                        n.scan_id.clone(),
                        time(p.captured_at),
                        status.to_string(),
                        row.row.to_string(),
                        row.genotype.clone(),
                        t.column().to_string(),
                        p.n_heads.to_string(),
                        f(p.mean),
                        f(p.sd),
                        f(p.ci95.map(|c| c[0])),
                        f(p.ci95.map(|c| c[1])),
                        f(p.change),
                        p.rank.map_or(String::new(), |r| r.to_string()),
                        flags.join(";"),
                    ]);
                }
            }
        }
        String::from_utf8(w.into_inner().unwrap_or_default()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::summary::{AnovaTraits, Quality, SUMMARY_SCHEMA};

    fn at(h: i64) -> OffsetDateTime {
        OffsetDateTime::UNIX_EPOCH + time::Duration::hours(h)
    }

    fn stats(mean: f64, sd: f64) -> TraitStats {
        TraitStats { mean: Some(mean), sd: Some(sd), median: Some(mean) }
    }

    /// A summary whose rows have `n` heads of the given mean length (width and volume
    /// proportional) and sd 10 % of the mean.
    fn summary(scan: &str, h: i64, lengths: &[f64], n: usize, missing: Vec<u32>) -> PlotSummary {
        let rows: Vec<RowTraits> = lengths
            .iter()
            .enumerate()
            .map(|(i, &l)| RowTraits {
                row: i as u32 + 1,
                genotype: format!("G{}", i + 1),
                n_heads: n,
                length_cm: stats(l, 0.1 * l),
                width_cm: stats(0.15 * l, 0.015 * l),
                volume_cm3: stats(0.1 * l * l, 0.01 * l * l),
            })
            .collect();
        PlotSummary {
            schema: SUMMARY_SCHEMA.into(),
            msg_id: format!("rig:{scan}:p1"),
            scan_id: scan.into(),
            plot_id: "p1".into(),
            captured_at: at(h) + time::Duration::minutes(5),
            n_views: 36,
            n_heads: n * lengths.len(),
            rows,
            anova: AnovaTraits::default(),
            quality: Quality { cameras_missing: missing, ..Quality::default() },
            warnings: vec![],
            result_version: None,
            gpu_fallback: None,
        }
    }

    fn measured(k: i64, lengths: &[f64], n: usize) -> NightInput {
        let scan = format!("s{k:02}");
        NightInput {
            scan_id: scan.clone(),
            started_at: at(24 * k),
            trigger: "schedule".into(),
            result: NightResult::Measured(Box::new(summary(&scan, 24 * k, lengths, n, vec![]))),
        }
    }

    /// Logistic growth towards `plateau`, half way on night 4.
    fn grown(plateau: f64, k: i64) -> f64 {
        plateau / (1.0 + (-(k as f64 - 4.0) / 1.2).exp())
    }

    #[test]
    fn fast_smooth_growth_is_not_a_jump_and_a_bad_night_is() {
        // 10 nights of two genotypes growing fast through heading; night 7 of row 2 reads 35 %
        // low (a fogged lens), which is flagged and nothing else is.
        let mut nights: Vec<NightInput> =
            (1..=10).map(|k| measured(k, &[grown(9.0, k), grown(7.0, k - 1)], 30)).collect();
        if let NightResult::Measured(s) = &mut nights[6].result {
            s.rows[1].length_cm.mean = s.rows[1].length_cm.mean.map(|m| 0.65 * m);
        }
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        let jumps: Vec<(u32, u32)> = season
            .rows
            .iter()
            .flat_map(|r| {
                r.length_cm.iter().filter(|p| p.flags.contains(&Flag::Jump)).map(|p| (r.row, p.night))
            })
            .collect();
        assert_eq!(jumps, vec![(2, 7)]);
        let p = &season.rows[1].length_cm[6];
        let e = p.expected.unwrap();
        // The nearest value its neighbours allow: the night before (growth never shrinks).
        assert!((e - grown(7.0, 5)).abs() < 1e-12, "expected {e}");
        for r in &season.rows {
            for t in [Trait::Width, Trait::Volume] {
                assert!(
                    r.points(t).iter().all(|p| !p.flags.contains(&Flag::Jump)),
                    "{t:?} {:?}",
                    r.points(t).iter().map(|p| (p.night, p.mean, p.expected)).collect::<Vec<_>>()
                );
            }
        }
    }

    #[test]
    fn statistics_change_rank_and_interval_are_those_of_the_nights() {
        let nights = vec![measured(1, &[5.0, 6.0], 25), measured(2, &[6.0, 5.5], 25)];
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        assert_eq!(season.schema, SEASON_SCHEMA);
        assert_eq!(season.msg_id, "rig:s02:p1:season");
        let r1 = &season.rows[0].length_cm;
        assert_eq!(r1[0].rank, Some(2));
        assert_eq!(r1[1].rank, Some(1));
        assert_eq!(r1[1].change, Some(1.0));
        // se = 0.6 / 5; t(24, 0.975) = 2.0639.
        let se = 0.6 / 5.0;
        assert!((r1[1].se.unwrap() - se).abs() < 1e-12);
        let [lo, hi] = r1[1].ci95.unwrap();
        assert!((hi - 6.0 - 2.0639 * se).abs() < 1e-3 && (6.0 - lo - 2.0639 * se).abs() < 1e-3, "{lo} {hi}");
        let cse = r1[1].change_se.unwrap();
        assert!((cse - ((0.5f64 / 5.0).powi(2) + se * se).sqrt()).abs() < 1e-12);
        // Two nights: too few for a curve.
        assert!(r1.iter().all(|p| p.expected.is_none() && p.flags.is_empty()));
    }

    #[test]
    fn skipped_and_degraded_nights_are_flagged_with_their_reasons() {
        let mut nights = vec![measured(1, &[5.0], 20), measured(3, &[6.0], 20)];
        nights.push(NightInput {
            scan_id: "s02".into(),
            started_at: at(48),
            trigger: "schedule".into(),
            result: NightResult::Skipped("capture failed: rig stuck".into()),
        });
        if let NightResult::Measured(s) = &mut nights[1].result {
            s.quality.cameras_missing = vec![7];
        }
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        let status: Vec<NightStatus> = season.nights.iter().map(|n| n.status).collect();
        assert_eq!(status, vec![NightStatus::Measured, NightStatus::Skipped, NightStatus::Degraded]);
        assert_eq!(season.nights[1].reasons, vec!["capture failed: rig stuck".to_string()]);
        assert!(season.nights[2].reasons[0].contains("[7]"));
        let p = &season.rows[0].length_cm;
        assert_eq!(p[1].mean, None);
        assert_eq!(p[1].flags, vec![Flag::Skipped]);
        assert_eq!(p[2].flags, vec![Flag::Degraded]);
        // The change skips the night without a mean.
        assert_eq!(p[2].change, Some(1.0));
    }

    #[test]
    fn a_long_season_fits_one_message_by_leaving_out_its_earliest_nights() {
        let nights: Vec<NightInput> =
            (1..=120).map(|k| measured(k, &[8.0, 7.0, 6.0, 9.0, 8.5, 7.5], 20)).collect();
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        let full = season.to_json().len();
        let cut = season.latest_within(full / 2);
        assert!(cut.to_json().len() <= full / 2);
        assert!(cut.omitted_nights > 0 && cut.nights.len() + cut.omitted_nights as usize == 120);
        assert_eq!(cut.nights.last().unwrap().night, 120);
        assert_eq!(cut.nights[0].night, cut.omitted_nights + 1);
        assert!(cut
            .rows
            .iter()
            .all(|r| r.length_cm.len() == cut.nights.len() && r.length_cm[0].night == cut.nights[0].night));
        assert_eq!(season.latest_within(full), season);
        // Six digits: 1/3 is written 0.333333.
        assert_eq!(round6(1.0 / 3.0), 0.333333);
        assert_eq!(round6(123456.7), 123457.0);
    }

    #[test]
    fn a_frame_the_quality_gate_rejected_makes_the_night_degraded() {
        let mut nights = vec![measured(1, &[5.0], 20), measured(2, &[5.5], 20)];
        if let NightResult::Measured(s) = &mut nights[1].result {
            s.quality.degraded = true;
            s.quality.frames_rejected = vec![crate::summary::RejectedFrame {
                view: "p2_c04".into(),
                camera: 4,
                position: 2,
                attempts: 3,
                reasons: vec!["blur: focus 0.2 of its reference".into()],
            }];
        }
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        assert_eq!(season.nights[1].status, NightStatus::Degraded);
        assert_eq!(
            season.nights[1].reasons,
            vec!["p2_c04 left out by the quality gate: blur: focus 0.2 of its reference"]
        );
        assert_eq!(season.rows[0].length_cm[1].flags, vec![Flag::Degraded]);
    }

    #[test]
    fn a_head_count_collapse_flags_the_night() {
        let mut nights: Vec<NightInput> = (1..=6).map(|k| measured(k, &[8.0, 7.0], 40)).collect();
        if let NightResult::Measured(s) = &mut nights[3].result {
            s.n_heads = 20;
        }
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        let flagged: Vec<u32> =
            season.nights.iter().filter(|n| n.flags.contains(&Flag::Jump)).map(|n| n.night).collect();
        assert_eq!(flagged, vec![4]);
    }

    #[test]
    fn json_round_trips_and_a_wrong_schema_is_named() {
        let nights: Vec<NightInput> = (1..=4).map(|k| measured(k, &[8.0, 7.0], 12)).collect();
        let season = PlotSeason::build("rig", "p1", &nights).unwrap();
        let back = PlotSeason::from_json(&season.to_json()).unwrap();
        // The document carries 6 significant digits.
        assert_eq!((&back.msg_id, &back.nights), (&season.msg_id, &season.nights));
        for (a, b) in back.rows.iter().zip(&season.rows) {
            for t in Trait::ALL {
                for (p, q) in a.points(t).iter().zip(b.points(t)) {
                    assert!((p.se.unwrap() - q.se.unwrap()).abs() < 1e-5 * q.se.unwrap() && p.rank == q.rank);
                }
            }
        }
        let mut v: serde_json::Value = serde_json::from_slice(&season.to_json()).unwrap();
        v["schema"] = "other/1".into();
        let err = PlotSeason::from_json(v.to_string().as_bytes()).unwrap_err().to_string();
        assert!(err.contains("plot season") && err.contains("other/1"), "{err}");
        let csv = season.to_csv();
        // header + 3 traits x 2 rows x 4 nights
        assert_eq!(csv.lines().count(), 1 + 3 * 2 * 4);
        assert!(csv.lines().nth(1).unwrap().starts_with("1,s01,"), "{csv}");
        assert!(PlotSeason::build("rig", "bad/id", &nights).is_err());
    }
}
