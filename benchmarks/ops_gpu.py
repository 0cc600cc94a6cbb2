"""Per-op GPU benchmark: compiled CUDA vs Triton vs the torch composition, with achieved
bandwidth against a measured device copy (bytes = inputs read once + outputs written once).

Two times per backend: ``ms``, one call from an idle GPU (what a caller waits, host time
included); ``gpu ms``, the same call with its host time hidden behind a GPU sleep
(``_timing.gpu_busy_time``), from which the achieved bandwidth (%copy) is computed.

    python benchmarks/ops_gpu.py [--sizes 262144 4194304] [--channels 16] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
from benchmarks._timing import (copy_bandwidth, cuda_time, gpu_busy_time, meta,  # noqa: E402
                                require_backends)
from benchmarks.ops_cpu import (torch_linear_segment_max, torch_mean_gather,  # noqa: E402
                                torch_segment_max, torch_softmax)


def graph(E, deg, device):
    """E edges, deg per A-node; B-nodes drawn at random (grouped through a permutation)."""
    g = torch.Generator(device="cpu").manual_seed(0)
    na = E // deg
    src = torch.arange(na).repeat_interleave(deg)
    dst = torch.randint(0, na, (E,), generator=g)
    row_ptr = torch.arange(na + 1) * deg
    col_perm = torch.sort(dst, stable=True).indices
    col_ptr = torch.zeros(na + 1, dtype=torch.long)
    col_ptr[1:] = torch.bincount(dst, minlength=na).cumsum(0)
    return [t.to(device) for t in (src, dst, row_ptr, col_perm, col_ptr)] + [na]


def traffic(op: str, perm: bool, E: int, S: int, C: int, elem: int = 4) -> int:
    """Bytes an op must move at least: inputs read once plus outputs written once (x (E, C),
    ptr (S+1) int64, perm (E) int64 when grouped through it; segment_max / linear_segment_max
    write (S, C) values and int64 args, the others an (E, C) output)."""
    idx = (S + 1) * 8 + (E * 8 if perm else 0)
    if op in ("segment_max", "linear_segment_max"):
        return E * C * elem + idx + S * C * (elem + 8)
    if op in ("segment_mean_gather", "segment_softmax"):
        return 2 * E * C * elem + idx
    raise ValueError(f"unknown op {op!r}")


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", type=int, nargs="+", default=[262144, 4194304])
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--deg", type=int, default=32)
    p.add_argument("--backends", nargs="+", default=["compiled", "triton"])
    p.add_argument("--allow-missing", action="store_true",
                   help="run without a --backends entry this install lacks (else an error)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out"))
    args = p.parse_args(argv)
    dev = torch.device("cuda")
    bw = copy_bandwidth()
    C = args.channels
    rows = []
    backends = require_backends(args.backends, args.allow_missing)
    for E in args.sizes:
        src, dst, row_ptr, col_perm, col_ptr, na = graph(E, args.deg, dev)
        S = na
        x = torch.randn(E, C, device=dev)
        w = torch.randn(C, C, device=dev)
        b = torch.randn(C, device=dev)
        cases = {
            "segment_max(src)": (lambda: eswn_ops.segment_max(x, row_ptr),
                                 lambda: torch_segment_max(x, src, na),
                                 traffic("segment_max", False, E, S, C)),
            "segment_max(dst,perm)": (lambda: eswn_ops.segment_max(x, col_ptr, col_perm),
                                      lambda: torch_segment_max(x, dst, na),
                                      traffic("segment_max", True, E, S, C)),
            "linear_segment_max(src)": (lambda: eswn_ops.linear_segment_max(x, w, b, row_ptr),
                                        lambda: torch_linear_segment_max(x, w, b, src, na),
                                        traffic("linear_segment_max", False, E, S, C)),
            "segment_mean_gather(dst,perm)": (
                lambda: eswn_ops.segment_mean_gather(x, col_ptr, col_perm),
                lambda: torch_mean_gather(x, dst, na),
                traffic("segment_mean_gather", True, E, S, C)),
            "segment_softmax(src)": (lambda: eswn_ops.segment_softmax(x, row_ptr),
                                     lambda: torch_softmax(x, src, na),
                                     traffic("segment_softmax", False, E, S, C)),
            "segment_softmax(dst,perm)": (lambda: eswn_ops.segment_softmax(x, col_ptr, col_perm),
                                          lambda: torch_softmax(x, dst, na),
                                          traffic("segment_softmax", True, E, S, C)),
        }
        for name, (ours, theirs, nbytes) in cases.items():
            row = dict(op=name, E=E, C=C, bytes=nbytes)
            with eswn_ops.trusted_indices():
                for be in backends:
                    with eswn_ops.backend(be):
                        ms = cuda_time(ours)
                        gpu_ms = gpu_busy_time(ours)
                    row[f"{be}_ms"] = ms
                    row[f"{be}_GBps"] = nbytes / (ms * 1e-3) / 1e9
                    row[f"{be}_frac_copy"] = row[f"{be}_GBps"] / bw
                    # the kernels' own time (host hidden): the achieved bandwidth
                    row[f"{be}_gpu_ms"] = gpu_ms
                    row[f"{be}_gpu_frac_copy"] = nbytes / (gpu_ms * 1e-3) / 1e9 / bw
            row["torch_ms"] = cuda_time(theirs)
            rows.append(row)
            print(json.dumps(row), flush=True)
    m = dict(meta(), copy_GBps=bw)
    print(f"\nGPU ops ({m['card']}, torch {m['torch']}, {m['date']}, commit {m['commit']}); "
          f"measured copy {bw:.0f} GB/s")
    # ms: one call from an idle GPU; gpu ms and %copy: the kernels with the host time hidden
    hdr = f"{'op':<30} {'E':>8} " + " ".join(
        f"{b + ' ms':>12} {b + ' gpu ms':>14} {'%copy':>6}" for b in backends)
    print(hdr + f" {'torch ms':>9}")
    for r in rows:
        cells = " ".join(f"{r[b + '_ms']:>12.4f} {r[b + '_gpu_ms']:>14.4f} "
                         f"{100 * r[b + '_gpu_frac_copy']:>5.0f}%" for b in backends)
        print(f"{r['op']:<30} {r['E']:>8} {cells} {r['torch_ms']:>9.4f}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "ops_gpu.json"), "w") as fh:
        json.dump(dict(meta=m, rows=rows), fh, indent=1)


if __name__ == "__main__":
    main()
