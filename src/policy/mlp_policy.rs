//! The flight policy: history features ([`super::history`]) → frozen
//! normaliser → actor network (single-sample SIMD path) → deterministic
//! action `clip(mean, −1, 1)`.

use super::history::{History, HistorySpec};
use super::normaliser::Normaliser;
use super::Policy;
use crate::nn::{clip_unit, InferenceMlp, Mlp};
use crate::sim::{Action, Obs, ACT_DIM};

/// A deterministic MLP policy, with its own history of what it observed and
/// commanded; allocation-free per call.
#[derive(Clone, Debug)]
pub struct MlpPolicy {
    normaliser: Normaliser,
    net: InferenceMlp,
    history: History,
    raw: Vec<f64>,
    x: Vec<f32>,
}

impl MlpPolicy {
    /// A memoryless policy: packs `actor_params` (laid out as `actor`,
    /// which must map [`crate::sim::OBS_DIM`] inputs to [`ACT_DIM`]
    /// outputs; panics otherwise).
    pub fn new(actor: &Mlp, actor_params: &[f32], normaliser: Normaliser) -> MlpPolicy {
        MlpPolicy::with_history(actor, actor_params, normaliser, HistorySpec::NONE)
    }

    /// A policy over the history layout `history`: `actor` must map
    /// `history.input_dim()` inputs to [`ACT_DIM`] outputs and the
    /// normaliser have as many dimensions (panics otherwise).
    pub fn with_history(
        actor: &Mlp,
        actor_params: &[f32],
        normaliser: Normaliser,
        history: HistorySpec,
    ) -> MlpPolicy {
        let d = history.input_dim();
        assert!(
            actor.inputs() == d && actor.outputs() == ACT_DIM && normaliser.dim() == d,
            "policy actor must be {d} -> {ACT_DIM} with a {d}-dim normaliser, got {:?} and {}",
            actor.sizes(),
            normaliser.dim()
        );
        MlpPolicy {
            normaliser,
            net: InferenceMlp::new(actor, actor_params),
            history: History::new(history),
            raw: vec![0.0; d],
            x: vec![0.0; d],
        }
    }

    /// The stored normaliser.
    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The history layout.
    pub fn history_spec(&self) -> HistorySpec {
        self.history.spec()
    }

    /// The Gaussian mean for `obs` after the current history (normalised
    /// here), before clipping. Does not record anything.
    #[inline]
    pub fn mean(&mut self, obs: &Obs) -> [f32; ACT_DIM] {
        self.history.features(obs, &mut self.raw);
        self.normaliser.apply_into(&self.raw, &mut self.x);
        let mut y = [0.0f32; ACT_DIM];
        self.net.forward(&self.x, &mut y);
        y
    }

    /// The unnormalised network input of the last [`MlpPolicy::mean`] (or
    /// `act`) call: `history_spec().input_dim()` values.
    pub fn input(&self) -> &[f64] {
        &self.raw
    }

    /// The history the next input is built from.
    pub fn history(&self) -> &History {
        &self.history
    }

    /// Records that `action` was applied after `obs`: what `act` does with
    /// its own clipped mean, for a caller that flies another action derived
    /// from [`MlpPolicy::mean`] (adaptation's stochastic sampler), so that
    /// its history holds what was really flown.
    pub fn record(&mut self, obs: &Obs, action: Action) {
        self.history.push(obs, action);
    }
}

impl Policy for MlpPolicy {
    /// `clip(mean(obs), −1, 1)`; a NaN mean (only possible from a NaN
    /// observation) becomes 0. The observation and the returned action join
    /// the history.
    #[inline]
    fn act(&mut self, obs: &Obs) -> Action {
        let a = self.mean(obs).map(clip_unit);
        self.record(obs, a);
        a
    }

    fn reset(&mut self) {
        self.history.reset();
    }

    fn history_break(&mut self) {
        self.history.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, ActorCritic, MlpWorkspace};
    use crate::sim::OBS_DIM;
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

    #[test]
    fn a_history_policy_sees_its_past_and_forgets_it_on_reset() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let spec = HistorySpec::new(3);
        let ac = ActorCritic::mlp_64x64(spec.input_dim(), ACT_DIM, Activation::Tanh);
        let p: Vec<f32> = ac.init(0.0, &mut rng);
        let actor = ac.split(&p).actor.to_vec();
        let norm = Normaliser::identity_dim(spec.input_dim());
        let mut pol = MlpPolicy::with_history(&ac.actor, &actor, norm, spec);
        let obs: Vec<Obs> = (0..6)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let first: Vec<Action> = obs.iter().map(|o| pol.act(o)).collect();
        // The same observation after a different past gives another action.
        let mut fresh = pol.clone();
        fresh.reset();
        assert_ne!(fresh.act(&obs[5]), first[5]);
        // After a reset the sequence replays exactly.
        pol.reset();
        let again: Vec<Action> = obs.iter().map(|o| pol.act(o)).collect();
        assert_eq!(first, again);
        // And equals the network on hand-built features.
        let mut h = History::new(spec);
        let mut ws = MlpWorkspace::<f32>::new();
        for (o, a) in obs.iter().zip(&first) {
            let mut f = vec![0.0; spec.input_dim()];
            h.features(o, &mut f);
            let x: Vec<f32> = f.iter().map(|&v| v as f32).collect();
            let m = ac.actor.forward_batch(&actor, &x, &mut ws).to_vec();
            for i in 0..ACT_DIM {
                assert!((m[i].clamp(-1.0, 1.0) - a[i]).abs() < 1e-5);
            }
            h.push(o, *a);
        }
    }
}
