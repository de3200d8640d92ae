"""metafly for Python: the bit-exact drone2d simulator as Gymnasium envs,
metafly's flight policies and evaluation, and experiment runs for sweeps.

The heavy lifting is the Rust library (``metafly._metafly``, built with PyO3
and maturin); this package adds the Gymnasium classes and the Ray sweep.

* :class:`Drone2dEnv` (``gymnasium.make("metafly/Drone2d-v0")``) — one env.
* :class:`Drone2dVectorEnv` (``gymnasium.make_vec("metafly/Drone2d-v0",
  num_envs=N, vectorization_mode="vector_entry_point")``) — many envs stepped
  together in Rust, zero-copy numpy results, GIL released while stepping.
* :class:`Policy` and :func:`evaluate` — policy files and ``metafly eval``.
* ``python -m metafly.sweep EXPERIMENT`` — experiment runs as Ray tasks.
* ``python -m metafly.bench`` — steps/s figures.
"""

from __future__ import annotations

import gymnasium

from metafly import _metafly
from metafly.envs import ENV_ID, Drone2dEnv, Drone2dVectorEnv
from metafly.policy import Policy, evaluate

__all__ = [
    "ENV_ID",
    "SCENARIOS",
    "Drone2dEnv",
    "Drone2dVectorEnv",
    "Policy",
    "evaluate",
]

#: Names of the shipped scenario files (``sitl/scenarios/*.toml``).
SCENARIOS: tuple[str, ...] = tuple(_metafly.scenario_names())

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="metafly.envs:Drone2dEnv",
        vector_entry_point="metafly.envs:Drone2dVectorEnv",
    )
