#!/usr/bin/env bash
# Set up a virtual environment in .venv with torch, the test/benchmark tools, and eswn_ops
# built from this tree (the C++ CPU kernels; the CUDA kernels too when torch is a CUDA build
# and a GPU + nvcc are present, see setup.py). Safe to re-run: it only adds what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH_SPEC=${ESWN_TORCH:-torch==2.13.0}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
pip_install() { .venv/bin/python -m pip install -q --disable-pip-version-check "$@"; }
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  pip_install "$TORCH_SPEC"
fi
# triton==3.6 matches the GPU machines; its interpreter runs the Triton tests on the CPU.
pip_install numpy pytest hypothesis expecttest tqdm matplotlib ninja "triton==3.6.0" \
  "setuptools>=64" wheel
# --no-build-isolation: build against the torch installed above
pip_install --no-build-isolation -e .
.venv/bin/python -c "import eswn_ops, sys; sys.exit(0 if eswn_ops.LIB_LOADED else 1)" \
  || { echo "eswn_ops._C failed to load" >&2; exit 1; }
