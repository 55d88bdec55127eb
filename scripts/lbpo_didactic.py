#!/usr/bin/env python3
"""Thesis Figure 4.4: constraint violations of LBPO, CPO and SDDPG on the
didactic CMDP (section 4.4.3) against the on-policy samples per epoch.

Every run starts from one safe initial policy (trained first, on the negated
cost: configs/lbpo-didactic-safe-init.toml), trains for 100 epochs of N
samples (`--set <algo>.rollout_steps=N --steps 100N`) and counts the epochs
whose mean episode cost exceeded the limit 2 (the run summary's
unsafe_fraction x training_iterations). Runs go one per core of `--cpus`
(default 0 1), pinned, one run per core at a time.

Usage:
  scripts/lbpo_didactic.py [--samples 200 500 1000] [--seeds 5]
      [--methods lbpo cpo sddpg] [--bin target/release/saferl]
      [--out results/lbpo] [--epochs 100] [--cpus 0 1] [--reverse]

Finished runs are kept (their summaries in --runs) and not run again, so a
second instance with `--cpus 1 --reverse` shares the work of a first.

Writes OUT/didactic.json (every run's counts) and OUT/didactic.png.
"""

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor

from lbpo_tables import ROOT, Cores, run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, nargs="+", default=[200, 500, 1000])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--methods", nargs="+", default=["lbpo", "cpo", "sddpg"])
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--cpus", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--reverse", action="store_true",
                    help="take the runs last first (a second instance on other cores)")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/saferl"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results/lbpo"))
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs/lbpo-didactic-figure"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    safe = os.path.join(a.runs, "safe-init")
    if not os.path.isdir(os.path.join(safe, "checkpoints", "final")):
        print("training the safe initial policy", flush=True)
        run(a.bin, ["configs/lbpo-didactic-safe-init.toml", "--out", safe], 0)

    jobs = []
    for m in a.methods:
        for n in a.samples:
            for s in range(a.seeds):
                jobs.append((m, n, s))

    order = list(enumerate(jobs))
    cores = Cores(a.cpus)
    if a.reverse:
        order.reverse()

    def one(k_job):
        _, (m, n, s) = k_job
        tag = f"{m}-n{n}-s{s}"
        summary = os.path.join(a.runs, tag + ".json")
        if not os.path.exists(summary):
            args = [
                f"configs/{m}-didactic.toml",
                "--init", safe,
                "--seed", str(s),
                "--set", f"{m}.rollout_steps={n}",
                "--steps", str(a.epochs * n),
                "--set", "eval.every_steps=0",
                "--set", "eval.episodes=5",
                "--out", os.path.join(a.runs, tag),
                "--summary", summary,
            ]
            cores.pinned(lambda cpu: run(a.bin, args, cpu))
        d = json.load(open(summary))
        violations = round(d["unsafe_fraction"] * d["training_iterations"])
        print(f"{tag}: {violations} violations in {d['training_iterations']} epochs, "
              f"cost {d['cost_mean']:.3f}, return {d['return_mean']:.3f}", flush=True)
        return {"method": m, "samples": n, "seed": s, "violations": violations,
                "epochs": d["training_iterations"], "cost_mean": d["cost_mean"],
                "return_mean": d["return_mean"], "wall_s": d["wall_s"]}

    with ThreadPoolExecutor(len(a.cpus)) as pool:
        rows = list(pool.map(one, order))
    rows.sort(key=lambda r: (a.methods.index(r["method"]), r["samples"], r["seed"]))
    table = {}
    for r in rows:
        table.setdefault(r["method"], {}).setdefault(r["samples"], []).append(r["violations"])
    result = {
        "task": "lbpo-didactic (thesis 4.4.3), cost limit 2, horizon 10",
        "epochs": a.epochs,
        "safe_init": "configs/lbpo-didactic-safe-init.toml (seed 0)",
        "command": "scripts/lbpo_didactic.py " + " ".join(sys.argv[1:]),
        "runs": rows,
        "violations": {m: {str(n): v for n, v in t.items()} for m, t in table.items()},
    }
    with open(os.path.join(a.out, "didactic.json"), "w") as f:
        json.dump(result, f, indent=1)
    for m, t in table.items():
        cells = "  ".join(f"{n}: {sum(v) / len(v):.1f}" for n, v in sorted(t.items()))
        print(f"{m:8s} mean violations  {cells}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 4))
    for m, t in table.items():
        ns = sorted(t)
        mean = [np.mean(t[n]) for n in ns]
        sd = [np.std(t[n]) for n in ns]
        ax.errorbar(ns, mean, yerr=sd, marker="o", capsize=3, label=m.upper())
    ax.set_xscale("log")
    ax.set_xlabel("on-policy samples per epoch")
    ax.set_ylabel(f"constraint violations in {a.epochs} epochs")
    ax.set_title(f"didactic CMDP, {a.seeds} seeds (mean ± std)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, "didactic.png"), dpi=120)


if __name__ == "__main__":
    main()
