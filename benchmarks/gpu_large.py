"""Large-tensor correctness check on CUDA: ops whose (E, C) tensors hold more than 2^31 elements.

Standalone script (not collected by pytest):

    python benchmarks/gpu_large.py                       # E = 140M, C = 16 (fp32: 9 GB/tensor)
    python benchmarks/gpu_large.py --edges 200000000 --channels 16 --backend triton
    python benchmarks/gpu_large.py --device cpu --edges 200000 --radius-n 3000   # smoke test

Every op runs on the whole tensor; its result is checked on a sample of segments (random ones,
plus the last segments, whose elements lie beyond 2^31 from the start, and the segments around
the 2^31 element boundary) against a float64 reference computed on the CPU for those segments
only. Prints sizes, timings and PASS/FAIL per check; exits 1 on any failure.

Memory (E = 140M, C = 16, fp32; one (E, C) tensor = 8.96 GB, perm int64 = 1.1 GB): at most four
(E, C) tensors live at once (x, an output, an incoming gradient, the input gradient: softmax
backward), about 37 GB plus ~2 GB of indices and the allocator's slack; fits an 80 GB GPU.
radius_edges is checked separately with NA = NB = --radius-n points in one pair (N*M > 2^31 by
default), a radius that keeps the edge count moderate.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import traceback

import torch

# run as a script from the repository root (a source checkout with the extension built in place)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402

FAILURES: list = []


def log(msg):
    print(msg, flush=True)


def gb(n_bytes):
    return f"{n_bytes / 1e9:.2f} GB"


def check(name, fn):
    t = time.time()
    try:
        fn()
        log(f"PASS  {name}  ({time.time() - t:.1f} s)")
    except Exception as exc:  # noqa: BLE001  report and go on
        FAILURES.append(name)
        log(f"FAIL  {name}  ({time.time() - t:.1f} s): {type(exc).__name__}: {exc}")
        traceback.print_exc(limit=3)
    finally:
        if torch.cuda.is_available():
            torch.cuda.synchronize()
            torch.cuda.empty_cache()


def make_ptr(E, avg, gen_device, seed):
    """Random segment lengths in [0, 2 avg] (some empty), summing to E exactly."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    S = max(1, E // avg)
    counts = torch.randint(0, 2 * avg + 1, (S,), generator=g, dtype=torch.int64)
    total = int(counts.sum())
    # rescale to sum E (keep integers): adjust with the cumulative sum
    cs = torch.cumsum(counts, 0).double() * (E / max(total, 1))
    ptr = torch.zeros(S + 1, dtype=torch.int64)
    ptr[1:] = cs.round().long()
    ptr[-1] = E
    ptr[1:] = torch.maximum(ptr[1:], ptr[:-1].cummax(0).values)  # monotone after rounding
    return ptr.to(gen_device)


def sample_segments(ptr_cpu, C, n, seed):
    """Random segments + the last ones + those around element offset 2^31 (row 2^31 / C)."""
    S = ptr_cpu.numel() - 1
    g = torch.Generator().manual_seed(seed)
    picks = set(torch.randint(0, S, (n,), generator=g).tolist())
    picks.update(range(max(0, S - 8), S))
    boundary_row = (2 ** 31) // C
    s_b = int(torch.searchsorted(ptr_cpu, torch.tensor([boundary_row]), right=True)[0]) - 1
    picks.update(range(max(0, s_b - 3), min(S, s_b + 4)))
    picks.update(range(0, min(S, 4)))
    return sorted(picks)


def seg_rows(ptr_cpu, perm, s):
    a, b = int(ptr_cpu[s]), int(ptr_cpu[s + 1])
    if perm is None:
        return torch.arange(a, b, device=ptr_cpu.device)
    return perm[a:b].long().cpu()


def gather_rows(t, rows):
    return t.index_select(0, rows.to(t.device)).double().cpu()


def assert_close(got, want, what, rtol, atol):
    if not torch.allclose(got, want, rtol=rtol, atol=atol, equal_nan=True):
        err = (got - want).abs().max().item()
        raise AssertionError(f"{what}: max abs error {err:.3g} (rtol {rtol}, atol {atol})")


# ---------------------------------------------------------------------------------------------
def run(args):
    dev = torch.device(args.device)
    dt = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    idt = {"int64": torch.int64, "int32": torch.int32}[args.index_dtype]
    E, C = args.edges, args.channels
    eswn_ops.set_backend(args.backend)
    esz = torch.finfo(dt).bits // 8
    log(f"device {dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'}), "
        f"backend {args.backend}, dtype {args.dtype}, index {args.index_dtype}")
    log(f"E = {E:,}, C = {C}: E*C = {E * C:,} elements ({'>' if E * C > 2**31 else '<='} "
        f"2^31 = {2**31:,}); one (E, C) tensor {gb(E * C * esz)}, perm {gb(E * 8)}; "
        f"peak about 4 of them = {gb(4 * E * C * esz + 2 * E * 8)}")
    if dev.type == "cuda":
        free, total = torch.cuda.mem_get_info(dev)
        log(f"GPU memory free {gb(free)} of {gb(total)}")

    torch.manual_seed(args.seed)
    ptr = make_ptr(E, args.avg_seg, dev, args.seed).to(idt)
    ptr_cpu = ptr.long().cpu()
    S = ptr.numel() - 1
    perm = torch.randperm(E, device=dev).to(idt) if not args.no_perm else None
    x = torch.randn(E, C, device=dev, dtype=dt)
    segs = sample_segments(ptr_cpu, C, args.samples, args.seed)
    log(f"S = {S:,} segments (avg length {E / S:.1f}), checking {len(segs)} of them")
    tol = dict(rtol=1e-5, atol=1e-5) if dt == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    perms = [("perm", perm)] if perm is not None else []
    perms.append(("noperm", None))

    def ref_max(vals):
        """vals (n, C) float64 in segment order -> (max (C,), first position (C,))"""
        m = vals.max(0).values
        pos = (vals == m).to(torch.int8).argmax(0)
        return m, pos

    for pname, pm in perms:
        def t_segment_max():
            out, arg = eswn_ops.segment_max(x, ptr, pm)
            for s in segs:
                rows = seg_rows(ptr_cpu, pm, s)
                o, a = out[s].double().cpu(), arg[s].cpu()
                if rows.numel() == 0:
                    assert bool((o == 0).all()) and bool((a == -1).all()), f"empty segment {s}"
                    continue
                m, pos = ref_max(gather_rows(x, rows))
                assert torch.equal(o, m), f"segment {s}: max differs"
                assert torch.equal(a, rows[pos]), f"segment {s}: arg differs"
            del out, arg

        check(f"segment_max[{pname}]", t_segment_max)

        def t_segment_max_backward():
            xr = x.detach().requires_grad_(True)
            out, arg = eswn_ops.segment_max(xr, ptr, pm)
            g = torch.randn_like(out)
            (gx,) = torch.autograd.grad(out, xr, g)
            del out, xr
            argc = arg.cpu()
            for s in segs:
                rows = seg_rows(ptr_cpu, pm, s)
                if rows.numel() == 0:
                    continue
                want = torch.zeros(rows.numel(), C, dtype=torch.float64)
                gs = g[s].double().cpu()
                for c in range(C):
                    hit = (rows == argc[s, c]).nonzero()[:, 0]
                    want[hit, c] = gs[c]
                assert torch.equal(gather_rows(gx, rows), want), f"segment {s}: grad differs"
            # global: the gradient mass is conserved (every non-empty (s, c) lands once)
            nonempty = (arg >= 0).to(g.dtype)
            tot_want = (g.double() * nonempty.double()).sum().item()
            tot = gx.double().sum().item()
            assert math.isclose(tot, tot_want, rel_tol=1e-6, abs_tol=1e-3), (tot, tot_want)
            del gx, g, arg

        if not args.skip_backward:
            check(f"segment_max backward[{pname}]", t_segment_max_backward)

    pm = perm
    pname = "perm" if perm is not None else "noperm"
    gw = torch.Generator().manual_seed(args.seed + 1)
    cmid = args.cmid
    W = (torch.randn(cmid, C, generator=gw, dtype=torch.float64) / math.sqrt(C)).to(dev, dt)
    bias = torch.randn(cmid, generator=gw, dtype=torch.float64).to(dev, dt)

    def t_linear():
        xr = x.detach().requires_grad_(not args.skip_backward)
        Wr = W.detach().requires_grad_(not args.skip_backward)
        br = bias.detach().requires_grad_(not args.skip_backward)
        out, arg = eswn_ops.linear_segment_max(xr, Wr, br, ptr, pm)
        W64, b64 = W.double().cpu(), bias.double().cpu()
        for s in segs:
            rows = seg_rows(ptr_cpu, pm, s)
            o, a = out[s].double().cpu(), arg[s].cpu()
            if rows.numel() == 0:
                assert bool((o == 0).all()) and bool((a == -1).all()), f"empty segment {s}"
                continue
            y = gather_rows(x, rows) @ W64.T + b64
            m, pos = ref_max(y)
            assert_close(o, m, f"segment {s}: linear max", 1e-4, 1e-4)
            # an arg may differ only at a near tie: the product at both rows must agree
            ya = y[(rows[:, None] == a[None, :]).to(torch.int8).argmax(0), torch.arange(cmid)]
            assert_close(ya, m, f"segment {s}: value at arg", 1e-4, 1e-4)
        if args.skip_backward:
            return
        g = torch.randn_like(out)
        gx, gW, gb_ = torch.autograd.grad(out, [xr, Wr, br], g)
        del out, xr
        # grad_weight / grad_bias in float64 on the device from arg (chunked over channels)
        valid = arg >= 0
        gW_want = torch.zeros(cmid, C, dtype=torch.float64, device=dev)
        for c in range(cmid):
            sel = valid[:, c]
            rows_c = arg[sel, c]
            gW_want[c] = (g[sel, c].double()[:, None] * x.index_select(0, rows_c).double()
                          ).sum(0)
        gb_want = (g.double() * valid.double()).sum(0)
        assert_close(gW.double(), gW_want, "grad_weight", 1e-4, 1e-2)
        assert_close(gb_.double(), gb_want, "grad_bias", 1e-4, 1e-2)
        argc, gc = arg.cpu(), g.double().cpu()
        for s in segs:
            rows = seg_rows(ptr_cpu, pm, s)
            if rows.numel() == 0:
                continue
            want = torch.zeros(rows.numel(), C, dtype=torch.float64)
            for c in range(cmid):
                hit = (rows == argc[s, c]).nonzero()[:, 0]
                want[hit] += gc[s, c] * W64[c]
            assert_close(gather_rows(gx, rows), want, f"segment {s}: grad x", 1e-4, 1e-4)
        del gx, g, arg

    check(f"linear_segment_max{'' if args.skip_backward else ' + backward'}[{pname}] "
          f"(Cmid {cmid})", t_linear)

    def t_mean():
        xr = x.detach().requires_grad_(not args.skip_backward)
        out = eswn_ops.segment_mean_gather(xr, ptr, pm)
        for s in segs:
            rows = seg_rows(ptr_cpu, pm, s)
            if rows.numel() == 0:
                continue
            want = gather_rows(x, rows).mean(0, keepdim=True).expand(rows.numel(), C)
            assert_close(gather_rows(out, rows), want, f"segment {s}: mean", **tol)
        if args.skip_backward:
            return
        g = torch.randn_like(out)
        del out
        (gx,) = torch.autograd.grad(eswn_ops.segment_mean_gather(xr, ptr, pm), xr, g)
        for s in segs:
            rows = seg_rows(ptr_cpu, pm, s)
            if rows.numel() == 0:
                continue
            want = gather_rows(g, rows).mean(0, keepdim=True).expand(rows.numel(), C)
            assert_close(gather_rows(gx, rows), want, f"segment {s}: mean grad", **tol)
        del gx, g

    check(f"segment_mean_gather{'' if args.skip_backward else ' + backward'}[{pname}]", t_mean)

    for log_mode in (False, True):
        def t_softmax():
            xr = x.detach().requires_grad_(not args.skip_backward)
            fn = eswn_ops.segment_log_softmax if log_mode else eswn_ops.segment_softmax
            out = fn(xr, ptr, pm)
            for s in segs:
                rows = seg_rows(ptr_cpu, pm, s)
                if rows.numel() == 0:
                    continue
                v = gather_rows(x, rows)
                want = torch.log_softmax(v, 0) if log_mode else torch.softmax(v, 0)
                assert_close(gather_rows(out, rows), want, f"segment {s}: softmax", **tol)
            if args.skip_backward:
                return
            g = torch.randn_like(out)
            (gx,) = torch.autograd.grad(out, xr, g)
            del out
            for s in segs:
                rows = seg_rows(ptr_cpu, pm, s)
                if rows.numel() == 0:
                    continue
                v = gather_rows(x, rows).requires_grad_(True)
                y = torch.log_softmax(v, 0) if log_mode else torch.softmax(v, 0)
                (want,) = torch.autograd.grad(y, v, gather_rows(g, rows))
                assert_close(gather_rows(gx, rows), want, f"segment {s}: softmax grad", **tol)
            del gx, g

        name = "segment_log_softmax" if log_mode else "segment_softmax"
        check(f"{name}{'' if args.skip_backward else ' + backward'}[{pname}]", t_softmax)

    del x, perm
    if dev.type == "cuda":
        torch.cuda.empty_cache()

    if args.radius_n > 0:
        def t_radius():
            n = args.radius_n
            gr = torch.Generator().manual_seed(args.seed + 2)
            xa = torch.rand(n, 3, generator=gr, dtype=torch.float64).to(dev, dt)
            xb = torch.rand(n, 3, generator=gr, dtype=torch.float64).to(dev, dt)
            p = torch.tensor([0, n], device=dev)
            # expected edges about n^2 * (4/3 pi r^3) in the unit cube: choose r for ~args.radius_e
            r = (args.radius_e / (n * n) * 3 / (4 * math.pi)) ** (1 / 3)
            log(f"      radius_edges: NA = NB = {n:,} (N*M = {n * n:,}), r = {r:.4g}")
            xa.requires_grad_(True)
            src, dst, dist = eswn_ops.radius_edges(xa, xb, p, p, r)
            log(f"      {src.numel():,} edges")
            srcc, dstc = src.cpu(), dst.cpu()
            # sample A-nodes (random + the last ones) and compare their full neighbour lists
            picks = torch.cat([torch.randint(0, n, (64,), generator=gr),
                               torch.arange(max(0, n - 4), n)]).unique()
            xb64 = xb.double().cpu()
            lo = torch.searchsorted(srcc, picks)
            hi = torch.searchsorted(srcc, picks, right=True)
            eps = 1e-5 * max(1.0, r)
            for a, l, h in zip(picks.tolist(), lo.tolist(), hi.tolist()):
                d = (xb64 - xa[a].detach().double().cpu()).norm(dim=1)
                sure = set((d <= r - eps).nonzero()[:, 0].tolist())
                maybe = set((d <= r + eps).nonzero()[:, 0].tolist())
                got = dstc[l:h].tolist()
                assert got == sorted(got), f"A-node {a}: dst not sorted"
                got = set(got)
                assert sure <= got <= maybe, f"A-node {a}: neighbours differ"
                gd = dist[l:h].detach().double().cpu()
                assert_close(gd, d[dstc[l:h]], f"A-node {a}: dist", 1e-4, 1e-5)
            # grad of sum(dist) w.r.t. xa at the sampled nodes
            (gxa,) = torch.autograd.grad(dist.sum(), xa)
            for a, l, h in zip(picks.tolist(), lo.tolist(), hi.tolist()):
                diff = xa[a].detach().double().cpu()[None, :] - xb64[dstc[l:h]]
                nrm = diff.norm(dim=1, keepdim=True)
                want = torch.where(nrm > 0, diff / nrm.clamp(min=1e-300),
                                   torch.zeros_like(diff)).sum(0)
                assert_close(gxa[a].double().cpu(), want, f"A-node {a}: grad", 1e-3, 1e-3)

        check("radius_edges (N*M > 2^31)" if args.radius_n ** 2 > 2 ** 31 else "radius_edges",
              t_radius)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--edges", type=int, default=140_000_000)
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--cmid", type=int, default=16, help="linear_segment_max output channels")
    ap.add_argument("--avg-seg", type=int, default=100, help="average segment length")
    ap.add_argument("--samples", type=int, default=256, help="random segments to check")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--index-dtype", default="int64", choices=["int64", "int32"])
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--no-perm", action="store_true", help="only the perm=None path")
    ap.add_argument("--skip-backward", action="store_true")
    ap.add_argument("--radius-n", type=int, default=50_000,
                    help="points per side for the radius check (0: skip)")
    ap.add_argument("--radius-e", type=int, default=20_000_000,
                    help="about how many radius edges to produce")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        log("FAIL  CUDA is not available (use --device cpu for a smoke test)")
        return 2
    t0 = time.time()
    try:
        run(args)
    except Exception as exc:  # noqa: BLE001  e.g. out of memory while building the inputs
        FAILURES.append("setup")
        log(f"FAIL  setup: {type(exc).__name__}: {exc}")
        traceback.print_exc()
    log(f"{'FAIL' if FAILURES else 'PASS'}: {len(FAILURES)} failed check(s) "
        f"{FAILURES if FAILURES else ''} in {time.time() - t0:.0f} s")
    return 1 if FAILURES else 0


if __name__ == "__main__":
    sys.exit(main())
