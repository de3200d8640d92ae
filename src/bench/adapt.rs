//! `metafly bench adapt`: compute time of on-site adaptation for K inner
//! steps ([`crate::learn::adapt`]), the issue-6 budget being 10 s for K = 5
//! on 2 cores.
//!
//! Each repeat builds an [`Adapter`](crate::learn::adapt::Adapter) (discriminator pretraining and the
//! first behaviour-cloning steps included) and runs K inner steps, each on
//! a rollout of [`FLIGHT_STEPS_PER_INNER`] env steps flown by that step's
//! sampler in the in-process SITL core, then identifies the vehicle from
//! that flight for the adapted file's guard. Only the adapter's calls and
//! the identification are timed:
//! on a vehicle the flight takes its own 12 s per step anyway. The adapter
//! runs on one thread, so the second core is free for the companion.

use std::fmt;
use std::time::Instant;

use serde::Serialize;

use crate::experiments::adapt::{auto_demos, DEMO_EPISODES, FLIGHT_STEPS_PER_INNER};
use crate::learn::adapt::{drive_offline, AdaptConfig, AdaptError, Session, SessionConfig};
use crate::learn::meta::demo_seed_base;
use crate::policy::PolicyFile;
use crate::sim::scenario::Scenario;

/// Figures of the benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct AdaptBenchReport {
    /// Scenario flown.
    pub scenario: String,
    /// Inner steps per repeat.
    pub steps: u32,
    /// Rollout pairs per inner step.
    pub pairs_per_step: usize,
    /// Demonstration pairs.
    pub demo_pairs: usize,
    /// Seconds of `Adapter::new` per repeat.
    pub setup_s: Vec<f64>,
    /// Seconds of all K inner steps per repeat.
    pub steps_s: Vec<f64>,
    /// Seconds of identifying the vehicle from the K steps' flight (the
    /// adapted file's guard) per repeat.
    pub identify_s: Vec<f64>,
}

impl AdaptBenchReport {
    /// Setup, steps and identification per repeat, in s.
    pub fn totals(&self) -> Vec<f64> {
        (0..self.setup_s.len())
            .map(|i| self.setup_s[i] + self.steps_s[i] + self.identify_s[i])
            .collect()
    }
}

fn stats(v: &[f64]) -> (f64, f64, f64) {
    let n = v.len().max(1) as f64;
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    let max = v.iter().copied().fold(0.0, f64::max);
    (min, v.iter().sum::<f64>() / n, max)
}

impl fmt::Display for AdaptBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "adaptation compute on scenario {}: K = {} inner steps of {} rollout pairs, {} demo pairs, {} repeats (1 thread)",
            self.scenario,
            self.steps,
            self.pairs_per_step,
            self.demo_pairs,
            self.setup_s.len()
        )?;
        for (name, v) in [
            ("setup (Adapter::new)", self.setup_s.clone()),
            ("K inner steps", self.steps_s.clone()),
            ("identification", self.identify_s.clone()),
            ("total", self.totals()),
        ] {
            let (lo, mean, hi) = stats(&v);
            writeln!(
                f,
                "  {name:<22} min {lo:7.3} s  mean {mean:7.3} s  max {hi:7.3} s"
            )?;
        }
        let (_, _, hi) = stats(&self.totals());
        writeln!(
            f,
            "  budget (issue 6): 10 s for K = 5 -> {}",
            if hi <= 10.0 { "met" } else { "NOT met" }
        )
    }
}

/// Runs `repeats` adaptations of `policy` on `scenario` with `cfg`.
pub fn run(
    policy: &PolicyFile,
    scenario: &Scenario,
    cfg: &AdaptConfig,
    repeats: usize,
) -> Result<AdaptBenchReport, AdaptError> {
    let demos = auto_demos(scenario, demo_seed_base(0), DEMO_EPISODES);
    let mut r = AdaptBenchReport {
        scenario: scenario.name.clone(),
        steps: cfg.steps,
        pairs_per_step: FLIGHT_STEPS_PER_INNER,
        demo_pairs: demos.pairs.len(),
        setup_s: Vec::new(),
        steps_s: Vec::new(),
        identify_s: Vec::new(),
    };
    for rep in 0..repeats.max(1) as u64 {
        let session_cfg = SessionConfig {
            steps_per_inner: FLIGHT_STEPS_PER_INNER,
            eval_flights: 0,
            seed: rep,
            identify: true,
        };
        let t0 = Instant::now();
        let mut s = Session::new(policy, &demos, cfg.clone(), session_cfg)?;
        r.setup_s.push(t0.elapsed().as_secs_f64());
        let before = s.compute_s();
        let mut spent = 0.0;
        drive_offline(&mut s, scenario, 0, |step, _| spent += step.compute_s)?;
        r.steps_s.push(spent);
        // The session's compute is setup, the steps and the identification
        // after the last one.
        r.identify_s.push((s.compute_s() - before - spent).max(0.0));
    }
    Ok(r)
}
