"""Train Stable-Baselines3 PPO on metafly/Drone2d-v0, unchanged.

    pip install "stable-baselines3>=2.3"       # pulls in torch (large)
    python python/examples/train_sb3_ppo.py --steps 1000000

Not run in CI: it needs torch. The env is the registered Gymnasium env as
is (SB3 wraps it in its own DummyVecEnv); metafly's fast vector env is for
Gymnasium-vector learners (CleanRL style) and is not needed here. The
trained agent is scored on the reporting episodes 1000..1199 with the same
seeds `metafly eval` uses.
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np

import metafly  # noqa: F401  (registers metafly/Drone2d-v0)


def main() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--out", default="sb3_ppo_drone2d")
    a = p.parse_args()
    venv = make_vec_env("metafly/Drone2d-v0", n_envs=a.envs, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=1024, batch_size=256, verbose=1, seed=0)
    model.learn(total_timesteps=a.steps)
    model.save(a.out)

    env = gymnasium.make("metafly/Drone2d-v0")
    returns, failures = [], 0
    for seed in range(1000, 1200):
        obs, _ = env.reset(seed=seed)
        ret = 0.0
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, terminated, truncated, _ = env.step(action.astype(np.float32))
            ret += r
            if terminated or truncated:
                failures += int(terminated)
                break
        returns.append(ret)
    print(f"SB3 PPO after {a.steps} steps: mean return {np.mean(returns):.1f}, failure rate {failures / 200:.3f} (seeds 1000-1199)")


if __name__ == "__main__":
    main()
