#!/usr/bin/env python3
"""Stable-Baselines3's SAC on Gymnasium tasks side by side: steps and seconds
until its deterministic policy solves each one.

    sb3_solve.py --envs saferl/InvertedPendulum-v0 InvertedPendulum-v5 --seeds 0 1 2 \\
        --steps 20000 --solved 950 --cpu 1 --json results/python/sb3-sac-inverted-pendulum.json \\
        --plot results/python/sb3-sac-inverted-pendulum.png

SB3's SAC with its defaults (lr 3e-4, buffer 1e6, batch 256, 256x256 ReLU,
gamma 0.99, tau 0.005, one update a step, automatic temperature, 100 random
warm-up steps), torch on one thread, the process pinned to one core. Every
`--eval-every` steps the deterministic policy plays `--eval-episodes`
episodes of a separately seeded copy of the task; a run is solved at the
first evaluation whose mean return reaches `--solved`. Wall-clock counts
training and evaluation alike. `saferl/...` ids need the package in python/
(`pip install ./python`); MuJoCo's need `pip install "gymnasium[mujoco]"`.
"""

import argparse
import json
import os
import platform
import sys
import time

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402


def make(env_id):
    if env_id.startswith("saferl/"):
        import saferl_envs  # noqa: F401 - registers the saferl/ ids
    return gym.make(env_id)


def evaluate(model, env, episodes, seed):
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            total += r
            done = term or trunc
        returns.append(total)
    return float(np.mean(returns))


def run(env_id, seed, args):
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    env, eval_env = make(env_id), make(env_id)
    env.reset(seed=seed)
    model = SAC("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    curve, solved = [], None
    t0 = time.perf_counter()

    class Evaluate(BaseCallback):
        def _on_step(self):
            nonlocal solved
            t = self.num_timesteps
            if t % args.eval_every == 0:
                mean = evaluate(self.model, eval_env, args.eval_episodes, 10_000 + 100 * seed)
                wall = time.perf_counter() - t0
                curve.append({"step": t, "return": mean, "wall_s": wall})
                print(f"{env_id} seed {seed}: step {t:>6}  return {mean:7.1f}  {wall:6.1f} s", file=sys.stderr)
                if solved is None and mean >= args.solved:
                    solved = {"step": t, "wall_s": wall}
            return True

    model.learn(total_timesteps=args.steps, callback=Evaluate())
    return {"env": env_id, "seed": seed, "curve": curve, "solved": solved, "wall_s": time.perf_counter() - t0}


def plot(runs, path, solved):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {}
    for r in runs:
        c = colours.setdefault(r["env"], f"C{len(colours)}")
        steps = [p["step"] for p in r["curve"]]
        ax.plot(steps, [p["return"] for p in r["curve"]], color=c, alpha=0.8,
                label=r["env"] if r["seed"] == runs[0]["seed"] else None)
    ax.axhline(solved, color="grey", ls=":", lw=1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("deterministic return")
    ax.set_title("Stable-Baselines3 SAC (defaults), one line a seed")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="+", required=True)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--solved", type=float, default=950.0)
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--cpu", type=int, default=None, help="pin to this core")
    ap.add_argument("--json", help="write the runs here")
    ap.add_argument("--plot", help="draw the curves here (.png)")
    args = ap.parse_args()
    if args.cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})

    import stable_baselines3
    import torch

    # Interleaved, so that a drift in the machine touches both tasks alike.
    runs = [run(env_id, seed, args) for seed in args.seeds for env_id in args.envs]
    summary = {}
    for env_id in args.envs:
        mine = [r for r in runs if r["env"] == env_id]
        hit = [r["solved"] for r in mine if r["solved"]]
        summary[env_id] = {
            "solved_runs": f"{len(hit)}/{len(mine)}",
            "steps_to_solve": [h["step"] for h in hit],
            "seconds_to_solve": [round(h["wall_s"], 1) for h in hit],
            "seconds_per_run": [round(r["wall_s"], 1) for r in mine],
        }
    out = {
        "command": " ".join(sys.argv),
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                    "cpu": args.cpu},
        "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
                     "gymnasium": gym.__version__},
        "summary": summary,
        "runs": runs,
    }
    text = json.dumps(out, indent=2)
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as f:
            f.write(text + "\n")
    if args.plot:
        plot(runs, args.plot, args.solved)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
