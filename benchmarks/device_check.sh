#!/usr/bin/env bash
# The GPU check of issue 28, one command (docs in benchmarks/device_check.py):
#   bash benchmarks/device_check.sh           # full sizes; under 8 minutes on one H100 / H200
#   bash benchmarks/device_check.sh --quick   # smoke sizes (a CPU machine: says there is no GPU)
# Writes benchmarks/results/gpu.md (after every part, so a cut-short run keeps what it measured).
# Needs a jax with CUDA for the GPU figures (pip install "jax[cuda12]==$(pip show jax | sed -n
# 's/^Version: //p')"); without one the GPU column says "not measured" with the reason.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python}"
# 440 s of parts, each worker's timeout the time left; the outer timeout is the last resort
exec timeout 475 "$PYTHON" benchmarks/device_check.py --budget 440 "$@"
