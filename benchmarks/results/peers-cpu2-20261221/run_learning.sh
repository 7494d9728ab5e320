#!/usr/bin/env bash
# The learning comparison as run here: one job at a time, lowest priority, one thread per library.
# Ours runs its seeds as one vmapped program; SBX and SB3 alternate seed by seed, so that a run
# cut short leaves both with the same seeds. STEPS and SEEDS: see README.md.
set -euo pipefail
out=$(dirname "$0")
steps=${STEPS:-50000}; last=$((${SEEDS:-5} - 1))
run() { nice -n 19 python -m benchmarks.peers learn --one-thread --steps "$steps" --out "$out" "$@"; }
run --trainer ours --seeds "0-$last"
for seed in $(seq 0 "$last"); do
  run --trainer sbx --seeds "$seed"
  run --trainer sb3 --seeds "$seed"
done
python -m benchmarks.peers report "$out"
