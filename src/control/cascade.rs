//! Cascaded position → attitude controller with model feed-forward: what
//! flies the SITL's AUTO mode whenever the recovery planner is not needed.
//!
//! Position errors become a velocity setpoint through a square-root shaper
//! (linear near the target, constant-deceleration far away, so the drone
//! brakes just in time), the velocity error becomes an acceleration
//! setpoint, and the model turns that into a thrust vector: mass and wind
//! feed-forward give the collective thrust and the pitch setpoint. The same
//! shaper drives pitch to its setpoint through a rate loop, and the mixer
//! solves the two motor forces for collective and torque with the motor
//! gains, keeping the torque when a motor saturates. A first-order motor lag
//! is inverted one step ahead from an internal copy of the env's motor filter.
//! The acceleration limits are scheduled by the task's thrust margin, so a
//! heavy drone or a weak motor plans gentler manoeuvres.
//!
//! Units: env px, s, rad, y up; forces where 1000 is the nominal weight.

use super::model::{Model, MOTOR_MAX};
use crate::sim::dynamics::ARM;
use crate::sim::env::thrust_force;
use crate::sim::obs::FrameState;
use crate::sim::params::TaskParams;
use crate::sim::Action;

/// Tuning of [`Cascade`]. Rates in 1/s, accelerations in px/s² or rad/s².
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CascadeGains {
    /// Velocity setpoint per px of position error near the target [1/s].
    pub pos_kp: f64,
    /// Braking deceleration the position shaper plans with [px/s²].
    pub pos_acc: f64,
    /// Largest speed setpoint [px/s].
    pub vel_max: f64,
    /// Acceleration setpoint per px/s of velocity error [1/s].
    pub vel_kp: f64,
    /// Largest acceleration setpoint [px/s²].
    pub acc_max: f64,
    /// Largest pitch setpoint \[rad\].
    pub tilt_max: f64,
    /// Pitch-rate setpoint per rad of pitch error near the setpoint [1/s].
    pub att_kp: f64,
    /// Angular deceleration the pitch shaper plans with [rad/s²].
    pub att_acc: f64,
    /// Angular acceleration per rad/s of rate error [1/s].
    pub rate_kp: f64,
    /// Fraction of the motors' total force the position loop may ask for.
    pub thrust_frac: f64,
}

/// Tuned by random search on the mean return of [`super::Auto`] over
/// seeds 0–59 of the five benchmark tasks (validated on seeds 1000–1199).
impl Default for CascadeGains {
    fn default() -> Self {
        CascadeGains {
            pos_kp: 2.08,
            pos_acc: 278.0,
            vel_max: 552.0,
            vel_kp: 5.53,
            acc_max: 973.0,
            tilt_max: 0.80,
            att_kp: 8.92,
            att_acc: 8.26,
            rate_kp: 27.1,
            thrust_frac: 0.98,
        }
    }
}

/// Square-root shaper: the rate setpoint that closes `err` linearly with
/// gain `kp` near zero and at constant deceleration `acc` further out.
pub fn sqrt_shaper(err: f64, kp: f64, acc: f64) -> f64 {
    let lin = acc / (kp * kp);
    if err.abs() <= lin {
        kp * err
    } else {
        err.signum() * (2.0 * acc * (err.abs() - lin / 2.0)).sqrt()
    }
}

/// The AUTO controller: holds its model, gains and the motor-filter copy.
#[derive(Clone, Debug)]
pub struct Cascade {
    model: Model,
    /// Gains as given, for the nominal drone.
    base: CascadeGains,
    /// Gains scheduled for this model's thrust margin.
    gains: CascadeGains,
    /// The env's filtered motor forces before gain, as this controller
    /// believes them [env force].
    motor: [f64; 2],
}

impl Cascade {
    /// A controller for `params` with the default gains.
    pub fn new(params: &TaskParams) -> Self {
        Self::with_gains(params, CascadeGains::default())
    }

    /// A controller for `params` with explicit gains.
    pub fn with_gains(params: &TaskParams, gains: CascadeGains) -> Self {
        let model = Model::new(params);
        Cascade {
            model,
            base: gains,
            gains: schedule(&gains, &model),
            motor: [0.0, 0.0],
        }
    }

    /// Forgets the motor state: call at every env reset (motors start at 0).
    pub fn reset(&mut self) {
        self.motor = [0.0, 0.0];
    }

    /// Switches to another task's dynamics (keeps the motor state).
    pub fn set_params(&mut self, params: &TaskParams) {
        self.model = Model::new(params);
        self.gains = schedule(&self.base, &self.model);
    }

    /// The gains in use, after scheduling for the model.
    pub fn gains(&self) -> &CascadeGains {
        &self.gains
    }

    /// The motor-filter copy: forces before gain [env force].
    pub fn motor(&self) -> [f64; 2] {
        self.motor
    }

    /// The planning model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Records that `action` drove the motors for one physics step, so the
    /// motor-filter copy stays right while someone else commands them.
    pub fn applied(&mut self, action: Action) {
        let a = self.model.alpha;
        for (m, &ai) in self.motor.iter_mut().zip(action.iter()) {
            let c = thrust_force(ai);
            *m = if a == 1.0 { c } else { *m + (c - *m) * a };
        }
    }

    /// The action for state `s` (env units) and `target` \[px\], assuming it
    /// is applied for the next physics step (the motor-filter copy advances).
    pub fn act(&mut self, s: &FrameState, target: [f64; 2]) -> Action {
        let forces = self.desired_forces(s, target);
        let action = self.command(forces);
        self.applied(action);
        action
    }

    /// Motor forces after gain [env force] wanted for the next step.
    fn desired_forces(&self, s: &FrameState, target: [f64; 2]) -> [f64; 2] {
        let g = &self.gains;
        let m = &self.model;

        let ex = target[0] - s.x;
        let ey = target[1] - s.y;
        let mut vdx = sqrt_shaper(ex, g.pos_kp, g.pos_acc);
        let mut vdy = sqrt_shaper(ey, g.pos_kp, g.pos_acc);
        let vn = vdx.hypot(vdy);
        if vn > g.vel_max {
            vdx *= g.vel_max / vn;
            vdy *= g.vel_max / vn;
        }
        let mut ax = g.vel_kp * (vdx - s.vx);
        let mut ay = g.vel_kp * (vdy - s.vy);
        let an = ax.hypot(ay);
        if an > g.acc_max {
            ax *= g.acc_max / an;
            ay *= g.acc_max / an;
        }

        // Thrust vector that produces (ax, ay) against gravity and wind;
        // the vertical part comes first (it keeps the drone off the floor),
        // the horizontal part gets what the tilt limit and motors leave.
        let max = m.max_force();
        let t_max = g.thrust_frac * (max[0] + max[1]);
        let fy = (m.mass * (ay + m.g) - m.wind[1]).clamp(0.2 * m.mass * m.g, t_max);
        let fx_lim = (fy * g.tilt_max.tan()).min((t_max * t_max - fy * fy).max(0.0).sqrt());
        let fx = (m.mass * ax - m.wind[0]).clamp(-fx_lim, fx_lim);
        let theta_sp = (-fx).atan2(fy);
        let (sin, cos) = s.theta.sin_cos();
        let collective = (fx * -sin + fy * cos).clamp(0.0, max[0] + max[1]);

        let w_sp = sqrt_shaper(theta_sp - s.theta, g.att_kp, g.att_acc);
        let ang_acc = g.rate_kp * (w_sp - s.w);
        let torque = m.inertia * ang_acc;
        mix(collective, torque / ARM, max)
    }

    /// Motor actions that make the filtered motors reach `forces` (after
    /// gain) in one step as far as the command range allows.
    fn command(&self, forces: [f64; 2]) -> Action {
        let m = &self.model;
        let mut action = [0.0f32; 2];
        for i in 0..2 {
            let want = if m.gain[i] > 0.0 {
                forces[i] / m.gain[i]
            } else {
                0.0
            };
            let cmd = if m.alpha == 1.0 {
                want
            } else {
                self.motor[i] + (want - self.motor[i]) / m.alpha
            };
            let u = (cmd / MOTOR_MAX).clamp(0.0, 1.0);
            action[i] = ((u - 0.5) * 2.0) as f32;
        }
        action
    }
}

/// Scales the acceleration-type gains by the model's vertical acceleration
/// margin relative to the nominal drone's (1000 px/s²): a heavy drone or a
/// weak motor has less to brake and manoeuvre with.
fn schedule(g: &CascadeGains, m: &Model) -> CascadeGains {
    let max = m.max_force();
    let margin = ((max[0] + max[1]) / m.mass - m.g + m.wind[1] / m.mass).max(0.0);
    let k = (margin / 1000.0).clamp(0.1, 1.5);
    CascadeGains {
        pos_acc: g.pos_acc * k,
        acc_max: g.acc_max * k,
        ..*g
    }
}

/// Splits a collective thrust and a force difference (front − rear) into
/// the two motor forces within [0, max], giving up collective before
/// difference: attitude keeps the drone alive.
fn mix(collective: f64, diff: f64, max: [f64; 2]) -> [f64; 2] {
    // Feasible difference range is [-max[0], max[1]].
    let diff = diff.clamp(-max[0], max[1]);
    // Rear = (c − d)/2, front = (c + d)/2; both in [0, max] bounds c.
    let lo = diff.abs();
    let hi = (2.0 * max[0] + diff).min(2.0 * max[1] - diff);
    let c = collective.clamp(lo, hi.max(lo));
    [
        ((c - diff) / 2.0).clamp(0.0, max[0]),
        ((c + diff) / 2.0).clamp(0.0, max[1]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shaper_is_continuous_and_odd() {
        let (kp, acc) = (2.0, 300.0);
        let edge = acc / (kp * kp);
        let below = sqrt_shaper(edge - 1e-9, kp, acc);
        let above = sqrt_shaper(edge + 1e-9, kp, acc);
        assert!((below - above).abs() < 1e-6);
        for e in [0.0, 1.0, 50.0, 500.0] {
            assert_eq!(sqrt_shaper(-e, kp, acc), -sqrt_shaper(e, kp, acc));
        }
        // Far out it is the constant-deceleration braking speed.
        let e = 10_000.0;
        assert!((sqrt_shaper(e, kp, acc) - (2.0 * acc * (e - edge / 2.0)).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn mixer_keeps_the_torque_and_the_bounds() {
        let max = [750.0, 1000.0];
        for (c, d) in [
            (1500.0, 0.0),
            (2000.0, 600.0),
            (100.0, -700.0),
            (0.0, 0.0),
            (1750.0, 900.0),
        ] {
            let f = mix(c, d, max);
            assert!(
                f[0] >= 0.0 && f[0] <= max[0] && f[1] >= 0.0 && f[1] <= max[1],
                "{f:?}"
            );
            let d_feasible = d.clamp(-max[0], max[1]);
            assert!((f[1] - f[0] - d_feasible).abs() < 1e-9, "{c} {d} {f:?}");
        }
        assert_eq!(mix(1000.0, 0.0, [1000.0, 1000.0]), [500.0, 500.0]);
    }

    #[test]
    fn holds_a_level_hover_at_the_target() {
        let mut p = TaskParams::default();
        p.dynamics.mass_scale = 1.3;
        p.dynamics.wind = [150.0, 0.0];
        let mut c = Cascade::new(&p);
        let m = *c.model();
        let mut st = super::super::ModelState {
            s: FrameState {
                x: 380.0,
                y: 420.0,
                ..Default::default()
            },
            motor: [0.0, 0.0],
        };
        for _ in 0..600 {
            let a = c.act(&st.s, [400.0, 400.0]);
            m.step(&mut st, a);
        }
        assert!(
            (st.s.x - 400.0).abs() < 0.1 && (st.s.y - 400.0).abs() < 0.1,
            "{st:?}"
        );
        // Leaning into the wind: thrust's x part cancels 150 units.
        let expect = (150.0f64 / (1.3 * 1000.0)).atan();
        assert!(
            (st.s.theta - expect).abs() < 1e-3,
            "{} vs {expect}",
            st.s.theta
        );
    }

    #[test]
    fn non_finite_input_gives_finite_hover() {
        let p = TaskParams::default();
        let mut a = crate::control::Auto::new(&p);
        let s = FrameState {
            x: f64::NAN,
            ..Default::default()
        };
        let out = crate::control::Controller::act(&mut a, &s, [400.0, 400.0]);
        assert_eq!(out, [0.0, 0.0]);
    }
}
