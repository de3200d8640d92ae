//! Every figure of the experiments drawn from the CSV files beside it:
//! `metafly experiment replot` ([`replot`]) and the experiments themselves,
//! which write their CSV files and then call the same function, so a PNG
//! is a function of the CSV in the repository and nothing else (no
//! training, no state of the run that wrote it).
//!
//! | figure | drawn from |
//! | --- | --- |
//! | `fig9_good_pca.png`, `fig10_poor_pca.png` | `fig9_pca.csv` (the states drawn, about 400 per policy), `fig9_pca_variance.csv` (explained variance; optional) |
//! | `figN_steps.png`, `fig11_episodes.png` | `figN_steps.csv` / `fig11_episodes.csv` (mean and 95 % CI over seeds), `figN_runs.csv` (each seed's measured points, the seed count) |
//! | `fig4.png` | `fig4.csv` (every seed's evaluation after every epoch) |
//! | `adapt.png` | `adapt.csv` |
//! | `generalise_return.png`, `generalise_failures.png` | `generalise.csv` |

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::csvio::{self, CsvError};
use super::plot::{line_plot, quiver_plot, with_seeds, Chart, PlotError, Series, FEW_SEEDS};
use super::stats::mean_ci;
use crate::cartpole::env::MAX_RETURN;
use crate::learn::run::CurvePoint;

/// Why a figure could not be redrawn; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ReplotError {
    /// A CSV file is missing or malformed.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// A CSV file is well-formed but lacks what the figure needs.
    #[error("{path}: {message}")]
    Data {
        /// The file.
        path: String,
        /// What is missing.
        message: String,
    },
    /// The figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

fn data_err(path: &Path, message: impl Into<String>) -> ReplotError {
    ReplotError::Data {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// The x axis of a learning-curve figure.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CurveX {
    /// Env steps (`figN_steps.png`).
    Steps,
    /// Training episodes started (`figN_episodes.png`).
    Episodes,
}

/// The learning-curve figures: (experiment, x axis, title).
pub const CURVES: [(&str, CurveX, &str); 5] = [
    (
        "fig11",
        CurveX::Steps,
        "Fig. 11: learning curves against env steps",
    ),
    (
        "fig11",
        CurveX::Episodes,
        "Fig. 11: learning curves against training episodes",
    ),
    (
        "fig12",
        CurveX::Steps,
        "Fig. 12: Reptile+GAIL with N tasks per meta-iteration",
    ),
    (
        "fig13",
        CurveX::Steps,
        "Fig. 13: number of expert trajectories",
    ),
    (
        "fig14",
        CurveX::Steps,
        "Fig. 14: low-quality (noisy) expert trajectories",
    ),
];

/// What [`replot`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Replotted {
    /// The figures drawn.
    pub drawn: Vec<PathBuf>,
    /// Figures left out because their first CSV file is absent (an output
    /// directory of some experiments only), with that file.
    pub skipped: Vec<(String, PathBuf)>,
}

/// Redraws every figure of `dir` whose CSV files are there. A figure whose
/// first CSV file is absent is skipped (and listed); one whose other files
/// are missing or malformed is an error naming the file. No figure at all
/// is an error too.
pub fn replot(dir: &Path) -> Result<Replotted, ReplotError> {
    let mut out = Replotted::default();
    let first = |png: &str, csv: PathBuf, out: &mut Replotted| {
        let present = csv.exists();
        if !present {
            out.skipped.push((png.to_string(), csv));
        }
        present
    };
    if first(
        "fig9_good_pca.png, fig10_poor_pca.png",
        dir.join(PCA_CSV),
        &mut out,
    ) {
        out.drawn.extend(pca(dir)?);
    }
    for (name, x, title) in CURVES {
        let png = curve_png(name, x);
        if first(&png, dir.join(curve_csv(name, x)), &mut out) {
            out.drawn.push(learning_curve(dir, name, x, title)?);
        }
    }
    if first("fig4.png", dir.join(super::fig4::CSV), &mut out) {
        out.drawn.push(fig4(dir)?);
    }
    if first("adapt.png", dir.join("adapt.csv"), &mut out) {
        out.drawn.push(adapt(dir)?);
    }
    if first(
        "generalise_return.png, generalise_failures.png",
        dir.join("generalise.csv"),
        &mut out,
    ) {
        out.drawn.extend(generalise(dir)?);
    }
    if out.drawn.is_empty() {
        return Err(data_err(dir, "no figure's CSV file is here"));
    }
    Ok(out)
}

fn suffix(x: CurveX) -> &'static str {
    match x {
        CurveX::Steps => "steps",
        CurveX::Episodes => "episodes",
    }
}

/// The bands file of a learning-curve figure (`fig11_steps.csv`).
pub fn curve_csv(name: &str, x: CurveX) -> String {
    format!("{name}_{}.csv", suffix(x))
}

/// The PNG of a learning-curve figure (`fig11_steps.png`).
pub fn curve_png(name: &str, x: CurveX) -> String {
    format!("{name}_{}.png", suffix(x))
}

/// The header of `figN_runs.csv`.
pub fn runs_header() -> Vec<&'static str> {
    ["label", "seed"]
        .into_iter()
        .chain(CurvePoint::CSV_HEADER.split(','))
        .collect()
}

/// A line of a file of one label and four numbers (`figN_steps.csv`:
/// x, mean, lo, hi; `fig9_pca.csv`: pc1, pc2, a_rear, a_front).
type LabelledRow = (String, f64, f64, f64, f64);

/// One line of `figN_runs.csv` (by column position; only the columns a
/// figure uses are named).
#[derive(Debug, Deserialize)]
struct RunRow {
    label: String,
    seed: u64,
    _iteration: u64,
    env_steps: u64,
    episodes: u64,
    _train_return: f64,
    _train_failure: f64,
    eval_return: f64,
    _eval_failure: f64,
    _d_policy: f64,
    _d_expert: f64,
    _gail_reward: f64,
}

/// First-appearance order of `keys`, without repeats.
fn ordered<'a>(keys: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut v: Vec<&str> = Vec::new();
    for k in keys {
        if !v.contains(&k) {
            v.push(k);
        }
    }
    v
}

/// The notes under a title: what a line, band or marker is.
fn curve_note(few: bool, many: bool) -> String {
    match (few, many) {
        (true, false) => format!(
            "thick: mean over seeds, thin: each seed (no interval with {FEW_SEEDS} seeds or fewer)"
        ),
        (false, _) => "line: mean over seeds, band: 95 % confidence interval (Student t)".into(),
        (true, true) => format!(
            "line: mean, band: 95 % CI over seeds; thin: each seed where there are {FEW_SEEDS} or fewer"
        ),
    }
}

/// A learning-curve figure (Fig. 11–14) from `{name}_{x}.csv` (the mean
/// and interval on a common grid) and `{name}_runs.csv` (each seed's
/// measured points, and the seed count in each legend entry).
pub fn learning_curve(
    dir: &Path,
    name: &str,
    x: CurveX,
    title: &str,
) -> Result<PathBuf, ReplotError> {
    let (xcol, x_label) = match x {
        CurveX::Steps => ("env_steps", "env steps"),
        CurveX::Episodes => ("episodes", "training episodes started"),
    };
    let bands_path = dir.join(curve_csv(name, x));
    let (_, bands): (_, Vec<LabelledRow>) = csvio::read(
        &bands_path,
        Some(&["label", xcol, "mean_eval_return", "ci95_lo", "ci95_hi"]),
    )?;
    let runs_path = dir.join(format!("{name}_runs.csv"));
    let (_, runs): (_, Vec<RunRow>) = csvio::read(&runs_path, Some(&runs_header()))?;
    let mut series = Vec::new();
    let (mut few, mut many) = (false, false);
    for label in ordered(bands.iter().map(|b| b.0.as_str())) {
        let mine: Vec<&RunRow> = runs.iter().filter(|r| r.label == label).collect();
        let seeds = ordered_seeds(mine.iter().map(|r| r.seed));
        if seeds.is_empty() {
            return Err(data_err(&runs_path, format!("no runs of {label:?}")));
        }
        let band = bands.iter().filter(|b| b.0 == label);
        let s = if seeds.len() <= FEW_SEEDS {
            few = true;
            Series {
                name: with_seeds(label, seeds.len()),
                points: band.map(|b| (b.1, b.2, b.2, b.2)).collect(),
                seeds: seeds
                    .iter()
                    .map(|&s| {
                        mine.iter()
                            .filter(|r| r.seed == s && r.eval_return.is_finite())
                            .map(|r| {
                                let xv = match x {
                                    CurveX::Steps => r.env_steps,
                                    CurveX::Episodes => r.episodes,
                                };
                                (xv as f64, r.eval_return)
                            })
                            .collect()
                    })
                    .collect(),
            }
        } else {
            many = true;
            Series {
                name: with_seeds(label, seeds.len()),
                points: band.map(|b| (b.1, b.2, b.3, b.4)).collect(),
                seeds: Vec::new(),
            }
        };
        series.push(s);
    }
    let png = dir.join(curve_png(name, x));
    let chart = Chart {
        title: title.into(),
        note: curve_note(few, many),
        x_label: x_label.into(),
        y_label: "deterministic return (default scenario)".into(),
        measured_x: false,
    };
    line_plot(&png, &chart, &series)?;
    Ok(png)
}

/// One line of `fig4.csv` (by column position; the leading columns).
#[derive(Deserialize)]
struct Fig4Row {
    learner: String,
    seed: u64,
    epoch: u64,
    _env_steps: u64,
    _train_return: f64,
    eval_return: f64,
    _eval_min: f64,
    eval_episodes: u64,
    _expert_return: f64,
    demo_pairs: u64,
    epoch_steps: u64,
    _config_hash: String,
    _code_revision: String,
}

/// `fig4.png` from `fig4.csv`: per learner, the mean greedy return over
/// seeds after each epoch with its 95 % interval (Student's t) as a band,
/// or each seed's curve where the seeds are few.
pub fn fig4(dir: &Path) -> Result<PathBuf, ReplotError> {
    let path = dir.join(super::fig4::CSV);
    let (_, rows): (_, Vec<Fig4Row>) = csvio::read(&path, Some(&super::fig4::HEADER))?;
    let Some(first) = rows.first() else {
        return Err(data_err(&path, "no rows"));
    };
    let (episodes, pairs, steps) = (first.eval_episodes, first.demo_pairs, first.epoch_steps);
    let mut series = Vec::new();
    let (mut few, mut many) = (false, false);
    for learner in ordered(rows.iter().map(|r| r.learner.as_str())) {
        let mine: Vec<&Fig4Row> = rows.iter().filter(|r| r.learner == learner).collect();
        let seeds = ordered_seeds(mine.iter().map(|r| r.seed));
        let epochs: BTreeSet<u64> = mine.iter().map(|r| r.epoch).collect();
        let points = epochs
            .iter()
            .map(|&e| {
                let v: Vec<f64> = mine
                    .iter()
                    .filter(|r| r.epoch == e)
                    .map(|r| r.eval_return)
                    .collect();
                let (m, lo, hi) = mean_ci(&v);
                if seeds.len() <= FEW_SEEDS {
                    (e as f64, m, m, m)
                } else {
                    // A return lies in [0, 500]; so does its mean, and the
                    // band is cut there rather than drawn where no run can be.
                    (e as f64, m, lo.max(0.0), hi.min(MAX_RETURN))
                }
            })
            .collect();
        let per_seed = if seeds.len() <= FEW_SEEDS {
            few = true;
            seeds
                .iter()
                .map(|&s| {
                    mine.iter()
                        .filter(|r| r.seed == s)
                        .map(|r| (r.epoch as f64, r.eval_return))
                        .collect()
                })
                .collect()
        } else {
            many = true;
            Vec::new()
        };
        series.push(Series {
            name: with_seeds(learner, seeds.len()),
            points,
            seeds: per_seed,
        });
    }
    let png = dir.join("fig4.png");
    let chart = Chart {
        title: format!("Fig. 4: CartPole-v1, DQN against GAIL and BC from {pairs} expert pairs"),
        note: format!(
            "{}{}; greedy return, mean of {episodes} held-out episodes",
            curve_note(few, many),
            if many { " cut to [0, 500]" } else { "" }
        ),
        x_label: format!("epoch ({steps} env steps; BC: one pass over the {pairs} pairs)"),
        y_label: "return (max 500)".into(),
        measured_x: false,
    };
    line_plot(&png, &chart, &series)?;
    Ok(png)
}

fn ordered_seeds(it: impl Iterator<Item = u64>) -> Vec<u64> {
    let mut v = Vec::new();
    for s in it {
        if !v.contains(&s) {
            v.push(s);
        }
    }
    v
}

/// Fig. 9/10's data file.
pub const PCA_CSV: &str = "fig9_pca.csv";
/// The explained variance of Fig. 9/10's axes (`component,explained_variance`).
pub const PCA_VARIANCE_CSV: &str = "fig9_pca_variance.csv";

/// `"PC 1 (46 % of variance)"`, or the bare name when the variance is not
/// recorded.
fn pc_label(i: usize, variance: Option<f64>) -> String {
    match variance {
        Some(v) => format!("PC {i} ({:.0} % of variance)", 100.0 * v),
        None => format!("PC {i} (variance not recorded)"),
    }
}

/// Fig. 9 and 10 from `fig9_pca.csv` and, if present,
/// `fig9_pca_variance.csv`. The CSV holds the states that are drawn (every
/// k-th of each policy's, about 400), not all of them; the figures are
/// those states.
pub fn pca(dir: &Path) -> Result<Vec<PathBuf>, ReplotError> {
    let path = dir.join(PCA_CSV);
    let (_, rows): (_, Vec<LabelledRow>) =
        csvio::read(&path, Some(&["policy", "pc1", "pc2", "a_rear", "a_front"]))?;
    let vpath = dir.join(PCA_VARIANCE_CSV);
    let variance: Vec<(usize, f64)> = if vpath.exists() {
        csvio::read(&vpath, Some(&["component", "explained_variance"]))?.1
    } else {
        Vec::new()
    };
    let var = |i: usize| variance.iter().find(|v| v.0 == i).map(|v| v.1);
    let mut out = Vec::new();
    for (policy, file, title) in [
        (
            "good",
            "fig9_good_pca.png",
            "Fig. 9: well-trained policy (PCA of states, arrows = actions)",
        ),
        (
            "poor",
            "fig10_poor_pca.png",
            "Fig. 10: poorly trained policy (PCA of states, arrows = actions)",
        ),
    ] {
        let mine: Vec<&LabelledRow> = rows.iter().filter(|r| r.0 == policy).collect();
        if mine.is_empty() {
            return Err(data_err(&path, format!("no rows of policy {policy:?}")));
        }
        let pts: Vec<(f64, f64)> = mine.iter().map(|r| (r.1, r.2)).collect();
        // Arrows at 8 % of the cloud's extent per unit of action.
        let scale = 0.08
            * pts
                .iter()
                .map(|p| p.0.abs().max(p.1.abs()))
                .fold(0.0, f64::max)
                .max(1e-6);
        let arrows: Vec<(f64, f64)> = mine.iter().map(|r| (r.3 * scale, r.4 * scale)).collect();
        let chart = Chart {
            title: title.into(),
            note:
                "PCA of both policies' visited states together; an arrow is the action at a state"
                    .into(),
            x_label: pc_label(1, var(1)),
            y_label: pc_label(2, var(2)),
            measured_x: false,
        };
        let png = dir.join(file);
        quiver_plot(
            &png,
            &chart,
            &pts,
            &arrows,
            [
                &format!("visited states ({} drawn)", pts.len()),
                &format!("action (a_rear, a_front) as an arrow, scaled × {scale:.3}"),
            ],
        )?;
        out.push(png);
    }
    Ok(out)
}

/// One line of `adapt.csv` (by column position).
#[derive(Debug, Deserialize)]
struct AdaptRow {
    scenario: String,
    method: String,
    seed: u64,
    k: u32,
    _flight_steps: u64,
    _demo_pairs: u64,
    _mean_return: f64,
    pct_of_auto: f64,
    _failure_rate: f64,
    _arrival_rate: f64,
    _episodes: u64,
    _first_eval_seed: u64,
    _compute_s: f64,
}

/// The header of `adapt.csv`.
pub const ADAPT_HEADER: [&str; 13] = [
    "scenario",
    "method",
    "seed",
    "k",
    "flight_steps",
    "demo_pairs",
    "mean_return",
    "pct_of_auto",
    "failure_rate",
    "arrival_rate",
    "episodes",
    "first_eval_seed",
    "compute_s",
];

/// Measured `(k, seed, value)` triples of one group as a marker series:
/// mean and 95 % CI over seeds at each measured k, and each seed's points
/// where they are few.
fn k_series(name: &str, cells: &[(u32, u64, f64)]) -> Series {
    let seeds = ordered_seeds(cells.iter().map(|c| c.1));
    let ks: BTreeSet<u32> = cells.iter().map(|c| c.0).collect();
    let few = seeds.len() <= FEW_SEEDS;
    let points = ks
        .iter()
        .map(|&k| {
            let v: Vec<f64> = cells.iter().filter(|c| c.0 == k).map(|c| c.2).collect();
            let (m, lo, hi) = mean_ci(&v);
            if few {
                (f64::from(k), m, m, m)
            } else {
                (f64::from(k), m, lo, hi)
            }
        })
        .collect();
    let seeds = if few {
        seeds
            .iter()
            .map(|&s| {
                cells
                    .iter()
                    .filter(|c| c.1 == s)
                    .map(|c| (f64::from(c.0), c.2))
                    .collect()
            })
            .collect()
    } else {
        Vec::new()
    };
    Series {
        name: name.into(),
        points,
        seeds,
    }
}

fn k_note(seeds: usize, what: &str) -> String {
    if seeds <= FEW_SEEDS {
        format!("filled: mean over {what} at each measured K, rings: each seed; dashed lines only join measured K")
    } else {
        format!("markers: mean over {what} at each measured K, whiskers: 95 % CI; dashed lines only join measured K")
    }
}

/// `adapt.png` from `adapt.csv`: the meta-policy unadapted (K = 0) and
/// after each measured K, per scenario.
pub fn adapt(dir: &Path) -> Result<PathBuf, ReplotError> {
    let path = dir.join("adapt.csv");
    let (_, rows): (_, Vec<AdaptRow>) = csvio::read(&path, Some(&ADAPT_HEADER))?;
    let curve = |r: &AdaptRow| r.method == "meta" || r.method == "meta + adaptation";
    let mut series = Vec::new();
    let mut most = 0;
    for sc in ordered(
        rows.iter()
            .filter(|r| curve(r))
            .map(|r| r.scenario.as_str()),
    ) {
        let cells: Vec<(u32, u64, f64)> = rows
            .iter()
            .filter(|r| r.scenario == sc && curve(r))
            .map(|r| (r.k, r.seed, r.pct_of_auto))
            .collect();
        let n = ordered_seeds(cells.iter().map(|c| c.1)).len();
        most = most.max(n);
        series.push(k_series(&with_seeds(sc, n), &cells));
    }
    if series.is_empty() {
        return Err(data_err(
            &path,
            "no rows of method \"meta\" or \"meta + adaptation\"",
        ));
    }
    let png = dir.join("adapt.png");
    let chart = Chart {
        title: format!(
            "On-site adaptation of the meta-policy (AUTO demos, {} flight steps per inner step)",
            super::adapt::FLIGHT_STEPS_PER_INNER
        ),
        note: k_note(most, "seeds"),
        x_label: "inner steps K".into(),
        y_label: "return, % of AUTO's".into(),
        measured_x: true,
    };
    line_plot(&png, &chart, &series)?;
    Ok(png)
}

/// One line of `generalise.csv` (by column position).
#[derive(Debug, Deserialize)]
struct GeneraliseRow {
    scenario: String,
    method: String,
    train_seed: u64,
    _episodes: u64,
    _mean_return: f64,
    pct_auto: f64,
    failure_rate: f64,
    _excess_failures: String,
    _labelled_episodes: String,
    _excess_failure_rate: String,
    _code_revision: String,
    _recipe: String,
}

/// The header of `generalise.csv`.
pub const GENERALISE_HEADER: [&str; 12] = [
    "scenario",
    "method",
    "train_seed",
    "episodes",
    "mean_return",
    "pct_auto",
    "failure_rate",
    "excess_failures",
    "labelled_episodes",
    "excess_failure_rate",
    "code_revision",
    "recipe",
];

/// `generalise_return.png` and `generalise_failures.png` from
/// `generalise.csv`: the meta-policy at each measured K as `metafly adapt`
/// saves it (`K = 0` …; the `K = 5 kept` and `K = k, network alone` rows
/// are not such a K and are left out), per scenario.
pub fn generalise(dir: &Path) -> Result<Vec<PathBuf>, ReplotError> {
    let path = dir.join("generalise.csv");
    let (_, rows): (_, Vec<GeneraliseRow>) = csvio::read(&path, Some(&GENERALISE_HEADER))?;
    let k_of = |r: &GeneraliseRow| {
        r.method
            .strip_prefix("K = ")
            .and_then(|k| k.parse::<u32>().ok())
    };
    let scenarios = ordered(
        rows.iter()
            .filter(|r| k_of(r).is_some())
            .map(|r| r.scenario.as_str()),
    );
    if scenarios.is_empty() {
        return Err(data_err(&path, "no rows of a method \"K = k\""));
    }
    let mut out = Vec::new();
    for (file, y_label, value) in [
        (
            "generalise_return.png",
            "return, % of AUTO's",
            (|r: &GeneraliseRow| r.pct_auto) as fn(&GeneraliseRow) -> f64,
        ),
        (
            "generalise_failures.png",
            "failure rate, %",
            |r: &GeneraliseRow| 100.0 * r.failure_rate,
        ),
    ] {
        let mut most = 0;
        let series: Vec<Series> = scenarios
            .iter()
            .map(|sc| {
                let cells: Vec<(u32, u64, f64)> = rows
                    .iter()
                    .filter(|r| &r.scenario == sc)
                    .filter_map(|r| k_of(r).map(|k| (k, r.train_seed, value(r))))
                    .collect();
                let n = ordered_seeds(cells.iter().map(|c| c.1)).len();
                most = most.max(n);
                k_series(&with_seeds(sc, n), &cells)
            })
            .collect();
        let png = dir.join(file);
        let chart = Chart {
            title: "The shipped meta-policy's recipe against inner adaptation steps K".into(),
            note: k_note(most, "training seeds"),
            x_label: "inner adaptation steps K".into(),
            y_label: y_label.into(),
            measured_x: true,
        };
        line_plot(&png, &chart, &series)?;
        out.push(png);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) {
        std::fs::write(dir.join(name), text).unwrap();
    }

    #[test]
    fn k_series_marks_only_the_measured_k() {
        let cells = [(0, 1, 80.0), (1, 1, 82.0), (3, 1, 84.0), (5, 1, 86.0)];
        let s = k_series("windy (1 seed)", &cells);
        let xs: Vec<f64> = s.points.iter().map(|p| p.0).collect();
        assert_eq!(xs, [0.0, 1.0, 3.0, 5.0]);
        assert_eq!(s.seeds.len(), 1);
        let many: Vec<(u32, u64, f64)> = (1..=5)
            .flat_map(|seed| [(0, seed, 80.0 + seed as f64), (5, seed, 90.0 + seed as f64)])
            .collect();
        let s = k_series("x", &many);
        assert!(s.seeds.is_empty());
        assert!(s.points.iter().all(|p| p.2 < p.1 && p.1 < p.3), "{s:?}");
    }

    #[test]
    fn a_learning_curve_is_read_with_its_seed_count() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        write(
            d,
            "figx_steps.csv",
            "label,env_steps,mean_eval_return,ci95_lo,ci95_hi\nA,0,300.00,290.00,310.00\nA,1000,900.00,800.00,1000.00\n",
        );
        let mut runs = format!("{}\n", runs_header().join(","));
        for seed in [1, 2] {
            runs += &format!("A,{seed},0,0,0,NaN,NaN,300.000,1.0000,NaN,NaN,NaN\n");
            runs += &format!("A,{seed},1,500,5,1.000,1.0000,NaN,NaN,NaN,NaN,NaN\n");
            runs += &format!("A,{seed},2,1000,9,1.000,1.0000,900.000,0.5000,NaN,NaN,NaN\n");
        }
        write(d, "figx_runs.csv", &runs);
        let r = learning_curve(d, "figx", CurveX::Steps, "t");
        #[cfg(feature = "plots")]
        assert_eq!(r.unwrap(), d.join("figx_steps.png"));
        #[cfg(not(feature = "plots"))]
        assert!(matches!(r, Err(ReplotError::Plot(_))));
        // A label without runs is an error naming the runs file.
        write(
            d,
            "figx_runs.csv",
            &format!("{}\n", runs_header().join(",")),
        );
        let e = learning_curve(d, "figx", CurveX::Steps, "t").unwrap_err();
        assert!(e.to_string().contains("figx_runs.csv"), "{e}");
        assert!(e.to_string().contains("no runs of \"A\""), "{e}");
    }

    #[test]
    fn missing_and_malformed_csvs_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let e = replot(d).unwrap_err();
        assert!(e.to_string().contains("no figure's CSV"), "{e}");
        // The bands are there, the runs are not.
        write(
            d,
            "fig12_steps.csv",
            "label,env_steps,mean_eval_return,ci95_lo,ci95_hi\nN = 5,0,1.00,1.00,1.00\n",
        );
        let e = replot(d).unwrap_err();
        assert!(matches!(e, ReplotError::Csv(_)), "{e}");
        assert!(e.to_string().contains("fig12_runs.csv"), "{e}");
        // A malformed number names the file and the line.
        write(
            d,
            "fig12_steps.csv",
            "label,env_steps,mean_eval_return,ci95_lo,ci95_hi\nN = 5,0,x,1.00,1.00\n",
        );
        let e = replot(d).unwrap_err();
        assert!(e.to_string().contains("fig12_steps.csv: line 2"), "{e}");
        // A wrong header is not drawn from.
        std::fs::remove_file(d.join("fig12_steps.csv")).unwrap();
        write(d, "adapt.csv", "scenario,method\nwindy,meta\n");
        let e = replot(d).unwrap_err();
        assert!(
            e.to_string().contains("adapt.csv: expected the header"),
            "{e}"
        );
        // A row with too few fields.
        write(
            d,
            "adapt.csv",
            &format!("{}\nwindy,meta,0\n", ADAPT_HEADER.join(",")),
        );
        let e = replot(d).unwrap_err();
        assert!(e.to_string().contains("adapt.csv"), "{e}");
    }

    #[test]
    fn pca_axes_carry_the_explained_variance() {
        assert_eq!(pc_label(1, Some(0.4612)), "PC 1 (46 % of variance)");
        assert_eq!(pc_label(2, None), "PC 2 (variance not recorded)");
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        write(
            d,
            PCA_CSV,
            "policy,pc1,pc2,a_rear,a_front\ngood,0.1,0.2,0.5,0.5\npoor,0.3,-0.1,1.0,0.0\n",
        );
        write(
            d,
            PCA_VARIANCE_CSV,
            "component,explained_variance\n1,0.4612\n2,0.3010\n",
        );
        let r = pca(d);
        #[cfg(feature = "plots")]
        assert_eq!(r.unwrap().len(), 2);
        #[cfg(not(feature = "plots"))]
        assert!(r.is_err());
        write(
            d,
            PCA_CSV,
            "policy,pc1,pc2,a_rear,a_front\ngood,0.1,0.2,0.5,0.5\n",
        );
        let e = pca(d).unwrap_err();
        assert!(e.to_string().contains("no rows of policy \"poor\""), "{e}");
    }
}
