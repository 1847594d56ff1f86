#!/usr/bin/env bash
# Wheels for a GPU machine whose image has torch, torchvision, numpy, OpenCV, h5py, pyarrow, safetensors, tqdm,
# tensorboard, matplotlib and psutil but not the rest of dpr's pure-Python dependencies (Python 3.12 there).
# Downloads, into .whl/ (git-ignored), the same versions this machine's .venv has. Used by pipelines/gpu_checks.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
PIP=".venv/bin/python -m pip"
names=(webdataset braceexpand tyro docstring-parser typeguard pydantic pydantic-core annotated-types typing-inspection zstandard simplejpeg)
specs=()
for n in "${names[@]}"; do
  v=$($PIP show "$n" 2>/dev/null | sed -n 's/^Version: //p')
  [ -n "$v" ] || { echo "device-wheels: $n is not installed in .venv (run make setup first)" >&2; exit 1; }
  specs+=("$n==$v")
done
mkdir -p .whl
$PIP download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d .whl "${specs[@]}"
ls .whl
