//! The flight policy: frozen normaliser → actor network (single-sample
//! SIMD path) → deterministic action `clip(mean, −1, 1)`.

use super::normaliser::Normaliser;
use super::Policy;
use crate::nn::{clip_unit, InferenceMlp, Mlp};
use crate::sim::{Action, Obs, ACT_DIM, OBS_DIM};

/// A deterministic MLP policy; allocation-free per call.
#[derive(Clone, Debug)]
pub struct MlpPolicy {
    normaliser: Normaliser,
    net: InferenceMlp,
}

impl MlpPolicy {
    /// Packs `actor_params` (laid out as `actor`, which must map
    /// [`OBS_DIM`] inputs to [`ACT_DIM`] outputs; panics otherwise).
    pub fn new(actor: &Mlp, actor_params: &[f32], normaliser: Normaliser) -> MlpPolicy {
        assert!(
            actor.inputs() == OBS_DIM && actor.outputs() == ACT_DIM,
            "policy actor must be {OBS_DIM} -> {ACT_DIM}, got {:?}",
            actor.sizes()
        );
        MlpPolicy {
            normaliser,
            net: InferenceMlp::new(actor, actor_params),
        }
    }

    /// The stored normaliser.
    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The Gaussian mean for `obs` (normalised here), before clipping.
    #[inline]
    pub fn mean(&mut self, obs: &Obs) -> [f32; ACT_DIM] {
        let x = self.normaliser.apply(obs);
        let mut y = [0.0f32; ACT_DIM];
        self.net.forward(&x, &mut y);
        y
    }
}

impl Policy for MlpPolicy {
    /// `clip(mean(obs), −1, 1)`; a NaN mean (only possible from a NaN
    /// observation) becomes 0.
    #[inline]
    fn act(&mut self, obs: &Obs) -> Action {
        self.mean(obs).map(clip_unit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, ActorCritic, MlpWorkspace};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn normalises_then_runs_the_actor_then_clips() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let ac = ActorCritic::mlp_64x64(OBS_DIM, ACT_DIM, Activation::Tanh);
        let mut p: Vec<f32> = ac.init(0.0, &mut rng);
        // Large output weights so that some means leave [-1, 1].
        let parts = ac.split_mut(&mut p);
        ac.actor
            .layer_mut(parts.actor, 2)
            .w
            .iter_mut()
            .for_each(|w| *w *= 3000.0);
        let actor = ac.split(&p).actor.to_vec();
        let norm = Normaliser::new([0.1; OBS_DIM], [4.0; OBS_DIM], 10).unwrap();
        let mut pol = MlpPolicy::new(&ac.actor, &actor, norm.clone());
        let mut ws = MlpWorkspace::<f32>::new();
        let mut clipped = 0;
        for _ in 0..200 {
            let obs: Obs = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let x = norm.apply(&obs);
            let want = ac.actor.forward_batch(&actor, &x, &mut ws).to_vec();
            let a = pol.act(&obs);
            for i in 0..ACT_DIM {
                assert!((-1.0..=1.0).contains(&a[i]));
                let w = want[i].clamp(-1.0, 1.0);
                assert!((a[i] - w).abs() < 1e-5, "{} vs {}", a[i], w);
                clipped += (want[i].abs() > 1.0) as usize;
            }
        }
        assert!(clipped > 10, "the test must exercise clipping");
        assert_eq!(pol.act(&[f64::NAN; OBS_DIM]), [0.0; ACT_DIM]);
    }
}
