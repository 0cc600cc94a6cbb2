"""Fast tests of the learning-quality study (benchmarks/quality): data, metrics, matchers,
a 2-step training run per matcher and the CLI on the tiny config."""
import dataclasses
import os

import numpy as np
import pytest
import torch

os.environ.setdefault("ESWN_OPS_QUIET", "1")

from benchmarks.quality import metrics as M  # noqa: E402
from benchmarks.quality.data import (HIGH_OVERLAP, DataConfig, make_dataset, make_pair,  # noqa: E402
                                     make_split, same_cloud_pairs)
from benchmarks.quality.matchers import log_sinkhorn_dustbin  # noqa: E402
from benchmarks.quality.train import run_job, tiny_config  # noqa: E402

CFG = DataConfig(n_points=64, dense_points=256, n_train=4, n_test=3)


# --------------------------------------------------------------------------- data
def _check_pair(p, cfg):
    n = cfg.n_points
    assert p["xa"].shape == (n, 3) and p["xb"].shape == (n, 3) and p["flow_a"].shape == (n, 3)
    assert p["xa"].dtype == np.float32
    g = p["gt"]
    assert g.ndim == 2 and g.shape[1] == 2 and len(g) > 0
    assert g.min() >= 0 and g.max() < n
    assert len(np.unique(g[:, 0])) == len(g) and len(np.unique(g[:, 1])) == len(g)  # one-to-one
    # a gt partner is the same surface point: equal to W_gt(p) up to the sensor noise
    err = np.linalg.norm(p["flow_a"][g[:, 0]] - p["xb"][g[:, 1]], axis=1)
    assert err.max() < 6 * cfg.noise * np.sqrt(3)
    # the number of gt pairs follows the overlap ratio (A samples its crop uniformly)
    assert abs(len(g) / n - p["overlap"]) < 0.35
    # the deformation is non-rigid: a rigid fit of the gt pairs leaves residuals
    a, b = p["xa"][g[:, 0]], p["flow_a"][g[:, 0]]
    ac, bc = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(ac.T @ bc)
    d = np.sign(np.linalg.det(u @ vt))
    r = (u @ np.diag([1, 1, d]) @ vt).T
    assert np.linalg.norm(ac @ r.T - bc, axis=1).mean() > 0.01


def test_pairs_shapes_gt_and_splits():
    for name in ("train", "match", "lomatch"):
        for p in make_split(CFG, name, 3):
            _check_pair(p, CFG)
            if name == "match":
                assert p["overlap"] >= HIGH_OVERLAP and p["split"] == "match"
            elif name == "lomatch":
                assert CFG.min_overlap <= p["overlap"] < HIGH_OVERLAP and p["split"] == "lomatch"
            else:
                assert p["overlap"] >= CFG.min_overlap


def test_every_shape_kind_and_determinism():
    kinds = set()
    for i in range(12):
        p = make_pair(np.random.default_rng([5, i]), CFG)
        kinds.add(p["kind"])
    assert kinds == {"superquadric", "blob", "articulated"}
    d1, d2 = make_dataset(CFG), make_dataset(CFG)
    for s in d1:
        for a, b in zip(d1[s], d2[s]):
            assert np.array_equal(a["xa"], b["xa"]) and np.array_equal(a["gt"], b["gt"])
    # train and test come from different shapes
    assert not np.allclose(d1["train"][0]["xa"], d1["match"][0]["xa"])
    d3 = make_dataset(dataclasses.replace(CFG, seed=1))
    assert not np.allclose(d1["train"][0]["xa"], d3["train"][0]["xa"])


def test_same_cloud_pairs():
    p = make_split(CFG, "lomatch", 1)
    q = same_cloud_pairs(p)[0]
    g = q["gt"]
    assert len(g) == CFG.n_points
    assert np.array_equal(q["xa"][g[:, 0]], q["xb"][g[:, 1]])


# --------------------------------------------------------------------------- metrics
def test_inlier_ratio_hand_made():
    xb = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    flow = np.array([[0, 0, 0.05], [1, 0, 0], [5, 5, 5]], float)
    pred = np.array([[0, 0], [1, 2], [2, 1]])
    assert M.inlier_ratio(xb, flow, pred, 0.1) == pytest.approx(1 / 3)
    assert M.inlier_ratio(xb, flow, pred[:1], 0.1) == 1.0
    assert M.inlier_ratio(xb, flow, pred[:1], 0.01) == 0.0
    assert M.inlier_ratio(xb, flow, np.zeros((0, 2), int), 0.1) == 0.0


def test_nfmr_hand_made():
    rng = np.random.default_rng(0)
    xa = rng.normal(size=(20, 3))
    t = np.array([0.5, -0.2, 0.1])
    flow = xa + t                   # a translation: W(p) = p + t
    xb = flow.copy()
    gt = np.stack([np.arange(20), np.arange(20)], 1)
    assert M.nfmr(xa, xb, flow, gt, gt, 0.04) == 1.0
    # three correct predictions interpolate the (constant) flow everywhere
    assert M.nfmr(xa, xb, flow, gt[:3], gt, 0.04) == 1.0
    # all predictions wrong by a shift of 1: nothing recalled
    bad = np.stack([np.arange(20), np.arange(20)], 1)
    assert M.nfmr(xa, xb + 1.0, flow, bad, gt, 0.04) == 0.0
    assert M.nfmr(xa, xb, flow, np.zeros((0, 2), int), gt, 0.04) == 0.0
    # half of the gt points near a wrong prediction, half near a right one
    xa2 = np.array([[0, 0, 0], [0.01, 0, 0], [10, 0, 0], [10.01, 0, 0]], float)
    fl2 = xa2.copy()
    xb2 = np.array([[0, 0, 0], [0, 0, 0], [3, 3, 3], [3, 3, 3]], float)
    pred2 = np.array([[0, 0], [2, 2]])
    gt2 = np.stack([np.arange(4), np.arange(4)], 1)
    assert M.nfmr(xa2, xb2, fl2, pred2, gt2, 0.05, k=1) == 0.5


def test_corr_hand_made():
    xa = np.array([[0, 0, 0], [10, 0, 0]], float)   # diameter 10
    xb = np.array([[0, 0, 0], [0.5, 0, 0], [3, 0, 0]], float)
    gt = np.array([[0, 0], [1, 2]])
    match = np.array([1, 2])                         # first off by 0.5, second exact
    c = M.corr(xa, xb, match, gt, (0.0, 0.04, 0.05, 0.1))
    assert c[0.0] == 0.5 and c[0.04] == 0.5 and c[0.05] == 1.0 and c[0.1] == 1.0
    assert M.corr(xa, xb, np.array([-1, -1]), gt, (0.1,))[0.1] == 0.0


def test_pair_metrics_perfect_prediction():
    p = make_split(CFG, "match", 1)[0]
    g = p["gt"]
    match = np.full(CFG.n_points, -1)
    match[g[:, 0]] = g[:, 1]
    out = M.pair_metrics(p["xa"], p["xb"], p["flow_a"], g, match, match, 0.1, (0.0, 0.05))
    assert out["IR"] == 1.0 and out["NFMR"] > 0.9 and out["Corr@0"] == 1.0
    assert out["n_pred"] == len(g)


def test_log_sinkhorn_marginals():
    torch.manual_seed(0)
    s = torch.randn(2, 5, 7)
    z = log_sinkhorn_dustbin(s, torch.tensor(0.5), 200).exp()
    assert torch.allclose(z[:, :5].sum(2), torch.ones(2, 5), atol=1e-4)
    assert torch.allclose(z[:, :, :7].sum(1), torch.ones(2, 7), atol=1e-4)
    assert torch.allclose(z[:, 5].sum(1), torch.full((2,), 7.0), atol=1e-3)


# --------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_config()
    return cfg, make_dataset(cfg.data)


@pytest.mark.parametrize("method", ["dual_softmax", "sinkhorn", "eswn"])
def test_two_step_training(tiny, method):
    cfg, data = tiny
    torch.set_num_threads(1)
    out = run_job({"method": method, "seed": 0, "overrides": {}, "noise": True}, data, cfg)
    assert len(out["loss"]) == 2 and all(np.isfinite(out["loss"]))
    for s in ("match", "lomatch"):
        for k, v in out["test"][s].items():
            if k != "n_pred":
                assert 0.0 <= v <= 1.0, (k, v)
    assert set(out["noise"]) == {str(s) for s in cfg.noise_sigmas}


def test_cli_tiny(tmp_path):
    from benchmarks.quality.run import main
    payload = main(["--config", "tiny", "--seeds", "1", "--workers", "1", "--quiet",
                    "--out", str(tmp_path), "--methods", "dual_softmax,eswn"])
    for f in ("results.md", "results.json", "corr.png", "noise.png", "sweep.png", "loss.png"):
        assert (tmp_path / f).exists(), f
    assert "eswn" in payload["aggregate"]["main"]
    assert "radius" in payload["aggregate"]["sweep"]


def test_eswn_training_negatives_stay_inside_their_pair():
    from benchmarks.quality.matchers import ESWNMatcher
    m = ESWNMatcher(32, split=8, layers=1, channels=4, train_negatives=3)
    gs = torch.tensor([0, 5, 9])
    gd = torch.tensor([1, 4, 11])
    s, d = m._with_negatives(gs, gd, b=2, n=6, m=7, device="cpu")
    assert len(s) == 3 + 2 * 6 * 3
    assert torch.equal(s[:3], gs) and torch.equal(d[:3], gd)
    assert torch.equal(s[3:] // 6, d[3:] // 7)  # same pair


def test_cli_resume_and_report_only(tmp_path, monkeypatch):
    """Every finished job lands in jobs.jsonl: --resume reruns only the missing ones, and
    --report-only reports a cut run without training."""
    import json as _json
    from benchmarks.quality import run as qrun
    args = ["--config", "tiny", "--seeds", "1", "--workers", "1", "--quiet", "--no-sweeps",
            "--out", str(tmp_path), "--methods", "dual_softmax,eswn"]
    first = qrun.main(args)
    lines = (tmp_path / "jobs.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # cut the run: keep the first finished job, and a line broken off mid-write
    (tmp_path / "jobs.jsonl").write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    kept = _json.loads(lines[0])["result"]["job"]["method"]
    ran = []
    real = qrun.run_job

    def spy(job, *a, **k):
        ran.append(job["method"])
        return real(job, *a, **k)

    monkeypatch.setattr(qrun, "run_job", spy)
    part = qrun.main(args + ["--report-only"])
    assert ran == []
    assert part["jobs"] == {"planned": 2, "reported": 1, "reused": 1}
    assert list(part["aggregate"]["main"]) == [kept]
    assert (tmp_path / "results.md").read_text().startswith("**Partial report: 1 of 2")
    again = qrun.main(args + ["--resume"])
    assert ran == [m for m in ("dual_softmax", "eswn") if m != kept]
    assert again["jobs"] == {"planned": 2, "reported": 2, "reused": 1}
    # the reused job's figures are the stored ones, bit for bit
    assert (again["aggregate"]["main"][kept] == first["aggregate"]["main"][kept])
    # another configuration (here: other seeds) reuses nothing
    with pytest.raises(SystemExit):
        qrun.main(["--config", "tiny", "--seeds", "2", "--workers", "1", "--quiet",
                   "--no-sweeps", "--out", str(tmp_path), "--methods", "dual_softmax,eswn",
                   "--report-only"])
