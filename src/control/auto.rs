//! The AUTO controller: the [`Cascade`] flies, the recovery [`Planner`]
//! takes over while the model predicts the cascade would fail.

use super::cascade::{Cascade, CascadeGains};
use super::model::{Model, ModelState};
use super::planner::{Decision, Planner, PlannerConfig};
use super::Controller;
use crate::sim::obs::FrameState;
use crate::sim::params::TaskParams;
use crate::sim::Action;

/// Seed of the planner's random stream (any constant: determinism is what matters).
const PLANNER_SEED: u64 = 0x6175_746f;

/// Cascade plus recovery planner on one task's true dynamics.
#[derive(Clone, Debug)]
pub struct Auto {
    model: Model,
    cascade: Cascade,
    planner: Planner,
    box_size: [f64; 2],
}

impl Auto {
    /// The AUTO controller for `params` with the default tuning.
    pub fn new(params: &TaskParams) -> Self {
        Self::with_config(params, CascadeGains::default(), PlannerConfig::default())
    }

    /// The AUTO controller with explicit tuning.
    pub fn with_config(params: &TaskParams, gains: CascadeGains, planner: PlannerConfig) -> Self {
        Auto {
            model: Model::new(params),
            cascade: Cascade::with_gains(params, gains),
            planner: Planner::new(planner, PLANNER_SEED),
            box_size: params.mdp.box_size,
        }
    }

    /// True while the recovery planner is flying.
    pub fn recovering(&self) -> bool {
        self.planner.recovering()
    }

    /// Physics steps the planner has flown since construction.
    pub fn planned_steps(&self) -> u64 {
        self.planner.planned_steps()
    }

    /// Drops the recovery plan and restarts the planner's random stream, so
    /// that the next action depends on the current state alone (not on the
    /// plan warm-started along the way): a memoryless teacher, whose
    /// labels an observation-only student can reproduce.
    pub fn forget_plan(&mut self) {
        self.planner.reset();
    }

    /// Shadow mode: the action AUTO would take from `s` towards `target`
    /// \[px\], without assuming it is applied. The planner advances (its
    /// warm-start plan and random stream, as in [`Controller::act`]); the
    /// motor-filter copy does not, so the caller reports whatever actually
    /// drove the motors with [`Controller::applied`]. `label` then
    /// `applied(label)` is exactly `act`.
    pub fn label(&mut self, s: &FrameState, target: [f64; 2]) -> Action {
        // The cascade holds no heap data: saving it is a plain copy.
        let cascade = self.cascade.clone();
        let a = Controller::act(self, s, target);
        self.cascade = cascade;
        a
    }
}

impl Controller for Auto {
    fn reset(&mut self, params: &TaskParams) {
        self.model = Model::new(params);
        self.box_size = params.mdp.box_size;
        Controller::reset(&mut self.cascade, params);
        self.planner.reset();
    }

    fn act(&mut self, s: &FrameState, target: [f64; 2]) -> Action {
        if !s.is_finite() || !target.iter().all(|v| v.is_finite()) {
            // Nothing sane to plan on: hold level hover thrust.
            let a = self.model.hover_action();
            self.cascade.applied(a);
            return a;
        }
        let start = ModelState {
            s: *s,
            motor: self.cascade.motor(),
        };
        match self
            .planner
            .decide(&self.model, &self.cascade, &start, target, self.box_size)
        {
            Decision::Cascade => self.cascade.act(s, target),
            Decision::Plan(a) => {
                self.cascade.applied(a);
                a
            }
        }
    }

    fn applied(&mut self, action: Action) {
        self.cascade.applied(action);
    }
}
