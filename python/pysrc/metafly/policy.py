"""metafly's flight policies and deterministic evaluation from Python.

:meth:`Policy.load` reads a ``metafly-policy/1`` file (``policies/*.json``):
the frozen observation normaliser and the actor network, flown
deterministically (``clip(mean, -1, 1)``), exactly as the companion flies it.
:func:`evaluate` is ``metafly eval --json``: the same episodes, the same
numbers.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any, Optional, Union

import numpy as np

from metafly import _metafly

PathLike = Union[str, "os.PathLike[str]"]


class Policy:
    """A deterministic policy loaded from a policy file."""

    def __init__(self, core: Any) -> None:
        self._core = core

    @classmethod
    def load(cls, path: PathLike) -> "Policy":
        """Loads ``path``; a missing, corrupt or incompatible file raises
        ``ValueError`` naming the file and the problem."""
        return cls(_metafly.CorePolicy(os.fspath(path)))

    @property
    def path(self) -> str:
        """The file the policy was loaded from."""
        return self._core.path

    @property
    def history(self) -> int:
        """Past steps the policy reads (0: memoryless, ``metafly-policy/1``)."""
        return self._core.history

    @property
    def guarded(self) -> bool:
        """Whether AUTO's recovery planner on the file's vehicle model flies
        the recoveries (a file ``metafly adapt`` guarded); such a policy acts
        one observation per step and refuses batches."""
        return self._core.guarded

    def reset(self) -> None:
        """Forgets the history; call it at each episode start."""
        self._core.reset()

    def history_break(self) -> None:
        """Forgets the history after an episode's first step, which spans the
        throw and the motor-off fall (as ``metafly eval`` and the companion
        do); nothing for a memoryless policy."""
        self._core.history_break()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for one observation ``(8,)`` → ``(2,)`` float32, or for
        a batch ``(n, 8)`` → ``(n, 2)``. Observations must be finite. A
        policy with a history (``history > 0``) keeps what it saw and did,
        one call per control step, and refuses batches."""
        a = np.asarray(obs, dtype=np.float64)
        if a.ndim == 1:
            return self._core.act_one(a)
        if a.ndim == 2:
            return self._core.act_batch(np.ascontiguousarray(a))
        raise ValueError(f"observations must have shape (8,) or (n, 8), got {a.shape}")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.act(obs)

    def __repr__(self) -> str:
        return f"Policy.load({self.path!r})"


def evaluate(
    policy: Union[Policy, PathLike],
    scenario: str = "default",
    episodes: int = 200,
    seed: int = 1000,
    labels: Optional[PathLike] = None,
    results_dir: PathLike = "docs/results",
) -> dict[str, Any]:
    """Deterministic evaluation of ``policy`` (a :class:`Policy`, a policy
    file path, ``"auto"`` for the model-based AUTO controller on each
    episode's true dynamics, or ``"auto-nominal"`` for AUTO planning with
    the nominal dynamics) on
    episodes ``seed, seed+1, ...`` of ``scenario`` (shipped name or
    ``.toml`` path; ``"default"`` is the compiled-in copy of
    ``sitl/scenarios/default.toml``, the CLI's default). Returns the object ``metafly eval --json`` prints:
    ``episodes, mean_return, median_return, std_return, failure_rate,
    mean_length, arrival_rate, mean_final_distance_m, first_seed,
    failed_seeds, policy, scenario`` and the recoverability fields
    ``labels_file, excess_failure_rate, excess_failures, labelled_episodes,
    survivable_episodes, unsurvivable_seeds, label_bugs``
    (docs/recoverability.md): measured against ``labels`` (a labels CSV),
    else against ``results_dir/recoverable_<scenario>.csv`` when it exists,
    else all null. What ``metafly eval`` prints as notes (no labels,
    unlabelled seeds, a label bug) comes as a ``UserWarning``."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    where = dict(
        labels=None if labels is None else os.fspath(labels),
        results_dir=os.fspath(results_dir),
    )
    if isinstance(policy, Policy):
        text = _metafly.evaluate_json(policy.path, scenario, episodes, seed, policy._core, **where)
    else:
        text = _metafly.evaluate_json(os.fspath(policy), scenario, episodes, seed, **where)
    result: dict[str, Any] = json.loads(text)
    for note in result.pop("_notes"):
        warnings.warn(note, UserWarning, stacklevel=2)
    return result
