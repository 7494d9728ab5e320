source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,driver_version --format=csv
T="python3 -m mqes_jax.cli train --seeds 5 --steps 4000 --warmup-steps 1000 --epochs-per-chunk 10"
s=$(date +%s); $T --task hopper --algo mqes_g --out $OUT/p1/mqes_g > $OUT/p1.log 2>&1; echo p1 wall $(( $(date +%s)-s ))
s=$(date +%s); XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL $T --task hopper --algo mqes_g --out $OUT/cb/mqes_g > $OUT/cb.log 2>&1; echo cb wall $(( $(date +%s)-s ))
s=$(date +%s); for a in sac dsac mqes_g mqes_q; do $T --task hopper --algo $a --out $OUT/p4/$a > $OUT/p4_$a.log 2>&1 & done; wait; echo p4 wall $(( $(date +%s)-s ))
s=$(date +%s); for t in hopper walker2d; do for a in sac dsac mqes_g mqes_q; do $T --task $t --algo $a --out $OUT/p8/$t-$a > $OUT/p8_$t-$a.log 2>&1 & done; done; wait; echo p8 wall $(( $(date +%s)-s ))
for f in $(find $OUT -name summary.json); do echo $f; python3 -c "import json,sys; d=json.load(open('$f')); print(d['compile_s'], d['run_s'], d['env_steps_per_s'], d['final_eval_return'])"; done
tail -3 $OUT/cb.log
