#!/usr/bin/env bash
# Configure + build + ctest the CMake (LibTorch) build of eswn_ops, install it, then build and
# run the find_package consumer of csrc/tests/consumer against the installed package.
#
#   scripts/cmake_test.sh [PYTHON]        # PYTHON: an interpreter with torch (default: $PYTHON,
#                                         # else ./.venv/bin/python, else python3)
# Environment: WORK_DIR (default: a fresh temporary directory, removed on success unless
# KEEP_WORK_DIR=1), CMAKE_BUILD_TYPE (Release), ESWN_WITH_CUDA (OFF), CMAKE_GENERATOR (Ninja
# when ninja is on PATH), JOBS (parallel build jobs).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${1:-${PYTHON:-}}"
if [[ -z "$PY" ]]; then
  if [[ -x "$ROOT/.venv/bin/python" ]]; then PY="$ROOT/.venv/bin/python"; else PY=python3; fi
fi
TORCH_PREFIX="$("$PY" -c 'import torch; print(torch.utils.cmake_prefix_path)')"
echo "== torch $("$PY" -c 'import torch; print(torch.__version__)') from $TORCH_PREFIX"

if [[ -n "${WORK_DIR:-}" ]]; then
  mkdir -p "$WORK_DIR"
  WORK="$WORK_DIR"
  CLEAN=0
else
  WORK="$(mktemp -d "${TMPDIR:-/tmp}/eswn_cmake.XXXXXX")"
  CLEAN=$([[ "${KEEP_WORK_DIR:-0}" == 1 ]] && echo 0 || echo 1)
fi
BUILD="$WORK/build"; PREFIX="$WORK/install"; CONSUMER="$WORK/consumer"
rm -rf "$BUILD" "$PREFIX" "$CONSUMER"

GEN=()
if [[ -n "${CMAKE_GENERATOR:-}" ]]; then
  GEN=(-G "$CMAKE_GENERATOR")
elif command -v ninja >/dev/null 2>&1; then
  GEN=(-G Ninja)
fi
JOBS_ARG=()
[[ -n "${JOBS:-}" ]] && JOBS_ARG=(--parallel "$JOBS")

echo "== configure ($BUILD)"
cmake -S "$ROOT" -B "$BUILD" "${GEN[@]}" \
  -DCMAKE_PREFIX_PATH="$TORCH_PREFIX" \
  -DCMAKE_BUILD_TYPE="${CMAKE_BUILD_TYPE:-Release}" \
  -DESWN_WITH_CUDA="${ESWN_WITH_CUDA:-OFF}" \
  -DESWN_BUILD_TESTS=ON
echo "== build"
cmake --build "$BUILD" "${JOBS_ARG[@]}"
echo "== ctest"
(cd "$BUILD" && ctest --output-on-failure)

echo "== install ($PREFIX)"
cmake --install "$BUILD" --prefix "$PREFIX"
test -f "$PREFIX/include/eswn_ops/eswn_ops.h"
test -f "$PREFIX/lib/cmake/eswn_ops/eswn_opsConfig.cmake" || \
  test -f "$PREFIX/lib64/cmake/eswn_ops/eswn_opsConfig.cmake"

echo "== consumer (find_package(eswn_ops))"
cmake -S "$ROOT/csrc/tests/consumer" -B "$CONSUMER" "${GEN[@]}" \
  -DCMAKE_PREFIX_PATH="$PREFIX;$TORCH_PREFIX" \
  -DCMAKE_BUILD_TYPE="${CMAKE_BUILD_TYPE:-Release}"
cmake --build "$CONSUMER" "${JOBS_ARG[@]}"
(cd "$CONSUMER" && ctest --output-on-failure)

echo "== all CMake checks passed"
if [[ "$CLEAN" == 1 ]]; then rm -rf "$WORK"; else echo "(kept $WORK)"; fi
