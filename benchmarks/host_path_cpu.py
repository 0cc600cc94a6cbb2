"""The Python host path of the Triton ops per call, measured on the CPU with the kernels stood in.

    python benchmarks/host_path_cpu.py [--calls 5000] [--repeats 7] [--ops ...] [--profile]

Why. At the training size (E = 262,144) a Triton op on the GPU is bound by host time (issue 5:
benchmarks/host_profile.py, on the card), and most of that host time is Python that does not
depend on the GPU: the public wrapper's checks, the eager fast path, the op body's checks, the
tile choice, two allocations and the cached launch's key (``eswn_ops/triton/_launch.py``). This
script times exactly that path on a machine without a GPU, so that a change to it can be
measured before a device call: every Triton kernel's ``FastKernel`` gets a stand-in for its
``JITFunction`` whose "compile" returns a kernel object whose launch does nothing, and
``torch.cuda.current_device`` / the current stream are stood in too. Everything else (the
launcher choice, the launch key, the cache lookup, the argument order given to the kernel)
runs as on the card, on CPU tensors.

Columns: us per call of the Triton package function (``eswn_ops.triton.<op>``, the path of
``eswn_ops.<op>`` after its own checks) with no input needing grad, min over ``--repeats``
loops of ``--calls`` calls. ``--profile`` adds a cProfile of the first op by own time. The
figures are the development CPU's, not a GPU host's (on the H200 hosts of 2026-12-21 the same
Python ran ~1.3-2x faster); compare versions only within one run or one machine.
"""
from __future__ import annotations

import argparse
import cProfile
import contextlib
import io
import os
import pstats
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.ops_gpu import graph  # noqa: E402


class _StandInCompiled:
    """What a JITFunction launch returns, with a launch that does nothing."""

    function = None
    packed_metadata = None

    def run(self, *args):
        pass

    def launch_metadata(self, grid, stream, *args):
        return None


class _StandInJIT:
    """A JITFunction's launch interface (arg_names, params, fn[grid](...)) whose first launch
    per key 'compiles' to a _StandInCompiled instead of building a cubin."""

    def __init__(self, real):
        self.arg_names = real.arg_names
        self.params = real.params
        self.compiles = 0

    def __getitem__(self, grid):
        def go(*args, **kwargs):
            self.compiles += 1
            return _StandInCompiled()
        return go


@contextlib.contextmanager
def stood_in_kernels():
    """Every Triton kernel of eswn_ops.triton launched through a FastKernel whose JITFunction
    is a stand-in, on 'device 0' with a fixed stream; undone on exit."""
    import triton
    from eswn_ops.triton import _launch as L

    saved, stand_ins = [], []
    for name, mod in list(sys.modules.items()):
        if not name.startswith("eswn_ops.triton."):
            continue
        for v in vars(mod).values():
            if isinstance(v, triton.runtime.jit.JITFunction):
                saved.append((v, v.__dict__.get("_eswn_fast")))
                stand_ins.append(_StandInJIT(v))
                v._eswn_fast = L.FastKernel(stand_ins[-1])
    cur, stream = torch.cuda.current_device, getattr(torch._C, "_cuda_getCurrentRawStream", None)
    torch.cuda.current_device = lambda: 0
    torch._C._cuda_getCurrentRawStream = lambda d: 0
    try:
        yield stand_ins
    finally:
        torch.cuda.current_device = cur
        if stream is None:
            del torch._C._cuda_getCurrentRawStream
        else:
            torch._C._cuda_getCurrentRawStream = stream
        for v, fk in saved:
            if fk is None:
                v.__dict__.pop("_eswn_fast", None)
            else:
                v._eswn_fast = fk


def cases(E: int, C: int = 16):
    import eswn_ops.triton as T

    src, dst, row_ptr, col_perm, col_ptr, na = graph(E, 32, torch.device("cpu"))
    x = torch.randn(E, C)
    w = torch.randn(C, C)
    b = torch.randn(C)
    return {
        "segment_max": lambda: T.segment_max(x, row_ptr),
        "segment_max_perm": lambda: T.segment_max(x, col_ptr, col_perm),
        "linear_segment_max": lambda: T.linear_segment_max(x, w, b, row_ptr),
        "mean_gather_perm": lambda: T.segment_mean_gather(x, col_ptr, col_perm),
        "softmax": lambda: T.segment_softmax(x, row_ptr),
        "softmax_perm": lambda: T.segment_softmax(x, col_ptr, col_perm),
    }


def layer_cases(E: int, C: int = 16, D: int = 16):
    """One fused weaving layer (eswn_ops.triton.weave), forward + backward, per mode: the
    eager training path of ESWN(cuda_graphs=False) on the GPU, ~10 launches a layer."""
    from eswn_ops.edge_set import EdgeSet
    from eswn_ops.nn.eswn import WeaveLayer
    from eswn_ops.triton import weave

    deg = 32
    na = max(E // deg, 4 * deg)  # one pair, 32 distinct B-nodes per A-node
    src = torch.arange(na).repeat_interleave(deg)
    dst = (src + 4 * torch.arange(deg).repeat(na) + 1) % na
    E = src.numel()
    ptr = torch.tensor([0, na])
    es = EdgeSet.from_coo(src, dst, ptr, ptr)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    out = {}
    for first, cross in ((True, "mean"), (False, "mean"), (False, "transpose")):
        layer = WeaveLayer(2 * D + 1 if first else 2 * C, C, C).train()
        if first:
            state = [torch.randn(na, D), torch.randn(na, D), torch.rand(E)]
        else:
            state = [torch.randn(E, C), torch.randn(E, C)]
        state = [t.requires_grad_() for t in state]
        params = layer.tensors()
        ones = torch.ones(E, C)
        wrt = state + list(layer.parameters())

        def step(state=state, layer=layer, params=params, first=first, cross=cross, wrt=wrt):
            gA, gB = weave.weave_layer(state, idx, params, layer.bn_a, layer.bn_b, first,
                                       cross)
            # autograd.grad, not backward: nothing accumulates into .grad (adds on the CPU
            # over the stand-ins' uninitialised outputs, which a GPU step would not pay)
            torch.autograd.grad((gA, gB), wrt, (ones, ones))

        out[f"weave {'first' if first else 'later'} {cross}"] = step
    return out


@contextlib.contextmanager
def fused_path_on_cpu():
    """weave_layer takes its fused path on CPU tensors (it would fall back to the composition
    of ops there), as scripts/triton_compile_check.py makes it."""
    from eswn_ops.triton import weave

    def no_fallback(*a, **k):
        raise AssertionError("weave_layer fell back to the unfused composition")

    saved = (weave.supported, weave._fallback)
    weave.supported = lambda *a, **k: True
    weave._fallback = no_fallback
    try:
        yield
    finally:
        weave.supported, weave._fallback = saved


def per_call_us(fn, calls: int, repeats: int) -> float:
    for _ in range(200):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--E", type=int, default=262144)
    p.add_argument("--calls", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--ops", nargs="+", default=None)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--layer-E", type=int, default=4096,
                   help="edges of the fused-layer cases (small: on the CPU a large torch.empty "
                        "costs an mmap, which a GPU's caching allocator does not)")
    p.add_argument("--no-layers", action="store_true", help="skip the fused-layer cases")
    args = p.parse_args(argv)
    # the real JITFunctions (the interpreter would wrap them at import) with stand-in launches
    os.environ.pop("TRITON_INTERPRET", None)
    import eswn_ops  # noqa: F401  (registers the ops)
    import eswn_ops.triton.weave  # noqa: F401  (its kernels get stand-ins too)

    table = cases(args.E)
    names = args.ops or list(table)
    print(f"Triton host path, us per call (kernels stood in), E = {args.E}, C = 16, "
          f"torch {torch.__version__}, {os.cpu_count()} CPUs")
    print(f"  {'op':<20} {'us':>7}  compiles (launches that missed the launch cache)")
    with stood_in_kernels() as stand_ins:
        with torch.no_grad():
            for name in names:
                before = sum(k.compiles for k in stand_ins)
                us = per_call_us(table[name], args.calls, args.repeats)
                print(f"  {name:<20} {us:7.2f}  {sum(k.compiles for k in stand_ins) - before}")
        if not args.no_layers and not args.ops:
            print(f"fused weaving layer, forward + backward, E = {args.layer_E}, C = 16 (us per "
                  f"layer; misses: launches that compiled)")
            with fused_path_on_cpu():
                for name, fn in layer_cases(args.layer_E).items():
                    before = sum(k.compiles for k in stand_ins)
                    us = per_call_us(fn, max(args.calls // 10, 1), args.repeats)
                    print(f"  {name:<24} {us:8.1f}  "
                          f"{sum(k.compiles for k in stand_ins) - before}")
        if args.profile:
            pr = cProfile.Profile()
            pr.enable()
            for _ in range(args.calls):
                table[names[0]]()
            pr.disable()
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(20)
            print(f"cProfile of {names[0]} ({args.calls} calls), by own time:")
            print(s.getvalue())


if __name__ == "__main__":
    main()
