#!/usr/bin/env bash
# Downloads, on a machine with network, the wheels that benchmarks/gpu_check.sh installs on a GPU machine without
# one (Python 3.12, Linux x86_64; that machine already has jax with its CUDA plugin, flax, optax and orbax).
#   bash benchmarks/download_wheels.sh          # -> .whl/ (ignored by git; carried to the GPU machine)
set -euo pipefail
cd "$(dirname "$0")/.."
PIP="${PIP:-.venv/bin/pip}"
mkdir -p .whl
# Only what the GPU machine lacks; pip resolves their dependencies for Python 3.12 as well.
"$PIP" download --dest .whl --only-binary=:all: --python-version 3.12 --implementation cp --abi cp312 \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
  --platform any \
  ml-collections==1.1.0 grain==0.2.18 tensorflow-datasets==4.9.10 array-record==0.8.6 \
  opencv-python-headless==5.1.0.95 tqdm==4.70.1 safetensors==0.8.0 absl-py==2.5.1
du -sh .whl
