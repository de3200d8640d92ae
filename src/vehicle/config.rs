//! Configuration of the SITL vehicle: identity, timing mode, where each
//! episode's task parameters and target come from.

use std::fmt;
use std::sync::Arc;

use crate::sim::params::TaskParams;

/// A function giving the task parameters of the episode with a seed.
pub type ParamsFn = Arc<dyn Fn(u64) -> TaskParams + Send + Sync>;

/// Where each episode's task parameters come from.
#[derive(Clone)]
pub enum TaskSource {
    /// The same parameters every episode.
    Fixed(TaskParams),
    /// Parameters drawn per episode from its seed (a scenario's randomisation).
    PerEpisode(ParamsFn),
}

impl TaskSource {
    /// The parameters of the episode with `seed`.
    pub fn params(&self, seed: u64) -> TaskParams {
        match self {
            TaskSource::Fixed(p) => *p,
            TaskSource::PerEpisode(f) => f(seed),
        }
    }
}

impl fmt::Debug for TaskSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TaskSource::Fixed(p) => f.debug_tuple("Fixed").field(p).finish(),
            TaskSource::PerEpisode(_) => f.write_str("PerEpisode(..)"),
        }
    }
}

/// Where each episode's target comes from. A companion's
/// SET_POSITION_TARGET_LOCAL_NED overrides it for the rest of the episode
/// (or the upcoming one, while disarmed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TargetSource {
    /// The target the episode's draws give (the drone2d target square).
    Episode,
    /// The same target every episode: x north \[m\], z down \[m\].
    Fixed {
        /// North \[m\].
        x: f64,
        /// Down \[m\] (altitude is −z).
        z: f64,
    },
}

/// Everything [`super::Vehicle::new`] needs.
#[derive(Clone, Debug)]
pub struct VehicleConfig {
    /// MAVLink system id of the vehicle (contract default 1).
    pub sysid: u8,
    /// MAVLink component id of the vehicle (contract default 1).
    pub compid: u8,
    /// Lockstep: in OFFBOARD, one physics step per matching
    /// HIL_ACTUATOR_CONTROLS instead of 60 Hz wall-clock pacing.
    pub lockstep: bool,
    /// Seed of the first episode; episode k uses `first_seed + k`.
    pub first_seed: u64,
    /// Task parameters per episode.
    pub tasks: TaskSource,
    /// Target per episode.
    pub target: TargetSource,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        VehicleConfig {
            sysid: 1,
            compid: 1,
            lockstep: false,
            first_seed: 0,
            tasks: TaskSource::Fixed(TaskParams::default()),
            target: TargetSource::Episode,
        }
    }
}
