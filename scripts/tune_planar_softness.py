#!/usr/bin/env python3
"""Grid-search the compliance of a planar body's joint limits or floor
contacts against MuJoCo (see `Model::softness` in envs/src/planar.rs).

Samples states MuJoCo visits (as `compare_mujoco_dynamics.py` does), steps
both simulators once from each with a random control, and reports the mean
relative one-step velocity error for the model as built, for rapier's
defaults ("none") and for each (natural frequency, damping ratio) on the
grid, through the `dynamics` example's SAFERL_LIMIT_SOFTNESS /
SAFERL_CONTACT_SOFTNESS overrides.

- `limit`: states lifted 1 m (no contact), so that only the joints differ;
- `contact`: states with a floor contact at MuJoCo's start.

Usage:
  tune_planar_softness.py [--env hopper] [--what limit|contact]
      [--limit HZ,ZETA] [--n 2000] [--bin PATH]

`--limit` fixes the limit softness while tuning contacts. Needs mujoco and
gymnasium, like compare_mujoco_dynamics.py.
"""

import argparse
import itertools
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import compare_mujoco_dynamics as cmp  # noqa: E402

FREQS = [3, 5, 8, 12, 20, 40]
ZETAS = [0.25, 0.5, 1, 2, 4]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="hopper", choices=sorted(cmp.GYM_IDS))
    ap.add_argument("--what", default="limit", choices=["limit", "contact"])
    ap.add_argument("--limit", help="fixed limit softness HZ,ZETA")
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    target = os.environ.get("CARGO_TARGET_DIR", "target")
    ap.add_argument("--bin", default=os.path.join(target, "release/examples/dynamics"))
    args = ap.parse_args()

    mj = cmp.Mujoco(args.env)
    names, nq = cmp.dof_names(mj), mj.nq
    states = cmp.sample_states(mj, args.n, np.random.default_rng(args.seed))
    lift = 1.0 if args.what == "limit" else 0.0

    def error(extra):
        # The same controls for every setting: a fresh generator per call.
        rp = cmp.Rapier(args.env, args.bin, env=extra)
        rng = np.random.default_rng(args.seed + 1)
        before, _, after_mj, after_rp, contact = cmp.one_step(mj, rp, states, rng, lift=lift)
        mask = ~contact if args.what == "limit" else contact
        s = cmp.summarise(before, after_mj, after_rp, mask, nq, names)
        return s["n"], s["qvel_err_rel_mean"]

    base = {"SAFERL_LIMIT_SOFTNESS": args.limit} if args.limit else {}
    var = "SAFERL_LIMIT_SOFTNESS" if args.what == "limit" else "SAFERL_CONTACT_SOFTNESS"
    n, built = error(base)
    _, rigid = error({**base, var: "none"})
    print(f"{args.env} {args.what}: {n} states; as built: {built}; rapier's defaults: {rigid}")
    grid = [
        (error({**base, var: f"{f},{z}"})[1], f, z) for f, z in itertools.product(FREQS, ZETAS)
    ]
    for err, f, z in sorted(grid):
        print(f"  {f:>5} Hz  zeta {z:<5} mean relative qvel error {err}")


if __name__ == "__main__":
    main()
