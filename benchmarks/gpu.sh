#!/usr/bin/env bash
# The speed benchmark on a CUDA machine, in one command:
#
#     bash benchmarks/gpu.sh [extra benchmarks/speed.py options]
#
# Checks that torch sees a CUDA device, runs the CUDA tests (tests/test_cuda.py) and the sparse tests, then
# benchmarks/speed.py --device cuda. Writes benchmarks/results/speed_cuda.{md,json} and the logs
# benchmarks/results/speed_cuda_tests.log and speed_cuda.log. PYTHON selects the interpreter (default python).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
mkdir -p benchmarks/results
"$PYTHON" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'gpu.sh: torch sees no CUDA device')"
"$PYTHON" -c "import torch; print(torch.__version__, torch.cuda.get_device_name(0))" | tee benchmarks/results/speed_cuda.log
"$PYTHON" -m pytest -q tests/test_cuda.py tests/test_sparse.py 2>&1 | tee benchmarks/results/speed_cuda_tests.log
"$PYTHON" benchmarks/speed.py --device cuda "$@" 2>&1 | tee -a benchmarks/results/speed_cuda.log
