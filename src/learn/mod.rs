//! Learners: rollout buffers, PPO, GAIL, Reptile and demonstrations.
//!
//! * [`demos`]: the demonstration file format, its reader (also for the
//!   reference `expert_demos.jsonl`) and a streaming, atomic writer.
//! * [`eval`]: deterministic evaluation over episode seeds.

pub mod demos;
pub mod eval;
