#!/usr/bin/env bash
# Fills .whl/ (git-ignored) here with the wheels the device image lacks, for its Python 3.12 on
# x86-64 Linux; device calls carry it (`carry: [".whl", ...]`) and benchmarks/device_setup.sh
# installs it there. About 19 MB; with `peers`, also .whl-peers/ (SBX, Stable-Baselines3 and what
# they need beyond the image's PyTorch and JAX, for benchmarks/gpu_peers.sh), about 9 MB.
#
#   bash benchmarks/device_wheels.sh [peers]
#
# The versions are those the device runs were made with (pyproject.toml pins brax, mujoco and
# mujoco-mjx the same way). mujoco's own mujoco-studio and PyOpenGL are left out: nothing the
# trainer imports needs them (a viewer and a renderer), and a call carries 64 MiB at most, the
# checkout included. A wheel already in the folder is not fetched again. At the end it prints what
# a call carrying .whl sends, against that limit.
set -euo pipefail
cd "$(dirname "$0")/.."
fetch() {  # fetch FOLDER SPEC...: binary wheels for the device's interpreter, no dependencies
  local folder=$1; shift
  mkdir -p "$folder"
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_24_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 \
    -d "$folder" "$@" 2>&1 | grep -v "^WARNING: Location" || true
  shopt -s nocaseglob  # wheel names spell a project in either case
  for spec in "$@"; do  # pip's exit status is lost in the pipe: check that each wheel came
    local stem=${spec%%=*}
    compgen -G "$folder/${stem//-/_}-${spec#*==}-*.whl" > /dev/null \
      || { echo "device_wheels: no wheel of $spec in $folder" >&2; return 1; }
  done
}
fetch .whl brax==0.14.2 mujoco-mjx==3.17.0 mujoco==4.0.1 mujoco-core==4.0.1 \
  trimesh==5.2.5 jaxopt==0.8.5 ml-collections==1.1.0 glfw==2.11.1 tensorboardX==2.6.5 gymnasium==1.4.0 farama-notifications==0.0.4 cloudpickle==3.1.3 imageio==2.38.2
if [ "${1:-}" = peers ]; then
  fetch .whl-peers sbx-rl==0.28.0 stable-baselines3==2.9.2 tfp-nightly==0.26.0.dev20261128 \
    rich==15.0.0 markdown-it-py==4.4.0 mdurl==0.1.2 pygments==2.21.0 dm-tree==0.1.10 \
    decorator==5.3.2 gast==0.7.0 six==1.17.0 absl-py==2.5.1 attrs==26.1.0 wrapt==2.5.2
fi
# What a device call carrying the wheels sends: the checkout's files that git does not ignore, and
# the wheel folders (.whl-peers only with `peers`, for the calls that carry it).
folders=".whl"; [ "${1:-}" = peers ] && folders=".whl .whl-peers"
tree=$(git ls-files -z --cached --others --exclude-standard | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1)
wheels=$(du -scb $folders | tail -n 1 | cut -f1)
cache=0; [ -d .jax_cache_carry ] && cache=$(du -sb .jax_cache_carry | cut -f1)  # carried by every Table 3 call
limit=$((64 * 1024 * 1024)); mib=$((1024 * 1024))
echo "a call carrying $folders and .jax_cache_carry sends $(( (tree + wheels + cache) / mib )) MiB (checkout $(( tree / mib )), wheels $(( wheels / mib )), cache $(( cache / mib ))) of at most 64"
[ $((tree + wheels + cache)) -lt $limit ] || { echo "device_wheels: that is over the device's 64 MiB (keep only the autotuning results in .jax_cache_carry: experiments/device_queue.md)" >&2; exit 1; }
