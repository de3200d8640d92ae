"""``python -m metafly.bench``: env steps per second from Python.

Prints, measured in the same run on this machine:

* ``Drone2dVectorEnv`` (metafly's Rust ``VecEnv``, one thread) with 256
  envs, through ``gymnasium.make_vec(..., vectorization_mode=
  "vector_entry_point")``;
* Gymnasium's ``SyncVectorEnv`` over 256 single ``Drone2dEnv``;
* one ``Drone2dEnv.step`` call, in µs;

beside the original pymunk env's figure (about 20,000 steps/s on this kind
of machine, measured for docs/sim.md; the pymunk env is not installed here,
so that figure is quoted, not re-measured). Actions are fixed pseudo-random
values in [-1, 1]; episodes auto-reset (resets included in the figures).
Every figure is given twice: by wall clock and by this process's CPU time
(``time.process_time``), which does not count time the OS gave to other
processes and so stays meaningful on a loaded machine. Figures are printed
only: timings depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

import metafly  # noqa: F401  (registers metafly/Drone2d-v0)
from metafly.envs import ENV_ID, Drone2dEnv

PYMUNK_STEPS_PER_S = 20_000


def _actions(n: int, k: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, size=(n, 2)).astype(np.float32) for _ in range(k)]


def _clocks() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _rate(env: gymnasium.vector.VectorEnv, num_envs: int, acts: list, seconds: float) -> tuple[float, float]:
    """(wall, CPU) env steps per second of ``env`` stepping ``acts``."""
    env.reset(seed=1000)
    steps = 0
    w0, c0 = _clocks()
    while time.perf_counter() - w0 < seconds:
        for a in acts:
            env.step(a)
        steps += len(acts)
    w1, c1 = _clocks()
    env.close()
    return steps * num_envs / (w1 - w0), steps * num_envs / (c1 - c0)


def bench_vector(num_envs: int, seconds: float) -> tuple[float, float]:
    env = gymnasium.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point")
    return _rate(env, num_envs, _actions(num_envs, 64), seconds)


def bench_sync(num_envs: int, seconds: float) -> tuple[float, float]:
    env = gymnasium.vector.SyncVectorEnv([lambda: Drone2dEnv() for _ in range(num_envs)])
    return _rate(env, num_envs, _actions(num_envs, 16), seconds)


def bench_single(seconds: float) -> tuple[float, float]:
    """(wall, CPU) µs per ``Drone2dEnv.step`` call (resets excluded)."""
    env = Drone2dEnv()
    acts = list(_actions(1, 256)[k][0] for k in range(256))
    env.reset(seed=1)
    step = env.step
    calls, wall, cpu, seed = 0, 0.0, 0.0, 1
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        w0, c0 = _clocks()
        n = 0
        for a in acts:
            _, _, term, trunc, _ = step(a)
            n += 1
            if term or trunc:
                break
        w1, c1 = _clocks()
        wall += w1 - w0
        cpu += c1 - c0
        calls += n
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
    return wall / calls * 1e6, cpu / calls * 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m metafly.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--seconds", type=float, default=3.0, help="per measurement")
    a = p.parse_args(argv)
    vec = bench_vector(a.num_envs, a.seconds)
    sync = bench_sync(a.num_envs, a.seconds)
    single = bench_single(a.seconds)
    n = a.num_envs
    print(f"| env ({n} envs, one core) | env steps/s (wall) | env steps/s (CPU time) | vs pymunk env (wall) |")
    print("| --- | --- | --- | --- |")
    print(
        f"| metafly Drone2dVectorEnv (make_vec vector_entry_point) | {vec[0]:,.0f} | {vec[1]:,.0f} "
        f"| {vec[0] / PYMUNK_STEPS_PER_S:.0f}x |"
    )
    print(
        f"| gymnasium SyncVectorEnv over {n} Drone2dEnv | {sync[0]:,.0f} | {sync[1]:,.0f} "
        f"| {sync[0] / PYMUNK_STEPS_PER_S:.1f}x |"
    )
    print(f"| original pymunk env (docs/sim.md, not re-measured) | ~{PYMUNK_STEPS_PER_S:,} | | 1x |")
    print(f"VectorEnv / SyncVectorEnv: {vec[0] / sync[0]:.1f}x (wall)")
    print(f"single Drone2dEnv.step: {single[0]:.2f} us per call (wall), {single[1]:.2f} us (CPU time)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
