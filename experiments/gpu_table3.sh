#!/usr/bin/env bash
# Table 3 cells on one GPU (device tool): one sweep process per task set and group of algorithms, all at once.
#
#   bash experiments/gpu_table3.sh "TASKS TASKS ..." ["GROUP GROUP ..."]   (each TASKS comma separated,
#        or TASKS:GROUP, that set with its own group of algorithms;
#        its tasks' programs run one after another; TASKS sets apart, e.g. "sparse_hopper
#        walker2d,sparse_walker2d", run as processes at once, for use with MPS=1. Each GROUP is a
#        comma-separated list of algorithms run as one program with --share-programs; default
#        "sac,dsac,mqes_g,mqes_q": one program per task, 4 algorithms x 5 seeds as 20 members, so
#        one batched physics call per step serves all of them. A task and its sparse variant, e.g.
#        "ant,sparse_ant", are one program of 40 members: they step the same model. Without MPS,
#        programs at once take turns on the card)
#   env: SEEDS (10), DEADLINE_S (540: every run is stopped this many seconds after the start, so its
#        finished epochs come back within the device's 600 s per call), XLA_FLAGS (passed through),
#        XLA_PYTHON_CLIENT_MEM_FRACTION (with several processes, 0.9 / their number each: the share
#        of the card's memory each process's allocator may hold; one process alone has no cap),
#        SETTINGS ("": extra settings for every run, e.g. "--set overlap_evaluation=true", which
#        steps evaluation alongside training (the same numbers in about half the sequential steps;
#        worth it on MJX, not on the mujoco backend, where every simulation costs host time)),
#        CHECKPOINT_S (600: none within a call; each run stops itself, checkpointed, 15 s before
#        the deadline after its last chunk that, with that checkpoint, fits; a Humanoid program's
#        replay buffer is 34 GB, 40 members x 300k transitions x 2,860 B, and each checkpoint of
#        it writes most of that), MPS (1: start NVIDIA's multi-process service first, so the
#        processes' small kernels can run at once instead of taking turns (on an H200 for the
#        environment step, benchmarks/results/gpu-concurrency-h200-20261220/, and for two Table 3
#        programs, results/table3/README.md); if the service does not start or a jax process cannot
#        use the card under it, the call runs without it),
#        PACK_S (60: the archive below is rewritten this often, so a call cut at the device's limit
#        still returns what had finished), SWEEP_FILE (experiments/table3_gym.toml; the Brax-task
#        table: experiments/table3.toml with SETTINGS="--set overlap_evaluation=true"),
#        DETACH (0: each sweep runs inside the call and stops itself, checkpointed, before the
#        deadline; 1: each sweep runs in a process session of its own (setsid), which the device
#        leaves running after the call returns, for as long as the machine is held: the program
#        runs on between calls, with no checkpoint, read, compile or start-up at each call. The
#        call waits for it until its deadline, returns what has finished, and says how much is
#        left; the same call again on the warm machine waits for the same sweeps rather than
#        starting them, and returns them once they have finished. A fresh machine has none of
#        it: it starts them again. If a detached sweep is found ended between calls (the device
#        is documented to leave a process session running, but if it did not), that machine's
#        later calls run as DETACH=0. Needs MPS=0: the service stops with the call that started it)
#
# Results are those of `mqes-jax sweep`. An MJX step at a few environments is a long chain of small
# kernels; without MPS several processes take turns on the card (nvidia-smi at 100%), so N
# processes each run about N times slower than one alone (results/gpu-attempts/README.md). Each
# process writes its own run folder, .table3_work/<TASKS>-<GROUP>/ (a sweep's folder is written by
# one process at a time); `mqes-jax report` of the unpacked archives finds the cells in all of them.
# .table3_work/ is git-ignored: checkpoints hold the replay
# buffer, far too big to return). A warm device keeps that folder between calls, so a call made
# within its idle window resumes the cells from their last checkpoint; a fresh machine starts them
# again. The small files (config.json, metrics.csv, summary.json, the sweep's report) of each
# process this call started come back as $OUT/table3-<TASKS>-<GROUP>.tgz, one archive each (the
# device returns files of 16 MiB at most: three Table 3 processes in one archive are more; an
# archive of RETURN_LIMIT_BYTES (15000000) or more comes back in pieces, table3-<...>.tgz.0, .1,
# ..., that `cat` joins), and the logs as $OUT/table3-logs.tgz, under logs/<machine's first call,
# UTC>-<card>/ so that calls on other machines do not overwrite each other's (the device returns
# at most 8 files, 2 folders deep). Lay them into the tree here with
#   python -m experiments.unpack_table3 FILES_AT   (finished programs only, metrics.csv kept as
#   metrics.csv.xz: the checkout travels to the device, 64 MiB at most with the wheels)
# The compilation cache
# comes back as $OUT/jax_cache.tgz; what of it to keep in .jax_cache_carry here for later calls'
# `carry: [".whl", ".jax_cache_carry"]`: experiments/device_queue.md.
set -u
start=$(date +%s)
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
tasksets=$1; groups=${2:-"sac,dsac,mqes_g,mqes_q"}; seeds=${SEEDS:-10}; deadline=${DEADLINE_S:-540}
settings=${SETTINGS:-}; checkpoint_s=${CHECKPOINT_S:-600}
detach=${DETACH:-0}
if [ "$detach" = 1 ] && [ "${MPS:-0}" = 1 ]; then
  echo "DETACH=1 needs MPS=0: the service would stop at the end of this call, under sweeps still running" >&2; exit 2
fi
work=$PWD/.table3_work; logs=$work/logs; mkdir -p "$work" "$logs"
# The machine's logs are named once, at its first call: later calls on the warm machine add to them.
[ -e "$logs/.stamp" ] || echo "$(date -u +%Y%m%d-%H%M)-$(nvidia-smi --query-gpu=name --format=csv,noheader \
  | head -n 1 | tr -c 'A-Za-z0-9\n' '_' | sed 's/^NVIDIA_//; s/_*$//')" > "$logs/.stamp"
{ echo "call $(date -u '+%Y-%m-%d %H:%M') UTC: $0 $*"
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; host_line
  echo "XLA_FLAGS=${XLA_FLAGS:-}"; df -h "$work" | tail -n 1; } | tee -a "$logs/card.txt"
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 15 > "$logs/gpu_util-$(date +%H%M%S).csv" 2>&1 &
util_pid=$!
if [ "${MPS:-0}" = 1 ]; then
  if mps_start > "$logs/mps_start.txt" 2>&1; then echo "MPS on" | tee -a "$logs/card.txt"
  else echo "MPS did not start or could not serve a process ($logs/mps_start.txt): running without it" | tee -a "$logs/card.txt"; MPS=0
  fi
fi
max_back=${RETURN_LIMIT_BYTES:-15000000}  # the device returns files of 16 MiB at most
# This call's processes, by their run folders' names (the loop below starts one per name).
names=(); run_tasks=(); run_algos=()
for spec in $tasksets; do
  tasks=${spec%%:*}; set_groups=$groups
  [ "$spec" != "$tasks" ] && set_groups=${spec#*:}  # TASKS:ALGOS, that set's own group
  for a in $set_groups; do names+=("${tasks//,/_}-${a//,/_}"); run_tasks+=("$tasks"); run_algos+=("$a"); done
done
archive() {  # archive NAME FIND-ARGS...: $OUT/table3-NAME.tgz, replaced atomically, or in pieces
  local name=$1; shift
  local dest="$OUT/table3-$name.tgz"
  # tar's status 1: a file grew while it was read (metrics.csv is appended to; readers drop a
  # torn last line)
  (cd "$work" || exit 2; find "$@" | tar czf "$dest.part" --warning=no-file-changed --null -T - \
    --transform "s,^\./logs/,./logs/$(cat "$logs/.stamp")/,"; [ $? -le 1 ]) || return
  if [ "$(stat -c %s "$dest.part")" -lt "$max_back" ]; then
    mv -f "$dest.part" "$dest"; rm -f "$dest".[0-9]
  else  # too big to come back whole: pieces .0, .1, ... that `cat` joins again
    split -b "$max_back" -d -a 1 "$dest.part" "$dest.part." && rm -f "$dest.part" || return
    local piece; for piece in "$dest".part.[0-9]; do mv -f "$piece" "$dest.${piece##*.}"; done
    rm -f "$dest"
    echo "NOTE: table3-$name.tgz is $max_back bytes or more: it comes back in pieces, table3-$name.tgz.0, .1, ..." >&2
  fi
}
pack() {  # the small files of each of this call's processes, and the logs (a cut call returns the last whole ones)
  # Results at any size (a large archive comes back in pieces); only logs are capped.
  local name
  for name in "${names[@]}"; do
    [ -d "$work/$name" ] && archive "$name" "./$name" \( -name metrics.csv -o -name config.json \
      -o -name summary.json -o -path '*/report/*' \) -type f -print0
  done
  archive logs ./logs -type f -size -4M ! -name .stamp -print0
}
# The packer is the archive's only writer: at the end it is told to pack once more and stop.
rm -f "$work/.runs_done"
( while :; do
    for ((i = 0; i < ${PACK_S:-60}; i++)); do [ -e "$work/.runs_done" ] && break; sleep 1; done
    pack; [ -e "$work/.runs_done" ] && break
  done ) &
packer_pid=$!
# A warm machine keeps checkpoints of unfinished cells only until it is given back: name them, so
# a call for other tasks does not leave one behind unawares.
note_unfinished() {
  for ck in "$work"/*/*/*/checkpoints; do
    [ -d "$ck" ] || continue; run=${ck%/checkpoints}
    [ -e "$run/summary.json" ] || echo "NOTE: $1: ${run#$work/} (rerun its task to resume it)" | tee -a "$logs/card.txt"
  done
  local pidfile
  for pidfile in "$work"/*.pid; do
    running "$pidfile" || continue
    local name; name=$(basename "$pidfile" .pid)
    echo "NOTE: still running, detached: $name; $(steps_left "$logs/$name.log") (the same call again waits for it)" | tee -a "$logs/card.txt"
  done
}
running() {  # a detached sweep's pid file, its process alive (a zombie, ended but not yet reaped, is not)
  local pid; pid=$(cat "$1" 2>/dev/null) || return 1
  kill -0 "$pid" 2>/dev/null && [ "$(cut -d ' ' -f 3 "/proc/$pid/stat" 2>/dev/null)" != Z ]
}
steps_left() {  # a running sweep's log: its epochs done, and the seconds of steps left at its last chunk's rate
  python3 -m benchmarks.chunk_lines --left "$1" 2>/dev/null || printf "no chunk finished yet"
}
note_unfinished "unfinished, checkpointed"
# XLA's allocator grows by regions that double in size, taking what it can get of the card, so
# processes at once starve each other of memory (two Table 3 programs that need 19 and 35 GB
# filled an 80 GB card: benchmarks/results/table3-real-rates-h100-20261222/). Each gets an equal
# share, headroom left for the CUDA graphs XLA instantiates outside it, unless one is given.
if [ "${#names[@]}" -gt 1 ] && [ -z "${XLA_PYTHON_CLIENT_MEM_FRACTION:-}" ]; then
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(awk -v n="${#names[@]}" 'BEGIN { printf "%.2f", 0.9 / n }')
  export XLA_PYTHON_CLIENT_MEM_FRACTION
  echo "${#names[@]} processes: each may hold ${XLA_PYTHON_CLIENT_MEM_FRACTION} of the card's memory" | tee -a "$logs/card.txt"
fi
# A pid file whose process is gone was not removed by its sweep's end: the machine ended that
# sweep between calls. Then this machine's calls run checkpointed, as with DETACH=0.
if [ "$detach" = 1 ]; then
  for pidfile in "$work"/*.pid; do
    [ -e "$pidfile" ] && ! running "$pidfile" && { rm -f "$pidfile"; touch "$work/.detach_ended"; }
  done
  if [ -e "$work/.detach_ended" ]; then
    echo "NOTE: a detached sweep of this machine was ended between calls: running checkpointed, as DETACH=0" | tee -a "$logs/card.txt" >&2
    detach=0
  fi
fi
pids=()
left=$(( deadline - ($(date +%s) - start) ))
sweep_file=${SWEEP_FILE:-experiments/table3_gym.toml}
for i in "${!names[@]}"; do
  name=${names[$i]}; tasks=${run_tasks[$i]}; a=${run_algos[$i]}
  if [ "$detach" = 1 ]; then
    pidfile="$work/$name.pid"
    if running "$pidfile"; then
      echo "$name: still running, detached, since an earlier call: waiting for it" | tee -a "$logs/card.txt"; continue
    fi
    # No deadline and no checkpoint: the program runs on between calls until it ends. Its
    # standard streams leave the call's, so the call can return while it runs.
    setsid bash -c 'echo $$ > "$1"; s=$(date +%s)
      python3 -m mqes_jax.cli sweep "$2" --tasks "$3" --algos "$4" --share-programs --seeds "$5" \
        --out "$6" --no-progress $7 --checkpoint-every 1000000000 >> "$8" 2>&1
      echo "$3 $4 rc=$? wall_s=$(( $(date +%s) - s )) (detached)" >> "$9"; rm -f "$1"' _ \
      "$pidfile" "$sweep_file" "$tasks" "$a" "$seeds" "$work/$name" "$settings" "$logs/$name.log" \
      "$logs/walls.txt" < /dev/null > /dev/null 2>&1 &
    for _ in $(seq 50); do [ -e "$pidfile" ] && break; sleep 0.1; done
    echo "$name: started detached (pid $(cat "$pidfile" 2>/dev/null))" | tee -a "$logs/card.txt"
    continue
  fi
  (
    s=$(date +%s)
    # --stop-after: the sweep stops itself, checkpointed, after the last chunk that fits; timeout
    # is the fallback if a chunk overruns.
    timeout --signal=TERM "$left" python3 -m mqes_jax.cli sweep "$sweep_file" --tasks "$tasks" \
      --algos "$a" --share-programs --seeds "$seeds" --out "$work/$name" --no-progress $settings \
      --stop-after $(( left - 15 )) \
      --checkpoint-every "$checkpoint_s" >> "$logs/$name.log" 2>&1
    echo "$tasks $a rc=$? wall_s=$(( $(date +%s) - s ))" | tee -a "$logs/walls.txt"
  ) &
  pids+=($!)
done
if [ "$detach" = 1 ]; then  # wait for the detached sweeps until the call's deadline, packing meanwhile
  while (( $(date +%s) - start < deadline - 20 )); do
    alive=0; for name in "${names[@]}"; do running "$work/$name.pid" && alive=1; done
    [ "$alive" = 0 ] && break
    sleep 2
  done
else
  wait "${pids[@]}"  # the sweeps only: a bare `wait` would also wait for the nvidia-smi logger
fi
kill $util_pid 2>/dev/null  # (already gone if nvidia-smi could not run)
[ "${MPS:-0}" = 1 ] && mps_stop
echo "total wall_s=$(( $(date +%s) - start ))" | tee -a "$logs/walls.txt"
# What the checkpoints left on the disk (checkpoints of large programs are tens of GB)
{ echo "end of call: $(df -h "$work" | tail -n 1)"
  du -sh "$work"/*/*/*/checkpoints 2>/dev/null; } | tee -a "$logs/card.txt"
# Said at the end too (and packed), so a cell stopped at the deadline is not taken for finished.
note_unfinished "still unfinished after this call, checkpointed"
touch "$work/.runs_done"; wait "$packer_pid"
# The compilation cache, for later fresh machines (benchmarks/device_setup.sh); entries are
# zstd-compressed already.
if (cd "$JAX_COMPILATION_CACHE_DIR" && tar czf "$OUT/jax_cache.tgz.part" .) \
    && [ "$(stat -c %s "$OUT/jax_cache.tgz.part")" -lt "$max_back" ]; then
  mv -f "$OUT/jax_cache.tgz.part" "$OUT/jax_cache.tgz"
else
  rm -f "$OUT/jax_cache.tgz.part"; echo "NOTE: no compilation cache returned (none written, or $max_back bytes or more)" >&2
fi
ls -la "$OUT"/table3-*.tgz; tail -n 3 "$logs"/*.log
