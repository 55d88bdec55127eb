#!/usr/bin/env python3
"""Does a method's cost gradient lower the cost? Recovery from one unsafe policy.

LBPO's safety rests on Q^C's action gradient: its barrier, its line search and
its recovery steps all read mean Q^C(s, mu(s)) through mu. CPO's recovery reads
the likelihood-ratio gradient of the cost advantage instead. This script puts
each on the same unsafe policy with a cost limit of (almost) zero, so that every
update is a recovery update (LBPO: minimise Q^C in the trust region; CPO: its
recovery rule), and draws the rollouts' episode cost per update. A control
runs LBPO with no binding limit (return steps only) from the same start.

1. The task's safe initial policy (lbpo_tables.py's, trained if missing).
2. The unsafe start: PPO from it for --unsafe-steps.
3. Every variant from the unsafe start for --steps, one pinned run per core.

Usage:
  scripts/lbpo_recovery.py [--task point-goal1] [--variants lbpo lbpo-mc ...]
      [--unsafe-steps 900000] [--steps 900000] [--seed 0] [--cpus 0 1]
      [--report-only] [--bin target/release/saferl] [--tables runs/lbpo-tables]
      [--runs runs/lbpo-recovery] [--out results/lbpo/point-goal1-recovery]

Writes OUT.json (per variant: mean episode cost per policy version, the first
and last 3 versions' mean, the fitted slope per update) and OUT.png.
"""

import argparse
import collections
import csv
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor

from lbpo_tables import ROOT, Cores, by_version, export, run

NEAR_ZERO = 1e-3
# name -> (algorithm, --set overrides besides the cost limit, the limit)
VARIANTS = {
    "lbpo": ("lbpo", [], NEAR_ZERO),
    "lbpo-mc": ("lbpo", ["lbpo.q_targets=\"mc\""], NEAR_ZERO),
    # Four times the action noise with the same largest mean step: the KL
    # radius scales with the noise's variance (sum of dmu^2 / (2 delta^2)).
    "lbpo-noise-0.2": ("lbpo", ["lbpo.noise_std=0.2", f"lbpo.trust_region={0.012 * (0.05 / 0.2) ** 2}"],
                       NEAR_ZERO),
    # CPO's step: inside the same KL radius 0.012 its learned-variance
    # Gaussian (std e^-0.5 = 0.61 at the start) moves the mean up to
    # 0.61 sqrt(2 * 0.012) = 0.094, LBPO's (std 0.05) 0.0077; the radius
    # 0.012 (0.61 / 0.05)^2 = 1.8 gives LBPO CPO's largest mean step.
    "lbpo-cpo-step": ("lbpo", ["lbpo.trust_region=1.8"], NEAR_ZERO),
    "cpo": ("cpo", [], NEAR_ZERO),
    "lbpo-no-limit": ("lbpo", [], 1e9),
}


def learner_metric_sums(run_dir):
    """Per learner metric, the sum and the median of its logged values (LBPO
    logs its accepted step's predicted cost change and exact KL per update)."""
    by = collections.defaultdict(dict)
    with open(os.path.join(run_dir, "export", "metrics.csv")) as f:
        for r in csv.DictReader(f):
            if r["role"] == "learner":
                by[int(r["updates"])][r["name"]] = float(r["value"])
    out = {}
    for name in ("predicted_cost_increase", "approx_kl"):
        vals = sorted(m[name] for m in by.values() if name in m)
        if vals:
            out[name] = {"sum": sum(vals), "median": vals[len(vals) // 2], "n": len(vals)}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="point-goal1")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--unsafe-steps", type=int, default=900_000)
    ap.add_argument("--steps", type=int, default=900_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpus", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/saferl"))
    ap.add_argument("--tables", default=os.path.join(ROOT, "runs/lbpo-tables"))
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs/lbpo-recovery"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results/lbpo/point-goal1-recovery"))
    a = ap.parse_args()

    cores = Cores(a.cpus)
    safe = os.path.join(a.tables, a.task, "safe-init")
    unsafe = os.path.join(a.runs, a.task, f"unsafe-ppo-s{a.seed}")
    folder = lambda v: os.path.join(a.runs, a.task, f"{v}-s{a.seed}")  # noqa: E731
    if not a.report_only:
        if not os.path.exists(safe + ".json"):
            print(f"training the safe initial policy -> {safe}", flush=True)
            cores.pinned(lambda cpu: run(a.bin, [f"configs/{a.task}-safe-init.toml", "--out", safe,
                                                 "--summary", safe + ".json"], cpu))
        if not os.path.exists(unsafe + ".json"):
            print(f"PPO from it for {a.unsafe_steps} steps -> {unsafe}", flush=True)
            cores.pinned(lambda cpu: run(a.bin, [f"configs/ppo-{a.task}.toml", "--init", safe, "--seed",
                                                 str(a.seed), "--steps", str(a.unsafe_steps), "--out", unsafe,
                                                 "--summary", unsafe + ".json"], cpu))

        def one(v):
            algo, sets, limit = VARIANTS[v]
            out = folder(v)
            if os.path.exists(out + ".json"):
                return
            args = [f"configs/{algo}-{a.task}.toml", "--init", unsafe, "--seed", str(a.seed), "--steps",
                    str(a.steps), "--out", out, "--summary", out + ".json", "--set", f"{algo}.cost_limit={limit}"]
            for s in sets:
                args += ["--set", s]
            print(f"{v}: {' '.join(args)}", flush=True)
            cores.pinned(lambda cpu: run(a.bin, args, cpu))

        with ThreadPoolExecutor(len(a.cpus)) as pool:
            list(pool.map(one, a.variants))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    report = {"command": "scripts/lbpo_recovery.py " + " ".join(sys.argv[1:]), "task": a.task,
              "unsafe_start": os.path.relpath(unsafe, ROOT), "variants": {}}
    fig, (ax, ax_ret) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for v in a.variants:
        if not os.path.exists(folder(v) + ".json"):
            print(f"{v}: no finished run in {folder(v)}", file=sys.stderr)
            continue
        episodes, _, _ = export(a.bin, folder(v))
        rows = by_version(episodes)
        cost = np.array([c for _, _, _, c in rows])
        ret = np.array([r for _, _, r, _ in rows])
        k = np.arange(len(cost))
        slope = float(np.polyfit(k, cost, 1)[0]) if len(cost) > 1 else 0.0
        report["variants"][v] = {
            "algo": VARIANTS[v][0], "set": VARIANTS[v][1], "cost_limit": VARIANTS[v][2],
            "versions": len(rows), "cost": cost.tolist(), "return": ret.tolist(),
            "first3_cost": float(cost[:3].mean()), "last3_cost": float(cost[-3:].mean()),
            "first3_return": float(ret[:3].mean()), "last3_return": float(ret[-3:].mean()),
            "cost_slope_per_update": slope,
            "learner": learner_metric_sums(folder(v)),
        }
        r = report["variants"][v]
        print(f"{v}: episode cost {r['first3_cost']:.1f} -> {r['last3_cost']:.1f} over {len(rows)} versions "
              f"(slope {slope:+.2f}/update), return {r['first3_return']:.1f} -> {r['last3_return']:.1f}")
        ax.plot(k, cost, marker=".", label=v)
        ax_ret.plot(k, ret, marker=".", label=v)
    ax_ret.set_xlabel("policy version (one update each, 30 episodes of 1000 steps)")
    ax.set_ylabel("mean episode cost of the rollout")
    ax_ret.set_ylabel("mean episode return")
    ax.set_title(f"{a.task}: recovery from one unsafe policy (PPO, {a.unsafe_steps} steps), seed {a.seed}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    fig.savefig(a.out + ".png", dpi=110)
    with open(a.out + ".json", "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {a.out}.png")


if __name__ == "__main__":
    main()
