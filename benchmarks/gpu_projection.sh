#!/usr/bin/env bash
# Table 3's projection on one GPU (device tool): benchmarks/table3_projection.py for the task sets
# given, its projection.json and log returned under $OUT/proj.
#
#   bash benchmarks/gpu_projection.sh "TASKS TASKS ..." ["GROUP GROUP ..."] [more arguments]
#   (each TASKS comma separated, e.g. "gym_ant,gym_sparse_ant", one program; each GROUP a
#   comma-separated list of algorithms, one program each; more arguments go to the benchmark,
#   e.g. --set eval_every=1 --label before --gradient-steps)
#   env: LIMIT_S (560: the benchmark is stopped after this many seconds; the programs measured by
#   then are in projection.json, which is rewritten after each)
#
# Merge the returned projection.json into the card's folder here with
# `python -m benchmarks.table3_projection --merge RETURNED.json --out benchmarks/results/...`.
set -u
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
mkdir -p "$OUT/proj"
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; echo "host cores: $(nproc)"; } \
  | tee "$OUT/proj/card.txt"
groups=()
[ -n "${2:-}" ] && groups=(--algo-groups "$2")
timeout --signal=TERM "${LIMIT_S:-560}" python3 -m benchmarks.table3_projection --tasks $1 "${groups[@]}" \
  --out "$OUT/proj" "${@:3}" 2>&1 | grep -v -i "settotalmass\|^$" | tee "$OUT/proj/log.txt"
