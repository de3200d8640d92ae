//! `metafly experiment adapt-guard`: on-site adaptation as `metafly adapt`
//! now runs it — K inner Reptile + GAIL steps on the network and the
//! vehicle identified from the same flight, the adapted file guarded by
//! AUTO's recovery planner on the estimate (issue 11, item 4).
//!
//! For each scenario of [`SCENARIOS`] (default, the four changed ones and
//! two outside the training ranges) and each adaptation seed, the policy
//! (default `policies/meta.json`) is adapted with K = [`STEPS`] inner steps
//! of [`FLIGHT_STEPS_PER_INNER`] env steps each (12 s: 60 s of flight in
//! all) on adaptation seeds, from [`DEMO_EPISODES`] AUTO demonstration
//! episodes, through the [`Session`] `metafly adapt` runs, with
//! identification on, and measured after K = 1, 3 and 5 ([`EVAL_AT`]): the
//! file `metafly adapt --steps K` would save, guarded by what the flight up
//! to K identified. Then AUTO (true dynamics), the unadapted policy, the
//! adapted network alone and the adapted file as it flies (guarded) fly the
//! evaluation episodes 1000 … (`--seed`: another block), which neither the
//! adaptation, the demonstrations nor the identification flew.

use std::path::Path;

use super::adapt::{auto_demos, evaluate_on, DEMO_EPISODES, FLIGHT_STEPS_PER_INNER};
use super::csvio::{self, CsvError};
use super::figures::{Options, Report};
use super::identify::SCENARIOS;
use super::stats::mean_ci;
use crate::control::guarded::{flier, guard_params, GuardChoice, Guarded};
use crate::learn::adapt::{drive_offline, AdaptConfig, AdaptError, Session, SessionConfig};
use crate::learn::demos::Demonstrator;
use crate::learn::eval::{evaluate_demonstrator, EvalSummary};
use crate::learn::meta::demo_seed_base;
use crate::policy::{PolicyFile, PolicyFileError};
use crate::sim::scenario::{Scenario, ScenarioError};

/// Inner steps K of each adaptation.
pub const STEPS: u32 = 5;
/// The scenarios outside the meta-training ranges, where the target is that
/// adaptation does no harm rather than AUTO's failure rate.
pub const OUTSIDE: [&str; 2] = ["very-heavy", "very-laggy"];

/// The K at which the adapted file is measured.
pub const EVAL_AT: [u32; 3] = [1, 3, 5];

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum AdaptGuardError {
    /// The policy file could not be read.
    #[error(transparent)]
    Policy(#[from] PolicyFileError),
    /// A shipped scenario did not load.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Adaptation failed.
    #[error("{scenario}, adaptation seed {seed}")]
    Adapt {
        /// The scenario.
        scenario: String,
        /// The adaptation seed.
        seed: u64,
        /// Why.
        source: AdaptError,
    },
    /// Writing the CSV failed.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// Creating the output directory failed.
    #[error("creating {path}")]
    Io {
        /// The directory.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// One scenario and adaptation seed.
#[derive(Clone, Debug)]
pub struct Row {
    /// Scenario name.
    pub scenario: String,
    /// Adaptation seed.
    pub seed: u64,
    /// Inner steps done.
    pub k: u32,
    /// AUTO, the unadapted policy, the adapted network alone, the adapted
    /// file guarded by the identified model.
    pub evals: [EvalSummary; 4],
    /// Identified thrust per unit mass of each motor, `None` when the
    /// identification was refused (then the adapted file is not guarded).
    pub thrust_per_mass: Option<[f64; 2]>,
    /// Identified motor time constant \[s\].
    pub lag_s: Option<f64>,
    /// Share of the guarded flights' steps AUTO's planner flew.
    pub planner_share: f64,
    /// Adaptation compute up to K, the identifications at each measured K
    /// included \[s\].
    pub compute_s: f64,
}

/// Column names of [`Row::evals`].
pub const CONTROLLERS: [&str; 4] = ["auto", "policy", "adapted", "adapted_guarded"];

/// Runs the experiment on evaluation episodes `eval_seed..` (`--quick`:
/// heavy only, one seed, 20 episodes).
pub fn run(
    o: &Options,
    eval_seed: u64,
    log: &mut dyn FnMut(&str),
) -> Result<Report, AdaptGuardError> {
    let path = o
        .policy
        .clone()
        .unwrap_or_else(|| "policies/meta.json".into());
    let file = PolicyFile::load(&path)?;
    let (names, seeds, n): (Vec<&str>, usize, usize) = if o.quick {
        (vec!["heavy"], 1, 20)
    } else {
        (SCENARIOS.to_vec(), o.seeds.unwrap_or(3), 200)
    };
    let cfg = AdaptConfig {
        steps: STEPS,
        ..AdaptConfig::default()
    };
    let mut rows = Vec::new();
    for name in names {
        let sc = Scenario::shipped(name)?;
        let auto = evaluate_demonstrator(&mut Demonstrator::Auto, &sc, eval_seed, n).0;
        let alone = evaluate_on(&mut file.policy(), &sc, eval_seed, n, |_| {});
        for seed in 0..seeds as u64 {
            let demos = auto_demos(&sc, demo_seed_base(seed), DEMO_EPISODES);
            let adapt_err = |source| AdaptGuardError::Adapt {
                scenario: name.into(),
                seed,
                source,
            };
            let scfg = SessionConfig {
                steps_per_inner: FLIGHT_STEPS_PER_INNER,
                eval_flights: 0,
                seed,
                identify: true,
            };
            let mut s = Session::new(&file, &demos, cfg.clone(), scfg).map_err(adapt_err)?;
            // The adapted file after K = 1, 3, 5, guarded by what the flight
            // so far identified: what `metafly adapt --steps K` would save.
            let mut at = Vec::new();
            drive_offline(&mut s, &sc, eval_seed, |r, s| {
                if EVAL_AT.contains(&r.step) {
                    // After its last step the session has identified already.
                    if r.step < STEPS {
                        s.identify_now();
                    }
                    let id = s.identified().cloned();
                    at.push((r.step, s.adapted_policy().clone(), id, s.compute_s()));
                }
            })
            .map_err(adapt_err)?;
            for (k, adapted, identified, compute_s) in at {
                let network = evaluate_on(
                    &mut *flier(&adapted, GuardChoice::Off),
                    &sc,
                    eval_seed,
                    n,
                    |_| {},
                );
                let (guarded, planner_share) = fly_guarded(&adapted, &sc, eval_seed, n);
                let id = identified.as_ref().and_then(|r| r.as_ref().ok());
                if let Some(Err(e)) = &identified {
                    log(&format!("{name} seed {seed} K = {k}: {e}"));
                }
                rows.push(Row {
                    scenario: name.into(),
                    seed,
                    k,
                    evals: [auto.clone(), alone.clone(), network, guarded],
                    thrust_per_mass: id.map(|i| {
                        let d = &i.dynamics;
                        [
                            d.motor_gain[0] / d.mass_scale,
                            d.motor_gain[1] / d.mass_scale,
                        ]
                    }),
                    lag_s: id.map(|i| i.dynamics.motor_lag_s),
                    planner_share,
                    compute_s,
                });
            }
        }
        log(&format!("{name}: done"));
    }
    write_outputs(o, &path, &rows, eval_seed, n)
}

/// The adapted file as `metafly fly` flies it, and the share of its steps
/// AUTO's planner flew (0 without a guard).
fn fly_guarded(file: &PolicyFile, sc: &Scenario, seed: u64, n: usize) -> (EvalSummary, f64) {
    let Some(g) = file.guard() else {
        return (evaluate_on(&mut file.policy(), sc, seed, n, |_| {}), 0.0);
    };
    let mut guarded = Guarded::new(file.policy(), &guard_params(g));
    let e = evaluate_on(&mut guarded, sc, seed, n, |_| {});
    let steps = e.mean_length * n as f64;
    (e, guarded.planner_steps() as f64 / steps.max(1.0))
}

fn write_outputs(
    o: &Options,
    policy: &Path,
    rows: &[Row],
    eval_seed: u64,
    n: usize,
) -> Result<Report, AdaptGuardError> {
    std::fs::create_dir_all(&o.out_dir).map_err(|source| AdaptGuardError::Io {
        path: o.out_dir.display().to_string(),
        source,
    })?;
    let mut header = vec!["scenario", "adapt_seed", "inner_steps", "flight_s"];
    let names: Vec<String> = CONTROLLERS
        .iter()
        .flat_map(|c| [format!("{c}_mean_return"), format!("{c}_failure_rate")])
        .collect();
    header.extend(names.iter().map(String::as_str));
    header.extend([
        "id_thrust0_per_mass",
        "id_thrust1_per_mass",
        "id_lag_s",
        "guarded_planner_share",
        "compute_s",
        "episodes",
        "first_eval_seed",
        "policy",
        "code_revision",
    ]);
    let flight_s = |k: u32| f64::from(k) * FLIGHT_STEPS_PER_INNER as f64 / 60.0;
    let rev = env!("METAFLY_GIT_REV");
    let csv = csvio::write(
        &o.out_dir.join("adapt_guard.csv"),
        &header,
        rows.iter().map(|r| {
            let mut v: Vec<String> = vec![
                r.scenario.clone(),
                r.seed.to_string(),
                r.k.to_string(),
                format!("{:.0}", flight_s(r.k)),
            ];
            for e in &r.evals {
                v.push(format!("{:.3}", e.mean_return));
                v.push(format!("{:.4}", e.failure_rate));
            }
            let opt = |x: Option<f64>| x.map_or(String::new(), |x| format!("{x:.4}"));
            v.push(opt(r.thrust_per_mass.map(|t| t[0])));
            v.push(opt(r.thrust_per_mass.map(|t| t[1])));
            v.push(opt(r.lag_s));
            v.push(format!("{:.4}", r.planner_share));
            v.push(format!("{:.2}", r.compute_s));
            v.push(n.to_string());
            v.push(eval_seed.to_string());
            v.push(policy.display().to_string());
            v.push(rev.to_string());
            v
        }),
    )?;
    let mut lines = vec![
        format!(
            "{} adapted with K inner steps of {:.0} s of flight each and guarded by the model identified from that flight; {n} evaluation episodes from {eval_seed}; mean over adaptation seeds [95 % CI], return as % of AUTO's / failures",
            policy.display(),
            flight_s(1)
        ),
        "| scenario | K | seeds | AUTO | adapted network | adapted + guard (as `metafly adapt --steps K` saves it) | planner steps |".into(),
        "| --- | --- | --- | --- | --- | --- | --- |".into(),
    ];
    let mut report = Report {
        name: "adapt-guard".into(),
        files: vec![csv],
        ..Report::default()
    };
    let mut seen: Vec<&str> = Vec::new();
    for r in rows {
        if !seen.contains(&r.scenario.as_str()) {
            seen.push(&r.scenario);
        }
    }
    for name in seen {
        let of = |k: u32| -> Vec<&Row> {
            rows.iter()
                .filter(|r| r.scenario == name && r.k == k)
                .collect()
        };
        let first = of(STEPS);
        let Some(r0) = first.first() else { continue };
        let auto = &r0.evals[0];
        let pct = |rs: &[&Row], c: usize| {
            mean_ci(
                &rs.iter()
                    .map(|r| 100.0 * r.evals[c].mean_return / auto.mean_return)
                    .collect::<Vec<_>>(),
            )
        };
        let fail = |rs: &[&Row], c: usize| {
            mean_ci(
                &rs.iter()
                    .map(|r| 100.0 * r.evals[c].failure_rate)
                    .collect::<Vec<_>>(),
            )
        };
        let cell = |rs: &[&Row], c: usize| {
            let (p, pl, ph) = pct(rs, c);
            let (f, fl, fh) = fail(rs, c);
            if rs.len() > 1 {
                format!("{p:.1} % [{pl:.1}, {ph:.1}] / {f:.1} % [{fl:.1}, {fh:.1}]")
            } else {
                format!("{p:.1} % / {f:.1} %")
            }
        };
        let auto_cell = format!(
            "{:.0} / {:.1} %",
            auto.mean_return,
            100.0 * auto.failure_rate
        );
        // K = 0: the unadapted policy, which nothing guards yet.
        lines.push(format!(
            "| {name} | 0 | {} | {auto_cell} | {} | (no flight, no model) | 0 % |",
            first.len(),
            cell(&first, 1)
        ));
        for k in EVAL_AT {
            let rs = of(k);
            if rs.is_empty() {
                continue;
            }
            let share = rs.iter().map(|r| r.planner_share).sum::<f64>() / rs.len() as f64;
            lines.push(format!(
                "| {name} | {k} | {} | {auto_cell} | {} | {} | {:.1} % |",
                rs.len(),
                cell(&rs, 2),
                cell(&rs, 3),
                100.0 * share
            ));
        }
        let (g, a) = (fail(&first, 3).0, 100.0 * auto.failure_rate);
        let (un, ad) = (pct(&first, 1).0, pct(&first, 3).0);
        if OUTSIDE.contains(&name) {
            // Outside the training ranges the target is no harm: adapted and
            // guarded, no more failures and no less return than unadapted.
            let u = fail(&first, 1).0;
            report.check(
                format!(
                    "{name} (outside the training ranges): after K = {STEPS}, adapted + guard fails {g:.1} % against {u:.1} % unadapted and keeps {ad:.1} % of AUTO's return against {un:.1} % unadapted"
                ),
                g <= u && ad >= un,
            );
        } else {
            report.check(
                format!(
                    "{name}: after K = {STEPS}, adapted + guard fails {g:.1} % against AUTO's {a:.1} % (within 1 point) and keeps {ad:.1} % of AUTO's return against {un:.1} % unadapted"
                ),
                g <= a + 1.0 && ad >= un,
            );
        }
    }
    report.lines = lines;
    Ok(report)
}
