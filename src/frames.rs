//! The one mapping between env units and SI / MAVLink units.
//!
//! The vehicle moves in the vertical North–Down plane of a local NED frame:
//! x north \[m\], z down \[m\] (altitude h = −z), pitch θ \[rad\] positive nose-up,
//! pitch rate q [rad/s]. The env measures pixels with y up: 1 m = 100 px,
//! env_x = 100·x, env_y = −100·z, env_θ = θ, env_ω = q.
//!
//! Motors: motor 1 = rear = the env's left motor (−40 px along body x),
//! motor 2 = front = the env's right motor. Normalised thrust u ∈ [0, 1] is
//! absolute: u = 1 is 10 N (env force 1000), so the nominal 1 kg vehicle
//! hovers at u = 0.5 on both motors. A policy action a ∈ [−1, 1] maps to
//! u = a/2 + 0.5. See `docs/frames.md` for the drawing.

use crate::sim::obs::FrameState;

/// Pixels per metre.
pub const PX_PER_M: f64 = 100.0;
/// Env force units per newton (the nominal 1 kg drone weighs 10 N = 1000).
pub const FORCE_PER_N: f64 = 100.0;
/// Thrust of one motor at u = 1 \[N\].
pub const MAX_THRUST_N: f64 = 10.0;

/// The action mapping every policy and demo file declares; loading a file
/// with another mapping is refused.
pub const ACTION_MAPPING: &str =
    "a in [-1,1]^2 -> u = a/2 + 0.5; [rear (motor 1, env left), front (motor 2, env right)]";

/// Planar vehicle state in SI units, local NED (y = vy = 0).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NedState {
    /// North position \[m\].
    pub x: f64,
    /// Down position \[m\] (altitude is −z).
    pub z: f64,
    /// Pitch \[rad\], positive nose-up.
    pub pitch: f64,
    /// North velocity [m/s].
    pub vx: f64,
    /// Down velocity [m/s].
    pub vz: f64,
    /// Pitch rate [rad/s].
    pub pitch_rate: f64,
}

impl NedState {
    /// Converts to env units.
    pub fn to_env(&self) -> FrameState {
        FrameState {
            x: self.x * PX_PER_M,
            y: -self.z * PX_PER_M,
            theta: self.pitch,
            vx: self.vx * PX_PER_M,
            vy: -self.vz * PX_PER_M,
            w: self.pitch_rate,
        }
    }

    /// Converts from env units.
    pub fn from_env(s: &FrameState) -> Self {
        NedState {
            x: s.x / PX_PER_M,
            z: -s.y / PX_PER_M,
            pitch: s.theta,
            vx: s.vx / PX_PER_M,
            vz: -s.vy / PX_PER_M,
            pitch_rate: s.w,
        }
    }
}

/// A target position (x north, z down) \[m\] → env pixels (x, y up).
pub fn target_to_env(x: f64, z: f64) -> [f64; 2] {
    [x * PX_PER_M, -z * PX_PER_M]
}

/// An env target \[px\] → (x north, z down) \[m\].
pub fn target_from_env(t: [f64; 2]) -> (f64, f64) {
    (t[0] / PX_PER_M, -t[1] / PX_PER_M)
}

/// Policy action a ∈ [−1, 1] → normalised thrust u ∈ [0, 1] (clamped).
pub fn action_to_thrust(a: f32) -> f32 {
    (a / 2.0 + 0.5).clamp(0.0, 1.0)
}

/// Normalised thrust u → policy action a = 2u − 1. The env computes the
/// force from `a` in f32, so `u` round-trips through `a` exactly when it is a
/// multiple of 2⁻²³ or coarser.
pub fn thrust_to_action(u: f32) -> f32 {
    (u - 0.5) * 2.0
}

/// Normalised thrust → servo PWM \[µs\]: 1000 + 1000·u, rounded to nearest.
pub fn thrust_to_pwm(u: f32) -> u16 {
    (1000.0 + 1000.0 * u.clamp(0.0, 1.0) as f64).round() as u16
}

/// Servo PWM \[µs\] → normalised thrust (clamped to [0, 1]).
pub fn pwm_to_thrust(pwm: u16) -> f32 {
    ((pwm as f32 - 1000.0) / 1000.0).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn hover_is_half_thrust() {
        assert_eq!(action_to_thrust(0.0), 0.5);
        assert_eq!(crate::sim::env::thrust_force(thrust_to_action(0.5)), 500.0);
        assert_eq!(thrust_to_pwm(0.5), 1500);
        assert_eq!(pwm_to_thrust(2000), 1.0);
    }

    #[test]
    fn axes_point_the_documented_way() {
        // 2 m north, 3 m up, climbing 1 m/s, pitched nose-up.
        let s = NedState {
            x: 2.0,
            z: -3.0,
            pitch: 0.1,
            vx: 0.0,
            vz: -1.0,
            pitch_rate: 0.2,
        };
        let e = s.to_env();
        assert_eq!(
            (e.x, e.y, e.vy, e.theta, e.w),
            (200.0, 300.0, 100.0, 0.1, 0.2)
        );
        assert_eq!(target_to_env(4.0, -5.0), [400.0, 500.0]);
        assert_eq!(target_from_env([400.0, 500.0]), (4.0, -5.0));
    }

    proptest! {
        #[test]
        fn state_round_trip(x in -10.0..10.0f64, z in -10.0..10.0f64, p in -3.0..3.0f64,
                            vx in -20.0..20.0f64, vz in -20.0..20.0f64, q in -20.0..20.0f64) {
            let s = NedState { x, z, pitch: p, vx, vz, pitch_rate: q };
            let back = NedState::from_env(&s.to_env());
            for (a, b) in [(s.x, back.x), (s.z, back.z), (s.vx, back.vx), (s.vz, back.vz)] {
                prop_assert!((a - b).abs() <= 1e-12 * (1.0 + a.abs()));
            }
            prop_assert_eq!(s.pitch, back.pitch);
            prop_assert_eq!(s.pitch_rate, back.pitch_rate);
        }

        #[test]
        fn pwm_round_trip(pwm in 1000u16..=2000) {
            prop_assert_eq!(thrust_to_pwm(pwm_to_thrust(pwm)), pwm);
        }

        #[test]
        fn thrust_round_trip(u in 0.0f32..=1.0) {
            let back = action_to_thrust(thrust_to_action(u));
            prop_assert!((back - u).abs() <= 1e-7);
        }
    }
}
