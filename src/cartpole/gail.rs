//! GAIL (Ho & Ermon 2016; the paper's §3.2) on CartPole: a discriminator
//! on (state, one-hot action) rows against the demonstrated pairs, whose
//! score is the reward of a categorical PPO generator ([`super::ppo`]).
//!
//! Conventions are those of the drone's GAIL ([`crate::learn::gail`]):
//! `D = σ(z)` is the probability that a pair is the *policy's*, the loss is
//! the paper's eq. (2), `E_π[softplus(−z)] + E_E[softplus(z)]`, and the
//! generator's reward is `−log D = softplus(−z) ≥ 0`. A failure cuts the
//! return (no more imitation reward), the time limit is bootstrapped. With
//! 30 demonstrated pairs the discriminator overfits at once if left alone,
//! so each epoch's discriminator steps stop as soon as one batch is
//! classified with `max_accuracy`, and its weights carry L2.
//! The env's reward is never used; it is only reported.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::core::{rng, EpochLearner, Net};
use super::env::{ACTIONS, OBS_DIM};
use super::ppo::{Ppo, PpoConfig};
use crate::nn::{Activation, AdamConfig, InitGains};

/// Demonstrated (state, action) pairs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Pairs {
    /// Observations, row by row.
    pub obs: Vec<[f32; OBS_DIM]>,
    /// The demonstrator's actions.
    pub actions: Vec<usize>,
}

impl Pairs {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// No pairs.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// GAIL's discriminator settings (the generator is a [`PpoConfig`]).
#[derive(Clone, Debug, PartialEq)]
pub struct GailConfig {
    /// Hidden widths of the discriminator.
    pub hidden: Vec<usize>,
    /// Its Adam learning rate.
    pub lr: f64,
    /// Its L2 coefficient.
    pub weight_decay: f64,
    /// At most this many discriminator steps per epoch.
    pub steps: usize,
    /// Policy rows per step (all the expert rows are in every step).
    pub policy_batch: usize,
    /// Stop an epoch's steps once a batch is classified this well.
    pub max_accuracy: f64,
}

impl Default for GailConfig {
    fn default() -> Self {
        GailConfig {
            hidden: vec![64, 64],
            lr: 3e-4,
            weight_decay: 1e-3,
            steps: 16,
            policy_batch: 64,
            max_accuracy: 0.8,
        }
    }
}

/// The discriminator's input row for (obs, action).
fn row(obs: &[f32; OBS_DIM], action: usize) -> [f32; OBS_DIM + ACTIONS] {
    let mut r = [0.0; OBS_DIM + ACTIONS];
    r[..OBS_DIM].copy_from_slice(obs);
    r[OBS_DIM + action] = 1.0;
    r
}

fn softplus(x: f64) -> f64 {
    if x > 0.0 {
        x + (-x).exp().ln_1p()
    } else {
        x.exp().ln_1p()
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// A GAIL learner.
pub struct Gail {
    cfg: GailConfig,
    ppo: Ppo,
    disc: Net,
    expert_rows: Vec<f32>,
    rng: ChaCha8Rng,
}

impl Gail {
    /// A fresh learner for run `seed` imitating `expert`, its generator
    /// training on episodes from `first_episode_seed` over `total_epochs`.
    pub fn new(
        cfg: GailConfig,
        ppo: PpoConfig,
        expert: &Pairs,
        seed: u64,
        first_episode_seed: u64,
        total_epochs: usize,
    ) -> Gail {
        let mut init = rng(seed, 5);
        let disc = Net::new(
            OBS_DIM + ACTIONS,
            &cfg.hidden,
            1,
            Activation::Tanh,
            InitGains::VALUE,
            AdamConfig {
                lr: cfg.lr,
                weight_decay: cfg.weight_decay,
                ..AdamConfig::default()
            },
            &mut init,
        );
        let expert_rows = expert
            .obs
            .iter()
            .zip(&expert.actions)
            .flat_map(|(o, &a)| row(o, a))
            .collect();
        Gail {
            ppo: Ppo::new(ppo, seed, first_episode_seed, total_epochs),
            disc,
            expert_rows,
            rng: rng(seed, 6),
            cfg,
        }
    }

    /// Discriminator steps on the expert rows and random rows of `policy`;
    /// returns the steps taken.
    fn train_disc(&mut self, policy: &[[f32; OBS_DIM + ACTIONS]]) -> usize {
        let ne = self.expert_rows.len() / (OBS_DIM + ACTIONS);
        let np = self.cfg.policy_batch;
        for step in 0..self.cfg.steps {
            let mut x = self.expert_rows.clone();
            for _ in 0..np {
                x.extend_from_slice(&policy[self.rng.random_range(0..policy.len())]);
            }
            let mut accuracy = 0.0;
            self.disc.train_step(&x, f64::INFINITY, |z| {
                let mut right = 0usize;
                let d = z
                    .iter()
                    .enumerate()
                    .map(|(i, &z)| {
                        let z = z as f64;
                        let (g, ok) = if i < ne {
                            // expert: softplus(z), classified right if z < 0
                            (sigmoid(z) / ne as f64, z < 0.0)
                        } else {
                            // policy: softplus(−z), right if z > 0
                            ((sigmoid(z) - 1.0) / np as f64, z > 0.0)
                        };
                        right += usize::from(ok);
                        g as f32
                    })
                    .collect();
                accuracy = right as f64 / z.len() as f64;
                d
            });
            if accuracy >= self.cfg.max_accuracy {
                return step + 1;
            }
        }
        self.cfg.steps
    }
}

impl EpochLearner for Gail {
    fn epoch(&mut self, _epoch: usize) -> Vec<f64> {
        let r = self.ppo.collect();
        let rows: Vec<[f32; OBS_DIM + ACTIONS]> = r
            .transitions
            .iter()
            .map(|t| row(&t.obs, t.action))
            .collect();
        self.train_disc(&rows);
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let rewards: Vec<f64> = self
            .disc
            .forward(&flat)
            .iter()
            .map(|&z| softplus(-(z as f64)))
            .collect();
        self.ppo.update(&r, &rewards);
        r.ended
    }

    fn scores(&mut self, obs: &[f32]) -> Vec<f32> {
        self.ppo.logits(obs)
    }

    fn env_steps(&self) -> u64 {
        self.ppo.env_steps()
    }
}
