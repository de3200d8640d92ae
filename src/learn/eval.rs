//! Deterministic evaluation of a policy over a range of episode seeds.
//!
//! Episode `i` uses seed `seed + i`; with the default task, seed `k` gives
//! exactly the draws of Python's `random.seed(k)` in the reference env, so
//! figures here and the reference agent's are measured on the same episodes.

use serde::{Deserialize, Serialize};

use crate::learn::demos::Demonstrator;
use crate::policy::Policy;
use crate::sim::env::Env;
use crate::sim::obs::Failure;
use crate::sim::params::TaskParams;
use crate::sim::rng::EpisodeDraws;
use crate::sim::scenario::Scenario;

/// An episode ending within this distance of the target \[m\] has arrived.
pub const ARRIVAL_RADIUS_M: f64 = 0.5;

/// One evaluated episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// Episode seed.
    pub seed: u64,
    /// Sum of env rewards.
    pub ret: f64,
    /// `step()` calls.
    pub length: u32,
    /// Why it failed, if it did.
    pub failure: Option<Failure>,
    /// Distance from the frame to the target at the end \[m\].
    pub final_distance_m: f64,
}

/// Aggregate figures of an evaluation. Rates are fractions in [0, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean return.
    pub mean_return: f64,
    /// Median return.
    pub median_return: f64,
    /// Standard deviation of the return.
    pub std_return: f64,
    /// Fraction of episodes that ended in failure.
    pub failure_rate: f64,
    /// Mean episode length in steps.
    pub mean_length: f64,
    /// Fraction of episodes ending within [`ARRIVAL_RADIUS_M`] of the target.
    pub arrival_rate: f64,
    /// Mean final distance to the target \[m\].
    pub mean_final_distance_m: f64,
    /// First episode seed.
    pub first_seed: u64,
}

impl EvalSummary {
    /// Aggregates outcomes (at least one).
    pub fn from_outcomes(outcomes: &[EpisodeOutcome]) -> Self {
        let n = outcomes.len().max(1) as f64;
        let mut rets: Vec<f64> = outcomes.iter().map(|o| o.ret).collect();
        rets.sort_by(f64::total_cmp);
        let median = if rets.is_empty() {
            0.0
        } else if rets.len() % 2 == 1 {
            rets[rets.len() / 2]
        } else {
            0.5 * (rets[rets.len() / 2 - 1] + rets[rets.len() / 2])
        };
        let mean = rets.iter().sum::<f64>() / n;
        let var = rets.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n;
        EvalSummary {
            episodes: outcomes.len(),
            mean_return: mean,
            median_return: median,
            std_return: var.sqrt(),
            failure_rate: outcomes.iter().filter(|o| o.failure.is_some()).count() as f64 / n,
            mean_length: outcomes.iter().map(|o| o.length as f64).sum::<f64>() / n,
            arrival_rate: outcomes
                .iter()
                .filter(|o| o.failure.is_none() && o.final_distance_m <= ARRIVAL_RADIUS_M)
                .count() as f64
                / n,
            mean_final_distance_m: outcomes.iter().map(|o| o.final_distance_m).sum::<f64>() / n,
            first_seed: outcomes.first().map_or(0, |o| o.seed),
        }
    }
}

/// Flies one episode to its end with deterministic actions.
pub fn run_episode(
    policy: &mut dyn Policy,
    env: &mut Env,
    params: TaskParams,
    draws: EpisodeDraws,
    seed: u64,
) -> EpisodeOutcome {
    let mut obs = env.reset_with(params, draws, seed);
    policy.reset();
    let mut ret = 0.0;
    loop {
        let a = policy.act(&obs);
        let r = env.step(a);
        if env.steps() == 1 {
            policy.history_break();
        }
        ret += r.reward;
        obs = r.obs;
        if r.done {
            let s = env.frame_state();
            let t = env.target();
            let d = ((s.x - t[0]).powi(2) + (s.y - t[1]).powi(2)).sqrt() / crate::frames::PX_PER_M;
            return EpisodeOutcome {
                seed,
                ret,
                length: env.steps(),
                failure: r.failure,
                final_distance_m: d,
            };
        }
    }
}

/// Evaluates `policy` on `episodes` episodes with seeds `seed, seed+1, …`;
/// `params_for` gives each episode's task parameters (constant for a fixed
/// scenario, sampled for a randomised one).
pub fn evaluate(
    policy: &mut dyn Policy,
    params_for: impl Fn(u64) -> TaskParams,
    seed: u64,
    episodes: usize,
) -> (EvalSummary, Vec<EpisodeOutcome>) {
    let outcomes: Vec<EpisodeOutcome> = (0..episodes as u64)
        .map(|i| evaluate_episode(policy, &params_for, seed + i))
        .collect();
    (EvalSummary::from_outcomes(&outcomes), outcomes)
}

/// Episode `seed` of [`evaluate`]: the task of `params_for(seed)`, the
/// reference env's draws for that seed.
pub fn evaluate_episode(
    policy: &mut dyn Policy,
    params_for: impl Fn(u64) -> TaskParams,
    seed: u64,
) -> EpisodeOutcome {
    let params = params_for(seed);
    let draws = crate::sim::env::python_draws(seed, &params.mdp);
    run_episode(policy, &mut Env::new(params), params, draws, seed)
}

/// Evaluates a [`Demonstrator`] on episodes `seed, seed+1, …` of
/// `scenario`: a policy as [`evaluate`] does, the AUTO controller rebuilt
/// on each episode's true parameters.
pub fn evaluate_demonstrator(
    expert: &mut Demonstrator<'_>,
    scenario: &Scenario,
    seed: u64,
    episodes: usize,
) -> (EvalSummary, Vec<EpisodeOutcome>) {
    let mut env = Env::new(scenario.params);
    let outcomes: Vec<EpisodeOutcome> = (0..episodes as u64)
        .map(|i| {
            let s = seed + i;
            let params = scenario.episode_params(s);
            let draws = crate::sim::env::python_draws(s, &params.mdp);
            let mut pilot = None;
            let policy = expert.for_episode(&params, &mut pilot);
            run_episode(policy, &mut env, params, draws, s)
        })
        .collect();
    (EvalSummary::from_outcomes(&outcomes), outcomes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::seeds::EVALUATION_SEED;
    use crate::sim::{Action, Obs};

    struct Hover;
    impl Policy for Hover {
        fn act(&mut self, _: &Obs) -> Action {
            [0.0, 0.0]
        }
    }

    #[test]
    fn hover_falls_out_of_the_box() {
        // Constant hover thrust cannot recover from the throw and drifts out:
        // the reference measured a mean return of 267.6 and length 51.3 over
        // seeds 1000-1199.
        let (s, out) = evaluate(&mut Hover, |_| TaskParams::default(), EVALUATION_SEED, 200);
        assert_eq!(s.episodes, 200);
        assert!((s.mean_return - 267.6).abs() < 0.1, "{s:?}");
        assert!((s.mean_length - 51.3).abs() < 0.1, "{s:?}");
        assert!(s.failure_rate > 0.9);
        assert_eq!(out[3].seed, 1003);
        assert!(s.median_return <= s.mean_return * 2.0);
    }

    #[test]
    fn summary_statistics() {
        let o = |ret, failure, d| EpisodeOutcome {
            seed: 0,
            ret,
            length: 10,
            failure,
            final_distance_m: d,
        };
        let s = EvalSummary::from_outcomes(&[
            o(1.0, None, 0.1),
            o(3.0, Some(Failure::Tilt), 0.2),
            o(8.0, None, 0.9),
            o(4.0, None, 0.4),
        ]);
        assert_eq!(s.median_return, 3.5);
        assert_eq!(s.mean_return, 4.0);
        assert_eq!(s.failure_rate, 0.25);
        assert_eq!(s.arrival_rate, 0.5);
    }
}
