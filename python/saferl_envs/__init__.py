"""saferl's rapier tasks as Gymnasium environments.

Importing the package registers every task saferl knows under
``saferl/<Name>-v0`` (``inverted-pendulum`` is ``saferl/InvertedPendulum-v0``,
``point-goal1`` is ``saferl/PointGoal1-v0``)::

    import gymnasium as gym
    import saferl_envs

    env = gym.make("saferl/PointGoal1-v0", render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    info["cost"]                                   # the constraint cost

    envs = gym.make_vec("saferl/Hopper-v0", num_envs=8)   # one Rust call a step

    safe = saferl_envs.make_safe("SafetyPointGoal1-v0")   # Safety-Gymnasium's API
    obs, reward, cost, terminated, truncated, info = safe.step(action)

The environments are saferl's own (``saferl-envs``, the crate the Rust
actors step): the same seed gives the same trajectory, bit for bit, from
Rust and from Python. Truncation at the horizon is part of each task.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native

try:
    __version__ = version("saferl-envs")
except PackageNotFoundError:  # imported from a source tree
    __version__ = "unknown"

__all__ = [
    "SaferlEnv",
    "SaferlVectorEnv",
    "SafeEnv",
    "SafeVectorEnv",
    "env_id",
    "make_safe",
    "names",
    "ENV_IDS",
]


def names() -> list[str]:
    """saferl's names of its tasks, in the order `saferl envs` lists them."""
    return [name for name, _ in _native.registry()]


def env_id(name: str) -> str:
    """The Gymnasium id of a saferl task: ``point-goal1`` -> ``saferl/PointGoal1-v0``."""
    return "saferl/" + "".join(p[:1].upper() + p[1:] for p in name.split("-")) + "-v0"


#: Gymnasium id -> saferl name, for every registered task.
ENV_IDS = {env_id(name): name for name in names()}

#: Safety-Gymnasium's ids of the safety tasks (``SafetyPointGoal1-v0``), for make_safe.
SAFETY_GYMNASIUM_IDS = {
    "Safety" + env_id(name)[len("saferl/"):]: name
    for name, summary in _native.registry()
    if summary.startswith("Safety Gym ")
}


def _task(env: str) -> str:
    """A saferl name from a saferl name, a Gymnasium id or a Safety-Gymnasium id."""
    for table in (ENV_IDS, SAFETY_GYMNASIUM_IDS):
        if env in table:
            return table[env]
    if env in ENV_IDS.values():
        return env
    raise gym.error.UnregisteredEnv(
        f"unknown saferl task {env!r}; known: {', '.join(ENV_IDS)} "
        f"(or saferl's names {', '.join(ENV_IDS.values())})"
    )


def _boxes(native):
    obs = spaces.Box(native.obs_low, native.obs_high, dtype=np.float32)
    act = spaces.Box(native.act_low, native.act_high, dtype=np.float32)
    return obs, act


def _metadata(native) -> dict[str, Any]:
    dt = native.control_dt
    return {
        "render_modes": ["rgb_array"],
        # Real time where the task has a clock (the point-mass and didactic
        # tasks have none: 10 frames a second).
        "render_fps": round(1.0 / dt) if dt else 10,
    }


class _RustSeeding:
    """Gymnasium's seeding for a task whose generator lives in Rust: a seed
    reseeds it, None goes on with it, and the very first reset without a
    seed draws one from Gymnasium's entropy-seeded `np_random`."""

    _seeded = False

    def _rust_seed(self, seed: Optional[int]) -> Optional[int]:
        if seed is None and not self._seeded:
            seed = int(self.np_random.integers(0, 2**63))
        self._seeded = True
        return seed


class SaferlEnv(_RustSeeding, gym.Env):
    """One saferl task as a Gymnasium environment.

    ``info["cost"]`` is the step's constraint cost (0.0 for tasks without one).
    ``reset(seed=s)`` reseeds the task's own generator; ``reset()`` goes on
    with it (the first one, unseeded, draws a seed from entropy).
    """

    # What gym.make reads before making one; each instance adds its fps.
    metadata = {"render_modes": ["rgb_array"], "render_fps": None}

    def __init__(self, name: str, render_mode: Optional[str] = None, width: int = 480, height: int = 360):
        self._env = _native.Env(_task(name))
        self.observation_space, self.action_space = _boxes(self._env)
        self.metadata = _metadata(self._env)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.horizon = self._env.horizon
        self.has_cost = self._env.has_cost

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        return self._env.reset(self._rust_seed(seed)), {}

    def step(self, action):
        action = np.ascontiguousarray(action, dtype=np.float32).reshape(self.action_space.shape)
        obs, reward, cost, terminated, truncated = self._env.step(action)
        return obs, float(reward), terminated, truncated, {"cost": float(cost)}

    def render(self):
        if self.render_mode == "rgb_array":
            return self._env.render(self.width, self.height)
        return None


class SaferlVectorEnv(_RustSeeding, VectorEnv):
    """``num_envs`` copies of a saferl task stepped in one Rust call, the GIL
    released meanwhile.

    Copies reset themselves in the step that ends their episode
    (``AutoresetMode.SAME_STEP``): the observation returned is the new
    episode's first; the last one is ``infos["final_obs"][i]`` (masked by
    ``infos["_final_obs"]``). ``infos["cost"]`` holds every copy's cost of
    this step. One seed seeds the vector: episode k of seed s starts from a
    seed keyed by (s, k).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": None, "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        name: str,
        num_envs: int = 1,
        render_mode: Optional[str] = None,
        width: int = 480,
        height: int = 360,
    ):
        task = _task(name)
        single = _native.Env(task)
        if num_envs < 1:
            raise ValueError(f"num_envs {num_envs}: at least 1")
        self.num_envs = int(num_envs)
        self._vec = _native.VecEnv(task, self.num_envs, 0)
        self.single_observation_space, self.single_action_space = _boxes(single)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**_metadata(single), "autoreset_mode": AutoresetMode.SAME_STEP}
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self._act_shape = (self.num_envs,) + self.single_action_space.shape

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise ValueError(
                f"seed {seed!r}: one integer seeds the whole vector (episode k of seed s starts from a seed keyed by (s, k))"
            )
        super().reset(seed=seed)
        return self._vec.reset(self._rust_seed(seed)), {}

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(self._act_shape)
        obs, rewards, costs, terminated, truncated, final_obs = self._vec.step(actions)
        infos: dict[str, Any] = {"cost": costs, "_cost": np.ones(self.num_envs, dtype=bool)}
        ended = terminated | truncated
        if ended.any():
            finals = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                finals[i] = final_obs[i]
            infos["final_obs"], infos["_final_obs"] = finals, ended
            infos["final_info"] = {"cost": np.where(ended, costs, 0.0).astype(np.float32), "_cost": ended}
            infos["_final_info"] = ended
        return obs, rewards, terminated, truncated, infos

    def render(self):
        if self.render_mode == "rgb_array":
            return tuple(self._vec.render(i, self.width, self.height) for i in range(self.num_envs))
        return None


class SafeEnv(gym.Wrapper):
    """Safety-Gymnasium's API over a saferl task: ``step`` returns
    (obs, reward, cost, terminated, truncated, info)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, info["cost"], terminated, truncated, info


class SafeVectorEnv(gym.vector.VectorWrapper):
    """Safety-Gymnasium's vector API: ``step`` returns
    (obs, rewards, costs, terminated, truncated, infos)."""

    def step(self, actions):
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        return obs, rewards, infos["cost"], terminated, truncated, infos


def make_safe(env: str, num_envs: Optional[int] = None, **kwargs):
    """A task with Safety-Gymnasium's six-tuple ``step``, so that code written
    for ``safety_gymnasium.make`` runs unchanged. ``env``: a saferl id
    (``saferl/PointGoal1-v0``), Safety-Gymnasium's (``SafetyPointGoal1-v0``)
    or saferl's name (``point-goal1``); with ``num_envs``, the vectorised env."""
    gid = env_id(_task(env))
    if num_envs is None:
        return SafeEnv(gym.make(gid, **kwargs))
    return SafeVectorEnv(gym.make_vec(gid, num_envs=num_envs, **kwargs))


def _register() -> None:
    for gid, name in ENV_IDS.items():
        if gid in gym.registry:
            continue
        gym.register(
            id=gid,
            entry_point=SaferlEnv,
            vector_entry_point=SaferlVectorEnv,
            kwargs={"name": name},
        )


_register()
