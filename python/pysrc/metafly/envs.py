"""Gymnasium environments over metafly's bit-exact drone2d port.

Spaces are the original Drone-2d-custom-gym-env's: actions ``Box(-1, 1,
(2,), float32)`` (left/rear and right/front motor), observations ``Box(-1,
1, (8,))``. Observations are float64, because the env computes (and the
reference recorded) them in float64; declaring float64 keeps them bit-exact
and lets ``check_env`` accept them.

The original returns one ``done`` flag. Here it is split as Gymnasium wants:
``terminated`` when the episode failed (tilt, ground, out of the box; reward
-10, no bootstrap), ``truncated`` when it reached the scenario's step limit
without failing (``done and not terminated``). ``terminated or truncated``
is exactly the original ``done``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from metafly import _metafly

ENV_ID = "metafly/Drone2d-v0"

ActType = np.ndarray
ObsType = np.ndarray


def _obs_space() -> spaces.Box:
    return spaces.Box(low=-1.0, high=1.0, shape=(8,), dtype=np.float64)


def _act_space() -> spaces.Box:
    return spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)


def _episode_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31))


class Drone2dEnv(gymnasium.Env):
    """One drone2d env on a scenario (a shipped name or a ``.toml`` path).

    ``reset(seed=k)`` starts exactly the episode that Python's
    ``random.seed(k)`` gives the reference env (on the ``default``
    scenario), so recorded episodes replay bit for bit. ``reset()`` without
    a seed draws the episode seed from ``self.np_random``.

    Bad input raises: a wrong action shape or dtype, or NaN/inf actions,
    ``ValueError``; stepping before ``reset`` or after the episode ended,
    ``RuntimeError``; an unknown scenario, ``ValueError``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 60}

    def __init__(self, scenario: str = "default", render_mode: Optional[str] = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: supported is 'rgb_array'")
        self._core = _metafly.CoreEnv(scenario)
        self.scenario = self._core.scenario_name
        self.render_mode = render_mode
        self.observation_space = _obs_space()
        self.action_space = _act_space()
        self._step = self._core.step

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None
    ) -> tuple[ObsType, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None and seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        episode_seed = seed if seed is not None else _episode_seed(self.np_random)
        obs = self._core.reset(episode_seed)
        return obs, {"seed": episode_seed}

    def step(self, action: ActType) -> tuple[ObsType, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated = self._step(action)
        if terminated:
            return obs, reward, True, False, {"failure": self._core.failure}
        return obs, reward, False, truncated, {}

    @property
    def episode_seed(self) -> int:
        """The running episode's seed."""
        return self._core.seed

    def state(self) -> np.ndarray:
        """Body rows ``[x, y, θ, vx, vy, ω]`` (frame, left motor, right
        motor) in env units (px, y up)."""
        return self._core.state()

    def draws(self) -> dict[str, float]:
        """The episode's eight random draws (start, target, throw)."""
        return self._core.draws()

    def render(self) -> Optional[np.ndarray]:
        """An ``(H, W, 3)`` uint8 frame of the box: the drone's frame bar
        and motors, and the target."""
        if self.render_mode != "rgb_array":
            return None
        w, h = self._core.box_size
        return _draw(int(w), int(h), self._core.state(), self._core.target)


def _draw(w: int, h: int, rows: np.ndarray, target: tuple[float, float]) -> np.ndarray:
    img = np.full((h, w, 3), 245, dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    # Env y is up; image rows go down.
    tx, ty = target[0], h - target[1]
    img[(xx - tx) ** 2 + (yy - ty) ** 2 <= 10**2] = (220, 40, 40)
    (fx, fy, _, _, _, _), left, right = rows
    lx, ly, rx, ry = left[0], h - left[1], right[0], h - right[1]
    # The frame bar: points within 4 px of the segment between the motors.
    dx, dy = rx - lx, ry - ly
    length2 = max(dx * dx + dy * dy, 1e-9)
    t = np.clip(((xx - lx) * dx + (yy - ly) * dy) / length2, 0.0, 1.0)
    d2 = (xx - (lx + t * dx)) ** 2 + (yy - (ly + t * dy)) ** 2
    img[d2 <= 4**2] = (40, 40, 40)
    for mx, my in ((lx, ly), (rx, ry)):
        img[(np.abs(xx - mx) <= 8) & (np.abs(yy - my) <= 8)] = (40, 90, 200)
    img[(xx - fx) ** 2 + (yy - (h - fy)) ** 2 <= 5**2] = (250, 200, 0)
    return img


def _autoreset_mode(mode: Union[AutoresetMode, str]) -> AutoresetMode:
    if isinstance(mode, str):
        names = {m.name.lower(): m for m in AutoresetMode}
        m = names.get(mode.lower().replace("-", "_"))
        if m is None:
            m = AutoresetMode(mode)
    else:
        m = mode
    if m not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        raise ValueError(f"autoreset_mode {m}: supported are NEXT_STEP and SAME_STEP")
    return m


class Drone2dVectorEnv(VectorEnv):
    """``num_envs`` drone2d envs stepped together in Rust (metafly's
    ``VecEnv``), for ``gymnasium.make_vec(..., vectorization_mode=
    "vector_entry_point")``.

    * Autoreset: ``NEXT_STEP`` by default (Gymnasium's default since 1.0:
      the step that ends an episode returns its final observation, the next
      step of that env resets it, ignores its action and returns the new
      first observation with reward 0 and both flags false), or
      ``SAME_STEP`` (the ending step already returns the new episode's first
      observation; the final one is in ``infos["final_obs"]``).
    * Seeds: ``reset(seed=s)`` starts env ``j`` on episode seed ``s + j``;
      its ``k``-th later episode uses ``s + k·num_envs + j``.
    * Zero copy: ``step``/``reset`` return read-only numpy views of Rust
      buffers that the next ``step``/``reset`` overwrites in place (pass
      ``copy=True`` for fresh arrays each step).
    * The GIL is released while the envs step; ``threads`` > 1 spreads the
      envs over that many cores.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str = "default",
        autoreset_mode: Union[AutoresetMode, str] = AutoresetMode.NEXT_STEP,
        threads: int = 1,
        copy: bool = False,
        render_mode: Optional[str] = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError("Drone2dVectorEnv does not render; use Drone2dEnv")
        mode = _autoreset_mode(autoreset_mode)
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if threads < 1:
            raise ValueError(f"threads must be positive, got {threads}")
        core_mode = "next_step" if mode == AutoresetMode.NEXT_STEP else "same_step"
        self._core = _metafly.CoreVecEnv(scenario, int(num_envs), core_mode, int(threads))
        self.metadata = {"autoreset_mode": mode}
        self.autoreset_mode = mode
        self.num_envs = int(num_envs)
        self.scenario = scenario
        self.copy = copy
        self.single_observation_space = _obs_space()
        self.single_action_space = _act_space()
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self.render_mode = None
        self._obs = self._core.obs
        self._rewards = self._core.rewards
        self._terminated = self._core.terminated
        self._truncated = self._core.truncated
        self._seed_rng: Optional[np.random.Generator] = None

    def reset(
        self,
        *,
        seed: Optional[Union[int, Sequence[int]]] = None,
        options: Optional[dict[str, Any]] = None,
    ) -> tuple[ObsType, dict[str, Any]]:
        if seed is not None and not isinstance(seed, (int, np.integer)):
            seeds = list(seed)
            base = int(seeds[0])
            if seeds != list(range(base, base + self.num_envs)):
                raise ValueError(
                    "per-env seeds must be consecutive (s, s+1, ...): env j runs seed s + j"
                )
            seed = base
        if seed is not None:
            if seed < 0:
                raise ValueError(f"seed must be non-negative, got {seed}")
            self._seed_rng = np.random.default_rng(seed)
            base = int(seed)
        else:
            if self._seed_rng is None:
                self._seed_rng = np.random.default_rng()
            base = _episode_seed(self._seed_rng)
        self._core.reset(base)
        obs = self._obs.copy() if self.copy else self._obs
        return obs, {}

    def step(
        self, actions: ActType
    ) -> tuple[ObsType, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        any_done = self._core.step(actions)
        infos: dict[str, Any] = {}
        if any_done and self.autoreset_mode == AutoresetMode.SAME_STEP:
            done = self._terminated | self._truncated
            final = np.empty(self.num_envs, dtype=object)
            final_obs = self._core.final_obs
            for j in np.flatnonzero(done):
                final[j] = final_obs[j].copy()
            infos = {
                "final_obs": final,
                "_final_obs": done.copy(),
                "final_info": {},
                "_final_info": done.copy(),
            }
        if self.copy:
            return (
                self._obs.copy(),
                self._rewards.copy(),
                self._terminated.copy(),
                self._truncated.copy(),
                infos,
            )
        return self._obs, self._rewards, self._terminated, self._truncated, infos

    def episode_seed(self, j: int) -> int:
        """The seed of env ``j``'s running episode."""
        return self._core.episode_seed(j)
