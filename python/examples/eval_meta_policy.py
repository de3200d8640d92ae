"""Evaluate the shipped meta-policy (policies/meta.json) from Python.

    python python/examples/eval_meta_policy.py [--episodes 200]

Prints the same figures as `metafly eval --policy policies/meta.json
--json` (episodes 1000..1199 of the default scenario), then flies one
episode through the Gymnasium env with Policy.act and renders its last
frame to meta_last_frame.npy.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium
import numpy as np

import metafly

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--policy", default=str(ROOT / "policies" / "meta.json"))
    a = p.parse_args()
    policy = metafly.Policy.load(a.policy)
    summary = metafly.evaluate(policy, scenario="default", episodes=a.episodes, seed=1000)
    for key in ("episodes", "mean_return", "median_return", "failure_rate", "arrival_rate", "mean_final_distance_m"):
        print(f"{key:24} {summary[key]}")
    print(f"{'failed_seeds':24} {summary['failed_seeds']}")

    env = gymnasium.make("metafly/Drone2d-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=1000)
    ret, steps = 0.0, 0
    policy.reset()
    while True:
        obs, r, terminated, truncated, _ = env.step(policy.act(obs))
        if steps == 0:
            # The first step spans the throw and fall: not a control period.
            policy.history_break()
        ret += r
        steps += 1
        if terminated or truncated:
            break
    print(f"episode 1000 through gymnasium: return {ret:.1f} in {steps} steps ({'failed' if terminated else 'time limit'})")
    np.save("meta_last_frame.npy", env.render())


if __name__ == "__main__":
    main()
