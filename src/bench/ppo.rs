//! `metafly bench ppo`: PPO training throughput in env steps per second
//! *including* the updates, for Stable-Baselines3's default schedule and
//! for this crate's fast schedule, beside the achieved GFLOP/s and the
//! ratio to the measured SB3 anchor.
//!
//! Each schedule trains from scratch on the default scenario for a warm-up
//! of a few iterations, then for a timed span of whole iterations (rollout,
//! GAE and every epoch of minibatch updates). FLOPs count the networks'
//! work only, with [`Mlp::forward_flops`] and [`Mlp::backward_flops`]:
//! per rollout step one actor and one critic forward per env (plus the
//! critic on the final observations), per epoch one forward and backward of
//! both networks over the whole rollout. Physics, sampling and Adam are
//! time without FLOPs, so the overall GFLOP/s is a lower bound of what the
//! kernels run at; the update-phase figure isolates them.

use std::fmt;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::learn::ppo::{Ppo, PpoConfig};
use crate::nn::Mlp;
use crate::sim::scenario::Scenario;
use crate::sim::vec_env::VecEnv;

/// SB3 2.9 PPO with the default `MlpPolicy` on one torch thread, trained on
/// the original Python drone2d env on this machine [env steps/s].
pub const SB3_ANCHOR_STEPS_PER_S: [f64; 2] = [1300.0, 1530.0];

/// What to measure.
#[derive(Clone, Debug)]
pub struct PpoBenchConfig {
    /// Timed seconds per schedule (whole iterations, at least one).
    pub seconds: f64,
    /// Untimed iterations before the timed span.
    pub warmup_iters: usize,
    /// Env threads (2 = both cores of the reference machine).
    pub threads: usize,
    /// Scenario trained on.
    pub scenario: Scenario,
}

impl Default for PpoBenchConfig {
    fn default() -> Self {
        PpoBenchConfig {
            seconds: 5.0,
            warmup_iters: 3,
            threads: 2,
            scenario: Scenario::default(),
        }
    }
}

/// Figures of one schedule.
#[derive(Clone, Debug, Serialize)]
pub struct ScheduleFigures {
    /// Schedule name.
    pub name: String,
    /// Its configuration.
    pub config: PpoConfig,
    /// Timed iterations.
    pub iterations: usize,
    /// Env steps in the timed span.
    pub env_steps: u64,
    /// Timed wall time \[s\].
    pub seconds: f64,
    /// Env steps per second including the updates.
    pub steps_per_s: f64,
    /// Share of the time spent collecting rollouts (the rest is GAE and
    /// the updates).
    pub rollout_share: f64,
    /// Network GFLOP/s over the whole iteration.
    pub gflops: f64,
    /// Network GFLOP/s of the update phase alone.
    pub update_gflops: f64,
    /// `steps_per_s` over the SB3 anchor's `[high, low]`.
    pub vs_sb3: [f64; 2],
}

/// Everything `metafly bench ppo` measures.
#[derive(Clone, Debug, Serialize)]
pub struct PpoReport {
    /// Env threads.
    pub threads: usize,
    /// The SB3 anchor [env steps/s].
    pub sb3_anchor: [f64; 2],
    /// One entry per schedule.
    pub schedules: Vec<ScheduleFigures>,
}

/// Network FLOPs of one PPO iteration of `cfg`: (rollout, update).
pub fn iteration_flops(cfg: &PpoConfig) -> (f64, f64) {
    let model = cfg.model();
    let critic: &Mlp = model.critic.as_ref().expect("PPO model has a critic");
    let n = cfg.rollout_len();
    let rollout = cfg.n_steps as f64
        * (model.actor.forward_flops(cfg.n_envs) + critic.forward_flops(cfg.n_envs))
        + critic.forward_flops(cfg.n_envs);
    let pass = |m: &Mlp| m.forward_flops(n) + m.backward_flops(n, false);
    let update = cfg.n_epochs as f64 * (pass(&model.actor) + pass(critic));
    (rollout, update)
}

/// Trains `cfg` from scratch and times whole iterations.
pub fn measure(name: &str, cfg: &PpoConfig, bench: &PpoBenchConfig) -> ScheduleFigures {
    let mut cfg = cfg.clone();
    cfg.threads = bench.threads;
    // Annealing horizon far away, so the learning rate stays put.
    let mut ppo = Ppo::new(cfg.clone(), 1, u64::MAX / 2);
    let mut venv = VecEnv::new(bench.scenario.clone(), cfg.n_envs, 1 << 40, cfg.threads);
    for _ in 0..bench.warmup_iters {
        ppo.iterate(&mut venv);
    }
    let budget = Duration::from_secs_f64(bench.seconds);
    let (mut rollout_t, mut total_t) = (Duration::ZERO, Duration::ZERO);
    let mut iterations = 0;
    while iterations == 0 || total_t < budget {
        let t0 = Instant::now();
        ppo.collect(&mut venv);
        let t1 = Instant::now();
        ppo.compute_advantages(None);
        ppo.update();
        let t2 = Instant::now();
        rollout_t += t1 - t0;
        total_t += t2 - t0;
        iterations += 1;
    }
    let (fr, fu) = iteration_flops(&cfg);
    let env_steps = (iterations * cfg.rollout_len()) as u64;
    let secs = total_t.as_secs_f64();
    let steps_per_s = env_steps as f64 / secs;
    let update_s = (total_t - rollout_t).as_secs_f64();
    ScheduleFigures {
        name: name.to_string(),
        config: cfg,
        iterations,
        env_steps,
        seconds: secs,
        steps_per_s,
        rollout_share: rollout_t.as_secs_f64() / secs,
        gflops: iterations as f64 * (fr + fu) / secs / 1e9,
        update_gflops: iterations as f64 * fu / update_s / 1e9,
        vs_sb3: [
            steps_per_s / SB3_ANCHOR_STEPS_PER_S[1],
            steps_per_s / SB3_ANCHOR_STEPS_PER_S[0],
        ],
    }
}

/// Measures SB3's schedule and the fast one.
pub fn run(bench: &PpoBenchConfig) -> PpoReport {
    PpoReport {
        threads: bench.threads,
        sb3_anchor: SB3_ANCHOR_STEPS_PER_S,
        schedules: vec![
            measure("sb3", &PpoConfig::sb3(), bench),
            measure("fast", &PpoConfig::fast(), bench),
        ],
    }
}

impl fmt::Display for PpoReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "metafly bench ppo: training throughput including updates, {} env thread(s)",
            self.threads
        )?;
        writeln!(
            f,
            "anchor: SB3 2.9 PPO, default MlpPolicy, one torch thread, Python drone2d env: {:.0}-{:.0} env steps/s",
            self.sb3_anchor[0], self.sb3_anchor[1]
        )?;
        for s in &self.schedules {
            let c = &s.config;
            writeln!(
                f,
                "{:<5} {} envs x {} steps = {} per rollout, minibatch {}, {} epochs, {:?} {:?}:",
                s.name,
                c.n_envs,
                c.n_steps,
                c.rollout_len(),
                c.batch_size,
                c.n_epochs,
                c.hidden,
                c.activation
            )?;
            writeln!(
                f,
                "      {:>9.0} env steps/s  ({:.1}-{:.1}x SB3)  {:.1} GFLOP/s overall, {:.1} GFLOP/s in the updates; rollout {:.0}% of the time ({} iterations, {:.1} s)",
                s.steps_per_s,
                s.vs_sb3[0],
                s.vs_sb3[1],
                s.gflops,
                s.update_gflops,
                100.0 * s.rollout_share,
                s.iterations,
                s.seconds
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flop_count_of_the_sb3_schedule() {
        // 8-64-64-2 actor: 4736 MACs per sample; 8-64-64-1 critic: 4672.
        let cfg = PpoConfig::sb3();
        let (r, u) = iteration_flops(&cfg);
        let fwd = 2.0 * (4736.0 + 4672.0);
        assert_eq!(r, 128.0 * 16.0 * fwd + 16.0 * 2.0 * 4672.0);
        // Backward without input gradients of the first layer: 2·(macs + macs − 8·64).
        let bwd = 2.0 * ((2.0 * 4736.0 - 512.0) + (2.0 * 4672.0 - 512.0));
        assert_eq!(u, 10.0 * 2048.0 * (fwd + bwd));
    }

    #[test]
    fn a_short_measurement_counts_whole_iterations() {
        let bench = PpoBenchConfig {
            seconds: 0.0,
            warmup_iters: 1,
            threads: 1,
            ..PpoBenchConfig::default()
        };
        let s = measure("sb3", &PpoConfig::sb3(), &bench);
        assert_eq!(s.iterations, 1);
        assert_eq!(s.env_steps, 2048);
        assert!(s.steps_per_s > 0.0 && s.gflops > 0.0 && s.update_gflops > 0.0);
        assert!(s.vs_sb3[0] <= s.vs_sb3[1]);
        assert!((0.0..=1.0).contains(&s.rollout_share));
    }
}
