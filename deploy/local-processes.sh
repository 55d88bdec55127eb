#!/usr/bin/env bash
# The roles of one run as separate processes on this machine, started by hand:
# what `saferl launch CONFIG` does, spelled out so that each line can be moved
# to another terminal or host. The learner gets core 1; actor and recorder core 0.
#   deploy/local-processes.sh configs/sac-pendulum.toml [port]
set -euo pipefail
config=${1:?usage: $0 CONFIG [port]}
port=${2:-17447}
bin=${SAFERL:-target/release/saferl}
out=runs/by-hand/$(date -u +%Y%m%d-%H%M%S)
mkdir -p "$out"
rv=tcp/127.0.0.1:$port
"$bin" learner "$config" --out "$out" --listen "$rv" --cpu 1 --summary "$out/summary.json" &
learner=$!
"$bin" record "$config" --out "$out" --connect "$rv" --listen tcp/127.0.0.1:0 --cpu 0 &
recorder=$!
"$bin" actor "$config" --out "$out" --connect "$rv" --listen tcp/127.0.0.1:0 --cpu 0 --id 0 &
actor=$!
"$bin" evaluator "$config" --connect "$rv" --listen tcp/127.0.0.1:0 --cpu 0 &
evaluator=$!
trap 'kill -INT $learner $recorder $actor $evaluator 2>/dev/null' INT TERM
wait $actor $learner $recorder $evaluator
echo "run folder: $out"
