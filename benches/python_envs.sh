#!/usr/bin/env bash
# saferl's tasks stepped from Python (the package in python/) against the same
# tasks from Rust and against their originals, in one session, each pinned to
# core 1; prints the BENCHMARKS.md table.
#   benches/python_envs.sh [out-dir]
# Needs a release build (cargo build --release --workspace --all-targets),
# PYTHON: a Python with saferl_envs, gymnasium[mujoco] (pip install ./python
# "gymnasium[mujoco]"), SG_PYTHON: one with Safety-Gymnasium 1.0.0 (its own
# venv: see scripts/bench_gym_envs.py).
set -euo pipefail
out=${1:-results/bench/python}
py=${PYTHON:-python3}
sg=${SG_PYTHON:-}
mkdir -p "$out"
steps=20000
taskset -c 1 target/release/examples/bench $steps 8 > "$out/rust.jsonl"
"$py" scripts/bench_gym_envs.py --saferl --steps $steps --vec 8 --cpu 1 > "$out/python-saferl.json"
"$py" scripts/bench_gym_envs.py --steps $steps --vec 8 --cpu 1 \
  --only pendulum inverted-pendulum reacher half-cheetah hopper walker2d ant > "$out/gymnasium-mujoco.json"
if [ -n "$sg" ]; then
  "$sg" scripts/bench_gym_envs.py --steps 2000 --vec 8 --cpu 1 \
    --only point-goal1 point-goal2 point-push1 point-push2 car-goal1 car-goal2 car-push1 car-push2 \
    > "$out/safety-gymnasium.json"
fi
"$py" - "$out" <<'PY'
import json, os, sys
out = sys.argv[1]
rust = {r["env"]: r for r in map(json.loads, open(f"{out}/rust.jsonl"))}
py = json.load(open(f"{out}/python-saferl.json"))["envs"]
orig = {}
for f in ("gymnasium-mujoco.json", "safety-gymnasium.json"):
    if os.path.exists(f"{out}/{f}"):
        orig.update({k: v for k, v in json.load(open(f"{out}/{f}"))["envs"].items() if "steps_per_s" in v})
print("| task | Rust | Rust, 8 copies | Python | Python, 8 copies (make_vec) | original | original, 8 copies | Python / original, single / 8 |")
print("| --- | ---: | ---: | ---: | ---: | --- | ---: | ---: |")
f = lambda x: f"{x:,.0f}"
for name, p in py.items():
    r, o = rust[name], orig.get(name)
    cells = [f"`{name}`", f(r["steps_per_s"]), f(r["vec"]["steps_per_s"]), f(p["steps_per_s"]), f(p["vec"]["steps_per_s"])]
    if o:
        cells += [f"{o['gym_id']} {f(o['steps_per_s'])}", f(o["vec"]["steps_per_s"]),
                  f"{p['steps_per_s'] / o['steps_per_s']:,.1f} / {p['vec']['steps_per_s'] / o['vec']['steps_per_s']:,.1f}"]
    else:
        cells += ["", "", ""]
    print("| " + " | ".join(cells) + " |")
PY
