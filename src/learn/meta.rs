//! Tasks for meta-learning and the expert demonstrations that describe them.
//!
//! # Tasks
//!
//! A [`Task`] is one fixed MDP of a scenario's task distribution: the
//! scenario's dynamics and sensing parameters drawn once (the `[randomize]`
//! ranges of e.g. `sitl/scenarios/randomized.toml`, sampled with the task's
//! seed as [`Scenario::episode_params`] samples them per episode) and a
//! **target sub-zone**, a square covering `zone_fraction` of the scenario's
//! target square along each axis, placed uniformly inside it. Episodes of a
//! task differ only in start, throw and target within the zone (Python's
//! `random.seed(seed)` draws, as everywhere). So tasks differ in the
//! transition function (mass, inertia, motor gains, lag, wind, noise) and in
//! the reward's target distribution: the paper's `p(T) = p(R) × p(s₀)`
//! plus dynamics.
//!
//! # Demonstrations
//!
//! [`fly_demos`] flies a policy (the expert) on a scenario's episodes and
//! records every state–action pair, optionally with Gaussian noise added to
//! the executed action (the "low-quality demonstrations" of the paper's
//! Fig. 14: the noisy action is what is flown and recorded). An
//! [`ExpertPool`] is the paper's expert set `E`: a fixed list of tasks, each
//! with its own demonstrations `E_s` (Table 2: 1000 pairs, i.e. two full
//! episodes, per task), plus the discriminator's input normaliser fitted on
//! all of them.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::demos::{DemoPair, Demonstrator, Demos};
use super::eval::EpisodeOutcome;
use super::gail::{ExpertData, GailError};
use crate::policy::history::HistorySpec;
use crate::policy::normaliser::{Normaliser, RunningStats};
use crate::policy::Policy;
use crate::sim::env::Env;
use crate::sim::params::TaskParams;
use crate::sim::scenario::Scenario;
use crate::sim::OBS_DIM;

/// ChaCha stream of the target-zone draws ("zone").
const ZONE_STREAM: u64 = 0x7a6f_6e65;

/// One fixed task: its parameters (target square = the sub-zone).
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    /// The seed it was drawn with.
    pub seed: u64,
    /// Dynamics, sensing and MDP (with the sub-zone as target square).
    pub params: TaskParams,
}

impl Task {
    /// The task as a fixed scenario (for a [`crate::sim::vec_env::VecEnv`]).
    pub fn scenario(&self) -> Scenario {
        let [x0, x1] = self.params.mdp.target_x;
        let [y0, y1] = self.params.mdp.target_y;
        Scenario::fixed(
            &format!("task-{}", self.seed),
            &format!("meta-learning task: targets in x [{x0:.0}, {x1:.0}] y [{y0:.0}, {y1:.0}] px"),
            self.params,
        )
    }
}

/// The distribution tasks are drawn from.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskDistribution {
    /// Scenario whose parameters (and `[randomize]` ranges) tasks come from.
    pub base: Scenario,
    /// Side of the target sub-zone as a fraction of the target square's
    /// (1 = the whole square, as in the base scenario).
    pub zone_fraction: f64,
}

impl TaskDistribution {
    /// Tasks of `base` with sub-zones of `zone_fraction` (clamped to (0, 1]).
    pub fn new(base: Scenario, zone_fraction: f64) -> Self {
        let zone_fraction = if zone_fraction.is_finite() {
            zone_fraction.clamp(1e-3, 1.0)
        } else {
            1.0
        };
        TaskDistribution {
            base,
            zone_fraction,
        }
    }

    /// The task of `seed` (deterministic).
    pub fn sample(&self, seed: u64) -> Task {
        let mut params = self.base.episode_params(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(ZONE_STREAM);
        let f = self.zone_fraction;
        for range in [&mut params.mdp.target_x, &mut params.mdp.target_y] {
            let [lo, hi] = *range;
            let w = (hi - lo) * f;
            let u: f64 = rng.random();
            let start = lo + u * (hi - lo - w);
            *range = [start, start + w];
        }
        Task { seed, params }
    }
}

/// Flies `policy` on `episodes` episodes of `scenario` (seeds `first_seed,
/// first_seed + 1, …`) and records every pair; with `action_noise > 0` a
/// N(0, σ²) sample (from `noise_seed`) is added to each action before
/// clipping, and the noisy action is flown and recorded. Returns the pairs
/// (`done` on each episode's last) and the episodes' outcomes.
pub fn fly_demos(
    policy: &mut dyn Policy,
    scenario: &Scenario,
    first_seed: u64,
    episodes: usize,
    action_noise: f64,
    noise_seed: u64,
) -> (Vec<DemoPair>, Vec<EpisodeOutcome>) {
    fly_demos_by(
        &mut Demonstrator::Policy(policy),
        scenario,
        first_seed,
        episodes,
        action_noise,
        noise_seed,
    )
}

/// [`fly_demos`] with any [`Demonstrator`].
pub fn fly_demos_by(
    expert: &mut Demonstrator<'_>,
    scenario: &Scenario,
    first_seed: u64,
    episodes: usize,
    action_noise: f64,
    noise_seed: u64,
) -> (Vec<DemoPair>, Vec<EpisodeOutcome>) {
    let mut env = Env::new(scenario.params);
    let mut rng = ChaCha8Rng::seed_from_u64(noise_seed ^ 0x6e6f_6973);
    let noise = (action_noise > 0.0)
        .then(|| Normal::new(0.0, action_noise).ok())
        .flatten();
    let mut pairs = Vec::new();
    let mut outcomes = Vec::with_capacity(episodes);
    for e in 0..episodes {
        let seed = first_seed.wrapping_add(e as u64);
        let mut obs = scenario.reset(&mut env, seed);
        let mut pilot = None;
        let flier = expert.for_episode(&scenario.episode_params(seed), &mut pilot);
        flier.reset();
        let mut ret = 0.0;
        for t in 0u32.. {
            let mut a = flier.act(&obs);
            if let Some(n) = &noise {
                for v in &mut a {
                    *v = (*v as f64 + n.sample(&mut rng)).clamp(-1.0, 1.0) as f32;
                }
            }
            let r = env.step(a);
            if t == 0 {
                // The first step spans the throw and fall (as in
                // evaluation, crate::learn::eval::run_episode).
                flier.history_break();
            }
            ret += r.reward;
            pairs.push(DemoPair {
                episode: e as u32,
                t,
                obs,
                a,
                done: r.done,
            });
            obs = r.obs;
            if r.done {
                let s = env.frame_state();
                let tg = env.target();
                let d = ((s.x - tg[0]).powi(2) + (s.y - tg[1]).powi(2)).sqrt()
                    / crate::frames::PX_PER_M;
                outcomes.push(EpisodeOutcome {
                    seed,
                    ret,
                    length: env.steps(),
                    failure: r.failure,
                    final_distance_m: d,
                });
                break;
            }
        }
    }
    (pairs, outcomes)
}

/// One task of the expert set with its demonstrations.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertTask {
    /// The task.
    pub task: Task,
    /// Its demonstrations (`E_s`).
    pub data: ExpertData,
    /// Mean env return of the demonstrated episodes.
    pub mean_return: f64,
    /// Demonstrated episodes.
    pub episodes: usize,
}

/// The expert set `E`: tasks with their demonstrations.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertPool {
    /// The tasks.
    pub tasks: Vec<ExpertTask>,
    /// The discriminator's observation normaliser (all demonstrations).
    pub normaliser: Normaliser,
}

/// Seeds of demonstrated episodes: far from evaluation seeds (1000..) and
/// from training episodes (`2⁴⁰ + …`).
pub fn demo_seed_base(seed: u64) -> u64 {
    (1u64 << 42).wrapping_add(seed << 24)
}

impl ExpertPool {
    /// `n_tasks` tasks drawn from `dist` (task seeds from `seed`), each
    /// demonstrated by `expert` over `episodes_per_task` episodes with
    /// `action_noise` (0 = the expert as is); the pairs carry the inputs of
    /// a learner that reads a history of `history`.
    pub fn collect(
        expert: &mut Demonstrator<'_>,
        dist: &TaskDistribution,
        n_tasks: usize,
        episodes_per_task: usize,
        action_noise: f64,
        seed: u64,
        history: HistorySpec,
    ) -> Result<Self, GailError> {
        let mut tasks = Vec::with_capacity(n_tasks);
        for i in 0..n_tasks as u64 {
            let task = dist.sample(task_seed(seed, i));
            let sc = task.scenario();
            let first = demo_seed_base(seed).wrapping_add(i * episodes_per_task as u64);
            let (pairs, out) =
                fly_demos_by(expert, &sc, first, episodes_per_task, action_noise, first);
            let data = ExpertData::with_history(&pairs, task.params.mdp.max_steps, history)?;
            tasks.push(ExpertTask {
                mean_return: out.iter().map(|o| o.ret).sum::<f64>() / out.len().max(1) as f64,
                episodes: out.len(),
                task,
                data,
            });
        }
        Self::from_tasks(tasks)
    }

    /// A one-task pool: `scenario` as the task, described by a demo file
    /// (inputs rebuilt for a learner with a history of `history`).
    pub fn from_demos(
        scenario: &Scenario,
        demos: &Demos,
        history: HistorySpec,
    ) -> Result<Self, GailError> {
        let data = ExpertData::with_history(&demos.pairs, scenario.params.mdp.max_steps, history)?;
        Self::from_tasks(vec![ExpertTask {
            task: Task {
                seed: 0,
                params: scenario.params,
            },
            data,
            mean_return: f64::NAN,
            episodes: demos.episodes(),
        }])
    }

    /// A pool of given tasks; fits the discriminator's normaliser.
    pub fn from_tasks(tasks: Vec<ExpertTask>) -> Result<Self, GailError> {
        let mut s = RunningStats::new(OBS_DIM);
        for t in &tasks {
            for o in &t.data.obs {
                s.push(o);
            }
        }
        if s.count() == 0 {
            return Err(GailError::NoExpertPairs);
        }
        Ok(ExpertPool {
            normaliser: Normaliser::from_stats(&s).unwrap_or_default(),
            tasks,
        })
    }

    /// Total pairs.
    pub fn pairs(&self) -> usize {
        self.tasks.iter().map(|t| t.data.len()).sum()
    }

    /// Total demonstrated episodes (trajectories).
    pub fn trajectories(&self) -> usize {
        self.tasks.iter().map(|t| t.episodes).sum()
    }

    /// Mean env return of the demonstrations.
    pub fn mean_return(&self) -> f64 {
        let (mut s, mut n) = (0.0, 0usize);
        for t in &self.tasks {
            if t.mean_return.is_finite() {
                s += t.mean_return * t.episodes as f64;
                n += t.episodes;
            }
        }
        s / n.max(1) as f64
    }
}

/// The seed of the `i`-th task drawn by a run with `seed` (SplitMix64 of
/// both, so nearby run seeds give unrelated tasks).
pub fn task_seed(seed: u64, i: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(i)
        .wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::demos::Demonstrator;
    use crate::sim::{Action, Obs};

    struct Hover;
    impl Policy for Hover {
        fn act(&mut self, _: &Obs) -> Action {
            [0.0, 0.0]
        }
    }

    #[test]
    fn tasks_are_deterministic_with_sub_zones_inside_the_target_square() {
        let base = Scenario::shipped("randomized").unwrap();
        let dist = TaskDistribution::new(base.clone(), 0.3);
        let a = dist.sample(17);
        assert_eq!(a, dist.sample(17));
        assert_ne!(a.params, dist.sample(18).params);
        for s in 0..50 {
            let t = dist.sample(task_seed(5, s));
            for (r, full) in [
                (t.params.mdp.target_x, base.params.mdp.target_x),
                (t.params.mdp.target_y, base.params.mdp.target_y),
            ] {
                assert!(r[0] >= full[0] && r[1] <= full[1] && r[0] < r[1]);
                assert!(((r[1] - r[0]) - 0.3 * (full[1] - full[0])).abs() < 1e-9);
            }
            let m = t.params.dynamics.mass_scale;
            assert!((0.8..=1.3).contains(&m));
            t.scenario().validate().unwrap();
        }
        // The whole square: only the dynamics are drawn.
        let whole = TaskDistribution::new(base.clone(), 1.0).sample(3);
        assert_eq!(whole.params.mdp, base.params.mdp);
    }

    #[test]
    fn demos_record_every_step_and_mark_episode_ends() {
        let sc = Scenario::shipped("default").unwrap();
        let (pairs, out) = fly_demos(&mut Hover, &sc, 1000, 3, 0.0, 0);
        assert_eq!(out.len(), 3);
        assert_eq!(
            pairs.len(),
            out.iter().map(|o| o.length as usize).sum::<usize>()
        );
        assert_eq!(pairs.iter().filter(|p| p.done).count(), 3);
        assert!(pairs.iter().all(|p| p.a == [0.0, 0.0]));
        // The same episodes as the evaluator's (hover fails on every one of these).
        let (s, _) = crate::learn::eval::evaluate(&mut Hover, |_| sc.params, 1000, 3);
        let mean = out.iter().map(|o| o.ret).sum::<f64>() / 3.0;
        assert!((s.mean_return - mean).abs() < 1e-9);
        // Noise changes what is flown and stays in [-1, 1].
        let (noisy, _) = fly_demos(&mut Hover, &sc, 1000, 1, 0.5, 1);
        assert!(noisy.iter().any(|p| p.a != [0.0, 0.0]));
        assert!(noisy.iter().all(|p| p.a.iter().all(|v| v.abs() <= 1.0)));
    }

    #[test]
    fn pool_collects_tasks_and_counts_failures() {
        let dist = TaskDistribution::new(Scenario::shipped("randomized").unwrap(), 0.5);
        let pool = ExpertPool::collect(
            &mut Demonstrator::Policy(&mut Hover),
            &dist,
            3,
            2,
            0.0,
            9,
            HistorySpec::NONE,
        )
        .unwrap();
        assert_eq!(pool.tasks.len(), 3);
        assert_eq!(pool.trajectories(), 6);
        // Hovering always falls: every episode is a failure end.
        assert!(pool.tasks.iter().all(|t| t.data.failure_ends == 2));
        assert!(pool.pairs() > 6 && pool.mean_return() > 0.0);
        assert_ne!(pool.tasks[0].task, pool.tasks[1].task);
    }
}
