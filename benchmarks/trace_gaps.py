"""Where the GPU waits for the host: GPU idle time in a torch.profiler chrome trace, attributed
to the host work running meanwhile.

    python benchmarks/trace_gaps.py TRACE.json[.gz] [--rows 20]

Why. A step whose wall time is well above its GPU time (the graphed ESWN training step: 13.9
ms of wall, 6.8 ms of kernels, benchmarks/RESULTS.md) is bound by host work somewhere, and the
profiler's tables (total time per op) do not say which host work leaves the GPU idle: an op
whose launches queue behind running kernels costs nothing, the same op after a host read costs
all of its time. This reads the timeline instead.

What it computes, inside the window from the first to the last event of the trace:
* GPU busy = the union of the device events (kernels, memcpy, memset) over all streams; GPU
  idle = the rest of the window.
* For each host thread that ran profiler ops, the idle time during which a given op was the
  innermost op running on that thread (its exclusive idle time), summed by op name; and the
  same by the outermost op (the op at the top of the thread's stack), which is where a
  training step's phases show (``autograd::engine::evaluate_function: ...`` on the autograd
  thread, ``aten::copy_`` of a replay's inputs, a custom op).
* ``(no op)``: idle time with no profiler op running on any thread (Python between ops).
Idle time is counted once per thread that was busy, so the columns of two threads that ran at
once both hold it; the header gives the plain idle total.
"""
from __future__ import annotations

import argparse
import gzip
import json
from collections import defaultdict
from typing import Dict, Iterable, List, Tuple

DEVICE_CATS = ("kernel", "gpu_memcpy", "gpu_memset")
HOST_CATS = ("cpu_op", "user_annotation", "cuda_runtime", "cuda_driver")

Interval = Tuple[float, float]


def load(path: str) -> List[dict]:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as fh:
        data = json.load(fh)
    return data["traceEvents"] if isinstance(data, dict) else data


def union(intervals: Iterable[Interval]) -> List[Interval]:
    """Sorted, merged intervals."""
    out: List[Interval] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1]:
            if b > out[-1][1]:
                out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


def complement(busy: List[Interval], lo: float, hi: float) -> List[Interval]:
    """[lo, hi) minus the merged intervals ``busy``."""
    out, t = [], lo
    for a, b in busy:
        if a > t:
            out.append((t, min(a, hi)))
        t = max(t, b)
        if t >= hi:
            break
    if t < hi:
        out.append((t, hi))
    return [(a, b) for a, b in out if b > a]


def overlap(idle: List[Interval], a: float, b: float) -> float:
    """Length of [a, b) inside the merged, sorted intervals ``idle`` (linear scan: the traces
    are small enough)."""
    s = 0.0
    for x, y in idle:
        if y <= a:
            continue
        if x >= b:
            break
        s += min(b, y) - max(a, x)
    return s


def _slices(events: List[dict]):
    """One thread's ops: (name, top-level name, start, end) of each exclusive time slice,
    i.e. the stretches in which an op is the innermost running one. ``cursor`` is the end of
    the slices emitted so far; it never lies before the start of the op on top of the stack."""
    evs = sorted(events, key=lambda e: (e["ts"], -e["dur"]))
    stack: List[Tuple[str, float]] = []  # (name, end)
    out = []

    def pop_until(t):
        # close every op that ends before t; each one's last slice runs from the latest of
        # its children's ends to its own end
        nonlocal cursor
        while stack and stack[-1][1] <= t:
            name, end = stack.pop()
            if end > cursor:
                out.append((name, stack[0][0] if stack else name, cursor, end))
            cursor = max(cursor, end)

    cursor = float("-inf")
    for e in evs:
        a, b = float(e["ts"]), float(e["ts"]) + float(e["dur"])
        pop_until(a)
        if stack and a > cursor:  # the parent's stretch before this child
            out.append((stack[-1][0], stack[0][0], cursor, a))
        cursor = max(cursor, a)
        stack.append((e["name"], b))
    pop_until(float("inf"))
    return out


def analyse(events: List[dict]):
    """(window, idle total, {thread: (exclusive {name: us}, top-level {name: us})}, no-op us)."""
    dev = [e for e in events if e.get("ph") == "X" and e.get("cat") in DEVICE_CATS]
    # a profiler schedule's step markers (ProfilerStep#N) span whole steps: not host work
    host = [e for e in events if e.get("ph") == "X" and e.get("cat") in HOST_CATS
            and not str(e.get("name", "")).startswith("ProfilerStep#")]
    timed = [e for e in events if e.get("ph") == "X" and "dur" in e]
    if not timed:
        return (0.0, 0.0), 0.0, {}, 0.0
    lo = min(float(e["ts"]) for e in timed)
    hi = max(float(e["ts"]) + float(e["dur"]) for e in timed)
    busy = union((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in dev)
    idle = complement(busy, lo, hi)
    idle_total = sum(b - a for a, b in idle)
    by_thread: Dict[str, List[dict]] = defaultdict(list)
    for e in host:
        by_thread[f"{e.get('pid')}/{e.get('tid')}"].append(e)
    result = {}
    covered = []
    for tid, evs in by_thread.items():
        excl: Dict[str, float] = defaultdict(float)
        top: Dict[str, float] = defaultdict(float)
        for name, top_name, a, b in _slices(evs):
            w = overlap(idle, a, b)
            if w > 0:
                excl[name] += w
                top[top_name] += w
        result[tid] = (dict(excl), dict(top))
        covered.extend((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in evs)
    cov = union(covered)
    no_op = idle_total - sum(overlap(idle, a, b) for a, b in cov)
    return (lo, hi), idle_total, result, no_op


def report(path: str, rows: int = 20) -> str:
    (lo, hi), idle_total, result, no_op = analyse(load(path))
    window = hi - lo
    lines = [f"GPU idle in {path}: {idle_total / 1e3:.3f} ms of a {window / 1e3:.3f} ms window "
             f"({100 * idle_total / max(window, 1e-9):.0f} %); with no profiler op running on "
             f"any thread: {no_op / 1e3:.3f} ms"]
    order = sorted(result.items(), key=lambda kv: -sum(kv[1][0].values()))
    for tid, (excl, top) in order:
        tot = sum(excl.values())
        if tot <= 0:
            continue
        lines.append(f"thread {tid}: {tot / 1e3:.3f} ms of GPU idle while it ran ops")
        for title, table in (("innermost op", excl), ("outermost op", top)):
            lines.append(f"  by {title}:")
            for name, us in sorted(table.items(), key=lambda kv: -kv[1])[:rows]:
                lines.append(f"    {us / 1e3:8.3f} ms  {name[:90]}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("trace")
    p.add_argument("--rows", type=int, default=20)
    args = p.parse_args(argv)
    print(report(args.trace, args.rows))


if __name__ == "__main__":
    main()
