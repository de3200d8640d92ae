"""Drone2dVectorEnv: make_vec, Gymnasium's autoreset modes against single
envs bit for bit, zero-copy results, threads, bad input."""

from __future__ import annotations

import threading

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from metafly import Drone2dEnv, Drone2dVectorEnv


def bits(a) -> list:
    return np.asarray(a, dtype=np.float64).view(np.uint64).tolist()


def make(n: int, **kw) -> Drone2dVectorEnv:
    env = gymnasium.make_vec(
        "metafly/Drone2d-v0", num_envs=n, vectorization_mode="vector_entry_point", **kw
    )
    assert isinstance(env, Drone2dVectorEnv)
    return env


def test_make_vec_returns_the_rust_vector_env() -> None:
    env = make(5, scenario="windy")
    assert env.num_envs == 5
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.single_action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.action_space.shape == (5, 2) and env.observation_space.shape == (5, 8)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)


def _random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)


@pytest.mark.parametrize("scenario", ["default", "randomized"])
def test_next_step_autoreset_equals_single_envs(scenario: str) -> None:
    """Env j of n runs the single-env episodes of seeds s+j, s+n+j, ...; the
    step after an episode end returns the reset observation with reward 0,
    both flags false, and ignores the action (Gymnasium's NEXT_STEP)."""
    n, base = 11, 500
    venv = make(n, scenario=scenario)
    singles = [Drone2dEnv(scenario=scenario) for _ in range(n)]
    obs, _ = venv.reset(seed=base)
    episode = [0] * n
    for j, e in enumerate(singles):
        o, _ = e.reset(seed=base + j)
        assert bits(obs[j]) == bits(o)
    pending = [False] * n
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(400):
        acts = _random_actions(rng, n)
        obs, rew, term, trunc, _ = venv.step(acts)
        for j, e in enumerate(singles):
            if pending[j]:
                episode[j] += 1
                o, _ = e.reset(seed=base + episode[j] * n + j)
                assert bits(obs[j]) == bits(o)
                assert rew[j] == 0.0 and not term[j] and not trunc[j]
                assert venv.episode_seed(j) == base + episode[j] * n + j
                pending[j] = False
                continue
            o, r, t, tr, _ = e.step(acts[j])
            assert bits(obs[j]) == bits(o) and bits([rew[j]]) == bits([r])
            assert (term[j], trunc[j]) == (t, tr)
            if t or tr:
                pending[j] = True
                ends += 1
    assert ends > 2 * n


def test_same_step_autoreset_reports_final_obs() -> None:
    n, base = 6, 80
    venv = make(n, autoreset_mode=AutoresetMode.SAME_STEP)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    singles = [Drone2dEnv() for _ in range(n)]
    venv.reset(seed=base)
    episode = [0] * n
    for j, e in enumerate(singles):
        e.reset(seed=base + j)
    rng = np.random.default_rng(1)
    ends = 0
    for _ in range(300):
        acts = _random_actions(rng, n)
        obs, rew, term, trunc, info = venv.step(acts)
        for j, e in enumerate(singles):
            o, r, t, tr, _ = e.step(acts[j])
            assert (term[j], trunc[j]) == (t, tr) and bits([rew[j]]) == bits([r])
            if t or tr:
                ends += 1
                assert info["_final_obs"][j]
                assert bits(info["final_obs"][j]) == bits(o)
                episode[j] += 1
                o, _ = e.reset(seed=base + episode[j] * n + j)
            elif "_final_obs" in info:
                assert not info["_final_obs"][j]
            assert bits(obs[j]) == bits(o)
    assert ends > n


def test_results_are_zero_copy_views_unless_copy_is_asked() -> None:
    venv = make(4)
    obs0, _ = venv.reset(seed=1)
    obs1, rew1, term1, trunc1, _ = venv.step(np.zeros((4, 2), np.float32))
    # The same Rust buffers every step, read-only for Python.
    assert np.shares_memory(obs0, obs1)
    for a in (obs1, rew1, term1, trunc1):
        assert not a.flags.writeable and not a.flags.owndata
    with pytest.raises(ValueError):
        obs1[0, 0] = 2.0
    keep = obs1.copy()
    obs2, *_ = venv.step(np.full((4, 2), 0.5, np.float32))
    assert not np.array_equal(keep, obs2)
    copying = make(4, copy=True)
    a, _ = copying.reset(seed=1)
    b, *_ = copying.step(np.zeros((4, 2), np.float32))
    assert not np.shares_memory(a, b) and a.flags.writeable


def test_threads_and_concurrent_python_threads_agree() -> None:
    """Results do not depend on the env threads, and two Python threads
    stepping their own vector envs at once (the GIL is released while
    stepping) get the results they get alone."""

    def run(threads: int) -> list:
        venv = make(37, threads=threads)
        venv.reset(seed=9)
        rng = np.random.default_rng(2)
        out = []
        for _ in range(120):
            obs, rew, *_ = venv.step(_random_actions(rng, 37))
            out += bits(obs.ravel()) + bits(rew)
        return out

    alone = run(1)
    assert run(2) == alone
    results: list = [None, None]

    def worker(k: int) -> None:
        results[k] = run(1 + k)

    ts = [threading.Thread(target=worker, args=(k,)) for k in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert results[0] == alone and results[1] == alone


@pytest.mark.parametrize(
    "actions, message",
    [
        (np.zeros((3, 2), np.float32), r"shape \(4, 2\)"),
        (np.zeros(8, np.float32), r"shape \(4, 2\)"),
        (np.zeros((4, 2), np.int32), "dtype int32"),
        (np.array([[0.0, 0.0]] * 3 + [[np.nan, 0.0]]), "env 3"),
        ([[0.0, 0.0]] * 4, "numpy float array"),
    ],
)
def test_bad_actions_raise_value_error(actions, message: str) -> None:
    venv = make(4)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        venv.step(actions)
    venv.step(np.zeros((4, 2), np.float32))


def test_bad_construction_and_order() -> None:
    with pytest.raises(ValueError, match="nowhere"):
        make(2, scenario="nowhere")
    with pytest.raises(ValueError, match="num_envs"):
        Drone2dVectorEnv(num_envs=0)
    with pytest.raises(ValueError):
        Drone2dVectorEnv(num_envs=2, autoreset_mode=AutoresetMode.DISABLED)
    with pytest.raises(RuntimeError, match="before reset"):
        Drone2dVectorEnv(num_envs=2).step(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="consecutive"):
        Drone2dVectorEnv(num_envs=2).reset(seed=[1, 5])
