//! PPO (Schulman et al. 2017) with a categorical policy on CartPole:
//! separate 2 × 64 tanh actor (logits) and critic, GAE, the clipped
//! surrogate, minibatch epochs over each rollout, a linearly annealed
//! learning rate. The settings follow the RL Zoo's tuned CartPole-v1 PPO
//! for Stable-Baselines3 (8 envs, γ 0.98, λ 0.8, 20 epochs, minibatch 256,
//! lr 10⁻³ annealed, no entropy bonus), with 64 steps per env so that one
//! rollout is one epoch ([`EPOCH_STEPS`]) and a fixed clip range of 0.2.
//!
//! The rollout and the update are separate ([`Ppo::collect`],
//! [`Ppo::update`]) so that GAIL ([`super::gail`]) can put its own reward
//! between them; [`Ppo`] as an [`EpochLearner`] learns from the env's.

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::core::{rng, softmax, Envs, EpochLearner, Net, Transition, EPOCH_STEPS};
use super::env::{ACTIONS, OBS_DIM};
use crate::nn::{Activation, AdamConfig, InitGains};

/// PPO's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct PpoConfig {
    /// Hidden widths of actor and critic.
    pub hidden: Vec<usize>,
    /// Envs stepped together; `envs × steps` is one rollout.
    pub envs: usize,
    /// Steps per env per rollout.
    pub steps: usize,
    /// Discount.
    pub gamma: f64,
    /// GAE λ.
    pub lambda: f64,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Rows per minibatch.
    pub minibatch: usize,
    /// Initial learning rate, annealed linearly to 0 over the run.
    pub lr: f64,
    /// Clip range of the probability ratio.
    pub clip: f64,
    /// Entropy bonus weight.
    pub ent_coef: f64,
    /// Gradient-norm clip of each network.
    pub max_grad_norm: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            hidden: vec![64, 64],
            envs: 8,
            steps: EPOCH_STEPS / 8,
            gamma: 0.98,
            lambda: 0.8,
            epochs: 20,
            minibatch: 256,
            lr: 1e-3,
            clip: 0.2,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
        }
    }
}

/// One rollout, time-major (`steps × envs` transitions).
#[derive(Clone, Debug)]
pub struct Rollout {
    /// The transitions, row `t · envs + e`.
    pub transitions: Vec<Transition>,
    /// Log-probability of each action under the policy that took it.
    pub logp: Vec<f64>,
    /// The critic's value of each observation.
    pub values: Vec<f64>,
    /// The critic's value of each env's observation after the rollout.
    pub last_values: Vec<f64>,
    /// Returns of the episodes that ended in it.
    pub ended: Vec<f64>,
}

/// A PPO learner.
pub struct Ppo {
    cfg: PpoConfig,
    actor: Net,
    critic: Net,
    envs: Envs,
    rng: ChaCha8Rng,
    /// Epochs over which the learning rate falls to 0.
    total_epochs: usize,
    done_epochs: usize,
}

impl Ppo {
    /// A fresh learner for run `seed`, training on episodes from
    /// `first_episode_seed`, its learning rate annealed over `total_epochs`.
    pub fn new(cfg: PpoConfig, seed: u64, first_episode_seed: u64, total_epochs: usize) -> Ppo {
        let mut init = rng(seed, 3);
        let adam = AdamConfig {
            lr: cfg.lr,
            ..AdamConfig::default()
        };
        let actor = Net::new(
            OBS_DIM,
            &cfg.hidden,
            ACTIONS,
            Activation::Tanh,
            InitGains::POLICY,
            adam,
            &mut init,
        );
        let critic = Net::new(
            OBS_DIM,
            &cfg.hidden,
            1,
            Activation::Tanh,
            InitGains::VALUE,
            adam,
            &mut init,
        );
        Ppo {
            envs: Envs::new(cfg.envs, first_episode_seed),
            actor,
            critic,
            rng: rng(seed, 4),
            total_epochs: total_epochs.max(1),
            done_epochs: 0,
            cfg,
        }
    }

    /// The actor's logits for a batch of observations.
    pub fn logits(&mut self, obs: &[f32]) -> Vec<f32> {
        self.actor.forward(obs)
    }

    fn values(&mut self, obs: &[f32]) -> Vec<f64> {
        self.critic.forward(obs).iter().map(|&v| v as f64).collect()
    }

    /// Samples one rollout of `envs × steps` transitions.
    pub fn collect(&mut self) -> Rollout {
        let n = self.cfg.envs * self.cfg.steps;
        let mut r = Rollout {
            transitions: Vec::with_capacity(n),
            logp: Vec::with_capacity(n),
            values: Vec::with_capacity(n),
            last_values: Vec::new(),
            ended: Vec::new(),
        };
        for _ in 0..self.cfg.steps {
            let obs = self.envs.obs();
            let logits = self.actor.forward(&obs);
            let values = self.values(&obs);
            let mut actions = Vec::with_capacity(self.cfg.envs);
            for e in 0..self.cfg.envs {
                let p = softmax(&logits[e * ACTIONS..(e + 1) * ACTIONS]);
                let u: f64 = self.rng.random();
                let a = usize::from(u >= p[0]);
                actions.push(a);
                r.logp.push(p[a].ln());
            }
            let (ts, ended) = self.envs.step(&actions);
            r.transitions.extend(ts);
            r.values.extend(values);
            r.ended.extend(ended);
        }
        let obs = self.envs.obs();
        r.last_values = self.values(&obs);
        r
    }

    /// Advantages and returns of `rollout` with per-transition `rewards`:
    /// GAE, cut at failures, a time-limit end bootstrapped with `γ V(s_T)`.
    fn advantages(&mut self, r: &Rollout, rewards: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (envs, steps) = (self.cfg.envs, self.cfg.steps);
        let (g, l) = (self.cfg.gamma, self.cfg.lambda);
        let trunc: Vec<usize> = (0..r.transitions.len())
            .filter(|&i| r.transitions[i].truncated)
            .collect();
        let tobs: Vec<f32> = trunc
            .iter()
            .flat_map(|&i| r.transitions[i].next_obs)
            .collect();
        let tv = if trunc.is_empty() {
            Vec::new()
        } else {
            self.values(&tobs)
        };
        let mut rew = rewards.to_vec();
        for (k, &i) in trunc.iter().enumerate() {
            rew[i] += g * tv[k];
        }
        let mut adv = vec![0.0; envs * steps];
        for e in 0..envs {
            let mut next_adv = 0.0;
            for t in (0..steps).rev() {
                let i = t * envs + e;
                let tr = &r.transitions[i];
                let cont = if tr.terminated || tr.truncated {
                    0.0
                } else {
                    1.0
                };
                let next_v = if t + 1 == steps {
                    r.last_values[e]
                } else {
                    r.values[i + envs]
                };
                let delta = rew[i] + g * next_v * cont - r.values[i];
                next_adv = delta + g * l * cont * next_adv;
                adv[i] = next_adv;
            }
        }
        let ret = adv.iter().zip(&r.values).map(|(a, v)| a + v).collect();
        (adv, ret)
    }

    /// PPO's update on `rollout` with per-transition `rewards`.
    pub fn update(&mut self, r: &Rollout, rewards: &[f64]) {
        let (adv, ret) = self.advantages(r, rewards);
        let frac = 1.0 - self.done_epochs as f64 / self.total_epochs as f64;
        let lr = self.cfg.lr * frac.max(0.0);
        self.actor.adam.config.lr = lr;
        self.critic.adam.config.lr = lr;
        self.done_epochs += 1;
        let n = r.transitions.len();
        let mut idx: Vec<usize> = (0..n).collect();
        for _ in 0..self.cfg.epochs {
            idx.shuffle(&mut self.rng);
            for mb in idx.chunks(self.cfg.minibatch) {
                let b = mb.len();
                let obs: Vec<f32> = mb.iter().flat_map(|&i| r.transitions[i].obs).collect();
                let a: Vec<f64> = mb.iter().map(|&i| adv[i]).collect();
                let mean = a.iter().sum::<f64>() / b as f64;
                let var =
                    a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (b as f64 - 1.0).max(1.0);
                let sd = var.sqrt() + 1e-8;
                let (clip, ent) = (self.cfg.clip, self.cfg.ent_coef);
                self.actor.train_step(&obs, self.cfg.max_grad_norm, |out| {
                    let mut d = vec![0.0f32; out.len()];
                    for (k, &i) in mb.iter().enumerate() {
                        let row = &out[k * ACTIONS..(k + 1) * ACTIONS];
                        let p = softmax(row);
                        let act = r.transitions[i].action;
                        let ratio = (p[act].ln() - r.logp[i]).exp();
                        let an = (a[k] - mean) / sd;
                        // The clipped branch has no gradient when it is
                        // the smaller one.
                        let clipped =
                            (an > 0.0 && ratio > 1.0 + clip) || (an < 0.0 && ratio < 1.0 - clip);
                        let d_logp = if clipped { 0.0 } else { -an * ratio };
                        let h: f64 = -p.iter().map(|&q| q * q.max(1e-12).ln()).sum::<f64>();
                        for j in 0..ACTIONS {
                            let onehot = if j == act { 1.0 } else { 0.0 };
                            let g_pol = d_logp * (onehot - p[j]);
                            // ∂H/∂z_j = −p_j (ln p_j + H); the loss has −c·H.
                            let g_ent = ent * p[j] * (p[j].max(1e-12).ln() + h);
                            d[k * ACTIONS + j] = ((g_pol + g_ent) / b as f64) as f32;
                        }
                    }
                    d
                });
                self.critic.train_step(&obs, self.cfg.max_grad_norm, |out| {
                    // ½ (V − R)², averaged.
                    mb.iter()
                        .enumerate()
                        .map(|(k, &i)| ((out[k] as f64 - ret[i]) / b as f64) as f32)
                        .collect()
                });
            }
        }
    }
}

impl EpochLearner for Ppo {
    fn epoch(&mut self, _epoch: usize) -> Vec<f64> {
        let r = self.collect();
        let rewards: Vec<f64> = r.transitions.iter().map(|t| t.reward).collect();
        self.update(&r, &rewards);
        r.ended
    }

    fn scores(&mut self, obs: &[f32]) -> Vec<f32> {
        self.logits(obs)
    }

    fn env_steps(&self) -> u64 {
        self.envs.steps
    }
}
