#!/usr/bin/env bash
# The learning comparison as run here: four lanes on the two cores, lowest priority, one thread
# per library. Lane a: ours (its seeds as one vmapped program), then SBX seed by seed from the
# first; lane b: SB3 from the first seed; lane c: SBX from the last; lane d: SB3 from the last. A
# seed that another lane is learning is skipped, so together they learn each seed once. A lane
# that is stopped resumes where it was: ours from its checkpoints, a peer at its first seed
# without a complete CSV. (Here lane d started once lane b had finished seed 0.)
set -euo pipefail
out=$(dirname "$0")
steps=${STEPS:-50000}; last=$((${SEEDS:-5} - 1))
up=$(seq -s, 0 "$last"); down=$(seq -s, "$last" -1 0)
run() { nice -n 19 python -m benchmarks.peers learn --one-thread --steps "$steps" --out "$out" \
          --work runs/peers-"$steps" "$@"; }
(run --trainer ours --seeds "0-$last"; run --trainer sbx --seeds "$up") >> "$out/lane-a.log" 2>&1 &
(run --trainer sb3 --seeds "$up") >> "$out/lane-b.log" 2>&1 &
(run --trainer sbx --seeds "$down") >> "$out/lane-c.log" 2>&1 &
(run --trainer sb3 --seeds "$down") >> "$out/lane-d.log" 2>&1 &
wait
python -m benchmarks.peers report "$out"
