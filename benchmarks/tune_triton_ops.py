"""Triton segment ops vs the compiled CUDA ops, with a small sweep of the Triton tile settings
(the module-level CONFIG dicts), in one GPU call (< 90 s).

    python benchmarks/tune_triton_ops.py [--sizes 262144 4194304] [--variants N] [--quick]

For every op and grouping (src: contiguous, perm: gathered through col_perm) and every
variant of CONFIG: checks the Triton result against eswn_ops.reference (and a rerun for
bit-identity), times it (CUDA-event median of 20), prints a table next to the compiled CUDA op
and the best variant per op and size. Then the host-side cost per call (the wrapper path, no
GPU wait) at the small size, and a few special-value / int64-offset checks.
Graph as benchmarks/ops_gpu.py: C = 16 fp32, 32 edges per A-node, B-nodes random.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import traceback

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
from eswn_ops import reference as R  # noqa: E402
from benchmarks._timing import copy_bandwidth, cuda_time, host_us as _host_us  # noqa: E402
from benchmarks.ops_gpu import graph, traffic  # noqa: E402

import eswn_ops.triton  # noqa: E402,F401

MODS = {n: sys.modules[f"eswn_ops.triton.{n}"] for n in
        ("segment_max", "linear_segment_max", "segment_mean_gather", "segment_softmax")}
U = sys.modules["eswn_ops.triton._utils"]

# (label, overrides) per grouping, tried after the shipped CONFIG of each op ("shipped", the
# v0 of the summary). budget = elements of the (SEGS, BLOCK_R, BLOCK_C) tile: with C = 16 and
# BLOCK_R = 32, 4096 -> 8 segments/program. row_factor 1.5 -> BLOCK_R = 64 at 32 rows/segment
# on average (the dst segments, Poisson(32), then fit one tile: the one-pass path).
VARIANTS = {
    "src": [("b4096 w4", dict(budget=4096, num_warps=4)),
            ("b2048 w2", dict(budget=2048, num_warps=2)),
            ("b8192 w8", dict(budget=8192, num_warps=8)),
            ("b8192 w4", dict(budget=8192, num_warps=4))],
    "perm": [("b4096 w4", dict(budget=4096, num_warps=4)),
             ("b2048 w2", dict(budget=2048, num_warps=2)),
             ("b8192 w8 r64", dict(budget=8192, num_warps=8, row_factor=1.5)),
             ("b4096 w4 r64", dict(budget=4096, num_warps=4, row_factor=1.5))],
}
LSM_VARIANTS = {
    # shipped since 2026-12-23: b2048 w4 tf32x3; before it b1024 w2 ieee
    "src": [("b1024 w2 ieee", dict(budget=1024, num_warps=2, dot="ieee")),
            ("b2048 w2 tf32x3", dict(budget=2048, num_warps=2)),
            ("b2048 w4 ieee", dict(dot="ieee")),
            ("b4096 w4 tf32x3", dict(budget=4096, num_warps=4)),
            ("b1024 w2 tf32x3", dict(budget=1024, num_warps=2)),
            ("b4096 w8 tf32x3", dict(budget=4096, num_warps=8)),
            ("b512 w1 ieee", dict(budget=512, num_warps=1, dot="ieee"))],
    "perm": [("b2048 w4", dict(budget=2048, num_warps=4)),
             ("b1024 w2", dict(budget=1024, num_warps=2)),
             ("b4096 w8 r64", dict(budget=4096, num_warps=8, row_factor=1.5)),
             ("b2048 w4 r64", dict(budget=2048, num_warps=4, row_factor=1.5))],
}


def cpu_time(fn, warmup=1, repeats=1):
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e3


def compare(name, got, ref):
    """(ok, note) of a Triton result against the reference."""
    if name.startswith("segment_max") or name.startswith("linear"):
        (o, a), (ro, ra) = got, ref
        mism = int((a != ra).sum())
        dmax = float((o - ro).abs().max()) if o.numel() else 0.0
        if name.startswith("segment_max"):
            return mism == 0 and torch.equal(o, ro), f"arg!={mism} |dout|={dmax:.1e}"
        # linear: y summed in another order than F.linear: near-ties may flip an arg
        return dmax <= 1e-4 and mism <= max(10, a.numel() // 100000), \
            f"arg!={mism} |dout|={dmax:.1e}"
    d = float((got - ref).abs().max()) if got.numel() else 0.0
    return torch.allclose(got, ref, rtol=1e-5, atol=1e-5), f"|d|={d:.1e}"


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", type=int, nargs="+", default=[262144, 4194304])
    p.add_argument("--variants", type=int, default=4)
    p.add_argument("--no-extra", action="store_true", help="skip the extra correctness checks")
    p.add_argument("--ops", nargs="*", default=None, help="substrings of op names to run")
    p.add_argument("--quick", action="store_true", help="shipped defaults only")
    args = p.parse_args(argv)
    nvar = 1 if args.quick else args.variants
    t_start = time.time()
    gpu = torch.cuda.is_available()
    dev = torch.device("cuda" if gpu else "cpu")  # CPU: smoke test under TRITON_INTERPRET=1
    timer = cuda_time if gpu else cpu_time
    sync = torch.cuda.synchronize if gpu else (lambda: None)
    C = 16
    has_cuda = gpu and eswn_ops.compiled_has_cuda()
    bw = copy_bandwidth() if gpu else float("nan")  # GB/s, bytes read + written
    print(f"card {torch.cuda.get_device_name() if gpu else 'cpu (smoke test)'}, torch "
          f"{torch.__version__}, compiled CUDA ops: {has_cuda}", flush=True)
    results = {}  # (op, E) -> dict(cuda=ms, variants=[(label, ms, ok, note)])
    for E in sorted(args.sizes, reverse=True):  # big first: compile once, reuse at small
        src, dst, row_ptr, col_perm, col_ptr, na = graph(E, 32, dev)
        S = na
        x = torch.randn(E, C, device=dev)
        w = torch.randn(C, C, device=dev)
        b = torch.randn(C, device=dev)
        cases = [
            ("segment_max(src)", "segment_max", "src",
             lambda: eswn_ops.segment_max(x, row_ptr), lambda: R.segment_max(x, row_ptr)),
            ("segment_max(perm)", "segment_max", "perm",
             lambda: eswn_ops.segment_max(x, col_ptr, col_perm),
             lambda: R.segment_max(x, col_ptr, col_perm)),
            ("linear_segment_max(src)", "linear_segment_max", "src",
             lambda: eswn_ops.linear_segment_max(x, w, b, row_ptr),
             lambda: R.linear_segment_max(x, w, b, row_ptr)),
            ("linear_segment_max(perm)", "linear_segment_max", "perm",
             lambda: eswn_ops.linear_segment_max(x, w, b, col_ptr, col_perm),
             lambda: R.linear_segment_max(x, w, b, col_ptr, col_perm)),
            ("segment_mean_gather(perm)", "segment_mean_gather", "perm",
             lambda: eswn_ops.segment_mean_gather(x, col_ptr, col_perm),
             lambda: R.segment_mean_gather(x, col_ptr, col_perm)),
            ("segment_mean_gather(src)", "segment_mean_gather", "src",
             lambda: eswn_ops.segment_mean_gather(x, row_ptr),
             lambda: R.segment_mean_gather(x, row_ptr)),
            ("segment_softmax(src)", "segment_softmax", "src",
             lambda: eswn_ops.segment_softmax(x, row_ptr), lambda: R.segment_softmax(x, row_ptr)),
            ("segment_softmax(perm)", "segment_softmax", "perm",
             lambda: eswn_ops.segment_softmax(x, col_ptr, col_perm),
             lambda: R.segment_softmax(x, col_ptr, col_perm)),
        ]
        for name, mod_name, key, ours, ref_fn in cases:
            nbytes = traffic(mod_name, key == "perm", E, S, C)
            if args.ops and not any(o in name for o in args.ops):
                continue
            mod = MODS[mod_name]
            default = dict(mod.CONFIG[key])
            row = results.setdefault((name, E), dict(bytes=nbytes, variants=[]))
            with eswn_ops.trusted_indices():
                if has_cuda:
                    with eswn_ops.backend("compiled"):
                        row["cuda"] = timer(ours)
                ref = ref_fn()
                vlist = [("shipped", {})] + (LSM_VARIANTS if mod_name == "linear_segment_max"
                                             else VARIANTS)[key]
                for label, over in vlist[:nvar]:
                    mod.CONFIG[key] = dict(default, **over)
                    try:
                        with eswn_ops.backend("triton"):
                            got = ours()
                            again = ours()
                            ok, note = compare(name, got, ref)
                            same = all(torch.equal(a, b2) for a, b2 in
                                       zip(got if isinstance(got, tuple) else (got,),
                                           again if isinstance(again, tuple) else (again,)))
                            if not same:
                                ok, note = False, note + " NOT bit-identical"
                            ms = timer(ours)
                        tile = U.seg_tile(mod.CONFIG[key], C, E, S, key == "perm",
                                          16 if mod_name == "linear_segment_max" else 1)
                        row["variants"].append((label, ms, ok, note, tile))
                    except Exception as e:  # keep going: one bad variant must not end the run
                        row["variants"].append((label, float("nan"), False,
                                                f"{type(e).__name__}: {str(e)[:120]}", None))
                        traceback.print_exc(limit=2)
                mod.CONFIG[key] = default
            best = min((v for v in row["variants"] if v[2]), key=lambda v: v[1], default=None)
            cuda = row.get("cuda", float("nan"))
            print(f"{name:<27} E={E:>8} cuda {cuda:7.4f} | " +
                  " ".join(f"[{v[0]}] {v[1]:.4f}{'' if v[2] else '!'}" for v in row["variants"]) +
                  (f" | best {best[0]} {best[1]:.4f} ms tile(SEGS,R,BC,w)={best[4]} "
                   f"ratio {best[1] / cuda:.2f}x" if best else " | no passing variant"),
                  flush=True)
            bad = [v for v in row["variants"] if not v[2]]
            for v in bad:
                print(f"    FAIL [{v[0]}]: {v[3]}", flush=True)
        del x, w, b, src, dst, row_ptr, col_perm, col_ptr
        if gpu:
            torch.cuda.empty_cache()
        print(f"  (elapsed {time.time() - t_start:.1f} s)", flush=True)

    print("\nSummary (ms; v0 = shipped default; best = fastest passing variant; "
          f"ratio = best / CUDA; %copy of the measured {bw:.0f} GB/s)")
    print(f"{'op':<27} {'E':>8} {'CUDA':>8} {'v0':>8} {'best':>8} {'ratio':>6} {'%copy':>6}  best variant")
    for (name, E), row in sorted(results.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        cuda = row.get("cuda", float("nan"))
        v0 = row["variants"][0][1] if row["variants"] else float("nan")
        best = min((v for v in row["variants"] if v[2]), key=lambda v: v[1], default=None)
        bms = best[1] if best else float("nan")
        pc = row["bytes"] / (bms * 1e-3) / (bw * 1e9) * 100 if best else float("nan")
        print(f"{name:<27} {E:>8} {cuda:>8.4f} {v0:>8.4f} {bms:>8.4f} {bms / cuda:>6.2f} "
              f"{pc:>5.0f}%  {best[0] + ' ' + str(best[4]) if best else '-'}")

    # ---- host cost per call at the small size (the GPU keeps up, so wall/call ~ host time)
    E = min(args.sizes)
    src, dst, row_ptr, col_perm, col_ptr, na = graph(E, 32, dev)
    x = torch.randn(E, C, device=dev)
    print(f"\nHost cost per call, E = {E} (us; 300 calls, one sync at the end):")

    def host_us(fn):
        return _host_us(fn, n=300 if gpu else 3, warmup=20 if gpu else 1, sync=sync)

    ops = torch.ops.eswn_ops
    smx = MODS["segment_max"]
    with eswn_ops.trusted_indices():
        for be in (["compiled"] if has_cuda else []) + ["triton"]:
            with eswn_ops.backend(be):
                print(f"  eswn_ops.segment_max [{be}]: {host_us(lambda: eswn_ops.segment_max(x, row_ptr)):.1f}")
    print(f"  torch.ops.eswn_ops.triton_segment_max: {host_us(lambda: ops.triton_segment_max(x, row_ptr, None)):.1f}")
    out = torch.empty(na, C, device=dev)
    arg = torch.empty(na, C, dtype=torch.int64, device=dev)
    SEGS, BR, BC, nw = U.seg_tile(smx.CONFIG["src"], C, E, na, False)

    def raw():
        smx._segment_max_fwd[(U.cdiv(na, SEGS), 1)](
            x, row_ptr, row_ptr, out, arg, na, E, C=C, HAS_PERM=False, IDX64=False,
            SEGS=SEGS, BLOCK_R=BR, BLOCK_C=BC, num_warps=nw)
    print(f"  raw JITFunction launch: {host_us(raw):.1f}")
    print(f"  torch.empty x2: {host_us(lambda: (torch.empty(na, C, device=dev), torch.empty(na, C, dtype=torch.int64, device=dev))):.1f}")

    # ---- special values, int64 offsets, other C / dtypes (small)
    print("\nExtra checks:")
    g = torch.Generator(device="cpu").manual_seed(1)
    nan, inf = float("nan"), float("inf")
    sizes = torch.randint(0, 90, (300,), generator=g)
    sizes[::7] = 0
    ptr = torch.zeros(301, dtype=torch.int64)
    ptr[1:] = sizes.cumsum(0)
    Ex = int(ptr[-1])
    ok_all = True
    combos = [(torch.float32, 5, True, True), (torch.float64, 150, False, False),
              (torch.float32, 16, True, False), (torch.float64, 16, False, True)]
    for dtype, Cx, force64, use_perm in ([] if args.no_extra else combos):
        xx = torch.randn(Ex, Cx, generator=g, dtype=torch.float64).to(dtype)
        xx[torch.randint(0, Ex, (20,), generator=g), 0] = nan
        xx[torch.randint(0, Ex, (20,), generator=g), Cx - 1] = inf
        xx[torch.randint(0, Ex, (20,), generator=g), Cx // 2] = -inf
        xx = xx.to(dev)
        pp = ptr.to(dev).int()
        perm = torch.randperm(Ex, generator=g).to(dev) if use_perm else None
        ww = torch.randn(7, Cx, generator=g, dtype=torch.float64).to(dtype).to(dev)
        bb = torch.randn(7, generator=g, dtype=torch.float64).to(dtype).to(dev)
        U.FORCE_INT64 = force64
        chk = []
        o, a = eswn_ops.triton.segment_max(xx, pp, perm)
        ro, ra = R.segment_max(xx, pp, perm)
        chk.append(("max", torch.equal(a, ra) and torch.allclose(o, ro, equal_nan=True)))
        xf = torch.nan_to_num(xx, posinf=0.0, neginf=0.0)
        o, a = eswn_ops.triton.linear_segment_max(xf, ww, bb, pp, perm)
        ro, ra = R.linear_segment_max(xf, ww, bb, pp, perm)
        chk.append(("lsm", torch.allclose(o, ro, 1e-4, 1e-4)))
        chk.append(("mean", torch.allclose(eswn_ops.triton.segment_mean_gather(xf, pp, perm),
                                           R.segment_mean_gather(xf, pp, perm), 1e-5, 1e-5)))
        for log in (False, True):
            refm = R.segment_log_softmax if log else R.segment_softmax
            chk.append((f"softmax{'_log' if log else ''}",
                        torch.allclose(eswn_ops.triton.segment_softmax(xx, pp, perm, log),
                                       refm(xx, pp, perm), 1e-5, 1e-5, equal_nan=True)))
        bad = [n for n, okk in chk if not okk]
        ok_all &= not bad
        print(f"  {dtype} C={Cx} int64={force64} perm={use_perm}: {'ok' if not bad else 'FAIL ' + str(bad)}",
              flush=True)
    U.FORCE_INT64 = False
    if args.no_extra:
        print("  skipped (--no-extra)")
    else:
        print(f"  special values / int64 offsets / C in (5, 16, 150) / fp32+fp64: "
              f"{'all ok' if ok_all else 'FAILURES above'}")
    print(f"\ntotal {time.time() - t_start:.1f} s")


if __name__ == "__main__":
    main()
