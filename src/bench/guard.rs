//! `metafly bench guard`: the compute a [`Guarded`] policy costs per
//! control step, beside the learned policy alone and AUTO ([`ObsPilot`])
//! on the same episodes.
//!
//! The guard's cost is uneven: every step runs the cascade and the
//! planner's need-a-recovery test, and the steps that start or refresh a
//! recovery plan run the sampling planner. So the report gives the mean
//! (what the companion's CPU share follows: mean ÷ the 16.7 ms period at
//! 60 Hz) and the tail (p99 and the worst step, which must stay well
//! inside one period or a setpoint would be late). Every step is timed
//! with the monotonic wall clock, which is what a deadline sees and costs
//! tens of nanoseconds a reading (the thread CPU-time clock of
//! `bench nn` is a system call of about a microsecond on some virtual
//! machines, as much as the policy's step); its cost per reading is printed
//! beside the figures. Run it on a quiet machine: other processes add to
//! wall-clock times.

use std::fmt;

use std::time::Instant;

use crate::control::guarded::Guarded;
use crate::control::ObsPilot;
use crate::learn::eval::{evaluate, EvalSummary};
use crate::policy::{Policy, PolicyFile};
use crate::sim::params::TaskParams;
use crate::sim::scenario::Scenario;
use crate::sim::{Action, Obs};

/// One controller's per-step compute over the bench episodes.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StepTimes {
    /// What flew.
    pub controller: &'static str,
    /// Control steps timed.
    pub steps: usize,
    /// Mean compute per step \[µs\].
    pub mean_us: f64,
    /// Median \[µs\].
    pub p50_us: f64,
    /// 99th percentile \[µs\].
    pub p99_us: f64,
    /// Worst step \[µs\].
    pub max_us: f64,
    /// Mean return of the episodes flown (the same seeds for every row).
    pub mean_return: f64,
    /// Failed episodes / episodes.
    pub failure_rate: f64,
}

impl StepTimes {
    /// Mean compute as a share of one 60 Hz control period.
    pub fn share_of_60hz(&self) -> f64 {
        self.mean_us * 1e-6 * 60.0
    }
}

/// Everything `metafly bench guard` measures.
#[derive(Clone, Debug, serde::Serialize)]
pub struct GuardReport {
    /// Scenario flown (the guard plans on each episode's true dynamics).
    pub scenario: String,
    /// Policy file.
    pub policy: String,
    /// Episodes per controller, from seed `first_seed`.
    pub episodes: usize,
    /// First episode seed.
    pub first_seed: u64,
    /// The clock the figures were timed with.
    pub clock: &'static str,
    /// Cost of one clock reading \[ns\] (included in every step's figure).
    pub clock_ns: f64,
    /// The policy alone, guarded, and AUTO.
    pub rows: Vec<StepTimes>,
    /// Share of the guarded flight's steps the planner flew.
    pub planner_share: f64,
}

/// Times every `act` of the policy it wraps into `ns`.
struct Timed<'a> {
    inner: &'a mut dyn Policy,
    ns: &'a mut Vec<u64>,
}

impl Policy for Timed<'_> {
    fn act(&mut self, obs: &Obs) -> Action {
        let t = Instant::now();
        let a = self.inner.act(obs);
        self.ns.push(t.elapsed().as_nanos() as u64);
        a
    }

    fn reset(&mut self) {
        self.inner.reset();
    }

    fn history_break(&mut self) {
        self.inner.history_break();
    }
}

fn percentile_us(sorted: &[u64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64 * 1e-3
}

/// Flies one controller per episode, built by `make` on that episode's
/// parameters (a randomized scenario is a new vehicle every episode), over
/// episodes `seed..seed + episodes`, timing every step; `after` sees each
/// controller once its episode is flown.
fn fly_each<P: Policy>(
    controller: &'static str,
    scenario: &Scenario,
    seed: u64,
    episodes: usize,
    mut make: impl FnMut(&TaskParams) -> P,
    mut after: impl FnMut(&P),
) -> StepTimes {
    let mut ns = Vec::new();
    let mut outcomes = Vec::new();
    for s in seed..seed + episodes as u64 {
        let mut p = make(&scenario.episode_params(s));
        let mut timed = Timed {
            inner: &mut p,
            ns: &mut ns,
        };
        outcomes.extend(evaluate(&mut timed, |q| scenario.episode_params(q), s, 1).1);
        after(&p);
    }
    let summary = EvalSummary::from_outcomes(&outcomes);
    ns.sort_unstable();
    StepTimes {
        controller,
        steps: ns.len(),
        mean_us: ns.iter().sum::<u64>() as f64 * 1e-3 / ns.len().max(1) as f64,
        p50_us: percentile_us(&ns, 0.5),
        p99_us: percentile_us(&ns, 0.99),
        max_us: ns.last().map_or(0.0, |&v| v as f64 * 1e-3),
        mean_return: summary.mean_return,
        failure_rate: summary.failure_rate,
    }
}

fn clock_cost_ns() -> f64 {
    const N: u32 = 20_000;
    let t = Instant::now();
    for _ in 0..N {
        std::hint::black_box(Instant::now());
    }
    t.elapsed().as_nanos() as f64 / f64::from(N)
}

/// Flies `file`'s policy alone, guarded by AUTO's planner on each
/// episode's true dynamics, and AUTO itself over `episodes` episodes of
/// `scenario` from `seed`, timing every control step; `policy_name` names
/// the file in the report.
pub fn run(
    file: &PolicyFile,
    policy_name: &str,
    scenario: &Scenario,
    seed: u64,
    episodes: usize,
) -> GuardReport {
    let alone = fly_each(
        "policy alone",
        scenario,
        seed,
        episodes,
        |_| file.policy(),
        |_| {},
    );
    let mut planner = 0u64;
    let guarded = fly_each(
        "guarded (AUTO's planner on the true model)",
        scenario,
        seed,
        episodes,
        |p| Guarded::new(file.policy(), p),
        |g| planner += g.planner_steps(),
    );
    let auto = fly_each("AUTO", scenario, seed, episodes, ObsPilot::new, |_| {});
    GuardReport {
        scenario: scenario.name.clone(),
        policy: policy_name.to_string(),
        episodes,
        first_seed: seed,
        clock: "monotonic wall clock",
        clock_ns: clock_cost_ns(),
        planner_share: planner as f64 / guarded.steps.max(1) as f64,
        rows: vec![alone, guarded, auto],
    }
}

impl fmt::Display for GuardReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "compute per 60 Hz control step: {} on {}, {} episodes from seed {} ({}; {:.0} ns per clock reading, included)",
            self.policy, self.scenario, self.episodes, self.first_seed, self.clock, self.clock_ns
        )?;
        writeln!(
            f,
            "  {:<44} {:>7} {:>9} {:>9} {:>9} {:>9} {:>10} {:>8} {:>8}",
            "controller",
            "steps",
            "mean µs",
            "p50 µs",
            "p99 µs",
            "max µs",
            "CPU@60Hz",
            "return",
            "fail"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "  {:<44} {:>7} {:>9.2} {:>9.2} {:>9.2} {:>9.1} {:>9.3}% {:>8.0} {:>7.1}%",
                r.controller,
                r.steps,
                r.mean_us,
                r.p50_us,
                r.p99_us,
                r.max_us,
                100.0 * r.share_of_60hz(),
                r.mean_return,
                100.0 * r.failure_rate
            )?;
        }
        let g = &self.rows[1];
        let alone = &self.rows[0];
        writeln!(
            f,
            "  the planner flew {:.2} % of the guarded steps; guarded / policy alone mean compute = {:.0}×; worst guarded step = {:.1} % of a 16.7 ms period",
            100.0 * self.planner_share,
            g.mean_us / alone.mean_us.max(1e-9),
            100.0 * g.max_us * 1e-6 * 60.0
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_step_is_timed_and_the_rows_fly_the_same_episodes() {
        let file = PolicyFile::load(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/history-h8.json"
        ))
        .unwrap();
        let sc = Scenario::shipped("heavy").unwrap();
        let r = run(&file, "history-h8.json", &sc, 1000, 2);
        assert_eq!(r.rows.len(), 3);
        for row in &r.rows {
            assert!(row.steps > 0, "{row:?}");
            assert!(
                row.p50_us <= row.p99_us && row.p99_us <= row.max_us,
                "{row:?}"
            );
            assert!(row.mean_us > 0.0 && row.mean_us <= row.max_us, "{row:?}");
        }
        // The policy alone flies what `evaluate` flies on those seeds.
        let (alone, _) = evaluate(&mut file.policy(), |s| sc.episode_params(s), 1000, 2);
        assert_eq!(r.rows[0].mean_return, alone.mean_return);
        assert!((0.0..=1.0).contains(&r.planner_share));
        assert!(r.to_string().contains("CPU@60Hz"));
    }
}
