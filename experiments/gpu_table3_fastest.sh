#!/usr/bin/env bash
# One Table 3 program on one GPU (device tool), under the scheduling settings that project fastest
# on this machine: each candidate below is projected (benchmarks/gpu_projection.sh, a minute or
# less each), the one with the fewest projected minutes is chosen if it beats the plain order by
# MARGIN, and experiments/gpu_table3.sh runs the program with it for what is left of the call's
# deadline.
#
#   bash experiments/gpu_table3_fastest.sh "TASKS:ALGOS"   (one program, e.g. "gym_ant,gym_sparse_ant:mqes_g,mqes_q")
#   env: DEADLINE_S (545: the whole call, projections included), LIMIT_S (100: each projection's
#        cap), CANDIDATES (the labels below to project, space separated: "plain overlap_physics";
#        overlap_both projected 1.7 times slower on an H200, so it is projected only if named),
#        MARGIN (0.1: another setting is taken only if it projects this share fewer minutes than
#        plain; one machine's 2-epoch projections of one program vary by about 10%,
#        benchmarks/results/overlap-physics-h200-20261225/)
#
# The candidates change only the order of work on the host and the card, never a number: each is
# tested bit for bit against the plain order (tests/test_overlap_physics.py). A run keeps the
# settings it started with, so a resumed program (a checkpoint in .table3_work, or with DETACH=1
# a sweep still running since an earlier call) skips the projections and runs with the settings
# its config records.
#   plain            the physics, then the gradient step
#   overlap_physics  the gradient step computed while the host steps the physics
#   overlap_both     that, and each epoch's evaluation episodes stepped in the next epoch's calls
#   threads_8, threads_12  the plain order with the host's physics on 8 or 12 threads instead of
#                    one per core (the rest left to the device runtime's and JAX's own threads)
# The projections come back under $OUT/proj (projection.json, log.txt, choice.txt), the run's
# results as gpu_table3.sh returns them.
set -u
start=$(date +%s)
source benchmarks/device_setup.sh || exit 1  # (the calls below skip its install)
spec=$1; deadline=${DEADLINE_S:-545}
declare -A settings_of=(
  [plain]=""
  [overlap_physics]="--set overlap_physics=true"
  [overlap_both]="--set overlap_physics=true --set overlap_evaluation=true"
  [threads_8]="--set physics_threads=8"
  [threads_12]="--set physics_threads=12"
)
candidates=${CANDIDATES:-"plain overlap_physics"}
for label in $candidates; do
  [ -n "${settings_of[$label]+set}" ] || { echo "unknown candidate '$label': valid are ${!settings_of[*]}" >&2; exit 2; }
done
tasks=${spec%%:*}; algos=${spec#*:}
name="${tasks//,/_}-${algos//,/_}"
mkdir -p "$OUT/proj"
resumed=$(find ".table3_work/$name" -path '*/checkpoints' -type d 2>/dev/null | head -n 1)
[ -e ".table3_work/$name.pid" ] && resumed=detached  # (DETACH=1) still running since an earlier call
if [ -n "$resumed" ]; then
  chosen=$(python3 - "$name" <<'EOF'
import json, pathlib, sys
configs = sorted(pathlib.Path(".table3_work", sys.argv[1]).glob("**/config.json"))
config = json.loads(configs[0].read_text()) if configs else {}
flags = [f"--set {k}=true" for k in ("overlap_physics", "overlap_evaluation") if config.get(k) is True]
flags += [f"--set physics_threads={config['physics_threads']}"] if config.get("physics_threads") else []
print(" ".join(flags))
EOF
)
  echo "resuming $name: its recorded settings '${chosen}'" | tee -a "$OUT/proj/choice.txt"
else
  for label in $candidates; do
    # shellcheck disable=SC2086  # settings are words
    LIMIT_S=${LIMIT_S:-100} bash benchmarks/gpu_projection.sh "$spec" "" --epochs-per-chunk 2 \
      ${settings_of[$label]} --label "$label"
  done
  best=$(python3 -m benchmarks.table3_projection --fastest "$OUT/proj/projection.json" --margin "${MARGIN:-0.1}")
  chosen=${settings_of[$best]}
  echo "projected minutes by settings: $(python3 -c "import json; print(json.load(open('$OUT/proj/projection.json'))['minutes_by_label'])"); running with $best ('$chosen')" \
    | tee -a "$OUT/proj/choice.txt"
fi
left=$(( deadline - ($(date +%s) - start) ))
SETTINGS="${SETTINGS:-} $chosen" DEADLINE_S=$left bash experiments/gpu_table3.sh "$spec"
