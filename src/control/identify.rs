//! System identification: the rigid-body dynamics of [`super::Model`]
//! (per-motor thrust per unit mass, inertia, motor lag, wind) estimated
//! from flown observations and actions, by least squares.
//!
//! Per physics step the model is linear in its unknowns once the motor lag
//! is fixed: with `c_i` the filtered motor forces (before gain) that the
//! applied actions produce through a first-order filter of coefficient α,
//!
//! ```text
//! Δvx/DT     = −sin θ (p₀ c₀ + p₁ c₁) + qx          p_i = gain_i / m, q = wind / m
//! Δvy/DT + g =  cos θ (p₀ c₀ + p₁ c₁) + qy
//! Δω/DT      =  r₁ c₁ − r₀ c₀                         r_i = ARM · gain_i / I
//! ```
//!
//! so [`identify`] solves two small normal-equation systems for every α on
//! a grid of motor time constants and keeps the α with the smallest
//! relative residual. Only these ratios are observable (a drone twice as
//! heavy with motors twice as strong flies the same), so the result is
//! expressed at the nominal mass: `mass_scale = 1`, `motor_gain = p`,
//! `wind = q`, and the inertia that gives `r`.
//!
//! States are read back from observations ([`super::obs_pilot::state_from_obs`]);
//! steps where an observation is clipped (a velocity, rate or angle at the
//! end of its range, or a position at a wall) say nothing exact and are
//! skipped, as are non-finite ones.

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};

use super::obs_pilot::state_from_obs;
use crate::sim::dynamics::{ARM, DT, GRAVITY, MASSES, MOMENTS};
use crate::sim::env::thrust_force;
use crate::sim::params::DynamicsParams;
use crate::sim::{Action, Obs};

/// One contiguous flight since the motors switched on (their filtered
/// thrust at zero): `before` drove the motors from rest before `obs[0]` was
/// seen (the env's first `step` applies its action right after the fall,
/// unobserved), then `obs[t]` seen, `actions[t]` applied, `obs[t + 1]` seen
/// after it. `obs` has one more entry than `actions`. With `settled`, the
/// motors instead start at the steady state of `actions[0]`; the first
/// `skip` steps drive the motor filter but are not fitted.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Flight {
    /// Actions applied from rest before the first observation.
    pub before: Vec<Action>,
    /// Observations.
    pub obs: Vec<Obs>,
    /// Applied actions, one per step.
    pub actions: Vec<Action>,
    /// The motors start at `actions[0]`'s steady state, not at rest.
    pub settled: bool,
    /// Leading steps left out of the fit.
    pub skip: usize,
}

/// Steps a [`Flight::unknown_start`] flies before its steps are fitted:
/// half a second, after which a first-order motor even at the slowest time
/// constant tried (200 ms) keeps under 9 % of a wrong starting state, and
/// one at 80 ms under 0.2 %.
pub const SETTLE_STEPS: usize = 30;

impl Flight {
    /// A piece of flight whose motors' state at its start is unknown (it
    /// continues an earlier one, or starts right after a throw the
    /// observations do not show): the filter starts at the first action's
    /// steady state and the first [`SETTLE_STEPS`] steps are not fitted.
    pub fn unknown_start(obs: Vec<Obs>, actions: Vec<Action>) -> Flight {
        Flight {
            before: Vec::new(),
            obs,
            actions,
            settled: true,
            skip: SETTLE_STEPS,
        }
    }
}

/// An estimate of a task's dynamics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Identified {
    /// The estimate at the nominal mass (see the module docs).
    pub dynamics: DynamicsParams,
    /// Steps used.
    pub samples: usize,
    /// Unexplained fraction of the variance of the translational and
    /// rotational accelerations (mean of the two, 0 = exact).
    pub residual: f64,
}

/// Why identification failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    /// A flight's observations and actions do not pair up.
    #[error("flight {flight}: {obs} observations for {actions} actions (need one more observation than actions)")]
    Shape {
        /// Index of the flight.
        flight: usize,
        /// Observations.
        obs: usize,
        /// Actions.
        actions: usize,
    },
    /// The best fit is no rigid body of this model.
    #[error("the flight does not fit the planar rigid-body model: {what}")]
    Unphysical {
        /// What does not fit.
        what: String,
    },
    /// Too few usable steps, or steps that do not excite both motors.
    #[error("{samples} usable steps do not determine the dynamics (need at least {MIN_SAMPLES} with both motors exercised)")]
    Underdetermined {
        /// Usable steps.
        samples: usize,
    },
}

/// Smallest inertia scale [`identify`] reports: below it the flight is not
/// this model's rigid body.
pub const INERTIA_SCALE_MIN: f64 = 0.05;

/// Fewest usable steps [`identify`] accepts.
pub const MIN_SAMPLES: usize = 60;

/// The motor time constants tried \[s\]: 0 and 2.5 ms steps up to 200 ms.
fn lag_grid() -> impl Iterator<Item = f64> {
    (0..=80).map(|k| k as f64 * 0.0025)
}

fn alpha_of(lag_s: f64) -> f64 {
    if lag_s > 0.0 {
        1.0 - (-DT / lag_s).exp()
    } else {
        1.0
    }
}

/// An observation whose state it encodes exactly.
fn unclipped(o: &Obs) -> bool {
    o.iter().all(|v| v.is_finite() && v.abs() < 0.999)
}

/// The sums of one least-squares fit at a fixed α.
#[derive(Default)]
struct Normal {
    att: Matrix4<f64>,
    atb: Vector4<f64>,
    btb: f64,
    sum_b: [f64; 2],
    rtt: Matrix2<f64>,
    rtb: Vector2<f64>,
    rbb: f64,
    sum_rb: f64,
    n: usize,
}

impl Normal {
    fn accumulate(flights: &[Flight], box_size: [f64; 2], alpha: f64) -> Normal {
        let mut n = Normal::default();
        for f in flights {
            let mut c = match f.actions.first() {
                Some(a) if f.settled => a.map(thrust_force),
                _ => [0.0f64; 2],
            };
            let filter = |c: &mut [f64; 2], a: &Action| {
                for (ci, &ai) in c.iter_mut().zip(a.iter()) {
                    *ci += (thrust_force(ai) - *ci) * alpha;
                }
            };
            f.before.iter().for_each(|a| filter(&mut c, a));
            for (t, a) in f.actions.iter().enumerate() {
                filter(&mut c, a);
                let (o0, o1) = (&f.obs[t], &f.obs[t + 1]);
                if t < f.skip || !unclipped(o0) || !unclipped(o1) {
                    continue;
                }
                let (s0, _) = state_from_obs(o0, box_size);
                let (s1, _) = state_from_obs(o1, box_size);
                let (sin, cos) = s0.theta.sin_cos();
                let ax = (s1.vx - s0.vx) / DT;
                let ay = (s1.vy - s0.vy) / DT - GRAVITY;
                let aw = (s1.w - s0.w) / DT;
                // Unknowns (p0, p1, qx, qy).
                let rows = [
                    (Vector4::new(-sin * c[0], -sin * c[1], 1.0, 0.0), ax),
                    (Vector4::new(cos * c[0], cos * c[1], 0.0, 1.0), ay),
                ];
                for (k, (row, b)) in rows.iter().enumerate() {
                    n.att += row * row.transpose();
                    n.atb += row * *b;
                    n.btb += b * b;
                    n.sum_b[k] += b;
                }
                // Unknowns (r0, r1).
                let row = Vector2::new(-c[0], c[1]);
                n.rtt += row * row.transpose();
                n.rtb += row * aw;
                n.rbb += aw * aw;
                n.sum_rb += aw;
                n.n += 1;
            }
        }
        n
    }

    /// The solution and its relative residual, if the system is determined.
    fn solve(&self) -> Option<(Vector4<f64>, Vector2<f64>, f64)> {
        let x = self.att.cholesky()?.solve(&self.atb);
        let r = self.rtt.cholesky()?.solve(&self.rtb);
        let n = self.n as f64;
        // Residual sum of squares of a least-squares fit: bᵀb − xᵀAᵀb.
        let rss_t = (self.btb - x.dot(&self.atb)).max(0.0);
        let rss_r = (self.rbb - r.dot(&self.rtb)).max(0.0);
        let var_t = self.btb - (self.sum_b[0] * self.sum_b[0] + self.sum_b[1] * self.sum_b[1]) / n;
        let var_r = self.rbb - self.sum_rb * self.sum_rb / n;
        let rel = 0.5 * (rss_t / var_t.max(1e-12) + rss_r / var_r.max(1e-12));
        Some((x, r, rel))
    }
}

/// The best fit so far: motor time constant, translational and rotational
/// solutions, relative residual, samples.
struct Fit {
    lag: f64,
    x: Vector4<f64>,
    r: Vector2<f64>,
    rel: f64,
    samples: usize,
}

/// Estimates the dynamics that flew `flights` in a flight box of
/// `box_size` \[px\]. Deterministic.
pub fn identify(flights: &[Flight], box_size: [f64; 2]) -> Result<Identified, IdentifyError> {
    for (i, f) in flights.iter().enumerate() {
        if f.obs.len() != f.actions.len() + 1 {
            return Err(IdentifyError::Shape {
                flight: i,
                obs: f.obs.len(),
                actions: f.actions.len(),
            });
        }
    }
    let mut best: Option<Fit> = None;
    for lag in lag_grid() {
        let n = Normal::accumulate(flights, box_size, alpha_of(lag));
        if n.n < MIN_SAMPLES {
            return Err(IdentifyError::Underdetermined { samples: n.n });
        }
        if let Some((x, r, rel)) = n.solve() {
            if best.as_ref().is_none_or(|b| rel < b.rel) {
                best = Some(Fit {
                    lag,
                    x,
                    r,
                    rel,
                    samples: n.n,
                });
            }
        }
    }
    let Some(Fit {
        lag,
        x,
        r,
        rel,
        samples,
    }) = best
    else {
        return Err(IdentifyError::Underdetermined { samples: 0 });
    };
    let gain = [x[0], x[1]];
    if !(gain[0] > 0.0 && gain[1] > 0.0 && r[0] > 0.0 && r[1] > 0.0) {
        return Err(IdentifyError::Underdetermined { samples });
    }
    // Both motors give an inertia estimate; weigh them by their gains.
    let inertia = ARM * (gain[0] + gain[1]) / (r[0] + r[1]);
    let point = (MASSES[1] + MASSES[2]) * ARM * ARM;
    let inertia_scale = (inertia - point) / MOMENTS.iter().sum::<f64>();
    if inertia_scale.is_nan() || inertia_scale < INERTIA_SCALE_MIN {
        // Turning faster than the rotors' point masses alone allow: the
        // vehicle is not this model's rigid body.
        return Err(IdentifyError::Unphysical {
            what: format!(
                "its rotation answers the motors as an inertia of {:.3} × the reference would (at least {INERTIA_SCALE_MIN} is modelled)",
                inertia_scale
            ),
        });
    }
    Ok(Identified {
        dynamics: DynamicsParams {
            mass_scale: 1.0,
            inertia_scale,
            motor_gain: gain,
            motor_lag_s: lag,
            wind: [x[2], x[3]],
        },
        samples,
        residual: rel,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Model, ObsPilot};
    use crate::policy::Policy;
    use crate::sim::env::{Env, Phase};
    use crate::sim::params::TaskParams;

    /// `episodes` AUTO flights of `p` from motors-on.
    fn fly(p: &TaskParams, episodes: u64) -> Vec<Flight> {
        (0..episodes)
            .map(|k| {
                let mut env = Env::new(*p);
                env.reset_seeded(4000 + k);
                while env.phase() != Phase::Active {
                    env.substep([0.0, 0.0]);
                }
                let mut o = env.true_obs();
                let mut pilot = ObsPilot::new(p);
                let mut f = Flight {
                    obs: vec![o],
                    ..Flight::default()
                };
                for _ in 0..300 {
                    let a = pilot.act(&o);
                    let r = env.step(a);
                    f.actions.push(a);
                    f.obs.push(r.obs);
                    o = r.obs;
                    if r.done {
                        break;
                    }
                }
                f
            })
            .collect()
    }

    #[test]
    fn the_dynamics_of_changed_vehicles_are_recovered_from_their_flights() {
        let mut cases = Vec::new();
        for (mass, gain, lag, wind) in [
            (1.0, [1.0, 1.0], 0.0, [0.0, 0.0]),
            (1.3, [1.0, 1.0], 0.0, [0.0, 0.0]),
            (1.0, [0.75, 1.0], 0.0, [0.0, 0.0]),
            (1.0, [1.0, 1.0], 0.08, [0.0, 0.0]),
            (1.1, [0.9, 1.05], 0.04, [150.0, -25.0]),
        ] {
            let mut p = TaskParams::default();
            p.dynamics.mass_scale = mass;
            p.dynamics.inertia_scale = mass;
            p.dynamics.motor_gain = gain;
            p.dynamics.motor_lag_s = lag;
            p.dynamics.wind = wind;
            cases.push(p);
        }
        for p in cases {
            let id = identify(&fly(&p, 4), p.mdp.box_size).unwrap();
            let truth = Model::new(&p);
            let mut est_params = p;
            est_params.dynamics = id.dynamics;
            let est = Model::new(&est_params);
            for i in 0..2 {
                let (g, e) = (truth.gain[i] / truth.mass, est.gain[i] / est.mass);
                assert!(
                    (e / g - 1.0).abs() < 0.03,
                    "gain/mass {i}: {e} vs {g} ({id:?})"
                );
            }
            for i in 0..2 {
                let (w, e) = (truth.wind[i] / truth.mass, est.wind[i] / est.mass);
                assert!((e - w).abs() < 8.0, "wind/mass {i}: {e} vs {w} ({id:?})");
            }
            let (ti, ei) = (truth.gain[0] / truth.inertia, est.gain[0] / est.inertia);
            assert!(
                (ei / ti - 1.0).abs() < 0.1,
                "gain/inertia {ei} vs {ti} ({id:?})"
            );
            assert!(
                (id.dynamics.motor_lag_s - p.dynamics.motor_lag_s).abs() <= 0.011,
                "lag {id:?} vs {p:?}"
            );
            assert!(id.residual < 0.05, "{id:?}");
        }
    }

    /// Pieces cut from the middle of flights, their motors spinning at an
    /// unknown speed when they start, identify a laggy vehicle as whole
    /// flights do; taken as if from rest, they do not.
    #[test]
    fn pieces_of_unknown_start_identify_the_motor_lag() {
        let mut p = TaskParams::default();
        p.dynamics.motor_lag_s = 0.08;
        p.dynamics.mass_scale = 1.3;
        let pieces: Vec<Flight> = fly(&p, 6)
            .into_iter()
            .filter(|f| f.actions.len() > 150)
            .map(|f| Flight::unknown_start(f.obs[60..].to_vec(), f.actions[60..].to_vec()))
            .collect();
        assert!(pieces.len() >= 3);
        let id = identify(&pieces, p.mdp.box_size).unwrap();
        assert_eq!(id.dynamics.motor_lag_s, 0.08, "{id:?}");
        let g = id.dynamics.motor_gain[0] / id.dynamics.mass_scale;
        assert!((g * 1.3 - 1.0).abs() < 0.01, "{id:?}");
        let from_rest: Vec<Flight> = pieces
            .iter()
            .map(|f| Flight {
                settled: false,
                skip: 0,
                ..f.clone()
            })
            .collect();
        let naive = identify(&from_rest, p.mdp.box_size).unwrap();
        assert!(naive.residual > id.residual, "{naive:?} vs {id:?}");
    }

    #[test]
    fn mismatched_and_empty_flights_are_refused() {
        let bad = Flight {
            obs: vec![[0.0; 8]; 3],
            actions: vec![[0.0; 2]; 3],
            ..Flight::default()
        };
        assert!(matches!(
            identify(&[bad], [800.0, 800.0]),
            Err(IdentifyError::Shape { flight: 0, .. })
        ));
        assert!(matches!(
            identify(&[], [800.0, 800.0]),
            Err(IdentifyError::Underdetermined { samples: 0 })
        ));
        // Hovering at one command cannot tell the two motors apart.
        let still = Flight {
            obs: vec![[0.0; 8]; 201],
            actions: vec![[0.0; 2]; 200],
            ..Flight::default()
        };
        assert!(identify(&[still], [800.0, 800.0]).is_err());
    }
}
