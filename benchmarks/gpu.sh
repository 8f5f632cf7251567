#!/usr/bin/env bash
# The GPU benchmark in one command (issue 15 item 5): the paper preset's training step (batch 4),
# inference FPS of each tower and peak memory at 3072 and 4096 point tokens, fp32 vs bf16.
# Under 5 minutes on one H100; writes benchmarks/results/gpu_bench.{json,md} (or --out DIR).
#   benchmarks/gpu.sh            # on a machine with a CUDA GPU
#   benchmarks/gpu.sh --smoke    # the tiny preset on the CPU: checks that the script runs
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
exec timeout "${GPU_BENCH_TIMEOUT:-300}" "$PY" benchmarks/bench_gpu.py "$@"
