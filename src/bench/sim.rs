//! `metafly bench sim`: throughput of the exact simulator.
//!
//! Figures, each the best of a few timed rounds:
//!
//! * raw physics: [`Drone::step`] with the hover thrust applied each step,
//!   comparable to pymunk's C `space.step` (≈ 300,000 steps/s);
//! * seeding: one episode's MT19937 seeding and draws ([`python_draws`]),
//!   the part of a reset that does not depend on the lane width, alone and
//!   batched ([`SeedPrefix::batch`], as [`VecEnv`] seeds);
//! * one env on one core: [`Env::step`] with auto-reset (so the 11 extra
//!   physics steps and the seeding of each episode's opening are included)
//!   under fixed pseudo-random actions, comparable to the Python env
//!   (≈ 20,000 steps/s);
//! * lanes on one core: [`EnvLanes<L>`] for several `L`, every lane
//!   auto-reset as in [`VecEnv`]; the best of these is the headline "env
//!   steps/s on one core";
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
use crate::sim::env::{draw_episode, python_draws, Env, EnvLanes};
use crate::sim::rng::{SeedPrefix, SEED_BATCH};
use crate::sim::scenario::Scenario;
use crate::sim::vec_env::VecEnv;
use crate::sim::Action;

/// Steps/s of the original Python env (gym + pymunk), for scale.
pub const PYTHON_ENV_STEPS_PER_S: f64 = 20_000.0;
/// Steps/s of pymunk's raw C solver (`space.step`) on this scene, for scale.
pub const PYMUNK_SPACE_STEPS_PER_S: f64 = 300_000.0;
/// The single-core target: env steps per second on one core.
pub const TARGET_ENV_STEPS_PER_S: f64 = 1_000_000.0;
/// Lane widths [`bench_lanes`] can run (each is its own compiled width).
pub const LANE_WIDTHS: [usize; 5] = [1, 2, 4, 8, 16];

/// What to measure.
#[derive(Clone, Debug)]
pub struct SimBenchConfig {
    /// Scenario of the env figures.
    pub scenario: Scenario,
    /// Time per round \[s\]; each figure is the best of `rounds`.
    pub round_s: f64,
    /// Rounds per figure.
    pub rounds: usize,
    /// Lane widths of the `EnvLanes` figures (each in [`LANE_WIDTHS`]).
    pub lane_widths: Vec<usize>,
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
            lane_widths: vec![1, 4, 8, 16],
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

/// CPU time of every thread of this process \[ns\], from the scheduler's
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
    /// Time of one `VecEnv::step` call \[µs\].
    pub us_per_batch: f64,
}

/// One `EnvLanes<L>` figure: one core, every lane auto-reset.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LaneRate {
    /// Lanes `L`.
    pub lanes: usize,
    /// Env steps per second over all lanes.
    pub rate: Rate,
    /// Mean episode length during the run.
    pub mean_episode_len: f64,
}

/// Everything `metafly bench sim` measured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimBenchReport {
    /// Scenario name of the env figures.
    pub scenario: String,
    /// `Drone::step` with hover thrust (physics steps).
    pub physics: Rate,
    /// `python_draws(seed)`: episode seedings (MT19937 + draws) per second.
    pub seeding: Rate,
    /// The same, [`SEED_BATCH`] seeds at a time as `VecEnv` seeds them.
    pub seeding_batched: Rate,
    /// `Env::step` with auto-reset, one env, one core.
    pub env: Rate,
    /// Mean episode length during the single-env run (random actions).
    pub mean_episode_len: f64,
    /// `EnvLanes<L>::step` figures, one core.
    pub lanes: Vec<LaneRate>,
    /// `VecEnv::step` figures.
    pub batched: Vec<BatchRate>,
}

impl SimBenchReport {
    /// The headline single-core figure: the fastest of the scalar env and
    /// the lane figures, by steps per CPU-second, with its lane count
    /// (`None` = the scalar [`Env`]).
    pub fn one_core_best(&self) -> (Option<usize>, Rate) {
        let mut best = (None, self.env);
        for l in &self.lanes {
            if l.rate.merit() > best.1.merit() {
                best = (Some(l.lanes), l.rate);
            }
        }
        best
    }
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

/// Episode seedings: `python_draws` for consecutive seeds.
pub fn bench_seeding(scenario: &Scenario, rounds: usize, round_s: f64) -> Rate {
    let mdp = scenario.params.mdp;
    let mut seed = 0u64;
    best_of(rounds, round_s, || {
        for _ in 0..1000 {
            black_box(python_draws(black_box(seed), &mdp));
            seed += 1;
        }
        1000
    })
}

/// Episode seedings `K` at a time ([`SeedPrefix::batch`]) and the draws
/// from them; rate in seeds per second.
pub fn bench_seeding_batched<const K: usize>(
    scenario: &Scenario,
    rounds: usize,
    round_s: f64,
) -> Rate {
    let mdp = scenario.params.mdp;
    let mut seed = 0u64;
    best_of(rounds, round_s, || {
        for _ in 0..(1024 / K).max(1) {
            let seeds: [u64; K] = std::array::from_fn(|l| seed + l as u64);
            for p in SeedPrefix::batch(black_box(&seeds)) {
                black_box(draw_episode(&mut p.draws(), &mdp));
            }
            seed += K as u64;
        }
        ((1024 / K).max(1) * K) as u64
    })
}

/// One env, auto-reset, table actions; returns the rate and the mean episode length.
pub fn bench_env(scenario: &Scenario, rounds: usize, round_s: f64) -> (Rate, f64) {
    let table = action_table();
    let mut seed = 0u64;
    let (mut env, _): (Env, _) = scenario.make_env(seed);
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

/// `L` lanes on one core, each auto-reset to the next seed with its own
/// episode parameters and batched seeding (as `VecEnv` does), table actions.
fn bench_lanes_of<const L: usize>(scenario: &Scenario, rounds: usize, round_s: f64) -> LaneRate {
    let table = action_table();
    let mut lanes = EnvLanes::<L>::new(scenario.params);
    // Consecutive seeds, their MT19937 prefixes computed SEED_BATCH at a
    // time ahead of the resets, as VecEnv does.
    let mut next_seed = 0u64;
    let mut queue = [SeedPrefix::new(0); SEED_BATCH];
    let mut queued = 0usize;
    let mut reset = |lanes: &mut EnvLanes<L>, k: usize| {
        if queued == 0 {
            let seeds: [u64; SEED_BATCH] = std::array::from_fn(|q| next_seed + q as u64);
            queue = SeedPrefix::batch(&seeds);
            queued = SEED_BATCH;
            next_seed += SEED_BATCH as u64;
        }
        let pre = queue[SEED_BATCH - queued];
        queued -= 1;
        let seed = pre.seed();
        let p = scenario.episode_params(seed);
        let draws = draw_episode(&mut pre.draws(), &p.mdp);
        black_box(lanes.reset_lane(k, p, draws, seed));
    };
    for k in 0..L {
        reset(&mut lanes, k);
    }
    let calls = (10_000 / L).max(1);
    let mut i = 0usize;
    let (mut steps, mut episodes) = (0u64, 0u64);
    let rate = best_of(rounds, round_s, || {
        for _ in 0..calls {
            let actions: [Action; L] = std::array::from_fn(|k| table[(i + k) & 4095]);
            i = i.wrapping_add(L);
            let results = lanes.step(&actions);
            for (k, r) in results.iter().enumerate() {
                if r.done {
                    episodes += 1;
                    reset(&mut lanes, k);
                }
            }
            black_box(&results);
        }
        steps += (calls * L) as u64;
        (calls * L) as u64
    });
    LaneRate {
        lanes: L,
        rate,
        mean_episode_len: steps as f64 / episodes.max(1) as f64,
    }
}

/// `EnvLanes<lanes>` on one core with auto-reset; `None` unless `lanes` is
/// one of [`LANE_WIDTHS`].
pub fn bench_lanes(
    scenario: &Scenario,
    lanes: usize,
    rounds: usize,
    round_s: f64,
) -> Option<LaneRate> {
    Some(match lanes {
        1 => bench_lanes_of::<1>(scenario, rounds, round_s),
        2 => bench_lanes_of::<2>(scenario, rounds, round_s),
        4 => bench_lanes_of::<4>(scenario, rounds, round_s),
        8 => bench_lanes_of::<8>(scenario, rounds, round_s),
        16 => bench_lanes_of::<16>(scenario, rounds, round_s),
        _ => return None,
    })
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

/// Runs every measurement of `cfg`; lane widths outside [`LANE_WIDTHS`]
/// are skipped.
pub fn run(cfg: &SimBenchConfig) -> SimBenchReport {
    let physics = bench_physics(cfg.rounds, cfg.round_s);
    let seeding = bench_seeding(&cfg.scenario, cfg.rounds, cfg.round_s);
    let seeding_batched =
        bench_seeding_batched::<SEED_BATCH>(&cfg.scenario, cfg.rounds, cfg.round_s);
    let (env, mean_episode_len) = bench_env(&cfg.scenario, cfg.rounds, cfg.round_s);
    let lanes = cfg
        .lane_widths
        .iter()
        .filter_map(|&l| bench_lanes(&cfg.scenario, l, cfg.rounds, cfg.round_s))
        .collect();
    let mut batched = Vec::new();
    for &t in &cfg.thread_counts {
        for &n in &cfg.batch_sizes {
            batched.push(bench_vec_env(&cfg.scenario, n, t, cfg.rounds, cfg.round_s));
        }
    }
    SimBenchReport {
        scenario: cfg.scenario.name.clone(),
        physics,
        seeding,
        seeding_batched,
        env,
        mean_episode_len,
        lanes,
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

/// `"EnvLanes<8>"` or `"Env"`.
fn path_name(lanes: Option<usize>) -> String {
    lanes.map_or("Env (scalar)".to_string(), |l| format!("EnvLanes<{l}>"))
}

impl std::fmt::Display for SimBenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "metafly bench sim (scenario {:?}; best of timed rounds)",
            self.scenario
        )?;
        let (lanes, best) = self.one_core_best();
        let per_cpu = best.merit();
        writeln!(
            f,
            "\n  ENV STEPS/S ON ONE CORE: {:.0} per CPU-second ({}, auto-reset, random actions)",
            per_cpu,
            path_name(lanes)
        )?;
        writeln!(
            f,
            "    target {:.0}: {}; = {:.0}x the Python env (~{:.0}/s), {:.1}x pymunk's C space.step (~{:.0}/s)",
            TARGET_ENV_STEPS_PER_S,
            if per_cpu >= TARGET_ENV_STEPS_PER_S { "met" } else { "NOT met" },
            per_cpu / PYTHON_ENV_STEPS_PER_S,
            PYTHON_ENV_STEPS_PER_S,
            per_cpu / PYMUNK_SPACE_STEPS_PER_S,
            PYMUNK_SPACE_STEPS_PER_S
        )?;
        writeln!(
            f,
            "    wall clock {:.0} steps/s with {:.2} of a core (the machine's other load takes the rest)\n",
            best.steps_per_s,
            best.cpu_share.unwrap_or(f64::NAN)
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
        let s = &self.seeding;
        writeln!(
            f,
            "  seeding  python_draws (MT19937)     {:>10.0} seeds/s {:>7.1} ns/seed{}",
            s.steps_per_s,
            s.ns_per_step,
            cpu_note(s)
        )?;
        let s = &self.seeding_batched;
        writeln!(
            f,
            "           {:>2} seeds at a time (VecEnv) {:>10.0} seeds/s {:>7.1} ns/seed{}",
            SEED_BATCH,
            s.steps_per_s,
            s.ns_per_step,
            cpu_note(s)
        )?;
        let e = &self.env;
        writeln!(
            f,
            "  env      Env::step, 1 core, reset    {:>10.0} steps/s {:>7.1} ns/step{}  = {:.0}x Python env per CPU-s",
            e.steps_per_s,
            e.ns_per_step,
            cpu_note(e),
            e.merit() / PYTHON_ENV_STEPS_PER_S
        )?;
        writeln!(
            f,
            "           (random actions: mean episode {:.1} steps, so a step also carries {:.2} opening physics steps and 1/{:.0} of a reset)",
            self.mean_episode_len,
            11.0 / self.mean_episode_len.max(1.0),
            self.mean_episode_len
        )?;
        for l in &self.lanes {
            writeln!(
                f,
                "  lanes    EnvLanes<{:>2}>, 1 core, reset {:>9.0} steps/s {:>7.1} ns/step{}  = {:.0}x Python env per CPU-s",
                l.lanes,
                l.rate.steps_per_s,
                l.rate.ns_per_step,
                cpu_note(&l.rate),
                l.rate.merit() / PYTHON_ENV_STEPS_PER_S
            )?;
        }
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
            lane_widths: vec![1, 8, 3],
            batch_sizes: vec![3],
            thread_counts: vec![1, 2],
            ..Default::default()
        };
        let r = run(&cfg);
        assert!(r.physics.steps_per_s > 0.0 && r.env.steps_per_s > 0.0);
        assert!(r.seeding.steps_per_s > 0.0 && r.seeding_batched.steps_per_s > 0.0);
        assert!(r.mean_episode_len >= 1.0 && r.mean_episode_len <= 500.0);
        // Width 3 is not compiled: skipped.
        let widths: Vec<usize> = r.lanes.iter().map(|l| l.lanes).collect();
        assert_eq!(widths, [1, 8]);
        assert!(r.lanes.iter().all(|l| l.rate.steps_per_s > 0.0));
        assert_eq!(r.batched.len(), 2);
        assert_eq!((r.batched[1].envs, r.batched[1].threads), (3, 2));
        let text = r.to_string();
        assert!(text.contains("pymunk") && text.contains("VecEnv"), "{text}");
        assert!(text.contains("ENV STEPS/S ON ONE CORE"), "{text}");
        assert!(text.contains("EnvLanes< 8>"), "{text}");
    }

    #[test]
    fn the_headline_is_the_best_single_core_figure() {
        let rate = |per_cpu: f64| Rate {
            steps_per_s: per_cpu / 2.0,
            ns_per_step: 2e9 / per_cpu,
            cpu_share: Some(0.5),
            steps_per_cpu_s: Some(per_cpu),
        };
        let lane = |lanes, per_cpu| LaneRate {
            lanes,
            rate: rate(per_cpu),
            mean_episode_len: 50.0,
        };
        let mut r = SimBenchReport {
            scenario: "default".into(),
            physics: rate(1.2e6),
            seeding: rate(4e5),
            seeding_batched: rate(2.7e6),
            env: rate(1.0e6),
            mean_episode_len: 50.0,
            lanes: vec![lane(1, 0.9e6), lane(8, 2.5e6), lane(16, 2.1e6)],
            batched: vec![],
        };
        assert_eq!(r.one_core_best(), (Some(8), rate(2.5e6)));
        let text = r.to_string();
        assert!(
            text.contains("2500000 per CPU-second (EnvLanes<8>"),
            "{text}"
        );
        assert!(
            text.contains("target 1000000: met; = 125x the Python env"),
            "{text}"
        );
        assert!(text.contains("8.3x pymunk"), "{text}");
        r.lanes.clear();
        r.env = rate(0.8e6);
        assert_eq!(r.one_core_best(), (None, rate(0.8e6)));
        assert!(r.to_string().contains("Env (scalar)"));
        assert!(r.to_string().contains("NOT met"));
    }
}
