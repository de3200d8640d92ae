//! `metafly experiment adapt`: the held-out evaluation of on-site
//! adaptation (issue 6) in the in-process SITL core.
//!
//! For each held-out scenario (`heavy`, `weak-rear-motor`, `windy`,
//! `laggy`; `--quick`: `windy` only) and each seed:
//!
//! * the **expert** is the AUTO controller on the scenario's true dynamics
//!   ([`ObsPilot`](crate::control::ObsPilot), reset per episode); its demos are
//!   [`DEMO_EPISODES`] episodes on demo seeds ([`demo_seed_base`]);
//! * the **meta-policy** (`--policy`, default `policies/meta-default.json`, the memoryless paper reproduction whose figures `docs/adaptation.md` reports; the shipped history policy is measured by `experiment generalise`) is
//!   evaluated unadapted and after K = 1, 3, 5 inner steps of
//!   [`Adapter`](crate::learn::adapt::Adapter) with [`AdaptConfig::default`], each step flying
//!   [`FLIGHT_STEPS_PER_INNER`] env steps (12 s at 60 Hz: 60 s over K = 5)
//!   on adaptation seeds ([`adapt_episode_base`]);
//! * **keep-the-better**: [`choose`] between the unadapted and the K = 5
//!   policy on [`CHOOSE_EPISODES`] validation flights (seeds 7000 + …);
//! * baselines on the same flight budget (5 × 720 env steps): PPO
//!   fine-tuning of the PPO expert (`--expert`, default
//!   `policies/expert.json`) on the env reward, GAIL from a random init on
//!   the same demos, and the PPO expert itself.
//!
//! Every policy is scored on the same evaluation episodes 1000.. of the
//! scenario, which no adaptation, demo or choice ever flew, as the
//! percentage of AUTO's mean return on them. CSV rows are per seed; the
//! table gives means and 95 % confidence intervals over seeds.

use std::path::PathBuf;

use super::csvio::{self, CsvError, Fixed};
use super::figures::{Check, Options, Report};
use super::plot::PlotError;
use super::replot::{self, ReplotError};
use super::stats::mean_ci;
use crate::learn::adapt::{
    adapt_episode_base, choose, drive_offline, AdaptConfig, AdaptError, Choice, Session,
    SessionConfig, Trainable,
};
use crate::learn::demos::{DemoHeader, Demonstrator, Demos};
use crate::learn::eval::{evaluate_demonstrator, run_episode, EvalSummary};
use crate::learn::gail::{Discriminator, ExpertData, Gail, GailConfig, GailError};
use crate::learn::meta::{demo_seed_base, fly_demos_by};
use crate::learn::ppo::{Ppo, PpoConfig};
use crate::learn::reptile::ReptileConfig;
use crate::learn::seeds;
use crate::policy::{MlpPolicy, Policy, PolicyFile, PolicyFileError};
use crate::sim::env::{python_draws, Env};
use crate::sim::scenario::{Scenario, ScenarioError};
use crate::sim::vec_env::VecEnv;

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum AdaptExperimentError {
    /// Writing an output failed; `source` says why (not repeated in the
    /// message, so a printed chain names it once).
    #[error("writing {path}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A policy file could not be read.
    #[error(transparent)]
    Policy(#[from] PolicyFileError),
    /// A shipped scenario did not load.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Adaptation refused its inputs or diverged.
    #[error(transparent)]
    Adapt(#[from] AdaptError),
    /// The GAIL baseline refused its inputs.
    #[error(transparent)]
    Gail(#[from] GailError),
    /// The figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// A CSV file could not be written.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// The figure could not be drawn from its CSV file.
    #[error(transparent)]
    Replot(#[from] ReplotError),
}

fn io_err(path: &std::path::Path, source: std::io::Error) -> AdaptExperimentError {
    AdaptExperimentError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The held-out scenarios.
pub const SCENARIOS: [&str; 4] = ["heavy", "weak-rear-motor", "windy", "laggy"];
/// AUTO episodes demonstrated per seed (≈ 2000 pairs, 33 s of flight).
pub const DEMO_EPISODES: usize = 4;
/// Env steps flown per inner step (12 s at 60 Hz).
pub const FLIGHT_STEPS_PER_INNER: usize = 720;
/// Validation flights of the keep-the-better choice.
pub const CHOOSE_EPISODES: usize = 10;
/// First evaluation episode seed.
pub const EVAL_SEED: u64 = seeds::EVALUATION_SEED;
/// First validation seed of the keep-the-better choice.
pub const CHOOSE_SEED: u64 = seeds::CHOOSE_SEED;
/// First episode seed of the validation block on which the adaptation
/// defaults were chosen ([`validate`]), disjoint from the evaluation
/// episodes, so the reported figures are not a selection.
pub const VALIDATION_SEED: u64 = seeds::VALIDATION_SEED;

/// `episodes` AUTO demonstrations on `scenario` from episode seed `first`
/// (the pilot reset per episode, as the SITL's AUTO starts each flight).
pub fn auto_demos(scenario: &Scenario, first: u64, episodes: usize) -> Demos {
    let (pairs, _) = fly_demos_by(&mut Demonstrator::Auto, scenario, first, episodes, 0.0, 0);
    Demos {
        header: DemoHeader::new(
            format!("auto on scenario {}", scenario.name),
            format!("experiments::adapt::auto_demos(first seed {first}, {episodes} episodes)"),
        ),
        pairs,
    }
}

/// Deterministic evaluation on episodes `seed..seed + n` of `scenario`;
/// `reset` runs before each episode.
pub fn evaluate_on(
    policy: &mut dyn Policy,
    scenario: &Scenario,
    seed: u64,
    n: usize,
    mut reset: impl FnMut(&mut dyn Policy),
) -> EvalSummary {
    let mut env = Env::new(scenario.params);
    let out: Vec<_> = (0..n as u64)
        .map(|i| {
            let s = seed + i;
            let p = scenario.episode_params(s);
            reset(policy);
            run_episode(policy, &mut env, p, python_draws(s, &p.mdp), s)
        })
        .collect();
    EvalSummary::from_outcomes(&out)
}

fn evaluate_auto(scenario: &Scenario, seed: u64, n: usize) -> EvalSummary {
    evaluate_demonstrator(&mut Demonstrator::Auto, scenario, seed, n).0
}

/// One CSV row.
#[derive(Clone, Debug)]
struct Row {
    scenario: String,
    method: String,
    seed: u64,
    k: u32,
    flight_steps: usize,
    demo_pairs: usize,
    eval: EvalSummary,
    pct: f64,
    compute_s: f64,
}

/// The PPO fine-tuning baseline's configuration: 5 iterations of 4 envs ×
/// 180 steps = the adaptation's 3600 env steps, Table 2's learning rate.
fn finetune_config(hidden: Vec<usize>, activation: crate::nn::Activation) -> PpoConfig {
    PpoConfig {
        n_envs: 4,
        n_steps: FLIGHT_STEPS_PER_INNER / 4,
        hidden,
        activation,
        threads: 1,
        ..ReptileConfig::inner_ppo()
    }
}

/// Adapts `meta` to `sc` on `demos` with `cfg` (seeded as
/// [`crate::learn::adapt::adapt_offline`]), evaluating on the evaluation
/// episodes after each inner step in `eval_at` (and after the last);
/// returns the final policy and (K, evaluation, cumulative inner-step
/// compute in s) per evaluation.
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
pub fn adapt_and_evaluate(
    meta: &PolicyFile,
    demos: &Demos,
    sc: &Scenario,
    cfg: &AdaptConfig,
    seed: u64,
    eval_seed: u64,
    n_eval: usize,
    eval_at: &[u32],
    log: &mut dyn FnMut(&str),
) -> Result<(PolicyFile, Vec<(u32, EvalSummary, f64)>), AdaptExperimentError> {
    let session_cfg = SessionConfig {
        steps_per_inner: FLIGHT_STEPS_PER_INNER,
        eval_flights: 0,
        seed,
        // What this experiment measures is the network's adaptation; the
        // guard is measured by `experiment identify`.
        identify: false,
    };
    let mut session = Session::new(meta, demos, cfg.clone(), session_cfg)?;
    let mut out = Vec::new();
    drive_offline(&mut session, sc, eval_seed, |r, s| {
        if r.rolled_back {
            log(&format!(
                "{} seed {seed} step {}: rolled back ({:?})",
                sc.name, r.step, r.rollback_reason
            ));
        }
        if eval_at.contains(&r.step) || r.step == cfg.steps {
            let compute = s.compute_s();
            let e = evaluate_on(
                &mut s.adapted_policy().policy(),
                sc,
                eval_seed,
                n_eval,
                |_| {},
            );
            out.push((r.step, e, compute));
        }
    })?;
    Ok((session.finish().adapted, out))
}

/// K = 5 of `cfg` with `demo_episodes` AUTO demo episodes per seed, scored
/// on the validation block [`VALIDATION_SEED`].. (never the evaluation
/// episodes): per scenario of [`SCENARIOS`], the mean % of AUTO's return
/// and the mean failure rate (%) over `seeds`. This is what configurations
/// are chosen on.
pub fn validate(
    meta: &PolicyFile,
    cfg: &AdaptConfig,
    demo_episodes: usize,
    seeds: u64,
    n_eval: usize,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<(f64, f64)>, AdaptExperimentError> {
    let mut out = Vec::new();
    for name in SCENARIOS {
        let sc = Scenario::shipped(name)?;
        let auto = evaluate_auto(&sc, VALIDATION_SEED, n_eval);
        let (mut p, mut f) = (Vec::new(), Vec::new());
        for seed in 0..seeds {
            let demos = auto_demos(&sc, demo_seed_base(seed), demo_episodes);
            let (_, ev) = adapt_and_evaluate(
                meta,
                &demos,
                &sc,
                cfg,
                seed,
                VALIDATION_SEED,
                n_eval,
                &[],
                log,
            )?;
            let (_, e, _) = ev.last().cloned().expect("K >= 1 evaluates once");
            p.push(100.0 * e.mean_return / auto.mean_return);
            f.push(100.0 * e.failure_rate);
        }
        out.push((mean_ci(&p).0, mean_ci(&f).0));
    }
    Ok(out)
}

/// The alternatives measured against the default (name, configuration).
pub fn alternatives() -> Vec<(&'static str, AdaptConfig)> {
    let d = AdaptConfig::default;
    vec![
        ("default", d()),
        (
            "all actor weights",
            AdaptConfig {
                trainable: Trainable::All,
                ..d()
            },
        ),
        (
            "output layer",
            AdaptConfig {
                trainable: Trainable::LastLayer,
                ..d()
            },
        ),
        (
            "output biases only",
            AdaptConfig {
                trainable: Trainable::OutputBias,
                ..d()
            },
        ),
        (
            "all biases",
            AdaptConfig {
                trainable: Trainable::Biases,
                ..d()
            },
        ),
        (
            "plain squared-error BC",
            AdaptConfig {
                bc_huber: 0.0,
                ..d()
            },
        ),
        (
            "bc_steps 200",
            AdaptConfig {
                bc_steps: 200,
                ..d()
            },
        ),
        (
            "no BC (GAIL + PPO only)",
            AdaptConfig {
                bc_steps: 0,
                bc_weight: 0.0,
                ..d()
            },
        ),
        (
            "no PPO (discriminator + BC only)",
            AdaptConfig {
                ppo_epochs: 0,
                ..d()
            },
        ),
        (
            "all actor weights, lr 3e-5",
            AdaptConfig {
                trainable: Trainable::All,
                bc_lr: 3e-5,
                policy_lr: 3e-5,
                ..d()
            },
        ),
        (
            "all actor weights + proximal L2 1.0 to the meta-parameters",
            AdaptConfig {
                trainable: Trainable::All,
                prox_l2: 1.0,
                ..d()
            },
        ),
        (
            "other actor weights at 0.03x the biases' step",
            AdaptConfig {
                other_lr_scale: 0.03,
                ..d()
            },
        ),
        (
            "recovery demo pairs (t < 60) drawn 3x as often in BC",
            AdaptConfig {
                bc_early_steps: 60,
                bc_early_weight: 3.0,
                ..d()
            },
        ),
        ("bc_lr 1e-3", AdaptConfig { bc_lr: 1e-3, ..d() }),
        (
            "all weights + plain BC + no discriminator pretraining",
            AdaptConfig {
                trainable: Trainable::All,
                bc_huber: 0.0,
                disc_pretrain_steps: 0,
                ..d()
            },
        ),
    ]
}

/// Runs the experiment (see the module docs).
pub fn run(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Report, AdaptExperimentError> {
    std::fs::create_dir_all(&o.out_dir).map_err(|e| io_err(&o.out_dir, e))?;
    let meta_path = o
        .policy
        .clone()
        .unwrap_or_else(|| PathBuf::from("policies/meta-default.json"));
    let meta = PolicyFile::load(&meta_path)?;
    let expert = PolicyFile::load(&o.expert)?;
    let seeds = o.seeds.unwrap_or(if o.quick { 2 } else { 5 }) as u64;
    let n_eval = if o.quick { 40 } else { 200 };
    let scenarios: Vec<&str> = if o.quick {
        vec!["windy"]
    } else {
        SCENARIOS.to_vec()
    };
    let cfg = AdaptConfig::default();
    let mut rows: Vec<Row> = Vec::new();
    let mut report = Report {
        name: "adapt".into(),
        ..Report::default()
    };
    for name in &scenarios {
        let sc = Scenario::shipped(name)?;
        let auto = evaluate_auto(&sc, EVAL_SEED, n_eval);
        let pct = |e: &EvalSummary| 100.0 * e.mean_return / auto.mean_return;
        let push = |rows: &mut Vec<Row>, method: &str, seed, k, flight, demo, e: EvalSummary, c| {
            rows.push(Row {
                scenario: name.to_string(),
                method: method.into(),
                seed,
                k,
                flight_steps: flight,
                demo_pairs: demo,
                pct: pct(&e),
                eval: e,
                compute_s: c,
            })
        };
        push(
            &mut rows,
            "AUTO (expert of the demos)",
            0,
            0,
            0,
            0,
            auto.clone(),
            0.0,
        );
        let unadapted = evaluate_on(&mut meta.policy(), &sc, EVAL_SEED, n_eval, |_| {});
        let ppo_expert = evaluate_on(&mut expert.policy(), &sc, EVAL_SEED, n_eval, |_| {});
        log(&format!(
            "{name}: AUTO {:.1}, meta {:.1} ({:.1} %), PPO expert {:.1}",
            auto.mean_return,
            unadapted.mean_return,
            pct(&unadapted),
            ppo_expert.mean_return
        ));
        push(
            &mut rows,
            "PPO expert (policies/expert.json)",
            0,
            0,
            0,
            0,
            ppo_expert,
            0.0,
        );
        for seed in 0..seeds {
            let demos = auto_demos(&sc, demo_seed_base(seed), DEMO_EPISODES);
            let dp = demos.pairs.len();
            push(&mut rows, "meta", seed, 0, 0, dp, unadapted.clone(), 0.0);
            // Meta-policy adaptation, evaluated after K = 1, 3, 5.
            let (adapted, evals) = adapt_and_evaluate(
                &meta,
                &demos,
                &sc,
                &cfg,
                seed,
                EVAL_SEED,
                n_eval,
                &[1, 3, 5],
                log,
            )?;
            for (k, e, c) in evals {
                let flight = k as usize * FLIGHT_STEPS_PER_INNER;
                push(&mut rows, "meta + adaptation", seed, k, flight, dp, e, c);
            }
            let compute = rows.last().map_or(0.0, |r| r.compute_s);
            let flight = cfg.steps as usize * FLIGHT_STEPS_PER_INNER;
            let val = |p: &PolicyFile| {
                evaluate_on(
                    &mut p.policy(),
                    &sc,
                    CHOOSE_SEED + 100 * seed,
                    CHOOSE_EPISODES,
                    |_| {},
                )
            };
            let kept = match choose(&val(&meta), &val(&adapted)) {
                Choice::Original => &meta,
                Choice::Adapted => &adapted,
            };
            let e = evaluate_on(&mut kept.policy(), &sc, EVAL_SEED, n_eval, |_| {});
            push(
                &mut rows,
                "meta + adaptation + keep-the-better",
                seed,
                cfg.steps,
                flight,
                dp,
                e,
                compute,
            );
            // PPO fine-tuning of the PPO expert on the env reward.
            let fcfg = finetune_config(
                expert.model().actor.sizes()[1..expert.model().actor.sizes().len() - 1].to_vec(),
                expert.model().actor.activation(),
            );
            let mut venv = VecEnv::new(
                sc.clone(),
                fcfg.n_envs,
                adapt_episode_base(seed ^ 0xba5e, 0),
                1,
            );
            let t0 = std::time::Instant::now();
            let mut ppo = Ppo::from_parts(
                fcfg.clone(),
                expert.model().clone(),
                expert.params().to_vec(),
                expert.normaliser().clone(),
                seed,
                0,
            );
            for _ in 0..cfg.steps {
                ppo.iterate(&mut venv);
            }
            let c = t0.elapsed().as_secs_f64();
            let mut p = MlpPolicy::new(
                &ppo.model.actor,
                &ppo.params[ppo.model.actor_range()],
                ppo.normaliser.clone(),
            );
            let e = evaluate_on(&mut p, &sc, EVAL_SEED, n_eval, |_| {});
            push(
                &mut rows,
                "PPO expert + PPO fine-tuning (env reward)",
                seed,
                cfg.steps,
                flight,
                0,
                e,
                c,
            );
            // GAIL from a random init on the same demos.
            let gcfg = GailConfig::default();
            let data = ExpertData::from_pairs(&demos.pairs, sc.params.mdp.max_steps)?;
            let gppo_cfg = finetune_config(vec![64, 64], crate::nn::Activation::Tanh);
            let mut venv = VecEnv::new(
                sc.clone(),
                gppo_cfg.n_envs,
                adapt_episode_base(seed ^ 0x6a11, 0),
                1,
            );
            let t0 = std::time::Instant::now();
            let disc = Discriminator::new(&gcfg, data.normaliser(), seed)?;
            let mut g = Gail::new(Ppo::new(gppo_cfg, seed, 0), disc, data, gcfg, seed)?;
            for _ in 0..cfg.steps {
                g.iterate(&mut venv);
            }
            let c = t0.elapsed().as_secs_f64();
            let m = &g.ppo.model;
            let mut p = MlpPolicy::new(
                &m.actor,
                &g.ppo.params[m.actor_range()],
                g.ppo.normaliser.clone(),
            );
            let e = evaluate_on(&mut p, &sc, EVAL_SEED, n_eval, |_| {});
            push(
                &mut rows,
                "GAIL from a random init",
                seed,
                cfg.steps,
                flight,
                dp,
                e,
                c,
            );
            log(&format!("{name} seed {seed} done"));
        }
    }
    write_outputs(o, &rows, &mut report)?;
    summarise(&rows, &scenarios, o.quick, &mut report);
    if !o.quick {
        alternatives_table(o, &meta, &scenarios, seeds, n_eval, &mut report, log)?;
    }
    Ok(report)
}

fn methods() -> [(&'static str, u32); 9] {
    [
        ("AUTO (expert of the demos)", 0),
        ("meta", 0),
        ("meta + adaptation", 1),
        ("meta + adaptation", 3),
        ("meta + adaptation", 5),
        ("meta + adaptation + keep-the-better", 5),
        ("PPO expert (policies/expert.json)", 0),
        ("PPO expert + PPO fine-tuning (env reward)", 5),
        ("GAIL from a random init", 5),
    ]
}

fn select<'a>(rows: &'a [Row], sc: &str, method: &str, k: u32) -> Vec<&'a Row> {
    rows.iter()
        .filter(|r| r.scenario == sc && r.method == method && r.k == k)
        .collect()
}

fn write_outputs(
    o: &Options,
    rows: &[Row],
    report: &mut Report,
) -> Result<(), AdaptExperimentError> {
    let csv = rows.iter().map(|r| {
        (
            &r.scenario,
            &r.method,
            r.seed,
            r.k,
            r.flight_steps,
            r.demo_pairs,
            Fixed::<2>(r.eval.mean_return),
            Fixed::<2>(r.pct),
            Fixed::<4>(r.eval.failure_rate),
            Fixed::<4>(r.eval.arrival_rate),
            r.eval.episodes,
            r.eval.first_seed,
            Fixed::<4>(r.compute_s),
        )
    });
    let path = o.out_dir.join("adapt.csv");
    report
        .files
        .push(csvio::write(&path, &replot::ADAPT_HEADER, csv)?);
    report.files.push(replot::adapt(&o.out_dir)?);
    Ok(())
}

fn summarise(rows: &[Row], scenarios: &[&str], quick: bool, report: &mut Report) {
    let mut head = String::from("| method | K |");
    let mut rule = String::from("|---|---|");
    for sc in scenarios {
        head.push_str(&format!(" {sc} |"));
        rule.push_str("---|");
    }
    report.lines.push(
        format!("Return as % of AUTO's on evaluation episodes {EVAL_SEED}.. (mean [95 % CI] over seeds; failures in parentheses):"),
    );
    report.lines.push(head);
    report.lines.push(rule);
    for (m, k) in methods() {
        let mut line = format!("| {m} | {k} |");
        for sc in scenarios {
            let sel = select(rows, sc, m, k);
            let v: Vec<f64> = sel.iter().map(|r| r.pct).collect();
            let f: Vec<f64> = sel.iter().map(|r| 100.0 * r.eval.failure_rate).collect();
            let (mean, lo, hi) = mean_ci(&v);
            let (fm, _, _) = mean_ci(&f);
            if sel.len() > 1 {
                line.push_str(&format!(" {mean:.1} [{lo:.1}, {hi:.1}] ({fm:.1} %) |"));
            } else {
                line.push_str(&format!(" {mean:.1} ({fm:.1} %) |"));
            }
        }
        report.lines.push(line);
    }
    let compute: Vec<f64> = rows
        .iter()
        .filter(|r| r.method == "meta + adaptation" && r.k == 5)
        .map(|r| r.compute_s)
        .collect();
    if !compute.is_empty() {
        let (m, _, _) = mean_ci(&compute);
        let max = compute.iter().copied().fold(0.0, f64::max);
        report.lines.push(format!(
            "Adaptation compute for K = 5 (inner steps only, this machine): mean {m:.2} s, max {max:.2} s"
        ));
    }
    for sc in scenarios {
        let mean_of = |m: &str, k| {
            let v: Vec<f64> = select(rows, sc, m, k).iter().map(|r| r.pct).collect();
            mean_ci(&v).0
        };
        let before = mean_of("meta", 0);
        let after = mean_of("meta + adaptation", 5);
        if quick {
            report.checks.push(Check {
                what: format!("{sc}: adaptation improves the meta-policy's return ({before:.1} % -> {after:.1} % of AUTO)"),
                passed: after > before,
            });
        } else if before <= 85.0 {
            report.checks.push(Check {
                what: format!(
                    "{sc}: the meta-policy loses >= 15 % of AUTO's return ({before:.1} %); target >= 90 % after K = 5: {after:.1} %"
                ),
                passed: after >= 90.0,
            });
        }
    }
}

/// K = 5 of every configuration of [`alternatives`] on every scenario and
/// seed (same demos, flights and evaluation episodes as the main table);
/// writes `adapt_alternatives.csv` and adds a table to the report.
fn alternatives_table(
    o: &Options,
    meta: &PolicyFile,
    scenarios: &[&str],
    seeds: u64,
    n_eval: usize,
    report: &mut Report,
    log: &mut dyn FnMut(&str),
) -> Result<(), AdaptExperimentError> {
    let mut csv = Vec::new();
    let mut table = vec![
        String::new(),
        "Alternatives, K = 5, return as % of AUTO's (mean over seeds; failures in parentheses):"
            .into(),
    ];
    let mut head = String::from("| configuration |");
    let mut rule = String::from("|---|");
    for sc in scenarios {
        head.push_str(&format!(" {sc} |"));
        rule.push_str("---|");
    }
    head.push_str(" mean |");
    rule.push_str("---|");
    table.push(head);
    table.push(rule);
    let mut setups = Vec::new();
    for name in scenarios {
        let sc = Scenario::shipped(name)?;
        let auto = evaluate_auto(&sc, EVAL_SEED, n_eval);
        let demos: Vec<Demos> = (0..seeds)
            .map(|s| auto_demos(&sc, demo_seed_base(s), DEMO_EPISODES))
            .collect();
        setups.push((sc, auto, demos));
    }
    for (alt, cfg) in alternatives() {
        let mut line = format!("| {alt} |");
        let mut all = Vec::new();
        for (sc, auto, demos) in &setups {
            let (mut p, mut f) = (Vec::new(), Vec::new());
            for seed in 0..seeds {
                let (_, ev) = adapt_and_evaluate(
                    meta,
                    &demos[seed as usize],
                    sc,
                    &cfg,
                    seed,
                    EVAL_SEED,
                    n_eval,
                    &[],
                    log,
                )?;
                let (k, e, c) = ev.last().cloned().expect("K >= 1 evaluates once");
                let pct = 100.0 * e.mean_return / auto.mean_return;
                csv.push((
                    alt,
                    sc.name.clone(),
                    seed,
                    k,
                    Fixed::<2>(e.mean_return),
                    Fixed::<2>(pct),
                    Fixed::<4>(e.failure_rate),
                    Fixed::<4>(c),
                ));
                p.push(pct);
                f.push(100.0 * e.failure_rate);
            }
            let (m, _, _) = mean_ci(&p);
            let (fm, _, _) = mean_ci(&f);
            all.push(m);
            line.push_str(&format!(" {m:.1} ({fm:.1} %) |"));
        }
        line.push_str(&format!(" {:.1} |", mean_ci(&all).0));
        log(&format!("alternative {alt} done"));
        table.push(line);
    }
    let header = [
        "alternative",
        "scenario",
        "seed",
        "k",
        "mean_return",
        "pct_of_auto",
        "failure_rate",
        "compute_s",
    ];
    let path = o.out_dir.join("adapt_alternatives.csv");
    report.files.push(csvio::write(&path, &header, csv)?);
    report.lines.extend(table);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chain as `metafly` prints it (`error: {:#}`) names the OS error
    /// once.
    #[test]
    fn an_unwritable_output_prints_its_cause_once() {
        let (_dir, o, cause) = super::super::figures::unwritable_output();
        let e = run(&o, &mut |_| {}).unwrap_err();
        assert!(matches!(e, AdaptExperimentError::Io { .. }), "{e}");
        super::super::figures::assert_cause_once(e, &cause);
    }
}
