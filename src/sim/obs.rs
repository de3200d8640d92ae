//! The one observation builder, used by training, evaluation, the SITL and
//! the companion in flight. It also holds the reward and failure rules, which
//! are functions of the observation in the reference env.

use super::Obs;

/// Planar state of the frame body in env units: px, px/s, rad (counter-
/// clockwise positive, unwrapped), rad/s, y up.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameState {
    /// Horizontal position \[px\], 0 at the left wall.
    pub x: f64,
    /// Height \[px\], 0 at the floor.
    pub y: f64,
    /// Angle \[rad\], positive counter-clockwise.
    pub theta: f64,
    /// Horizontal velocity [px/s].
    pub vx: f64,
    /// Vertical velocity [px/s], positive up.
    pub vy: f64,
    /// Angular velocity [rad/s].
    pub w: f64,
}

impl FrameState {
    /// True when every field is a finite number.
    pub fn is_finite(&self) -> bool {
        [self.x, self.y, self.theta, self.vx, self.vy, self.w]
            .iter()
            .all(|v| v.is_finite())
    }
}

/// `min(max(z, lo), hi)`, letting NaN through so that failure checks see it.
#[inline(always)]
fn clip(z: f64, lo: f64, hi: f64) -> f64 {
    if z < lo {
        lo
    } else if z > hi {
        hi
    } else {
        z
    }
}

/// Signed, normalised distance to the target along one axis, in [-1, 1]:
/// `(p - t) / t` below the target, `(p - t) / (size - t)` above it, written in
/// the reference's two-division form for bit-exactness.
#[inline(always)]
fn target_term(p: f64, t: f64, size: f64) -> f64 {
    if p < t {
        clip(p / t - 1.0, -1.0, 0.0)
    } else {
        clip((-p) / (t - size) + t / (t - size), 0.0, 1.0)
    }
}

/// Builds o0–o7 from the frame state, the target \[px\] and the flight box
/// size \[px\] (800 × 800 in the reference env).
pub fn observe(s: &FrameState, target: [f64; 2], box_size: [f64; 2]) -> Obs {
    [
        clip(s.vx / 1330.0, -1.0, 1.0),
        clip(s.vy / 1330.0, -1.0, 1.0),
        clip(s.w / 11.7, -1.0, 1.0),
        clip(s.theta / std::f64::consts::FRAC_PI_2, -1.0, 1.0),
        target_term(s.x, target[0], box_size[0]),
        target_term(s.y, target[1], box_size[1]),
        clip(s.x / (box_size[0] / 2.0) - 1.0, -1.0, 1.0),
        clip(s.y / (box_size[1] / 2.0) - 1.0, -1.0, 1.0),
    ]
}

/// Shaped reward `1/(|o4| + 0.1) + 1/(|o5| + 0.1)`, 20 on target.
pub fn shaped_reward(o: &Obs) -> f64 {
    1.0 / (o[4].abs() + 0.1) + 1.0 / (o[5].abs() + 0.1)
}

/// Reward that replaces the shaped one on failure.
pub const FAILURE_REWARD: f64 = -10.0;

/// The env's reward for arriving in `o`: [`FAILURE_REWARD`] on a
/// [`failure`], else [`shaped_reward`]. The one definition the env steps
/// with and the flight reports (scores, recordings) recompute.
pub fn step_reward(o: &Obs) -> f64 {
    if failure(o).is_some() {
        FAILURE_REWARD
    } else {
        shaped_reward(o)
    }
}

/// Why an observation means failure.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Failure {
    /// |θ| ≥ π/2.
    Tilt,
    /// Through the floor.
    Ground,
    /// Through a side wall or the ceiling.
    OutOfBox,
    /// A non-finite value: treated as failure, never flown on.
    NonFinite,
}

/// The reference failure test (`|o3| == 1`, `|o6| == 1` or `|o7| == 1`),
/// naming which one; NaN anywhere is a failure too.
pub fn failure(o: &Obs) -> Option<Failure> {
    if o.iter().any(|v| !v.is_finite()) {
        Some(Failure::NonFinite)
    } else if o[3].abs() == 1.0 {
        Some(Failure::Tilt)
    } else if o[7] == -1.0 {
        Some(Failure::Ground)
    } else if o[6].abs() == 1.0 || o[7] == 1.0 {
        Some(Failure::OutOfBox)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_target_reward_is_twenty() {
        let s = FrameState {
            x: 300.0,
            y: 500.0,
            ..Default::default()
        };
        let o = observe(&s, [300.0, 500.0], [800.0, 800.0]);
        assert_eq!(shaped_reward(&o), 20.0);
        assert_eq!(failure(&o), None);
    }

    #[test]
    fn failures_are_named() {
        let base = FrameState {
            x: 400.0,
            y: 400.0,
            ..Default::default()
        };
        let t = [400.0, 400.0];
        let b = [800.0, 800.0];
        let tilt = FrameState { theta: 1.6, ..base };
        assert_eq!(failure(&observe(&tilt, t, b)), Some(Failure::Tilt));
        let floor = FrameState { y: -1.0, ..base };
        assert_eq!(failure(&observe(&floor, t, b)), Some(Failure::Ground));
        let wall = FrameState { x: 800.0, ..base };
        assert_eq!(failure(&observe(&wall, t, b)), Some(Failure::OutOfBox));
        let nan = FrameState {
            vx: f64::NAN,
            ..base
        };
        assert_eq!(failure(&observe(&nan, t, b)), Some(Failure::NonFinite));
    }

    #[test]
    fn target_term_signs() {
        let b = [800.0, 800.0];
        let left = observe(
            &FrameState {
                x: 100.0,
                y: 400.0,
                ..Default::default()
            },
            [400.0, 400.0],
            b,
        );
        assert!(left[4] < 0.0);
        let right = observe(
            &FrameState {
                x: 700.0,
                y: 400.0,
                ..Default::default()
            },
            [400.0, 400.0],
            b,
        );
        assert!(right[4] > 0.0 && right[4] <= 1.0);
    }
}
