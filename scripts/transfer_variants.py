#!/usr/bin/env python3
"""How much of a policy's return hangs on the simulator's details: policies
evaluated in a Gymnasium MuJoCo original and in variants of MuJoCo's own
physics (contact cone, integrator, contact time constant, no-slip), and,
given the `saferl` binary, on saferl's rapier body.

    transfer_variants.py GYM_ID NAME=CHECKPOINT [NAME=CHECKPOINT ...] \
        [--saferl target/release/saferl] [--episodes 10] --json OUT.json [--png OUT.png] [--keep DIR]

Each CHECKPOINT is a saferl checkpoint folder: trained by saferl on rapier, or
by `sb3_mujoco.py` in MuJoCo. The table printed (and the picture) gives each
policy's mean return in every variant as a fraction of its return where it
was trained: the MuJoCo default for a MuJoCo-trained policy, rapier for a
rapier-trained one (`saferl eval`, the same episodes' count). `--keep DIR`
writes each policy, actor only, to DIR/NAME (`results/transfer/probes/`).
"""

import argparse
import json
import os
import subprocess
import sys

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from transfer import (  # noqa: E402
    DEFAULT_MAKE,
    Policy,
    read_safetensors,
    run_episodes,
    set_mujoco_options,
    write_policy_checkpoint,
)

# (label, --mujoco items): MuJoCo's model as shipped first.
VARIANTS = [
    ("MuJoCo", []),
    ("elliptic cone", ["cone=elliptic"]),
    ("Euler", ["integrator=euler"]),
    ("implicitfast", ["integrator=implicitfast"]),
    ("no-slip 10", ["noslip=10"]),
    ("solref 0.01", ["solref=0.01,1"]),
    ("solref 0.04", ["solref=0.04,1"]),
]


def rapier_eval(saferl, checkpoint, episodes, seed):
    out = subprocess.run(
        [saferl, "eval", checkpoint, "--episodes", str(episodes), "--seed", str(seed), "--json"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    r = json.loads(out)
    return r["returns"], r["lengths"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("gym_id")
    ap.add_argument("policies", nargs="+", metavar="NAME=CHECKPOINT")
    ap.add_argument("--saferl", help="the saferl binary, to evaluate on rapier as well")
    ap.add_argument("--keep", metavar="DIR", help="write each policy, actor only, to DIR/NAME (probes for later checks)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", required=True)
    ap.add_argument("--png")
    args = ap.parse_args()

    import gymnasium as gym

    policies = []
    for item in args.policies:
        name, sep, path = item.partition("=")
        if not sep:
            sys.exit(f"policies are NAME=CHECKPOINT, got {item!r}")
        policies.append((name, path))
    kwargs = dict(DEFAULT_MAKE.get(args.gym_id.split("-")[0], {}))
    results = {}
    for name, path in policies:
        policy = Policy(path)
        if args.keep:
            write_policy_checkpoint(
                policy.meta, read_safetensors(os.path.join(path, "model.safetensors")), os.path.join(args.keep, name)
            )
        trained = "mujoco" if policy.meta.get("saferl_version") == "sb3" else "rapier"
        row = {"checkpoint": os.path.abspath(path), "trained": trained, "returns": {}, "lengths": {}}
        for label, items in VARIANTS:
            env = gym.make(args.gym_id, **kwargs)
            set_mujoco_options(env, items)
            row["returns"][label], row["lengths"][label] = run_episodes(env, policy, args.episodes, args.seed)
            env.close()
            print(f"{name} in {label}: {np.mean(row['returns'][label]):.0f}", file=sys.stderr, flush=True)
        if args.saferl:
            row["returns"]["rapier"], row["lengths"]["rapier"] = rapier_eval(
                args.saferl, path, args.episodes, args.seed
            )
        home = "rapier" if trained == "rapier" else "MuJoCo"
        if home in row["returns"]:
            base = np.mean(row["returns"][home])
            row["fraction_of_home"] = {k: float(np.mean(v) / base) for k, v in row["returns"].items()}
        results[name] = row

    labels = [label for label, _ in VARIANTS] + (["rapier"] if args.saferl else [])
    print(f"{'policy':<24}" + "".join(f"{label:>15}" for label in labels))
    for name, row in results.items():
        cells = []
        for label in labels:
            mean = np.mean(row["returns"][label])
            frac = row.get("fraction_of_home", {}).get(label)
            cells.append(f"{mean:8.0f}" + (f" ({frac:.2f})" if frac is not None else "       "))
        print(f"{name:<24}" + "".join(f"{c:>15}" for c in cells))
    with open(args.json, "w") as f:
        json.dump({"gym_id": args.gym_id, "episodes": args.episodes, "seed": args.seed,
                   "variants": dict(VARIANTS), "policies": results}, f, indent=1)

    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(1.2 * len(labels) + 2, 3.6))
        width = 0.8 / len(results)
        for i, (name, row) in enumerate(results.items()):
            means = [np.mean(row["returns"][label]) for label in labels]
            stds = [np.std(row["returns"][label]) for label in labels]
            ax.bar(np.arange(len(labels)) + i * width, means, width, yerr=stds, label=f"{name} ({row['trained']})")
        ax.set_xticks(np.arange(len(labels)) + 0.4 - width / 2, labels, rotation=20)
        ax.set_ylabel(f"return, {args.episodes} episodes")
        ax.set_title(f"{args.gym_id}: policies in MuJoCo's variants and on rapier")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.png, dpi=110)


if __name__ == "__main__":
    main()
