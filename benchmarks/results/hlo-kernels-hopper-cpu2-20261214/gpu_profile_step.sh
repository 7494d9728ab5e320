#!/usr/bin/env bash
# Where a task's MJX step spends its time on the GPU (device tool): the environment-step benchmark at one
# batch size under Nsight Systems (kernel names, counts and times, if `nsys` is on the image), plus
# XLA's optimized HLO of the compiled step for reading here (kernels per loop body).
#
#   bash benchmarks/results/hlo-kernels-hopper-cpu2-20261214/gpu_profile_step.sh [TASK] [BATCH] [EXTRA BENCH FLAGS...]   (defaults: hopper 55)
#
# Writes $OUT/profile-TASK.txt (nsys's kernel summary, or why there is none) and $OUT/hlo-TASK.tgz.
set -u
source benchmarks/device_setup.sh || exit 1
unset JAX_COMPILATION_CACHE_DIR  # a cached executable would skip the HLO dump
task=${1:-hopper}; batch=${2:-55}; shift $(( $# < 2 ? $# : 2 ))
out=${OUT:-/tmp}; dump=/tmp/hlo-$task; rm -rf "$dump"
bench=(python3 -m benchmarks.bench --gpu --task "$task" --only env --env-batches "$batch" --min-time 1
       --out /tmp/profile_runs "$@")
if command -v nsys >/dev/null; then
  nsys profile -o /tmp/profile-$task --force-overwrite true --stats=false "${bench[@]}" > /dev/null 2>&1
  nsys stats --report cuda_gpu_kern_sum --format csv /tmp/profile-$task.nsys-rep > "$out/profile-$task.txt" 2>&1 \
    || echo "nsys stats failed" >> "$out/profile-$task.txt"
else
  echo "no nsys on this image" > "$out/profile-$task.txt"
fi
XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=$dump --xla_dump_hlo_as_text --xla_dump_hlo_module_re=.*roll.*" \
  "${bench[@]}" 2>&1 | grep "env step batch [0-9]" | tee -a "$out/profile-$task.txt"
(cd /tmp && find "hlo-$task" -name '*after_optimizations.txt' | tar czf "$out/hlo-$task.tgz" -T -)
ls -la "$out"
