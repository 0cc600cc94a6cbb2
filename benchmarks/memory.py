"""The paper's Table 3 ablation for the matcher: memory and time of dense WeaveNet (WN), WN with
feature splitting (FS), with edge selection (ES), with both, and the same WN+ES+FS composed of
plain torch ops (what users write today with scatter_reduce / index_add).

On CPU memory is the bytes autograd saves for backward (distinct tensors packed by
torch.autograd.graph.saved_tensors_hooks during one forward: exact and repeatable); on a GPU it
is the peak allocated memory of a forward + backward (torch.cuda.max_memory_allocated) above
what the inputs and weights already held. Time is the median of forward + backward.

    python benchmarks/memory.py                       # default sweep N = 64..256, ~1 min on 2 CPU cores
    python benchmarks/memory.py --sizes 512 --batch 2 # the acceptance size of issue 3
Writes a table to stdout, JSON and a log-log PNG plot to --out (default benchmarks/out).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from eswn_ops.nn import ESWN, DenseWeaveNet  # noqa: E402

VARIANTS = ["WN", "WN+FS", "WN+ES", "WN+ES+FS", "WN+ES+FS (torch)"]


def build(variant: str, args):
    split = args.split if "FS" in variant else None
    common = dict(layers=args.layers, channels=args.width)
    if "ES" not in variant:
        return DenseWeaveNet(args.in_channels, split=split, **common)
    torch_impl = "(torch)" in variant
    return ESWN(args.in_channels, split=split, radius=args.radius,
                max_neighbors=args.edges_per_node, cross=args.cross,
                memory_efficient=not torch_impl, impl="torch" if torch_impl else "eswn",
                **common)


def make_inputs(args, n, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    fa = torch.randn(args.batch, n, args.in_channels, generator=g).to(device)
    fb = torch.randn(args.batch, n, args.in_channels, generator=g).to(device)
    return fa.requires_grad_(True), fb.requires_grad_(True)


def run_model(model, fa, fb):
    out = model(fa, fb)
    if isinstance(out, torch.Tensor):  # dense: (B, N, M)
        return out, out.numel()
    return out.scores, out.edges.num_edges


def saved_bytes(model, fa, fb):
    seen = {}

    def pack(t):
        seen[(t.data_ptr(), t.numel(), t.dtype, tuple(t.stride()))] = t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        scores, edges = run_model(model, fa, fb)
    scores.square().sum().backward()
    return sum(seen.values()), edges


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed_step(model, fa, fb, device):
    sync(device)
    t0 = time.perf_counter()
    scores, edges = run_model(model, fa, fb)
    scores.square().sum().backward()
    sync(device)
    return time.perf_counter() - t0, edges


def peak_bytes(model, fa, fb, device):
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    scores, edges = run_model(model, fa, fb)
    scores.square().sum().backward()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() - base
    del scores
    return peak, edges


def commit():
    if os.environ.get("ESWN_COMMIT"):
        return os.environ["ESWN_COMMIT"]
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"],
                                       cwd=os.path.dirname(__file__), text=True,
                                       stderr=subprocess.DEVNULL).strip()
    except Exception:
        return "unknown"


def progress(total):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc="memory benchmark", file=sys.stderr)
    except ImportError:  # pragma: no cover
        class Bar:
            n = 0

            def update(self, k=1):
                self.n += k
                print(f"[{self.n}/{total}]", file=sys.stderr, flush=True)

            def set_postfix_str(self, s):
                pass

            def close(self):
                pass

        return Bar()


def plot(results, path, memory_kind):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot", file=sys.stderr)
        return None
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for v in VARIANTS:
        pts = [(r["N"], r["memory_bytes"]) for r in results if r["variant"] == v and
               r.get("memory_bytes")]
        if pts:
            xs, ys = zip(*pts)
            ax.loglog(xs, [y / 2 ** 20 for y in ys], marker="o", label=v,
                      linestyle="--" if "ES" not in v else "-")
    ax.set_xlabel("N = M (points per side)")
    ax.set_ylabel(f"{memory_kind} (MiB)")
    ax.set_title("ESWN matcher memory: dense vs sparse")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256],
                   help="N = M values to sweep")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--layers", type=int, default=10)
    p.add_argument("--width", type=int, default=16, help="edge feature channels")
    p.add_argument("--in-channels", type=int, default=64, help="extractor feature channels C")
    p.add_argument("--split", type=int, default=16, help="D_s, point-part channels with FS")
    p.add_argument("--edges-per-node", type=int, default=32,
                   help="ES keeps each A-node's k nearest within --radius")
    p.add_argument("--radius", type=float, default=2.0,
                   help="ES radius on the L2-normalised distance part (2.0 keeps all, so "
                        "--edges-per-node alone fixes E)")
    p.add_argument("--cross", default="mean", choices=["mean", "mean_src", "transpose"])
    p.add_argument("--variants", nargs="+", default=VARIANTS, choices=VARIANTS)
    p.add_argument("--repeats", type=int, default=2, help="timed runs per point (median)")
    p.add_argument("--dense-max-n", type=int, default=1024,
                   help="skip dense variants above this N (their memory grows as N*M)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="CPU threads (0: torch default)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                 "out"))
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    memory_kind = "peak allocated" if device.type == "cuda" else "saved for backward"

    todo = [(v, n) for n in args.sizes for v in args.variants
            if "ES" in v or n <= args.dense_max_n]
    bar = progress(len(todo))
    results = []
    for v, n in todo:
        bar.set_postfix_str(f"{v} N={n}")
        torch.manual_seed(0)
        model = build(v, args).to(device).train()
        fa, fb = make_inputs(args, n, device)
        if device.type == "cuda":
            timed_step(model, fa, fb, device)  # warm-up (allocator, kernels)
            mem, edges = peak_bytes(model, fa, fb, device)
        else:
            mem, edges = saved_bytes(model, fa, fb)
        times = []
        for _ in range(args.repeats):
            fa.grad = fb.grad = None
            model.zero_grad(set_to_none=True)
            t, _ = timed_step(model, fa, fb, device)
            times.append(t)
        results.append(dict(variant=v, N=n, B=args.batch, L=args.layers, edges=int(edges),
                            memory_bytes=int(mem),
                            bytes_per_edge_per_layer=mem / max(edges * args.layers, 1),
                            time_s=statistics.median(times)))
        del model, fa, fb
        bar.update(1)
    bar.close()

    # ratios against dense WN and the torch composition at each size
    by = {(r["variant"], r["N"]): r for r in results}
    for r in results:
        wn = by.get(("WN", r["N"]))
        tc = by.get(("WN+ES+FS (torch)", r["N"]))
        r["vs_WN"] = r["memory_bytes"] / wn["memory_bytes"] if wn else None
        r["vs_torch"] = r["memory_bytes"] / tc["memory_bytes"] if tc else None

    meta = dict(device=str(device), card=(torch.cuda.get_device_name(device)
                                          if device.type == "cuda" else platform.processor()
                                          or platform.machine()),
                threads=torch.get_num_threads(), torch=torch.__version__, commit=commit(),
                date=time.strftime("%Y-%m-%d"), memory_kind=memory_kind, args=vars(args))
    print(f"\nESWN memory benchmark  ({meta['device']}, {meta['card']}, torch {meta['torch']}, "
          f"{meta['threads']} threads, commit {meta['commit']}, {meta['date']})")
    print(f"memory = {memory_kind}; B={args.batch} L={args.layers} C={args.in_channels} "
          f"D_s={args.split} k={args.edges_per_node}")
    hdr = (f"{'variant':<18} {'N':>5} {'edges':>9} {'memory MiB':>11} {'B/edge/layer':>12} "
           f"{'vs WN':>8} {'vs torch':>8} {'time s':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        f = lambda x: "-" if x is None else f"{x:.4f}"  # noqa: E731
        print(f"{r['variant']:<18} {r['N']:>5} {r['edges']:>9} "
              f"{r['memory_bytes'] / 2 ** 20:>11.2f} {r['bytes_per_edge_per_layer']:>12.1f} "
              f"{f(r['vs_WN']):>8} {f(r['vs_torch']):>8} {r['time_s']:>8.3f}")
    tag = "gpu" if device.type == "cuda" else "cpu"
    jpath = os.path.join(args.out, f"memory_{tag}.json")
    with open(jpath, "w") as fh:
        json.dump(dict(meta=meta, results=results), fh, indent=1)
    ppath = plot(results, os.path.join(args.out, f"memory_{tag}.png"), memory_kind)
    print(f"\nwrote {jpath}" + (f" and {ppath}" if ppath else ""))
    return results


if __name__ == "__main__":
    main()
