//! `metafly bench sim`: throughput of the exact simulator.
//!
//! Three figures, each the best of a few timed rounds:
//!
//! * raw physics: [`Drone::step`] with the hover thrust applied each step,
//!   comparable to pymunk's C `space.step` (≈ 300,000 steps/s);
//! * one env on one core: [`crate::sim::env::Env::step`] with auto-reset (so the 11 extra
//!   physics steps and the seeding of each episode's opening are included)
//!   under fixed pseudo-random actions, comparable to the Python env
//!   (≈ 20,000 steps/s);
//! * batched: [`VecEnv`] with the same actions, for several batch sizes and
//!   thread counts.
//!
//! The actions come from a precomputed table so the loop times the
//! simulator, not the random number generator.

use std::hint::black_box;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::sim::dynamics::{Drone, ARM, DT};
use crate::sim::scenario::Scenario;
use crate::sim::vec_env::VecEnv;
use crate::sim::Action;

/// Steps/s of the original Python env (gym + pymunk), for scale.
pub const PYTHON_ENV_STEPS_PER_S: f64 = 20_000.0;
/// Steps/s of pymunk's raw C solver (`space.step`) on this scene, for scale.
pub const PYMUNK_SPACE_STEPS_PER_S: f64 = 300_000.0;
/// The single-core target for `Env::step`.
pub const TARGET_ENV_STEPS_PER_S: f64 = 1_000_000.0;

/// What to measure.
#[derive(Clone, Debug)]
pub struct SimBenchConfig {
    /// Scenario of the env figures.
    pub scenario: Scenario,
    /// Time per round [s]; each figure is the best of `rounds`.
    pub round_s: f64,
    /// Rounds per figure.
    pub rounds: usize,
    /// Batch sizes of the `VecEnv` figures.
    pub batch_sizes: Vec<usize>,
    /// Thread counts of the `VecEnv` figures (0 = all cores).
    pub thread_counts: Vec<usize>,
}

impl Default for SimBenchConfig {
    fn default() -> Self {
        SimBenchConfig {
            scenario: Scenario::default(),
            round_s: 0.5,
            rounds: 3,
            batch_sizes: vec![16, 64, 256],
            thread_counts: vec![1, 2],
        }
    }
}

/// One throughput figure.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Rate {
    /// Steps per wall-clock second (env steps; physics steps for the raw figure).
    pub steps_per_s: f64,
    /// Wall-clock nanoseconds per step.
    pub ns_per_step: f64,
    /// CPU time this process got per wall second during the round (1.0 =
    /// one full core). Below the thread count the machine was shared and
    /// the wall figures understate the code. `None` off Linux.
    pub cpu_share: Option<f64>,
    /// Steps per CPU-second of the process (wall rate / `cpu_share`): the
    /// speed of the code itself on a shared machine. For several threads it
    /// includes the workers' waiting, so it is a lower bound.
    pub steps_per_cpu_s: Option<f64>,
}

impl Rate {
    fn new(steps: u64, wall: Duration, cpu_ns: Option<u64>) -> Self {
        let s = wall.as_secs_f64().max(1e-12);
        let cpu_s = cpu_ns.map(|ns| (ns as f64 * 1e-9).max(1e-12));
        Rate {
            steps_per_s: steps as f64 / s,
            ns_per_step: s * 1e9 / steps.max(1) as f64,
            cpu_share: cpu_s.map(|c| c / s),
            steps_per_cpu_s: cpu_s.map(|c| steps as f64 / c),
        }
    }

    /// The figure that best describes the code: per CPU-second when known.
    fn merit(&self) -> f64 {
        self.steps_per_cpu_s.unwrap_or(self.steps_per_s)
    }
}

/// CPU time of every thread of this process [ns], from the scheduler's
/// per-task run time (`/proc/self/task/*/schedstat`, first field).
fn process_cpu_ns() -> Option<u64> {
    let mut total = 0u64;
    for entry in std::fs::read_dir("/proc/self/task").ok()? {
        let path = entry.ok()?.path().join("schedstat");
        // A worker may exit between listing and reading; skip it.
        let Ok(text) = std::fs::read_to_string(path) else {
            continue;
        };
        total += text.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

/// One `VecEnv` figure.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BatchRate {
    /// Envs per batch.
    pub envs: usize,
    /// Threads used.
    pub threads: usize,
    /// Env steps per second over all envs.
    pub rate: Rate,
    /// Time of one `VecEnv::step` call [µs].
    pub us_per_batch: f64,
}

/// Everything `metafly bench sim` measured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimBenchReport {
    /// Scenario name of the env figures.
    pub scenario: String,
    /// `Drone::step` with hover thrust (physics steps).
    pub physics: Rate,
    /// `Env::step` with auto-reset, one env, one core.
    pub env: Rate,
    /// Mean episode length during the single-env run (random actions).
    pub mean_episode_len: f64,
    /// `VecEnv::step` figures.
    pub batched: Vec<BatchRate>,
}

/// A fixed table of pseudo-random actions in [-1, 1]².
fn action_table() -> Vec<Action> {
    let mut rng = ChaCha8Rng::seed_from_u64(0x6265_6e63);
    (0..4096)
        .map(|_| [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)])
        .collect()
}

/// Runs `body(chunk)` in chunks until `round_s` has passed; returns the best
/// rate over `rounds` rounds. `body` returns how many steps it ran.
fn best_of(rounds: usize, round_s: f64, mut body: impl FnMut() -> u64) -> Rate {
    let mut best: Option<Rate> = None;
    for _ in 0..rounds.max(1) {
        let cpu0 = process_cpu_ns();
        let t0 = Instant::now();
        let mut steps = 0;
        while t0.elapsed().as_secs_f64() < round_s {
            steps += body();
        }
        let wall = t0.elapsed();
        let cpu = process_cpu_ns().zip(cpu0).map(|(b, a)| b.saturating_sub(a));
        let r = Rate::new(steps, wall, cpu);
        if best.is_none_or(|b| r.merit() > b.merit()) {
            best = Some(r);
        }
    }
    best.unwrap_or(Rate::new(0, Duration::ZERO, None))
}

/// Raw physics: hover thrust and one `Drone::step`, as pymunk's `space.step`.
pub fn bench_physics(rounds: usize, round_s: f64) -> Rate {
    let mut drone = Drone::new(1.0, 1.0);
    drone.place(400.0, 400.0, 0.1);
    best_of(rounds, round_s, || {
        for _ in 0..10_000 {
            let mut f = drone.frame_mut();
            f.apply_force_at_local_point([0.0, 500.0], [-ARM, 0.0]);
            f.apply_force_at_local_point([0.0, 500.0], [ARM, 0.0]);
            drone.step(DT);
        }
        black_box(&drone);
        10_000
    })
}

/// One env, auto-reset, table actions; returns the rate and the mean episode length.
pub fn bench_env(scenario: &Scenario, rounds: usize, round_s: f64) -> (Rate, f64) {
    let table = action_table();
    let mut seed = 0u64;
    let (mut env, _) = scenario.make_env(seed);
    let mut i = 0usize;
    let (mut steps, mut episodes) = (0u64, 0u64);
    let rate = best_of(rounds, round_s, || {
        for _ in 0..10_000 {
            let r = env.step(table[i & 4095]);
            i = i.wrapping_add(1);
            if r.done {
                seed += 1;
                episodes += 1;
                black_box(scenario.reset(&mut env, seed));
            }
            black_box(&r);
        }
        steps += 10_000;
        10_000
    });
    (rate, steps as f64 / episodes.max(1) as f64)
}

/// `VecEnv` of `n` envs on `threads` threads, table actions.
pub fn bench_vec_env(
    scenario: &Scenario,
    n: usize,
    threads: usize,
    rounds: usize,
    round_s: f64,
) -> BatchRate {
    let table = action_table();
    let mut v = VecEnv::new(scenario.clone(), n, 0, threads);
    let mut actions = vec![[0.0f32; 2]; n];
    let mut offset = 0usize;
    let batches = (20_000 / n).max(1);
    let rate = best_of(rounds, round_s, || {
        for _ in 0..batches {
            for (j, a) in actions.iter_mut().enumerate() {
                *a = table[(offset + j) & 4095];
            }
            offset = offset.wrapping_add(n + 1);
            v.step(&actions);
            black_box(v.obs());
        }
        (batches * n) as u64
    });
    BatchRate {
        envs: n,
        threads: v.threads(),
        rate,
        us_per_batch: rate.ns_per_step * n as f64 / 1000.0,
    }
}

/// Runs every measurement of `cfg`.
pub fn run(cfg: &SimBenchConfig) -> SimBenchReport {
    let physics = bench_physics(cfg.rounds, cfg.round_s);
    let (env, mean_episode_len) = bench_env(&cfg.scenario, cfg.rounds, cfg.round_s);
    let mut batched = Vec::new();
    for &t in &cfg.thread_counts {
        for &n in &cfg.batch_sizes {
            batched.push(bench_vec_env(&cfg.scenario, n, t, cfg.rounds, cfg.round_s));
        }
    }
    SimBenchReport {
        scenario: cfg.scenario.name.clone(),
        physics,
        env,
        mean_episode_len,
        batched,
    }
}

/// `" (42.0 % CPU; 1234567 /CPU-s)"`, or nothing when CPU time is unknown.
fn cpu_note(r: &Rate) -> String {
    match (r.cpu_share, r.steps_per_cpu_s) {
        (Some(c), Some(s)) => format!("  cpu {:>5.2}  {:>9.0}/cpu-s", c, s),
        _ => String::new(),
    }
}

impl std::fmt::Display for SimBenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "metafly bench sim (scenario {:?}; best of timed rounds)",
            self.scenario
        )?;
        writeln!(
            f,
            "  (steps/s and ns/step are wall clock; cpu = cores this process got, /cpu-s = steps per CPU-second)"
        )?;
        let p = &self.physics;
        writeln!(
            f,
            "  physics  Drone::step + hover thrust  {:>10.0} steps/s {:>7.1} ns/step{}",
            p.steps_per_s,
            p.ns_per_step,
            cpu_note(p)
        )?;
        writeln!(
            f,
            "           = {:.1}x pymunk's C space.step (~{:.0}/s) per wall s, {:.1}x per CPU-s",
            p.steps_per_s / PYMUNK_SPACE_STEPS_PER_S,
            PYMUNK_SPACE_STEPS_PER_S,
            p.merit() / PYMUNK_SPACE_STEPS_PER_S
        )?;
        let e = &self.env;
        writeln!(
            f,
            "  env      Env::step, 1 core, reset    {:>10.0} steps/s {:>7.1} ns/step{}",
            e.steps_per_s,
            e.ns_per_step,
            cpu_note(e)
        )?;
        writeln!(
            f,
            "           = {:.0}x the Python env (~{:.0}/s) per wall s, {:.0}x per CPU-s; target {:.0}/s per core: {}",
            e.steps_per_s / PYTHON_ENV_STEPS_PER_S,
            PYTHON_ENV_STEPS_PER_S,
            e.merit() / PYTHON_ENV_STEPS_PER_S,
            TARGET_ENV_STEPS_PER_S,
            if e.merit() >= TARGET_ENV_STEPS_PER_S { "met" } else { "NOT met" }
        )?;
        writeln!(
            f,
            "           (random actions: mean episode {:.1} steps, so a step also carries {:.2} opening physics steps and 1/{:.0} of a reset)",
            self.mean_episode_len,
            11.0 / self.mean_episode_len.max(1.0),
            self.mean_episode_len
        )?;
        for b in &self.batched {
            writeln!(
                f,
                "  batched  VecEnv {:>4} envs, {} thr   {:>10.0} steps/s {:>7.1} ns/step{}  {:>7.1} us/batch  = {:.0}x Python env",
                b.envs,
                b.threads,
                b.rate.steps_per_s,
                b.rate.ns_per_step,
                cpu_note(&b.rate),
                b.us_per_batch,
                b.rate.steps_per_s / PYTHON_ENV_STEPS_PER_S
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tiny_run_reports_every_figure() {
        let cfg = SimBenchConfig {
            round_s: 0.001,
            rounds: 1,
            batch_sizes: vec![3],
            thread_counts: vec![1, 2],
            ..Default::default()
        };
        let r = run(&cfg);
        assert!(r.physics.steps_per_s > 0.0 && r.env.steps_per_s > 0.0);
        assert!(r.mean_episode_len >= 1.0 && r.mean_episode_len <= 500.0);
        assert_eq!(r.batched.len(), 2);
        assert_eq!((r.batched[1].envs, r.batched[1].threads), (3, 2));
        let text = r.to_string();
        assert!(text.contains("pymunk") && text.contains("VecEnv"), "{text}");
    }
}
