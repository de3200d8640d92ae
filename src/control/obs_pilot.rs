//! [`ObsPilot`]: the AUTO controller behind the [`Policy`] trait, for code
//! that only has observations (the companion, policy evaluation).
//!
//! The drone2d observation determines the frame state and the target
//! exactly while nothing is clipped: x = (o6 + 1)·W/2, θ = o3·π/2,
//! v = o0,1·1330, ω = o2·11.7, and the target follows from o4/o5 and the
//! position by inverting the two branches of the target term. Velocities
//! beyond 1330 px/s or rates beyond 11.7 rad/s read as the clip value; the
//! controller then acts on that, which is still the right direction.

use super::auto::Auto;
use super::cascade::CascadeGains;
use super::planner::PlannerConfig;
use super::Controller;
use crate::policy::Policy;
use crate::sim::obs::FrameState;
use crate::sim::params::TaskParams;
use crate::sim::{Action, Obs};

/// Velocity scale of o0/o1 [px/s].
const V_SCALE: f64 = 1330.0;
/// Rate scale of o2 [rad/s].
const W_SCALE: f64 = 11.7;

/// The frame state and target \[px\] an observation encodes, for a flight
/// box of `box_size` \[px\].
pub fn state_from_obs(o: &Obs, box_size: [f64; 2]) -> (FrameState, [f64; 2]) {
    let x = (o[6] + 1.0) * (box_size[0] / 2.0);
    let y = (o[7] + 1.0) * (box_size[1] / 2.0);
    let s = FrameState {
        x,
        y,
        theta: o[3] * std::f64::consts::FRAC_PI_2,
        vx: o[0] * V_SCALE,
        vy: o[1] * V_SCALE,
        w: o[2] * W_SCALE,
    };
    (
        s,
        [
            target_coord(x, o[4], box_size[0]),
            target_coord(y, o[5], box_size[1]),
        ],
    )
}

/// Inverts the target term: `o = p/t − 1` below the target, `o = (p − t)/(size − t)` above.
fn target_coord(p: f64, o: f64, size: f64) -> f64 {
    if o < 0.0 {
        p / (1.0 + o)
    } else if o > 0.0 && o < 1.0 {
        (p - o * size) / (1.0 - o)
    } else {
        p
    }
}

/// The AUTO controller acting on observations.
#[derive(Clone, Debug)]
pub struct ObsPilot {
    auto: Auto,
    params: TaskParams,
}

impl ObsPilot {
    /// A pilot for the task `params` (it knows the true dynamics).
    pub fn new(params: &TaskParams) -> Self {
        ObsPilot {
            auto: Auto::new(params),
            params: *params,
        }
    }

    /// A pilot with an explicit recovery-planner tuning (default cascade gains).
    pub fn with_planner(params: &TaskParams, planner: PlannerConfig) -> Self {
        ObsPilot {
            auto: Auto::with_config(params, CascadeGains::default(), planner),
            params: *params,
        }
    }

    /// See [`Auto::forget_plan`].
    pub fn forget_plan(&mut self) {
        self.auto.forget_plan();
    }

    /// Starts a new episode: the motors are at rest. Without this call the
    /// motor-filter copy carries over, which only matters with motor lag.
    pub fn reset(&mut self) {
        self.auto.reset(&self.params);
    }

    /// The task this pilot flies.
    pub fn params(&self) -> &TaskParams {
        &self.params
    }

    /// Shadow mode (DAgger labels): the action AUTO would take on `obs`
    /// while someone else flies. Nothing is assumed applied: report the
    /// action that did drive the motors with [`ObsPilot::applied`] before
    /// the next call. `label` then `applied(label)` is exactly
    /// [`Policy::act`]. Non-finite observations get the hover action.
    pub fn label(&mut self, obs: &Obs) -> Action {
        if obs.iter().any(|v| !v.is_finite()) {
            return [0.0, 0.0];
        }
        let (s, target) = state_from_obs(obs, self.params.mdp.box_size);
        self.auto.label(&s, target)
    }

    /// `action` drove the motors for the last step (see [`ObsPilot::label`]).
    pub fn applied(&mut self, action: Action) {
        self.auto.applied(action);
    }

    /// True while the recovery planner is flying (after the last
    /// [`ObsPilot::label`] or [`Policy::act`]).
    pub fn recovering(&self) -> bool {
        self.auto.recovering()
    }
}

impl Policy for ObsPilot {
    fn act(&mut self, obs: &Obs) -> Action {
        if obs.iter().any(|v| !v.is_finite()) {
            // Nothing to fly on: hold the motors at hover thrust.
            self.auto.applied([0.0, 0.0]);
            return [0.0, 0.0];
        }
        let (s, target) = state_from_obs(obs, self.params.mdp.box_size);
        self.auto.act(&s, target)
    }

    fn reset(&mut self) {
        ObsPilot::reset(self);
    }
}
