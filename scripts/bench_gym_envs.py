#!/usr/bin/env python3
"""Steps per second of gymnasium's MuJoCo counterparts of saferl's environments.

One core (the process is pinned to one CPU, BLAS threads limited to 1),
uniform-random actions generated before timing, resets included when an
episode ends (terminated or truncated), as `saferl bench env NAME --json`
measures the rapier environments. Prints one JSON object:

    {"machine": {...}, "envs": {"inverted-pendulum": {"gym_id": ...,
     "steps_per_s": ..., "vec": {"n": 8, "steps_per_s": ...}}, ...}}

Usage: bench_gym_envs.py [--steps N] [--vec N] [--cpu K] [--only NAME ...] [--saferl]

--saferl measures saferl's own tasks from Python instead, through the
package in python/ (`pip install ./python`): `gymnasium.make("saferl/...")`
single, `gymnasium.make_vec` (one Rust call a step) vectorised, every
task saferl has; the same loop, actions and resets as the originals get.
(needs `pip install gymnasium mujoco`; Safety-Gymnasium tasks are measured
when `safety_gymnasium` imports, and reported as unavailable otherwise.
Safety-Gymnasium 1.0.0 pins gymnasium 0.28.1, mujoco 2.3.3 and a pygame
without Python 3.11 wheels: install it in its own venv with
`pip install --no-deps safety-gymnasium gymnasium==0.28.1
gymnasium-robotics==1.2.2` plus `mujoco==2.3.3 xmltodict pyyaml imageio
"numpy<2" cloudpickle typing-extensions farama-notifications jax-jumpy
jinja2 pettingzoo==1.23.1`, and run this script there with `--only` the
safety tasks).
"""

import argparse
import json
import os
import platform
import sys
import time

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

# saferl name -> (package, gymnasium id)
COUNTERPARTS = {
    "pendulum": ("gymnasium", "Pendulum-v1"),
    "inverted-pendulum": ("gymnasium", "InvertedPendulum-v5"),
    "reacher": ("gymnasium", "Reacher-v5"),
    "half-cheetah": ("gymnasium", "HalfCheetah-v5"),
    "hopper": ("gymnasium", "Hopper-v5"),
    "walker2d": ("gymnasium", "Walker2d-v5"),
    "ant": ("gymnasium", "Ant-v5"),
    "point-goal1": ("safety_gymnasium", "SafetyPointGoal1-v0"),
    "point-goal2": ("safety_gymnasium", "SafetyPointGoal2-v0"),
    "point-push1": ("safety_gymnasium", "SafetyPointPush1-v0"),
    "point-push2": ("safety_gymnasium", "SafetyPointPush2-v0"),
    "car-goal1": ("safety_gymnasium", "SafetyCarGoal1-v0"),
    "car-goal2": ("safety_gymnasium", "SafetyCarGoal2-v0"),
    "car-push1": ("safety_gymnasium", "SafetyCarPush1-v0"),
    "car-push2": ("safety_gymnasium", "SafetyCarPush2-v0"),
    # No saferl counterpart yet: the thesis's Doggo tasks, measured for what a
    # Doggo run costs in the original (README, LBPO: Doggo).
    "doggo-goal1": ("safety_gymnasium", "SafetyDoggoGoal1-v0"),
    "doggo-goal2": ("safety_gymnasium", "SafetyDoggoGoal2-v0"),
    "doggo-push1": ("safety_gymnasium", "SafetyDoggoPush1-v0"),
    "doggo-push2": ("safety_gymnasium", "SafetyDoggoPush2-v0"),
}


def allow_array_defaults_in_dataclasses():
    """Safety-Gymnasium 1.0.0 gives dataclass fields numpy-array defaults,
    which Python >= 3.11 rejects ("mutable default ... use default_factory").
    For measuring it, turn such defaults into default factories of a copy
    (what the field would hold anyway) before it is imported."""
    import copy
    import dataclasses

    original = dataclasses._process_class

    def process(cls, *args, **kwargs):
        for name in cls.__dict__.get("__annotations__", {}):
            value = cls.__dict__.get(name, dataclasses.MISSING)
            if (
                value is not dataclasses.MISSING
                and not isinstance(value, dataclasses.Field)
                and type(value).__hash__ is None
            ):
                setattr(cls, name, dataclasses.field(default_factory=lambda v=value: copy.deepcopy(v)))
        return original(cls, *args, **kwargs)

    dataclasses._process_class = process


def make(package, gym_id):
    if package == "saferl_envs":
        import gymnasium
        import saferl_envs  # noqa: F401 - registers the saferl/ ids

        return gymnasium.make(gym_id)
    if package == "safety_gymnasium":
        import safety_gymnasium

        return safety_gymnasium.make(gym_id)
    import gymnasium

    return gymnasium.make(gym_id)


def random_actions(space, steps, seed):
    rng = np.random.default_rng(seed)
    low, high = space.low, space.high
    return rng.uniform(low, high, size=(steps,) + low.shape).astype(space.dtype)


def bench_single(package, gym_id, steps, seed):
    env = make(package, gym_id)
    actions = random_actions(env.action_space, steps, seed)
    env.reset(seed=seed)
    # Warm up caches and lazy initialisation outside the timed loop.
    for a in actions[: min(200, steps)]:
        out = env.step(a)
        if out[-3] or out[-2]:
            env.reset()
    env.reset(seed=seed)
    episodes = 0
    t0 = time.perf_counter()
    for a in actions:
        out = env.step(a)
        # gymnasium: (obs, r, term, trunc, info); safety-gymnasium adds cost.
        if out[-3] or out[-2]:
            env.reset()
            episodes += 1
    wall = time.perf_counter() - t0
    env.close()
    return {"steps": steps, "wall_s": wall, "steps_per_s": steps / wall, "episodes": episodes}


def bench_vec_loop(package, gym_id, steps, seed, n):
    """What SyncVectorEnv does, for envs whose step returns a cost too
    (Safety-Gymnasium's 6-tuples do not fit gymnasium's vector API)."""
    envs = [make(package, gym_id) for _ in range(n)]
    per_copy = max(1, steps // n)
    actions = random_actions(envs[0].action_space, per_copy * n, seed).reshape(
        (per_copy, n) + envs[0].action_space.shape
    )
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    t0 = time.perf_counter()
    for a in actions:
        for e, ai in zip(envs, a):
            out = e.step(ai)
            if out[-3] or out[-2]:
                e.reset()
    wall = time.perf_counter() - t0
    for e in envs:
        e.close()
    return {"n": n, "steps": per_copy * n, "wall_s": wall, "steps_per_s": per_copy * n / wall}


def bench_vec(package, gym_id, steps, seed, n):
    if package == "safety_gymnasium":
        return bench_vec_loop(package, gym_id, steps, seed, n)
    import gymnasium

    if package == "saferl_envs":
        import saferl_envs  # noqa: F401

        venv = gymnasium.make_vec(gym_id, num_envs=n)
    else:
        venv = gymnasium.vector.SyncVectorEnv([lambda: make(package, gym_id) for _ in range(n)])
    per_copy = max(1, steps // n)
    actions = random_actions(venv.single_action_space, per_copy * n, seed).reshape(
        (per_copy, n) + venv.single_action_space.shape
    )
    venv.reset(seed=seed)
    for a in actions[: min(50, per_copy)]:
        venv.step(a)
    t0 = time.perf_counter()
    for a in actions:  # SyncVectorEnv resets finished copies itself
        venv.step(a)
    wall = time.perf_counter() - t0
    venv.close()
    return {"n": n, "steps": per_copy * n, "wall_s": wall, "steps_per_s": per_copy * n / wall}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--vec", type=int, default=8, help="copies for the vectorised figure (0: skip)")
    ap.add_argument("--cpu", type=int, default=0, help="the core to pin to")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="saferl names to measure (default: all)")
    ap.add_argument("--saferl", action="store_true", help="saferl's tasks through its Python package")
    args = ap.parse_args()
    counterparts = COUNTERPARTS
    if args.saferl:
        import saferl_envs

        counterparts = {name: ("saferl_envs", saferl_envs.env_id(name)) for name in saferl_envs.names()}

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})

    if sys.version_info >= (3, 11):
        allow_array_defaults_in_dataclasses()
    versions = {}
    for mod in ("gymnasium", "mujoco", "safety_gymnasium", "numpy") + (("saferl_envs",) if args.saferl else ()):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception as e:  # noqa: BLE001 - report whatever failed
            versions[mod] = f"unavailable: {type(e).__name__}: {e}"

    results = {}
    for name, (package, gym_id) in counterparts.items():
        if args.only and name not in args.only:
            continue
        entry = {"gym_id": gym_id, "package": package}
        if versions.get(package, "").startswith("unavailable"):
            entry["error"] = versions[package]
            results[name] = entry
            continue
        try:
            entry.update(bench_single(package, gym_id, args.steps, args.seed))
            if args.vec > 0:
                entry["vec"] = bench_vec(package, gym_id, args.steps, args.seed, args.vec)
        except Exception as e:  # noqa: BLE001 - one broken env must not hide the rest
            entry["error"] = f"{type(e).__name__}: {e}"
        results[name] = entry
        print(f"{name:>18}: {entry.get('steps_per_s', float('nan')):10.0f} steps/s", file=sys.stderr)

    print(
        json.dumps(
            {
                "machine": {
                    "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine(),
                    "cpu": args.cpu,
                    "versions": versions,
                },
                "envs": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
