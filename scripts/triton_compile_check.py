"""Compile the fused weaving layer's Triton kernels for the H100 (sm_90) without a GPU.

    python scripts/triton_compile_check.py [--regs] [--nodes 1 2] [--block-r 16]

The Triton interpreter (CPU tests, TRITON_INTERPRET=1) runs the kernels' Python, not the
compiler, so an error that only the compiler sees (a tl.dot or tl.reshape shape it rejects,
a layout it cannot convert, an unsupported op) would surface only on the card. This script
lowers every kernel of eswn_ops/triton/_weave_kernels.py, in each mode it is launched in,
through Triton's CUDA backend down to a cubin (Triton's own ptxas) for a GPUTarget of compute
capability 9.0, at the shipped launch settings and at the given nodes per step. --regs also
prints ptxas's register and spill counts per kernel (the figures in benchmarks/NOTES.md).
Exit status 1 when any kernel fails to compile. Needs TRITON_INTERPRET unset.
"""
from __future__ import annotations

import argparse
import itertools
import os
import re
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

if os.environ.get("TRITON_INTERPRET", "0") == "1":
    sys.exit("triton_compile_check: unset TRITON_INTERPRET (the interpreter compiles nothing)")

import triton  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.compiler import ASTSource  # noqa: E402

from benchmarks.tune_fused import KERNELS as TUNED  # noqa: E402
from eswn_ops.triton import _weave_kernels as K  # noqa: E402
from eswn_ops.triton import weave  # noqa: E402

TARGET = GPUTarget("cuda", 90, 32)
# pointer arguments that are not of the layer's float dtype (weave.py's launches)
INT64_PTRS = {"dst_p", "src_p", "ptr_a", "ptr_b", "perm_b", "nbta_p", "nbtb_p"}
INT32_PTRS = {"ARGA_p", "ARGB_p"}
# kernel -> the modes it is launched in (MODE_FIRST, MODE_MEAN, MODE_TRANSPOSE), None: no MODE
KERNELS = {"node_fwd_kernel": (0, 1), "seg_fwd_kernel": (0, 1, 2), "bn_stats_kernel": None,
           "bn_apply_kernel": None, "seg_b1_kernel": (0, 1, 2), "bn_bwd_kernel": None,
           "seg_b2_kernel": (0, 1, 2), "sum_rows_kernel": None, "fin_node_kernel": (0, 1),
           "fin_transpose_kernel": None}
# each tuned kernel's CONFIG keys (warps first, then programs and nodes per step) come from the
# sweep's own table, so that a kernel given a setting there is compiled at it here
WARPS_KEY = {name: keys[0] for name, keys in TUNED.items()}
SEGMENT_KERNELS = {name for name, keys in TUNED.items() if any(k.endswith("_nodes") for k in keys)}


def signature(fn, constexprs: dict, f64: bool) -> dict:
    sig = {}
    for name in fn.arg_names:
        if name in constexprs:
            sig[name] = "constexpr"
        elif name in INT64_PTRS:
            sig[name] = "*i64"
        elif name in INT32_PTRS:
            sig[name] = "*i32"
        elif name.endswith("_p") or name.endswith("_ptr"):
            sig[name] = "*fp64" if f64 else "*fp32"
        else:
            sig[name] = "i32"
    return sig


def constexprs(fn, mode, f64: bool, nodes: int, block_r: int) -> dict:
    """The constexpr arguments as weave.py passes them for C = 16 channels (blocks of 16)."""
    vals = dict(MODE=mode, STATS=True, TRAIN=True, UPDATE=True, MOMN_A=False, MOMN_B=False,
                IS_F64=f64, G=nodes, BR=block_r, BE=16, BO=16, BM=16, BC=16, BP=128,
                BLOCK_E=64, BLOCK=1024, BLOCK_P=64, BLOCK_N=64, eps_a=1e-5, eps_b=1e-5,
                mom_a=0.1, mom_b=0.1)
    return {p.name: vals[p.name] for p in fn.params if p.is_constexpr}


def ptxas_counts(ptx: str):
    """(registers, spill bytes) of the kernel, from Triton's ptxas -v; None if unavailable."""
    from triton.backends.nvidia.compiler import get_ptxas

    ptxas = get_ptxas(90).path
    with tempfile.NamedTemporaryFile("w", suffix=".ptx", delete=False) as fh:
        fh.write(ptx)
    try:
        err = subprocess.run([ptxas, "-arch=sm_90a", "-v", fh.name, "-o", os.devnull],
                             capture_output=True, text=True).stderr
    finally:
        os.unlink(fh.name)
    regs = re.search(r"Used (\d+) registers", err)
    spill = re.search(r"(\d+) bytes spill stores", err)
    return (int(regs.group(1)) if regs else None, int(spill.group(1)) if spill else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 2],
                    help="nodes per step of the segment kernels (fp32; fp64 at the first)")
    ap.add_argument("--block-r", type=int, default=weave.CONFIG["block_r"])
    ap.add_argument("--regs", action="store_true", help="print ptxas registers / spills")
    args = ap.parse_args(argv)
    failures = 0
    done = 0
    for name, modes in KERNELS.items():
        fn = getattr(K, name)
        for mode, f64 in itertools.product(modes or (None,), (False, True)):
            if name not in SEGMENT_KERNELS:
                nodes = [1]
            elif f64:
                nodes = args.nodes[:1]
            else:
                nodes = args.nodes
            for g in nodes:
                const = constexprs(fn, mode, f64, g, args.block_r)
                warps = weave.CONFIG.get(WARPS_KEY.get(name, ""), 4)
                what = (f"{name} mode={mode} {'fp64' if f64 else 'fp32'} G={g} "
                        f"BR={args.block_r} warps={warps}")
                try:
                    src = ASTSource(fn=fn, signature=signature(fn, const, f64), constexprs=const)
                    k = triton.compile(src, target=TARGET, options=dict(num_warps=warps))
                    if not k.asm.get("cubin"):
                        raise RuntimeError("no cubin")
                except Exception as exc:  # report every failing kernel, then fail
                    failures += 1
                    print(f"FAIL {what}: {type(exc).__name__}: {str(exc)[:600]}", flush=True)
                    continue
                done += 1
                extra = ""
                if args.regs:
                    regs, spill = ptxas_counts(k.asm["ptx"])
                    extra = f": {regs} registers, {spill} B spills"
                print(f"ok   {what}{extra}", flush=True)
    print(f"{done} kernels compiled for sm_90, {failures} failures")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
