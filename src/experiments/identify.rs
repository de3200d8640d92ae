//! `metafly experiment identify`: can a short flight of the learned policy
//! teach a model-based controller the vehicle it flies? (issue 11)
//!
//! For each scenario of [`SCENARIOS`] the policy (default
//! `policies/meta.json`) flies 12 s and 60 s (the flight of K = 1 and
//! K = 5 adaptation steps) of whole episodes on adaptation seeds;
//! [`crate::control::identify`] estimates the dynamics from what it saw and
//! did. AUTO then flies the evaluation episodes 1000 … 1199 three ways:
//! planning with the true dynamics, with the nominal ones (told nothing)
//! and with the identified ones; the policy flies them alone and guarded
//! ([`Guarded`]: AUTO's planner on the identified model flies the
//! recoveries it judges necessary, the policy the rest). The
//! randomized scenario is left out: it draws a new vehicle every episode,
//! so a past flight says nothing about the next one.

use std::path::Path;

use super::adapt::EVAL_SEED;
use super::figures::{Options, Report};
use crate::control::guarded::Guarded;
use crate::control::identify::{identify, Flight, Identified, IdentifyError};
use crate::control::Model;
use crate::learn::adapt::adapt_episode_base;
use crate::learn::demos::{nominal_dynamics, with_dynamics, Demonstrator};
use crate::learn::eval::{evaluate, evaluate_demonstrator, EvalSummary};
use crate::policy::{Policy, PolicyFile, PolicyFileError};
use crate::sim::env::Env;
use crate::sim::params::DynamicsParams;
use crate::sim::scenario::{Scenario, ScenarioError};

/// The scenarios: default, the four fixed changed ones, and the two outside
/// the training ranges.
pub const SCENARIOS: [&str; 7] = [
    "default",
    "heavy",
    "weak-rear-motor",
    "windy",
    "laggy",
    "very-heavy",
    "very-laggy",
];

/// Flight budgets \[env steps\]: 12 s and 60 s at 60 Hz.
pub const FLIGHT_STEPS: [usize; 2] = [720, 3600];

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum IdentifyExperimentError {
    /// Writing an output failed.
    #[error("writing {path}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The policy file could not be read.
    #[error(transparent)]
    Policy(#[from] PolicyFileError),
    /// A shipped scenario did not load.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// The flight did not determine the dynamics.
    #[error("{scenario}, {steps} steps of flight")]
    Identify {
        /// The scenario.
        scenario: String,
        /// The flight budget.
        steps: usize,
        /// Why.
        source: IdentifyError,
    },
}

/// `policy`'s deterministic flights of whole episodes from seed `first`
/// on `sc` until `steps` env steps are flown (the last one cut there), as
/// [`crate::learn::eval::run_episode`] flies them.
pub fn fly(policy: &mut dyn Policy, sc: &Scenario, first: u64, steps: usize) -> Vec<Flight> {
    let mut flights = Vec::new();
    let mut left = steps;
    let mut seed = first;
    while left > 0 {
        let mut env = Env::new(sc.params);
        let mut obs = sc.reset(&mut env, seed);
        policy.reset();
        // The first step runs the throw and fall, then its action on
        // motors at rest: the first observation of the flight is after it.
        let a = policy.act(&obs);
        let r = env.step(a);
        policy.history_break();
        left -= 1;
        let mut f = Flight {
            before: vec![a],
            obs: vec![r.obs],
            ..Flight::default()
        };
        obs = r.obs;
        let mut done = r.done;
        while !done && left > 0 {
            let a = policy.act(&obs);
            let r = env.step(a);
            f.actions.push(a);
            f.obs.push(r.obs);
            obs = r.obs;
            done = r.done;
            left -= 1;
        }
        flights.push(f);
        seed += 1;
    }
    flights
}

/// One scenario and flight budget.
#[derive(Clone, Debug)]
pub struct Row {
    /// Scenario name.
    pub scenario: String,
    /// Env steps flown for the identification.
    pub flight_steps: usize,
    /// The true dynamics.
    pub truth: DynamicsParams,
    /// The estimate.
    pub identified: Identified,
    /// AUTO on the true, nominal and identified dynamics, the policy, and
    /// the policy with AUTO's planner on the identified dynamics flying its
    /// recoveries ([`Guarded`]).
    pub evals: [EvalSummary; 5],
    /// Share of the guarded flights' steps the planner flew.
    pub planner_share: f64,
}

/// Column names of [`Row::evals`].
pub const CONTROLLERS: [&str; 5] = [
    "auto_true",
    "auto_nominal",
    "auto_identified",
    "policy",
    "policy_guarded_identified",
];

/// The model's observable ratios of `d`: thrust per unit mass of each
/// motor, wind per unit mass, thrust per unit inertia (rear motor).
fn ratios(d: &DynamicsParams) -> [f64; 5] {
    let m = Model::new(&with_dynamics(&Default::default(), *d));
    [
        m.gain[0] / m.mass,
        m.gain[1] / m.mass,
        m.wind[0] / m.mass,
        m.wind[1] / m.mass,
        1000.0 * m.gain[0] / m.inertia,
    ]
}

/// Runs the experiment (`--quick`: heavy only, 20 episodes).
pub fn run(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Report, IdentifyExperimentError> {
    let path = o
        .policy
        .clone()
        .unwrap_or_else(|| "policies/meta.json".into());
    let file = PolicyFile::load(&path)?;
    let (names, n): (Vec<&str>, usize) = if o.quick {
        (vec!["heavy"], 20)
    } else {
        (SCENARIOS.to_vec(), 200)
    };
    let mut rows = Vec::new();
    for name in names {
        let sc = Scenario::shipped(name)?;
        let auto = evaluate_demonstrator(&mut Demonstrator::Auto, &sc, EVAL_SEED, n).0;
        let nominal = evaluate_demonstrator(
            &mut Demonstrator::AutoModel(nominal_dynamics()),
            &sc,
            EVAL_SEED,
            n,
        )
        .0;
        let policy = evaluate(&mut file.policy(), |s| sc.episode_params(s), EVAL_SEED, n).0;
        for steps in FLIGHT_STEPS {
            let flights = fly(&mut file.policy(), &sc, adapt_episode_base(1, 0), steps);
            let id = identify(&flights, sc.params.mdp.box_size).map_err(|source| {
                IdentifyExperimentError::Identify {
                    scenario: name.into(),
                    steps,
                    source,
                }
            })?;
            let with_id =
                evaluate_demonstrator(&mut Demonstrator::AutoModel(id.dynamics), &sc, EVAL_SEED, n)
                    .0;
            let mut guarded = Guarded::new(file.policy(), &with_dynamics(&sc.params, id.dynamics));
            let g = evaluate(&mut guarded, |s| sc.episode_params(s), EVAL_SEED, n).0;
            let planner_share = guarded.planner_steps() as f64 / (g.mean_length * n as f64);
            rows.push(Row {
                scenario: name.into(),
                flight_steps: steps,
                truth: sc.params.dynamics,
                identified: id,
                evals: [auto.clone(), nominal.clone(), with_id, policy.clone(), g],
                planner_share,
            });
        }
        log(&format!("{name}: done"));
    }
    write_outputs(o, &path, &rows, n)
}

fn write_outputs(
    o: &Options,
    policy: &Path,
    rows: &[Row],
    n: usize,
) -> Result<Report, IdentifyExperimentError> {
    let io_err = |p: &Path, source| IdentifyExperimentError::Io {
        path: p.display().to_string(),
        source,
    };
    std::fs::create_dir_all(&o.out_dir).map_err(|e| io_err(&o.out_dir, e))?;
    let csv = o.out_dir.join("identify.csv");
    let mut text = String::from(
        "scenario,flight_steps,samples,residual,\
         true_thrust0_per_mass,true_thrust1_per_mass,true_wind_x_per_mass,true_wind_y_per_mass,true_thrust0_per_inertia_x1000,true_lag_s,\
         id_thrust0_per_mass,id_thrust1_per_mass,id_wind_x_per_mass,id_wind_y_per_mass,id_thrust0_per_inertia_x1000,id_lag_s",
    );
    for c in CONTROLLERS {
        text.push_str(&format!(",{c}_mean_return,{c}_failure_rate"));
    }
    text.push_str(",guarded_planner_share,episodes,policy,code_revision\n");
    let rev = env!("METAFLY_GIT_REV");
    let mut lines = vec![
        format!(
            "{} flying {n} evaluation episodes from {EVAL_SEED}; mean return / failures",
            policy.display()
        ),
        "| scenario | flight | thrust/mass true → identified | lag s true → identified | AUTO (true) | AUTO (nominal) | AUTO (identified) | policy | policy + AUTO recoveries (identified) |".into(),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |".into(),
    ];
    for r in rows {
        let (t, i) = (ratios(&r.truth), ratios(&r.identified.dynamics));
        text.push_str(&format!(
            "{},{},{},{:.5}",
            r.scenario, r.flight_steps, r.identified.samples, r.identified.residual
        ));
        for v in t {
            text.push_str(&format!(",{v:.4}"));
        }
        text.push_str(&format!(",{:.4}", r.truth.motor_lag_s));
        for v in i {
            text.push_str(&format!(",{v:.4}"));
        }
        text.push_str(&format!(",{:.4}", r.identified.dynamics.motor_lag_s));
        for e in &r.evals {
            text.push_str(&format!(",{:.3},{:.4}", e.mean_return, e.failure_rate));
        }
        text.push_str(&format!(
            ",{:.4},{n},{},{rev}\n",
            r.planner_share,
            policy.display()
        ));
        let cell =
            |e: &EvalSummary| format!("{:.0} / {:.1}%", e.mean_return, 100.0 * e.failure_rate);
        lines.push(format!(
            "| {} | {:.0} s | {:.3}, {:.3} → {:.3}, {:.3} | {:.3} → {:.4} | {} | {} | {} | {} | {} ({:.1} % planner) |",
            r.scenario,
            r.flight_steps as f64 / 60.0,
            t[0],
            t[1],
            i[0],
            i[1],
            r.truth.motor_lag_s,
            r.identified.dynamics.motor_lag_s,
            cell(&r.evals[0]),
            cell(&r.evals[1]),
            cell(&r.evals[2]),
            cell(&r.evals[3]),
            cell(&r.evals[4]),
            100.0 * r.planner_share,
        ));
    }
    std::fs::write(&csv, text).map_err(|e| io_err(&csv, e))?;
    let mut report = Report {
        name: "identify".into(),
        lines,
        files: vec![csv],
        ..Report::default()
    };
    for r in rows.iter().filter(|r| r.flight_steps == FLIGHT_STEPS[1]) {
        let (t, i) = (ratios(&r.truth), ratios(&r.identified.dynamics));
        let worst = (0..2)
            .map(|k| (i[k] / t[k] - 1.0).abs())
            .fold(0.0, f64::max);
        report.check(
            format!(
                "{}: 60 s of flight identify each motor's thrust per unit mass within 5 % (worst {:.1} %)",
                r.scenario,
                100.0 * worst
            ),
            worst < 0.05,
        );
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ObsPilot;

    #[test]
    fn flights_cover_the_budget_and_start_after_the_fall() {
        let sc = Scenario::shipped("heavy").unwrap();
        let mut pilot = ObsPilot::new(&sc.params);
        let flights = fly(&mut pilot, &sc, 4000, 700);
        let steps: usize = flights
            .iter()
            .map(|f| f.before.len() + f.actions.len())
            .sum();
        assert_eq!(steps, 700);
        assert!(flights.len() >= 2, "episodes are at most 500 steps");
        for f in &flights {
            assert_eq!(f.before.len(), 1);
            assert_eq!(f.obs.len(), f.actions.len() + 1);
        }
        // Every flight but the last ran to its episode's end.
        for f in &flights[..flights.len() - 1] {
            let last = f.obs.last().unwrap();
            let full = f.actions.len() + 1 == sc.params.mdp.max_steps as usize;
            assert!(full || crate::sim::obs::failure(last).is_some());
        }
        let id = identify(&flights, sc.params.mdp.box_size).unwrap();
        let (t, i) = (ratios(&sc.params.dynamics), ratios(&id.dynamics));
        assert!((i[0] / t[0] - 1.0).abs() < 0.03, "{t:?} {i:?}");
    }
}
