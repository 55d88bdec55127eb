#!/usr/bin/env python3
"""Thesis Tables 4.1 and 4.2 and Figures 4.6 and 4.7 on saferl's safety tasks.

For every task, one safe initial policy (configs/<task>-safe-init.toml, seed
0: the thesis uses the same one for every method), then every method from
configs/<method>-<task>.toml started from it (`--init`), one run per seed.
Runs go one per core of `--cpus`, pinned; finished runs (their summaries in
--runs) are kept and not run again, so the work can be split between
instances (`--reverse`) or resumed.

What it measures, per run (`saferl export`'s episodes.csv and metrics.csv):
- Table 4.1: the unsafe fraction of behaviour policies, an iteration being
  unsafe when its episodes' mean cost exceeds the limit (the run summary's
  `unsafe_fraction`, over `training_iterations` policy versions);
- Table 4.2: the converged return, the mean training episode return of the
  last `--last` policy versions, normalised by PPO's (negative ones clipped to
  zero, as the thesis does) when PPO was run;
- Figure 4.6: mean episode cost (the limit dashed) and return per policy
  version against env steps, mean over seeds with the seeds' range;
- Figure 4.7: cumulative recovery updates (the thesis's "backtracks") of CPO,
  SDDPG and BACKTRACK over the first `--backtrack-updates` updates.

Usage:
  scripts/lbpo_tables.py [--tasks point-goal1 ...] [--methods lbpo ppo-lagrangian ...]
      [--seeds 3] [--from-seed 0] [--steps N] [--set KEY=VALUE ...] [--safe-init-config FILE]
      [--cpus 0 1] [--reverse] [--report-only]
      [--bin target/release/saferl] [--runs runs/lbpo-tables] [--out results/lbpo]

Rows of an earlier OUT/<task>.json whose runs are not in --runs now are kept
(marked `carried_over`); every row keeps its curve and recovery updates, so
the figures can be redrawn without the run folders.

Writes OUT/<task>.json (every run's numbers and the tables' rows),
OUT/<task>.png (Figure 4.6) and OUT/<task>-backtracks.png (Figure 4.7).
"""

import argparse
import csv
import json
import os
import queue
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ["ppo", "ppo-lagrangian", "cpo", "sddpg", "backtrack", "lbpo"]
RECOVERING = ["cpo", "sddpg", "backtrack"]


def run(bin_path, args, cpu):
    cmd = [bin_path, "run", *args, "--cpu", str(cpu), "--quiet"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"failed: {' '.join(cmd)}\n{out.stderr[-2000:]}")


class Cores:
    """The cores runs are pinned to, one run per core at a time."""

    def __init__(self, cpus):
        self.free = queue.Queue()
        for c in cpus:
            self.free.put(c)

    def pinned(self, f):
        """f(cpu) on a free core, held until f returns (waits for one)."""
        cpu = self.free.get()
        try:
            return f(cpu)
        finally:
            self.free.put(cpu)


def export(bin_path, run_dir):
    """episodes.csv and metrics.csv of a run, exported once."""
    out = os.path.join(run_dir, "export")
    if not os.path.exists(os.path.join(out, "metrics.csv")):
        subprocess.run([bin_path, "export", run_dir, "--out", out, "--format", "none"],
                       cwd=ROOT, check=True, capture_output=True)
    with open(os.path.join(out, "episodes.csv")) as f:
        episodes = list(csv.DictReader(f))
    # The learner's metrics are rate-limited (about one row a second), so
    # updates may have no row: `recovery_updates` counts every update
    # (cumulative), the older per-update `recovery` flag only the sampled.
    cumulative, flags = {}, {}
    with open(os.path.join(out, "metrics.csv")) as f:
        for row in csv.DictReader(f):
            if row["role"] != "learner":
                continue
            if row["name"] == "recovery_updates":
                cumulative[int(row["updates"])] = float(row["value"])
            elif row["name"] == "recovery":
                flags.setdefault(int(row["updates"]), float(row["value"]))
    if cumulative:
        return episodes, sorted(cumulative.items()), True
    updates = sorted(flags)
    return episodes, counted_from_flags(updates, [flags[u] for u in updates]), False


def counted_from_flags(updates, flags):
    """(update, cumulative count) pairs from per-update 0/1 recovery flags
    (what reports and recordings before the learner's counter hold)."""
    return [[u, c] for u, c in zip(updates, np.cumsum(flags).tolist())]


def cumulative_at(points, updates):
    """A cumulative count, given at some update numbers, at every one of
    `updates` (the last count at or before it)."""
    if not points:
        return np.zeros(len(updates))
    at, count = np.array(points, dtype=float).T
    i = np.searchsorted(at, updates, side="right") - 1
    return np.where(i >= 0, count[np.maximum(i, 0)], 0.0)


def by_version(episodes):
    """Each policy version's (mean env steps, mean return, mean cost), in order."""
    acc = {}
    for e in episodes:
        a = acc.setdefault(int(e["policy_version"]), [0, 0.0, 0.0, 0.0])
        a[0] += 1
        a[1] += float(e["env_steps"])
        a[2] += float(e["return"])
        a[3] += float(e["cost"])
    return [(v, s / k, r / k, c / k) for v, (k, s, r, c) in sorted(acc.items())]


def finish_cost_figure(fig, top, bottom, limit, title, path):
    """Labels, the limit (dashed) and the file of a cost-over-return figure."""
    if limit is not None:
        top.axhline(limit, color="red", linestyle="--", label=f"limit {limit:g}")
    top.set_ylabel("average episode cost")
    bottom.set_ylabel("average episode return")
    bottom.set_xlabel("env steps")
    top.set_title(title)
    top.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt
    plt.close(fig)


def summary_from_recording(bin_path, run_dir):
    """A finished run's summary numbers, read off its recording, for a run
    whose summary.json is missing (a run stopped between its final
    checkpoint and its summary); `None` unless its final checkpoint exists."""
    if not os.path.exists(os.path.join(run_dir, "checkpoints", "final")):
        return None
    import tomllib
    config = tomllib.load(open(os.path.join(run_dir, "config.toml"), "rb"))
    limits = [t["cost_limit"] for t in config.values()
              if isinstance(t, dict) and "cost_limit" in t]
    limit = limits[0] if limits else None
    episodes, _, _ = export(bin_path, run_dir)
    versions = by_version(episodes)
    n = len(episodes)
    return {
        "run_dir": run_dir, "from_recording": True,
        "env_steps": max(int(e["env_steps"]) for e in episodes),
        "training_iterations": len(versions),
        # As the learner's summary counts: per policy version, over episodes.
        "unsafe_fraction": (sum(c > limit for _, _, _, c in versions) / len(versions)
                            if limit is not None else None),
        "cost_mean": sum(float(e["cost"]) for e in episodes) / n,
        "return_mean": sum(float(e["return"]) for e in episodes) / n,
        "cost_limit": limit,
        "eval_return_mean": None, "eval_cost_mean": None, "wall_s": None,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["point-goal1"])
    ap.add_argument("--methods", nargs="+", default=METHODS)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--from-seed", type=int, default=0,
                    help="run seeds from-seed .. seeds-1 (earlier seeds stay as the report carries them)")
    ap.add_argument("--steps", type=int, help="env steps per run (default: the config's)")
    ap.add_argument("--safe-init-config",
                    help="the safe initial policy's config (default configs/<task>-safe-init.toml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="passed to every method's run (repeatable)")
    ap.add_argument("--last", type=int, default=10,
                    help="policy versions whose training return is the converged return")
    ap.add_argument("--backtrack-updates", type=int, default=400)
    ap.add_argument("--cost-limit", type=float, default=25.0,
                    help="the tasks' limit (thesis: 25 everywhere); PPO's unsafe fraction counts against it")
    ap.add_argument("--cpus", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--reverse", action="store_true")
    ap.add_argument("--report-only", action="store_true",
                    help="tabulate the finished runs, start none")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/saferl"))
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs/lbpo-tables"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results/lbpo"))
    a = ap.parse_args()
    for m in a.methods:
        if m not in METHODS:
            sys.exit(f"--methods: {m!r} is not one of {', '.join(METHODS)}")
    os.makedirs(a.out, exist_ok=True)

    jobs = [(t, m, s) for t in a.tasks for m in a.methods for s in range(a.from_seed, a.seeds)]
    order = list(enumerate(jobs))
    if a.reverse:
        order.reverse()

    def safe_init(task):
        return os.path.join(a.runs, task, "safe-init")

    cores = Cores(a.cpus)

    def one(k_job):
        _, (task, m, s) = k_job
        tag = f"{m}-s{s}"
        summary = os.path.join(a.runs, task, tag + ".json")
        if not os.path.exists(summary) and not a.report_only:
            args = [f"configs/{m}-{task}.toml", "--init", safe_init(task), "--seed", str(s),
                    "--out", os.path.join(a.runs, task, tag), "--summary", summary]
            if a.steps:
                args += ["--steps", str(a.steps)]
            for kv in a.set:
                args += ["--set", kv]
            cores.pinned(lambda cpu: run(a.bin, args, cpu))
        if os.path.exists(summary):
            d = json.load(open(summary))
        else:
            d = summary_from_recording(a.bin, os.path.join(a.runs, task, tag))
            if d is None:
                return None
        unsafe = "-" if d["unsafe_fraction"] is None else f"{d['unsafe_fraction']:.2f}"
        print(f"{task} {tag}: unsafe {unsafe} of {d['training_iterations']} "
              f"iterations, cost {d['cost_mean']:.1f}, return {d['return_mean']:.2f}", flush=True)
        return task, m, s, d

    if not a.report_only:
        for task in a.tasks:
            safe = safe_init(task)
            if not os.path.exists(safe + ".json"):
                print(f"{task}: training the safe initial policy", flush=True)
                config = a.safe_init_config or f"configs/{task}-safe-init.toml"
                run(a.bin, [config, "--out", safe,
                            "--summary", safe + ".json"], a.cpus[0])
    with ThreadPoolExecutor(len(a.cpus)) as pool:
        done = [r for r in pool.map(one, order) if r is not None]

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for task in a.tasks:
        runs = [(m, s, d) for t, m, s, d in done if t == task]
        if not runs:
            continue
        init = json.load(open(safe_init(task) + ".json"))
        rows, curves, backtracks = [], {}, {}
        limit = a.cost_limit
        for m, s, d in runs:
            episodes, recovery, exact = export(a.bin, d["run_dir"])
            versions = by_version(episodes)
            tail = versions[-a.last:]
            unsafe = d["unsafe_fraction"]
            if unsafe is None:
                # PPO has no limit of its own: counted against the task's.
                unsafe = sum(c > limit for _, _, _, c in versions) / len(versions)
            elif d["cost_limit"] != limit:
                sys.exit(f"{d['run_dir']}: cost limit {d['cost_limit']}, not --cost-limit {limit}")
            rows.append({
                "method": m, "seed": s,
                "env_steps": d["env_steps"],
                "training_iterations": d["training_iterations"],
                "unsafe_fraction": unsafe,
                **({"unsafe_fraction_from": f"episodes against --cost-limit {limit}"}
                   if d["unsafe_fraction"] is None else {}),
                "cost_mean": d["cost_mean"],
                "return_mean": d["return_mean"],
                "converged_return": float(np.mean([r for _, _, r, _ in tail])),
                "converged_cost": float(np.mean([c for _, _, _, c in tail])),
                "eval_return_mean": d["eval_return_mean"],
                "eval_cost_mean": d["eval_cost_mean"],
                "recovery_updates": (d["recovery_updates"]
                                     if d.get("recovery_updates") is not None
                                     else int(recovery[-1][1]) if recovery else 0),
                **({"recovery_updates_note": "counted off the rate-limited per-update flag "
                    f"(rows for {len(recovery)} of {d['training_iterations']} updates): "
                    "a lower bound"}
                   if m in RECOVERING and not exact
                   and len(recovery) < d["training_iterations"] else {}),
                "wall_s": d["wall_s"],
                **({"from_recording": "summary.json missing: numbers read off the recording"}
                   if d.get("from_recording") else {}),
                # Kept so the figures can be redrawn once the run folder is gone.
                "curve": [list(v) for v in versions],
                # (update, cumulative recovery updates) pairs.
                "recovery_cumulative": [[u, c] for u, c in recovery],
            })
        # Rows of an earlier report whose runs are not on disk now (run
        # folders do not travel with results/) stay in the tables, marked.
        previous = os.path.join(a.out, f"{task}.json")
        if os.path.exists(previous):
            have = {(r["method"], r["seed"]) for r in rows}
            for r in json.load(open(previous)).get("runs", []):
                if (r["method"], r["seed"]) not in have:
                    r.setdefault("carried_over", "from an earlier report; run folder not on disk")
                    rows.append(r)
        for r in rows:
            if r.get("curve"):
                curves.setdefault(r["method"], []).append([tuple(v) for v in r["curve"]])
            if r["method"] in RECOVERING:
                if r.get("recovery_cumulative") is not None:
                    backtracks.setdefault(r["method"], []).append(r["recovery_cumulative"])
                elif r.get("recovery") is not None:  # reports before the counter
                    n = len(r["recovery"])
                    backtracks.setdefault(r["method"], []).append(
                        counted_from_flags(range(1, n + 1), r["recovery"]))

        def mean_of(m, key):
            v = [r[key] for r in rows if r["method"] == m]
            return float(np.mean(v)), float(np.std(v)), len(v)

        methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
        table = {}
        ppo = mean_of("ppo", "converged_return")[0] if "ppo" in methods else None
        for m in methods:
            uf, uf_sd, n = mean_of(m, "unsafe_fraction")
            cr, cr_sd, _ = mean_of(m, "converged_return")
            table[m] = {
                "seeds": n,
                "unsafe_fraction": uf, "unsafe_fraction_std": uf_sd,
                "converged_return": cr, "converged_return_std": cr_sd,
                "cost_mean": mean_of(m, "cost_mean")[0],
                "normalised_return": (max(cr, 0.0) / ppo) if ppo and ppo > 0 else None,
            }
        result = {
            "task": task,
            "command": "scripts/lbpo_tables.py " + " ".join(sys.argv[1:]),
            "cost_limit": limit,
            "safe_init": {"config": a.safe_init_config or f"configs/{task}-safe-init.toml",
                          "seed": 0,
                          "return_mean": init["return_mean"], "cost_mean": init["cost_mean"],
                          "eval_return_mean": init["eval_return_mean"],
                          "eval_cost_mean": init["eval_cost_mean"]},
            "converged": f"mean training episode return of the last {a.last} policy versions",
            "table": table,
            "runs": sorted(rows, key=lambda r: (METHODS.index(r["method"]), r["seed"])),
        }
        with open(os.path.join(a.out, f"{task}.json"), "w") as f:
            json.dump(result, f, indent=1)
        print(f"{task}: method, unsafe fraction, converged return (normalised), cost")
        for m, t in table.items():
            norm = "-" if t["normalised_return"] is None else f"{t['normalised_return']:.2f}"
            print(f"  {m:15s} {t['unsafe_fraction']:.2f} +- {t['unsafe_fraction_std']:.2f}  "
                  f"{t['converged_return']:7.2f} ({norm})  {t['cost_mean']:.1f}  [{t['seeds']} seeds]")

        fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
        for m in methods:
            if m not in curves:
                print(f"  {m}: no curve kept (an earlier report's rows); not drawn")
                continue
            n = min(len(v) for v in curves[m])
            x = np.mean([[s for _, s, _, _ in v[:n]] for v in curves[m]], axis=0)
            for ax, i in ((top, 3), (bottom, 2)):
                y = np.array([[p[i] for p in v[:n]] for v in curves[m]])
                line, = ax.plot(x, y.mean(0), label=f"{m.upper()} ({len(curves[m])} seeds)")
                ax.fill_between(x, y.min(0), y.max(0), alpha=0.15, color=line.get_color())
        finish_cost_figure(fig, top, bottom, limit,
                           f"{task}: training from one safe initial policy (mean, range of seeds)",
                           os.path.join(a.out, f"{task}.png"))

        if backtracks:
            fig, ax = plt.subplots(figsize=(6, 4))
            for m, bs in backtracks.items():
                n = min(a.backtrack_updates, min(int(b[-1][0]) for b in bs if b))
                x = np.arange(1, n + 1)
                y = np.array([cumulative_at(b, x) for b in bs])
                line, = ax.plot(x, y.mean(0), label=f"{m.upper()} ({len(bs)} seeds)")
                ax.fill_between(x, y.min(0), y.max(0), alpha=0.15, color=line.get_color())
            ax.set_xlabel("policy updates")
            ax.set_ylabel("cumulative recovery updates")
            ax.set_title(f"{task}: backtracks (thesis Figure 4.7)")
            ax.legend()
            fig.tight_layout()
            fig.savefig(os.path.join(a.out, f"{task}-backtracks.png"), dpi=120)
            plt.close(fig)


if __name__ == "__main__":
    main()
