#!/usr/bin/env bash
# The figures of BENCHMARKS.md, in one session, each pinned to one core.
#   benches/run_all.sh [out-dir]    (needs: a release build; torch for the comparison)
set -euo pipefail
out=${1:-results/bench}
bin=${SAFERL:-target/release/saferl}
py=${PYTHON:-python3}
mkdir -p "$out"
taskset -c 1 "$bin" bench nn --json --seconds 4 > "$out/nn.json"
taskset -c 1 "$py" benches/torch_update.py --seconds 4 > "$out/torch.json"
taskset -c 1 "$py" benches/torch_firl.py --updates 3 > "$out/torch-firl.json"
taskset -c 1 "$bin" bench codec --json --seconds 2 > "$out/codec.json"
for env in pendulum inverted-pendulum; do
  taskset -c 1 "$bin" bench env "$env" --json --seconds 2 > "$out/env-$env.json"
  taskset -c 1 "$bin" bench env "$env" --json --seconds 2 --vec 8 > "$out/env-$env-vec8.json"
done
# The planner measures one core and two threads itself: leave both cores free.
"$bin" bench planner --json --seconds 8 > "$out/planner.json"
taskset -c 1 "$py" benches/torch_planner.py --seconds 8 > "$out/torch_planner.json"
echo "wrote $out"
