//! Policies: the [`Policy`] trait that the companion, evaluation and the
//! trainers drive, and the versioned policy file with its frozen normaliser.

use crate::sim::{Action, Obs};

/// Anything that maps an observation to an action in [-1, 1]².
pub trait Policy: Send {
    /// The deterministic action for `obs`. Implementations must return finite
    /// values in [-1, 1] for any finite observation.
    fn act(&mut self, obs: &Obs) -> Action;
}
