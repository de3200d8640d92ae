//! Reproducible evaluation of a [`Controller`] on the drone2d return: the
//! same seeds, the same env, the same statistics every time.

use std::ops::Range;

use super::Controller;
use crate::policy::Policy;
use crate::sim::env::{Env, Phase};
use crate::sim::params::TaskParams;

/// How one episode went.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeOutcome {
    /// Episode seed (`Env::reset_seeded`).
    pub seed: u64,
    /// Sum of rewards.
    pub ret: f64,
    /// `step()` calls until done.
    pub steps: u32,
    /// Ended in failure (reward −10).
    pub failed: bool,
    /// Distance to the target at the end \[px\].
    pub final_distance: f64,
}

/// Statistics over a seed range.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalStats {
    /// Mean return.
    pub mean: f64,
    /// Median return (mean of the middle two for an even count).
    pub median: f64,
    /// Fraction of episodes that ended in failure.
    pub failure_rate: f64,
    /// Mean episode length \[steps\].
    pub mean_len: f64,
    /// Every episode, in seed order.
    pub episodes: Vec<EpisodeOutcome>,
}

/// Runs one episode of `params` with seed `seed`. The throw and fall
/// sub-steps run first with the motors off (exactly as the first
/// `Env::step` would), so the controller acts on the state it can control;
/// every action step then goes through `Env::step`.
pub fn run_episode<C: Controller + ?Sized>(
    ctrl: &mut C,
    params: &TaskParams,
    seed: u64,
) -> EpisodeOutcome {
    let mut env = Env::new(*params);
    env.reset_seeded(seed);
    ctrl.reset(params);
    while env.phase() != Phase::Active {
        env.substep([0.0, 0.0]);
    }
    let mut ret = 0.0;
    loop {
        let a = ctrl.act(&env.frame_state(), env.target());
        let r = env.step(a);
        ret += r.reward;
        if r.done {
            let s = env.frame_state();
            let t = env.target();
            return EpisodeOutcome {
                seed,
                ret,
                steps: env.steps(),
                failed: r.failure.is_some(),
                final_distance: (s.x - t[0]).hypot(s.y - t[1]),
            };
        }
    }
}

/// Evaluates `ctrl` on every seed of `seeds` with `params`.
pub fn evaluate<C: Controller + ?Sized>(
    ctrl: &mut C,
    params: &TaskParams,
    seeds: Range<u64>,
) -> EvalStats {
    let episodes: Vec<EpisodeOutcome> = seeds.map(|k| run_episode(ctrl, params, k)).collect();
    summarize(episodes)
}

/// The tasks the AUTO controller is measured on, by name: the reference
/// task and four shifted dynamics (heavier by 30 %, rear motor at 75 %
/// gain, a 150-unit head wind pushing +x, 80 ms motor lag).
pub fn benchmark_tasks() -> Vec<(&'static str, TaskParams)> {
    let base = TaskParams::default();
    let mut heavy = base;
    heavy.dynamics.mass_scale = 1.3;
    let mut weak_rear = base;
    weak_rear.dynamics.motor_gain = [0.75, 1.0];
    let mut wind = base;
    wind.dynamics.wind = [150.0, 0.0];
    let mut lag = base;
    lag.dynamics.motor_lag_s = 0.08;
    vec![
        ("default", base),
        ("heavy_1.3", heavy),
        ("weak_rear_0.75", weak_rear),
        ("wind_150", wind),
        ("lag_0.08s", lag),
    ]
}

/// Statistics of finished episodes (all zeros for none).
pub fn summarize(episodes: Vec<EpisodeOutcome>) -> EvalStats {
    let n = episodes.len();
    if n == 0 {
        return EvalStats {
            mean: 0.0,
            median: 0.0,
            failure_rate: 0.0,
            mean_len: 0.0,
            episodes,
        };
    }
    let nf = n as f64;
    let mean = episodes.iter().map(|e| e.ret).sum::<f64>() / nf;
    let mut rets: Vec<f64> = episodes.iter().map(|e| e.ret).collect();
    rets.sort_by(f64::total_cmp);
    let median = if n % 2 == 1 {
        rets[n / 2]
    } else {
        (rets[n / 2 - 1] + rets[n / 2]) / 2.0
    };
    let failure_rate = episodes.iter().filter(|e| e.failed).count() as f64 / nf;
    let mean_len = episodes.iter().map(|e| e.steps as f64).sum::<f64>() / nf;
    EvalStats {
        mean,
        median,
        failure_rate,
        mean_len,
        episodes,
    }
}

/// Runs `policy` through the plain gym protocol: `Env::step` from the
/// first call (the first action is chosen on the pre-throw observation, as
/// the reference PPO agent's is). `on_reset` runs before each episode.
pub fn evaluate_policy<P: Policy + ?Sized>(
    policy: &mut P,
    params: &TaskParams,
    seeds: Range<u64>,
    mut on_reset: impl FnMut(&mut P),
) -> EvalStats {
    let mut env = Env::new(*params);
    let episodes = seeds
        .map(|seed| {
            let mut obs = env.reset_seeded(seed);
            policy.reset();
            on_reset(policy);
            let mut ret = 0.0;
            loop {
                let r = env.step(policy.act(&obs));
                if env.steps() == 1 {
                    policy.history_break();
                }
                ret += r.reward;
                obs = r.obs;
                if r.done {
                    let s = env.frame_state();
                    let t = env.target();
                    break EpisodeOutcome {
                        seed,
                        ret,
                        steps: env.steps(),
                        failed: r.failure.is_some(),
                        final_distance: (s.x - t[0]).hypot(s.y - t[1]),
                    };
                }
            }
        })
        .collect();
    summarize(episodes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Auto, Cascade, ObsPilot};

    fn line(name: &str, s: &EvalStats) -> String {
        format!(
            "{name:16} mean {:7.1}  median {:7.1}  failures {:5.1} %  mean length {:5.1}",
            s.mean,
            s.median,
            100.0 * s.failure_rate,
            s.mean_len
        )
    }

    #[test]
    fn auto_clears_the_lower_bar_on_50_seeds() {
        let p = TaskParams::default();
        let s = evaluate(&mut Auto::new(&p), &p, 1000..1050);
        assert!(
            s.mean >= 6000.0 && s.failure_rate <= 0.05,
            "{}",
            line("default", &s)
        );
        assert_eq!(s.episodes.len(), 50);
    }

    #[test]
    fn evaluation_is_deterministic() {
        let p = TaskParams::default();
        let mut first = Auto::new(&p);
        let a = evaluate(&mut first, &p, 1036..1042);
        let b = evaluate(&mut Auto::new(&p), &p, 1036..1042);
        assert_eq!(a, b);
        // The random recovery planner took part.
        assert!(first.planned_steps() > 0);
    }

    /// The measurement behind the report: seeds 1000–1199 on the reference
    /// task and on each shifted task. Prints the table; asserts the goals
    /// on the reference task and loose bars on the shifted ones.
    #[test]
    fn auto_report_on_benchmark_tasks() {
        for (name, p) in benchmark_tasks() {
            let s = evaluate(&mut Auto::new(&p), &p, 1000..1200);
            let failed: Vec<u64> = s
                .episodes
                .iter()
                .filter(|e| e.failed)
                .map(|e| e.seed)
                .collect();
            println!("{}  failed seeds {failed:?}", line(name, &s));
            if name == "default" {
                assert!(
                    s.mean >= 7500.0 && s.failure_rate <= 0.02,
                    "{}",
                    line(name, &s)
                );
            } else {
                assert!(
                    s.mean >= 6500.0 && s.failure_rate <= 0.10,
                    "{}",
                    line(name, &s)
                );
            }
        }
    }

    #[test]
    fn planner_lowers_failures_against_the_bare_cascade() {
        let p = TaskParams::default();
        let bare = evaluate(&mut Cascade::new(&p), &p, 1000..1100);
        let auto = evaluate(&mut Auto::new(&p), &p, 1000..1100);
        assert!(
            auto.failure_rate < bare.failure_rate,
            "{} vs {}",
            line("auto", &auto),
            line("cascade", &bare)
        );
    }

    #[test]
    fn obs_pilot_flies_from_observations_alone() {
        let p = TaskParams::default();
        let s = evaluate_policy(&mut ObsPilot::new(&p), &p, 1000..1050, |pilot| {
            pilot.reset()
        });
        println!("{}", line("obs_pilot", &s));
        assert!(
            s.mean >= 6000.0 && s.failure_rate <= 0.08,
            "{}",
            line("obs_pilot", &s)
        );
    }

    #[test]
    fn summary_statistics() {
        let e = |seed, ret, failed| EpisodeOutcome {
            seed,
            ret,
            steps: 10,
            failed,
            final_distance: 0.0,
        };
        let s = summarize(vec![
            e(0, 1.0, false),
            e(1, 3.0, true),
            e(2, 10.0, false),
            e(3, 2.0, false),
        ]);
        assert_eq!(s.mean, 4.0);
        assert_eq!(s.median, 2.5);
        assert_eq!(s.failure_rate, 0.25);
        assert_eq!(s.mean_len, 10.0);
        assert_eq!(summarize(vec![]).mean, 0.0);
    }
}
