"""The GPU suite's own check scripts, run here on CPU tensors at small sizes, so that a broken
script is found in CI rather than in a device call (see docs/gpu_suite.md)."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_seg_v2_check_script_runs_on_cpu():
    # On CPU ESWN_SEG_VARIANT selects nothing, so the script must find every case equal; what
    # this checks is its layouts (valid ptr / perm for every E and degree) and its comparison.
    env = dict(os.environ, ESWN_SEG_V2_CHECK_SMALL="1")
    r = subprocess.run([sys.executable, os.path.join("tests", "cuda_seg_v2_check.py")], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "cases compared, 0 failures" in r.stdout


def test_tune_fused_settings_are_valid_configs():
    # every point of the fused-layer sweep, and so the fused_best.json it writes, must be a
    # configuration that ESWN_FUSED_CONFIG accepts (a typo here would surface only on the card)
    import json

    sys.path.insert(0, ROOT)
    from benchmarks import tune_fused
    from eswn_ops.triton import weave

    for progs in (1024, 16384):
        for warps in (1, 2, 4):
            for br in (16, 32):
                for nodes in (1, 2, 4):
                    for stack in (0, 1):
                        cfg = tune_fused.setting(progs, warps, br, nodes, stack)
                        assert weave.config_from_json(json.dumps(cfg)) == cfg
                        assert set(cfg) == set(weave.CONFIG)
    for keys in tune_fused.KERNELS.values():
        assert all(k in weave.CONFIG for k in keys)


def test_tune_fused_fixed_edges_on_cpu():
    # the sweep times the layers on one edge set built from the benchmark's padded features
    # (a 3-D input passed straight to select_edges crashed the first run on the card)
    import torch

    sys.path.insert(0, ROOT)
    from benchmarks import tune_fused
    from benchmarks.train_step import clustered_features
    from eswn_ops.nn import ESWN

    fa, fb, r = clustered_features(2, 64, 32, 8, 4)
    model = ESWN(32, split=8, layers=2, channels=8, radius=r).train()
    es, dist, fa_pt, fb_pt = tune_fused.fixed_edges(model, fa, fb)
    want = model(fa, fb).edges
    assert es.num_edges == want.num_edges > 0
    assert torch.equal(es.src, want.src) and torch.equal(es.dst, want.dst)
    assert dist.shape == (es.num_edges,) and fa_pt.shape[0] == fa.shape[0] * fa.shape[1]
    s = model.score_edges(es, dist, fa_pt, fb_pt)
    assert s.shape == (es.num_edges,) and torch.isfinite(s).all()


def test_fused_kernels_compile_for_sm90():
    # The interpreter runs the kernels' Python, not the compiler: lower every fused-layer
    # launch as weave.py makes it (each mode, fp32 and fp64, training and inference, 1 and 2
    # nodes per step) to a cubin for sm_90 with Triton's CUDA backend, so that what only the
    # compiler rejects fails CI here and not on the card.
    pytest.importorskip("triton.backends.nvidia.compiler")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    r = subprocess.run([sys.executable, os.path.join("scripts", "triton_compile_check.py")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "kernels compiled for sm_90, 0 failures" in r.stdout


def test_host_path_cpu_runs_and_hits_the_launch_cache():
    # benchmarks/host_path_cpu.py runs in the GPU suite's bench step: it must work here, and each
    # case must compile (stand-in) once and then hit the cache, or its timings would include
    # the plain path
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    r = subprocess.run([sys.executable, os.path.join("benchmarks", "host_path_cpu.py"),
                        "--E", "4096", "--calls", "20", "--repeats", "1"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = [ln.split() for ln in r.stdout.splitlines()
            if ln.startswith("  ") and ln.split()[0] != "op"]
    ops = [row for row in rows if row[0] != "weave"]
    layers = [row for row in rows if row[0] == "weave"]
    assert len(ops) == 6 and len(layers) == 3, r.stdout
    assert all(float(us) > 0 and misses == "1" for _, us, misses in ops), r.stdout
    # a layer compiles each of its ~10 launches once, then hits (200 warm-up calls)
    assert all(float(row[-2]) > 0 and 1 <= int(row[-1]) <= 12 for row in layers), r.stdout


def test_benchmarks_refuse_a_missing_backend(monkeypatch):
    # a GPU benchmark asked for a backend this install lacks stops with a message naming it,
    # instead of dropping that column (a call on a machine without the build did, 2026-12-24)
    sys.path.insert(0, ROOT)
    import eswn_ops
    from benchmarks._timing import require_backends

    monkeypatch.setattr(eswn_ops, "compiled_has_cuda", lambda: False)
    monkeypatch.setattr(eswn_ops, "triton_available", lambda: True)
    with pytest.raises(SystemExit, match="not available here: compiled"):
        require_backends(["compiled", "triton"])
    assert require_backends(["compiled", "triton"], allow_missing=True) == ["triton"]
    with pytest.raises(SystemExit, match="unknown backend"):
        require_backends(["cuda"])
    monkeypatch.setattr(eswn_ops, "compiled_has_cuda", lambda: True)
    assert require_backends(["triton", "compiled"]) == ["triton", "compiled"]
