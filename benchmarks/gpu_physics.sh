#!/usr/bin/env bash
# The physics-backend benchmarks on a GPU host (device tool; carry .whl):
#
#   bash benchmarks/gpu_physics.sh [env] [loop] [agreement]
#
# env: the environment step of gym_hopper, gym_ant and gym_humanoid at 1, 20 and 40 members on the
# mujoco backend (with the host's Batch.step alone), and with ENV_MJX=1 gym_hopper and gym_ant at 1 and
# 40 on mjx.
# loop: the 40-member Table 3 program (4 algorithms x 5 seeds x the task and its sparse variant)
# per loop iteration on gym_hopper and gym_ant, on the backends in LOOP_BACKENDS (default mujoco).
# ENV_TASKS, ENV_MEMBERS and LOOP_TASKS narrow what runs. Results: $OUT/physics/<mode>/ and
# $OUT/physics/log.txt.
set -u
source benchmarks/device_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
out=$OUT/physics; mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee -a "$out/log.txt"
nproc | sed 's/^/host cpus: /' | tee -a "$out/log.txt"
for mode in "${@:-env loop}"; do
  case $mode in
    env)
      python3 -m benchmarks.physics_backends env --tasks "${ENV_TASKS:-gym_hopper,gym_ant,gym_humanoid}" \
        --backends mujoco --members "${ENV_MEMBERS:-1,20,40}" --out "$out/mujoco" 2>&1 | grep -v -i warp | tee -a "$out/log.txt"
      [ "${ENV_MJX:-0}" = 1 ] && python3 -m benchmarks.physics_backends env --tasks gym_hopper,gym_ant --backends mjx \
        --members 1,40 --out "$out/mjx" 2>&1 | grep -v -i warp | tee -a "$out/log.txt" ;;
    loop)
      python3 -m benchmarks.physics_backends loop --tasks "${LOOP_TASKS:-gym_hopper,gym_ant}" --backends "${LOOP_BACKENDS:-mujoco}" \
        --out "$out/loop" 2>&1 | grep -v -i warp | tee -a "$out/log.txt" ;;
    agreement)
      python3 -m benchmarks.physics_backends agreement --tasks gym_hopper,gym_walker2d,gym_halfcheetah,gym_ant,gym_pusher \
        --out "$out/agreement" 2>&1 | grep -v -i warp | tee -a "$out/log.txt" ;;
  esac
done
