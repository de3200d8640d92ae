//! The drone2d episode logic on top of [`super::dynamics`]: draws, the
//! initial throw, the motor-off fall steps, the f32 thrust mapping, the
//! observation, reward and termination, extended by [`TaskParams`].
//!
//! With `TaskParams::default()` this is the reference env bit for bit; the
//! extensions (mass and inertia scale, motor gains and lag, wind, noise)
//! touch no arithmetic while they are at their neutral values.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::dynamics::{Drone, ARM, DT, FRAME};
use super::obs::{self, Failure, FrameState};
use super::params::{MdpParams, TaskParams};
use super::rng::{DrawSource, EpisodeDraws, Mt19937};
use super::{Action, Obs};

/// Salt that keeps the sensing-noise stream apart from other per-seed streams.
const NOISE_STREAM: u64 = 0x6e6f_6973_6500_0000;

/// Draws one episode's values in the reference order from `src`: start
/// position and angle, target, then (only with the throw on) its angle,
/// force and rotation. Without a throw the last three are 0.
pub fn draw_episode(src: &mut impl DrawSource, mdp: &MdpParams) -> EpisodeDraws {
    let drone_x0 = src.uniform(mdp.start_x[0], mdp.start_x[1]);
    let drone_y0 = src.uniform(mdp.start_y[0], mdp.start_y[1]);
    let angle0 = src.uniform(mdp.start_angle[0], mdp.start_angle[1]);
    let target_x = src.uniform(mdp.target_x[0], mdp.target_x[1]);
    let target_y = src.uniform(mdp.target_y[0], mdp.target_y[1]);
    let (throw_angle, throw_force, throw_rotation) = if mdp.initial_throw {
        let phi = src.random() * 2.0 * std::f64::consts::PI;
        let force = src.uniform(0.0, mdp.throw_force_max);
        let rot = src.uniform(-mdp.throw_rotation_max, mdp.throw_rotation_max);
        (phi, force, rot)
    } else {
        (0.0, 0.0, 0.0)
    };
    EpisodeDraws {
        drone_x0,
        drone_y0,
        angle0,
        target_x,
        target_y,
        throw_angle,
        throw_force,
        throw_rotation,
    }
}

/// The draws Python's `random.seed(seed)` gives the reference env.
pub fn python_draws(seed: u64, mdp: &MdpParams) -> EpisodeDraws {
    draw_episode(&mut Mt19937::python_seed(seed), mdp)
}

/// Thrust force of one motor from its action, in the action's own f32
/// arithmetic as the reference does, then widened: `(a/2 + 0.5)·1000`.
#[inline(always)]
pub fn thrust_force(a: f32) -> f64 {
    ((a / 2.0 + 0.5) * 1000.0) as f64
}

/// Where the episode is in its opening sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// The throw sub-step has not run yet.
    Throw,
    /// This many motor-off fall sub-steps remain.
    Fall(u32),
    /// The motors follow the actions.
    Active,
}

/// What one physics sub-step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SubStep {
    /// The phase the sub-step ran in (`Active` means an action was applied).
    pub phase: Phase,
    /// Forces applied by the rear/left and front/right motor.
    pub forces: [f64; 2],
}

/// The result of one `step()` call.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// Observation after the step, as the policy sees it (with sensing noise).
    pub obs: Obs,
    /// Reward (−10 on failure).
    pub reward: f64,
    /// The episode ended (failure or time limit).
    pub done: bool,
    /// Set when the episode ended in failure, naming why.
    pub failure: Option<Failure>,
    /// Forces the motors applied during this step's action sub-step.
    pub forces: [f64; 2],
}

impl StepResult {
    /// True when the episode ended at the time limit without failing.
    pub fn time_limit(&self) -> bool {
        self.done && self.failure.is_none()
    }
}

/// One drone2d environment.
#[derive(Clone, Debug)]
pub struct Env {
    params: TaskParams,
    drone: Drone,
    draws: EpisodeDraws,
    target: [f64; 2],
    phase: Phase,
    steps: u32,
    /// Motor forces after the lag filter (equal to the command without lag).
    motor_force: [f64; 2],
    lag_alpha: f64,
    noise: Option<(ChaCha8Rng, Normal<f64>)>,
}

impl Env {
    /// A new environment with `params`; call a reset before stepping.
    pub fn new(params: TaskParams) -> Self {
        let mut env = Env {
            params,
            drone: Drone::new(1.0, 1.0),
            draws: python_draws(0, &params.mdp),
            target: [0.0, 0.0],
            phase: Phase::Active,
            steps: 0,
            motor_force: [0.0, 0.0],
            lag_alpha: 1.0,
            noise: None,
        };
        env.reset_with(params, env.draws, 0);
        env
    }

    /// Resets with the draws Python's `random.seed(seed)` would give, keeping
    /// the current parameters.
    pub fn reset_seeded(&mut self, seed: u64) -> Obs {
        let draws = python_draws(seed, &self.params.mdp);
        self.reset_with(self.params, draws, seed)
    }

    /// Rebuilds the world for a new episode from explicit parameters and
    /// draws. `noise_seed` seeds the sensing noise stream (unused when the
    /// noise is 0). Returns the initial observation.
    pub fn reset_with(&mut self, params: TaskParams, draws: EpisodeDraws, noise_seed: u64) -> Obs {
        self.params = params;
        let d = &params.dynamics;
        self.drone = Drone::new(d.mass_scale, d.inertia_scale);
        self.drone
            .place(draws.drone_x0, draws.drone_y0, draws.angle0);
        self.draws = draws;
        self.target = [draws.target_x, draws.target_y];
        self.phase = if params.mdp.initial_throw {
            Phase::Throw
        } else if params.mdp.fall_steps > 0 {
            Phase::Fall(params.mdp.fall_steps)
        } else {
            Phase::Active
        };
        self.steps = 0;
        self.motor_force = [0.0, 0.0];
        self.lag_alpha = if d.motor_lag_s > 0.0 {
            1.0 - (-DT / d.motor_lag_s).exp()
        } else {
            1.0
        };
        let std = params.sensing.obs_noise_std;
        self.noise = if std > 0.0 {
            Normal::new(0.0, std)
                .ok()
                .map(|n| (ChaCha8Rng::seed_from_u64(noise_seed ^ NOISE_STREAM), n))
        } else {
            None
        };
        let o = self.true_obs();
        self.sensed(o)
    }

    /// The parameters of the current episode.
    pub fn params(&self) -> &TaskParams {
        &self.params
    }

    /// The draws of the current episode.
    pub fn draws(&self) -> &EpisodeDraws {
        &self.draws
    }

    /// The current target [px].
    pub fn target(&self) -> [f64; 2] {
        self.target
    }

    /// Moves the target (the SITL accepts new targets mid-episode).
    pub fn set_target(&mut self, target: [f64; 2]) {
        self.target = target;
    }

    /// The opening-sequence phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// `step()` calls made in this episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// The three-body world.
    pub fn drone(&self) -> &Drone {
        &self.drone
    }

    /// The frame body's state, which observations are built from.
    pub fn frame_state(&self) -> FrameState {
        let b = self.drone.frame();
        FrameState {
            x: b.p[0],
            y: b.p[1],
            theta: b.a,
            vx: b.v[0],
            vy: b.v[1],
            w: b.w,
        }
    }

    /// The noiseless observation of the current state.
    pub fn true_obs(&self) -> Obs {
        obs::observe(&self.frame_state(), self.target, self.params.mdp.box_size)
    }

    fn sensed(&mut self, mut o: Obs) -> Obs {
        if let Some((rng, n)) = &mut self.noise {
            for v in &mut o {
                *v = (*v + n.sample(rng)).clamp(-1.0, 1.0);
            }
        }
        o
    }

    fn apply_wind(&mut self) {
        let w = self.params.dynamics.wind;
        if w != [0.0, 0.0] {
            let f = self.drone.frame_mut();
            let p = f.p;
            f.apply_force_at_world_point(w, p);
        }
    }

    /// Runs exactly one physics sub-step of the opening sequence or, once
    /// active, one action sub-step with `action` (which the opening
    /// sub-steps ignore: the motors are off). It does not count steps or
    /// build observations; [`Env::step`] and the SITL vehicle do.
    pub fn substep(&mut self, action: Action) -> SubStep {
        let phase = self.phase;
        let mut forces = [0.0, 0.0];
        match phase {
            Phase::Throw => {
                let d = self.draws;
                let f = self.drone.frame_mut();
                let p = f.p;
                let fx = d.throw_angle.cos() * d.throw_force;
                let fy = d.throw_angle.sin() * d.throw_force;
                f.apply_force_at_world_point([fx, fy], p);
                f.apply_force_at_local_point([0.0, d.throw_rotation], [-ARM, 0.0]);
                f.apply_force_at_local_point([0.0, -d.throw_rotation], [ARM, 0.0]);
                let n = self.params.mdp.fall_steps;
                self.phase = if n > 0 { Phase::Fall(n) } else { Phase::Active };
            }
            Phase::Fall(n) => {
                self.phase = if n > 1 {
                    Phase::Fall(n - 1)
                } else {
                    Phase::Active
                };
            }
            Phase::Active => {
                let d = &self.params.dynamics;
                let cmd = [thrust_force(action[0]), thrust_force(action[1])];
                if self.lag_alpha == 1.0 {
                    self.motor_force = cmd;
                } else {
                    for (m, c) in self.motor_force.iter_mut().zip(cmd) {
                        *m += (c - *m) * self.lag_alpha;
                    }
                }
                forces = [
                    self.motor_force[0] * d.motor_gain[0],
                    self.motor_force[1] * d.motor_gain[1],
                ];
                let f = self.drone.frame_mut();
                f.apply_force_at_local_point([0.0, forces[0]], [-ARM, 0.0]);
                f.apply_force_at_local_point([0.0, forces[1]], [ARM, 0.0]);
            }
        }
        self.apply_wind();
        self.drone.step(DT);
        SubStep { phase, forces }
    }

    /// Finishes an action sub-step: counts it and computes observation,
    /// reward and termination, as the reference `step()` does after physics.
    pub fn finish_step(&mut self, forces: [f64; 2]) -> StepResult {
        self.steps += 1;
        let o = self.true_obs();
        let failure = obs::failure(&o);
        let reward = if failure.is_some() {
            obs::FAILURE_REWARD
        } else {
            obs::shaped_reward(&o)
        };
        let done = failure.is_some() || self.steps == self.params.mdp.max_steps;
        StepResult {
            obs: self.sensed(o),
            reward,
            done,
            failure,
            forces,
        }
    }

    /// The gym `step(a)`: on the first call the throw and fall sub-steps run
    /// first, then one action sub-step.
    pub fn step(&mut self, action: Action) -> StepResult {
        while self.phase != Phase::Active {
            self.substep(action);
        }
        let s = self.substep(action);
        self.finish_step(s.forces)
    }

    /// Like [`Env::step`], calling `on_substep` with the world after each
    /// physics sub-step (the reference files record the first step's 12).
    pub fn step_observed(
        &mut self,
        action: Action,
        mut on_substep: impl FnMut(&Drone),
    ) -> StepResult {
        while self.phase != Phase::Active {
            self.substep(action);
            on_substep(&self.drone);
        }
        let s = self.substep(action);
        on_substep(&self.drone);
        self.finish_step(s.forces)
    }

    /// Frame body index, re-exported for callers reading [`Env::drone`].
    pub const FRAME: usize = FRAME;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_zero_matches_spec_sanity_values() {
        let mut env = Env::new(TaskParams::default());
        env.reset_seeded(0);
        let d = *env.draws();
        assert_eq!(d.drone_x0, 537.7687406100192);
        assert_eq!(d.throw_rotation, -1180.1236435264352);
        let mut first = None;
        let r = env.step_observed([-1.0, 1.0], |w| {
            if first.is_none() {
                first = Some(w.bodies[FRAME]);
            }
        });
        let f = first.unwrap();
        assert_eq!(f.v, [-270.40485359831774, 163.3541870713018]);
        assert_eq!(f.w, 1.0485675229848028);
        assert_eq!(r.forces, [0.0, 1000.0]);
        let s = env.frame_state();
        assert_eq!([s.x, s.y], [488.2624603846216, 518.5228196755278]);
        assert_eq!(s.theta, 0.06729006856221045);
        assert_eq!(s.w, 1.4809101635891204);
        assert_eq!(r.reward, 4.4287491391451175);
    }

    #[test]
    fn thrust_mapping_is_f32() {
        assert_eq!(thrust_force(-1.0), 0.0);
        assert_eq!(thrust_force(1.0), 1000.0);
        assert_eq!(thrust_force(0.0), 500.0);
        let a = 0.123_456_7f32;
        assert_eq!(thrust_force(a), ((a / 2.0 + 0.5) * 1000.0) as f64);
        assert_ne!(thrust_force(a), (a as f64 / 2.0 + 0.5) * 1000.0);
    }
}
