//! Learners: rollout buffers, PPO, GAIL, Reptile and demonstrations.
