"""Drone2dEnv: Gymnasium conformance, bit-exact replay of the reference
fixtures, the terminated/truncated split, rendering and bad input."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import metafly
from metafly import Drone2dEnv


def bits(a) -> list[int]:
    return np.asarray(a, dtype=np.float64).view(np.uint64).tolist()


def test_registered_env_passes_check_env() -> None:
    env = gymnasium.make("metafly/Drone2d-v0")
    assert isinstance(env.unwrapped, Drone2dEnv)
    check_env(env.unwrapped, skip_render_check=False)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.observation_space.shape == (8,)


@pytest.mark.parametrize("scenario", metafly.SCENARIOS)
def test_every_shipped_scenario_runs(scenario: str, root: Path) -> None:
    for name in (scenario, str(root / "sitl" / "scenarios" / f"{scenario}.toml")):
        env = gymnasium.make("metafly/Drone2d-v0", scenario=name)
        obs, info = env.reset(seed=7)
        assert obs.shape == (8,) and obs.dtype == np.float64
        assert info["seed"] == 7
        for _ in range(5):
            obs, r, term, trunc, _ = env.step(np.array([0.2, 0.1], np.float32))
            assert np.all(np.abs(obs) <= 1.0) and isinstance(r, float)
            if term or trunc:
                break
    assert set(metafly.SCENARIOS) == {p.stem for p in (root / "sitl" / "scenarios").glob("*.toml")}


def _episodes(root: Path):
    for name in ("trajectories", "expert_demos"):
        with gzip.open(root / "tests" / "fixtures" / f"{name}.jsonl.gz", "rt") as f:
            for line in f:
                yield json.loads(line)


def test_reference_fixtures_replay_bit_exact(root: Path) -> None:
    env = gymnasium.make("metafly/Drone2d-v0").unwrapped
    episodes = 0
    for ep in _episodes(root):
        obs, _ = env.reset(seed=ep["seed"])
        assert bits(obs) == bits(ep["init_obs"]), ep["seed"]
        assert env.draws() == ep["draws"], ep["seed"]
        assert bits(env.state()) == bits(ep["init_state"])
        for k, st in enumerate(ep["steps"]):
            a = np.array(st["a"], dtype=np.float32)
            obs, r, term, trunc, info = env.step(a)
            what = f"seed {ep['seed']} step {k}"
            assert bits(obs) == bits(st["obs"]), what
            assert bits([r]) == bits([st["r"]]), what
            assert bits(env.state()) == bits(st["s"]), what
            # The original's single done flag is terminated or truncated.
            assert (term or trunc) == st["done"], what
            if st["done"]:
                assert term == (ep["end"] == "failure"), what
                assert trunc == (ep["end"] == "time_limit"), what
                assert term != trunc
                if term:
                    assert r == -10.0 and info["failure"] in ("tilt", "ground", "out_of_box")
        assert len(ep["steps"]) == ep["n"]
        episodes += 1
    assert episodes == 40


def test_truncation_at_the_time_limit() -> None:
    env = Drone2dEnv(scenario="default")
    policy = metafly.Policy.load(Path(__file__).resolve().parents[2] / "policies" / "meta-default.json")
    obs, _ = env.reset(seed=1000)
    for t in range(500):
        obs, r, term, trunc, _ = env.step(policy.act(obs))
        if term or trunc:
            break
    assert (t, term, trunc) == (499, False, True)


def test_reset_is_deterministic_and_unseeded_resets_vary() -> None:
    env = Drone2dEnv()
    a, info_a = env.reset(seed=42)
    b, _ = env.reset(seed=42)
    assert bits(a) == bits(b) and info_a["seed"] == 42
    seeds = {env.reset()[1]["seed"] for _ in range(5)}
    assert len(seeds) == 5


def test_render_rgb_array() -> None:
    env = gymnasium.make("metafly/Drone2d-v0", render_mode="rgb_array")
    env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (800, 800, 3) and frame.dtype == np.uint8
    # The target (red) and the drone (dark) are drawn.
    assert np.any(np.all(frame == (220, 40, 40), axis=-1))
    assert np.any(np.all(frame == (40, 40, 40), axis=-1))
    env.step(np.zeros(2, np.float32))
    assert not np.array_equal(frame, env.render())
    assert Drone2dEnv().render() is None
    with pytest.raises(ValueError, match="render_mode"):
        Drone2dEnv(render_mode="human")


@pytest.mark.parametrize(
    "action, message",
    [
        (np.zeros(3, np.float32), "shape"),
        (np.zeros((1, 2), np.float32), "shape"),
        (np.zeros(2, np.int64), "dtype int64"),
        (np.array([np.nan, 0.0]), "finite"),
        (np.array([0.0, np.inf], np.float32), "finite"),
        ("left", "float array"),
        ([0.1], "shape"),
    ],
)
def test_bad_actions_raise_value_error(action, message: str) -> None:
    env = Drone2dEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)
    # The env is still usable afterwards.
    env.step([0.0, 0.0])


def test_step_outside_an_episode_raises_runtime_error() -> None:
    env = Drone2dEnv()
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    while True:
        _, _, term, trunc, _ = env.step(np.array([1.0, -1.0], np.float32))
        if term or trunc:
            break
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(2, np.float32))


def test_unknown_or_broken_scenario_raises_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="nowhere"):
        Drone2dEnv(scenario="nowhere")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[mdp]\nmax_steps = -3\n')
    with pytest.raises(ValueError, match="bad.toml"):
        Drone2dEnv(scenario=str(bad))
