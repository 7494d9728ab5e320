#!/usr/bin/env bash
# What decides whether a Table 3 cell fits the device's time (device tool, one call of ~9 min):
# the time per sequential step of the 40-member ant+sparse_ant program (per-chunk log lines), and the
# MJX step at the batch sizes a one-task (220 = 20 members x 11 environments) or two-task (440)
# program calls, with each task's own solver settings and with the line-search cap, and at 600 (a
# two-task program with num_envs=5: 40 members x 15 environments).
#
#   bash benchmarks/gpu_cell_probe.sh      (carry .whl; env: SWEEP_S, 170: seconds for the ant sweep;
#        BUDGET_S, 540: a benchmark that could end past this many seconds from the start is skipped;
#        SWEEP_SETTINGS: more --set flags for the sweep, e.g. "--set num_envs=5 --set steps_per_epoch=500")
#
# Writes $OUT/probe.txt (every timing line) and $OUT/probe.tgz (the sweep's files, the bench JSON).
set -u
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
out=${OUT:-/tmp}; log=$out/probe.txt; work=/tmp/probe; mkdir -p "$work"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$log"
s=$(date +%s)
timeout "${SWEEP_S:-170}" python3 -m mqes_jax.cli sweep experiments/table3.toml --tasks ant,sparse_ant --share-programs \
  --steps 20000 --set warmup_steps=2500 --set overlap_evaluation=true --set epochs_per_chunk=10 ${SWEEP_SETTINGS:-} \
  --out "$work/sweep" --no-progress --checkpoint-every 100000 > "$work/sweep.log" 2>&1
echo "ant sweep rc=$? wall_s=$(( $(date +%s) - s ))" | tee -a "$log"
grep -E "compil|epochs [0-9]+-[0-9]+|rror" "$work/sweep.log" | tail -n 25 | tee -a "$log"
bench() {  # TASK BATCHES TAG [FLAGS...]
  local task=$1 batches=$2 tag=$3; shift 3
  if (( $(date +%s) - s + 45 > ${BUDGET_S:-540} )); then echo "$task $tag: skipped (time)" | tee -a "$log"; return; fi
  timeout 45 python3 -m benchmarks.bench --gpu --task "$task" --only env --env-batches "$batches" \
    --min-time 2 --tag "$tag" --out "$work/bench" "$@" 2>&1 | grep -E "env step batch [0-9]|rror" \
    | sed "s/^/$task $tag: /" | tee -a "$log"
}
bench ant 220,440 own
bench hopper 220,440,600 own
bench hopper 220,440 ls4 --physics-ls-iterations 4
bench humanoidstandup 220 own
bench walker2d 220,440,600 own
echo "total wall_s=$(( $(date +%s) - s ))" | tee -a "$log"
(cd "$work" && find . -type f \( -name '*.json' -o -name '*.csv' -o -name '*.md' -o -name '*.log' \) -size -4M -print0 \
  | tar czf "$out/probe.tgz" --null -T -)
