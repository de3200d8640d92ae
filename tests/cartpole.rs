//! The CartPole env against recorded Gymnasium `CartPole-v1` episodes
//! (`tests/fixtures/cartpole/`, made by `record.py` there): from each
//! recorded initial state, the recorded actions must give the same `f64`
//! states, `f32` observations, rewards and termination/truncation flags,
//! bit for bit.

use metafly::cartpole::env::{CartPole, MAX_STEPS};
use serde::Deserialize;

use crate::helpers;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Fixture {
    format: String,
    env: String,
    gymnasium: String,
    #[allow(dead_code)]
    numpy: String,
    #[allow(dead_code)]
    python: String,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Episode {
    rule: String,
    seed: u64,
    initial_state: [f64; 4],
    initial_obs: [f64; 4],
    steps: Vec<RecordedStep>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordedStep {
    action: usize,
    state: [f64; 4],
    obs: [f64; 4],
    reward: f64,
    terminated: bool,
    truncated: bool,
}

fn bits(v: [f64; 4]) -> [u64; 4] {
    v.map(f64::to_bits)
}

#[test]
fn gymnasium_episodes_replay_bit_for_bit() {
    let path = helpers::fixture("cartpole/gymnasium_cartpole_v1.json");
    let f: Fixture = serde_json::from_str(&helpers::read(&path)).expect("fixture parses");
    assert_eq!(f.format, "metafly-cartpole-fixture/1");
    assert_eq!(f.env, "CartPole-v1");
    assert_eq!(f.gymnasium, "1.4.0");
    let (mut angle, mut position, mut truncated, mut steps) = (0, 0, 0, 0);
    for ep in &f.episodes {
        let what = format!("episode {} (seed {})", ep.rule, ep.seed);
        let mut env = CartPole::from_state(ep.initial_state);
        let obs0: [f64; 4] = env.obs().map(f64::from);
        assert_eq!(bits(obs0), bits(ep.initial_obs), "{what}: initial obs");
        for (t, r) in ep.steps.iter().enumerate() {
            let s = env.step(r.action);
            assert_eq!(
                bits(env.state()),
                bits(r.state),
                "{what}, step {t}: state {:?} vs Gymnasium's {:?}",
                env.state(),
                r.state
            );
            let obs: [f64; 4] = s.obs.map(f64::from);
            assert_eq!(bits(obs), bits(r.obs), "{what}, step {t}: obs");
            assert_eq!(s.reward, r.reward, "{what}, step {t}: reward");
            assert_eq!(s.terminated, r.terminated, "{what}, step {t}: terminated");
            assert_eq!(s.truncated, r.truncated, "{what}, step {t}: truncated");
            let last = t + 1 == ep.steps.len();
            assert_eq!(s.terminated || s.truncated, last, "{what}, step {t}: end");
            steps += 1;
        }
        let end = env.state();
        if ep.steps.last().is_some_and(|s| s.terminated) {
            if end[0].abs() > 2.4 {
                position += 1;
            } else {
                angle += 1;
            }
        } else {
            assert_eq!(env.steps(), MAX_STEPS, "{what}");
            truncated += 1;
        }
    }
    // The fixture covers every way an episode ends.
    assert!(
        angle >= 3 && position >= 2 && truncated >= 1,
        "{angle} {position} {truncated}"
    );
    assert!(steps > 1000, "{steps}");
}
