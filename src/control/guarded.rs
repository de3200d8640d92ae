//! [`Guarded`]: a learned policy that hands the motors to AUTO's recovery
//! planner while the planner, shadowing every step on a dynamics model,
//! judges the drone in need of a recovery, and takes them back after.
//!
//! The model is one vehicle's dynamics: the true ones in evaluation, an
//! *identified* one ([`super::identify`]) after a flight, or a scenario
//! file the operator trusts. `metafly eval --guard MODEL` measures what it
//! adds; `metafly fly --guard MODEL` flies it on a vehicle (the companion
//! sees only observations, as [`ObsPilot`] does); `metafly bench guard`
//! prints its compute per step.

use super::ObsPilot;
use crate::nn::clip_unit;
use crate::policy::{GuardModel, MlpPolicy, Policy, PolicyFile};
use crate::sim::params::TaskParams;
use crate::sim::scenario::Scenario;
use crate::sim::{Action, Obs};

/// Why a scenario or a file's model cannot be a guard's model.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GuardModelError {
    /// A randomized scenario is a distribution of vehicles, not one.
    #[error(
        "scenario {0:?} randomizes its parameters: a guard plans on one vehicle's model (use a fixed scenario)"
    )]
    Randomized(String),
    /// The model's flight box differs from the one observations are built in.
    #[error("{name} plans in a {model:?} px flight box, the observations a {flown:?} px one")]
    BoxMismatch {
        /// Which model (`scenario "heavy"`, `the policy file's guard model`).
        name: String,
        /// The scenario's box \[px\].
        model: [f64; 2],
        /// The flight's box \[px\].
        flown: [f64; 2],
    },
}

/// The model a guard plans on from a fixed scenario whose flight box is
/// `box_size` \[px\], the box the flown observations are built in.
pub fn guard_model(sc: &Scenario, box_size: [f64; 2]) -> Result<TaskParams, GuardModelError> {
    if sc.is_randomized() {
        return Err(GuardModelError::Randomized(sc.name.clone()));
    }
    in_box(format!("scenario {:?}", sc.name), sc.params, box_size)
}

/// The model of the guard `file` carries, if any, checked against the
/// flight box `box_size` \[px\] as [`guard_model`] checks a scenario.
pub fn file_guard_model(
    file: &PolicyFile,
    box_size: [f64; 2],
) -> Result<Option<TaskParams>, GuardModelError> {
    file.guard()
        .map(|g| {
            in_box(
                "the policy file's guard model".into(),
                guard_params(g),
                box_size,
            )
        })
        .transpose()
}

fn in_box(
    name: String,
    params: TaskParams,
    box_size: [f64; 2],
) -> Result<TaskParams, GuardModelError> {
    if params.mdp.box_size != box_size {
        return Err(GuardModelError::BoxMismatch {
            name,
            model: params.mdp.box_size,
            flown: box_size,
        });
    }
    Ok(params)
}

/// The planning model of a policy file's [`GuardModel`]: its dynamics in
/// the reference task (flight box, sensing and targets as the reference
/// env has them).
pub fn guard_params(g: &GuardModel) -> TaskParams {
    TaskParams {
        dynamics: g.dynamics,
        ..TaskParams::default()
    }
}

/// How to fly a policy file.
#[derive(Clone, Copy, Debug)]
pub enum GuardChoice<'a> {
    /// Guarded by the file's own model if it carries one, else alone.
    FromFile,
    /// Guarded by this model, whatever the file carries.
    Model(&'a TaskParams),
    /// The network alone.
    Off,
}

/// The flight controller of `file`: its deterministic policy, guarded as
/// `choice` says. What `metafly fly`, `metafly eval` and adaptation's
/// evaluation flights fly.
pub fn flier(file: &PolicyFile, choice: GuardChoice<'_>) -> Box<dyn Policy> {
    let model = match choice {
        GuardChoice::FromFile => file.guard().map(guard_params),
        GuardChoice::Model(m) => Some(*m),
        GuardChoice::Off => None,
    };
    match model {
        Some(m) => Box::new(Guarded::new(file.policy(), &m)),
        None => Box::new(file.policy()),
    }
}

/// The learned policy, with AUTO's planner on `model` flying its recoveries.
pub struct Guarded {
    policy: MlpPolicy,
    pilot: ObsPilot,
    planner_steps: u64,
}

impl Guarded {
    /// `policy` guarded by AUTO planning with `model` (its flight box must
    /// be the vehicle's).
    pub fn new(policy: MlpPolicy, model: &TaskParams) -> Guarded {
        Guarded {
            policy,
            pilot: ObsPilot::new(model),
            planner_steps: 0,
        }
    }

    /// Steps the planner has flown since construction.
    pub fn planner_steps(&self) -> u64 {
        self.planner_steps
    }
}

impl Policy for Guarded {
    fn act(&mut self, obs: &Obs) -> Action {
        let shadow = self.pilot.label(obs);
        let a = if self.pilot.recovering() {
            self.planner_steps += 1;
            shadow
        } else {
            self.policy.mean(obs).map(clip_unit)
        };
        // Both sides hear what was flown: the pilot's motor filter and plan,
        // the policy's history.
        self.pilot.applied(a);
        self.policy.record(obs, a);
        a
    }

    fn reset(&mut self) {
        self.pilot.reset();
        self.policy.reset();
    }

    fn history_break(&mut self) {
        self.policy.history_break();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::eval::evaluate;
    use crate::policy::PolicyFile;
    use crate::sim::scenario::Scenario;

    #[test]
    fn the_planner_flies_the_recoveries_and_the_policy_the_rest() {
        let file = PolicyFile::load(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/history-h8.json"
        ))
        .unwrap();
        let sc = Scenario::shipped("heavy").unwrap();
        let mut g = Guarded::new(file.policy(), &sc.params);
        let (s, _) = evaluate(&mut g, |q| sc.episode_params(q), 1000, 6);
        let flown = 6.0 * s.mean_length;
        let planned = g.planner_steps() as f64;
        assert!(
            planned > 0.0 && planned < 0.5 * flown,
            "{planned} of {flown}"
        );
        // The policy alone flies other actions on the same episodes.
        let (alone, _) = evaluate(&mut file.policy(), |q| sc.episode_params(q), 1000, 6);
        assert_ne!(alone.mean_return, s.mean_return);
    }

    #[test]
    fn a_guard_model_is_one_vehicle_in_the_flown_box() {
        let heavy = Scenario::shipped("heavy").unwrap();
        let b = heavy.params.mdp.box_size;
        assert_eq!(guard_model(&heavy, b).unwrap(), heavy.params);
        let r = Scenario::shipped("randomized").unwrap();
        let e = guard_model(&r, b).unwrap_err();
        assert!(e.to_string().contains("one vehicle"), "{e}");
        let e = guard_model(&heavy, [400.0, 800.0]).unwrap_err();
        assert!(matches!(e, GuardModelError::BoxMismatch { .. }), "{e}");
    }
}
