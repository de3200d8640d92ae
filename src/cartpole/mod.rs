//! CartPole, for the paper's Fig. 4 (§3.2): Gymnasium's `CartPole-v1`
//! dynamics ([`env`]).
//!
//! * [`env`](mod@env): the env, bit-exact against recorded Gymnasium episodes.

pub mod env;
