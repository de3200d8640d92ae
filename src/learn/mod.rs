//! Learners: rollout buffers, PPO, GAIL, Reptile and demonstrations.
//!
//! * [`adapt`]: on-site few-shot adaptation (Algorithm 2's inner loop,
//!   sans-IO: the caller flies a sampler and hands back segments).
//! * [`bc`]: the one behaviour-cloning loss (squared, ½-squared or Huber;
//!   weights, the saturation rule) of distillation, GAIL and adaptation.
//! * [`demos`]: the demonstration file format, its reader (also for the
//!   reference `expert_demos.jsonl`) and a streaming, atomic writer.
//! * [`distill`]: behaviour cloning + DAgger of the AUTO controller into an MLP.
//! * [`eval`]: deterministic evaluation over episode seeds.
//! * [`ppo`]: PPO after SB3/CleanRL, over [`crate::sim::vec_env::VecEnv`].
//! * [`ppo_update`]: the one PPO minibatch update (surrogate, value,
//!   entropy, optional BC term and parameter mask, plain or censored
//!   Gaussian likelihood) of PPO and adaptation.
//! * [`gail`]: GAIL's discriminator, reward and learner over PPO.
//! * [`overlay`]: configuration overlays (a recipe's keys over defaults).
//! * [`meta`]: tasks of a scenario's distribution (dynamics + target
//!   sub-zone), flying a policy to record demonstrations, the expert pool.
//! * [`reptile`]: Reptile (Algorithm 1) and Reptile + GAIL (Algorithm 2).
//! * [`run`]: the one training driver of every learner (curves, checkpoint
//!   selection, parallel and final evaluation), behind `metafly train …`
//!   and the experiments.
//! * [`seeds`]: every block of episode seeds (training, validation,
//!   evaluation, …) and the rule that they never overlap.

pub mod adapt;
pub mod bc;
pub mod demos;
pub mod distill;
pub mod eval;
pub mod gail;
pub mod meta;
pub mod overlay;
pub mod ppo;
pub mod ppo_update;
pub mod reptile;
pub mod run;
pub mod seeds;
