#!/usr/bin/env bash
# Table 3's projection on one GPU (device tool): benchmarks/table3_projection.py for the task sets
# given, its projection.json and log returned under $OUT/proj.
#
#   bash benchmarks/gpu_projection.sh "TASKS TASKS ..." ["GROUP GROUP ..."] [more arguments]
#   (each TASKS comma separated, e.g. "gym_ant,gym_sparse_ant", one program, or TASKS:ALGOS, that
#   set with its own algorithms; each GROUP a comma-separated list of algorithms, one program each;
#   more arguments go to the benchmark, e.g. --set eval_every=1 --label before --gradient-steps)
#   env: LIMIT_S (560: the benchmark is stopped after this many seconds; the programs measured by
#        then are in projection.json, which is rewritten after each), CONCURRENT (0; 1: lanes,
#        separated by "|" in the first argument, e.g. "gym_hopper,gym_sparse_hopper gym_pusher |
#        gym_ant,gym_sparse_ant", each a process of its own that measures its programs one after
#        another, all lanes at once under NVIDIA's multi-process service, each writing
#        $OUT/proj/lane-N/projection.json: Table 3 run as lanes sharing the card and the host; each
#        lane's physics uses all host cores, as a sweep's does (a Batch's idle threads sleep), or
#        THREADS per lane)
#
# Merge a returned projection.json into the card's folder here with
# `python -m benchmarks.table3_projection --merge RETURNED.json --out benchmarks/results/...`.
set -u
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
mkdir -p "$OUT/proj"
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; echo "host cores: $(nproc)"; host_line; } \
  | tee -a "$OUT/proj/card.txt"
groups=()
[ -n "${2:-}" ] && groups=(--algo-groups "$2")
project() {  # OUT_DIR, then the benchmark's arguments
  local out=$1; shift
  timeout --signal=TERM "${LIMIT_S:-560}" python3 -m benchmarks.table3_projection --out "$out" "${groups[@]}" "$@"
}
if [ "${CONCURRENT:-0}" = 1 ]; then
  if mps_start > "$OUT/proj/mps_start.txt" 2>&1; then echo "MPS on" | tee -a "$OUT/proj/card.txt"
  else echo "MPS did not start ($OUT/proj/mps_start.txt): processes take turns on the card" | tee -a "$OUT/proj/card.txt"
  fi
  IFS='|' read -r -a lanes <<< "$1"
  threads=()
  [ -n "${THREADS:-}" ] && threads=(--set "physics_threads=$THREADS")
  i=0; pids=()
  for lane in "${lanes[@]}"; do
    i=$((i + 1))
    # shellcheck disable=SC2086  # a lane's task sets are words
    project "$OUT/proj/lane-$i" --tasks $lane --lane "$i" "${threads[@]}" "${@:3}" \
      > "$OUT/proj/lane-$i.log" 2>&1 &
    pids+=($!)
  done
  wait "${pids[@]}"
  mps_stop > /dev/null 2>&1
  grep -h -v -i "settotalmass\|^$" "$OUT"/proj/lane-*.log | tee -a "$OUT/proj/log.txt"
else
  project "$OUT/proj" --tasks $1 "${@:3}" 2>&1 | grep -v -i "settotalmass\|^$" | tee -a "$OUT/proj/log.txt"
fi
