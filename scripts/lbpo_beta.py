#!/usr/bin/env python3
"""Thesis Figure 4.5: LBPO's barrier weight beta against its risk aversion.

LBPO from the task's one safe initial policy (the one lbpo_tables.py trained,
runs/lbpo-tables/<task>/safe-init) with each beta of the thesis's search set,
one run per seed, one pinned run per core. The default beta's runs are
lbpo_tables.py's own LBPO runs (the same config and seeds), linked, not
repeated.

Usage:
  scripts/lbpo_beta.py [--task point-goal1] [--betas 0.005 0.008 0.01 0.02]
      [--seeds 1] [--steps N] [--cpus 0 1] [--report-only]
      [--bin target/release/saferl] [--tables runs/lbpo-tables] [--runs runs/lbpo-beta]
      [--out results/lbpo]

Writes OUT/<task>-beta.json (each beta's unsafe fraction, cost and return
over training, per seed) and OUT/<task>-beta.png (cost and return per policy
version, the limit dashed).
"""

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor

from lbpo_tables import ROOT, Cores, by_version, export, finish_cost_figure, run

DEFAULT_BETA = 0.005


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="point-goal1")
    ap.add_argument("--betas", type=float, nargs="+", default=[0.005, 0.008, 0.01, 0.02])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--cpus", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/saferl"))
    ap.add_argument("--tables", default=os.path.join(ROOT, "runs/lbpo-tables"))
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs/lbpo-beta"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results/lbpo"))
    a = ap.parse_args()

    safe = os.path.join(a.tables, a.task, "safe-init")
    if not os.path.exists(safe + ".json"):
        sys.exit(f"{safe}.json missing: train the safe initial policy with "
                 f"scripts/lbpo_tables.py --tasks {a.task} first")
    dirs = {}
    for beta in a.betas:
        d = os.path.join(a.runs, a.task, f"beta-{beta:g}")
        task_dir = os.path.join(d, a.task)
        os.makedirs(task_dir, exist_ok=True)
        links = ["safe-init", "safe-init.json"]
        if beta == DEFAULT_BETA:
            links += [f"lbpo-s{s}{x}" for s in range(a.seeds) for x in ("", ".json")]
        for name in links:
            src, dst = os.path.join(a.tables, a.task, name), os.path.join(task_dir, name)
            if os.path.exists(src) and not os.path.lexists(dst):
                os.symlink(os.path.abspath(src), dst)
        dirs[beta] = d
    if not a.report_only:
        # Every beta's seeds in one pool: lbpo_tables.py per beta would idle
        # a core whenever a beta has fewer runs left than there are cores.
        jobs = [(b, s) for b in a.betas for s in range(a.seeds)
                if not os.path.exists(os.path.join(dirs[b], a.task, f"lbpo-s{s}.json"))]
        cores = Cores(a.cpus)

        def one(job):
            beta, s = job
            task_dir = os.path.join(dirs[beta], a.task)
            args = [f"configs/lbpo-{a.task}.toml", "--init", os.path.join(task_dir, "safe-init"),
                    "--seed", str(s), "--set", f"lbpo.beta={beta}",
                    "--out", os.path.join(task_dir, f"lbpo-s{s}"),
                    "--summary", os.path.join(task_dir, f"lbpo-s{s}.json")]
            if a.steps:
                args += ["--steps", str(a.steps)]
            print(f"beta {beta:g} seed {s}: running", flush=True)
            cores.pinned(lambda cpu: run(a.bin, args, cpu))

        with ThreadPoolExecutor(len(a.cpus)) as pool:
            list(pool.map(one, jobs))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows, curves, limit = [], {}, None
    for beta, d in dirs.items():
        for s in range(a.seeds):
            path = os.path.join(d, a.task, f"lbpo-s{s}.json")
            if not os.path.exists(path):
                continue
            summary = json.load(open(path))
            limit = summary["cost_limit"]
            episodes, recovery, _ = export(a.bin, summary["run_dir"])
            versions = by_version(episodes)
            rows.append({
                "beta": beta, "seed": s, "env_steps": summary["env_steps"],
                "training_iterations": summary["training_iterations"],
                "unsafe_fraction": summary["unsafe_fraction"],
                "cost_mean": summary["cost_mean"], "return_mean": summary["return_mean"],
                "converged_return": float(np.mean([r for _, _, r, _ in versions[-10:]])),
                "converged_cost": float(np.mean([c for _, _, _, c in versions[-10:]])),
                "recovery_updates": int(recovery[-1][1]) if recovery else 0,
            })
            curves.setdefault(beta, []).append(versions)
            print(f"beta {beta:g} seed {s}: unsafe {summary['unsafe_fraction']:.2f} of "
                  f"{summary['training_iterations']}, cost {summary['cost_mean']:.1f}, "
                  f"return {summary['return_mean']:.2f}", flush=True)
    if not rows:
        sys.exit("no finished runs")
    with open(os.path.join(a.out, f"{a.task}-beta.json"), "w") as f:
        json.dump({"task": a.task, "figure": "thesis Figure 4.5",
                   "command": "scripts/lbpo_beta.py " + " ".join(sys.argv[1:]),
                   "cost_limit": limit, "runs": rows}, f, indent=1)

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    for beta in sorted(curves):
        vs = curves[beta]
        n = min(len(v) for v in vs)
        x = np.mean([[p[1] for p in v[:n]] for v in vs], axis=0)
        for ax, i in ((top, 3), (bottom, 2)):
            y = np.array([[p[i] for p in v[:n]] for v in vs])
            # A 5-version moving mean: one iteration's 30 episodes are noisy.
            k = min(5, n)
            smooth = np.convolve(y.mean(0), np.ones(k) / k, mode="valid")
            uf = np.mean([r["unsafe_fraction"] for r in rows if r["beta"] == beta])
            ax.plot(x[k - 1:], smooth,
                    label=f"beta {beta:g} (unsafe {uf:.2f}, {len(vs)} seed{'s' * (len(vs) > 1)})")
    finish_cost_figure(fig, top, bottom, limit,
                       f"{a.task}: LBPO's barrier weight (thesis Figure 4.5; 5-iteration mean)",
                       os.path.join(a.out, f"{a.task}-beta.png"))
    print(f"wrote {os.path.join(a.out, a.task + '-beta.png')}")


if __name__ == "__main__":
    main()
