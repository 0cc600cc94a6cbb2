"""Sweep the fused Triton weaving layer's launch configuration (eswn_ops.triton.weave.CONFIG)
on the ESWN training step; prints the step time per configuration. GPU only.

    python benchmarks/tune_fused.py
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._timing import cuda_time  # noqa: E402
from benchmarks.train_step import clustered_features  # noqa: E402
from eswn_ops.nn import ESWN  # noqa: E402
from eswn_ops.triton import weave  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=float, default=200.0, help="seconds for the sweep")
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
    # programs per stream x warps per program (block_r 16), then block_r 32 at the best two;
    # each new setting compiles the kernels again (~5-10 s), so the sweep stops at --budget s
    grid = [(p, w, 16) for p in (1024, 4096, 16384) for w in (1, 2, 4)]

    def measure(progs, warps, br):
        weave.CONFIG.update(base)
        weave.CONFIG.update(fwd_programs=progs, b1_programs=progs,
                            b2_programs=max(progs // 2, 512), node_programs=max(progs, 4096),
                            block_r=br, seg_warps=warps, node_warps=warps)
        try:
            t_layers = cuda_time(layers_only, warmup=2, repeats=7)
            t_full = cuda_time(full, warmup=1, repeats=5)
        except Exception as exc:  # a config that does not compile
            print(f"programs={progs} warps={warps} block_r={br}: {type(exc).__name__}: "
                  f"{exc}"[:300])
            return
        rows.append(dict(programs=progs, warps=warps, block_r=br, layers_ms=t_layers,
                         step_ms=t_full))
        print(json.dumps(rows[-1]), flush=True)

    for cfg in grid:
        if time.time() - t_start > args.budget:
            print(f"budget of {args.budget:.0f} s spent: skipping the rest")
            break
        measure(*cfg)
    for r_ in sorted(rows, key=lambda r_: r_["step_ms"])[:2]:
        if time.time() - t_start > args.budget:
            break
        measure(r_["programs"], r_["warps"], 32)
    weave.CONFIG.clear()
    weave.CONFIG.update(base)
    if rows:
        best = min(rows, key=lambda r_: r_["step_ms"])
        print(f"best: {best} (shipped CONFIG: {base})")


if __name__ == "__main__":
    main()
