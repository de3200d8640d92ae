//! Learners: rollout buffers, PPO, GAIL, Reptile and demonstrations.
//!
//! * [`demos`]: the demonstration file format, its reader (also for the
//!   reference `expert_demos.jsonl`) and a streaming, atomic writer.
//! * [`eval`]: deterministic evaluation over episode seeds.
//! * [`ppo`]: PPO after SB3/CleanRL, over [`crate::sim::vec_env::VecEnv`].

pub mod demos;
pub mod eval;
pub mod ppo;
