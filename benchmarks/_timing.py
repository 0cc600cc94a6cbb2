"""Timing helpers shared by the GPU benchmarks: CUDA-event medians, the copy ceiling, peak
memory, per-kernel GPU time, and the run's metadata."""
from __future__ import annotations

import os
import statistics
import subprocess
import time

import torch


def require_backends(backends, allow_missing: bool = False) -> list:
    """The GPU backends of ``backends`` ("compiled", "triton") that this install has. A missing
    one stops the benchmark (SystemExit naming it) unless ``allow_missing``: a comparison that
    silently drops a column is what a run on a machine without the build gave on 2026-12-24
    (the Triton ops against the torch composition only)."""
    import eswn_ops

    have = {"compiled": eswn_ops.compiled_has_cuda(), "triton": eswn_ops.triton_available()}
    unknown = [b for b in backends if b not in have]
    if unknown:
        raise SystemExit(f"--backends: unknown backend(s) {unknown}; known: {sorted(have)}")
    missing = [b for b in backends if not have[b]]
    if missing and not allow_missing:
        why = {"compiled": "eswn_ops._C without CUDA kernels (build with FORCE_CUDA=1 "
                           "python setup.py build_ext --inplace)",
               "triton": "Triton not importable"}
        raise SystemExit("--backends: not available here: " +
                         "; ".join(f"{b} ({why[b]})" for b in missing) +
                         " (pass --allow-missing to run the others)")
    return [b for b in backends if have[b]]


def cuda_time(fn, warmup=3, repeats=20, lead_cycles=0):
    """Median milliseconds of fn() measured with CUDA events (after warm-up). With
    ``lead_cycles`` > 0, a GPU sleep of that many cycles is queued before each start event
    (``gpu_busy_time``)."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(repeats):
        a = torch.cuda.Event(enable_timing=True)
        b = torch.cuda.Event(enable_timing=True)
        if lead_cycles:
            torch.cuda._sleep(lead_cycles)
        a.record()
        fn()
        b.record()
        b.synchronize()
        ts.append(a.elapsed_time(b))
    return statistics.median(ts)


def gpu_busy_time(fn, warmup=3, repeats=20, lead_cycles=2_000_000):
    """Median milliseconds of fn()'s GPU work with its host time hidden. ``cuda_time`` times
    one call from an idle GPU, so the host's work before the first kernel starts (20-40 us for
    these ops, benchmarks/RESULTS.md "Ninth series") is in it even where the kernel takes
    0.2 ms. Here a GPU sleep of ``lead_cycles`` (~1 ms) is queued before the start event. The
    host enqueues fn's kernels while the GPU sleeps, and the events bracket the kernels and
    any gaps between them. This is the time that an achieved bandwidth divides by."""
    return cuda_time(fn, warmup, repeats, lead_cycles)


def host_us(fn, n=300, warmup=20, sync=None):
    """Host microseconds per call of fn over n calls in a loop (after warm-up calls), with one
    synchronisation before the loop and one after it: where the GPU keeps up, the host time of
    a call."""
    sync = torch.cuda.synchronize if sync is None else sync
    for _ in range(warmup):
        fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    t1 = time.perf_counter()
    sync()
    return (t1 - t0) / n * 1e6


def copy_bandwidth(nbytes=2 << 30):
    """Measured device-to-device copy rate in GB/s, counting bytes read plus bytes written."""
    x = torch.empty(nbytes // 4, dtype=torch.float32, device="cuda").uniform_()
    y = torch.empty_like(x)
    ms = cuda_time(lambda: y.copy_(x), warmup=3, repeats=20)
    del x, y
    return 2 * nbytes / (ms * 1e-3) / 1e9


def peak_extra(fn):
    """(result, peak allocated bytes above what was allocated before fn)."""
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    out = fn()
    torch.cuda.synchronize()
    return out, torch.cuda.max_memory_allocated() - base


def profiled_calls(fn, runs, activities, sync, trace=None):
    """(key averages, wall ms per call): ``runs`` calls of fn recorded by torch.profiler, after one
    warm-up call made under the profiler but not recorded (a schedule's warm-up step), so that
    the profiler's start-up cost (CUPTI's first activity buffers: ~0.5-0.7 ms on the H100
    host of 2026-12-24, charged to whichever op ran first) stays out of the figures and the
    timeline. ``trace``: the chrome trace of the recorded calls is written there."""
    from torch.profiler import profile, schedule

    got = []

    def ready(p):  # the results live until the next cycle: take them here
        got.append(p.key_averages())
        if trace:
            p.export_chrome_trace(trace)

    with profile(activities=activities, schedule=schedule(wait=0, warmup=1, active=runs),
                 on_trace_ready=ready) as prof:
        fn()
        sync()
        prof.step()
        t0 = time.perf_counter()
        for i in range(runs):
            fn()
            if i < runs - 1:
                prof.step()
        sync()
        wall_ms = (time.perf_counter() - t0) / runs * 1e3
        prof.step()  # ends the active steps: ready() takes their results
    return got[0], wall_ms


def kernel_times(fn, runs=3, trace=None):
    """{kernel name: GPU microseconds per call of fn} from torch.profiler over ``runs`` calls
    (after a warm-up call, one more under the profiler: profiled_calls), and the wall
    milliseconds per call measured around them. A kernel-sum well below the wall time means
    host work or a host sync between kernels. ``trace``: also record the host ops and write
    the chrome trace there (for benchmarks/trace_gaps.py)."""
    from torch.profiler import ProfilerActivity

    fn()
    torch.cuda.synchronize()
    acts = [ProfilerActivity.CUDA] + ([ProfilerActivity.CPU] if trace else [])
    averages, wall_ms = profiled_calls(fn, runs, acts, torch.cuda.synchronize, trace)
    out = {}
    for ev in averages:  # kernels (and memcpy / memset) carry the device time
        t = getattr(ev, "self_device_time_total", None)
        if t is None:
            t = getattr(ev, "self_cuda_time_total", 0.0)
        if t > 0:
            out[ev.key] = float(t) / runs
    return out, wall_ms


def meta():
    commit = os.environ.get("ESWN_COMMIT")
    try:
        commit = commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip() or "unknown"
    except Exception:
        commit = "unknown"
    return dict(card=torch.cuda.get_device_name(), torch=torch.__version__,
                date=time.strftime("%Y-%m-%d"), commit=commit)
