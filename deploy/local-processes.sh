#!/usr/bin/env bash
# The roles of one run as separate processes on this machine, started by hand:
# what `saferl launch CONFIG` does, one line per process, so that each line can
# be moved to another terminal or host. The lines come from the same role table
# that `saferl run` and `saferl launch` use (`saferl launch CONFIG --print`);
# the learner listens on the rendezvous port and gets core 1, the rest core 0.
#   deploy/local-processes.sh configs/sac-pendulum.toml [port]
set -euo pipefail
config=${1:?usage: $0 CONFIG [port]}
port=${2:-17447}
bin=${SAFERL:-target/release/saferl}
out=runs/by-hand/$(date -u +%Y%m%d-%H%M%S)
mapfile -t lines < <("$bin" launch "$config" --port "$port" --out "$out" --print)
pids=()
for line in "${lines[@]}"; do
  echo "+ $line"
  eval "$line" &
  pids+=($!)
done
trap 'kill -INT "${pids[@]}" 2>/dev/null' INT TERM
wait "${pids[@]}"
echo "run folder: $out"
