#!/usr/bin/env bash
# The GPU suite, in one call on the device machine (see docs/gpu_suite.md):
#   build the extension with CUDA for the card's torch, run the CUDA tests (the pytest suite,
#   whose backend matrix now includes cuda-compiled and cuda-triton; the standalone CUDA
#   self-check; the fused-layer and Triton tests), the op self-check under compute-sanitizer
#   memcheck, then the GPU benchmarks. Logs go to $OUT, benchmark JSON/PNG to $OUT/json,
#   packed into $OUT/json.tgz at the end (the device tool returns at most 8 files).
# Usage: bash scripts/gpu_suite.sh [build|test|memcheck|large|bench|tune|quality|sweep|ncu|all]...
#   (default: all = every step but quality, sweep and ncu)
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-benchmarks/out/gpu}
mkdir -p "$OUT"
LOG="$OUT/suite.log"
J="$OUT/json"; mkdir -p "$J"   # benchmark JSON / PNG, packed into json.tgz at the end
export PYTHONUNBUFFERED=1 ESWN_OPS_QUIET=1
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
steps=("$@"); [ ${#steps[@]} -eq 0 ] && steps=(all)
has() { for s in "${steps[@]}"; do { [ "$s" = "$1" ] || { [ "$s" = all ] && [[ " quality sweep ncu " != *" $1 "* ]]; }; } && return 0; done; return 1; }
say() { echo "=== $* ($(date +%T))" | tee -a "$LOG"; }
status=0
# the segment-op v2 kernels run only where this tree has them (ESWN_SEG_VARIANT in the host code)
if grep -q ESWN_SEG_VARIANT csrc/cuda/segment_ops.cu; then HAS_SEG_V2=true; else HAS_SEG_V2=false; fi

# every step needs the extension built for this card, so the build runs whatever the steps
# (a no-op where it is built): a call may land on a fresh machine even right after `status`
# said warm, and on 2026-12-24 one that left the build out benchmarked without the CUDA ops
say build
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>&1 | tee -a "$LOG"
python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)" 2>&1 | tee -a "$LOG"
if ! python -c "import eswn_ops, sys; sys.exit(0 if eswn_ops.compiled_has_cuda() else 1)" 2>/dev/null; then
  FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=${MAX_JOBS:-16} \
    python setup.py -q build_ext --inplace >> "$LOG" 2>&1 || { say BUILD FAILED; tail -60 "$LOG"; exit 1; }
fi
python -c "import eswn_ops; print('compiled CUDA kernels:', eswn_ops.compiled_has_cuda(), 'triton:', eswn_ops.triton_available())" 2>&1 | tee -a "$LOG"

run_selfchecks() {
  say "cuda selfcheck"
  timeout 300 python tests/cuda_selfcheck.py > "$OUT/selfcheck.log" 2>&1; rc=$?
  grep -E "FAIL|Error|error" "$OUT/selfcheck.log" | head -30 | tee -a "$LOG"; tail -3 "$OUT/selfcheck.log" | tee -a "$LOG"
  [ $rc -eq 0 ] || status=1
  # the kernel variants kept for comparison ("environment;arguments"): the radius v1 kernels,
  # the v2 screen with no bitmask (recompute path) and with a 4 KiB mask (rows split at the
  # budget), the segment ops v1 and v2 for every op (the default picks one per op), v2 at the
  # automatic and at the smallest and a large warp share
  local variants=("ESWN_RADIUS_VARIANT=old;-k radius" "ESWN_RADIUS_MASK_BYTES=0;-k radius"
                  "ESWN_RADIUS_MASK_BYTES=4096;-k radius")
  $HAS_SEG_V2 && variants+=("ESWN_SEG_VARIANT=v1;-k segment" "ESWN_SEG_VARIANT=v2;-k segment"
                            "ESWN_SEG_VARIANT=v2 ESWN_SEG_V2_ROWS_PER_WARP=64;-k segment"
                            "ESWN_SEG_VARIANT=v2 ESWN_SEG_V2_ROWS_PER_WARP=8192;-k segment")
  for v in "${variants[@]}"; do
    local evs=${v%%;*} args=${v#*;}
    echo "--- selfcheck $evs $args" >> "$OUT/selfcheck.log"
    env $evs timeout 200 python tests/cuda_selfcheck.py $args >> "$OUT/selfcheck.log" 2>&1; rc=$?
    echo "selfcheck $evs $args: exit $rc ($(tail -1 "$OUT/selfcheck.log"))" | tee -a "$LOG"
    [ $rc -eq 0 ] || status=1
  done
  if [ -f tests/cuda_radius_fill_check.py ]; then  # the fill paths' distances, bit for bit
    local fc="$OUT/radius_fill.pt"
    timeout 60 python tests/cuda_radius_fill_check.py save "$fc" >> "$OUT/selfcheck.log" 2>&1 \
      || status=1
    for evs in ESWN_RADIUS_FILL=block ESWN_RADIUS_MASK_BYTES=0 ESWN_RADIUS_VARIANT=old; do
      env $evs timeout 60 python tests/cuda_radius_fill_check.py compare "$fc" \
        >> "$OUT/selfcheck.log" 2>&1; rc=$?
      echo "radius fill check $evs: exit $rc ($(tail -1 "$OUT/selfcheck.log"))" | tee -a "$LOG"
      [ $rc -eq 0 ] || status=1
    done
    rm -f "$fc"
  fi
}

run_pytest() {
  say "pytest (the CUDA tests: cuda-compiled / cuda-triton backends, Triton on the card, fused layer, fuzzer, compile)"
  # CPU-only tests (DDP over gloo, the quality study, the CPU backend matrix) run in CI; -v names
  # every result as it lands, so a run cut by its time limit still says what failed
  # the slow files first (torch.compile, CUDA graphs, the fuzzer: minutes each on CUDA), and
  # idle workers take queued tests from busy ones (--dist worksteal, pytest-xdist >= 3.2): with
  # the default load scheduling, tests queued behind the compile tests never started before the
  # time limit (2026-12-24: the 8 CUDA-graph tests, twice)
  GPU_TESTS="tests/test_compile.py tests/test_graphs.py tests/test_fuzz.py tests/test_triton.py
    tests/test_weave_fused.py tests/test_ops.py tests/test_validation.py tests/test_determinism.py
    tests/test_inputs_unmodified.py tests/test_nn.py tests/test_edge_set.py
    tests/test_triton_radius_screen.py tests/test_triton_launch.py tests/test_triton_native.py"
  local dist=()
  python -c "import sys, xdist; sys.exit(tuple(map(int, xdist.__version__.split('.')[:2])) < (3, 2))" \
    2>/dev/null && dist=(--dist worksteal)
  if [ -n "${PYTEST_ARGS:-}" ]; then read -r -a args <<< "$PYTEST_ARGS"
  else args=(-n ${PYTEST_WORKERS:-12} "${dist[@]}" -k "cuda or test_triton or test_weave_fused"
             ${PYTEST_FILES:-$GPU_TESTS}); fi
  timeout ${PYTEST_TIMEOUT:-420} python -m pytest -v -p no:cacheprovider --tb=short -rfE \
    "${args[@]}" > "$OUT/pytest.log" 2>&1; rc=$?
  grep -E "^(FAILED|ERROR)| FAILED | ERROR |passed|failed" "$OUT/pytest.log" | tail -40 | tee -a "$LOG"
  echo "pytest exit $rc" | tee -a "$LOG"
  [ $rc -eq 0 ] || status=1
}

run_memcheck() {
  say "compute-sanitizer memcheck (op self-check)"
  timeout ${MEMCHECK_TIMEOUT:-400} compute-sanitizer --tool memcheck --error-exitcode 99 --print-limit 20 \
    python tests/cuda_selfcheck.py ${MEMCHECK_ARGS:-} >> "$OUT/selfcheck.log" 2>&1; rc=$?
  grep -E "ERROR SUMMARY|Invalid|FAIL" "$OUT/selfcheck.log" | tail -20 | tee -a "$LOG"
  echo "memcheck exit $rc" | tee -a "$LOG"
  [ $rc -eq 0 ] || status=1
  if $HAS_SEG_V2; then
    say "compute-sanitizer memcheck (segment ops v2)"
    ESWN_SEG_VARIANT=v2 timeout ${MEMCHECK_TIMEOUT:-400} compute-sanitizer --tool memcheck \
      --error-exitcode 99 --print-limit 20 python tests/cuda_selfcheck.py -k segment \
      >> "$OUT/selfcheck.log" 2>&1; rc=$?
    grep -E "ERROR SUMMARY|Invalid|FAIL" "$OUT/selfcheck.log" | tail -5 | tee -a "$LOG"
    echo "memcheck (segment v2) exit $rc" | tee -a "$LOG"
    [ $rc -eq 0 ] || status=1
  fi
}

run_large() {
  say "large inputs (E x C > 2^31)"
  for be in compiled triton; do
    timeout 150 python benchmarks/gpu_large.py --backend $be 2>&1 | tail -16 | tee -a "$LOG"; rc=${PIPESTATUS[0]}
    [ $rc -eq 0 ] || status=1
  done
  if $HAS_SEG_V2; then  # v2 against v1 at E up to 1M, and v2 independent of its warp share
    say "segment ops v2 against v1 (tests/cuda_seg_v2_check.py)"
    timeout 150 python tests/cuda_seg_v2_check.py 2>&1 | tail -12 | tee -a "$LOG"; rc=${PIPESTATUS[0]}
    [ $rc -eq 0 ] || status=1
  fi
}

run_quality() {  # not part of "all": about 5 minutes of its own
  say "quality study, gpu config"
  # a run cut by its limit keeps its finished jobs in jobs.jsonl (packed into json.tgz):
  # `python -m benchmarks.quality --config gpu --out DIR --report-only` reports them anywhere
  timeout ${QUALITY_TIMEOUT:-560} python -m benchmarks.quality --config gpu --out "$J/quality" \
    > "$OUT/quality.log" 2>&1; rc=$?
  tail -c 4000 "$OUT/quality.log" | tr '\r' '\n' | tail -30 | tee -a "$LOG"
  echo "quality exit $rc" | tee -a "$LOG"
  [ $rc -eq 0 ] || status=1
}

pack() { if [ -n "$(ls -A "$J" 2>/dev/null)" ]; then tar czf "$OUT/json.tgz" -C "$J" . && rm -rf "$J"; fi; }
# a call stopped by `timeout` (which signals the whole process group) still packs the JSON
# that its finished steps wrote, e.g. the quality study's jobs.jsonl for --report-only
trap 'say "stopped by a signal: packing what is there"; pack; exit 124' TERM INT

# run function $1 in the background; its exit status lands in $OUT/.$1_status
bg() { ( status=0; "$1"; echo $status > "$OUT/.$1_status" ) & }
# wait_bg PID NAME: wait for a background step and fold its status into ours
wait_bg() {
  [ -n "$1" ] || return 0
  wait "$1"; [ "$(cat "$OUT/.run_$2_status" 2>/dev/null)" = 0 ] || status=1; rm -f "$OUT/.run_$2_status"
}

# PARALLEL_TESTS=1: pytest, and the quality study when asked for, run beside the self-checks,
# memcheck and the large inputs (correctness checks, none timed), so that one device call
# holds them all. Not for the timed steps (bench, tune).
pytest_pid= quality_pid=
if [ "${PARALLEL_TESTS:-0}" = 1 ]; then
  has quality && { bg run_quality; quality_pid=$!; }
  has test && { bg run_pytest; pytest_pid=$!; }
elif has test; then run_pytest; fi
has test && run_selfchecks
# large before memcheck: a call cut by its limit then loses the repeat of a check that has
# passed before (memcheck, 2026-12-14), not the only GPU check of the E x C > 2^31 inputs
has large && run_large
has memcheck && run_memcheck
wait_bg "$pytest_pid" pytest
# the timed steps get the card to themselves
if has bench || has tune; then wait_bg "$quality_pid" quality; quality_pid=; fi

# BENCH_PARTS: the parts of the bench step to run (default all four)
part() { [[ " ${BENCH_PARTS:-ops train radius memory} " == *" $1 "* ]]; }
if has bench && part ops; then
  say "bench: ops"
  timeout 240 python benchmarks/ops_gpu.py --out "$J" 2>&1 | grep -v '^{' | tee -a "$LOG"
  if $HAS_SEG_V2; then  # each variant for every op: the figures behind the per-op default
    for v in v1 v2; do
      say "bench: ops, segment kernels $v (ESWN_SEG_VARIANT=$v)"
      mkdir -p "$J/seg_$v"
      ESWN_SEG_VARIANT=$v timeout 240 python benchmarks/ops_gpu.py --out "$J/seg_$v" 2>&1 | grep -v '^{' | tee -a "$LOG"
    done
  fi
  # host time per call at the training size, both backends, and where the Triton path spends it
  say "bench: host time per op call (benchmarks/host_profile.py)"
  timeout 90 python benchmarks/host_profile.py --rows 16 2>&1 | grep -v -i warn | tee -a "$LOG"
  # the same Triton Python with the kernels stood in, on this host's CPU: its ratio to the
  # development CPU's figures (benchmarks/NOTES.md) calibrates predictions made there
  say "bench: Triton host path, kernels stood in (benchmarks/host_path_cpu.py)"
  timeout 60 python benchmarks/host_path_cpu.py --calls 3000 --repeats 5 2>&1 | tee -a "$LOG"
fi
if has bench && part train; then
  say "bench: training step"
  timeout 300 python benchmarks/train_step.py --profile --out "$J" 2>&1 | grep -v "^{" | tee -a "$LOG"
  if grep -q ESWN_FUSED_DOT eswn_ops/triton/_weave_kernels.py; then  # the default's evidence
    say "bench: training step, fused products in FMA (ESWN_FUSED_DOT=ieee)"
    mkdir -p "$J/dot_ieee"
    ESWN_FUSED_DOT=ieee timeout 200 python benchmarks/train_step.py --backends triton \
      --out "$J/dot_ieee" 2>&1 | grep -v "^{" | tee -a "$LOG"
  fi
  if grep -q b2_stack eswn_ops/triton/weave.py; then  # seg_b2's stacked products (opt-in)
    say "bench: training step, seg_b2 stacked products (ESWN_FUSED_CONFIG b2_stack=1)"
    mkdir -p "$J/b2_stack"
    ESWN_FUSED_CONFIG='{"b2_stack": 1}' timeout 200 python benchmarks/train_step.py \
      --backends triton --profile --out "$J/b2_stack" 2>&1 | grep -v "^{" | tee -a "$LOG"
  fi
fi
if has bench && part radius; then
  say "bench: radius"
  timeout 240 python benchmarks/radius_gpu.py --profile --out "$J" 2>&1 | grep -v '^{' | tee -a "$LOG"
  say "bench: radius, CUDA block fill (ESWN_RADIUS_FILL=block)"
  mkdir -p "$J/radius_block"
  ESWN_RADIUS_FILL=block timeout 120 python benchmarks/radius_gpu.py --backends compiled \
    --profile --out "$J/radius_block" 2>&1 | grep -v '^{' | tee -a "$LOG"
  say "bench: radius, CUDA v1 kernels (ESWN_RADIUS_VARIANT=old)"
  mkdir -p "$J/radius_old"
  ESWN_RADIUS_VARIANT=old timeout 120 python benchmarks/radius_gpu.py --backends compiled \
    --out "$J/radius_old" 2>&1 | grep -v '^{' | tee -a "$LOG"
fi
if has bench && part memory; then
  say "bench: memory (Table 3)"
  timeout 300 python benchmarks/memory.py --device cuda --sizes 256 512 1024 --batch 2 \
    --out "$J" 2>&1 | tail -20 | tee -a "$LOG"
fi
if has sweep && $HAS_SEG_V2; then  # not part of "all": the v2 segment kernels' warp share
  for t in ${SWEEP_ROWS:-256 512 2048}; do
    say "sweep: ops, ESWN_SEG_VARIANT=v2 ESWN_SEG_V2_ROWS_PER_WARP=$t"
    mkdir -p "$J/rows_$t"
    ESWN_SEG_VARIANT=v2 ESWN_SEG_V2_ROWS_PER_WARP=$t timeout 120 python benchmarks/ops_gpu.py \
      --backends compiled --out "$J/rows_$t" 2>&1 | grep -v '^{' | tee -a "$LOG"
  done
fi
if has ncu; then  # not part of "all": Nsight Compute on the kernels below their targets
  # (benchmarks/ncu_targets.py launches each once; NCU_KERNELS narrows the regex), then the
  # random-row ceilings of the perm-grouped ops (torch gathers / scatters, CUDA events)
  say "ncu: ${NCU_KERNELS:=segment_max_v2|linear_segment_max_v2|segment_softmax_kernel|segment_mean_gather_kernel|radius_mask_fill|radius_screen|_screen_pass}"
  if command -v ncu > /dev/null; then
    timeout ${NCU_TIMEOUT:-150} ncu --clock-control none --kernel-name "regex:$NCU_KERNELS" \
      --section SpeedOfLight --section Occupancy --section WarpStateStats \
      --section MemoryWorkloadAnalysis --section ComputeWorkloadAnalysis \
      --section SchedulerStats --section LaunchStats \
      python benchmarks/ncu_targets.py > "$OUT/ncu.log" 2>&1
    echo "ncu exit $?" | tee -a "$LOG"
  else
    echo "ncu: not installed" | tee -a "$LOG"
  fi
  timeout 60 python benchmarks/ncu_targets.py --ops --ceilings --out "$J" 2>&1 | tee -a "$LOG"
fi
if has tune; then
  say "tune: Triton segment-op tiles"
  timeout 200 python benchmarks/tune_triton_ops.py 2>&1 | tail -40 | tee -a "$LOG"
  say "tune: fused layer launch configuration"
  timeout 240 python benchmarks/tune_fused.py --budget 200 --out "$J" 2>&1 | tee -a "$LOG"
  if [ -f "$J/fused_best.json" ]; then  # the training step again with the chosen setting
    say "tune: training step with the chosen fused configuration (ESWN_FUSED_CONFIG)"
    mkdir -p "$J/tuned"
    ESWN_FUSED_CONFIG="$J/fused_best.json" timeout 200 python benchmarks/train_step.py \
      --backends triton --out "$J/tuned" 2>&1 | grep -v "^{" | tee -a "$LOG"
  fi
fi
if has quality && [ "${PARALLEL_TESTS:-0}" != 1 ]; then run_quality; fi
wait_bg "$quality_pid" quality
pack
say "done, status $status"
exit $status
