//! Policies: the [`Policy`] trait that the companion, evaluation and the
//! trainers drive, the policy's [`history`] of recent steps, the frozen
//! input [`Normaliser`], the flight [`MlpPolicy`] and the versioned
//! [`PolicyFile`].

pub mod file;
pub mod history;
mod mlp_policy;
pub mod normaliser;

pub use file::{
    GuardModel, PolicyFile, PolicyFileError, Provenance, ACTION_MAPPING, POLICY_FORMAT,
    POLICY_FORMAT_V2,
};
pub use history::{History, HistoryLanes, HistorySpec, HISTORY_LAYOUT, HISTORY_LAYOUT_MEAN};
pub use mlp_policy::MlpPolicy;
pub use normaliser::{Normaliser, NormaliserError, RunningStats, NORM_CLIP, NORM_EPS};

use crate::sim::{Action, Obs};

/// Anything that maps an observation to an action in [-1, 1]².
pub trait Policy: Send {
    /// The deterministic action for `obs`, one control step after the
    /// previous call. Implementations must return finite values in [-1, 1]
    /// for any finite observation.
    fn act(&mut self, obs: &Obs) -> Action;

    /// Forgets everything kept between steps: called at a new episode, a
    /// mode change and a lost link, so that a policy with a history never
    /// reads a past that is not this flight's. Memoryless policies keep the
    /// default, which does nothing.
    fn reset(&mut self) {}

    /// The step just flown was not one control period: the opening throw
    /// and fall run inside an episode's first `step`, so that transition
    /// never enters a history (a vehicle streams the fall at 60 Hz with
    /// the motors off, and the companion starts the history after it; see
    /// [`history`]). Called by training and evaluation after each episode's
    /// first step. A history policy forgets its history; controllers that
    /// keep a plan keep it (the default does nothing).
    fn history_break(&mut self) {}
}
