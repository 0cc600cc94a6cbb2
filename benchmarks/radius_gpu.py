"""radius_edges on the GPU against torch.cdist + threshold + nonzero: time and peak memory.

Default size (issue 4): B = 8, N = M = 4096, D = 240, r chosen for ~32 neighbours per A-node.
    python benchmarks/radius_gpu.py [--profile] [--out DIR]

--profile adds each variant's GPU time per kernel (torch.profiler) beside its wall time, to
the table and the JSON: where the time of radius_edges goes (screen, row counts, scan, the one
host sync, fill).
"""
from __future__ import annotations

import argparse
import contextlib
import gzip
import importlib
import json
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
from benchmarks._timing import (cuda_time, kernel_times, meta, peak_extra,  # noqa: E402
                                require_backends)


def cdist_threshold(xa, xb, B, N, M, r):
    d = torch.cdist(xa.view(B, N, -1), xb.view(B, M, -1))
    b, n, m = (d <= r).nonzero(as_tuple=True)
    return b * N + n, b * M + m, d[b, n, m]


def _with_config(fn, cfg):
    """fn run with the Triton radius_edges CONFIG changed by cfg (restored after each call)."""
    RE = importlib.import_module("eswn_ops.triton.radius_edges")

    def run():
        saved = dict(RE.CONFIG)
        RE.CONFIG.update(cfg)
        try:
            return fn()
        finally:
            RE.CONFIG.clear()
            RE.CONFIG.update(saved)

    return run


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--dim", type=int, default=240)
    p.add_argument("--k", type=int, default=32, help="target neighbours per A-node")
    p.add_argument("--backends", nargs="+", default=["compiled", "triton"])
    p.add_argument("--allow-missing", action="store_true",
                   help="run without a --backends entry this install lacks (else an error)")
    p.add_argument("--profile", action="store_true", help="GPU time per kernel of each variant")
    p.add_argument("--triton-tiles", nargs="*", default=[],
                   help="extra Triton variants of the flat count pass, each "
                        "BLOCK_N,BLOCK_M,num_warps,num_stages (e.g. 64,128,4,3)")
    p.add_argument("--triton-config", nargs="*", default=[],
                   help="extra Triton variants, each KEY=VALUE[,KEY=VALUE...] of "
                        "eswn_ops.triton.radius_edges.CONFIG (values as JSON, e.g. dist_rows=1)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out"))
    args = p.parse_args(argv)
    dev = torch.device("cuda")
    B, N, D = args.batch, args.n, args.dim
    g = torch.Generator(device="cpu").manual_seed(0)
    # clustered data so that a radius gives a few dozen neighbours (isotropic 240-D data
    # concentrates every distance near sqrt(2))
    centers = torch.randn(B, N // 32, D, generator=g)
    xa = (centers.repeat_interleave(32, 1) + 0.35 * torch.randn(B, N, D, generator=g))
    xb = (centers.repeat_interleave(32, 1) + 0.35 * torch.randn(B, N, D, generator=g))
    xa = F.normalize(xa, dim=-1).reshape(B * N, D).to(dev)
    xb = F.normalize(xb, dim=-1).reshape(B * N, D).to(dev)
    d0 = torch.cdist(xa[:N], xb[:N])
    r = float(d0.flatten().kthvalue(args.k * N).values)
    del d0
    pa = (torch.arange(B + 1) * N).to(dev)
    def baseline():
        return cdist_threshold(xa, xb, B, N, N, r)

    def ours():  # on the backend of the enclosing eswn_ops.backend(...)
        return eswn_ops.radius_edges(xa, xb, pa, pa, r)

    rows = []
    ref, ref_peak = peak_extra(baseline)
    out_bytes = sum(t.numel() * t.element_size() for t in ref)
    ms = cuda_time(baseline, warmup=2, repeats=10)
    rows.append(dict(variant="cdist+threshold+nonzero", ms=ms, peak_bytes=ref_peak,
                     edges=ref[0].numel(), out_bytes=out_bytes))
    runs = {rows[0]["variant"]: (None, baseline)}  # variant -> (backend, function), --profile
    variants = []  # (label, backend, Triton CONFIG changes)
    for be in require_backends(args.backends, args.allow_missing):
        if be == "compiled":
            variants.append((be, be, {}))
        if be == "triton":
            variants.append((be, be, {}))
            # the default before 2026-12-24: the count pass tile by tile, 128 x 128 at 8 warps
            # (the default now: one (tile, K chunk) loop at 64 x 64, 4 warps)
            variants.append(("triton, per-tile count 128x128 w8", be,
                             dict(flat_count=False, block_n=128, block_m=128, num_warps=8,
                                  num_stages=3)))
            for spec in args.triton_config:
                cfg = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in spec.split(","))}
                known = importlib.import_module("eswn_ops.triton.radius_edges").CONFIG
                if set(cfg) - set(known):
                    p.error(f"--triton-config: unknown keys {sorted(set(cfg) - set(known))}")
                variants.append((f"triton, {spec}", be, cfg))
            for spec in args.triton_tiles:
                bn, bm, nw, ns = (int(v) for v in spec.split(","))
                variants.append((f"triton, flat {bn}x{bm} w{nw} s{ns}", be,
                                 dict(flat_count=True, block_n=bn, block_m=bm, num_warps=nw,
                                      num_stages=ns)))
    for label, be, cfg in variants:
        fn = ours
        if cfg:
            fn = _with_config(ours, cfg)
        with eswn_ops.backend(be):
            got, peak = peak_extra(fn)
            ms = cuda_time(fn, warmup=2, repeats=10)
        same = got[0].numel() == ref[0].numel()
        rows.append(dict(variant=f"radius_edges[{label}]", ms=ms, peak_bytes=peak,
                         edges=got[0].numel(), out_bytes=sum(t.numel() * t.element_size()
                                                             for t in got),
                         same_count_as_cdist=same))
        runs[rows[-1]["variant"]] = (be, fn)
        print(json.dumps(rows[-1]), flush=True)
    m = meta()
    print(f"\nradius_edges B={B} N=M={N} D={D} r={r:.4f} ({m['card']}, torch {m['torch']}, "
          f"{m['date']}, commit {m['commit']})")
    base = rows[0]
    print(f"{'variant':<36} {'edges':>9} {'ms':>9} {'peak MiB':>10} {'peak/out':>9} "
          f"{'speedup':>8}")
    for r_ in rows:
        r_["speedup_vs_cdist"] = base["ms"] / r_["ms"]
        r_["peak_over_output"] = r_["peak_bytes"] / max(r_["out_bytes"], 1)
        print(f"{r_['variant']:<36} {r_['edges']:>9} {r_['ms']:>9.2f} "
              f"{r_['peak_bytes'] / 2**20:>10.1f} {r_['peak_over_output']:>9.2f} "
              f"{r_['speedup_vs_cdist']:>7.2f}x")
    os.makedirs(args.out, exist_ok=True)  # the JSON below; with --profile, the traces first
    if args.profile:  # after the table: a profiler failure must not cost the timings above
        for r_ in rows:
            be, fn = runs[r_["variant"]]
            try:
                # the package's variants with their host ops, for where the GPU waits
                trace = None if be is None else os.path.join(
                    args.out, f"radius_trace_{len([q for q in rows if 'kernel_us' in q])}.json")
                with eswn_ops.backend(be) if be else contextlib.nullcontext():
                    kt, wall = kernel_times(fn, trace=trace)
            except Exception as exc:  # pragma: no cover - profiler trouble on the card
                print(f"\n--- {r_['variant']}: profile failed: {type(exc).__name__}: {exc}")
                continue
            r_["kernel_us"], r_["profiled_wall_ms"] = kt, wall
            # "ProfilerStep*" holds the step's GPU span (first kernel to last, gaps included),
            # not GPU time: kept apart from the kernels' sum
            span = kt.get("ProfilerStep*", 0.0)
            busy = sum(v for k, v in kt.items() if k != "ProfilerStep*" and not k.startswith(
                ("aten::", "eswn_ops::")))
            print(f"\n--- {r_['variant']}: kernels and copies {busy / 1e3:.3f} ms of GPU time, "
                  f"step span {span / 1e3:.3f} ms, {wall:.3f} ms wall per call")
            for name, us in sorted(kt.items(), key=lambda kv: -kv[1])[:10]:
                print(f"  {us:>9.1f} us  {name[:90]}")
            if trace:  # three calls in the timeline: the figures are for all three
                from benchmarks.trace_gaps import report

                print(report(trace, rows=8))
                with open(trace, "rb") as src, gzip.open(trace + ".gz", "wb") as dst:
                    dst.write(src.read())  # kept for a closer look (the device returns it)
                os.remove(trace)
    with open(os.path.join(args.out, "radius_gpu.json"), "w") as fh:
        json.dump(dict(meta=m, r=r, rows=rows), fh, indent=1)


if __name__ == "__main__":
    main()
