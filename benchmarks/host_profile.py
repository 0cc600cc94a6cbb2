"""Where the host time of one segment-op call goes at the training size (E = 262,144), where
the ops are host-bound on the GPU (issue 5: the Triton ops at 1.5-2.5x the compiled ones).

    python benchmarks/host_profile.py [--calls 300] [--ops segment_max softmax_perm ...]

For each case: host microseconds per call (no GPU wait inside the loop; one sync at the end)
of the public function on the compiled and on the Triton backend (with the Triton ops' C++ host
path, and with the Python one: launch mode "fast", column "triton-py"), and of the bare kernel
launch; then a cProfile of the Triton public call (functions by own time), which names what the
Python path spends beyond the launch.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402
import eswn_ops.triton as T  # noqa: E402
from benchmarks._timing import cuda_time, host_us, kernel_times  # noqa: E402
from benchmarks.ops_gpu import graph  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--E", type=int, default=262144)
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--rows", type=int, default=22)
    p.add_argument("--ops", nargs="+", default=None)
    args = p.parse_args(argv)
    dev = torch.device("cuda")
    src, dst, row_ptr, col_perm, col_ptr, na = graph(args.E, 32, dev)
    C = 16
    x = torch.randn(args.E, C, device=dev)
    w = torch.randn(C, C, device=dev)
    b = torch.randn(C, device=dev)
    cases = {
        "segment_max": lambda: eswn_ops.segment_max(x, row_ptr),
        "segment_max_perm": lambda: eswn_ops.segment_max(x, col_ptr, col_perm),
        "linear_segment_max": lambda: eswn_ops.linear_segment_max(x, w, b, row_ptr),
        "mean_gather_perm": lambda: eswn_ops.segment_mean_gather(x, col_ptr, col_perm),
        "softmax": lambda: eswn_ops.segment_softmax(x, row_ptr),
        "softmax_perm": lambda: eswn_ops.segment_softmax(x, col_ptr, col_perm),
    }
    names = args.ops or list(cases)
    print("host: us per call in a loop of calls (one sync at the end); iso: one call timed by "
          "CUDA events from an idle GPU (as benchmarks/ops_gpu.py); gpu: its kernels' time "
          "(profiler)")
    print(f"host us per call, E = {args.E}, C = {C} ({torch.cuda.get_device_name()}, "
          f"torch {torch.__version__})")
    with eswn_ops.trusted_indices():
        for name in names:
            fn = cases[name]
            line = f"  {name:<20}"
            # the Triton op with its C++ host path (launch mode "native", the default) and
            # with the Python one ("fast"), in the same run
            for be, mode, label in (("compiled", None, "compiled"), ("triton", None, "triton"),
                                    ("triton", "fast", "triton-py")):
                old_mode = T.get_launch_mode()
                if mode is not None:
                    T.set_launch_mode(mode)
                try:
                    with eswn_ops.backend(be):
                        host = host_us(fn, args.calls)
                        iso = 1e3 * cuda_time(fn)  # one call, GPU idle before it (ops_gpu.py)
                        gpu = sum(kernel_times(fn, runs=20)[0].values())
                finally:
                    T.set_launch_mode(old_mode)
                line += f" {label} host {host:6.1f} iso {iso:6.1f} gpu {gpu:6.1f} |"
            print(line, flush=True)
        # the bare launch of the segment_max kernel, as the op body makes it
        U = sys.modules["eswn_ops.triton._utils"]
        smx = sys.modules["eswn_ops.triton.segment_max"]  # the package exports the function

        out = torch.empty(na, C, device=dev)
        arg = torch.empty(na, C, dtype=torch.int64, device=dev)
        SEGS, BR, BC, nw = U.seg_tile(smx.CONFIG["src"], C, args.E, na, False)
        grid = (U.cdiv(na, SEGS), 1)

        def raw():
            return smx._segment_max_fwd[grid](
                x, row_ptr, row_ptr, out, arg, na, args.E, C=C, HAS_PERM=False, IDX64=False,
                SEGS=SEGS, BLOCK_R=BR, BLOCK_C=BC, num_warps=nw)

        ck = raw()
        print(f"  bare JITFunction launch (segment_max): {host_us(raw, args.calls):.1f}")
        try:  # every bound argument, constexprs included, as JITFunction.run passes them
            run = ck[(grid[0], grid[1], 1)]
            full = (x, row_ptr, row_ptr, out, arg, na, args.E, C, False, False, SEGS, BR, BC)
            print(f"  CompiledKernel launch (segment_max): "
                  f"{host_us(lambda: run(*full), args.calls):.1f}")
        except Exception as exc:  # noqa: BLE001 - a Triton without this entry point
            print(f"  CompiledKernel launch: not measured ({type(exc).__name__}: {exc})")
        print(f"  torch.empty x2: {host_us(lambda: (torch.empty(na, C, device=dev), torch.empty(na, C, dtype=torch.int64, device=dev)), args.calls):.1f}")
        for name in names:
            with eswn_ops.backend("triton"):
                fn = cases[name]
                for _ in range(20):
                    fn()
                torch.cuda.synchronize()
                pr = cProfile.Profile()
                pr.enable()
                for _ in range(args.calls):
                    fn()
                pr.disable()
                torch.cuda.synchronize()
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(args.rows)
            print(f"\n--- cProfile, triton {name}, {args.calls} calls (tottime)")
            print("\n".join(s.getvalue().splitlines()[6:6 + args.rows + 2]))


if __name__ == "__main__":
    main()
