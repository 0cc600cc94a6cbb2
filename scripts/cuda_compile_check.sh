#!/usr/bin/env bash
# Compile and link the CUDA kernels on a machine without a GPU, against a CUDA build of torch,
# then load the library and check that every op has a CUDA kernel registered. Used by CI.
#   ESWN_CUDA_VENV   venv holding a CUDA torch (default: /opt/venv-cuda when it holds one,
#                    else .venv-cuda, created if missing: ~7 GB)
#   ESWN_CUDA_TORCH  the torch to install there (default torch==2.14.1, a CUDA 13.0 build)
set -euo pipefail
cd "$(dirname "$0")/.."
has_cuda_torch() {
  "$1/bin/python" -c "import torch, sys; sys.exit(0 if torch.version.cuda else 1)" 2>/dev/null
}
VENV=${ESWN_CUDA_VENV:-}
if [ -z "$VENV" ]; then
  if has_cuda_torch /opt/venv-cuda; then VENV=/opt/venv-cuda
  else VENV=.venv-cuda; fi
fi
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; fi
if ! has_cuda_torch "$VENV"; then
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check \
    "${ESWN_CUDA_TORCH:-torch==2.14.1}" numpy ninja "setuptools>=64" wheel
fi
# only when missing: the venv may be shared (ESWN_CUDA_VENV), and a reinstall needs the network
if ! "$VENV/bin/python" -c "import ninja, setuptools, wheel" 2>/dev/null; then
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check ninja "setuptools>=64" wheel
fi
# nvcc on PATH may be a wrapper script: find the toolkit root from the real binary it runs.
NVCC=$(command -v nvcc)
REAL=$(grep -o '/[^ ]*/bin/nvcc' "$NVCC" 2>/dev/null | head -1 || true)
[ -n "$REAL" ] || REAL=$(readlink -f "$NVCC")
export CUDA_HOME=${CUDA_HOME:-$(dirname "$(dirname "$REAL")")}
SITE=$("$VENV/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
NVINC=$(ls -d "$SITE"/nvidia/cu*/include 2>/dev/null | head -1 || true)
export CPATH=${NVINC}${CPATH:+:$CPATH}
export PATH="$CUDA_HOME/bin:$PATH" FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export MAX_JOBS=${MAX_JOBS:-2}
OUTDIR=$(mktemp -d)
trap 'rm -rf "$OUTDIR"' EXIT  # build objects are ~90 MB; CI runs this on every push
echo "CUDA_HOME=$CUDA_HOME CPATH=$CPATH"
"$VENV/bin/python" setup.py -q build_ext --build-temp "$OUTDIR/tmp" --build-lib "$OUTDIR/lib"
SO=$(ls "$OUTDIR"/lib/eswn_ops/_C*.so)
"$VENV/bin/python" - "$SO" <<'PY'
import sys, torch
torch.ops.load_library(sys.argv[1])
ops = ["radius_edges", "radius_edges_backward", "segment_max", "segment_max_backward",
       "linear_segment_max", "linear_segment_max_backward", "segment_mean_gather",
       "segment_softmax", "segment_softmax_backward"]
missing = [o for o in ops for k in ("CPU", "CUDA")
           if not torch._C._dispatch_has_kernel_for_dispatch_key(f"eswn_ops::{o}", k)]
if missing:
    sys.exit(f"ops without a kernel: {missing}")
print(f"CUDA build OK: {len(ops)} ops with CPU and CUDA kernels in {sys.argv[1]}")
PY
