"""Sweep the fused Triton weaving layer's launch configuration (eswn_ops.triton.weave.CONFIG)
on the ESWN training step and pick each kernel's best setting. GPU only.

    python benchmarks/tune_fused.py [--budget 200] [--out DIR]

Each setting (warps per program, programs per stream, rows per tile) is applied to every
kernel at once, one training step runs under the profiler, and each kernel's GPU time is
recorded. The kernels run one after another on one stream and do not share a setting except
block_r, so each kernel's warps and programs are chosen on its own time; block_r on the sum.
The chosen configuration is then timed on the whole step against the shipped one, and written
to DIR/fused_best.json (the ESWN_FUSED_CONFIG format) beside DIR/tune_fused.json (every row).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._timing import cuda_time, meta  # noqa: E402
from benchmarks.train_step import clustered_features  # noqa: E402
from eswn_ops.nn import ESWN  # noqa: E402
from eswn_ops.triton import weave  # noqa: E402

# kernel name -> (warps key, programs key) of CONFIG
KERNELS = {"seg_fwd_kernel": ("fwd_warps", "fwd_programs"),
           "seg_b1_kernel": ("b1_warps", "b1_programs"),
           "seg_b2_kernel": ("b2_warps", "b2_programs"),
           "node_fwd_kernel": ("node_warps", "node_programs"),
           "fin_node_kernel": ("node_warps", "node_programs")}


def setting(progs, warps, br):
    """One point of the sweep as CONFIG keys: b2 keeps half the programs (its per-program
    partial is the weight gradient), the node kernels at least 4096."""
    cfg = dict(block_r=br)
    for wk, pk in KERNELS.values():
        cfg[wk] = warps
    cfg.update(fwd_programs=progs, b1_programs=progs, b2_programs=max(progs // 2, 256),
               node_programs=max(progs, 4096))
    return cfg


def kernel_times(step):
    """GPU microseconds per kernel name over one call of step()."""
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        step()
        torch.cuda.synchronize()
    out = defaultdict(float)
    for ev in prof.key_averages():
        t = getattr(ev, "device_time_total", None)
        if t is None:
            t = getattr(ev, "cuda_time_total", 0.0)
        for name in KERNELS:
            if name in ev.key:
                out[name] += float(t)
    return dict(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=float, default=200.0, help="seconds for the sweep")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out"))
    args = ap.parse_args(argv)
    dev = torch.device("cuda")
    fa, fb, r = clustered_features(8, 1024, 64, 16, 32)
    fa, fb = fa.to(dev).requires_grad_(True), fb.to(dev).requires_grad_(True)
    model = ESWN(64, split=16, layers=10, channels=16, radius=r).to(dev).train()
    edges = model(fa, fb).edges
    es_state = model.select_edges(fa, fb, edges.ptr_a, edges.ptr_b)

    def layers_only():  # the weaving + output layers on a fixed edge set (no selection)
        es, dist, fa_pt, fb_pt = es_state
        s = model.score_edges(es, dist, fa_pt, fb_pt)
        s.square().mean().backward(retain_graph=True)

    def full():
        out = model(fa, fb)
        out.scores.square().mean().backward()

    base = dict(weave.CONFIG)
    rows = []
    t_start = time.time()
    # one program per 1-16 nodes x 1-4 warps x 16/32-row tiles; ptxas (NOTES.md) says fewer
    # warps let an SM hold more programs, so those come first; each new setting compiles the
    # kernels again (~5-10 s), so the sweep stops at --budget s
    grid = [(p, w, br) for br in (16, 32) for w in (1, 2, 4) for p in (1024, 4096, 16384)]
    for progs, warps, br in grid:
        if time.time() - t_start > args.budget:
            print(f"budget of {args.budget:.0f} s spent: skipping the rest")
            break
        weave.CONFIG.clear()
        weave.CONFIG.update(base, **setting(progs, warps, br))
        try:
            layers_only()  # compile
            torch.cuda.synchronize()
            kt = kernel_times(layers_only)
        except Exception as exc:  # a setting that does not compile or run (e.g. resources)
            print(f"programs={progs} warps={warps} block_r={br}: {type(exc).__name__}: "
                  f"{exc}"[:300])
            continue
        rows.append(dict(programs=progs, warps=warps, block_r=br, kernel_us=kt,
                         sum_us=sum(kt.values())))
        print(json.dumps(rows[-1]), flush=True)
    weave.CONFIG.clear()
    weave.CONFIG.update(base)
    if not rows:
        print("no setting ran")
        return
    # block_r by the summed kernel time; then each kernel's best row at that block_r
    by_br = defaultdict(lambda: float("inf"))
    for row in rows:
        by_br[row["block_r"]] = min(by_br[row["block_r"]], row["sum_us"])
    br = min(by_br, key=by_br.get)
    # keys shared by several kernels (node_warps / node_programs: node_fwd and fin_node) are
    # chosen on the sum of those kernels' times
    users = defaultdict(list)
    for name, keys in KERNELS.items():
        users[keys].append(name)
    best = dict(block_r=br)
    for (wk, pk), names in users.items():
        cands = [row for row in rows
                 if row["block_r"] == br and any(n in row["kernel_us"] for n in names)]
        if not cands:
            continue
        win = min(cands, key=lambda row: sum(row["kernel_us"].get(n, 0.0) for n in names))
        s = setting(win["programs"], win["warps"], br)
        best[wk], best[pk] = s[wk], s[pk]
    timed = {}
    for label, cfg in (("shipped", base), ("best", dict(base, **best))):
        weave.CONFIG.clear()
        weave.CONFIG.update(cfg)
        timed[label] = dict(layers_ms=cuda_time(layers_only, warmup=2, repeats=7),
                            step_ms=cuda_time(full, warmup=1, repeats=7),
                            kernel_us=kernel_times(layers_only))
        print(f"{label}: {json.dumps(timed[label])}", flush=True)
    weave.CONFIG.clear()
    weave.CONFIG.update(base)
    print(f"best: {json.dumps(best)} (shipped CONFIG: {json.dumps(base)})")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "tune_fused.json"), "w") as fh:
        json.dump(dict(meta=meta(), shipped=base, best=best, rows=rows, timed=timed), fh,
                  indent=1)
    with open(os.path.join(args.out, "fused_best.json"), "w") as fh:
        json.dump(best, fh)


if __name__ == "__main__":
    main()
