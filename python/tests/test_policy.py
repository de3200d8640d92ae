"""Policy.load / act and evaluate against `metafly eval --json`."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

import metafly
from metafly import Drone2dEnv, Policy


def test_act_single_and_batched_agree(root: Path) -> None:
    p = Policy.load(root / "policies" / "meta-default.json")
    env = Drone2dEnv()
    rows = []
    obs, _ = env.reset(seed=1000)
    for _ in range(50):
        rows.append(obs)
        a = p.act(obs)
        assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        obs, *_ = env.step(a)
    batch = p.act(np.stack(rows))
    assert batch.shape == (50, 2)
    assert np.array_equal(batch, np.stack([p.act(o) for o in rows]))
    with pytest.raises(ValueError, match="shape"):
        p.act(np.zeros(7))
    with pytest.raises(ValueError, match="not finite"):
        p.act(np.full((2, 8), np.nan))


LABEL_KEYS = (
    "excess_failure_rate",
    "excess_failures",
    "labelled_episodes",
    "survivable_episodes",
    "unsurvivable_seeds",
    "label_bugs",
    "labels_file",
)


def _cli(metafly_bin: Path, root: Path, *args: str) -> dict:
    out = subprocess.run(
        [str(metafly_bin), "eval", "--json", *args],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout)


@pytest.mark.parametrize(
    "policy, scenario, episodes, seed",
    [
        ("policies/meta.json", "sitl/scenarios/default.toml", 40, 1000),
        ("policies/expert.json", "windy", 15, 77),
        ("auto", "heavy", 5, 1000),
        ("auto-nominal", "heavy", 5, 1000),
    ],
)
def test_evaluate_equals_the_cli(metafly_bin: Path, root: Path, policy: str, scenario: str, episodes: int, seed: int) -> None:
    want = _cli(metafly_bin, root, "--policy", policy, "--scenario", scenario, "--episodes", str(episodes), "--seed", str(seed))
    path = policy if policy.startswith("auto") else str(root / policy)
    scen = scenario if "/" not in scenario else str(root / scenario)
    results = root / "docs" / "results"
    got = metafly.evaluate(path, scenario=scen, episodes=episodes, seed=seed, results_dir=results)
    for key in ("policy", "scenario"):
        got.pop(key), want.pop(key)
    # Both read docs/results/recoverable_<scenario>.csv: the CLI relative to
    # the repository root it runs in, Python from the path given.
    for d in (got, want):
        if d["labels_file"] is not None:
            d["labels_file"] = Path(d["labels_file"]).name
    assert all(key in got for key in LABEL_KEYS)
    assert got == want
    if not policy.startswith("auto"):
        loaded = metafly.evaluate(Policy.load(path), scenario=scen, episodes=episodes, seed=seed, results_dir=results)
        loaded.pop("policy"), loaded.pop("scenario")
        loaded["labels_file"] = loaded["labels_file"] and Path(loaded["labels_file"]).name
        assert loaded == want


def test_evaluate_reports_excess_failures_against_given_labels(root: Path, tmp_path: Path) -> None:
    labels = root / "docs" / "results" / "recoverable_heavy.csv"
    got = metafly.evaluate(str(root / "policies" / "meta.json"), scenario="heavy", episodes=200, seed=1000, labels=labels)
    assert got["labels_file"] == str(labels)
    assert got["labelled_episodes"] == 200
    assert got["label_bugs"] == []
    unsurvivable = len(got["unsurvivable_seeds"])
    assert unsurvivable > 0
    # failure rate = excess + the unsurvivable share when each of those fails.
    failed = round(got["failure_rate"] * 200)
    assert got["excess_failures"] == failed - unsurvivable
    assert got["excess_failure_rate"] == pytest.approx(got["excess_failures"] / 200)
    with pytest.warns(UserWarning, match="no recoverability labels"):
        none = metafly.evaluate("auto", scenario="heavy", episodes=2, results_dir=tmp_path)
    assert all(none[key] is None for key in LABEL_KEYS)
    with pytest.raises(ValueError, match="labels scenario"):
        metafly.evaluate("auto", scenario="windy", episodes=2, labels=labels)


def test_bad_policy_files_raise_value_error(tmp_path: Path, root: Path) -> None:
    with pytest.raises(ValueError, match="missing.json: No such file or directory"):
        Policy.load(tmp_path / "missing.json")
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_bytes(b'{"format": "metafly-policy/1", "actor": [1, 2')
    with pytest.raises(ValueError, match="corrupt.json"):
        Policy.load(corrupt)
    text = (root / "policies" / "meta-default.json").read_text()
    wrong = tmp_path / "wrong.json"
    wrong.write_text(text.replace("metafly-policy/1", "metafly-policy/9", 1))
    with pytest.raises(ValueError, match="wrong.json"):
        Policy.load(wrong)
    with pytest.raises(ValueError, match="corrupt.json"):
        metafly.evaluate(str(corrupt), episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        metafly.evaluate("auto", episodes=0)


def test_a_history_policy_keeps_its_past_and_refuses_batches(root: Path) -> None:
    path = root / "tests" / "fixtures" / "history-h8.json"
    p = Policy.load(path)
    assert p.history == 8
    assert Policy.load(root / "policies" / "meta-default.json").history == 0
    assert Policy.load(root / "policies" / "meta.json").history == 8
    env = Drone2dEnv(scenario="laggy")
    obs, _ = env.reset(seed=1003)
    first = [p.act(obs)]
    for _ in range(20):
        obs, _, terminated, truncated, _ = env.step(first[-1])
        assert not (terminated or truncated)
        first.append(p.act(obs))
    # After reset() the same flight replays exactly: the history is the policy's.
    p.reset()
    obs, _ = env.reset(seed=1003)
    again = [p.act(obs)]
    for _ in range(20):
        obs, *_ = env.step(again[-1])
        again.append(p.act(obs))
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    # history_break() forgets the past as reset() does: the next action is
    # a fresh policy's on the same observation, and differs from flying on.
    fresh = Policy.load(path)
    p.history_break()
    assert np.array_equal(p.act(obs), fresh.act(obs))
    with pytest.raises(ValueError, match="history of 8 past steps"):
        p.act(np.zeros((3, 8)))


def test_a_guarded_file_flies_guarded_as_the_cli_flies_it(metafly_bin: Path, root: Path, tmp_path: Path) -> None:
    doc = json.loads((root / "policies" / "meta.json").read_text())
    doc["guard"] = {
        "dynamics": {"mass_scale": 1.3, "inertia_scale": 1.3, "motor_gain": [1.0, 1.0], "motor_lag_s": 0.0, "wind": [0.0, 0.0]},
        "source": "the heavy scenario's dynamics, written by test_policy.py",
    }
    path = tmp_path / "guarded.json"
    path.write_text(json.dumps(doc))
    p = Policy.load(path)
    assert p.guarded and not Policy.load(root / "policies" / "meta.json").guarded
    # Seed 1009 of heavy: the meta-policy crashes alone, survives guarded.
    want = _cli(metafly_bin, root, "--policy", str(path), "--scenario", "heavy", "--episodes", "3", "--seed", "1009")
    got = metafly.evaluate(str(path), scenario="heavy", episodes=3, seed=1009, results_dir=root / "docs" / "results")
    assert got["guard"] == want["guard"] == "policy file"
    assert got["failed_seeds"] == want["failed_seeds"] == []
    assert got["mean_return"] == want["mean_return"]
    with pytest.raises(ValueError, match="guarded"):
        p.act(np.zeros((3, 8)))
