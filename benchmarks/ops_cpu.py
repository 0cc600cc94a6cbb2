"""Each op on the CPU against the same computation composed of torch primitives.

Size (issue 2): B = 8 pairs, N = M = 1024, 32 edges per A-node (E = 262,144), C = 16.
Forward, and forward + backward, median of --repeats runs after a warm-up. radius_edges is
compared with batched torch.cdist + threshold + nonzero at a radius giving ~32 neighbours per
A-node; its peak extra memory (RSS high-water mark in a fresh process, above the inputs) is
reported beside the composition's.

    python benchmarks/ops_cpu.py [--threads 2] [--repeats 15]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
from eswn_ops import EdgeSet  # noqa: E402


def median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


# ---------------------------------------------------------------- torch compositions
def torch_segment_max(x, index, n):
    idx = index[:, None].expand_as(x)
    return x.new_full((n, x.shape[1]), float("-inf")).scatter_reduce(0, idx, x, "amax")


def torch_linear_segment_max(x, w, b, index, n):
    return torch_segment_max(F.linear(x, w, b), index, n)


def torch_mean_gather(x, index, n):
    s = x.new_zeros((n, x.shape[1])).index_add_(0, index, x)
    c = torch.bincount(index, minlength=n).clamp_(min=1).to(x.dtype)
    return (s / c[:, None]).index_select(0, index)


def torch_softmax(x, index, n):
    m = torch_segment_max(x.detach(), index, n).index_select(0, index)
    e = (x - m).exp()
    s = x.new_zeros((n, x.shape[1])).index_add(0, index, e)
    return e / s.index_select(0, index)


def torch_radius(xa, xb, B, N, M, r):
    d = torch.cdist(xa.view(B, N, -1), xb.view(B, M, -1))
    b, n, m = (d <= r).nonzero(as_tuple=True)
    return b * N + n, b * M + m, d[b, n, m]


def make_inputs(B, N, M, D, C, k, seed=0):
    g = torch.Generator().manual_seed(seed)
    xa = F.normalize(torch.randn(B * N, D, generator=g), dim=1)
    xb = F.normalize(torch.randn(B * M, D, generator=g), dim=1)
    pa = torch.arange(B + 1) * N
    pb = torch.arange(B + 1) * M
    es = EdgeSet.from_radius(xa, xb, pa, pb, 2.0, max_neighbors=k)
    # radius giving ~k neighbours per A-node on this data (for the radius comparison)
    d = torch.cdist(xa[:N], xb[:M])
    r = float(d.flatten().kthvalue(k * N).values)
    x = torch.randn(es.num_edges, C, generator=g)
    return xa, xb, pa, pb, es, r, x


def rss_peak_child(which, B, N, M, D, k):
    """Peak RSS growth (bytes, VmHWM after a reset) of one radius selection in a fresh process."""
    code = f"""
import resource, sys, torch
sys.path.insert(0, {os.path.dirname(os.path.dirname(os.path.abspath(__file__)))!r})
import benchmarks.ops_cpu as m
torch.set_num_threads({torch.get_num_threads()})
xa, xb, pa, pb, es, r, x = m.make_inputs({B}, {N}, {M}, {D}, 16, {k})
del es, x
import eswn_ops, gc
gc.collect()
small = eswn_ops.radius_edges(xa[:8], xb[:8], torch.tensor([0, 8]), torch.tensor([0, 8]), r)
m.torch_radius(xa[:8], xb[:8], 1, 8, 8, r)
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
# reset the high-water mark (Linux: writing 5 to clear_refs resets VmHWM) so that the setup's
# own peak does not hide the op's
open("/proc/self/clear_refs", "w").write("5")
base = status("VmRSS:")
if {which!r} == "eswn":
    out = eswn_ops.radius_edges(xa, xb, pa, pb, r)
else:
    out = m.torch_radius(xa, xb, {B}, {N}, {M}, r)
peak = status("VmHWM:") - base
out_bytes = sum(t.numel() * t.element_size() for t in out)
print(f"{{peak}} {{out_bytes}} {{out[0].numel()}}")
"""
    env = dict(os.environ, ESWN_OPS_QUIET="1")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if res.returncode != 0:
        raise RuntimeError(res.stderr)
    peak, out_bytes, edges = map(int, res.stdout.split())
    return peak, out_bytes, edges


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--n", type=int, default=1024)
    p.add_argument("--dim", type=int, default=16, help="feature size D for radius_edges")
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--k", type=int, default=32, help="edges per A-node")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                 "out"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not eswn_ops.compiled_has_cpu():
        sys.exit("eswn_ops._C is not built: run scripts/bootstrap.sh first")
    B, N, C, k = args.batch, args.n, args.channels, args.k
    xa, xb, pa, pb, es, r, x = make_inputs(B, N, N, args.dim, C, k)
    E = es.num_edges
    g = torch.Generator().manual_seed(1)
    w = torch.randn(C, C, generator=g)
    bias = torch.randn(C, generator=g)
    src, dst, NA, NB = es.src, es.dst, es.num_a, es.num_b
    rows = []

    def compare(name, ours, theirs, grad_inputs=()):
        t_ours = median_time(ours, args.repeats)
        t_torch = median_time(theirs, args.repeats)
        row = dict(op=name, kind="forward", ours_ms=t_ours * 1e3, torch_ms=t_torch * 1e3,
                   speedup=t_torch / t_ours)
        rows.append(row)
        if grad_inputs:
            def fb(fn):
                def run():
                    out = fn()
                    out = out[0] if isinstance(out, tuple) else out
                    torch.autograd.grad(out.sum(), grad_inputs)
                return run
            t1 = median_time(fb(ours), args.repeats)
            t2 = median_time(fb(theirs), args.repeats)
            rows.append(dict(op=name, kind="fwd+bwd", ours_ms=t1 * 1e3, torch_ms=t2 * 1e3,
                             speedup=t2 / t1))

    xg = x.clone().requires_grad_(True)
    wg = w.clone().requires_grad_(True)
    bg = bias.clone().requires_grad_(True)
    with eswn_ops.trusted_indices():  # time the kernels, not the Python-side validation
        compare("segment_max (by src)", lambda: eswn_ops.segment_max(xg, es.row_ptr),
                lambda: torch_segment_max(xg, src, NA), (xg,))
        compare("segment_max (by dst, perm)",
                lambda: eswn_ops.segment_max(xg, es.col_ptr, es.col_perm),
                lambda: torch_segment_max(xg, dst, NB), (xg,))
        compare("linear_segment_max (by src)",
                lambda: eswn_ops.linear_segment_max(xg, wg, bg, es.row_ptr),
                lambda: torch_linear_segment_max(xg, wg, bg, src, NA), (xg, wg, bg))
        compare("segment_mean_gather (by dst, perm)",
                lambda: eswn_ops.segment_mean_gather(xg, es.col_ptr, es.col_perm),
                lambda: torch_mean_gather(xg, dst, NB), (xg,))
        compare("segment_softmax (by src)", lambda: eswn_ops.segment_softmax(xg, es.row_ptr),
                lambda: torch_softmax(xg, src, NA), (xg,))
        compare("segment_softmax (by dst, perm)",
                lambda: eswn_ops.segment_softmax(xg, es.col_ptr, es.col_perm),
                lambda: torch_softmax(xg, dst, NB), (xg,))
    xag = xa.clone().requires_grad_(True)
    xbg = xb.clone().requires_grad_(True)
    compare("radius_edges (D=%d)" % args.dim,
            lambda: eswn_ops.radius_edges(xag, xbg, pa, pb, r)[2],
            lambda: torch_radius(xag, xbg, B, N, N, r)[2], (xag, xbg))
    mem = {w_: rss_peak_child(w_, B, N, N, args.dim, k) for w_ in ("eswn", "torch")}

    meta = dict(card=platform.processor() or platform.machine(), threads=args.threads,
                torch=torch.__version__, date=time.strftime("%Y-%m-%d"),
                commit=subprocess.run(["git", "rev-parse", "--short", "HEAD"],
                                      capture_output=True, text=True).stdout.strip(),
                B=B, N=N, E=E, C=C, r=r)
    print(f"\nCPU ops vs torch composition: B={B} N=M={N} E={E} C={C} threads={args.threads} "
          f"torch {torch.__version__} commit {meta['commit']} {meta['date']}")
    print(f"{'op':<36} {'pass':<8} {'eswn ms':>9} {'torch ms':>9} {'speedup':>8}")
    for r_ in rows:
        print(f"{r_['op']:<36} {r_['kind']:<8} {r_['ours_ms']:>9.2f} {r_['torch_ms']:>9.2f} "
              f"{r_['speedup']:>7.2f}x")
    print("\nradius_edges peak extra memory (RSS high-water growth in a fresh process):")
    for w_, (peak, ob, edges) in mem.items():
        print(f"  {w_:<6} peak extra {peak / 2 ** 20:8.1f} MiB, output {ob / 2 ** 20:6.1f} MiB "
              f"({edges} edges), ratio {peak / max(ob, 1):.2f}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "ops_cpu.json"), "w") as fh:
        json.dump(dict(meta=meta, rows=rows, radius_memory={k_: dict(peak=v[0], output=v[1],
                                                                      edges=v[2])
                                                             for k_, v in mem.items()}), fh,
                  indent=1)
    return rows


if __name__ == "__main__":
    main()
