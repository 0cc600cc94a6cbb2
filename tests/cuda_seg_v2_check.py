#!/usr/bin/env python
"""GPU check of the v2 segment kernels against v1 (run by scripts/gpu_suite.sh, step large).

    python tests/cuda_seg_v2_check.py      # from the repo root, extension built
Runs each case in a child process per variant (ESWN_SEG_VARIANT is read once per process),
saves the outputs, and compares v2 against v1: segment_max / linear_segment_max bit for bit
(values and arg), segment_softmax within 1e-5 relative (different summation order), plus v2
with two ESWN_SEG_V2_ROWS_PER_WARP values bit for bit (results must not depend on T). Then
times v1 and v2 at the benchmark shape (E = 4,194,304, C = 16, 32 rows per segment).
"""
import json
import os
import subprocess
import sys
import tempfile

CHILD = r'''
import os, sys, json, torch
sys.path.insert(0, os.getcwd())
import eswn_ops  # noqa
OPS = torch.ops.eswn_ops
out_path, mode = sys.argv[1], sys.argv[2]
# ESWN_SEG_V2_CHECK_SMALL=1: CPU tensors at small sizes, a test of this script itself (CI)
small = os.environ.get("ESWN_SEG_V2_CHECK_SMALL") == "1"
dev = torch.device("cpu" if small else "cuda")

from benchmarks.ops_gpu import graph as _bench_graph

def graph(E, deg):
    """The benchmark's graph: row_ptr (grouped by A-node), col_perm and col_ptr (by B-node)."""
    _, _, row_ptr, col_perm, col_ptr, _ = _bench_graph(E, deg, dev)
    return row_ptr, col_perm, col_ptr

def layouts():
    g = torch.Generator().manual_seed(1)
    sizes = ((4096, 32), (1001, 7)) if small else ((262144, 32), (1 << 20, 32), (100002, 7))
    for E, deg in sizes:  # E a multiple of deg
        rp, cp, cptr = graph(E, deg)
        yield f"E{E}_src", E, rp, None
        yield f"E{E}_perm", E, cptr, cp
        yield f"E{E}_perm32", E, cptr.int(), cp.int()
    counts = torch.poisson(torch.full((5000,), 20.0), generator=g).long()
    counts[torch.rand(5000, generator=g) < 0.3] = 0
    counts[17] = 5000; counts[2000] = 65; counts[2001] = 64; counts[2002] = 63
    ptr = torch.zeros(5001, dtype=torch.long); ptr[1:] = counts.cumsum(0)
    E = int(ptr[-1]); perm = torch.randperm(E, generator=g)
    yield "skewed_src", E, ptr.to(dev), None
    yield "skewed_perm", E, ptr.to(dev), perm.to(dev)
    n1 = 30001 if small else 300001
    yield "one_segment", n1, torch.tensor([0, n1], device=dev), None

res = {}
if mode == "check":
    for name, E, ptr, perm in layouts():
        g = torch.Generator().manual_seed(E)
        for C in (16, 3, 32):
            x = torch.randint(-4, 5, (E, C), generator=g).float().to(dev)  # many ties
            o, a = OPS.segment_max(x, ptr, perm)
            res[f"max/{name}/C{C}"] = (o.cpu(), a.cpu())
            s = OPS.segment_softmax(x * 0.37, ptr, perm, False)
            res[f"softmax/{name}/C{C}"] = (s.cpu(),)
            l = OPS.segment_softmax(x * 0.37, ptr, perm, True)
            res[f"logsoftmax/{name}/C{C}"] = (l.cpu(),)
        for Cin, Cmid in ((16, 16), (32, 32), (5, 3), (16, 24)):
            x = torch.randn(E, Cin, generator=g).to(dev)
            w = torch.randn(Cmid, Cin, generator=g).to(dev)
            b = torch.randn(Cmid, generator=g).to(dev)
            o, a = OPS.linear_segment_max(x, w, b, ptr, perm)
            res[f"linear/{name}/{Cin}x{Cmid}"] = (o.cpu(), a.cpu())
    torch.save(res, out_path)
else:
    E, deg, C = (4096 if small else 4194304), 32, 16
    rp, cp, cptr = graph(E, deg)
    x = torch.randn(E, C, device=dev)
    w = torch.randn(C, C, device=dev); b = torch.randn(C, device=dev)
    cases = {"segment_max src": lambda: OPS.segment_max(x, rp, None),
             "segment_max perm": lambda: OPS.segment_max(x, cptr, cp),
             "linear_segment_max src": lambda: OPS.linear_segment_max(x, w, b, rp, None),
             "linear_segment_max perm": lambda: OPS.linear_segment_max(x, w, b, cptr, cp),
             "segment_softmax src": lambda: OPS.segment_softmax(x, rp, None, False),
             "segment_softmax perm": lambda: OPS.segment_softmax(x, cptr, cp, False)}
    for k, f in cases.items():
        for _ in range(3): f()
        ts = []
        for _ in range(20):
            s, e = torch.cuda.Event(True), torch.cuda.Event(True)
            s.record(); f(); e.record(); torch.cuda.synchronize(); ts.append(s.elapsed_time(e))
        res[k] = sorted(ts)[len(ts) // 2]
    json.dump(res, open(out_path, "w"))
'''


def child(env_extra, mode, path):
    env = dict(os.environ, **env_extra)
    subprocess.run([sys.executable, "-c", CHILD, path, mode], env=env, check=True)


def run_all(d):
    """Compare (on a GPU also time) the variants, the children writing into folder d.
    Returns the number of failures."""
    import torch
    runs = {"v1": {"ESWN_SEG_VARIANT": "v1"}, "v2": {"ESWN_SEG_VARIANT": "v2"},
            "v2_T64": {"ESWN_SEG_VARIANT": "v2", "ESWN_SEG_V2_ROWS_PER_WARP": "64"},
            "v2_T8192": {"ESWN_SEG_VARIANT": "v2", "ESWN_SEG_V2_ROWS_PER_WARP": "8192"}}
    out = {}
    for k, env in runs.items():
        p = os.path.join(d, k + ".pt")
        child(env, "check", p)
        out[k] = torch.load(p)
    bad = 0
    for key in out["v1"]:
        a, b = out["v1"][key], out["v2"][key]
        for name in ("v2_T64", "v2_T8192"):
            for t0, t1 in zip(b, out[name][key]):
                if not torch.equal(t0.view(torch.int32) if t0.dtype == torch.float32 else t0,
                                   t1.view(torch.int32) if t1.dtype == torch.float32 else t1):
                    print(f"FAIL {key}: v2 depends on T ({name})"); bad += 1
        if key.startswith(("max/", "linear/")):
            ok = (torch.equal(a[1], b[1])
                  and torch.equal(a[0].view(torch.int32), b[0].view(torch.int32)))
        else:
            ok = torch.allclose(a[0], b[0], rtol=1e-5, atol=1e-6, equal_nan=True)
        if not ok:
            print(f"FAIL {key}: v2 != v1"); bad += 1
    print(f"{len(out['v1'])} cases compared, {bad} failures")
    if os.environ.get("ESWN_SEG_V2_CHECK_SMALL") == "1":  # CPU: nothing to time
        return bad
    for k in ("v1", "v2"):
        p = os.path.join(d, k + ".json")
        child(runs[k], "time", p)
        out[k + "_t"] = json.load(open(p))
    for op in out["v1_t"]:
        print(f"{op:26s} v1 {out['v1_t'][op]:.4f} ms   v2 {out['v2_t'][op]:.4f} ms")
    return bad


def main():
    # the children's outputs are ~100 MB each: a folder that outlives the run fills the disk
    with tempfile.TemporaryDirectory() as d:
        bad = run_all(d)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
