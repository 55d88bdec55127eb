#!/usr/bin/env python3
"""Test fixtures from MuJoCo for saferl's rapier bodies (envs/testdata).

Reads a dump of `compare_mujoco_dynamics.py --dump-onestep DUMP` (states
MuJoCo visited, one control each, MuJoCo's state one env step later) and
writes, one state per line, '|' between the parts:

- `--onestep OUT`: the first N states with a floor contact, as
  `qpos qvel | ctrl | qpos' qvel'` (MuJoCo's state one env step later);
- `--qacc OUT`: the first N states with a floor contact and the first N
  without, each as `qpos qvel | ctrl | qacc_smooth | qacc`: MuJoCo's
  unconstrained acceleration and its acceleration with the constraint
  forces (mj_forward at that state: no integration).

Usage: mujoco_fixtures.py DUMP [--n 40] [--onestep OUT] [--qacc OUT]
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from compare_mujoco_dynamics import GYM_IDS, MAKE  # noqa: E402


def numbers(xs):
    return " ".join(f"{x:.9g}" for x in xs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dump")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--onestep", default=None)
    ap.add_argument("--qacc", default=None)
    ap.add_argument("--source", default="", help="how the dump was made, for the files' header")
    args = ap.parse_args()
    d = json.load(open(args.dump))
    before = np.array(d["before"])
    ctrl = np.array(d["ctrl"])
    after = np.array(d["mujoco_after"])
    contact = np.array(d["contact"], dtype=bool)
    made = f"# Made by: scripts/mujoco_fixtures.py DUMP --n {args.n}; DUMP: {args.source or 'compare_mujoco_dynamics.py --dump-onestep'}.\n"
    import gymnasium as gym
    import mujoco

    env = gym.make(GYM_IDS[d["env"]], reset_noise_scale=0.0, **MAKE.get(d["env"], {})).unwrapped
    m, data = env.model, env.data
    version = f"{GYM_IDS[d['env']]} (MuJoCo {mujoco.__version__}, Gymnasium {gym.__version__})"
    if args.onestep:
        rows = np.flatnonzero(contact)[: args.n]
        with open(args.onestep, "w") as f:
            f.write(f"# {version} states with a floor contact, one control each, and MuJoCo's state\n")
            f.write("# one env step later: qpos qvel | ctrl | qpos qvel.\n" + made)
            for k in rows:
                f.write(f"{numbers(before[k])} | {numbers(ctrl[k])} | {numbers(after[k])}\n")
    if args.qacc:
        rows = list(np.flatnonzero(contact)[: args.n]) + list(np.flatnonzero(~contact)[: args.n])
        with open(args.qacc, "w") as f:
            f.write(f"# {version} states (with a floor contact, then without), one control each, and\n")
            f.write("# MuJoCo's accelerations there (mj_forward): qpos qvel | ctrl | qacc_smooth | qacc.\n")
            f.write(made)
            for k in rows:
                data.qpos[:] = before[k][: m.nq]
                data.qvel[:] = before[k][m.nq:]
                data.ctrl[:] = ctrl[k]
                mujoco.mj_forward(m, data)
                f.write(f"{numbers(before[k])} | {numbers(ctrl[k])} | {numbers(data.qacc_smooth)} | "
                        f"{numbers(data.qacc)}\n")


if __name__ == "__main__":
    main()
