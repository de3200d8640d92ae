//! The experiments of the paper's §5, writing CSV and PNG into an output
//! directory and returning a [`Report`] (text lines and pass/fail checks
//! that learning happened). Those of [`SWEEPABLE`] are a plan of
//! independent runs and a merge of their records ([`plan`],
//! [`run_planned`], [`merge`]), so that the runs can execute anywhere (the
//! Python package's Ray sweep); [`run`] executes the same plan in order.
//!
//! Common setup: the env is `sitl/scenarios/default.toml` (the paper's
//! drone2d env); the meta-learners' tasks are its target sub-zones
//! (`zone_fraction` 0.35); demonstrations come from an expert policy file
//! flown deterministically (two episodes ≈ 1000 pairs per task, Table 2);
//! every curve is the deterministic return of the *current* policy (θ
//! before adaptation for the meta-learners) on episodes 5000.. of the
//! default scenario, against env steps or training episodes; bands are 95 %
//! confidence intervals over seeds (Student's t). `quick` shrinks budgets
//! and seeds so that all experiments together run in under two minutes.

use std::path::{Path, PathBuf};

use super::csvio::{self, CsvError, Fixed};
use super::plot::{self, Series};
use super::replot::{self, CurveX, ReplotError};
use super::stats::{arrow_coherence, band, linspace, mean_ci, moving_average, pca, project};
use crate::learn::demos::Demonstrator;
use crate::learn::gail::{ExpertData, GailConfig, GailError};
use crate::learn::meta::{fly_demos, ExpertPool, TaskDistribution};
use crate::learn::ppo::PpoConfig;
use crate::learn::reptile::ReptileConfig;
use crate::learn::run::{train, CurvePoint, EvalSpec, Learner, RunError};
use crate::learn::seeds::CURVE_EVAL_SEED;
use crate::policy::history::HistorySpec;
use crate::policy::{MlpPolicy, PolicyFile, PolicyFileError, Provenance};
use crate::sim::scenario::Scenario;

/// Experiment names accepted by [`run`] (`fig9` also draws Fig. 10;
/// `fig4` is [`super::fig4`]).
pub const NAMES: [&str; 7] = ["fig4", "fig9", "fig11", "fig12", "table3", "fig13", "fig14"];

/// How to run an experiment.
#[derive(Clone, Debug)]
pub struct Options {
    /// Tiny budgets, learning asserted.
    pub quick: bool,
    /// Seeds per configuration (default per experiment).
    pub seeds: Option<usize>,
    /// Where CSV and PNG files go.
    pub out_dir: PathBuf,
    /// The expert's policy file; trained with PPO (and saved in `out_dir`) if absent.
    pub expert: PathBuf,
    /// Fig. 9's well-trained policy (trained if absent).
    pub policy: Option<PathBuf>,
    /// Env threads per run.
    pub threads: usize,
}

/// One assertion about the results.
#[derive(Clone, Debug, PartialEq)]
pub struct Check {
    /// What is asserted, with the measured values.
    pub what: String,
    /// Whether it held.
    pub passed: bool,
}

/// What an experiment measured.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Report {
    /// Experiment name.
    pub name: String,
    /// Human-readable results (markdown table rows and notes).
    pub lines: Vec<String>,
    /// Assertions that learning happened.
    pub checks: Vec<Check>,
    /// Files written.
    pub files: Vec<PathBuf>,
}

impl Report {
    pub(crate) fn check(&mut self, what: String, passed: bool) {
        self.checks.push(Check { what, passed });
    }

    /// True when every check passed.
    pub fn passed(&self) -> bool {
        self.checks.iter().all(|c| c.passed)
    }
}

/// Why an experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// No experiment of that name.
    #[error("unknown experiment {0:?} (known: fig4, fig9, fig11, fig12, table3, fig13, fig14)")]
    Unknown(String),
    /// An option the experiment cannot run with; the message names it.
    #[error("{0}")]
    Invalid(String),
    /// Writing an output failed; `source` says why (not repeated in the
    /// message, so a printed chain names it once).
    #[error("writing {path}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A training run refused its inputs.
    #[error(transparent)]
    Run(#[from] RunError),
    /// The demonstrations were unusable.
    #[error(transparent)]
    Gail(#[from] GailError),
    /// A policy file could not be read or written.
    #[error(transparent)]
    Policy(#[from] PolicyFileError),
    /// A figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] plot::PlotError),
    /// A CSV file could not be written.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// A figure could not be drawn from its CSV files.
    #[error(transparent)]
    Replot(#[from] ReplotError),
    /// The experiment does not split into independent runs.
    #[error(
        "experiment {0:?} cannot be swept run by run (sweepable: {sweepable})",
        sweepable = SWEEPABLE.join(", ")
    )]
    NotSweepable(String),
    /// A run index past the plan's end.
    #[error("{experiment} has {runs} runs: there is no run {index}")]
    NoSuchRun {
        /// Experiment name.
        experiment: String,
        /// The index asked for.
        index: usize,
        /// Runs in the plan.
        runs: usize,
    },
    /// A run record's text is malformed.
    #[error("malformed run record: {0}")]
    BadRecord(String),
}

/// Runs experiment `name`; `log` receives progress lines.
pub fn run(name: &str, o: &Options, log: &mut dyn FnMut(&str)) -> Result<Report, ExperimentError> {
    std::fs::create_dir_all(&o.out_dir).map_err(|e| io_err(&o.out_dir, e))?;
    match name {
        "fig4" => super::fig4::run(o, log),
        "fig9" | "fig10" => fig9(o, log),
        "fig11" | "fig12" | "table3" | "fig13" | "fig14" => run_serial(name, o, log),
        other => Err(ExperimentError::Unknown(other.to_string())),
    }
}

fn io_err(p: &Path, source: std::io::Error) -> ExperimentError {
    ExperimentError::Io {
        path: p.display().to_string(),
        source,
    }
}

fn scenario() -> Scenario {
    Scenario::shipped("default").expect("the default scenario is compiled in")
}

/// The zone fraction of every experiment's task distribution.
pub const ZONE_FRACTION: f64 = 0.35;

fn dist() -> TaskDistribution {
    TaskDistribution::new(scenario(), ZONE_FRACTION)
}

/// The meta-learners' configuration: the defaults (quick mode changes
/// budgets only, not the learners).
fn meta_cfg(base: ReptileConfig, _quick: bool) -> ReptileConfig {
    base
}

fn rg_cfg(quick: bool) -> ReptileConfig {
    meta_cfg(ReptileConfig::reptile_gail(), quick)
}

fn inner_steps(c: &ReptileConfig) -> u64 {
    (c.tasks * c.inner_iters * c.ppo.rollout_len()) as u64
}

fn eval_spec(steps: u64, quick: bool) -> EvalSpec {
    EvalSpec {
        scenario: scenario(),
        first_seed: CURVE_EVAL_SEED,
        episodes: if quick { 10 } else { 20 },
        every_steps: (steps / 10).max(1),
    }
}

/// The expert: the given file; else one trained earlier into `out_dir`
/// (`expert-trained.json`, so that a sequence of experiments trains it
/// once); else a PPO expert trained here (6M steps, or 400k in quick mode)
/// and saved there.
fn expert(o: &Options, log: &mut dyn FnMut(&str)) -> Result<(MlpPolicy, String), ExperimentError> {
    let trained = o.out_dir.join("expert-trained.json");
    for p in [&o.expert, &trained] {
        if p.exists() {
            let f = PolicyFile::load(p)?;
            return Ok((f.policy(), p.display().to_string()));
        }
    }
    let steps = if o.quick { 400_000 } else { 6_000_000 };
    log(&format!(
        "{} not found: training a PPO expert for {steps} env steps",
        o.expert.display()
    ));
    let learner = Learner::Ppo {
        cfg: PpoConfig::fast(),
        scenario: scenario(),
        mix: Vec::new(),
    };
    let t = train(&learner, None, 1, steps, o.threads, None, &mut |_| {})?;
    let path = trained;
    let f = PolicyFile::new(
        t.model.clone(),
        t.params.clone(),
        t.normaliser.clone(),
        Provenance {
            command_line: vec![format!(
                "experiments: PPO fast schedule, seed 1, {steps} steps"
            )],
            seed: 1,
            env_steps: t.env_steps,
            ..Provenance::default()
        },
    )?;
    f.save_atomic(&path)?;
    Ok((f.policy(), path.display().to_string()))
}

/// An expert set of `trajectories` demonstrated episodes: two per task.
fn pool(
    expert: &mut MlpPolicy,
    trajectories: usize,
    noise: f64,
    seed: u64,
) -> Result<ExpertPool, ExperimentError> {
    let per_task = if trajectories >= 2 { 2 } else { 1 };
    let tasks = (trajectories / per_task).max(1);
    Ok(ExpertPool::collect(
        &mut Demonstrator::Policy(expert),
        &dist(),
        tasks,
        per_task,
        noise,
        seed,
        HistorySpec::NONE,
    )?)
}

/// All of a pool's pairs as one demonstration set (GAIL alone sees the
/// same demonstrations as Reptile + GAIL).
fn union(pool: &ExpertPool) -> ExpertData {
    let history = pool
        .tasks
        .first()
        .map_or(HistorySpec::NONE, |t| t.data.history);
    let mut d = ExpertData {
        obs: Vec::new(),
        actions: Vec::new(),
        failure_ends: 0,
        history,
        inputs: Vec::new(),
    };
    for t in &pool.tasks {
        d.obs.extend_from_slice(&t.data.obs);
        d.actions.extend_from_slice(&t.data.actions);
        d.inputs.extend_from_slice(&t.data.inputs);
        d.failure_ends += t.data.failure_ends;
    }
    d
}

/// One run of a sweepable experiment: which learner (by label) with which
/// seed, at position `index` of [`plan`]'s list. A run is a pure function of
/// (experiment, [`Options`], `index`): [`run_planned`] rebuilds its inputs
/// from those alone, so runs can execute in any process or machine.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunSpec {
    /// Experiment name (one of [`SWEEPABLE`]).
    pub experiment: String,
    /// Position in the plan (the serial run order).
    pub index: usize,
    /// The learner's label in the figure.
    pub label: String,
    /// The run's seed.
    pub seed: u64,
}

/// What one run hands to [`merge`]: its label, seed and learning curve.
#[derive(Clone, Debug, PartialEq)]
pub struct RunRecord {
    /// The learner's label in the figure.
    pub label: String,
    /// The run's seed.
    pub seed: u64,
    /// Env steps spent.
    pub env_steps: u64,
    /// Training episodes started.
    pub episodes: u64,
    /// Every point of the run's curve.
    pub curve: Vec<CurvePoint>,
}

/// Experiments that [`plan`], [`run_planned`] and [`merge`] split into
/// independent runs (the others run only whole, through [`run`]).
pub const SWEEPABLE: [&str; 5] = ["fig11", "fig12", "table3", "fig13", "fig14"];

/// One run of a [`Plan`] with everything [`run_one`] needs. Budget and
/// evaluation are per run because table3's configurations differ in both
/// (its evaluation interval is one meta-iteration of the run's `N`).
struct PlannedRun {
    label: String,
    learner: Learner,
    seed: u64,
    /// Env steps of the run.
    steps: u64,
    eval: EvalSpec,
}

/// What a merge needs besides the run records: the parameters of the
/// experiment's figures and tables, fixed when the plan is built.
enum Merge {
    /// Fig. 11; its bands span `0..=steps` env steps.
    Fig11 { steps: u64 },
    /// Fig. 12; its bands span `0..=steps` env steps.
    Fig12 { steps: u64 },
    /// Fig. 13 or 14 (see [`demo_plan`]).
    Demos { steps: u64 },
    /// Table 3: moving averages over `t_iters` meta-iterations, one row
    /// per configuration of [`TABLE3_ROWS`].
    Table3 { t_iters: usize },
}

/// An experiment's runs with their inputs, in serial order.
struct Plan {
    name: &'static str,
    runs: Vec<PlannedRun>,
    /// Report lines that precede the merged results.
    lines: Vec<String>,
    merge: Merge,
}

fn build_plan(name: &str, o: &Options, log: &mut dyn FnMut(&str)) -> Result<Plan, ExperimentError> {
    match name {
        "fig11" => fig11_plan(o, log),
        "fig12" => fig12_plan(o, log),
        "table3" => table3_plan(o, log),
        "fig13" => fig13_plan(o, log),
        "fig14" => fig14_plan(o, log),
        other => Err(ExperimentError::NotSweepable(other.to_string())),
    }
}

/// The runs of sweepable experiment `name`, in the order the serial
/// [`run`] executes them.
pub fn plan(
    name: &str,
    o: &Options,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<RunSpec>, ExperimentError> {
    let p = build_plan(name, o, log)?;
    Ok(p.runs
        .iter()
        .enumerate()
        .map(|(index, r)| RunSpec {
            experiment: p.name.to_string(),
            index,
            label: r.label.clone(),
            seed: r.seed,
        })
        .collect())
}

/// Runs run `index` of [`plan`]`(name, o)`.
pub fn run_planned(
    name: &str,
    o: &Options,
    index: usize,
    log: &mut dyn FnMut(&str),
) -> Result<RunRecord, ExperimentError> {
    let p = build_plan(name, o, log)?;
    let Some(r) = p.runs.get(index) else {
        return Err(ExperimentError::NoSuchRun {
            experiment: p.name.to_string(),
            index,
            runs: p.runs.len(),
        });
    };
    run_one(r, o, log)
}

/// Writes sweepable experiment `name`'s CSV and PNG files from the records
/// of its runs (in plan order; missing runs are left out of the figures
/// and tables) and returns its report, exactly as the serial [`run`] does.
pub fn merge(
    name: &str,
    o: &Options,
    records: &[RunRecord],
    log: &mut dyn FnMut(&str),
) -> Result<Report, ExperimentError> {
    std::fs::create_dir_all(&o.out_dir).map_err(|e| io_err(&o.out_dir, e))?;
    let p = build_plan(name, o, log)?;
    merge_plan(&p, o, records)
}

/// Plans, runs every run in order, merges.
fn run_serial(
    name: &str,
    o: &Options,
    log: &mut dyn FnMut(&str),
) -> Result<Report, ExperimentError> {
    let p = build_plan(name, o, log)?;
    let mut records = Vec::with_capacity(p.runs.len());
    for r in &p.runs {
        records.push(run_one(r, o, log)?);
    }
    merge_plan(&p, o, &records)
}

fn merge_plan(p: &Plan, o: &Options, records: &[RunRecord]) -> Result<Report, ExperimentError> {
    match &p.merge {
        Merge::Fig11 { steps } => fig11_merge(p, *steps, o, records),
        Merge::Fig12 { steps } => fig12_merge(p, *steps, o, records),
        Merge::Demos { steps } => demo_merge(p, *steps, o, records),
        Merge::Table3 { t_iters } => table3_merge(*t_iters, o, records),
    }
}

impl RunRecord {
    /// First line of [`RunRecord::encode`]'s text.
    const MAGIC: &'static str = "metafly-run-record/1";

    /// The record as text that [`RunRecord::decode`] reads back bit for bit
    /// (floats as their IEEE-754 bits, NaN included), for shipping results
    /// between processes.
    pub fn encode(&self) -> String {
        let mut s = format!(
            "{}\n{}\n{} {} {} {}\n",
            Self::MAGIC,
            self.label,
            self.seed,
            self.env_steps,
            self.episodes,
            self.curve.len()
        );
        for p in &self.curve {
            let f = [
                p.train_return,
                p.train_failure,
                p.eval_return,
                p.eval_failure,
                p.d_policy,
                p.d_expert,
                p.gail_reward,
            ];
            s += &format!("{} {} {}", p.iteration, p.env_steps, p.episodes);
            for v in f {
                s += &format!(" {:016x}", v.to_bits());
            }
            s.push('\n');
        }
        s
    }

    /// Reads [`RunRecord::encode`]'s text.
    pub fn decode(text: &str) -> Result<RunRecord, ExperimentError> {
        let bad = |what: &str| ExperimentError::BadRecord(what.to_string());
        let mut lines = text.lines();
        if lines.next() != Some(Self::MAGIC) {
            return Err(bad("missing the metafly-run-record/1 header"));
        }
        let label = lines.next().ok_or_else(|| bad("no label"))?.to_string();
        let head: Vec<u64> = lines
            .next()
            .ok_or_else(|| bad("no counts"))?
            .split(' ')
            .map(|v| v.parse().map_err(|_| bad("counts are not integers")))
            .collect::<Result<_, _>>()?;
        let [seed, env_steps, episodes, n] = head[..] else {
            return Err(bad("expected 4 counts"));
        };
        let mut curve = Vec::with_capacity(n.min(1 << 20) as usize);
        for l in lines {
            let v: Vec<&str> = l.split(' ').collect();
            if v.len() != 10 {
                return Err(bad("a curve point needs 10 fields"));
            }
            let int = |s: &str| s.parse::<u64>().map_err(|_| bad("not an integer"));
            let f = |s: &str| {
                u64::from_str_radix(s, 16)
                    .map(f64::from_bits)
                    .map_err(|_| bad("not a hex float"))
            };
            curve.push(CurvePoint {
                iteration: int(v[0])? as usize,
                env_steps: int(v[1])?,
                episodes: int(v[2])?,
                train_return: f(v[3])?,
                train_failure: f(v[4])?,
                eval_return: f(v[5])?,
                eval_failure: f(v[6])?,
                d_policy: f(v[7])?,
                d_expert: f(v[8])?,
                gail_reward: f(v[9])?,
            });
        }
        if curve.len() as u64 != n {
            return Err(bad("curve length differs from its count"));
        }
        Ok(RunRecord {
            label,
            seed,
            env_steps,
            episodes,
            curve,
        })
    }
}

fn run_one(
    run: &PlannedRun,
    o: &Options,
    log: &mut dyn FnMut(&str),
) -> Result<RunRecord, ExperimentError> {
    let trained = train(
        &run.learner,
        None,
        run.seed,
        run.steps,
        o.threads,
        Some(&run.eval),
        &mut |_| {},
    )?;
    let last = trained
        .curve
        .iter()
        .rev()
        .find(|p| p.eval_return.is_finite())
        .map_or(f64::NAN, |p| p.eval_return);
    log(&format!(
        "{} seed {}: {} env steps, {} episodes, final eval return {last:.0}",
        run.label, run.seed, trained.env_steps, trained.episodes
    ));
    Ok(RunRecord {
        label: run.label.clone(),
        seed: run.seed,
        env_steps: trained.env_steps,
        episodes: trained.episodes,
        curve: trained.curve,
    })
}

/// Every evaluated point of every run, long format.
fn write_curves(path: &Path, runs: &[RunRecord], r: &mut Report) -> Result<(), ExperimentError> {
    let rows = runs.iter().flat_map(|run| {
        run.curve
            .iter()
            .map(|p| (&run.label, run.seed, p.csv_row()))
    });
    r.files
        .push(csvio::write(path, &replot::runs_header(), rows)?);
    Ok(())
}

fn evaluated(run: &RunRecord, x: impl Fn(&CurvePoint) -> f64) -> Vec<(f64, f64)> {
    run.curve
        .iter()
        .filter(|p| p.eval_return.is_finite())
        .map(|p| (x(p), p.eval_return))
        .collect()
}

fn labels(runs: &[RunRecord]) -> Vec<String> {
    let mut l: Vec<String> = Vec::new();
    for r in runs {
        if !l.contains(&r.label) {
            l.push(r.label.clone());
        }
    }
    l
}

/// Bands of eval return against env steps (common grid) and against
/// training episodes (per label, up to the shortest run's episodes).
fn bands(runs: &[RunRecord], steps: u64) -> (Vec<Series>, Vec<Series>) {
    let grid = linspace(0.0, steps as f64, 10);
    let mut by_steps = Vec::new();
    let mut by_eps = Vec::new();
    for l in labels(runs) {
        let mine: Vec<&RunRecord> = runs.iter().filter(|r| r.label == l).collect();
        let s: Vec<Vec<(f64, f64)>> = mine
            .iter()
            .map(|r| evaluated(r, |p| p.env_steps as f64))
            .collect();
        by_steps.push(Series {
            name: l.clone(),
            points: band(&s, &grid),
            seeds: Vec::new(),
        });
        let e: Vec<Vec<(f64, f64)>> = mine
            .iter()
            .map(|r| evaluated(r, |p| p.episodes as f64))
            .collect();
        let max_e = e
            .iter()
            .map(|v| v.last().map_or(0.0, |p| p.0))
            .fold(f64::INFINITY, f64::min);
        by_eps.push(Series {
            name: l,
            points: band(&e, &linspace(0.0, max_e.max(1.0), 10)),
            seeds: Vec::new(),
        });
    }
    (by_steps, by_eps)
}

fn bands_csv(
    path: &Path,
    x: &str,
    series: &[Series],
    r: &mut Report,
) -> Result<(), ExperimentError> {
    let rows = series.iter().flat_map(|se| {
        se.points.iter().map(|p| {
            (
                &se.name,
                Fixed::<0>(p.0),
                Fixed::<2>(p.1),
                Fixed::<2>(p.2),
                Fixed::<2>(p.3),
            )
        })
    });
    let header = ["label", x, "mean_eval_return", "ci95_lo", "ci95_hi"];
    r.files.push(csvio::write(path, &header, rows)?);
    Ok(())
}

/// Draws learning-curve figure `name` against `x` from the CSV files just
/// written, exactly as `metafly experiment replot` does.
fn png(o: &Options, name: &str, x: CurveX, r: &mut Report) -> Result<(), ExperimentError> {
    let (_, _, title) = replot::CURVES
        .iter()
        .find(|c| c.0 == name && c.1 == x)
        .expect("every learning-curve figure is in replot::CURVES");
    r.files
        .push(replot::learning_curve(&o.out_dir, name, x, title)?);
    Ok(())
}

/// First and last evaluation of a run.
fn first_last(run: &RunRecord) -> (f64, f64) {
    let e = evaluated(run, |p| p.env_steps as f64);
    (
        e.first().map_or(f64::NAN, |p| p.1),
        e.last().map_or(f64::NAN, |p| p.1),
    )
}

/// Summary rows `| label | start | final mean [CI] | episodes |` and the
/// per-label final means.
fn summary(runs: &[RunRecord], r: &mut Report) -> Vec<(String, f64, f64)> {
    r.lines
        .push("| learner | return at 0 steps | final return, mean [95% CI] | seeds | training episodes (mean) |".into());
    r.lines.push("| --- | --- | --- | --- | --- |".into());
    let mut out = Vec::new();
    for l in labels(runs) {
        let mine: Vec<&RunRecord> = runs.iter().filter(|x| x.label == l).collect();
        let fl: Vec<(f64, f64)> = mine.iter().map(|x| first_last(x)).collect();
        let (f0, _, _) = mean_ci(&fl.iter().map(|v| v.0).collect::<Vec<_>>());
        let (m, lo, hi) = mean_ci(&fl.iter().map(|v| v.1).collect::<Vec<_>>());
        let eps = mine.iter().map(|x| x.episodes as f64).sum::<f64>() / mine.len() as f64;
        r.lines.push(format!(
            "| {l} | {f0:.0} | {m:.0} [{lo:.0}, {hi:.0}] | {} | {eps:.0} |",
            mine.len()
        ));
        out.push((l, f0, m));
    }
    out
}

fn seeds(o: &Options, quick: usize, full: usize) -> Vec<u64> {
    let n = o.seeds.unwrap_or(if o.quick { quick } else { full }).max(1);
    (1..=n as u64).collect()
}

fn fig11_plan(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Plan, ExperimentError> {
    let steps: u64 = if o.quick { 200_000 } else { 2_000_000 };
    let (mut ex, src) = expert(o, log)?;
    let pool = pool(&mut ex, 100, 0.0, 7)?;
    let lines = vec![format!(
        "expert {src}: {} tasks, {} trajectories, {} pairs, mean demo return {:.0}",
        pool.tasks.len(),
        pool.trajectories(),
        pool.pairs(),
        pool.mean_return()
    )];
    let eval = eval_spec(steps, o.quick);
    let mut methods: Vec<(String, Learner)> = vec![
        (
            "PPO".into(),
            Learner::Ppo {
                cfg: PpoConfig::fast(),
                scenario: scenario(),
                mix: Vec::new(),
            },
        ),
        (
            "GAIL".into(),
            Learner::Gail {
                ppo: PpoConfig::fast(),
                gail: GailConfig::default(),
                scenario: scenario(),
                expert: union(&pool),
            },
        ),
        (
            "Reptile".into(),
            Learner::Reptile {
                cfg: meta_cfg(ReptileConfig::reptile(), o.quick),
                dist: dist(),
            },
        ),
        (
            "Reptile+GAIL".into(),
            Learner::ReptileGail {
                cfg: rg_cfg(o.quick),
                pool: pool.clone(),
            },
        ),
    ];
    if !o.quick {
        let mut c = rg_cfg(false);
        c.gail.bc_steps = 0;
        methods.push((
            "Reptile+GAIL without line 10".into(),
            Learner::ReptileGail {
                cfg: c,
                pool: pool.clone(),
            },
        ));
    }
    let mut runs = Vec::new();
    for seed in seeds(o, 1, 5) {
        for (label, l) in &methods {
            runs.push(PlannedRun {
                label: label.clone(),
                learner: l.clone(),
                seed,
                steps,
                eval: eval.clone(),
            });
        }
    }
    Ok(Plan {
        name: "fig11",
        runs,
        lines,
        merge: Merge::Fig11 { steps },
    })
}

fn fig11_merge(
    p: &Plan,
    steps: u64,
    o: &Options,
    runs: &[RunRecord],
) -> Result<Report, ExperimentError> {
    let mut r = Report {
        name: "fig11".into(),
        lines: p.lines.clone(),
        ..Report::default()
    };
    write_curves(&o.out_dir.join("fig11_runs.csv"), runs, &mut r)?;
    let (by_steps, by_eps) = bands(runs, steps);
    bands_csv(
        &o.out_dir.join("fig11_steps.csv"),
        "env_steps",
        &by_steps,
        &mut r,
    )?;
    bands_csv(
        &o.out_dir.join("fig11_episodes.csv"),
        "episodes",
        &by_eps,
        &mut r,
    )?;
    png(o, "fig11", CurveX::Steps, &mut r)?;
    png(o, "fig11", CurveX::Episodes, &mut r)?;
    let s = summary(runs, &mut r);
    for (l, f0, m) in &s {
        if l == "Reptile+GAIL" || l == "GAIL" {
            r.check(
                format!("{l} learned: final return {m:.0} > 2 × start {f0:.0}"),
                *m > 2.0 * f0,
            );
        }
    }
    let improved = s.iter().filter(|(_, f0, m)| m > f0).count();
    r.check(
        format!(
            "at least 3 of {} learners improved on their start ({improved})",
            s.len()
        ),
        improved >= 3,
    );
    Ok(r)
}

fn fig12_plan(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Plan, ExperimentError> {
    let steps: u64 = if o.quick { 160_000 } else { 1_000_000 };
    let (mut ex, _) = expert(o, log)?;
    let pool = pool(&mut ex, 100, 0.0, 7)?;
    let eval = eval_spec(steps, o.quick);
    let ns: &[usize] = if o.quick { &[5, 20] } else { &[5, 10, 15, 20] };
    let mut runs = Vec::new();
    for seed in seeds(o, 1, 3) {
        for &n in ns {
            let mut c = rg_cfg(o.quick);
            c.tasks = n;
            let l = Learner::ReptileGail {
                cfg: c,
                pool: pool.clone(),
            };
            runs.push(PlannedRun {
                label: format!("N = {n}"),
                learner: l,
                seed,
                steps,
                eval: eval.clone(),
            });
        }
    }
    Ok(Plan {
        name: "fig12",
        runs,
        lines: Vec::new(),
        merge: Merge::Fig12 { steps },
    })
}

fn fig12_merge(
    p: &Plan,
    steps: u64,
    o: &Options,
    runs: &[RunRecord],
) -> Result<Report, ExperimentError> {
    let mut r = Report {
        name: "fig12".into(),
        lines: p.lines.clone(),
        ..Report::default()
    };
    write_curves(&o.out_dir.join("fig12_runs.csv"), runs, &mut r)?;
    let (by_steps, _) = bands(runs, steps);
    bands_csv(
        &o.out_dir.join("fig12_steps.csv"),
        "env_steps",
        &by_steps,
        &mut r,
    )?;
    png(o, "fig12", CurveX::Steps, &mut r)?;
    let s = summary(runs, &mut r);
    for (l, f0, m) in s {
        r.check(format!("{l} learned: {m:.0} > {f0:.0}"), m > f0);
    }
    Ok(r)
}

/// Table 3's configurations in row (and run) order: `N` tasks per
/// meta-iteration, `num` expert trajectories, and the paper's
/// moving-average returns at epochs 0, 250 and 2500.
const TABLE3_ROWS: [(usize, usize, [f64; 3]); 6] = [
    (5, 100, [2650.6, 4022.2, 7603.1]),
    (10, 100, [2998.1, 4953.3, 7988.3]),
    (20, 100, [3158.9, 5603.8, 7999.3]),
    (5, 250, [2836.3, 4183.2, 8020.5]),
    (10, 250, [3104.2, 5287.6, 8035.9]),
    (20, 250, [3223.8, 5584.3, 8027.3]),
];

/// The label of a Table 3 configuration's runs; the merge finds a row's
/// records by it.
fn table3_label(n: usize, num: usize) -> String {
    format!("n={n} num={num}")
}

/// One Reptile+GAIL run per configuration and seed, each evaluated once
/// per meta-iteration of its own `N`.
fn table3_plan(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Plan, ExperimentError> {
    // The paper's columns are epochs 0, 250 and 2500 of T = 2500: here T
    // meta-iterations and columns 0, T/10 and T.
    let t_iters: usize = if o.quick { 3 } else { 100 };
    let (mut ex, _) = expert(o, log)?;
    let mut runs = Vec::new();
    for &(n, num, _) in &TABLE3_ROWS {
        let pl = pool(&mut ex, num, 0.0, 11)?;
        let mut c = rg_cfg(o.quick);
        c.tasks = n;
        let steps = t_iters as u64 * inner_steps(&c);
        let eval = EvalSpec {
            episodes: 10,
            every_steps: inner_steps(&c),
            ..eval_spec(steps, o.quick)
        };
        let l = Learner::ReptileGail { cfg: c, pool: pl };
        for seed in seeds(o, 1, 1) {
            runs.push(PlannedRun {
                label: table3_label(n, num),
                learner: l.clone(),
                seed,
                steps,
                eval: eval.clone(),
            });
        }
    }
    Ok(Plan {
        name: "table3",
        runs,
        lines: Vec::new(),
        merge: Merge::Table3 { t_iters },
    })
}

/// The table's rows from the records, matched to configurations by label:
/// a missing run leaves its row the mean of the seeds that ran (NaN if
/// none did).
fn table3_merge(
    t_iters: usize,
    o: &Options,
    runs: &[RunRecord],
) -> Result<Report, ExperimentError> {
    let mut r = Report {
        name: "table3".into(),
        ..Report::default()
    };
    let cols = [0, (t_iters / 10).max(1), t_iters];
    let window = (t_iters / 8).max(1);
    r.lines.push(format!(
        "| n, num | MA return at 0 | at {} | at {} | paper (0 / 250 / 2500) |",
        cols[1], cols[2]
    ));
    r.lines.push("| --- | --- | --- | --- | --- |".into());
    let mut curves = Vec::new();
    let mut table = Vec::new();
    let mut improved = 0;
    for &(n, num, p) in &TABLE3_ROWS {
        let label = table3_label(n, num);
        let mut at = vec![Vec::new(); 3];
        for run in runs.iter().filter(|x| x.label == label) {
            let seed = run.seed;
            let e: Vec<&CurvePoint> = run
                .curve
                .iter()
                .filter(|p| p.eval_return.is_finite())
                .collect();
            let ys: Vec<f64> = e.iter().map(|p| p.eval_return).collect();
            let ma = moving_average(&ys, window);
            for (pt, m) in e.iter().zip(&ma) {
                curves.push((
                    n,
                    num,
                    seed,
                    pt.iteration,
                    pt.env_steps,
                    Fixed::<2>(pt.eval_return),
                    Fixed::<2>(*m),
                ));
            }
            for (j, &c) in cols.iter().enumerate() {
                at[j].push(ma.get(c).copied().unwrap_or(f64::NAN));
            }
        }
        let m: Vec<f64> = at.iter().map(|v| mean_ci(v).0).collect();
        if m[2] > m[0] {
            improved += 1;
        }
        r.lines.push(format!(
            "| n = {n:02}, num = {num} | {:.0} | {:.0} | {:.0} | {:.0} / {:.0} / {:.0} |",
            m[0], m[1], m[2], p[0], p[1], p[2]
        ));
        // The paper's values as written in TABLE3_ROWS (shortest form).
        table.push((
            n,
            num,
            [Fixed::<2>(m[0]), Fixed(m[1]), Fixed(m[2])],
            p.map(|v| v.to_string()),
        ));
    }
    let curves_header = [
        "n",
        "num",
        "seed",
        "meta_iteration",
        "env_steps",
        "eval_return",
        "moving_average",
    ];
    let table_header = [
        "n",
        "num",
        "ma_at_0",
        "ma_at_t10",
        "ma_at_t",
        "paper_0",
        "paper_250",
        "paper_2500",
    ];
    let curves_path = o.out_dir.join("table3_curves.csv");
    r.files
        .push(csvio::write(&curves_path, &curves_header, curves)?);
    let table_path = o.out_dir.join("table3.csv");
    r.files
        .push(csvio::write(&table_path, &table_header, table)?);
    r.check(
        format!("moving-average return grew from iteration 0 to {t_iters} in {improved} of 6 configurations"),
        improved >= 5,
    );
    Ok(r)
}

/// Fig. 13 and 14: Reptile+GAIL with one demonstration pool per
/// configuration `(label, trajectories, action noise)`, one run per seed
/// and pool (seed by seed, as the figures have always run). The pools are
/// collected here, in configuration order, and described in the plan's
/// lines.
fn demo_plan(
    o: &Options,
    log: &mut dyn FnMut(&str),
    name: &'static str,
    configs: &[(String, usize, f64)],
) -> Result<Plan, ExperimentError> {
    let steps: u64 = if o.quick { 120_000 } else { 1_000_000 };
    let (mut ex, _) = expert(o, log)?;
    let eval = eval_spec(steps, o.quick);
    let mut lines = vec![
        "| demonstrations | tasks | pairs | mean demo return | demo failure ends |".to_string(),
        "| --- | --- | --- | --- | --- |".to_string(),
    ];
    let mut pools = Vec::new();
    for (label, num, noise) in configs {
        let pl = pool(&mut ex, *num, *noise, 13)?;
        let fails: usize = pl.tasks.iter().map(|t| t.data.failure_ends).sum();
        lines.push(format!(
            "| {label} | {} | {} | {:.0} | {fails} |",
            pl.tasks.len(),
            pl.pairs(),
            pl.mean_return()
        ));
        pools.push((label.clone(), pl));
    }
    let mut runs = Vec::new();
    for seed in seeds(o, 1, 2) {
        for (label, pl) in &pools {
            runs.push(PlannedRun {
                label: label.clone(),
                learner: Learner::ReptileGail {
                    cfg: rg_cfg(o.quick),
                    pool: pl.clone(),
                },
                seed,
                steps,
                eval: eval.clone(),
            });
        }
    }
    Ok(Plan {
        name,
        runs,
        lines,
        merge: Merge::Demos { steps },
    })
}

fn demo_merge(
    p: &Plan,
    steps: u64,
    o: &Options,
    runs: &[RunRecord],
) -> Result<Report, ExperimentError> {
    let name = p.name;
    let mut r = Report {
        name: name.into(),
        lines: p.lines.clone(),
        ..Report::default()
    };
    write_curves(&o.out_dir.join(format!("{name}_runs.csv")), runs, &mut r)?;
    let (by_steps, _) = bands(runs, steps);
    bands_csv(
        &o.out_dir.join(format!("{name}_steps.csv")),
        "env_steps",
        &by_steps,
        &mut r,
    )?;
    png(o, name, CurveX::Steps, &mut r)?;
    r.lines.push(String::new());
    let s = summary(runs, &mut r);
    let best = s.iter().map(|v| v.2).fold(f64::MIN, f64::max);
    let start = s.iter().map(|v| v.1).fold(f64::MAX, f64::min);
    r.check(
        format!("learning happened with the best demonstrations ({best:.0} > 2 × {start:.0})"),
        best > 2.0 * start,
    );
    Ok(r)
}

fn fig13_plan(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Plan, ExperimentError> {
    let nums: &[usize] = if o.quick { &[2, 40] } else { &[2, 10, 40, 100] };
    let configs: Vec<(String, usize, f64)> = nums
        .iter()
        .map(|&n| (format!("{n} trajectories"), n, 0.0))
        .collect();
    demo_plan(o, log, "fig13", &configs)
}

fn fig14_plan(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Plan, ExperimentError> {
    let noises: &[f64] = if o.quick {
        &[0.0, 1.0]
    } else {
        &[0.0, 0.3, 0.6, 1.0]
    };
    let configs: Vec<(String, usize, f64)> = noises
        .iter()
        .map(|&s| (format!("action noise σ = {s}"), 100, s))
        .collect();
    demo_plan(o, log, "fig14", &configs)
}

/// States visited and actions taken by `policy` over `episodes` episodes.
fn visit(policy: &mut MlpPolicy, episodes: usize) -> (Vec<Vec<f64>>, Vec<[f32; 2]>, f64) {
    let (pairs, out) = fly_demos(policy, &scenario(), CURVE_EVAL_SEED, episodes, 0.0, 0);
    let ret = out.iter().map(|o| o.ret).sum::<f64>() / out.len().max(1) as f64;
    (
        pairs.iter().map(|p| p.obs.to_vec()).collect(),
        pairs.iter().map(|p| p.a).collect(),
        ret,
    )
}

fn fig9(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Report, ExperimentError> {
    let mut r = Report {
        name: "fig9".into(),
        ..Report::default()
    };
    let (good_steps, poor_steps): (u64, u64) = if o.quick {
        (300_000, 20_000)
    } else {
        (3_000_000, 100_000)
    };
    let (mut ex, _) = expert(o, log)?;
    let pl = pool(&mut ex, 100, 0.0, 7)?;
    let l = Learner::ReptileGail {
        cfg: rg_cfg(o.quick),
        pool: pl,
    };
    let mut good = match o.policy.as_ref().filter(|p| p.exists()) {
        Some(p) => {
            log(&format!("well-trained policy: {}", p.display()));
            PolicyFile::load(p)?.policy()
        }
        None => {
            log(&format!(
                "training the well-trained policy: Reptile+GAIL, {good_steps} steps"
            ));
            train(&l, None, 1, good_steps, o.threads, None, &mut |_| {})?.policy()
        }
    };
    let mut poor = train(&l, None, 1, poor_steps, o.threads, None, &mut |_| {})?.policy();
    let episodes = if o.quick { 4 } else { 10 };
    let (gs, ga, gret) = visit(&mut good, episodes);
    let (ps, pa, pret) = visit(&mut poor, episodes);
    let all: Vec<Vec<f64>> = gs.iter().chain(&ps).cloned().collect();
    let (mean, axes, frac) = pca(&all, 2);
    let mut csv = Vec::new();
    for (name, states, acts, ret) in [("good", &gs, &ga, gret), ("poor", &ps, &pa, pret)] {
        // About 400 arrows per figure.
        let stride = (states.len() / 400).max(1);
        let mut pts = Vec::new();
        let mut arr = Vec::new();
        for (s, a) in states.iter().zip(acts.iter()).step_by(stride) {
            let p = project(s, &mean, &axes);
            pts.push((p[0], p[1]));
            arr.push((a[0] as f64, a[1] as f64));
            csv.push((
                name,
                Fixed::<5>(p[0]),
                Fixed::<5>(p[1]),
                Fixed::<4>(a[0].into()),
                Fixed::<4>(a[1].into()),
            ));
        }
        let coh = arrow_coherence(&pts, &arr, 8);
        r.lines.push(format!(
            "| {name} | {ret:.0} | {} | {coh:.3} |",
            states.len()
        ));
    }
    r.lines.insert(0, format!("| policy | mean return (default, seeds {CURVE_EVAL_SEED}..) | states | local arrow coherence (1 = parallel) |"));
    r.lines.insert(1, "| --- | --- | --- | --- |".into());
    r.lines.push(format!(
        "PCA of both policies' states together: PC 1 and PC 2 explain {:.0}% and {:.0}% of the variance",
        100.0 * frac[0],
        100.0 * frac.get(1).copied().unwrap_or(0.0)
    ));
    let header = ["policy", "pc1", "pc2", "a_rear", "a_front"];
    r.files.push(csvio::write(
        &o.out_dir.join(replot::PCA_CSV),
        &header,
        csv,
    )?);
    let variance = frac
        .iter()
        .enumerate()
        .map(|(i, f)| (i + 1, Fixed::<4>(*f)));
    r.files.push(csvio::write(
        &o.out_dir.join(replot::PCA_VARIANCE_CSV),
        &["component", "explained_variance"],
        variance,
    )?);
    r.files.extend(replot::pca(&o.out_dir)?);
    r.check(
        format!("the well-trained policy flies better than the poor one ({gret:.0} > {pret:.0})"),
        gret > pret,
    );
    Ok(r)
}

/// Options whose output directory lies under a regular file (so creating
/// it fails), with the OS error that gives; for the error-chain tests.
#[cfg(test)]
pub(crate) fn unwritable_output() -> (tempfile::TempDir, Options, String) {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let out_dir = file.join("results");
    let cause = std::fs::create_dir_all(&out_dir).unwrap_err().to_string();
    let o = Options {
        quick: true,
        seeds: None,
        out_dir,
        expert: dir.path().join("expert.json"),
        policy: None,
        threads: 1,
    };
    (dir, o, cause)
}

/// The chain as `metafly` prints it (`error: {:#}`) names `cause` once
/// and the output directory.
#[cfg(test)]
pub(crate) fn assert_cause_once(e: impl std::error::Error + Send + Sync + 'static, cause: &str) {
    let chain = format!("{:#}", anyhow::Error::new(e));
    assert_eq!(chain.matches(cause).count(), 1, "{chain}");
    assert!(chain.contains("a-file/results"), "{chain}");
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chain as `metafly` prints it (`error: {:#}`) names the OS error
    /// once.
    #[test]
    fn an_unwritable_output_prints_its_cause_once() {
        let (_dir, o, cause) = unwritable_output();
        let e = run("fig9", &o, &mut |_| {}).unwrap_err();
        assert!(matches!(e, ExperimentError::Io { .. }), "{e}");
        assert_cause_once(e, &cause);
    }

    #[test]
    fn run_records_round_trip_bit_for_bit() {
        let p = |i: usize, e: f64| CurvePoint {
            iteration: i,
            env_steps: 4096 * i as u64,
            episodes: 17 * i as u64,
            train_return: 0.1 + i as f64 / 3.0,
            train_failure: f64::NAN,
            eval_return: e,
            eval_failure: -0.0,
            d_policy: f64::INFINITY,
            d_expert: 1e-300,
            gail_reward: f64::NAN,
        };
        let r = RunRecord {
            label: "Reptile+GAIL without line 10".into(),
            seed: u64::MAX,
            env_steps: 200_704,
            episodes: 913,
            curve: vec![p(0, 123.456), p(1, f64::NAN), p(2, -7.0e12)],
        };
        let back = RunRecord::decode(&r.encode()).unwrap();
        assert_eq!(back.label, r.label);
        assert_eq!(
            (back.seed, back.env_steps, back.episodes),
            (r.seed, r.env_steps, r.episodes)
        );
        let bits = |r: &RunRecord| -> Vec<u64> {
            r.curve
                .iter()
                .flat_map(|p| {
                    [
                        p.iteration as u64,
                        p.env_steps,
                        p.episodes,
                        p.train_return.to_bits(),
                        p.train_failure.to_bits(),
                        p.eval_return.to_bits(),
                        p.eval_failure.to_bits(),
                        p.d_policy.to_bits(),
                        p.d_expert.to_bits(),
                        p.gail_reward.to_bits(),
                    ]
                })
                .collect()
        };
        assert_eq!(bits(&back), bits(&r));
        assert!(RunRecord::decode("nonsense").is_err());
        let truncated: String = r
            .encode()
            .lines()
            .take(4)
            .map(|l| format!("{l}\n"))
            .collect();
        assert!(RunRecord::decode(&truncated).is_err());
    }

    #[test]
    fn only_the_sweepable_experiments_split_into_runs() {
        let o = Options {
            quick: true,
            seeds: None,
            out_dir: std::env::temp_dir(),
            expert: PathBuf::from("does-not-matter.json"),
            policy: None,
            threads: 1,
        };
        for name in ["fig9", "fig10", "nope"] {
            let e = plan(name, &o, &mut |_| {}).unwrap_err();
            assert!(matches!(e, ExperimentError::NotSweepable(_)), "{e}");
            assert!(
                e.to_string()
                    .ends_with("(sweepable: fig11, fig12, table3, fig13, fig14)"),
                "{e}"
            );
        }
    }

    /// What a sweep does (plan, every run on its own with its record sent
    /// as text, merge) writes the same bytes and report as the serial
    /// `run`. Table 3 and Fig. 13 stand for the merges that the Python
    /// package's Ray test of fig11 does not reach; fig14 is Fig. 13's plan
    /// and merge with other demonstrations, left out to keep the test short.
    #[test]
    fn planned_runs_merge_into_the_serial_files() {
        let dir = tempfile::tempdir().unwrap();
        let opts = |sub: &str| Options {
            quick: true,
            seeds: None,
            out_dir: dir.path().join(sub),
            expert: Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/expert.json"),
            policy: None,
            threads: 1,
        };
        let (serial, swept) = (opts("serial"), opts("swept"));
        for name in ["table3", "fig13"] {
            let want = run(name, &serial, &mut |_| {}).unwrap();
            let specs = plan(name, &swept, &mut |_| {}).unwrap();
            assert!(specs.len() >= 2, "{name}: {specs:?}");
            let records: Vec<RunRecord> = specs
                .iter()
                .map(|s| {
                    let r = run_planned(name, &swept, s.index, &mut |_| {}).unwrap();
                    assert_eq!((&r.label, r.seed), (&s.label, s.seed));
                    RunRecord::decode(&r.encode()).unwrap()
                })
                .collect();
            assert!(matches!(
                run_planned(name, &swept, specs.len(), &mut |_| {}),
                Err(ExperimentError::NoSuchRun { .. })
            ));
            let got = merge(name, &swept, &records, &mut |_| {}).unwrap();
            assert_eq!(got.lines, want.lines, "{name}");
            assert_eq!(got.checks, want.checks, "{name}");
            assert!(!want.files.is_empty());
            assert_eq!(got.files.len(), want.files.len(), "{name}");
            for (g, w) in got.files.iter().zip(&want.files) {
                assert_eq!(g.file_name(), w.file_name(), "{name}");
                let (gb, wb) = (std::fs::read(g).unwrap(), std::fs::read(w).unwrap());
                assert!(
                    gb == wb,
                    "{name}: {} differs from the serial run",
                    g.display()
                );
            }
        }
    }
}
