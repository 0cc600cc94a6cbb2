"""Sweep the fused Triton weaving layer's launch configuration (eswn_ops.triton.weave.CONFIG)
on the ESWN training step and pick each kernel's best setting. GPU only.

    python benchmarks/tune_fused.py [--budget 200] [--out DIR]

Each setting (warps per program, programs per stream, nodes per step of the segment kernels,
rows per tile) is applied to every kernel at once, one training step runs under the profiler,
and each kernel's GPU time is recorded. The kernels run one after another on one stream and
do not share a setting except block_r, so each kernel's warps, programs and nodes per step
are chosen on its own time; block_r on the sum.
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

from benchmarks._timing import cuda_time, kernel_times, meta  # noqa: E402
from benchmarks.train_step import clustered_features  # noqa: E402
from eswn_ops.edge_set import pad_to_flat  # noqa: E402
from eswn_ops.nn import ESWN  # noqa: E402
from eswn_ops.triton import weave  # noqa: E402

# kernel name -> the CONFIG keys of its own setting (warps, programs[, nodes per step][, the
# stacked products of seg_b2])
KERNELS = {"seg_fwd_kernel": ("fwd_warps", "fwd_programs", "fwd_nodes"),
           "seg_b1_kernel": ("b1_warps", "b1_programs", "b1_nodes"),
           "seg_b2_kernel": ("b2_warps", "b2_programs", "b2_nodes", "b2_stack"),
           "node_fwd_kernel": ("node_warps", "node_programs"),
           "fin_node_kernel": ("node_warps", "node_programs")}


def setting(progs, warps, br, nodes=1, stack=0):
    """One point of the sweep as CONFIG keys: b2 keeps half the programs (its per-program
    partial is the weight gradient) and at most 2 nodes per step (ptxas: it spills beyond),
    the node kernels at least 4096 programs; stack: seg_b2's stacked products (b2_stack)."""
    cfg = dict(block_r=br, b2_stack=stack)
    for keys in KERNELS.values():
        cfg[keys[0]] = warps
    cfg.update(fwd_programs=progs, b1_programs=progs, b2_programs=max(progs // 2, 256),
               node_programs=max(progs, 4096), fwd_nodes=nodes, b1_nodes=nodes,
               b2_nodes=min(nodes, 2))
    return cfg


def fused_kernel_times(step):
    """GPU microseconds per call of step() of each fused-layer kernel (KERNELS)."""
    out = defaultdict(float)
    for key, us in kernel_times(step, runs=1)[0].items():
        for name in KERNELS:
            if name in key:
                out[name] += us
    return dict(out)


def fixed_edges(model, fa, fb):
    """(EdgeSet, dist, fa_pt, fb_pt) of padded (B, N, C) features, as ``model.forward`` selects
    them (select_edges takes the flat features with their offsets), for timing the layers on a
    fixed edge set."""
    (fa_flat, ptr_a), (fb_flat, ptr_b) = pad_to_flat(fa), pad_to_flat(fb)
    return model.select_edges(fa_flat, fb_flat, ptr_a, ptr_b)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=float, default=200.0, help="seconds for the sweep")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out"))
    args = ap.parse_args(argv)
    dev = torch.device("cuda")
    fa, fb, r = clustered_features(8, 1024, 64, 16, 32)
    fa, fb = fa.to(dev).requires_grad_(True), fb.to(dev).requires_grad_(True)
    model = ESWN(64, split=16, layers=10, channels=16, radius=r).to(dev).train()
    es_state = fixed_edges(model, fa, fb)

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
    # 1-4 nodes per step x 1-4 warps x 1024 / 4096 programs x 16/32-row tiles, and seg_b2
    # with and without its stacked products at the 16-row tiles; ptxas (NOTES.md): fewer
    # warps, or more nodes per step, put more node walks in flight per SM. Each new setting
    # compiles the kernels again (~5-15 s), so the sweep stops at --budget s and the 16-row
    # tiles (the shipped block_r) come first.
    grid = [(p, w, br, g, st) for br in (16, 32) for g in (1, 2, 4) for w in (4, 2, 1)
            for p in (1024, 4096) for st in ((0, 1) if br == 16 else (0,))]
    for progs, warps, br, nodes, stack in grid:
        if time.time() - t_start > args.budget:
            print(f"budget of {args.budget:.0f} s spent: skipping the rest")
            break
        weave.CONFIG.clear()
        weave.CONFIG.update(base, **setting(progs, warps, br, nodes, stack))
        try:
            layers_only()  # compile
            torch.cuda.synchronize()
            kt = fused_kernel_times(layers_only)
        except Exception as exc:  # a setting that does not compile or run (e.g. resources)
            print(f"programs={progs} warps={warps} block_r={br} nodes={nodes} "
                  f"stack={stack}: "
                  f"{type(exc).__name__}: {exc}"[:300])
            continue
        rows.append(dict(programs=progs, warps=warps, block_r=br, nodes=nodes, stack=stack,
                         kernel_us=kt, sum_us=sum(kt.values())))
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
    for keys, names in users.items():
        cands = [row for row in rows
                 if row["block_r"] == br and any(n in row["kernel_us"] for n in names)]
        if not cands:
            continue
        win = min(cands, key=lambda row: sum(row["kernel_us"].get(n, 0.0) for n in names))
        s = setting(win["programs"], win["warps"], br, win["nodes"], win["stack"])
        for k in keys:
            best[k] = s[k]
    timed = {}
    for label, cfg in (("shipped", base), ("best", dict(base, **best))):
        weave.CONFIG.clear()
        weave.CONFIG.update(cfg)
        timed[label] = dict(layers_ms=cuda_time(layers_only, warmup=2, repeats=7),
                            step_ms=cuda_time(full, warmup=1, repeats=7),
                            kernel_us=fused_kernel_times(layers_only))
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
