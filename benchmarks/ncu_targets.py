"""Launch each kernel that benchmarks/NOTES.md names as below its target once, for Nsight
Compute (`ncu --kernel-name regex:...` around this script; scripts/gpu_suite.sh, step ncu), and
measure the ceilings of random row access that the perm-grouped ops are held against.

    python benchmarks/ncu_targets.py [--ops segment radius] [--ceilings]

Segment ops at E = 4,194,304, C = 16 (the graph of benchmarks/ops_gpu.py), compiled backend,
one call each: segment_max (perm), linear_segment_max (src), segment_softmax (src, perm),
segment_mean_gather (perm). radius_edges at B = 8, N = M = 4096, D = 240 (the data of
benchmarks/radius_gpu.py), one call on each backend.

--ceilings times, with CUDA events, torch's own row gathers and scatters of the same (E, 16)
float32 rows through the same permutation: x[perm] (random 64-byte reads, streaming writes),
y[perm] = x (streaming reads, random 64-byte writes), y[perm] = x[perm] (both), beside a plain
copy: what random 64-byte access costs on this card, against the % of copy of the perm ops.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
from benchmarks._timing import copy_bandwidth, cuda_time  # noqa: E402
from benchmarks.ops_gpu import graph  # noqa: E402


def segment_calls(E=4194304, C=16, deg=32):
    dev = torch.device("cuda")
    src, dst, row_ptr, col_perm, col_ptr, na = graph(E, deg, dev)
    x = torch.randn(E, C, device=dev)
    w = torch.randn(C, C, device=dev)
    b = torch.randn(C, device=dev)
    with eswn_ops.trusted_indices(), eswn_ops.backend("compiled"):
        eswn_ops.segment_max(x, col_ptr, col_perm)
        eswn_ops.linear_segment_max(x, w, b, row_ptr)
        eswn_ops.segment_softmax(x, row_ptr)
        eswn_ops.segment_softmax(x, col_ptr, col_perm)
        eswn_ops.segment_mean_gather(x, col_ptr, col_perm)
    torch.cuda.synchronize()


def radius_call(B=8, N=4096, D=240, k=32):
    dev = torch.device("cuda")
    g = torch.Generator(device="cpu").manual_seed(0)
    centers = torch.randn(B, N // 32, D, generator=g)
    xa = centers.repeat_interleave(32, 1) + 0.35 * torch.randn(B, N, D, generator=g)
    xb = centers.repeat_interleave(32, 1) + 0.35 * torch.randn(B, N, D, generator=g)
    xa = F.normalize(xa, dim=-1).reshape(B * N, D).to(dev)
    xb = F.normalize(xb, dim=-1).reshape(B * N, D).to(dev)
    r = float(torch.cdist(xa[:N], xb[:N]).flatten().kthvalue(k * N).values)
    pa = (torch.arange(B + 1) * N).to(dev)
    for be in ("compiled", "triton"):  # the Triton one for its _screen_pass kernels
        if be == "compiled" or eswn_ops.triton_available():
            with eswn_ops.backend(be):
                eswn_ops.radius_edges(xa, xb, pa, pa, r)
    torch.cuda.synchronize()


def ceilings(E=4194304, C=16, deg=32):
    dev = torch.device("cuda")
    _, _, _, col_perm, _, _ = graph(E, deg, dev)
    x = torch.randn(E, C, device=dev)
    y = torch.empty_like(x)
    bw = copy_bandwidth()
    row = E * C * 4
    cases = {
        "copy y = x": (lambda: y.copy_(x), 2 * row),
        "gather y = x[perm]": (lambda: torch.index_select(x, 0, col_perm, out=y),
                               2 * row + E * 8),
        "scatter y[perm] = x": (lambda: y.index_copy_(0, col_perm, x), 2 * row + E * 8),
        "gather+scatter y[perm] = x[perm]": (
            lambda: y.index_copy_(0, col_perm, x.index_select(0, col_perm)),
            2 * row + 2 * E * 8),  # counted as the perm ops are: one read, one write
    }
    out = dict(copy_GBps=bw)
    for name, (fn, nbytes) in cases.items():
        ms = cuda_time(fn, warmup=3, repeats=20)
        out[name] = dict(ms=ms, frac_copy=nbytes / (ms * 1e-3) / 1e9 / bw)
        print(f"{name:<36} {ms:8.4f} ms {100 * out[name]['frac_copy']:5.0f}% of copy",
              flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--ops", nargs="*", default=["segment", "radius"])
    p.add_argument("--ceilings", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if "segment" in args.ops:
        segment_calls()
    if "radius" in args.ops:
        radius_call()
    if args.ceilings:
        res = ceilings()
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            with open(os.path.join(args.out, "ceilings.json"), "w") as fh:
                json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
