//! `metafly experiment hold`: where a policy's return goes against AUTO's,
//! phase by phase of the episode, and how closely it holds the target.
//!
//! The env pays `1/(|o4| + 0.1) + 1/(|o5| + 0.1)` per step, 20 on target,
//! so a policy that survives as often as AUTO can still lose a tenth of
//! AUTO's return by arriving later or hovering a little off target. On the
//! evaluation episodes both the policy's network (alone, unguarded) and
//! AUTO on the true dynamics survive, this sums each one's reward over the
//! phases of [`PHASES`] (the throw and recovery, the approach, the hold),
//! and measures the hold: over the last [`HOLD_STEPS`] steps of each
//! episode, the mean |o4| and |o5| (the normalised target errors; a steady
//! offset shows as a mean far above its within-episode spread).

use std::path::{Path, PathBuf};

use super::csvio::{self, CsvError, Fixed};
use super::figures::{Options, Report};
use crate::control::guarded::{flier, GuardChoice};
use crate::learn::demos::Demonstrator;
use crate::policy::{Policy, PolicyFile, PolicyFileError};
use crate::sim::env::{python_draws, Env};
use crate::sim::params::TaskParams;
use crate::sim::scenario::{Scenario, ScenarioError};

/// Step ranges `[from, to)` of an episode's phases: the throw and the
/// recovery, the approach (two parts) and the hold (two parts).
pub const PHASES: [(usize, usize); 5] = [(0, 60), (60, 120), (120, 200), (200, 350), (350, 500)];

/// Steps at an episode's end over which the hold is measured (2.5 s).
pub const HOLD_STEPS: usize = 150;

/// The scenarios measured.
pub const SCENARIOS: [&str; 2] = ["default", "heavy"];

/// The policies measured when `--policy` names none.
pub const POLICIES: [&str; 3] = [
    "policies/meta.json",
    "policies/student-h8.json",
    "policies/expert.json",
];

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum HoldError {
    /// A policy file could not be read.
    #[error(transparent)]
    Policy(#[from] PolicyFileError),
    /// A shipped scenario did not load.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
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

/// One flown episode: reward per step, whether it failed, target errors
/// (|o4|, |o5|) after each step.
struct Trace {
    rewards: Vec<f64>,
    failed: bool,
    errors: Vec<[f64; 2]>,
}

fn trace(policy: &mut dyn Policy, params: TaskParams, seed: u64) -> Trace {
    let mut env = Env::new(params);
    let mut obs = env.reset_with(params, python_draws(seed, &params.mdp), seed);
    policy.reset();
    let mut t = Trace {
        rewards: Vec::new(),
        failed: false,
        errors: Vec::new(),
    };
    loop {
        let a = policy.act(&obs);
        let r = env.step(a);
        if env.steps() == 1 {
            policy.history_break();
        }
        t.rewards.push(r.reward);
        t.errors.push([r.obs[4].abs(), r.obs[5].abs()]);
        obs = r.obs;
        if r.done {
            t.failed = r.failure.is_some();
            return t;
        }
    }
}

/// What one policy did on one scenario, over the episodes both it and AUTO
/// survived.
#[derive(Clone, Debug)]
pub struct Row {
    /// Policy file.
    pub policy: String,
    /// Scenario name.
    pub scenario: String,
    /// Episodes both survived.
    pub both_survived: usize,
    /// Mean reward summed over each phase of [`PHASES`]: (policy, AUTO).
    pub phases: [(f64, f64); PHASES.len()],
    /// The policy's mean |o4|, |o5| over the hold, and the mean
    /// within-episode standard deviation of each.
    pub hold: [(f64, f64); 2],
    /// AUTO's mean |o4|, |o5| over the hold.
    pub auto_hold: [f64; 2],
}

fn measure(file: &PolicyFile, path: &str, sc: &Scenario, seed: u64, n: usize) -> Row {
    let mut phases = [(0.0, 0.0); PHASES.len()];
    let mut hold = [(0.0, 0.0); 2];
    let mut auto_hold = [0.0; 2];
    let mut both = 0;
    for s in seed..seed + n as u64 {
        let params = sc.episode_params(s);
        let p = trace(&mut *flier(file, GuardChoice::Off), params, s);
        let mut pilot = None;
        let a = trace(
            Demonstrator::Auto.for_episode(&params, &mut pilot),
            params,
            s,
        );
        if p.failed || a.failed || p.rewards.len() < HOLD_STEPS {
            continue;
        }
        both += 1;
        for (k, &(from, to)) in PHASES.iter().enumerate() {
            let sum = |r: &[f64]| r[from.min(r.len())..to.min(r.len())].iter().sum::<f64>();
            phases[k].0 += sum(&p.rewards);
            phases[k].1 += sum(&a.rewards);
        }
        let tail = |e: &[[f64; 2]], c: usize| -> Vec<f64> {
            e[e.len() - HOLD_STEPS..].iter().map(|v| v[c]).collect()
        };
        for c in 0..2 {
            let v = tail(&p.errors, c);
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64;
            hold[c].0 += m;
            hold[c].1 += var.sqrt();
            let w = tail(&a.errors, c);
            auto_hold[c] += w.iter().sum::<f64>() / w.len() as f64;
        }
    }
    let d = both.max(1) as f64;
    Row {
        policy: path.into(),
        scenario: sc.name.clone(),
        both_survived: both,
        phases: phases.map(|(p, a)| (p / d, a / d)),
        hold: hold.map(|(m, s)| (m / d, s / d)),
        auto_hold: auto_hold.map(|m| m / d),
    }
}

/// Runs the experiment on evaluation episodes `eval_seed..` (200; `--quick`:
/// 20, default only) for `o.policy`, or for [`POLICIES`] when none is given.
pub fn run(o: &Options, eval_seed: u64, log: &mut dyn FnMut(&str)) -> Result<Report, HoldError> {
    let paths: Vec<PathBuf> = match &o.policy {
        Some(p) => vec![p.clone()],
        None => POLICIES.iter().map(PathBuf::from).collect(),
    };
    let (scenarios, n): (&[&str], usize) = if o.quick {
        (&SCENARIOS[..1], 20)
    } else {
        (&SCENARIOS, 200)
    };
    let mut rows = Vec::new();
    for path in &paths {
        let file = PolicyFile::load(path)?;
        for name in scenarios {
            let sc = Scenario::shipped(name)?;
            rows.push(measure(
                &file,
                &path.display().to_string(),
                &sc,
                eval_seed,
                n,
            ));
            log(&format!("{}: {name} done", path.display()));
        }
    }
    write_outputs(&o.out_dir, &rows, eval_seed, n)
}

/// The CSV's header.
pub const HEADER: [&str; 12] = [
    "policy",
    "scenario",
    "phase",
    "from_step",
    "to_step",
    "both_survived",
    "policy_reward",
    "auto_reward",
    "ratio",
    "hold_o4_mean",
    "hold_o5_mean",
    "code_revision",
];

fn write_outputs(dir: &Path, rows: &[Row], seed: u64, n: usize) -> Result<Report, HoldError> {
    std::fs::create_dir_all(dir).map_err(|source| HoldError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let rev = env!("METAFLY_GIT_REV");
    let csv = dir.join("hold.csv");
    let records = rows.iter().flat_map(|r| {
        PHASES.iter().enumerate().map(move |(k, &(from, to))| {
            let (p, a) = r.phases[k];
            let hold = |c: usize| {
                if k + 1 == PHASES.len() {
                    format!("{:.5}", r.hold[c].0)
                } else {
                    String::new()
                }
            };
            (
                &r.policy,
                &r.scenario,
                k,
                from,
                to,
                r.both_survived,
                Fixed::<2>(p),
                Fixed::<2>(a),
                Fixed::<4>(p / a),
                [hold(0), hold(1)],
                rev,
            )
        })
    });
    let mut report = Report {
        name: "hold".into(),
        files: vec![csvio::write(&csv, &HEADER, records)?],
        ..Report::default()
    };
    report.lines.push(format!(
        "evaluation episodes {seed}..{} that both the network alone and AUTO survive; reward per phase, policy / AUTO",
        seed + n as u64 - 1
    ));
    let head: Vec<String> = PHASES.iter().map(|(f, t)| format!("{f}–{t}")).collect();
    report.lines.push(format!(
        "| policy | scenario | episodes | {} | hold \\|o4\\|, \\|o5\\| (within-episode std) | AUTO's hold |",
        head.join(" | ")
    ));
    report.lines.push(format!(
        "|---|---|---|{}---|---|",
        "---|".repeat(PHASES.len())
    ));
    for r in rows {
        let cells: Vec<String> = r
            .phases
            .iter()
            .map(|(p, a)| format!("{:.1} %", 100.0 * p / a))
            .collect();
        report.lines.push(format!(
            "| {} | {} | {} | {} | {:.4}, {:.4} ({:.4}, {:.4}) | {:.4}, {:.4} |",
            r.policy,
            r.scenario,
            r.both_survived,
            cells.join(" | "),
            r.hold[0].0,
            r.hold[1].0,
            r.hold[0].1,
            r.hold[1].1,
            r.auto_hold[0],
            r.auto_hold[1],
        ));
    }
    let finite = rows
        .iter()
        .all(|r| r.both_survived > 0 && r.phases.iter().all(|(p, a)| p.is_finite() && *a > 0.0));
    report.check(
        format!(
            "every policy and scenario has episodes both survived ({} rows)",
            rows.len()
        ),
        finite,
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_cover_the_episode_and_auto_holds_on_target() {
        let file = PolicyFile::load("policies/expert.json").unwrap();
        let sc = Scenario::shipped("default").unwrap();
        let r = measure(&file, "expert", &sc, 1000, 6);
        assert!(r.both_survived >= 5, "{r:?}");
        let auto: f64 = r.phases.iter().map(|p| p.1).sum();
        assert!(auto > 8000.0 && auto < 10_000.0, "{r:?}");
        assert!(r.auto_hold.iter().all(|&e| e < 1e-3), "{r:?}");
        assert!(
            r.hold.iter().all(|&(m, s)| m.is_finite() && s >= 0.0),
            "{r:?}"
        );
    }
}
