"""benchmarks/trace_gaps.py: GPU idle time attributed to host ops, on a synthetic timeline
whose answer is worked out by hand, and on a real (CPU-only) profiler trace."""
import gzip
import json
import os

import pytest
import torch

from benchmarks import trace_gaps as T


def _x(cat, name, ts, dur, tid=1):
    return {"ph": "X", "cat": cat, "name": name, "ts": ts, "dur": dur, "pid": 0, "tid": tid}


def _timeline():
    # kernels busy [0, 10) and [30, 40) (two overlap, on two streams); host ops to 50
    return [
        _x("kernel", "k1", 0, 10, tid=7), _x("kernel", "k2", 30, 10, tid=7),
        _x("kernel", "k3", 32, 4, tid=8),
        _x("cpu_op", "A", 0, 45), _x("cpu_op", "B", 12, 8), _x("cpu_op", "C", 20, 8),
        _x("cuda_runtime", "cudaLaunchKernel", 21, 2),
        _x("cpu_op", "D", 47, 3, tid=2),
    ]


def test_idle_attributed_to_innermost_and_outermost_ops():
    (lo, hi), idle, result, no_op = T.analyse(_timeline())
    assert (lo, hi) == (0.0, 50.0)
    assert idle == pytest.approx(30.0)  # [10, 30) and [40, 50)
    excl, top = result["0/1"]
    # A runs alone over [10, 12), [28, 30), [40, 45); B [12, 20); C [20, 21) and [23, 28)
    assert excl == pytest.approx({"A": 9.0, "B": 8.0, "C": 6.0, "cudaLaunchKernel": 2.0})
    assert top == pytest.approx({"A": 25.0})
    assert result["0/2"][0] == pytest.approx({"D": 3.0})
    assert no_op == pytest.approx(2.0)  # [45, 47)


def test_report_reads_gzipped_traces(tmp_path):
    path = os.path.join(tmp_path, "t.json.gz")
    with gzip.open(path, "wt") as fh:
        json.dump({"traceEvents": _timeline()}, fh)
    text = T.report(path)
    assert "0.030 ms of a 0.050 ms window (60 %)" in text
    assert "0.025 ms of GPU idle" in text


def test_real_trace_without_kernels_is_all_idle(tmp_path):
    from torch.profiler import ProfilerActivity, profile

    x = torch.randn(64, 64, requires_grad=True)
    with profile(activities=[ProfilerActivity.CPU]) as p:
        (x @ x).relu().sum().backward()
    path = os.path.join(tmp_path, "t.json")
    p.export_chrome_trace(path)
    (lo, hi), idle, result, no_op = T.analyse(T.load(path))
    assert idle == pytest.approx(hi - lo)
    assert any("aten::mm" in excl for excl, _ in result.values())
    # one thread's exclusive slices never exceed the window, and never overlap each other
    for excl, top in result.values():
        assert sum(excl.values()) == pytest.approx(sum(top.values()))
        assert sum(excl.values()) <= idle + 1e-6


def test_profiled_calls_record_the_calls_after_the_warm_up(tmp_path):
    """benchmarks/_timing.profiled_calls: the warm-up call stays out of the tables and the
    trace (where the profiler's start-up cost lands); the recorded calls are all in."""
    from torch.profiler import ProfilerActivity, record_function

    from benchmarks._timing import profiled_calls

    n = [0]

    def fn():
        n[0] += 1
        with record_function(f"call {n[0]}"):
            torch.randn(32, 32) @ torch.randn(32, 32)

    path = os.path.join(tmp_path, "t.json")
    averages, wall = profiled_calls(fn, 3, [ProfilerActivity.CPU], lambda: None, path)
    names = {e.key for e in averages}
    assert {"call 2", "call 3", "call 4"} <= names and "call 1" not in names
    traced = {e["name"] for e in T.load(path) if e.get("cat") == "user_annotation"}
    assert traced - {"ProfilerStep#1", "ProfilerStep#2", "ProfilerStep#3"} == {
        "call 2", "call 3", "call 4"}
    # trace_gaps leaves the step markers out: the calls are the outermost ops
    (_, _, result, _) = T.analyse(T.load(path))
    tops = set().union(*(top for _, top in result.values()))
    assert {"call 2", "call 3", "call 4"} <= tops
    assert not any(n.startswith("ProfilerStep#") for n in tops)
    assert wall > 0
