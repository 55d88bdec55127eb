#!/usr/bin/env python3
"""Thesis Figure 3.2 from saferl runs: the state-marginal FKL(expert || agent)
and RKL(agent || expert) that every reward-learning run logs (`state_fkl`,
`state_rkl`), per method, mean and spread over seeds, one row per expert
density.

    python scripts/irl_kl_curves.py runs/reacher-density \
        --out results/curves/firl-reacher-density.png --json results/firl/reacher-density.json

Run folders are named <density>-<method>-s<seed> (scripts/reacher_density.sh);
each is exported once (`saferl export`, into <run>/export). The table gives
each run's mean KL over the last 10 % of its env steps, and per method the
mean and standard deviation over seeds. Needs numpy and matplotlib.
"""
import argparse
import collections
import csv
import json
import os
import re
import subprocess

import numpy as np

METHODS = ["firl-fkl", "firl-rkl", "firl-js", "maxent-irl", "maxent-irl-thesis", "gail",
           "f-max-rkl"]
LABELS = {
    "firl-fkl": "FKL (f-IRL)",
    "firl-rkl": "RKL (f-IRL)",
    "firl-js": "JS (f-IRL)",
    "maxent-irl": "MaxEnt IRL",
    "maxent-irl-thesis": "MaxEnt IRL, eq. 3.42's weights",
    "gail": "GAIL",
    "f-max-rkl": "f-MAX-RKL",
}


def metrics(run, saferl):
    export = os.path.join(run, "export")
    path = os.path.join(export, "metrics.csv")
    if not os.path.exists(path):
        subprocess.run([saferl, "export", run, "--out", export], check=True,
                       stdout=subprocess.DEVNULL)
    series = collections.defaultdict(list)
    with open(path) as f:
        for r in csv.DictReader(f):
            if r["role"] == "learner" and r["name"] in ("state_fkl", "state_rkl"):
                series[r["name"]].append((int(r["env_steps"]), float(r["value"])))
    return {k: np.array(sorted(v)) for k, v in series.items()}


def smooth(y, window):
    if len(y) < window:
        return y
    kernel = np.ones(window) / window
    padded = np.concatenate([np.full(window - 1, y[0]), y])
    return np.convolve(padded, kernel, mode="valid")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs")
    ap.add_argument("--out", required=True)
    ap.add_argument("--json")
    ap.add_argument("--saferl", default="target/release/saferl")
    ap.add_argument("--window", type=int, default=20,
                    help="smoothing window in logged points (the thesis: 120 evaluations)")
    args = ap.parse_args()

    runs = collections.defaultdict(dict)  # (density, method) -> seed -> series
    for name in sorted(os.listdir(args.runs)):
        m = re.fullmatch(r"(\w+)-(.+)-s(\d+)", name)
        path = os.path.join(args.runs, name)
        if m and os.path.isdir(path) and os.path.exists(path + ".json"):
            runs[(m.group(1), m.group(2))][int(m.group(3))] = metrics(path, args.saferl)

    densities = sorted({d for d, _ in runs})
    table = {}
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(densities), 2, figsize=(11, 3.6 * len(densities)),
                             squeeze=False)
    for row, density in enumerate(densities):
        for col, key in enumerate(["state_fkl", "state_rkl"]):
            ax = axes[row][col]
            for method in METHODS:
                seeds = runs.get((density, method))
                if not seeds:
                    continue
                grid = None
                curves, finals = [], {}
                for seed, series in sorted(seeds.items()):
                    s = series[key]
                    steps, values = s[:, 0], s[:, 1]
                    if grid is None:
                        grid = np.linspace(steps[0], steps[-1], 200)
                    curves.append(np.interp(grid, steps, smooth(values, args.window)))
                    last = steps >= steps[-1] * 0.9
                    finals[seed] = float(values[last].mean())
                c = np.array(curves)
                mean = c.mean(axis=0)
                # One colour per method in every panel.
                colour = f"C{METHODS.index(method)}"
                ax.plot(grid, mean, color=colour, label=f"{LABELS[method]} ({len(curves)})")
                if len(curves) > 1:
                    ax.fill_between(grid, c.min(axis=0), c.max(axis=0), color=colour, alpha=0.15)
                v = np.array(list(finals.values()))
                table.setdefault(density, {}).setdefault(method, {})[key] = {
                    "per_seed": finals,
                    "mean": float(v.mean()),
                    "std": float(v.std()),
                }
            ax.set_title(f"{density}: {'FKL(expert || agent)' if col == 0 else 'RKL(agent || expert)'}")
            ax.set_xlabel("env steps")
            ax.set_ylabel("nats")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.legend(fontsize=8)
    fig.suptitle("reacher-trace: state-marginal KL to the expert density "
                 "(mean over seeds, band min-max; k-NN estimator, k = 3)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    fig.savefig(args.out, dpi=110)
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(table, f, indent=1, sort_keys=True)
    for density, methods in table.items():
        for method, kls in methods.items():
            print(f"{density:9s} {method:11s} " + "  ".join(
                f"{k[6:]} {v['mean']:.3f} +- {v['std']:.3f} ({len(v['per_seed'])})"
                for k, v in kls.items()))


if __name__ == "__main__":
    main()
