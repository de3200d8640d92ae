//! Task parameters, grouped as dynamics, MDP and sensing (after RLtools'
//! environment parameters), with the reference env as the default.
//!
//! All values are in env units: px, seconds, radians, and forces where 1000
//! is the nominal drone's weight (1 m = 100 px, 1 N = 100 force units; see
//! [`crate::frames`]). Scenario files (`sitl/scenarios/*.toml`, read by
//! [`super::scenario`]) are these structs in TOML, plus per-episode
//! randomisation ranges.
//!
//! [`TaskParams::validate`] refuses values the env cannot run meaningfully
//! (the limits are the `*_MAX` constants below and are listed in
//! `docs/sim.md`), naming the offending key.

use serde::{Deserialize, Serialize};

/// Largest accepted `dynamics.mass_scale` and `dynamics.inertia_scale`.
/// Above 2 the drone cannot hover at all (two motors give at most twice the
/// nominal weight); 5 leaves room for deliberately impossible tasks.
pub const SCALE_MAX: f64 = 5.0;
/// Largest accepted motor gain (thrust multiplier).
pub const MOTOR_GAIN_MAX: f64 = 2.0;
/// Largest accepted motor time constant \[s\].
pub const MOTOR_LAG_MAX_S: f64 = 1.0;
/// Largest accepted magnitude of each wind component [env force units];
/// 2000 is twice the nominal weight (20 N).
pub const WIND_MAX: f64 = 2000.0;
/// Largest accepted `mdp.fall_steps`.
pub const FALL_STEPS_MAX: u32 = 1000;
/// Observation noise must stay below this (observations live in [-1, 1]).
pub const OBS_NOISE_STD_LIMIT: f64 = 1.0;

/// A parameter value [`TaskParams::validate`] refuses.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{key} = {value}: {reason}")]
pub struct InvalidParam {
    /// Dotted key as written in a scenario file, e.g. `dynamics.mass_scale`.
    pub key: String,
    /// The refused value, formatted.
    pub value: String,
    /// What the value must satisfy.
    pub reason: String,
}

impl InvalidParam {
    fn new(key: &str, value: impl std::fmt::Debug, reason: impl Into<String>) -> Self {
        InvalidParam {
            key: key.to_string(),
            value: format!("{value:?}"),
            reason: reason.into(),
        }
    }
}

/// `lo < v <= hi` (and finite).
fn check_open_closed(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), InvalidParam> {
    if v.is_finite() && v > lo && v <= hi {
        Ok(())
    } else {
        Err(InvalidParam::new(
            key,
            v,
            format!("must be finite and in ({lo}, {hi}]"),
        ))
    }
}

/// `lo <= v <= hi` (and finite).
fn check_closed(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), InvalidParam> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(InvalidParam::new(
            key,
            v,
            format!("must be finite and in [{lo}, {hi}]"),
        ))
    }
}

/// A `[lo, hi]` interval, finite, ordered, strictly inside `(lo_bound, hi_bound)`.
fn check_interval(
    key: &str,
    r: [f64; 2],
    lo_bound: f64,
    hi_bound: f64,
) -> Result<(), InvalidParam> {
    if !(r[0].is_finite() && r[1].is_finite()) {
        return Err(InvalidParam::new(key, r, "must be finite"));
    }
    if r[0] > r[1] {
        return Err(InvalidParam::new(key, r, "lower end exceeds upper end"));
    }
    if r[0] <= lo_bound || r[1] >= hi_bound {
        return Err(InvalidParam::new(
            key,
            r,
            format!("must lie strictly inside ({lo_bound}, {hi_bound})"),
        ));
    }
    Ok(())
}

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
    /// First-order motor time constant \[s\]; 0 = instantaneous (reference).
    pub motor_lag_s: f64,
    /// Constant world-frame force on the frame (x right, y up) [env force units].
    pub wind: [f64; 2],
}

impl DynamicsParams {
    /// Checks every field against its accepted range (see the module docs).
    pub fn validate(&self) -> Result<(), InvalidParam> {
        check_open_closed("dynamics.mass_scale", self.mass_scale, 0.0, SCALE_MAX)?;
        check_open_closed("dynamics.inertia_scale", self.inertia_scale, 0.0, SCALE_MAX)?;
        for (i, key) in [
            "dynamics.motor_gain[0] (rear)",
            "dynamics.motor_gain[1] (front)",
        ]
        .iter()
        .enumerate()
        {
            check_open_closed(key, self.motor_gain[i], 0.0, MOTOR_GAIN_MAX)?;
        }
        check_closed(
            "dynamics.motor_lag_s",
            self.motor_lag_s,
            0.0,
            MOTOR_LAG_MAX_S,
        )?;
        for (i, key) in ["dynamics.wind[0] (x)", "dynamics.wind[1] (y)"]
            .iter()
            .enumerate()
        {
            check_closed(key, self.wind[i], -WIND_MAX, WIND_MAX)?;
        }
        Ok(())
    }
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
    /// Start square, x range \[px\].
    pub start_x: [f64; 2],
    /// Start square, y range \[px\].
    pub start_y: [f64; 2],
    /// Start angle range \[rad\].
    pub start_angle: [f64; 2],
    /// Target square, x range \[px\].
    pub target_x: [f64; 2],
    /// Target square, y range \[px\].
    pub target_y: [f64; 2],
    /// Flight box width and height \[px\]; leaving it ends the episode.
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

impl MdpParams {
    /// Checks the box, the squares, the throw and the step counts. The start
    /// and target squares must lie strictly inside the box: the observation
    /// divides by `t` and `box − t`, and a start on a wall fails at once.
    pub fn validate(&self) -> Result<(), InvalidParam> {
        for (i, key) in ["mdp.box_size[0] (width)", "mdp.box_size[1] (height)"]
            .iter()
            .enumerate()
        {
            let v = self.box_size[i];
            if !(v.is_finite() && v > 0.0) {
                return Err(InvalidParam::new(key, v, "must be finite and positive"));
            }
        }
        let [w, h] = self.box_size;
        check_interval("mdp.start_x", self.start_x, 0.0, w)?;
        check_interval("mdp.start_y", self.start_y, 0.0, h)?;
        check_interval("mdp.target_x", self.target_x, 0.0, w)?;
        check_interval("mdp.target_y", self.target_y, 0.0, h)?;
        let half_pi = std::f64::consts::FRAC_PI_2;
        check_interval("mdp.start_angle", self.start_angle, -half_pi, half_pi)?;
        check_closed("mdp.throw_force_max", self.throw_force_max, 0.0, f64::MAX)?;
        check_closed(
            "mdp.throw_rotation_max",
            self.throw_rotation_max,
            0.0,
            f64::MAX,
        )?;
        if self.fall_steps > FALL_STEPS_MAX {
            return Err(InvalidParam::new(
                "mdp.fall_steps",
                self.fall_steps,
                format!("must be at most {FALL_STEPS_MAX}"),
            ));
        }
        if self.max_steps == 0 {
            return Err(InvalidParam::new("mdp.max_steps", 0, "must be at least 1"));
        }
        Ok(())
    }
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

impl SensingParams {
    /// Checks the noise level: finite, in [0, 1).
    pub fn validate(&self) -> Result<(), InvalidParam> {
        let v = self.obs_noise_std;
        if v.is_finite() && (0.0..OBS_NOISE_STD_LIMIT).contains(&v) {
            Ok(())
        } else {
            Err(InvalidParam::new(
                "sensing.obs_noise_std",
                v,
                format!("must be finite and in [0, {OBS_NOISE_STD_LIMIT})"),
            ))
        }
    }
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

impl TaskParams {
    /// The command fraction `u ∈ [0, ∞)` (0 = off, 1 = full thrust) each
    /// motor needs to hold the drone's weight against the vertical wind,
    /// shared equally: `(m·g − wind_y) / 2 / (gain · 1000)`. Above 1 the
    /// drone cannot hover; the nominal drone needs 0.5.
    pub fn hover_command(&self) -> [f64; 2] {
        let d = &self.dynamics;
        let weight: f64 = crate::sim::dynamics::MASSES.iter().sum::<f64>()
            * d.mass_scale
            * -crate::sim::dynamics::GRAVITY;
        let half = ((weight - d.wind[1]) / 2.0).max(0.0);
        d.motor_gain.map(|g| {
            if g > 0.0 {
                half / (g * 1000.0)
            } else {
                f64::INFINITY
            }
        })
    }

    /// Checks every group; the first refused value is reported.
    pub fn validate(&self) -> Result<(), InvalidParam> {
        self.dynamics.validate()?;
        self.mdp.validate()?;
        self.sensing.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(p: TaskParams) -> InvalidParam {
        p.validate().expect_err("should be refused")
    }

    #[test]
    fn defaults_are_valid() {
        TaskParams::default().validate().unwrap();
    }

    #[test]
    fn out_of_range_values_name_their_key() {
        let d = TaskParams::default();
        let mut p = d;
        p.dynamics.mass_scale = 0.0;
        assert_eq!(refused(p).key, "dynamics.mass_scale");
        p.dynamics.mass_scale = 5.5;
        assert_eq!(refused(p).key, "dynamics.mass_scale");
        p = d;
        p.dynamics.inertia_scale = f64::NAN;
        assert_eq!(refused(p).key, "dynamics.inertia_scale");
        p = d;
        p.dynamics.motor_gain[1] = 2.01;
        assert!(refused(p).key.starts_with("dynamics.motor_gain[1]"));
        p.dynamics.motor_gain = [0.0, 1.0];
        assert!(refused(p).key.starts_with("dynamics.motor_gain[0]"));
        p = d;
        p.dynamics.motor_lag_s = -0.01;
        assert_eq!(refused(p).key, "dynamics.motor_lag_s");
        p = d;
        p.dynamics.wind = [0.0, f64::INFINITY];
        assert!(refused(p).key.starts_with("dynamics.wind[1]"));
        p = d;
        p.mdp.box_size = [800.0, 0.0];
        assert!(refused(p).key.starts_with("mdp.box_size[1]"));
        p = d;
        p.mdp.start_x = [600.0, 200.0];
        let e = refused(p);
        assert_eq!(e.key, "mdp.start_x");
        assert!(e.reason.contains("lower end"), "{e}");
        p = d;
        p.mdp.target_y = [50.0, 800.0];
        assert_eq!(refused(p).key, "mdp.target_y");
        p = d;
        p.mdp.target_x = [0.0, 750.0];
        assert_eq!(refused(p).key, "mdp.target_x");
        p = d;
        p.mdp.start_angle = [-2.0, 0.0];
        assert_eq!(refused(p).key, "mdp.start_angle");
        p = d;
        p.mdp.throw_force_max = -1.0;
        assert_eq!(refused(p).key, "mdp.throw_force_max");
        p = d;
        p.mdp.throw_rotation_max = -1.0;
        assert_eq!(refused(p).key, "mdp.throw_rotation_max");
        p = d;
        p.mdp.fall_steps = 1001;
        assert_eq!(refused(p).key, "mdp.fall_steps");
        p = d;
        p.mdp.max_steps = 0;
        assert_eq!(refused(p).key, "mdp.max_steps");
        p = d;
        p.sensing.obs_noise_std = 1.0;
        assert_eq!(refused(p).key, "sensing.obs_noise_std");
        p.sensing.obs_noise_std = -0.1;
        assert_eq!(refused(p).key, "sensing.obs_noise_std");
    }

    #[test]
    fn edges_of_the_ranges_are_accepted() {
        let mut p = TaskParams::default();
        p.dynamics.mass_scale = SCALE_MAX;
        p.dynamics.motor_gain = [MOTOR_GAIN_MAX, MOTOR_GAIN_MAX];
        p.dynamics.motor_lag_s = MOTOR_LAG_MAX_S;
        p.dynamics.wind = [-WIND_MAX, WIND_MAX];
        p.mdp.fall_steps = FALL_STEPS_MAX;
        p.mdp.max_steps = 1;
        p.mdp.throw_force_max = 0.0;
        p.mdp.start_x = [400.0, 400.0];
        p.sensing.obs_noise_std = 0.999;
        p.validate().unwrap();
    }
}
