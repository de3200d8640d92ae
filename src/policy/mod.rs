//! Policies: the [`Policy`] trait that the companion, evaluation and the
//! trainers drive, the frozen observation [`Normaliser`], the flight
//! [`MlpPolicy`] and the versioned [`PolicyFile`].

pub mod file;
mod mlp_policy;
pub mod normaliser;

pub use file::{PolicyFile, PolicyFileError, Provenance, ACTION_MAPPING, POLICY_FORMAT};
pub use mlp_policy::MlpPolicy;
pub use normaliser::{Normaliser, NormaliserError, RunningStats, NORM_CLIP, NORM_EPS};

use crate::sim::{Action, Obs};

/// Anything that maps an observation to an action in [-1, 1]².
pub trait Policy: Send {
    /// The deterministic action for `obs`. Implementations must return finite
    /// values in [-1, 1] for any finite observation.
    fn act(&mut self, obs: &Obs) -> Action;
}
