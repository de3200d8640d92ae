//! Model-based controllers that know the true dynamics of a task: the SITL
//! vehicle's AUTO mode and a second expert for demonstrations.
//!
//! * [`model`]: the rigid-body planning model read from `TaskParams`.
//! * [`cascade`]: the cascaded position/attitude controller with feed-forward.
//! * [`planner`]: the sampling-based recovery planner (cross-entropy MPC).
//! * [`auto`]: the AUTO controller, cascade plus recovery planner.
//! * [`obs_pilot`]: the AUTO controller behind the `Policy` trait, from observations.
//! * [`eval`]: reproducible evaluation over a seed range.
//!
//! Controllers see the true frame state in env units (px, px/s, rad, y up),
//! not an observation: the vehicle has it, and the observation's clipping
//! (|v| ≤ 1330 px/s, |ω| ≤ 11.7 rad/s) would hide it.

pub mod auto;
pub mod cascade;
pub mod eval;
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
    /// [px]; the controller assumes it is applied.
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
