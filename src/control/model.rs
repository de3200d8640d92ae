//! The rigid-body view of a task's true dynamics that the controllers plan
//! with: total mass, effective moment of inertia, per-motor gains, the
//! first-order motor lag and the wind, all read from [`TaskParams`].
//!
//! Units are the env's: px, s, rad, forces where 1000 is the nominal weight.
//! The simulated drone is three bodies on stiff-but-not-rigid joints; as a
//! rigid body it has the total mass and the assembly's moment of inertia,
//! which is what a controller needs at 60 Hz.

use crate::sim::dynamics::{ARM, DT, GRAVITY, MASSES, MOMENTS};
use crate::sim::params::TaskParams;

/// Largest force one motor makes at u = 1, before its gain [env force].
pub const MOTOR_MAX: f64 = 1000.0;

/// The planning model of one task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Model {
    /// Total mass [env mass units; 1 = nominal].
    pub mass: f64,
    /// Moment of inertia of the assembly about its centre [mass·px²].
    pub inertia: f64,
    /// Thrust gain of the rear/left and front/right motor.
    pub gain: [f64; 2],
    /// Per-step motor filter coefficient: force += (command − force)·alpha
    /// (1 = no lag).
    pub alpha: f64,
    /// Constant world force on the frame (x right, y up) [env force].
    pub wind: [f64; 2],
    /// Gravity magnitude [px/s²].
    pub g: f64,
}

impl Model {
    /// The model of `params`' dynamics.
    pub fn new(params: &TaskParams) -> Self {
        let d = &params.dynamics;
        let mass: f64 = MASSES.iter().sum::<f64>() * d.mass_scale;
        // The motors' point masses sit at ±ARM from the centre.
        let inertia = (MOMENTS.iter().sum::<f64>() * d.inertia_scale
            + (MASSES[1] + MASSES[2]) * d.mass_scale * ARM * ARM)
            .max(1e-9);
        let alpha = if d.motor_lag_s > 0.0 {
            1.0 - (-DT / d.motor_lag_s).exp()
        } else {
            1.0
        };
        Model {
            mass,
            inertia,
            gain: d.motor_gain,
            alpha,
            wind: d.wind,
            g: -GRAVITY,
        }
    }

    /// Largest force of each motor after its gain [env force].
    pub fn max_force(&self) -> [f64; 2] {
        [
            MOTOR_MAX * self.gain[0].max(0.0),
            MOTOR_MAX * self.gain[1].max(0.0),
        ]
    }
}

/// State of the planning model: the frame state plus the filtered motor
/// forces before gain [env force].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ModelState {
    /// Frame position, angle and velocities (env units).
    pub s: crate::sim::obs::FrameState,
    /// Filtered motor forces before gain (rear/left, front/right).
    pub motor: [f64; 2],
}

impl Model {
    /// Advances `st` by one physics step with `action`, in the env's order:
    /// the motor filter, forces along the current angle, positions with the
    /// old velocities, then velocities.
    pub fn step(&self, st: &mut ModelState, action: crate::sim::Action) {
        for (m, &a) in st.motor.iter_mut().zip(action.iter()) {
            let c = crate::sim::env::thrust_force(a);
            *m = if self.alpha == 1.0 {
                c
            } else {
                *m + (c - *m) * self.alpha
            };
        }
        let fl = st.motor[0] * self.gain[0];
        let fr = st.motor[1] * self.gain[1];
        let s = &mut st.s;
        let (sin, cos) = s.theta.sin_cos();
        let t = fl + fr;
        let ax = (-sin * t + self.wind[0]) / self.mass;
        let ay = (cos * t + self.wind[1]) / self.mass - self.g;
        let aw = ARM * (fr - fl) / self.inertia;
        s.x += s.vx * DT;
        s.y += s.vy * DT;
        s.theta += s.w * DT;
        s.vx += ax * DT;
        s.vy += ay * DT;
        s.w += aw * DT;
    }
}

impl Model {
    /// The action that holds the model still when level: each motor carries
    /// half the weight (less any upward wind) through its own gain.
    pub fn hover_action(&self) -> crate::sim::Action {
        let half = ((self.mass * self.g - self.wind[1]) / 2.0).max(0.0);
        let mut a = [0.0f32; 2];
        for (ai, &gain) in a.iter_mut().zip(self.gain.iter()) {
            let u = if gain > 0.0 {
                (half / gain / MOTOR_MAX).clamp(0.0, 1.0)
            } else {
                1.0
            };
            *ai = ((u - 0.5) * 2.0) as f32;
        }
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Cascade, Controller};
    use crate::sim::env::{Env, Phase};

    #[test]
    fn nominal_model_is_the_reference_drone() {
        let m = Model::new(&TaskParams::default());
        assert_eq!(m.mass, 1.0);
        assert!((m.inertia - 1501.6666666666667).abs() < 1e-9);
        assert_eq!((m.alpha, m.g, m.wind), (1.0, 1000.0, [0.0, 0.0]));
        assert_eq!(m.hover_action(), [0.0, 0.0]);
    }

    #[test]
    fn rigid_model_predicts_the_three_body_drone_over_half_a_second() {
        let mut lagged = TaskParams::default();
        lagged.dynamics.motor_lag_s = 0.08;
        lagged.dynamics.motor_gain = [0.8, 1.1];
        lagged.dynamics.wind = [120.0, -40.0];
        for p in [TaskParams::default(), lagged] {
            let model = Model::new(&p);
            let mut env = Env::new(p);
            env.reset_seeded(3);
            while env.phase() != Phase::Active {
                env.substep([0.0, 0.0]);
            }
            let mut c = Cascade::new(&p);
            Controller::reset(&mut c, &p);
            let mut st = ModelState {
                s: env.frame_state(),
                motor: [0.0, 0.0],
            };
            for _ in 0..30 {
                let a = c.act(&env.frame_state(), env.target());
                model.step(&mut st, a);
                env.step(a);
            }
            let t = env.frame_state();
            assert!(
                (st.s.x - t.x).abs() < 1.0 && (st.s.y - t.y).abs() < 1.0,
                "{st:?} {t:?}"
            );
            assert!((st.s.theta - t.theta).abs() < 0.02);
            assert_eq!(st.motor, c.motor());
        }
    }

    #[test]
    fn hover_action_balances_weak_motors_and_weight() {
        let mut p = TaskParams::default();
        p.dynamics.mass_scale = 1.3;
        p.dynamics.motor_gain = [0.75, 1.0];
        let m = Model::new(&p);
        let a = m.hover_action();
        let mut st = ModelState {
            s: crate::sim::obs::FrameState {
                x: 400.0,
                y: 400.0,
                ..Default::default()
            },
            motor: [0.0, 0.0],
        };
        for _ in 0..60 {
            m.step(&mut st, a);
        }
        // f32 rounding of the action leaves a tiny drift only.
        assert!(st.s.vy.abs() < 0.5 && st.s.w.abs() < 0.01, "{st:?}");
    }
}
