//! Recovery planner: a sampling-based model-predictive controller that
//! takes over from the cascade while the model predicts that the cascade
//! would crash, tip over or leave the box.
//!
//! The opening throw can leave the drone falling fast, spinning, or heading
//! for a wall. The cascade's fixed priorities (attitude before collective,
//! vertical before horizontal) are not always the way out; an optimiser on
//! the true task model finds one more often. Each step while in danger, the
//! cross-entropy method searches perturbations of a warm-started action
//! sequence (piecewise constant per knot) scored on the model: the drone2d
//! reward summed over a window in which the cascade flies on after the
//! plan, with a heavy penalty per step lost to a failure. Once the cascade's
//! own model rollout is safe again, the cascade flies.
//!
//! Randomness comes from a ChaCha8 stream seeded at reset, so the same
//! inputs give the same actions.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::cascade::Cascade;
use super::model::{Model, ModelState};
use crate::sim::obs::{self, FrameState};
use crate::sim::Action;

/// Tuning of [`Planner`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlannerConfig {
    /// Decision knots in the plan.
    pub knots: usize,
    /// Physics steps each knot holds its action.
    pub knot_steps: usize,
    /// Steps each candidate is scored over (plan, then the cascade) \[steps\].
    pub window: usize,
    /// Steps the cascade is checked for failure before it may fly \[steps\].
    pub check: usize,
    /// Candidates per iteration.
    pub population: usize,
    /// Best candidates the next distribution is fitted to.
    pub elites: usize,
    /// CEM iterations per step.
    pub iterations: usize,
    /// Initial perturbation standard deviation [action units].
    pub sigma: f64,
    /// Safety margin to the walls and floor \[px\].
    pub margin_px: f64,
    /// Safety margin to the tilt limit \[rad\].
    pub margin_rad: f64,
    /// Score lost per step a failure cuts from the window.
    pub fail_penalty: f64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            knots: 15,
            knot_steps: 3,
            window: 90,
            check: 60,
            population: 32,
            elites: 8,
            iterations: 8,
            sigma: 0.6,
            margin_px: 3.0,
            margin_rad: 0.03,
            fail_penalty: 40.0,
        }
    }
}

/// What the planner decided for one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Decision {
    /// The cascade is safe on the model: let it fly.
    Cascade,
    /// Fly this planned action.
    Plan(Action),
}

/// The recovery planner's state: the warm-start plan and its random stream.
#[derive(Clone, Debug)]
pub struct Planner {
    cfg: PlannerConfig,
    /// Per-step actions of the current plan (empty when not recovering).
    plan: Vec<[f64; 2]>,
    rng: ChaCha8Rng,
    seed: u64,
    /// Steps flown on a plan since the last reset.
    planned_steps: u64,
}

/// The scene a rollout runs in.
struct Scene<'a> {
    model: &'a Model,
    target: [f64; 2],
    box_size: [f64; 2],
    cfg: &'a PlannerConfig,
}

impl Scene<'_> {
    /// True when `s` is a failure or within the safety margins of one.
    fn unsafe_state(&self, s: &FrameState) -> bool {
        let m = self.cfg.margin_px;
        !s.is_finite()
            || s.theta.abs() >= std::f64::consts::FRAC_PI_2 - self.cfg.margin_rad
            || s.x <= m
            || s.x >= self.box_size[0] - m
            || s.y <= m
            || s.y >= self.box_size[1] - m
    }

    /// Scores `plan` (then the cascade) from `start` over `len` steps; the
    /// second value is the step of the first (margin) failure.
    fn rollout(
        &self,
        start: &ModelState,
        cascade: &Cascade,
        plan: &[[f64; 2]],
        len: usize,
    ) -> (f64, Option<usize>) {
        let mut st = *start;
        let mut c = cascade.clone();
        let mut score = 0.0;
        for t in 0..len {
            let a = match plan.get(t) {
                Some(p) => {
                    let a = [p[0] as f32, p[1] as f32];
                    c.applied(a);
                    a
                }
                None => c.act(&st.s, self.target),
            };
            self.model.step(&mut st, a);
            if self.unsafe_state(&st.s) {
                score += obs::FAILURE_REWARD - self.cfg.fail_penalty * (len - t) as f64;
                return (score, Some(t));
            }
            score += obs::shaped_reward(&obs::observe(&st.s, self.target, self.box_size));
        }
        (score, None)
    }
}

impl Planner {
    /// A planner with `cfg` whose random stream starts from `seed`.
    pub fn new(cfg: PlannerConfig, seed: u64) -> Self {
        Planner {
            cfg,
            plan: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            seed,
            planned_steps: 0,
        }
    }

    /// Drops the plan and restarts the random stream (episode start).
    pub fn reset(&mut self) {
        self.plan.clear();
        self.rng = ChaCha8Rng::seed_from_u64(self.seed);
    }

    /// True while a recovery plan is being flown.
    pub fn recovering(&self) -> bool {
        !self.plan.is_empty()
    }

    /// Steps flown on a plan since this planner was made.
    pub fn planned_steps(&self) -> u64 {
        self.planned_steps
    }

    /// Decides the next step from the model state `start` (the cascade's
    /// motor copy must match `start.motor`).
    pub fn decide(
        &mut self,
        model: &Model,
        cascade: &Cascade,
        start: &ModelState,
        target: [f64; 2],
        box_size: [f64; 2],
    ) -> Decision {
        let cfg = self.cfg;
        let scene = Scene {
            model,
            target,
            box_size,
            cfg: &cfg,
        };
        if scene.rollout(start, cascade, &[], cfg.check).1.is_none() {
            self.plan.clear();
            return Decision::Cascade;
        }

        let horizon = cfg.knots * cfg.knot_steps;
        // Warm start: the previous plan shifted by a step, else what the
        // cascade would do on the model.
        let mut base: Vec<[f64; 2]> = if self.plan.len() > 1 {
            let mut b = self.plan[1..].to_vec();
            let last = *b.last().unwrap_or(&[0.0, 0.0]);
            b.resize(horizon, last);
            b
        } else {
            let mut st = *start;
            let mut c = cascade.clone();
            (0..horizon)
                .map(|_| {
                    let a = c.act(&st.s, target);
                    model.step(&mut st, a);
                    [a[0] as f64, a[1] as f64]
                })
                .collect()
        };
        base.truncate(horizon);

        let dims = 2 * cfg.knots;
        let mut mean = vec![0.0; dims];
        let mut sigma = vec![cfg.sigma; dims];
        let mut best_delta = vec![0.0; dims];
        let mut best = scene.rollout(start, cascade, &base, cfg.window).0;
        let mut cand = vec![[0.0; 2]; horizon];
        let mut pop: Vec<(f64, Vec<f64>)> = Vec::with_capacity(cfg.population);
        for _ in 0..cfg.iterations {
            pop.clear();
            for _ in 0..cfg.population {
                let delta: Vec<f64> = (0..dims)
                    .map(|i| mean[i] + sigma[i] * gaussian(&mut self.rng))
                    .collect();
                apply(&base, &delta, cfg.knot_steps, &mut cand);
                let score = scene.rollout(start, cascade, &cand, cfg.window).0;
                if score > best {
                    best = score;
                    best_delta.clone_from(&delta);
                }
                pop.push((score, delta));
            }
            pop.sort_by(|a, b| b.0.total_cmp(&a.0));
            let n = cfg.elites.min(pop.len()).max(1);
            for i in 0..dims {
                let m = pop[..n].iter().map(|p| p.1[i]).sum::<f64>() / n as f64;
                let v = pop[..n].iter().map(|p| (p.1[i] - m).powi(2)).sum::<f64>() / n as f64;
                mean[i] = m;
                sigma[i] = v.sqrt().max(0.02);
            }
        }
        apply(&base, &best_delta, cfg.knot_steps, &mut cand);
        self.plan = cand;
        self.planned_steps += 1;
        let a = self.plan[0];
        Decision::Plan([a[0] as f32, a[1] as f32])
    }
}

/// `out[t] = clamp(base[t] + delta[knot(t)])` per motor.
fn apply(base: &[[f64; 2]], delta: &[f64], knot_steps: usize, out: &mut [[f64; 2]]) {
    for (t, (o, b)) in out.iter_mut().zip(base).enumerate() {
        let k = t / knot_steps;
        *o = [
            (b[0] + delta[2 * k]).clamp(-1.0, 1.0),
            (b[1] + delta[2 * k + 1]).clamp(-1.0, 1.0),
        ];
    }
}

/// A standard normal draw (Box–Muller; one of the pair is enough here).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
