#!/usr/bin/env bash
# How processes share one GPU: N copies of the environment-step benchmark at once, without and with
# NVIDIA's multi-process service (MPS). Seen on an H200 (2026-12-14): six training processes took
# turns on the card; this measures whether MPS lets their small kernels run side by side.
#
#   bash benchmarks/results/gpu-concurrency-h200-20261220/gpu_concurrency.sh [TASK] [BATCH] ["N N ..."]   (defaults: hopper 55 "1 2 4")
#
# Each copy reports its own ms per batched step (a jitted scan of the task's step); the timed windows
# are long (--min-time 8) so that the copies' windows overlap. Writes $OUT/concurrency.txt.
set -u
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # each copy would otherwise reserve 75% of the card
task=${1:-hopper}; batch=${2:-55}; counts=${3:-"1 2 4"}
out=${OUT:-/tmp}/concurrency.txt
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$out"
run_copies() {  # $1: label, $2: number of copies
  local pids=() i
  for i in $(seq 1 "$2"); do
    python3 -m benchmarks.bench --gpu --task "$task" --only env --env-batches "$batch" --min-time 8 \
      --out /tmp/concurrency_runs 2>&1 | grep "env step batch [0-9]" | sed "s/^/$1 copies=$2 copy=$i: /" >> "$out" &
    pids+=($!)
  done
  wait "${pids[@]}"
}
for n in $counts; do run_copies "mps=off" "$n"; done
if mps_start; then
  for n in $counts; do run_copies "mps=on" "$n"; done
  mps_stop
else
  echo "MPS could not start" | tee -a "$out"
fi
cat "$out"
