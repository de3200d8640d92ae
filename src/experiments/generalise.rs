//! `metafly experiment generalise`: how the shipped meta-policy holds up
//! when the drone changes, unadapted and after on-site adaptation, over
//! several training seeds of its recipe (issue 11).
//!
//! For each training seed `s` (1 … N; seed 1 is `policies/meta.json`'s
//! command) the recipe `policies/recipes/meta.toml` is trained
//! ([`super::meta_recipe::train_meta`]; cached under `target/generalise/`
//! per recipe and seed), then on each scenario of
//! [`SCENARIOS`] (the default task, the five changed ones and two outside
//! the training ranges):
//!
//! * the policy is evaluated unadapted on the evaluation episodes
//!   1000 … 1199, which no training, demonstration or adaptation flew;
//! * it is adapted by one [`Session`] of 5 inner steps with identification
//!   on ([`crate::learn::adapt::Adapter`]'s defaults; 720 env steps = 12 s
//!   of flight per step, AUTO demonstrations on demo seeds, as `metafly
//!   adapt` runs it), and after K = 1, 3 and 5 steps the file `metafly adapt
//!   --steps K` would save (the adapted network, guarded by the vehicle
//!   identified from the flight so far) flies the evaluation episodes as
//!   `metafly fly` flies it (`K = k`), and its network alone
//!   (`K = k, network alone`);
//! * **keep-the-better** ([`choose`]) decides between the unadapted and the
//!   K = 5 file, each flown as saved, on 10 validation flights (seeds
//!   7000 …), as `metafly adapt` does; that file's evaluation is the
//!   `K = 5 kept` row.
//!
//! AUTO (the model-based controller on the true dynamics) and the PPO
//! expert (`policies/expert.json`) are evaluated on the same episodes.
//! Every row reports the mean return as a percentage of AUTO's, the
//! failure rate and, where `docs/results/recoverable_<scenario>.csv` labels
//! the episodes, the excess failure rate (failures on survivable throws per
//! labelled episode, [`super::recoverable::excess`]). Intervals are 95 %:
//! over training seeds for the meta-policy rows (Student t), over episodes
//! for AUTO and the expert (t for the return, Wilson for the rates).

use std::path::{Path, PathBuf};

use super::adapt::{
    auto_demos, AdaptExperimentError, CHOOSE_EPISODES, CHOOSE_SEED, DEMO_EPISODES, EVAL_SEED,
    FLIGHT_STEPS_PER_INNER,
};
use super::csvio::{self, CsvError, Fixed};
use super::figures::{Options, Report};
use super::meta_recipe::{train_meta, MetaRecipe, Net, RecipeError};
use super::plot::PlotError;
use super::recoverable::{excess, labels_path, LabelSet};
use super::replot::{self, ReplotError};
use super::stats::{mean_ci, wilson};
use crate::control::guarded::{flier, GuardChoice};
use crate::learn::adapt::{choose, drive_offline, AdaptConfig, Choice, Session, SessionConfig};
use crate::learn::demos::Demonstrator;
use crate::learn::eval::{evaluate, evaluate_demonstrator, EpisodeOutcome, EvalSummary};
use crate::learn::meta::demo_seed_base;
use crate::policy::{PolicyFile, PolicyFileError, Provenance};
use crate::sim::scenario::{Scenario, ScenarioError};

/// The scenarios: default, the five changed ones inside the training
/// ranges, and two outside them (mass × 1.6, motor lag 150 ms).
pub const SCENARIOS: [&str; 8] = [
    "default",
    "heavy",
    "weak-rear-motor",
    "windy",
    "laggy",
    "randomized",
    "very-heavy",
    "very-laggy",
];

/// Inner steps after which the adapted policy is evaluated.
pub const K: [u32; 3] = [1, 3, 5];

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum GeneraliseError {
    /// Writing an output failed.
    #[error("writing {path}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The recipe did not load or train.
    #[error(transparent)]
    Recipe(#[from] RecipeError),
    /// A policy file could not be read or written.
    #[error(transparent)]
    Policy(#[from] PolicyFileError),
    /// A shipped scenario did not load.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Adaptation refused its inputs.
    #[error(transparent)]
    Adapt(#[from] AdaptExperimentError),
    /// The figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// A CSV file could not be written.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// A figure could not be drawn from its CSV file.
    #[error(transparent)]
    Replot(#[from] ReplotError),
}

fn io_err(path: &Path, source: std::io::Error) -> GeneraliseError {
    GeneraliseError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// One evaluation: what the CSV holds per (scenario, method, seed).
#[derive(Clone, Debug)]
struct Row {
    scenario: String,
    method: String,
    train_seed: u64,
    eval: EvalSummary,
    returns: Vec<f64>,
    failures: usize,
    /// (excess failures, labelled episodes), with labels.
    excess: Option<(usize, usize)>,
    auto_mean: f64,
}

impl Row {
    fn pct(&self) -> f64 {
        100.0 * self.eval.mean_return / self.auto_mean
    }
    fn excess_rate(&self) -> Option<f64> {
        self.excess
            .and_then(|(f, n)| (n > 0).then(|| 100.0 * f as f64 / n as f64))
    }
}

/// The labels of `scenario` under `dir`, if cached.
fn labels(dir: &Path, scenario: &str) -> Option<LabelSet> {
    let p = labels_path(dir, scenario);
    p.exists().then(|| LabelSet::read(&p).ok()).flatten()
}

fn row(
    scenario: &str,
    method: &str,
    train_seed: u64,
    (eval, outcomes): (EvalSummary, Vec<EpisodeOutcome>),
    labels: Option<&LabelSet>,
    auto_mean: f64,
) -> Row {
    let pairs: Vec<(u64, bool)> = outcomes
        .iter()
        .map(|o| (o.seed, o.failure.is_some()))
        .collect();
    Row {
        scenario: scenario.into(),
        method: method.into(),
        train_seed,
        returns: outcomes.iter().map(|o| o.ret).collect(),
        failures: pairs.iter().filter(|p| p.1).count(),
        excess: labels.map(|l| {
            let e = excess(&pairs, l);
            (e.excess_failures, e.labelled_episodes)
        }),
        eval,
        auto_mean,
    }
}

/// The file's network alone.
fn eval_file(f: &PolicyFile, sc: &Scenario, n: usize) -> (EvalSummary, Vec<EpisodeOutcome>) {
    evaluate(&mut f.policy(), |s| sc.episode_params(s), EVAL_SEED, n)
}

/// The file as `metafly fly` flies it: guarded by the model it carries.
fn eval_flown(f: &PolicyFile, sc: &Scenario, n: usize) -> (EvalSummary, Vec<EpisodeOutcome>) {
    evaluate(
        &mut *flier(f, GuardChoice::FromFile),
        |s| sc.episode_params(s),
        EVAL_SEED,
        n,
    )
}

/// A small FNV-1a hash naming the recipe's content in cached files.
fn fnv(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The meta-policy of training seed `seed`: the cached file when its key
/// (recipe content and budgets, seed) matches, else trained and cached.
fn meta_policy(
    recipe: &MetaRecipe,
    seed: u64,
    cache: &Path,
    threads: usize,
    log: &mut dyn FnMut(&str),
) -> Result<PolicyFile, GeneraliseError> {
    let text = std::fs::read_to_string(&recipe.path).map_err(|e| io_err(&recipe.path, e))?;
    let key = format!(
        "recipe fnv {:016x}, budgets {} + {} steps, {} demo tasks, seed {seed}\n",
        fnv(&text),
        recipe.distill_steps,
        recipe.meta_steps,
        recipe.demo_tasks
    );
    let path = cache.join(format!("meta-seed{seed}.json"));
    let key_path = cache.join(format!("meta-seed{seed}.key"));
    if std::fs::read_to_string(&key_path).is_ok_and(|k| k == key) {
        if let Ok(f) = PolicyFile::load(&path) {
            log(&format!("seed {seed}: reusing {}", path.display()));
            return Ok(f);
        }
    }
    let t0 = std::time::Instant::now();
    let t = train_meta(recipe, seed, threads, log)?;
    let Net {
        model,
        params,
        normaliser,
        history,
        env_steps,
    } = t.meta;
    let f = PolicyFile::with_history(
        model,
        params,
        normaliser,
        history,
        Provenance {
            command_line: vec![
                "metafly experiment generalise".into(),
                format!("--recipe {}", recipe.path.display()),
            ],
            seed,
            code_revision: env!("METAFLY_GIT_REV").into(),
            env_steps: env_steps + t.student.env_steps,
            wall_time_s: t0.elapsed().as_secs_f64(),
            evaluation: None,
        },
    )?;
    std::fs::create_dir_all(cache).map_err(|e| io_err(cache, e))?;
    f.save_atomic(&path)?;
    std::fs::write(&key_path, key).map_err(|e| io_err(&key_path, e))?;
    Ok(f)
}

/// Runs the experiment: `o.seeds` training seeds (default 5; `--quick`: 1
/// seed of a 1/200 recipe on two scenarios, 20 episodes).
pub fn run(
    o: &Options,
    recipe_path: &Path,
    log: &mut dyn FnMut(&str),
) -> Result<Report, GeneraliseError> {
    std::fs::create_dir_all(&o.out_dir).map_err(|e| io_err(&o.out_dir, e))?;
    let mut recipe = MetaRecipe::load(recipe_path)?;
    if o.quick {
        recipe = recipe.scaled_down(200);
    }
    let seeds = o.seeds.unwrap_or(if o.quick { 1 } else { 5 }) as u64;
    let n = if o.quick { 20 } else { 200 };
    let scenarios: Vec<&str> = if o.quick {
        vec!["default", "laggy"]
    } else {
        SCENARIOS.to_vec()
    };
    let cache = PathBuf::from(if o.quick {
        "target/generalise-quick"
    } else {
        "target/generalise"
    });
    let label_dir = Path::new("docs/results");
    let expert = PolicyFile::load(&o.expert)?;
    let metas: Vec<PolicyFile> = (1..=seeds)
        .map(|s| meta_policy(&recipe, s, &cache, o.threads, log))
        .collect::<Result<_, _>>()?;
    let cfg = AdaptConfig::default();
    let mut rows = Vec::new();
    for name in &scenarios {
        let sc = Scenario::shipped(name)?;
        let lab = labels(label_dir, name);
        let auto = evaluate_demonstrator(&mut Demonstrator::Auto, &sc, EVAL_SEED, n);
        let am = auto.0.mean_return;
        rows.push(row(name, "AUTO", 0, auto, lab.as_ref(), am));
        rows.push(row(
            name,
            "PPO expert",
            0,
            eval_file(&expert, &sc, n),
            lab.as_ref(),
            am,
        ));
        for (i, meta) in metas.iter().enumerate() {
            let s = i as u64 + 1;
            rows.push(row(
                name,
                "K = 0",
                s,
                eval_file(meta, &sc, n),
                lab.as_ref(),
                am,
            ));
            let demos = auto_demos(&sc, demo_seed_base(s), DEMO_EPISODES);
            let snapshots = adapt_snapshots(meta, &demos, &sc, &cfg, s, log)?;
            for (k, f) in &snapshots {
                rows.push(row(
                    name,
                    &format!("K = {k}"),
                    s,
                    eval_flown(f, &sc, n),
                    lab.as_ref(),
                    am,
                ));
                rows.push(row(
                    name,
                    &format!("K = {k}, network alone"),
                    s,
                    eval_file(f, &sc, n),
                    lab.as_ref(),
                    am,
                ));
            }
            let adapted = &snapshots.last().expect("K is not empty").1;
            let choice_eval = |f: &PolicyFile| {
                evaluate(
                    &mut *flier(f, GuardChoice::FromFile),
                    |q| sc.episode_params(q),
                    CHOOSE_SEED,
                    CHOOSE_EPISODES,
                )
                .0
            };
            let kept = match choose(&choice_eval(meta), &choice_eval(adapted)) {
                Choice::Adapted => adapted,
                Choice::Original => meta,
            };
            rows.push(row(
                name,
                "K = 5 kept",
                s,
                eval_flown(kept, &sc, n),
                lab.as_ref(),
                am,
            ));
        }
        log(&format!("{name}: done"));
    }
    write_outputs(o, &rows, seeds, n, &recipe)
}

/// The files `metafly adapt --steps k` saves for each k of [`K`]: one
/// session of `max K` inner steps with identification on, its adapted
/// network after step k guarded by what the flight up to k identified
/// (unguarded where the identification was refused).
fn adapt_snapshots(
    meta: &PolicyFile,
    demos: &crate::learn::demos::Demos,
    sc: &Scenario,
    cfg: &AdaptConfig,
    seed: u64,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<(u32, PolicyFile)>, GeneraliseError> {
    let last = *K.last().expect("K is not empty");
    let c = AdaptConfig {
        steps: last,
        ..cfg.clone()
    };
    let scfg = SessionConfig {
        steps_per_inner: FLIGHT_STEPS_PER_INNER,
        eval_flights: 0,
        seed,
        identify: true,
    };
    let mut session = Session::new(meta, demos, c, scfg).map_err(AdaptExperimentError::from)?;
    let mut out = Vec::new();
    drive_offline(&mut session, sc, EVAL_SEED, |r, s| {
        if r.rolled_back {
            log(&format!(
                "{} seed {seed} step {}: rolled back ({:?})",
                sc.name, r.step, r.rollback_reason
            ));
        }
        if K.contains(&r.step) {
            // After its last step the session has identified already.
            if r.step < last {
                s.identify_now();
            }
            if let Some(Err(e)) = s.identified() {
                log(&format!("{} seed {seed} K = {}: {e}", sc.name, r.step));
            }
            out.push((r.step, s.adapted_policy().clone()));
        }
    })
    .map_err(AdaptExperimentError::from)?;
    Ok(out)
}

/// (mean, lo, hi) of a row group's % of AUTO, failure and excess rates.
type Cell = [(f64, f64, f64); 3];

fn summarise(group: &[&Row]) -> Cell {
    if group.len() == 1 {
        // One evaluation: intervals over its episodes.
        let r = group[0];
        let (m, lo, hi) = mean_ci(&r.returns);
        let pct = |v: f64| 100.0 * v / r.auto_mean;
        let n = r.returns.len();
        let (flo, fhi) = wilson(r.failures, n);
        let ex = match r.excess {
            Some((f, l)) if l > 0 => {
                let (a, b) = wilson(f, l);
                (100.0 * f as f64 / l as f64, 100.0 * a, 100.0 * b)
            }
            _ => (f64::NAN, f64::NAN, f64::NAN),
        };
        return [
            (pct(m), pct(lo), pct(hi)),
            (
                100.0 * r.failures as f64 / n.max(1) as f64,
                100.0 * flo,
                100.0 * fhi,
            ),
            ex,
        ];
    }
    let pcts: Vec<f64> = group.iter().map(|r| r.pct()).collect();
    let fails: Vec<f64> = group.iter().map(|r| 100.0 * r.eval.failure_rate).collect();
    let ex: Vec<f64> = group
        .iter()
        .map(|r| r.excess_rate().unwrap_or(f64::NAN))
        .collect();
    [mean_ci(&pcts), mean_ci(&fails), mean_ci(&ex)]
}

const METHODS: [&str; 10] = [
    "AUTO",
    "PPO expert",
    "K = 0",
    "K = 1, network alone",
    "K = 3, network alone",
    "K = 5, network alone",
    "K = 1",
    "K = 3",
    "K = 5",
    "K = 5 kept",
];

fn write_outputs(
    o: &Options,
    rows: &[Row],
    seeds: u64,
    n: usize,
    recipe: &MetaRecipe,
) -> Result<Report, GeneraliseError> {
    let rev = env!("METAFLY_GIT_REV");
    let csv = o.out_dir.join("generalise.csv");
    let recipe_path = recipe.path.display().to_string();
    let records = rows.iter().map(|r| {
        let (ef, le, er) = match r.excess {
            Some((f, l)) => (
                f.to_string(),
                l.to_string(),
                r.excess_rate()
                    .map_or(String::new(), |v| format!("{:.4}", v / 100.0)),
            ),
            None => (String::new(), String::new(), String::new()),
        };
        (
            &r.scenario,
            &r.method,
            r.train_seed,
            r.eval.episodes,
            Fixed::<3>(r.eval.mean_return),
            Fixed::<3>(r.pct()),
            Fixed::<4>(r.eval.failure_rate),
            [ef, le, er],
            rev,
            &recipe_path,
        )
    });
    let mut report = Report {
        name: "generalise".into(),
        files: vec![csvio::write(&csv, &replot::GENERALISE_HEADER, records)?],
        ..Report::default()
    };
    let fmt = |c: (f64, f64, f64)| {
        if c.0.is_finite() {
            format!("{:.1} [{:.1}, {:.1}]", c.0, c.1, c.2)
        } else {
            "n/a".into()
        }
    };
    report.lines.push(format!(
        "{seeds} training seed(s) of {}; evaluation episodes {EVAL_SEED}..{}; 95 % intervals",
        recipe.path.display(),
        EVAL_SEED + n as u64 - 1
    ));
    report.lines.push(
        "| scenario | method | return, % of AUTO | failures, % | excess failures, % |".into(),
    );
    report.lines.push("| --- | --- | --- | --- | --- |".into());
    let scenarios: Vec<String> = {
        let mut v: Vec<String> = Vec::new();
        for r in rows {
            if !v.contains(&r.scenario) {
                v.push(r.scenario.clone());
            }
        }
        v
    };
    for sc in &scenarios {
        for m in METHODS {
            let group: Vec<&Row> = rows
                .iter()
                .filter(|r| &r.scenario == sc && r.method == m)
                .collect();
            if group.is_empty() {
                continue;
            }
            let c = summarise(&group);
            report.lines.push(format!(
                "| {sc} | {m} | {} | {} | {} |",
                fmt(c[0]),
                fmt(c[1]),
                fmt(c[2])
            ));
        }
    }
    report.files.extend(replot::generalise(&o.out_dir)?);
    let finite = rows
        .iter()
        .all(|r| r.eval.mean_return.is_finite() && r.eval.failure_rate.is_finite());
    report.check(
        format!("every evaluation is finite ({} rows)", rows.len()),
        finite,
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshots_are_the_files_adapt_saves_at_each_k() {
        let meta = PolicyFile::load("policies/meta.json").unwrap();
        let sc = Scenario::shipped("heavy").unwrap();
        let demos = auto_demos(&sc, demo_seed_base(1), DEMO_EPISODES);
        let mut lines = Vec::new();
        let snaps = adapt_snapshots(&meta, &demos, &sc, &AdaptConfig::default(), 1, &mut |l| {
            lines.push(l.to_string())
        })
        .unwrap();
        assert_eq!(snaps.iter().map(|s| s.0).collect::<Vec<_>>(), K.to_vec());
        for (k, f) in &snaps {
            // 12 s of heavy flight identify it: every file is guarded, by a
            // vehicle with less thrust per unit mass than the nominal one
            // (heavy: 1 / 1.3).
            let g = f
                .guard()
                .unwrap_or_else(|| panic!("K = {k} unguarded: {lines:?}"));
            let d = &g.dynamics;
            for m in 0..2 {
                let per_mass = d.motor_gain[m] / d.mass_scale;
                assert!((0.7..0.85).contains(&per_mass), "K = {k}: {d:?}");
            }
            assert_eq!(f.history(), meta.history());
        }
        assert_ne!(
            snaps[0].1.to_json(),
            snaps[2].1.to_json(),
            "K = 5 moved on from K = 1"
        );
        assert!(meta.guard().is_none());
    }
}
