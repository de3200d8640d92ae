//! Model-based controllers that know the true dynamics of a task: the SITL
//! vehicle's AUTO mode and a second expert for demonstrations.
//!
//! * [`model`]: the rigid-body planning model read from `TaskParams`.
//! * [`cascade`]: the cascaded position/attitude controller with feed-forward.
//! * [`planner`]: the sampling-based recovery planner (cross-entropy MPC).
//! * [`auto`]: the AUTO controller, cascade plus recovery planner.
//! * [`obs_pilot`]: the AUTO controller behind the `Policy` trait, from observations.
//! * [`eval`]: reproducible evaluation over a seed range.
//! * [`guarded`]: a learned policy whose recoveries AUTO's planner flies (an evaluation tool).
//! * [`identify`]: least-squares system identification of the model from flown observations.
//!
//! Controllers see the true frame state in env units (px, px/s, rad, y up),
//! not an observation: the vehicle has it, and the observation's clipping
//! (|v| ≤ 1330 px/s, |ω| ≤ 11.7 rad/s) would hide it. They keep a copy of
//! the env's motor filter, so [`Controller::applied`] must hear every step
//! someone else commanded, and [`Controller::reset`] every episode start.
//!
//! Measured on seeds 1000–1199 ([`eval::benchmark_tasks`]; `cargo test
//! --release --lib control::eval::tests::auto_report_on_benchmark_tasks --
//! --nocapture` prints it), mean return / failures:
//!
//! | task | [`Auto`] | [`Cascade`] alone | [`ObsPilot`] via `Env::step` |
//! | --- | --- | --- | --- |
//! | default | 8565 / 2.0 % | 8371 / 4.5 % | 8536 / 2.0 % |
//! | mass × 1.3 | 8003 / 4.0 % | 7715 / 8.0 % | 7942 / 4.5 % |
//! | rear gain 0.75 | 7959 / 5.5 % | 7520 / 11.5 % | 7825 / 7.0 % |
//! | wind (150, 0) | 8480 / 2.5 % | 8246 / 5.5 % | 8412 / 3.0 % |
//! | motor lag 80 ms | 8029 / 5.5 % | 7211 / 16.0 % | 7953 / 6.0 % |
//!
//! (Reference: the SB3 PPO agent scores 7082 / 5.0 % on the default task.)
//! The four default-task failures are throws that a search with 8× the
//! planner's budget on the exact simulator does not recover either.

pub mod auto;
pub mod cascade;
pub mod eval;
pub mod guarded;
pub mod identify;
pub mod model;
pub mod obs_pilot;
pub mod planner;

pub use auto::Auto;
pub use cascade::{Cascade, CascadeGains};
pub use eval::{evaluate, run_episode, EpisodeOutcome, EvalStats};
pub use model::{Model, ModelState};
pub use obs_pilot::ObsPilot;
pub use planner::{Planner, PlannerConfig};

use crate::sim::obs::FrameState;
use crate::sim::params::TaskParams;
use crate::sim::Action;

/// A controller flying the true state to a target.
pub trait Controller {
    /// Starts an episode of a task with `params`; the motors are at rest.
    fn reset(&mut self, params: &TaskParams);
    /// The action for the next physics step from state `s` and `target`
    /// \[px\]; the controller assumes it is applied.
    fn act(&mut self, s: &FrameState, target: [f64; 2]) -> Action;
    /// Someone else drove the motors with `action` for one physics step.
    fn applied(&mut self, action: Action);
}

impl Controller for Cascade {
    fn reset(&mut self, params: &TaskParams) {
        self.set_params(params);
        Cascade::reset(self);
    }

    fn act(&mut self, s: &FrameState, target: [f64; 2]) -> Action {
        Cascade::act(self, s, target)
    }

    fn applied(&mut self, action: Action) {
        Cascade::applied(self, action);
    }
}
