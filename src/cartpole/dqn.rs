//! DQN (Mnih et al. 2015) on CartPole: an ε-greedy behaviour policy over
//! a Q-network, a replay buffer, a target network synced after each burst
//! of updates, and the Huber loss on the one-step TD error. The settings
//! are those of the RL Zoo's tuned CartPole-v1 DQN for Stable-Baselines3
//! (lr 2.3·10⁻³, batch 64, γ 0.99, 1000 steps before learning, 128
//! gradient steps every 256 env steps, ε from 1 to 0.04 over the first 16 %
//! of 50k steps), except the network: 2 × 64 ReLU like every other network
//! of Fig. 4, instead of the Zoo's 2 × 256.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::core::{argmax, rng, Envs, EpochLearner, Net, Transition, EPOCH_STEPS};
use super::env::{ACTIONS, OBS_DIM};
use crate::nn::{Activation, AdamConfig, InitGains};

/// DQN's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct DqnConfig {
    /// Hidden widths of the Q-network.
    pub hidden: Vec<usize>,
    /// Adam learning rate.
    pub lr: f64,
    /// Discount.
    pub gamma: f64,
    /// Transitions per gradient step.
    pub batch: usize,
    /// Replay capacity (oldest overwritten).
    pub buffer: usize,
    /// Env steps of uniform-random actions before the first update.
    pub learning_starts: u64,
    /// Env steps between bursts of updates.
    pub train_every: u64,
    /// Gradient steps per burst (the target network is synced after each).
    pub gradient_steps: usize,
    /// ε falls linearly from 1 to `eps_final` over this many env steps.
    pub eps_steps: u64,
    /// The final ε.
    pub eps_final: f64,
    /// Gradient-norm clip.
    pub max_grad_norm: f64,
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig {
            hidden: vec![64, 64],
            lr: 2.3e-3,
            gamma: 0.99,
            batch: 64,
            buffer: 100_000,
            learning_starts: 1000,
            train_every: 256,
            gradient_steps: 128,
            eps_steps: 8000,
            eps_final: 0.04,
            max_grad_norm: 10.0,
        }
    }
}

/// A DQN learner on one env.
pub struct Dqn {
    cfg: DqnConfig,
    q: Net,
    target: Vec<f32>,
    target_ws: crate::nn::MlpWorkspace<f32>,
    replay: Vec<Transition>,
    next_slot: usize,
    envs: Envs,
    rng: ChaCha8Rng,
}

impl Dqn {
    /// A fresh learner for run `seed`, training on episodes from
    /// `first_episode_seed`.
    pub fn new(cfg: DqnConfig, seed: u64, first_episode_seed: u64) -> Dqn {
        let mut init = rng(seed, 1);
        let q = Net::new(
            OBS_DIM,
            &cfg.hidden,
            ACTIONS,
            Activation::Relu,
            InitGains::VALUE,
            AdamConfig {
                lr: cfg.lr,
                eps: 1e-8,
                ..AdamConfig::default()
            },
            &mut init,
        );
        Dqn {
            target: q.params.clone(),
            target_ws: crate::nn::MlpWorkspace::new(),
            q,
            replay: Vec::with_capacity(cfg.buffer.min(1 << 16)),
            next_slot: 0,
            envs: Envs::new(1, first_episode_seed),
            rng: rng(seed, 2),
            cfg,
        }
    }

    fn epsilon(&self) -> f64 {
        let f = (self.envs.steps as f64 / self.cfg.eps_steps as f64).min(1.0);
        1.0 + f * (self.cfg.eps_final - 1.0)
    }

    fn remember(&mut self, t: Transition) {
        if self.replay.len() < self.cfg.buffer {
            self.replay.push(t);
        } else {
            self.replay[self.next_slot] = t;
        }
        self.next_slot = (self.next_slot + 1) % self.cfg.buffer;
    }

    /// One gradient step on a uniformly drawn minibatch.
    fn update(&mut self) {
        let b = self.cfg.batch;
        let batch: Vec<Transition> = (0..b)
            .map(|_| self.replay[self.rng.random_range(0..self.replay.len())])
            .collect();
        let next: Vec<f32> = batch.iter().flat_map(|t| t.next_obs).collect();
        let q_next = self
            .q
            .mlp
            .forward_batch(&self.target, &next, &mut self.target_ws);
        let targets: Vec<f64> = batch
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let best = q_next[i * ACTIONS..(i + 1) * ACTIONS]
                    .iter()
                    .fold(f32::NEG_INFINITY, |a, &v| a.max(v)) as f64;
                // A failure ends the return; a time limit does not, so it
                // is bootstrapped like any other step.
                let cont = if t.terminated { 0.0 } else { self.cfg.gamma };
                t.reward + cont * best
            })
            .collect();
        let obs: Vec<f32> = batch.iter().flat_map(|t| t.obs).collect();
        self.q.train_step(&obs, self.cfg.max_grad_norm, |out| {
            let mut d = vec![0.0f32; out.len()];
            for (i, t) in batch.iter().enumerate() {
                let err = out[i * ACTIONS + t.action] as f64 - targets[i];
                // Huber (smooth L1) with δ = 1, averaged over the batch.
                d[i * ACTIONS + t.action] = (err.clamp(-1.0, 1.0) / b as f64) as f32;
            }
            d
        });
    }
}

impl EpochLearner for Dqn {
    fn epoch(&mut self, _epoch: usize) -> Vec<f64> {
        let mut ended = Vec::new();
        for _ in 0..EPOCH_STEPS {
            let obs = self.envs.obs();
            let explore = self.envs.steps < self.cfg.learning_starts
                || self.rng.random::<f64>() < self.epsilon();
            let a = if explore {
                self.rng.random_range(0..ACTIONS)
            } else {
                argmax(&self.q.forward(&obs))
            };
            let (ts, done) = self.envs.step(&[a]);
            ended.extend(done);
            self.remember(ts[0]);
            let s = self.envs.steps;
            if s >= self.cfg.learning_starts && s.is_multiple_of(self.cfg.train_every) {
                for _ in 0..self.cfg.gradient_steps {
                    self.update();
                }
                self.target.copy_from_slice(&self.q.params);
            }
        }
        ended
    }

    fn scores(&mut self, obs: &[f32]) -> Vec<f32> {
        self.q.forward(obs)
    }

    fn env_steps(&self) -> u64 {
        self.envs.steps
    }
}
