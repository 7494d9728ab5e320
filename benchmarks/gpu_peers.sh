#!/usr/bin/env bash
# The peers' speed rows on a GPU host (device tool; carry .whl and .whl-peers, which holds SBX,
# Stable-Baselines3 and what they need beyond the device's own PyTorch and JAX: `bash
# benchmarks/device_wheels.sh peers`):
#
#   bash benchmarks/gpu_peers.sh [more arguments for `python -m benchmarks.peers speed`]
#
# Ours and SBX run on the GPU (JAX's default device), SB3 on the GPU too (--sb3-device cuda) and,
# in a second pass (SB3 alone: --seeds "" runs none of ours), on the host (--sb3-device cpu: SB3's
# MLPs are small). Results:
# $OUT/peers/{gpu,sb3-cpu}/speed.json and $OUT/peers/log.txt.
set -u
source benchmarks/device_setup.sh || exit 1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
  .whl-peers/*.whl || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
out=$OUT/peers; mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee -a "$out/log.txt"
python3 -m benchmarks.peers speed --sb3-device cuda --out "$out/gpu" "$@" 2>&1 | tee -a "$out/log.txt"
python3 -m benchmarks.peers speed --peers sb3 --seeds "" --sb3-device cpu --out "$out/sb3-cpu" "$@" 2>&1 | tee -a "$out/log.txt"
