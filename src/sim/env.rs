//! The drone2d episode logic on top of [`super::dynamics`]: draws, the
//! initial throw, the motor-off fall steps, the f32 thrust mapping, the
//! observation, reward and termination, extended by [`TaskParams`].
//!
//! With `TaskParams::default()` this is the reference env bit for bit; the
//! extensions (mass and inertia scale, motor gains and lag, wind, noise)
//! touch no arithmetic while they are at their neutral values.
//!
//! [`EnvLanes<L>`] runs `L` such environments on one [`DroneLanes<L>`] so a
//! core steps several worlds at once; [`Env`] is its one-lane case, so both
//! share every line of episode logic and physics.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::dynamics::{Drone, DroneLanes, ARM, DT, FRAME};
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
    /// Placeholder for result arrays before they are filled.
    const PENDING: StepResult = StepResult {
        obs: [0.0; 8],
        reward: 0.0,
        done: false,
        failure: None,
        forces: [0.0, 0.0],
    };

    /// True when the episode ended at the time limit without failing.
    pub fn time_limit(&self) -> bool {
        self.done && self.failure.is_none()
    }
}

/// One lane's episode state: everything of an env except its physics world.
#[derive(Clone, Debug)]
struct LaneEnv {
    params: TaskParams,
    draws: EpisodeDraws,
    target: [f64; 2],
    phase: Phase,
    steps: u32,
    /// Motor forces after the lag filter (equal to the command without lag).
    motor_force: [f64; 2],
    lag_alpha: f64,
    noise: Option<(ChaCha8Rng, Normal<f64>)>,
}

impl LaneEnv {
    /// A placeholder that [`LaneEnv::reset`] overwrites completely.
    fn blank(params: TaskParams, draws: EpisodeDraws) -> Self {
        LaneEnv {
            params,
            draws,
            target: [0.0, 0.0],
            phase: Phase::Active,
            steps: 0,
            motor_force: [0.0, 0.0],
            lag_alpha: 1.0,
            noise: None,
        }
    }

    fn reset<const L: usize>(
        &mut self,
        drone: &mut DroneLanes<L>,
        lane: usize,
        params: TaskParams,
        draws: EpisodeDraws,
        noise_seed: u64,
    ) -> Obs {
        self.params = params;
        let d = &params.dynamics;
        drone.reset_lane(lane, d.mass_scale, d.inertia_scale);
        drone.place_lane(lane, draws.drone_x0, draws.drone_y0, draws.angle0);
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
        let o = self.true_obs(drone, lane);
        self.sensed(o)
    }

    fn true_obs<const L: usize>(&self, drone: &DroneLanes<L>, lane: usize) -> Obs {
        obs::observe(
            &frame_state(drone, lane),
            self.target,
            self.params.mdp.box_size,
        )
    }

    fn sensed(&mut self, mut o: Obs) -> Obs {
        if let Some((rng, n)) = &mut self.noise {
            for v in &mut o {
                *v = (*v + n.sample(rng)).clamp(-1.0, 1.0);
            }
        }
        o
    }

    /// Everything of one sub-step before the physics step: the throw, fall
    /// or motor forces and the wind on the lane's frame, and the phase
    /// advance.
    fn begin_substep<const L: usize>(
        &mut self,
        drone: &mut DroneLanes<L>,
        lane: usize,
        action: Action,
    ) -> SubStep {
        let phase = self.phase;
        let mut forces = [0.0, 0.0];
        let mut f = drone.lane_frame_mut(lane);
        match phase {
            Phase::Throw => {
                let d = self.draws;
                let p = f.p();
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
                f.apply_force_at_local_point([0.0, forces[0]], [-ARM, 0.0]);
                f.apply_force_at_local_point([0.0, forces[1]], [ARM, 0.0]);
            }
        }
        let w = self.params.dynamics.wind;
        if w != [0.0, 0.0] {
            let p = f.p();
            f.apply_force_at_world_point(w, p);
        }
        SubStep { phase, forces }
    }

    fn finish_step<const L: usize>(
        &mut self,
        drone: &DroneLanes<L>,
        lane: usize,
        forces: [f64; 2],
    ) -> StepResult {
        self.steps += 1;
        let o = self.true_obs(drone, lane);
        let failure = obs::failure(&o);
        let reward = obs::step_reward(&o);
        let done = failure.is_some() || self.steps == self.params.mdp.max_steps;
        StepResult {
            obs: self.sensed(o),
            reward,
            done,
            failure,
            forces,
        }
    }
}

fn frame_state<const L: usize>(drone: &DroneLanes<L>, lane: usize) -> FrameState {
    let b = drone.lane_frame(lane);
    FrameState {
        x: b.p[0],
        y: b.p[1],
        theta: b.a,
        vx: b.v[0],
        vy: b.v[1],
        w: b.w,
    }
}

/// `L` independent drone2d environments stepped together: their physics
/// runs in one [`DroneLanes<L>`] so that one core advances several worlds at
/// once. Each lane behaves exactly, bit for bit, like its own [`Env`]: same
/// draws, opening sequence, forces, observations, rewards and noise stream.
#[derive(Clone, Debug)]
pub struct EnvLanes<const L: usize> {
    drone: DroneLanes<L>,
    lanes: [LaneEnv; L],
}

impl<const L: usize> EnvLanes<L> {
    /// `L` environments with `params`, each reset like [`Env::new`] (seed-0
    /// draws); reset lanes before stepping them.
    pub fn new(params: TaskParams) -> Self {
        let draws = python_draws(0, &params.mdp);
        let mut env = EnvLanes {
            drone: DroneLanes::splat(1.0, 1.0),
            lanes: std::array::from_fn(|_| LaneEnv::blank(params, draws)),
        };
        for lane in 0..L {
            env.reset_lane(lane, params, draws, 0);
        }
        env
    }

    /// Rebuilds `lane` for a new episode from explicit parameters and draws,
    /// as [`Env::reset_with`]; the other lanes are untouched. Returns the
    /// lane's initial observation.
    pub fn reset_lane(
        &mut self,
        lane: usize,
        params: TaskParams,
        draws: EpisodeDraws,
        noise_seed: u64,
    ) -> Obs {
        self.lanes[lane].reset(&mut self.drone, lane, params, draws, noise_seed)
    }

    /// Resets `lane` with the draws Python's `random.seed(seed)` would give,
    /// keeping its parameters, as [`Env::reset_seeded`].
    pub fn reset_lane_seeded(&mut self, lane: usize, seed: u64) -> Obs {
        let params = self.lanes[lane].params;
        let draws = python_draws(seed, &params.mdp);
        self.reset_lane(lane, params, draws, seed)
    }

    /// One gym `step` in every lane with that lane's action: a lane whose
    /// episode has just been reset first runs its throw and fall sub-steps
    /// (the other lanes wait, unchanged), then all lanes run one action
    /// sub-step together.
    pub fn step(&mut self, actions: &[Action; L]) -> [StepResult; L] {
        self.step_some(actions, &[true; L])
    }

    /// [`EnvLanes::step`] for the lanes with `active[k]` only: the others
    /// keep their state exactly (as if not stepped at all) and get a
    /// placeholder result (zero reward, not done, zero observation).
    pub fn step_some(&mut self, actions: &[Action; L], active: &[bool; L]) -> [StepResult; L] {
        loop {
            let mut mask = [false; L];
            let mut any = false;
            for (k, lane) in self.lanes.iter_mut().enumerate() {
                if active[k] && lane.phase != Phase::Active {
                    lane.begin_substep(&mut self.drone, k, actions[k]);
                    mask[k] = true;
                    any = true;
                }
            }
            if !any {
                break;
            }
            self.drone.step_masked(DT, &mask);
        }
        let mut forces = [[0.0; 2]; L];
        for (k, lane) in self.lanes.iter_mut().enumerate() {
            if active[k] {
                forces[k] = lane.begin_substep(&mut self.drone, k, actions[k]).forces;
            }
        }
        // With every lane active this is exactly `step(DT)`.
        self.drone.step_masked(DT, active);
        let mut out = [StepResult::PENDING; L];
        for (k, lane) in self.lanes.iter_mut().enumerate() {
            if active[k] {
                out[k] = lane.finish_step(&self.drone, k, forces[k]);
            }
        }
        out
    }

    /// The parameters of `lane`'s episode.
    pub fn params(&self, lane: usize) -> &TaskParams {
        &self.lanes[lane].params
    }

    /// The draws of `lane`'s episode.
    pub fn draws(&self, lane: usize) -> &EpisodeDraws {
        &self.lanes[lane].draws
    }

    /// `lane`'s current target \[px\].
    pub fn target(&self, lane: usize) -> [f64; 2] {
        self.lanes[lane].target
    }

    /// Moves `lane`'s target \[px\].
    pub fn set_target(&mut self, lane: usize, target: [f64; 2]) {
        self.lanes[lane].target = target;
    }

    /// `lane`'s opening-sequence phase.
    pub fn phase(&self, lane: usize) -> Phase {
        self.lanes[lane].phase
    }

    /// `step()` calls made in `lane`'s episode.
    pub fn steps(&self, lane: usize) -> u32 {
        self.lanes[lane].steps
    }

    /// The physics worlds of all lanes.
    pub fn drone(&self) -> &DroneLanes<L> {
        &self.drone
    }

    /// `lane`'s frame body state, which observations are built from.
    pub fn frame_state(&self, lane: usize) -> FrameState {
        frame_state(&self.drone, lane)
    }

    /// The noiseless observation of `lane`'s current state.
    pub fn true_obs(&self, lane: usize) -> Obs {
        self.lanes[lane].true_obs(&self.drone, lane)
    }

    /// A scalar [`Env`] in exactly `lane`'s current state: its world (warm
    /// start included), episode and noise stream are copied, so stepping the
    /// copy is stepping the lane, bit for bit.
    pub fn lane_env(&self, lane: usize) -> Env {
        let mut drone = DroneLanes::splat(1.0, 1.0);
        drone.copy_lane_from(0, &self.drone, lane);
        Env {
            inner: EnvLanes {
                drone,
                lanes: [self.lanes[lane].clone()],
            },
        }
    }
}

/// One drone2d environment: the one-lane case of [`EnvLanes`].
#[derive(Clone, Debug)]
pub struct Env {
    inner: EnvLanes<1>,
}

impl Env {
    /// A new environment with `params`; call a reset before stepping.
    pub fn new(params: TaskParams) -> Self {
        Env {
            inner: EnvLanes::new(params),
        }
    }

    /// Resets with the draws Python's `random.seed(seed)` would give, keeping
    /// the current parameters.
    pub fn reset_seeded(&mut self, seed: u64) -> Obs {
        self.inner.reset_lane_seeded(0, seed)
    }

    /// Rebuilds the world for a new episode from explicit parameters and
    /// draws. `noise_seed` seeds the sensing noise stream (unused when the
    /// noise is 0). Returns the initial observation.
    pub fn reset_with(&mut self, params: TaskParams, draws: EpisodeDraws, noise_seed: u64) -> Obs {
        self.inner.reset_lane(0, params, draws, noise_seed)
    }

    /// The parameters of the current episode.
    pub fn params(&self) -> &TaskParams {
        self.inner.params(0)
    }

    /// The draws of the current episode.
    pub fn draws(&self) -> &EpisodeDraws {
        self.inner.draws(0)
    }

    /// The current target \[px\].
    pub fn target(&self) -> [f64; 2] {
        self.inner.target(0)
    }

    /// Moves the target (the SITL accepts new targets mid-episode).
    pub fn set_target(&mut self, target: [f64; 2]) {
        self.inner.set_target(0, target)
    }

    /// The opening-sequence phase.
    pub fn phase(&self) -> Phase {
        self.inner.phase(0)
    }

    /// `step()` calls made in this episode.
    pub fn steps(&self) -> u32 {
        self.inner.steps(0)
    }

    /// The three-body world.
    pub fn drone(&self) -> &Drone {
        &self.inner.drone
    }

    /// The frame body's state, which observations are built from.
    pub fn frame_state(&self) -> FrameState {
        self.inner.frame_state(0)
    }

    /// The noiseless observation of the current state.
    pub fn true_obs(&self) -> Obs {
        self.inner.true_obs(0)
    }

    /// Runs exactly one physics sub-step of the opening sequence or, once
    /// active, one action sub-step with `action` (which the opening
    /// sub-steps ignore: the motors are off). It does not count steps or
    /// build observations; [`Env::step`] and the SITL vehicle do.
    pub fn substep(&mut self, action: Action) -> SubStep {
        let EnvLanes { drone, lanes } = &mut self.inner;
        let s = lanes[0].begin_substep(drone, 0, action);
        drone.step(DT);
        s
    }

    /// Finishes an action sub-step: counts it and computes observation,
    /// reward and termination, as the reference `step()` does after physics.
    pub fn finish_step(&mut self, forces: [f64; 2]) -> StepResult {
        let EnvLanes { drone, lanes } = &mut self.inner;
        lanes[0].finish_step(drone, 0, forces)
    }

    /// The gym `step(a)`: on the first call the throw and fall sub-steps run
    /// first, then one action sub-step.
    pub fn step(&mut self, action: Action) -> StepResult {
        let [r] = self.inner.step(&[action]);
        r
    }

    /// Like [`Env::step`], calling `on_substep` with the world after each
    /// physics sub-step (the reference files record the first step's 12).
    pub fn step_observed(
        &mut self,
        action: Action,
        mut on_substep: impl FnMut(&Drone),
    ) -> StepResult {
        while self.phase() != Phase::Active {
            self.substep(action);
            on_substep(self.drone());
        }
        let s = self.substep(action);
        on_substep(self.drone());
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
                first = Some(w.frame());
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

    fn bits(o: &[f64]) -> Vec<u64> {
        o.iter().map(|v| v.to_bits()).collect()
    }

    fn assert_same_result(a: &StepResult, b: &StepResult, what: &str) {
        assert_eq!(bits(&a.obs), bits(&b.obs), "{what}: obs");
        assert_eq!(a.reward.to_bits(), b.reward.to_bits(), "{what}: reward");
        assert_eq!(bits(&a.forces), bits(&b.forces), "{what}: forces");
        assert_eq!((a.done, a.failure), (b.done, b.failure), "{what}: done");
    }

    fn rows_bits(rows: &[[f64; 6]; 3]) -> Vec<u64> {
        rows.iter().flat_map(|r| bits(r)).collect()
    }

    /// The recorded reference episodes (20 trajectories, 20 expert demos)
    /// replayed through eight lanes at once: a lane takes the next episode
    /// as soon as its own ends, so episodes of different lengths overlap and
    /// opening sub-steps run masked while other lanes are active. Every
    /// recorded value must come out bit for bit.
    #[test]
    fn reference_episodes_replay_bit_exact_through_lanes() {
        use crate::sim::reference::{episode_params, read_file, RecordedEpisode};
        const L: usize = 8;
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let mut queue: std::collections::VecDeque<RecordedEpisode> =
            ["trajectories", "expert_demos"]
                .iter()
                .flat_map(|n| read_file(&dir.join(format!("{n}.jsonl.gz"))).unwrap())
                .collect();
        assert_eq!(queue.len(), 40);
        let mut lanes = EnvLanes::<L>::new(TaskParams::default());
        // (episode, next step index) per lane; None once the queue is empty.
        let mut running: [Option<(RecordedEpisode, usize)>; L] = std::array::from_fn(|_| None);
        let mut start_lane = |lanes: &mut EnvLanes<L>, k: usize, run: &mut Option<_>| {
            *run = queue.pop_front().map(|ep: RecordedEpisode| {
                let params = episode_params(&ep);
                let o = lanes.reset_lane(k, params, ep.draws, ep.seed);
                assert_eq!(bits(&o), bits(&ep.init_obs), "seed {} init obs", ep.seed);
                assert_eq!(
                    rows_bits(&lanes.drone().lane_rows(k)),
                    rows_bits(&ep.init_state),
                    "seed {} init state",
                    ep.seed
                );
                (ep, 0)
            });
        };
        for (k, run) in running.iter_mut().enumerate() {
            start_lane(&mut lanes, k, run);
        }
        let (mut finished, mut fresh_while_active, mut steps) = (0, 0, 0);
        while running.iter().any(Option::is_some) {
            let actions: [Action; L] = std::array::from_fn(|k| match &running[k] {
                Some((ep, t)) => {
                    let a = ep.steps[*t].a;
                    [a[0] as f32, a[1] as f32]
                }
                None => [0.0, 0.0],
            });
            let fresh = running.iter().filter(|r| matches!(r, Some((_, 0)))).count();
            let active = running
                .iter()
                .filter(|r| matches!(r, Some((_, t)) if *t > 0))
                .count();
            if fresh > 0 && active > 0 {
                fresh_while_active += 1;
            }
            let results = lanes.step(&actions);
            steps += 1;
            for k in 0..L {
                let Some((ep, t)) = &mut running[k] else {
                    continue;
                };
                let rec = &ep.steps[*t];
                let r = &results[k];
                let what = format!("seed {} step {}", ep.seed, *t);
                assert_eq!(
                    rows_bits(&lanes.drone().lane_rows(k)),
                    rows_bits(&rec.s),
                    "{what}"
                );
                assert_eq!(bits(&r.obs), bits(&rec.obs), "{what}: obs");
                assert_eq!(bits(&r.forces), bits(&rec.forces), "{what}: forces");
                assert_eq!(r.reward.to_bits(), rec.r.to_bits(), "{what}: reward");
                assert_eq!(r.done, rec.done, "{what}: done");
                assert_eq!(lanes.steps(k) as usize, *t + 1);
                *t += 1;
                if *t == ep.steps.len() {
                    assert!(r.done, "{what}: recorded end");
                    finished += 1;
                    start_lane(&mut lanes, k, &mut running[k]);
                }
            }
        }
        assert_eq!(finished, 40);
        // 32 episodes start mid-run; a few start on the same step.
        assert!(
            fresh_while_active >= 20,
            "{fresh_while_active} of {steps} steps"
        );
    }

    /// Steps `L` lanes and `L` scalar envs with the same per-lane parameters
    /// and pseudo-random actions, resetting lanes when done and at random,
    /// moving targets now and then; everything must agree bit for bit.
    fn lanes_match_scalar<const L: usize>(params: [TaskParams; L], steps: usize, salt: u64) {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(salt);
        let mut lanes = EnvLanes::<L>::new(TaskParams::default());
        let mut envs: Vec<Env> = (0..L).map(|_| Env::new(TaskParams::default())).collect();
        let mut seed = salt * 1000;
        let mut reset = |lanes: &mut EnvLanes<L>, envs: &mut Vec<Env>, k: usize| {
            seed += 1;
            let draws = python_draws(seed, &params[k].mdp);
            let a = lanes.reset_lane(k, params[k], draws, seed);
            let b = envs[k].reset_with(params[k], draws, seed);
            assert_eq!(bits(&a), bits(&b), "lane {k} reset");
        };
        for k in 0..L {
            reset(&mut lanes, &mut envs, k);
        }
        let mut resets = 0;
        for step in 0..steps {
            let actions: [Action; L] = std::array::from_fn(|_| {
                [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]
            });
            let got = lanes.step(&actions);
            for k in 0..L {
                let want = envs[k].step(actions[k]);
                let what = format!("lane {k} step {step}");
                assert_same_result(&got[k], &want, &what);
                assert_eq!(lanes.frame_state(k), envs[k].frame_state(), "{what}");
                assert_eq!(
                    rows_bits(&lanes.drone().lane_rows(k)),
                    rows_bits(&envs[k].drone().rows()),
                    "{what}"
                );
                assert_eq!(lanes.steps(k), envs[k].steps(), "{what}");
                assert_eq!(lanes.phase(k), envs[k].phase(), "{what}");
                assert_eq!(lanes.draws(k), envs[k].draws(), "{what}");
                assert_eq!(lanes.params(k), envs[k].params(), "{what}");
                if got[k].done || rng.random_range(0..200) == 0 {
                    reset(&mut lanes, &mut envs, k);
                    resets += 1;
                } else if rng.random_range(0..100) == 0 {
                    let t = [rng.random_range(50.0..750.0), rng.random_range(50.0..750.0)];
                    lanes.set_target(k, t);
                    envs[k].set_target(t);
                }
                assert_eq!(lanes.target(k), envs[k].target());
                assert_eq!(bits(&lanes.true_obs(k)), bits(&envs[k].true_obs()));
            }
        }
        assert!(resets >= L, "only {resets} resets");
    }

    #[test]
    fn four_lanes_match_four_scalar_envs() {
        lanes_match_scalar::<4>([TaskParams::default(); 4], 3000, 1);
    }

    #[test]
    fn lanes_with_different_params_match_scalar_envs() {
        let base = TaskParams::default();
        let mut p = [base; 6];
        p[1].dynamics.mass_scale = 1.3;
        p[1].dynamics.inertia_scale = 0.8;
        p[2].dynamics.motor_gain = [0.9, 1.12];
        p[2].dynamics.motor_lag_s = 0.05;
        p[3].dynamics.wind = [35.0, -20.0];
        p[3].sensing.obs_noise_std = 0.02;
        p[4].mdp.initial_throw = false;
        p[4].mdp.fall_steps = 3;
        p[4].mdp.max_steps = 120;
        p[4].dynamics.motor_lag_s = 0.02;
        p[4].sensing.obs_noise_std = 0.05;
        p[5].mdp.initial_throw = true;
        p[5].mdp.fall_steps = 0;
        p[5].mdp.throw_force_max = 5000.0;
        p[5].dynamics.mass_scale = 0.85;
        p[5].dynamics.wind = [-10.0, 0.0];
        lanes_match_scalar::<6>(p, 3000, 2);
        // The parameters differ in effect, not only in name.
        let mut first = Vec::new();
        for params in p {
            let mut env = Env::new(params);
            env.reset_with(params, python_draws(7, &params.mdp), 7);
            for _ in 0..5 {
                env.step([0.2, -0.1]);
            }
            first.push(rows_bits(&env.drone().rows()));
        }
        for i in 0..first.len() {
            for j in i + 1..first.len() {
                assert_ne!(first[i], first[j], "params {i} and {j} act alike");
            }
        }
    }
}
