//! CartPole with the dynamics of Gymnasium's classic-control `CartPole-v1`:
//! the same constants, the explicit Euler integrator, the termination
//! thresholds (|x| > 2.4, |θ| > 12°), truncation after 500 steps and a
//! reward of 1 per step, the terminating step included.
//!
//! Precision follows Gymnasium exactly: the state is kept in `f64` (Python
//! floats and `np.float64`), every step computes in `f64` in Gymnasium's
//! order of operations, and the observation handed out is that state
//! rounded to `f32` (`np.array(state, dtype=np.float32)`), while the next
//! step continues from the `f64` state. `sin` and `cos` are the platform's
//! (glibc's on Linux, as NumPy's `np.sin`/`np.cos` on float64 scalars);
//! `tests/cartpole.rs` replays recorded Gymnasium episodes bit for bit.
//!
//! Resets draw the four state variables from U(−0.05, 0.05) with our own
//! seeded generator (`rand_chacha`), so reset states differ from
//! Gymnasium's for the same seed (its generator is NumPy's PCG64); the
//! dynamics from a given state are the same.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Observation length: cart position, cart velocity, pole angle, pole
/// angular velocity.
pub const OBS_DIM: usize = 4;
/// Number of discrete actions: 0 pushes the cart left, 1 right.
pub const ACTIONS: usize = 2;
/// Steps after which an episode is truncated (`max_episode_steps`).
pub const MAX_STEPS: u32 = 500;
/// The largest return an episode can have.
pub const MAX_RETURN: f64 = MAX_STEPS as f64;

/// Gravity (m/s²).
pub const GRAVITY: f64 = 9.8;
/// Cart mass (kg).
pub const MASS_CART: f64 = 1.0;
/// Pole mass (kg).
pub const MASS_POLE: f64 = 0.1;
/// Half the pole's length (m).
pub const HALF_LENGTH: f64 = 0.5;
/// Magnitude of the push (N).
pub const FORCE_MAG: f64 = 10.0;
/// Seconds per step.
pub const TAU: f64 = 0.02;
/// Cart positions beyond ±this end the episode (m).
pub const X_THRESHOLD: f64 = 2.4;
/// Half-width of the reset distribution of every state variable.
pub const RESET_BOUND: f64 = 0.05;

/// Pole angles beyond ±this end the episode: 12°, computed as Gymnasium
/// does (`12 * 2 * math.pi / 360`), so the threshold is the same double.
pub fn theta_threshold() -> f64 {
    12.0 * 2.0 * std::f64::consts::PI / 360.0
}

/// An observation: the state rounded to `f32`.
pub type Obs = [f32; OBS_DIM];

/// What one step returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The observation after the step.
    pub obs: Obs,
    /// 1 for every step (Gymnasium's default reward).
    pub reward: f64,
    /// The pole fell or the cart left the track.
    pub terminated: bool,
    /// The episode reached [`MAX_STEPS`] steps.
    pub truncated: bool,
}

/// One CartPole episode in progress.
#[derive(Clone, Debug, PartialEq)]
pub struct CartPole {
    state: [f64; 4],
    steps: u32,
}

impl CartPole {
    /// An episode starting from `state` (x, ẋ, θ, θ̇), as after a reset.
    pub fn from_state(state: [f64; 4]) -> CartPole {
        CartPole { state, steps: 0 }
    }

    /// An episode reset with episode seed `seed`: each state variable
    /// `−0.05 + 0.1·u`, `u` uniform in [0, 1) from a ChaCha8 generator
    /// seeded with `seed` (the form of NumPy's `uniform(low, high)`).
    pub fn reset(seed: u64) -> CartPole {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = [0.0; 4];
        for v in &mut s {
            *v = -RESET_BOUND + (2.0 * RESET_BOUND) * rng.random::<f64>();
        }
        CartPole::from_state(s)
    }

    /// The full-precision state.
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    /// Steps taken since the reset.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// The current observation (the state rounded to `f32`).
    pub fn obs(&self) -> Obs {
        self.state.map(|v| v as f32)
    }

    /// Applies `action` (0: left, anything else: right; Gymnasium refuses
    /// anything but 0 and 1, callers here only pass those) for one step.
    /// Stepping past the end is the caller's mistake and is not detected,
    /// as in Gymnasium (which only warns).
    pub fn step(&mut self, action: usize) -> Step {
        let [x, x_dot, theta, theta_dot] = self.state;
        let total_mass = MASS_POLE + MASS_CART;
        let polemass_length = MASS_POLE * HALF_LENGTH;
        let force = if action == 1 { FORCE_MAG } else { -FORCE_MAG };
        let costheta = theta.cos();
        let sintheta = theta.sin();
        // Gymnasium's expressions term by term (the order of the roundings
        // is what makes the replay bit-exact).
        let temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / total_mass));
        let xacc = temp - polemass_length * thetaacc * costheta / total_mass;
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * xacc,
            theta + TAU * theta_dot,
            theta_dot + TAU * thetaacc,
        ];
        self.steps += 1;
        let [x, _, theta, _] = self.state;
        let th = theta_threshold();
        // Gymnasium's four comparisons as written (a range test would
        // differ on NaN, which Gymnasium does not terminate on).
        #[allow(clippy::manual_range_contains)]
        let terminated = x < -X_THRESHOLD || x > X_THRESHOLD || theta < -th || theta > th;
        Step {
            obs: self.obs(),
            reward: 1.0,
            terminated,
            truncated: self.steps >= MAX_STEPS,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resets_are_seeded_and_inside_the_bounds() {
        let a = CartPole::reset(7);
        assert_eq!(a, CartPole::reset(7));
        assert_ne!(a.state(), CartPole::reset(8).state());
        for seed in 0..200 {
            for v in CartPole::reset(seed).state() {
                assert!((-RESET_BOUND..RESET_BOUND).contains(&v), "{v}");
            }
        }
    }

    #[test]
    fn the_threshold_is_twelve_degrees() {
        assert!((theta_threshold() - 12f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn pushing_one_way_drops_the_pole_the_other_way() {
        let mut e = CartPole::from_state([0.0; 4]);
        let mut n = 0;
        loop {
            let s = e.step(1);
            n += 1;
            assert_eq!(s.reward, 1.0);
            if s.terminated {
                break;
            }
        }
        // The cart accelerates right, the pole falls left (negative θ).
        assert!(e.state()[2] < -theta_threshold(), "{:?}", e.state());
        assert!(e.state()[0] > 0.0 && n < 30, "{n} {:?}", e.state());
    }

    #[test]
    fn a_balanced_pole_is_truncated_at_500_steps() {
        let mut e = CartPole::from_state([0.0; 4]);
        let mut last = None;
        for i in 0..MAX_STEPS {
            let [x, v, th, om] = e.state();
            let a = usize::from(0.1 * x + 0.5 * v + 10.0 * th + 1.5 * om > 0.0);
            let s = e.step(a);
            assert!(!s.terminated, "fell at step {i}");
            assert_eq!(s.truncated, i + 1 == MAX_STEPS);
            last = Some(s);
        }
        assert!(last.unwrap().truncated);
    }

    #[test]
    fn the_observation_is_the_state_rounded_to_f32() {
        let mut e = CartPole::reset(3);
        let s = e.step(0);
        assert_eq!(s.obs, e.state().map(|v| v as f32));
    }
}
