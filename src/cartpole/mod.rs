//! CartPole, for the paper's Fig. 4 (§3.2): Gymnasium's `CartPole-v1`
//! dynamics ([`env`](mod@env)) and the learners the figure compares on its two
//! discrete actions.
//!
//! * [`env`](mod@env): the env, bit-exact against recorded Gymnasium episodes.
//! * [`core`]: what the learners share: the categorical policy over an
//!   [`crate::nn::Mlp`], batched greedy evaluation, the epoch loop and its
//!   curve.
//! * [`dqn`]: DQN (replay buffer, target network, ε-greedy).
//! * [`ppo`]: PPO with a categorical policy: the demonstrator (on the
//!   env's reward) and GAIL's generator (on the discriminator's).
//! * [`gail`]: GAIL over [`ppo`], its discriminator on (s, one-hot a).
//! * [`bc`]: behaviour cloning (cross-entropy) on the demonstrated pairs.

pub mod bc;
pub mod core;
pub mod dqn;
pub mod env;
pub mod gail;
pub mod ppo;
