//! Task parameters, grouped as dynamics, MDP and sensing (after RLtools'
//! environment parameters), with the reference env as the default.
//!
//! All values are in env units: px, seconds, radians, and forces where 1000
//! is the nominal drone's weight (1 m = 100 px, 1 N = 100 force units; see
//! [`crate::frames`]). Scenario files (`sitl/scenarios/*.toml`) are these
//! structs in TOML, plus per-episode randomisation ranges.

use serde::{Deserialize, Serialize};

/// Physical properties of the vehicle and its surroundings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsParams {
    /// Multiplies every body's mass (1 = the reference 1.0 total).
    pub mass_scale: f64,
    /// Multiplies every body's moment of inertia.
    pub inertia_scale: f64,
    /// Thrust gain of the rear (left, motor 1) and front (right, motor 2) motor.
    pub motor_gain: [f64; 2],
    /// First-order motor time constant [s]; 0 = instantaneous (reference).
    pub motor_lag_s: f64,
    /// Constant world-frame force on the frame (x right, y up) [env force units].
    pub wind: [f64; 2],
}

impl Default for DynamicsParams {
    fn default() -> Self {
        DynamicsParams {
            mass_scale: 1.0,
            inertia_scale: 1.0,
            motor_gain: [1.0, 1.0],
            motor_lag_s: 0.0,
            wind: [0.0, 0.0],
        }
    }
}

/// The decision process: where episodes start, where targets lie, the
/// flight box, the initial throw and the episode length.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MdpParams {
    /// Start square, x range [px].
    pub start_x: [f64; 2],
    /// Start square, y range [px].
    pub start_y: [f64; 2],
    /// Start angle range [rad].
    pub start_angle: [f64; 2],
    /// Target square, x range [px].
    pub target_x: [f64; 2],
    /// Target square, y range [px].
    pub target_y: [f64; 2],
    /// Flight box width and height [px]; leaving it ends the episode.
    pub box_size: [f64; 2],
    /// Throw the drone at the start of each episode.
    pub initial_throw: bool,
    /// Largest throw force (uniform in [0, max]).
    pub throw_force_max: f64,
    /// Largest throw rotation parameter ρ (uniform in [-max, max]; torque −80ρ).
    pub throw_rotation_max: f64,
    /// Physics steps with the motors off after the throw.
    pub fall_steps: u32,
    /// Episode length in `step()` calls.
    pub max_steps: u32,
}

impl Default for MdpParams {
    fn default() -> Self {
        MdpParams {
            start_x: [200.0, 600.0],
            start_y: [200.0, 600.0],
            start_angle: [-std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_4],
            target_x: [50.0, 750.0],
            target_y: [50.0, 750.0],
            box_size: [800.0, 800.0],
            initial_throw: true,
            throw_force_max: 25_000.0,
            throw_rotation_max: 3_000.0,
            fall_steps: 10,
            max_steps: 500,
        }
    }
}

/// What the vehicle's sensors add.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensingParams {
    /// Standard deviation of Gaussian noise added to each observation the
    /// policy sees (reward and termination use the true state).
    pub obs_noise_std: f64,
}

impl Default for SensingParams {
    fn default() -> Self {
        SensingParams { obs_noise_std: 0.0 }
    }
}

/// Everything that defines one task. The default is exactly the reference env.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskParams {
    /// Vehicle and surroundings.
    pub dynamics: DynamicsParams,
    /// Decision process.
    pub mdp: MdpParams,
    /// Sensors.
    pub sensing: SensingParams,
}
