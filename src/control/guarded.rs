//! [`Guarded`]: a learned policy that hands the motors to AUTO's recovery
//! planner while the planner, shadowing every step on a dynamics model,
//! judges the drone in need of a recovery, and takes them back after.
//!
//! This measures what a recovery planner on an *identified* model
//! ([`super::identify`]) would add to the learned policy in flight; it is
//! an evaluation tool, not yet something the companion flies.

use super::ObsPilot;
use crate::nn::clip_unit;
use crate::policy::{MlpPolicy, Policy};
use crate::sim::params::TaskParams;
use crate::sim::{Action, Obs};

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
}
