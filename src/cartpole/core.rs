//! What the CartPole learners share: a network over [`crate::nn::Mlp`]
//! with its own Adam and workspace ([`Net`]), the categorical policy's
//! softmax, batched greedy evaluation on fixed episode seeds
//! ([`evaluate`]), and the one epoch loop ([`train`]) that every learner
//! runs, so that all curves of Fig. 4 are measured the same way.
//!
//! # Epochs
//!
//! An epoch is [`EPOCH_STEPS`] env steps of the learner's own interaction
//! (DQN, PPO, GAIL), the same for every learner. Behaviour cloning never
//! touches the env; its epoch is a fixed number of gradient steps on the
//! demonstrations ([`super::bc`]). After every epoch (and once before the
//! first) the greedy policy is evaluated on the same episodes.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::env::{CartPole, ACTIONS, OBS_DIM};
use crate::nn::{clip_grad_norm, Activation, Adam, AdamConfig, InitGains, Mlp, MlpWorkspace};

/// Env steps per epoch of every learner that interacts with the env.
pub const EPOCH_STEPS: usize = 512;

/// An MLP with its parameters, optimiser and workspace.
#[derive(Clone, Debug)]
pub struct Net {
    /// The architecture.
    pub mlp: Mlp,
    /// Its flat parameters.
    pub params: Vec<f32>,
    /// Adam over `params`.
    pub adam: Adam<f32>,
    /// Scratch for forward and backward passes.
    pub ws: MlpWorkspace<f32>,
    /// Gradient accumulator (same layout as `params`).
    pub grads: Vec<f32>,
}

impl Net {
    /// `inputs → hidden… → outputs`, orthogonally initialised with `gains`
    /// from `rng`, Adam with `adam`.
    pub fn new(
        inputs: usize,
        hidden: &[usize],
        outputs: usize,
        activation: Activation,
        gains: InitGains,
        adam: AdamConfig,
        rng: &mut ChaCha8Rng,
    ) -> Net {
        let mut sizes = vec![inputs];
        sizes.extend_from_slice(hidden);
        sizes.push(outputs);
        let mlp = Mlp::new(&sizes, activation).expect("positive widths");
        let mut params = vec![0.0f32; mlp.n_params()];
        mlp.init_orthogonal(&mut params, gains, rng);
        let n = params.len();
        Net {
            mlp,
            params,
            adam: Adam::new(n, adam),
            ws: MlpWorkspace::new(),
            grads: vec![0.0; n],
        }
    }

    /// Outputs for a batch of rows (`batch × inputs`), copied out.
    pub fn forward(&mut self, inputs: &[f32]) -> Vec<f32> {
        self.mlp
            .forward_batch(&self.params, inputs, &mut self.ws)
            .to_vec()
    }

    /// Forward pass on `inputs`, then the gradient of a loss whose
    /// derivative with respect to the outputs `d_outputs(outputs)` returns;
    /// one Adam step after clipping the gradient's norm to `max_norm`.
    pub fn train_step(
        &mut self,
        inputs: &[f32],
        max_norm: f64,
        d_outputs: impl FnOnce(&[f32]) -> Vec<f32>,
    ) {
        let out = self.mlp.forward_batch(&self.params, inputs, &mut self.ws);
        let d = d_outputs(out);
        self.grads.fill(0.0);
        self.mlp
            .backward_batch(&self.params, &mut self.ws, &d, &mut self.grads, None);
        if max_norm.is_finite() {
            clip_grad_norm(&mut self.grads, max_norm);
        }
        self.adam.step(&mut self.params, &self.grads);
    }
}

/// Softmax of one row of logits, in `f64`.
pub fn softmax(logits: &[f32]) -> [f64; ACTIONS] {
    let m = logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
    let mut p = [0.0; ACTIONS];
    let mut z = 0.0;
    for (pi, &l) in p.iter_mut().zip(logits) {
        *pi = (l as f64 - m).exp();
        z += *pi;
    }
    p.map(|v| v / z)
}

/// The index of the largest value (the first on ties).
pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}

/// Greedy evaluation: the policy's argmax on episodes `first_seed..`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EvalSpec {
    /// Episode seed of the first evaluation episode.
    pub first_seed: u64,
    /// Episodes per evaluation.
    pub episodes: usize,
}

/// The returns of `episodes` greedy episodes from `first_seed`, stepped
/// together so that `scores` (a batch of observations → a batch of one
/// score per action, the largest is taken) sees every live episode at once.
pub fn evaluate(spec: EvalSpec, scores: &mut dyn FnMut(&[f32]) -> Vec<f32>) -> Vec<f64> {
    let mut envs: Vec<CartPole> = (0..spec.episodes as u64)
        .map(|i| CartPole::reset(spec.first_seed + i))
        .collect();
    let mut returns = vec![0.0; spec.episodes];
    let mut live: Vec<usize> = (0..spec.episodes).collect();
    let mut obs = Vec::with_capacity(spec.episodes * OBS_DIM);
    while !live.is_empty() {
        obs.clear();
        for &i in &live {
            obs.extend_from_slice(&envs[i].obs());
        }
        let s = scores(&obs);
        let mut still = Vec::with_capacity(live.len());
        for (k, &i) in live.iter().enumerate() {
            let st = envs[i].step(argmax(&s[k * ACTIONS..(k + 1) * ACTIONS]));
            returns[i] += st.reward;
            if !(st.terminated || st.truncated) {
                still.push(i);
            }
        }
        live = still;
    }
    returns
}

/// A learner of the epoch loop.
pub trait EpochLearner {
    /// Runs one epoch of training; returns the returns of the training
    /// episodes that ended in it (in the learner's own reward where it has
    /// one, always the env's return here).
    fn epoch(&mut self, epoch: usize) -> Vec<f64>;
    /// One score per action for each row of `obs`; the greedy policy takes
    /// the largest.
    fn scores(&mut self, obs: &[f32]) -> Vec<f32>;
    /// Env steps spent so far.
    fn env_steps(&self) -> u64;
}

/// One evaluated point of a curve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurvePoint {
    /// Epochs done (0: before training).
    pub epoch: usize,
    /// Env steps spent by then.
    pub env_steps: u64,
    /// Mean env return of the training episodes that ended in this epoch
    /// (NaN if none did, or for BC).
    pub train_return: f64,
    /// Mean greedy return over the evaluation episodes.
    pub eval_return: f64,
    /// The worst of those episodes.
    pub eval_min: f64,
}

/// Runs `epochs` epochs of `learner`, evaluating before the first and
/// after each; `progress` sees each point.
pub fn train(
    learner: &mut dyn EpochLearner,
    epochs: usize,
    eval: EvalSpec,
    progress: &mut dyn FnMut(&CurvePoint),
) -> Vec<CurvePoint> {
    let mut curve = Vec::with_capacity(epochs + 1);
    for epoch in 0..=epochs {
        let train = if epoch == 0 {
            Vec::new()
        } else {
            learner.epoch(epoch)
        };
        let r = evaluate(eval, &mut |o| learner.scores(o));
        let p = CurvePoint {
            epoch,
            env_steps: learner.env_steps(),
            train_return: if train.is_empty() {
                f64::NAN
            } else {
                train.iter().sum::<f64>() / train.len() as f64
            },
            eval_return: r.iter().sum::<f64>() / r.len().max(1) as f64,
            eval_min: r.iter().copied().fold(f64::INFINITY, f64::min),
        };
        progress(&p);
        curve.push(p);
    }
    curve
}

/// A generator for network initialisation and sampling, from a run's seed
/// and a purpose tag (so two uses of one seed never share a stream).
pub fn rng(seed: u64, purpose: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(purpose);
    r
}

/// Training envs stepping together, reset with consecutive episode seeds
/// from `first_seed` (each new episode takes the next seed).
#[derive(Clone, Debug)]
pub struct Envs {
    /// The envs.
    pub envs: Vec<CartPole>,
    /// Each env's return so far.
    pub returns: Vec<f64>,
    next_seed: u64,
    /// Env steps taken.
    pub steps: u64,
}

/// What one env did in [`Envs::step`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// Observation before the action.
    pub obs: [f32; OBS_DIM],
    /// The action.
    pub action: usize,
    /// Env reward.
    pub reward: f64,
    /// Observation after the action (before any reset).
    pub next_obs: [f32; OBS_DIM],
    /// The episode ended by failure.
    pub terminated: bool,
    /// The episode ended by the time limit (and not by failure).
    pub truncated: bool,
}

impl Envs {
    /// `n` envs, the first episodes with seeds `first_seed..first_seed + n`.
    pub fn new(n: usize, first_seed: u64) -> Envs {
        Envs {
            envs: (0..n as u64)
                .map(|i| CartPole::reset(first_seed + i))
                .collect(),
            returns: vec![0.0; n],
            next_seed: first_seed + n as u64,
            steps: 0,
        }
    }

    /// The current observations, row by row.
    pub fn obs(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.obs()).collect()
    }

    /// Steps every env with its action; ended episodes are reset with the
    /// next seeds. Returns the transitions and the returns of the episodes
    /// that ended.
    pub fn step(&mut self, actions: &[usize]) -> (Vec<Transition>, Vec<f64>) {
        let mut out = Vec::with_capacity(self.envs.len());
        let mut ended = Vec::new();
        for (i, (e, &a)) in self.envs.iter_mut().zip(actions).enumerate() {
            let obs = e.obs();
            let s = e.step(a);
            self.returns[i] += s.reward;
            out.push(Transition {
                obs,
                action: a,
                reward: s.reward,
                next_obs: s.obs,
                terminated: s.terminated,
                truncated: s.truncated && !s.terminated,
            });
            if s.terminated || s.truncated {
                ended.push(self.returns[i]);
                self.returns[i] = 0.0;
                *e = CartPole::reset(self.next_seed);
                self.next_seed += 1;
            }
        }
        self.steps += self.envs.len() as u64;
        (out, ended)
    }
}

#[cfg(test)]
mod tests {
    use super::super::bc::{Bc, BcConfig};
    use super::super::dqn::{Dqn, DqnConfig};
    use super::super::gail::{Gail, GailConfig, Pairs};
    use super::super::ppo::{Ppo, PpoConfig};
    use super::*;

    /// A balancing rule on (θ, θ̇), its scores in the argmax's form.
    fn rule(obs: &[f32]) -> Vec<f32> {
        obs.chunks(OBS_DIM)
            .flat_map(|o| {
                let right = o[2] + 0.5 * o[3] > 0.0;
                [f32::from(!right), f32::from(right)]
            })
            .collect()
    }

    #[test]
    fn evaluation_flies_each_episode_once_to_its_end() {
        let spec = EvalSpec {
            first_seed: 5000,
            episodes: 4,
        };
        let left = evaluate(spec, &mut |o| {
            o.chunks(OBS_DIM).flat_map(|_| [1.0f32, 0.0]).collect()
        });
        assert!(left.iter().all(|&r| (5.0..40.0).contains(&r)), "{left:?}");
        let balanced = evaluate(spec, &mut rule);
        assert!(balanced.iter().all(|&r| r > 100.0), "{balanced:?}");
        assert_eq!(balanced, evaluate(spec, &mut rule));
    }

    #[test]
    fn training_envs_take_consecutive_seeds() {
        let mut e = Envs::new(2, 10);
        assert_eq!(e.envs[1], CartPole::reset(11));
        let mut ended = Vec::new();
        while ended.is_empty() {
            ended = e.step(&[0, 0]).1;
        }
        assert!(e.envs.contains(&CartPole::reset(12)));
        assert_eq!(e.steps % 2, 0);
    }

    fn pairs() -> Pairs {
        let mut env = CartPole::reset(3);
        let mut p = Pairs::default();
        for _ in 0..30 {
            let o = env.obs();
            let a = argmax(&rule(&o));
            p.obs.push(o);
            p.actions.push(a);
            env.step(a);
        }
        p
    }

    fn curve(l: &mut dyn EpochLearner) -> Vec<CurvePoint> {
        let spec = EvalSpec {
            first_seed: 5000,
            episodes: 3,
        };
        train(l, 3, spec, &mut |_| {})
    }

    #[test]
    fn every_learner_is_deterministic_for_its_seed() {
        let dqn = DqnConfig {
            learning_starts: 256,
            ..DqnConfig::default()
        };
        type Make = Box<dyn Fn(u64) -> Box<dyn EpochLearner>>;
        let make: Vec<Make> = vec![
            Box::new(move |s| Box::new(Dqn::new(dqn.clone(), s, 100))),
            Box::new(|s| Box::new(Ppo::new(PpoConfig::default(), s, 100, 3))),
            Box::new(|s| {
                Box::new(Gail::new(
                    GailConfig::default(),
                    PpoConfig::default(),
                    &pairs(),
                    s,
                    100,
                    3,
                ))
            }),
            Box::new(|s| Box::new(Bc::new(BcConfig::default(), pairs(), s))),
        ];
        for m in &make {
            let a = curve(m(1).as_mut());
            // Compared as text: the first point's NaN is not equal to itself.
            assert_eq!(format!("{a:?}"), format!("{:?}", curve(m(1).as_mut())));
            assert_eq!(a.len(), 4);
            assert_eq!(a[0].epoch, 0);
        }
        // Env steps per epoch: the same for all that interact.
        let d = curve(make[0](1).as_mut());
        let g = curve(make[2](1).as_mut());
        assert_eq!(d[3].env_steps, 3 * EPOCH_STEPS as u64);
        assert_eq!(g[3].env_steps, 3 * EPOCH_STEPS as u64);
        assert_eq!(curve(make[3](1).as_mut())[3].env_steps, 0);
    }

    #[test]
    fn behaviour_cloning_fits_its_pairs() {
        let p = pairs();
        let mut bc = Bc::new(BcConfig::default(), p.clone(), 1);
        for e in 1..=100 {
            bc.epoch(e);
        }
        let obs: Vec<f32> = p.obs.iter().flatten().copied().collect();
        let s = bc.scores(&obs);
        let right = p
            .actions
            .iter()
            .enumerate()
            .filter(|&(i, &a)| argmax(&s[i * ACTIONS..(i + 1) * ACTIONS]) == a)
            .count();
        assert!(right >= 27, "{right} of 30");
    }
}
