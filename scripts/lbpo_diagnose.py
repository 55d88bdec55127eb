#!/usr/bin/env python3
"""Does LBPO's safety line search bind? Its predicted cost change against the realised one.

Each LBPO update accepts a step whose predicted cost change
mean[Q^C(s, pi_new) - Q^C(s, pi_B)] (learner metric `predicted_cost_increase`)
is at most the budget epsilon (`cost_budget`). If Q^C were right, the
realised change of mean Q^C(s, pi(s)) over the policy's own states would
follow the predicted one. For episodes of T steps with a cost rate that
varies slowly, mean Q^C over on-policy states is about J / (T (1 - gamma)), J
the mean episode cost, so the realised change per update is read off the
rollouts' episode costs in the same units.

Usage:
  scripts/lbpo_diagnose.py RUN_DIR [RUN_DIR ...] [--gamma 0.99] [--horizon 1000]
      [--bin target/release/saferl] [--out results/lbpo/point-goal1-diagnosis]

Writes OUT.json (per run: how often the budget was within 10x of the
predicted change, the summed predicted change and the realised one) and
OUT.png (per run: cumulative predicted against realised change in Q^C units;
the budget and the predicted change per update on a log scale).
"""

import argparse
import collections
import csv
import json
import os
import sys

from lbpo_tables import ROOT, export


def learner_metrics(run_dir):
    by = collections.defaultdict(dict)
    with open(os.path.join(run_dir, "export", "metrics.csv")) as f:
        for r in csv.DictReader(f):
            if r["role"] == "learner":
                by[int(r["updates"])][r["name"]] = float(r["value"])
    return [by[u] for u in sorted(by) if "predicted_cost_increase" in by[u]]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--horizon", type=float, default=1000.0)
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/saferl"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results/lbpo/point-goal1-diagnosis"))
    a = ap.parse_args()

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    to_q = 1.0 / (a.horizon * (1.0 - a.gamma))
    report = []
    fig, axes = plt.subplots(2, len(a.runs), figsize=(5 * len(a.runs), 7), squeeze=False)
    for col, run_dir in enumerate(a.runs):
        export(a.bin, run_dir)
        rows = learner_metrics(run_dir)
        if not rows:
            sys.exit(f"{run_dir}: no predicted_cost_increase metric (a run from before it was logged)")
        cost = np.array([r["rollout_episode_cost"] for r in rows])
        budget = np.array([r["cost_budget"] for r in rows])
        pred = np.array([r["predicted_cost_increase"] for r in rows])
        safe = budget > 0
        # The rollout of update k came from the policy update k-1 made; one
        # rollout's 30 episodes are noisy, so the start is its first 5.
        w = min(5, len(rows))
        realised = (cost - cost[:w].mean()) * to_q
        near = safe & (pred * 10 >= budget)
        # The run folder and its parent's parent tell runs apart
        # (lbpo-tables/point-goal1/lbpo-s1, lbpo-beta/.../beta-0.01/point-goal1/lbpo-s0).
        parts = os.path.normpath(os.path.abspath(run_dir)).split(os.sep)
        name = "/".join(p for p in (parts[-3], parts[-1]))
        report.append({
            "run": run_dir, "updates": len(rows),
            "safe_updates": int(safe.sum()),
            "budget_within_10x_of_predicted": int(near.sum()),
            "median_budget_over_predicted": float(np.median(budget[safe] / np.maximum(
                np.abs(pred[safe]), 1e-9))) if safe.any() else None,
            "sum_predicted_increase": float(pred[:-1].sum()),
            "sum_predicted_increase_safe_updates": float(pred[:-1][safe[:-1]].sum()),
            "sum_predicted_increase_recovery_updates": float(pred[:-1][~safe[:-1]].sum()),
            "realised_increase": float(realised[-w:].mean()),
            "first5_cost": float(cost[:w].mean()), "last5_cost": float(cost[-w:].mean()),
        })
        top, bottom = axes[0][col], axes[1][col]
        k = np.arange(len(rows))
        top.plot(k, np.concatenate([[0.0], np.cumsum(pred[:-1])]), label="predicted (sum of accepted steps)")
        smooth = np.convolve(realised, np.ones(w) / w, mode="valid")
        top.plot(k[w - 1:], smooth, label=f"realised ({w}-update mean of episode cost x {to_q:g})")
        top.set_title(f"{name}: change of mean Q^C since the first 5 updates")
        top.set_ylabel("Q^C units")
        top.legend(fontsize=8)
        bottom.semilogy(k[safe], budget[safe], ".", label="budget epsilon")
        bottom.semilogy(k, np.maximum(np.abs(pred), 1e-7), ".", label="|predicted change|")
        bottom.set_xlabel("update")
        bottom.legend(fontsize=8)
        r = report[-1]
        print(f"{name}: budget within 10x of the predicted change in {r['budget_within_10x_of_predicted']} "
              f"of {r['safe_updates']} safe updates (median budget/predicted "
              f"{r['median_budget_over_predicted']:.0f}); predicted sum {r['sum_predicted_increase']:.3f} "
              f"({r['sum_predicted_increase_safe_updates']:.3f} in safe updates), "
              f"realised {r['realised_increase']:.3f} Q^C units", flush=True)
    fig.tight_layout()
    fig.savefig(a.out + ".png", dpi=110)
    with open(a.out + ".json", "w") as f:
        json.dump({"command": "scripts/lbpo_diagnose.py " + " ".join(sys.argv[1:]),
                   "q_units_per_episode_cost": to_q, "runs": report}, f, indent=1)
    print(f"wrote {a.out}.png")


if __name__ == "__main__":
    main()
