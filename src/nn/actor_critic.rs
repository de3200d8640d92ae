//! The flat-vector layout of a PPO model: `[actor | log_std | critic]`.
//!
//! The actor is the Gaussian mean network, `log_std` the state-independent
//! log standard deviations of [`super::DiagGaussian`] (one per action), the
//! critic the optional value network (kept with a policy so that PPO can
//! continue during on-site adaptation). One vector means one Adam, one
//! global gradient norm and one Reptile interpolation for the whole model,
//! exactly as SB3 optimises all of a policy's parameters together.

use std::ops::Range;

use rand::Rng;

use super::init::InitGains;
use super::mlp::{Activation, Mlp};
use super::real::Real;

/// Where the actor, the log-stds and the critic live in one flat vector.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ActorCritic {
    /// Mean network (`obs → action means`).
    pub actor: Mlp,
    /// Value network (`obs → 1`), if kept.
    pub critic: Option<Mlp>,
}

/// Borrowed parts of an [`ActorCritic`] parameter vector.
#[derive(Debug)]
pub struct ActorCriticParams<'a, T> {
    /// Actor parameters ([`Mlp`] layout).
    pub actor: &'a [T],
    /// One log standard deviation per action dimension.
    pub log_std: &'a [T],
    /// Critic parameters, if there is a critic.
    pub critic: Option<&'a [T]>,
}

/// Mutably borrowed parts of an [`ActorCritic`] parameter vector.
#[derive(Debug)]
pub struct ActorCriticParamsMut<'a, T> {
    /// Actor parameters.
    pub actor: &'a mut [T],
    /// Log standard deviations.
    pub log_std: &'a mut [T],
    /// Critic parameters, if there is a critic.
    pub critic: Option<&'a mut [T]>,
}

impl ActorCritic {
    /// The paper's (and SB3's default) sizes: actor `obs-64-64-act`, critic
    /// `obs-64-64-1`, same activation in both.
    pub fn mlp_64x64(obs_dim: usize, act_dim: usize, activation: Activation) -> ActorCritic {
        ActorCritic {
            actor: Mlp::new(&[obs_dim, 64, 64, act_dim], activation).expect("positive widths"),
            critic: Some(Mlp::new(&[obs_dim, 64, 64, 1], activation).expect("positive widths")),
        }
    }

    /// Actor `obs-hidden…-act` and critic `obs-hidden…-1`, the same hidden
    /// widths and activation in both; `None` if a width is zero or there
    /// are no hidden layers.
    pub fn mlp(
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
        activation: Activation,
    ) -> Option<ActorCritic> {
        if hidden.is_empty() {
            return None;
        }
        let sizes = |out| {
            let mut s = vec![obs_dim];
            s.extend(hidden);
            s.push(out);
            s
        };
        Some(ActorCritic {
            actor: Mlp::new(&sizes(act_dim), activation).ok()?,
            critic: Some(Mlp::new(&sizes(1), activation).ok()?),
        })
    }

    /// Action dimensions (the actor's output width).
    pub fn act_dim(&self) -> usize {
        self.actor.outputs()
    }

    /// Total length of the flat vector.
    pub fn n_params(&self) -> usize {
        self.log_std_range().end + self.critic.as_ref().map_or(0, Mlp::n_params)
    }

    /// Range of the actor's parameters.
    pub fn actor_range(&self) -> Range<usize> {
        0..self.actor.n_params()
    }

    /// Range of the log-stds.
    pub fn log_std_range(&self) -> Range<usize> {
        let a = self.actor.n_params();
        a..a + self.act_dim()
    }

    /// Range of the critic's parameters, if any.
    pub fn critic_range(&self) -> Option<Range<usize>> {
        let s = self.log_std_range().end;
        self.critic.as_ref().map(|c| s..s + c.n_params())
    }

    /// Splits `params` into its parts.
    pub fn split<'a, T>(&self, params: &'a [T]) -> ActorCriticParams<'a, T> {
        assert_eq!(params.len(), self.n_params(), "parameter vector length");
        let (actor, rest) = params.split_at(self.actor.n_params());
        let (log_std, critic) = rest.split_at(self.act_dim());
        ActorCriticParams {
            actor,
            log_std,
            critic: self.critic.as_ref().map(|_| critic),
        }
    }

    /// Splits `params` mutably.
    pub fn split_mut<'a, T>(&self, params: &'a mut [T]) -> ActorCriticParamsMut<'a, T> {
        assert_eq!(params.len(), self.n_params(), "parameter vector length");
        let (actor, rest) = params.split_at_mut(self.actor.n_params());
        let (log_std, critic) = rest.split_at_mut(self.act_dim());
        ActorCriticParamsMut {
            actor,
            log_std,
            critic: self.critic.as_ref().map(|_| critic),
        }
    }

    /// A fresh vector: orthogonal weights with [`InitGains::POLICY`] /
    /// [`InitGains::VALUE`], zero biases, all log-stds `log_std_init` (SB3: 0).
    pub fn init<T: Real, R: Rng + ?Sized>(&self, log_std_init: f64, rng: &mut R) -> Vec<T> {
        let mut p = vec![T::ZERO; self.n_params()];
        let parts = self.split_mut(&mut p);
        self.actor
            .init_orthogonal(parts.actor, InitGains::POLICY, rng);
        parts.log_std.fill(T::from_f64(log_std_init));
        if let (Some(c), Some(cp)) = (&self.critic, parts.critic) {
            c.init_orthogonal(cp, InitGains::VALUE, rng);
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn mlp_builds_both_heads_and_refuses_bad_widths() {
        let m = ActorCritic::mlp(8, &[64, 64], 2, Activation::Tanh).unwrap();
        assert_eq!(m, ActorCritic::mlp_64x64(8, 2, Activation::Tanh));
        assert!(ActorCritic::mlp(8, &[], 2, Activation::Tanh).is_none());
        assert!(ActorCritic::mlp(8, &[64, 0], 2, Activation::Tanh).is_none());
    }

    #[test]
    fn ranges_tile_the_vector() {
        let ac = ActorCritic::mlp_64x64(8, 2, Activation::Tanh);
        assert_eq!(ac.actor_range(), 0..4866);
        assert_eq!(ac.log_std_range(), 4866..4868);
        assert_eq!(ac.critic_range(), Some(4868..4868 + 4801));
        assert_eq!(ac.n_params(), 4868 + 4801);
        let p: Vec<f32> = ac.init(-0.5, &mut ChaCha8Rng::seed_from_u64(1));
        let s = ac.split(&p);
        assert_eq!(s.log_std, &[-0.5, -0.5]);
        assert_eq!(s.actor.len(), 4866);
        assert_eq!(s.critic.unwrap().len(), 4801);
        let no_critic = ActorCritic { critic: None, ..ac };
        assert_eq!(no_critic.n_params(), 4868);
        assert!(no_critic.split(&p[..4868]).critic.is_none());
    }
}
