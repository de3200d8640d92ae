//! The planar drone simulator: a bit-exact port of the drone2d environment
//! (Drone-2d-custom-gym-env on pymunk/Chipmunk 7) and its task distribution.
//!
//! * [`rng`]: MT19937 seeded like Python's `random.seed(k)`, and injected draws.
//! * [`dynamics`]: three rigid bodies, six pivot joints, Chipmunk's sequential-impulse step.
//! * [`params`]: grouped task parameters (dynamics, MDP, sensing) and their validation.
//! * [`scenario`]: named task distributions from `sitl/scenarios/*.toml`, per-episode sampling.
//! * [`obs`]: the one observation builder, shared by training and flight.
//! * [`env`](mod@env): episode logic: draws, throw, fall steps, thrust mapping, reward, termination.
//! * [`reference`](mod@reference): reader and verifier for the recorded reference trajectories.
//! * [`vec_env`]: many environments stepped together over threads, with auto-reset.
//!
//! Units inside this module are the env's own: pixels, seconds, radians, y up,
//! and forces where 1000 equals the nominal drone's weight.

pub mod dynamics;
pub mod env;
pub mod obs;
pub mod params;
pub mod reference;
pub mod rng;
pub mod scenario;
pub mod vec_env;

/// Observation length (o0–o7).
pub const OBS_DIM: usize = 8;
/// Action length: (left/rear motor, right/front motor).
pub const ACT_DIM: usize = 2;
/// Version tag of the observation layout; policy and demo files carry it.
pub const OBS_LAYOUT: &str = "drone2d-obs/1";

/// One observation, as the env builds it (f64, each in [-1, 1]).
pub type Obs = [f64; OBS_DIM];
/// One action in [-1, 1]², in the env's action precision (f32).
pub type Action = [f32; ACT_DIM];
