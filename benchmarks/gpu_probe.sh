#!/usr/bin/env bash
# Device probe: is one run latency-bound, do concurrent processes share the card, do XLA command
# buffers for while loops help? hopper, 5 seeds, 4000 steps (1000 warm-up), paper protocol.
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
T="python3 -m mqes_jax.cli train --task hopper --seeds 5 --steps 4000 --warmup-steps 1000 --epochs-per-chunk 10 --no-progress"
s=$(date +%s); $T --algo mqes_g --out $OUT/p1/mqes_g > $OUT/p1.log 2>&1; echo p1 wall $(( $(date +%s)-s ))
s=$(date +%s); for a in sac dsac mqes_g mqes_q; do $T --algo $a --out $OUT/p4/$a > $OUT/p4_$a.log 2>&1 & done; wait; echo p4 wall $(( $(date +%s)-s ))
s=$(date +%s); XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL $T --algo mqes_g --out $OUT/cb/mqes_g > $OUT/cb.log 2>&1; echo cb wall $(( $(date +%s)-s ))
for f in $(find $OUT -name summary.json | sort); do python3 -c "import json; d=json.load(open('$f')); print('$f', 'compile', d['compile_s'], 'run', d['run_s'], 'sps', d['env_steps_per_s'], d['final_eval_return'])"; done
find $OUT -name 'checkpoints' -prune -exec rm -rf {} \; ; tail -2 $OUT/cb.log
