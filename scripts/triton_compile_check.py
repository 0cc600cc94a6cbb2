"""Compile the fused weaving layer's Triton kernels for the H100 (sm_90) without a GPU.

    python scripts/triton_compile_check.py [--regs] [--nodes 1 2] [--block-r 16]

The Triton interpreter (CPU tests, TRITON_INTERPRET=1) runs the kernels' Python, not the
compiler, so an error that only the compiler sees (a tl.dot or tl.reshape shape it rejects,
a layout it cannot convert, an unsupported op) would surface only on the card. This script
runs eswn_ops/triton/weave.py's layer (forward and backward; modes first / mean / transpose;
fp32 and fp64; training, and inference forward) on small CPU tensors with every kernel of
_weave_kernels.py replaced by a recorder, so that what it compiles is each launch as weave.py
makes it: the same constexprs, argument types, num_warps and Triton's own argument
specialisation (divisibility by 16, ints equal to 1; Launch), at the shipped settings with the
given nodes per step (every CONFIG *_nodes key) and BR, at the channel widths of the training
step (split 16, 16 channels). Each distinct launch is lowered through Triton's CUDA backend
down to a cubin (Triton's own ptxas) for a GPUTarget of compute capability 9.0. --regs also
prints ptxas's register and spill counts per kernel (the figures in benchmarks/NOTES.md).
Exit status 1 when any kernel fails to compile. Needs TRITON_INTERPRET unset.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import re
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

if os.environ.get("TRITON_INTERPRET", "0") == "1":
    sys.exit("triton_compile_check: unset TRITON_INTERPRET (the interpreter compiles nothing)")

import torch  # noqa: E402
import triton  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.compiler import ASTSource, make_backend  # noqa: E402
from triton.runtime.jit import create_function_from_signature  # noqa: E402

from eswn_ops.edge_set import EdgeSet  # noqa: E402
from eswn_ops.nn.eswn import WeaveLayer  # noqa: E402
from eswn_ops.triton import _weave_kernels as K  # noqa: E402
from eswn_ops.triton import weave  # noqa: E402

TARGET = GPUTarget("cuda", 90, 32)
BACKEND = make_backend(TARGET)
LAUNCH_OPTIONS = ("num_warps", "num_stages", "num_ctas")
# the training step's widths (benchmarks/train_step.py): split D = 16, C = 16 channels
D, C = 16, 16


class Launch:
    """One launch as weave.py made it: the kernel, and the signature, constexprs, attributes and
    options that Triton's launcher derives from its arguments."""

    def __init__(self, fn, args, kwargs, phase):
        self.fn, self.phase = fn, phase
        # Triton's own binder and argument packing, as JITFunction.run applies them to a real
        # launch: an int equal to 1 becomes a constexpr, and ints divisible by 16 and 16-byte
        # aligned pointers get tt.divisibility = 16, which lets the compiler vectorise the
        # loads (a compile without them is not what runs: seg_b2's spills at its shipped
        # setting were 4,448 B a thread unspecialised against 3,620 B specialised)
        binder = create_function_from_signature(fn.signature, fn.params, BACKEND)
        bound, spec, opts = binder(*args, **kwargs)
        options, self.signature, constexprs, self.attrs = fn._pack_args(BACKEND, kwargs, bound,
                                                                         spec, opts)
        self.constexprs = {fn.arg_names[k[0]]: v for k, v in constexprs.items()}
        self.options = {k: getattr(options, k) for k in LAUNCH_OPTIONS}

    def key(self):
        return (self.fn.__name__, tuple(self.signature.items()), tuple(self.constexprs.items()),
                tuple(sorted((k, str(v)) for k, v in self.attrs.items())),
                tuple(self.options.items()))

    def describe(self):
        c = self.constexprs
        f64 = "fp64" if "*fp64" in self.signature.values() else "fp32"
        stack = " stacked" if c.get("STACK") else ""
        return (f"{self.fn.__name__}{stack} mode={c.get('MODE')} {f64} G={c.get('G', 1)} "
                f"BR={c.get('BR', '-')} warps={self.options['num_warps']} {self.phase}")


def launchable() -> dict:
    """The kernels of _weave_kernels that weave.py launches: by that file's convention the
    JIT functions named *_kernel (the others are helpers inlined into them)."""
    return {n: f for n, f in vars(K).items()
            if isinstance(f, triton.runtime.JITFunction) and n.endswith("_kernel")}


@contextlib.contextmanager
def recording(launches: list, phase: list):
    """Every kernel of _weave_kernels replaced by a recorder of its launches; the layer made
    to take the fused path on CPU tensors (whose launches then run nothing)."""
    kernels = launchable()

    class Recorder:
        def __init__(self, fn):
            self.fn = fn

        def __getitem__(self, grid):
            def launch(*args, **kwargs):
                launches.append(Launch(self.fn, args, kwargs, phase[0]))
            return launch

    def no_fallback(*a, **k):
        raise AssertionError("weave_layer fell back to the unfused composition")

    saved = (weave.supported, weave._fallback)
    weave.supported = lambda *a, **k: True
    weave._fallback = no_fallback
    for n, f in kernels.items():
        setattr(K, n, Recorder(f))
    try:
        yield
    finally:
        for n, f in kernels.items():
            setattr(K, n, f)
        weave.supported, weave._fallback = saved


def record_layers(dtype, phase: list, launches: list):
    """Run the fused layer in each mode, training (forward + backward) then inference."""
    # 48 A- and 48 B-nodes, 4 edges per node but the last's 3 (the values are never read):
    # E = 191, like the training step's 262,141 no multiple of 16, and node counts that are
    # (8,192 there), so that Triton specialises the integer sizes alike (Launch)
    n = 48
    src = torch.arange(n).repeat_interleave(4)[:-1]
    dst = ((src + torch.tensor([0, 5, 17, 30]).repeat(n)[:-1]) % n)
    ptr = torch.tensor([0, n])
    es = EdgeSet.from_coo(src, dst, ptr, ptr)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    E = es.num_edges
    for first, cross in ((True, "mean"), (False, "mean"), (False, "transpose")):
        layer = WeaveLayer(2 * D + 1 if first else 2 * C, C, C).to(dtype)
        if first:
            state = [torch.randn(n, D, dtype=dtype), torch.randn(n, D, dtype=dtype),
                     torch.rand(E, dtype=dtype)]
        else:
            state = [torch.randn(E, C, dtype=dtype) for _ in range(2)]
        for train in (True, False):
            phase[0] = "train" if train else "eval"
            layer.train(train)
            st = [t.clone().requires_grad_(train) for t in state]
            with torch.set_grad_enabled(train):
                gA, gB = weave.weave_layer(st, idx, layer.tensors(), layer.bn_a, layer.bn_b,
                                           first, cross)
                if train:
                    torch.autograd.grad(gA.sum() + gB.sum(), st + list(layer.parameters()))


def collect(nodes: list, block_r: int) -> list:
    """The distinct launches at each nodes-per-step setting (fp64 at the first only)."""
    launches, phase, seen, out = [], ["train"], set(), []
    saved = dict(weave.CONFIG)
    try:
        with recording(launches, phase):
            for i, g in enumerate(nodes):
                weave.CONFIG.update({k: g for k in weave.CONFIG if k.endswith("_nodes")},
                                    block_r=block_r)
                for dtype in (torch.float32, torch.float64)[:2 if i == 0 else 1]:
                    record_layers(dtype, phase, launches)
            # the opt-in variants that change a kernel's code, at the shipped nodes per step:
            # seg_b2's stacked products
            weave.CONFIG.update({k: v for k, v in saved.items() if k.endswith("_nodes")},
                                b2_stack=1)
            record_layers(torch.float32, phase, launches)
    finally:
        weave.CONFIG.clear()
        weave.CONFIG.update(saved)
    for launch in launches:
        if launch.key() not in seen:
            seen.add(launch.key())
            out.append(launch)
    return out


def ptxas_counts(ptx: str):
    """(registers, spill bytes) of the kernel, from Triton's ptxas -v; None if unavailable."""
    from triton.backends.nvidia.compiler import get_ptxas

    ptxas = get_ptxas(90).path
    with tempfile.NamedTemporaryFile("w", suffix=".ptx", delete=False) as fh:
        fh.write(ptx)
    try:
        err = subprocess.run([ptxas, "-arch=sm_90a", "-v", fh.name, "-o", os.devnull],
                             capture_output=True, text=True).stderr
    finally:
        os.unlink(fh.name)
    regs = re.search(r"Used (\d+) registers", err)
    spill = re.search(r"(\d+) bytes spill stores", err)
    return (int(regs.group(1)) if regs else None, int(spill.group(1)) if spill else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 2],
                    help="nodes per step of the segment kernels (fp32; fp64 at the first)")
    ap.add_argument("--block-r", type=int, default=weave.CONFIG["block_r"])
    ap.add_argument("--regs", action="store_true", help="print ptxas registers / spills")
    args = ap.parse_args(argv)
    launches = collect(args.nodes, args.block_r)
    missing = sorted(set(launchable()) - {launch.fn.__name__ for launch in launches})
    if missing:  # a kernel that no launch reaches is not checked: say so and fail
        print(f"FAIL kernels never launched by weave.py: {missing}", flush=True)
    failures = len(missing)
    done = 0
    for launch in launches:
        what = launch.describe()
        try:
            src = ASTSource(fn=launch.fn, signature=launch.signature,
                            constexprs=launch.constexprs, attrs=launch.attrs)
            k = triton.compile(src, target=TARGET, options=launch.options)
            if not k.asm.get("cubin"):
                raise RuntimeError("no cubin")
        except Exception as exc:  # report every failing kernel, then fail
            failures += 1
            print(f"FAIL {what}: {type(exc).__name__}: {str(exc)[:600]}", flush=True)
            continue
        done += 1
        extra = ""
        if args.regs:
            regs, spill = ptxas_counts(k.asm["ptx"])
            extra = f": {regs} registers, {spill} B spills"
        print(f"ok   {what}{extra}", flush=True)
    print(f"{done} kernels compiled for sm_90, {failures} failures")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
