"""ESWN training step (forward + backward, edge selection included) on the GPU: the package
against the plain torch composition of the same model, time and peak memory.

Default size (issue 4): B = 8, N = M = 1024, L = 10, 16 channels, 32 edges per A-node.
    python benchmarks/train_step.py [--backends compiled triton] [--out DIR]
"""
from __future__ import annotations

import argparse
import gzip
import json
import os
import shutil
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
from benchmarks._timing import cuda_time, meta, peak_extra, require_backends  # noqa: E402
from eswn_ops.nn import ESWN  # noqa: E402


def clustered_features(B, N, C, split, k, seed=0):
    """Features whose distance parts form clusters of k points (both sides share the
    centres), and the radius that selects about k edges per A-node on them: the edge counts of
    a trained extractor, selected by radius as ESWN does (not by kNN)."""
    g = torch.Generator().manual_seed(seed)
    D = C - split
    centres = torch.randn(B, N // k, D, generator=g).repeat_interleave(k, 1)
    fa_dis = centres + 0.25 * torch.randn(B, N, D, generator=g)
    fb_dis = centres + 0.25 * torch.randn(B, N, D, generator=g)
    fa = torch.cat([fa_dis, torch.randn(B, N, split, generator=g)], -1)
    fb = torch.cat([fb_dis, torch.randn(B, N, split, generator=g)], -1)
    da = torch.nn.functional.normalize(fa_dis[0], dim=-1)
    db = torch.nn.functional.normalize(fb_dis[0], dim=-1)
    r = float(torch.cdist(da, db).flatten().kthvalue(k * N).values)
    return fa, fb, r


def profile(model, step, label, fa, fb, rows=12, out=None):
    from torch.profiler import ProfilerActivity

    from benchmarks._timing import profiled_calls

    path = None
    if out:  # the timeline (where the GPU waits on the host), gzipped chrome trace
        os.makedirs(out, exist_ok=True)
        slug = "".join(c if c.isalnum() else "_" for c in label).strip("_")
        path = os.path.join(out, f"trace_{slug}.json")
    # one step, after a warm-up step under the profiler that it does not record (its start-up
    # cost would otherwise land on the step's first op)
    ka, _ = profiled_calls(step, 1, [ProfilerActivity.CPU, ProfilerActivity.CUDA],
                           torch.cuda.synchronize, path)
    if path:
        with open(path, "rb") as src, gzip.open(path + ".gz", "wb") as dst:
            shutil.copyfileobj(src, dst)
        os.remove(path)
        # where the GPU waits for the host in that timeline (benchmarks/trace_gaps.py)
        from benchmarks.trace_gaps import report

        print(f"\n--- GPU idle by host op: {label}")
        print(report(path + ".gz", rows=15))
    print(f"\n--- profile: {label} (by GPU time)")
    print(ka.table(sort_by="cuda_time_total", row_limit=rows, max_name_column_width=60))
    print(f"--- profile: {label} (by CPU self time)")
    print(ka.table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=60))
    # where the wall time goes: edge selection alone, forward alone, forward + backward
    with torch.no_grad():
        sel = cuda_time(lambda: model.select_edges(*_flat(fa, fb)), warmup=2, repeats=10)
    fwd = cuda_time(lambda: model(fa, fb), warmup=2, repeats=10)
    full = cuda_time(step, warmup=2, repeats=10)
    print(f"--- breakdown ms: select_edges {sel:.2f}, forward {fwd:.2f}, fwd+bwd {full:.2f}")


def _flat(fa, fb):
    from eswn_ops import pad_to_flat

    (xa, pa), (xb, pb) = pad_to_flat(fa), pad_to_flat(fb)
    return xa, xb, pa, pb


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--n", type=int, default=1024)
    p.add_argument("--layers", type=int, default=10)
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--in-channels", type=int, default=64)
    p.add_argument("--k", type=int, default=32)
    p.add_argument("--backends", nargs="+", default=["compiled", "triton"])
    p.add_argument("--allow-missing", action="store_true",
                   help="run without a --backends entry this install lacks (else an error)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--profile", action="store_true", help="print a torch.profiler table")
    p.add_argument("--no-graphs", action="store_true", help="skip the CUDA-graph variant")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out"))
    args = p.parse_args(argv)
    dev = torch.device("cuda")
    fa, fb, r = clustered_features(args.batch, args.n, args.in_channels, 16, args.k)
    fa, fb = fa.to(dev), fb.to(dev)
    fa.requires_grad_(True)
    fb.requires_grad_(True)
    variants = []
    for be in require_backends(args.backends, args.allow_missing):
        variants.append((f"eswn[{be}]", be, dict()))
    if eswn_ops.triton_available() and not args.no_graphs:
        # the default backends (fused Triton layer + the per-op defaults), weaving layers
        # replayed from CUDA graphs (eswn_ops.nn.graphs)
        variants.append(("eswn[auto, cuda graphs]", "auto", dict(cuda_graphs=True)))
    torch_kw = dict(impl="torch", memory_efficient=False)
    variants.append(("torch composition", "reference", torch_kw))
    # The step of a training loop: the gradients are reset (optimizer.zero_grad(), whose
    # default is set_to_none=True) before the backward, so autograd hands each parameter its
    # new gradient instead of launching an add per parameter. The figures before 2026-12-22
    # were taken with the gradients accumulating from step to step; the rows "grads
    # accumulated" keep that definition for comparison (not profiled).
    if eswn_ops.triton_available() and not args.no_graphs:
        variants.append(("eswn[auto, cuda graphs], grads accumulated", "auto",
                         dict(cuda_graphs=True, accumulate=True)))
    variants.append(("torch composition, grads accumulated", "reference",
                     dict(torch_kw, accumulate=True)))
    rows = []
    for name, be, kw in variants:
        kw = dict(kw)
        accumulate = kw.pop("accumulate", False)
        torch.manual_seed(0)
        model = ESWN(args.in_channels, split=16, layers=args.layers, channels=args.channels,
                     radius=r, **kw).to(dev).train()

        def step():
            if not accumulate:
                model.zero_grad(set_to_none=True)
                fa.grad = fb.grad = None
            out = model(fa, fb)
            out.scores.square().mean().backward()
            return out.edges.num_edges

        with eswn_ops.backend(be if be != "reference" else "auto"):
            step()
            E, peak = peak_extra(step)
            ms = cuda_time(step, warmup=2, repeats=args.repeats)
            if args.profile and not accumulate:
                # the timeline of the graphed step only (the others' traces are large)
                profile(model, step, name, fa, fb,
                        out=args.out if kw.get("cuda_graphs") else None)
        rows.append(dict(variant=name, E=E, ms=ms, peak_bytes=peak, accumulate=accumulate))
        if kw.get("cuda_graphs"):  # captures / replays / eager fallbacks: did it replay?
            rows[-1]["graph_stats"] = dict(model.graph_cache.stats)
        print(json.dumps(rows[-1]), flush=True)
        del model
    base = {acc: next(r for r in rows if r["variant"].startswith("torch composition")
                      and r["accumulate"] == acc) for acc in (False, True)}
    m = meta()
    print(f"\nESWN training step B={args.batch} N=M={args.n} L={args.layers} "
          f"C={args.channels} k={args.k} ({m['card']}, torch {m['torch']}, {m['date']}, "
          f"commit {m['commit']})")
    print("(speedup and memory against the torch composition of the same gradient handling)")
    print(f"{'variant':<43} {'E':>8} {'ms':>9} {'peak MiB':>10} {'speedup':>8} {'mem ratio':>9}")
    for r in rows:
        b = base[r["accumulate"]]
        r["speedup_vs_torch"] = b["ms"] / r["ms"]
        r["mem_vs_torch"] = r["peak_bytes"] / b["peak_bytes"]
        print(f"{r['variant']:<43} {r['E']:>8} {r['ms']:>9.2f} {r['peak_bytes'] / 2**20:>10.1f} "
              f"{r['speedup_vs_torch']:>7.2f}x {r['mem_vs_torch']:>9.3f}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "train_step.json"), "w") as fh:
        json.dump(dict(meta=m, args=vars(args), rows=rows), fh, indent=1)


if __name__ == "__main__":
    main()
