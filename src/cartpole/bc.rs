//! Behaviour cloning on CartPole: the categorical actor of
//! [`super::ppo`] (2 × 64 tanh, logits) fitted by cross-entropy to the
//! demonstrated pairs. It never steps the env; one of its epochs is one
//! pass over the pairs in minibatches of [`BcConfig::minibatch`].

use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::core::{rng, softmax, EpochLearner, Net};
use super::env::{ACTIONS, OBS_DIM};
use super::gail::Pairs;
use crate::nn::{Activation, AdamConfig, InitGains};

/// Behaviour cloning's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct BcConfig {
    /// Hidden widths of the policy.
    pub hidden: Vec<usize>,
    /// Adam learning rate.
    pub lr: f64,
    /// Pairs per gradient step.
    pub minibatch: usize,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            hidden: vec![64, 64],
            lr: 1e-3,
            minibatch: 10,
        }
    }
}

/// A behaviour-cloning learner.
pub struct Bc {
    cfg: BcConfig,
    policy: Net,
    pairs: Pairs,
    rng: ChaCha8Rng,
}

impl Bc {
    /// A fresh learner for run `seed` on `pairs`.
    pub fn new(cfg: BcConfig, pairs: Pairs, seed: u64) -> Bc {
        let mut init = rng(seed, 7);
        let policy = Net::new(
            OBS_DIM,
            &cfg.hidden,
            ACTIONS,
            Activation::Tanh,
            InitGains::POLICY,
            AdamConfig {
                lr: cfg.lr,
                ..AdamConfig::default()
            },
            &mut init,
        );
        Bc {
            policy,
            pairs,
            rng: rng(seed, 8),
            cfg,
        }
    }
}

impl EpochLearner for Bc {
    fn epoch(&mut self, _epoch: usize) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..self.pairs.len()).collect();
        idx.shuffle(&mut self.rng);
        for mb in idx.chunks(self.cfg.minibatch.max(1)) {
            let obs: Vec<f32> = mb.iter().flat_map(|&i| self.pairs.obs[i]).collect();
            let acts: Vec<usize> = mb.iter().map(|&i| self.pairs.actions[i]).collect();
            let b = mb.len() as f64;
            self.policy.train_step(&obs, f64::INFINITY, |out| {
                // ∂(−ln p_a)/∂z_j = p_j − 1[j = a], averaged.
                let mut d = vec![0.0f32; out.len()];
                for (k, &a) in acts.iter().enumerate() {
                    let p = softmax(&out[k * ACTIONS..(k + 1) * ACTIONS]);
                    for j in 0..ACTIONS {
                        let onehot = if j == a { 1.0 } else { 0.0 };
                        d[k * ACTIONS + j] = ((p[j] - onehot) / b) as f32;
                    }
                }
                d
            });
        }
        Vec::new()
    }

    fn scores(&mut self, obs: &[f32]) -> Vec<f32> {
        self.policy.forward(obs)
    }

    fn env_steps(&self) -> u64 {
        0
    }
}
