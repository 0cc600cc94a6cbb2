"""Every backend against the reference, gradients, gradcheck, opcheck, determinism, and that no
op modifies its inputs. Fed by tests/samples.py."""
import math
import os

import pytest
import torch

import eswn_ops
from eswn_ops import reference as R
from conftest import DEVICE_BACKEND_IDS, DEVICE_BACKENDS
from samples import radius_samples, segment_samples

needs_compiled = pytest.mark.skipif(not eswn_ops.compiled_has_cpu(),
                                    reason="compiled CPU library not built")


def test_compiled_library_loaded():
    """CI builds the extension: a silent fallback to the reference must not pass as green."""
    if os.environ.get("ESWN_ALLOW_REFERENCE") == "1":
        pytest.skip("ESWN_ALLOW_REFERENCE=1")
    assert eswn_ops.LIB_LOADED, eswn_ops._lib.LIB_ERROR
    assert eswn_ops.compiled_has_cpu()


def _to(args, device):
    return [a.to(device) if isinstance(a, torch.Tensor) else a for a in args]


def _tol(dtype):
    return dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)


def _clone_inputs(args):
    return [a.clone() if isinstance(a, torch.Tensor) else a for a in args]


def _assert_unmodified(before, after):
    for b, a in zip(before, after):
        if isinstance(b, torch.Tensor):
            assert torch.equal(b, a.cpu()) or (b.is_floating_point() and
                                                torch.equal(b.isnan(), a.cpu().isnan()) and
                                                torch.equal(b.nan_to_num(), a.cpu().nan_to_num()))


SEG = {
    "segment_max": (eswn_ops.segment_max, R.segment_max),
    "segment_mean_gather": (eswn_ops.segment_mean_gather, R.segment_mean_gather),
    "segment_softmax": (eswn_ops.segment_softmax, R.segment_softmax),
    "segment_log_softmax": (eswn_ops.segment_log_softmax, R.segment_log_softmax),
}


def _seg_cases(dtype, ties=False, channels=(1, 5)):
    return [pytest.param(s, id=s[0]) for s in segment_samples(dtype=dtype, ties=ties,
                                                              channels=channels)]


# ------------------------------------------------------------------ forward vs reference
@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
@pytest.mark.parametrize("name", list(SEG))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_segment_ops_match_reference(device, backend, name, dtype):
    ours, ref = SEG[name]
    for sid, x, ptr, perm in segment_samples(dtype=dtype, channels=(1, 5, 16)):
        args = _to([x, ptr, perm], device)
        before = _clone_inputs([x, ptr, perm])
        with eswn_ops.backend(backend):
            got = ours(*args)
        want = ref(x, ptr, perm)
        _assert_unmodified(before, args)
        if name == "segment_max":
            torch.testing.assert_close(got[0].cpu(), want[0], rtol=0, atol=0, msg=sid)
            assert torch.equal(got[1].cpu(), want[1]), sid
        else:
            torch.testing.assert_close(got.cpu(), want, **_tol(dtype), msg=sid)


@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
def test_segment_max_ties_and_nan(device, backend):
    for sid, x, ptr, perm in segment_samples(dtype=torch.float32, ties=True, channels=(4,)):
        with eswn_ops.backend(backend):
            out, arg = eswn_ops.segment_max(*_to([x, ptr, perm], device))
        want, warg = R.segment_max(x, ptr, perm)
        assert torch.equal(arg.cpu(), warg), sid
        assert torch.equal(out.cpu(), want), sid
    x = torch.tensor([[1.0, float("nan")], [float("nan"), 2.0], [3.0, float("nan")]])
    ptr = torch.tensor([0, 3])
    with eswn_ops.backend(backend):
        out, arg = eswn_ops.segment_max(x.to(device), ptr.to(device))
    assert torch.isnan(out.cpu()).all()
    assert arg.cpu().tolist() == [[1, 0]]


@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_linear_segment_max_matches_reference(device, backend, dtype):
    gen = torch.Generator().manual_seed(1)
    for sid, x, ptr, perm in segment_samples(dtype=dtype, channels=(3, 16)):
        w = torch.randn(7, x.shape[1], generator=gen, dtype=torch.float64).to(dtype)
        b = torch.randn(7, generator=gen, dtype=torch.float64).to(dtype)
        with eswn_ops.backend(backend):
            out, arg = eswn_ops.linear_segment_max(*_to([x, w, b, ptr, perm], device))
        want, warg = R.linear_segment_max(x, w, b, ptr, perm)
        torch.testing.assert_close(out.cpu(), want, **_tol(dtype), msg=sid)
        assert torch.equal(arg.cpu(), warg), sid
    # exact ties: integer data and weights make every product exact
    for sid, x, ptr, perm in segment_samples(dtype=dtype, ties=True, channels=(3,)):
        w = torch.randint(-1, 2, (4, 3), generator=gen).to(dtype)
        b = torch.zeros(4, dtype=dtype)
        with eswn_ops.backend(backend):
            out, arg = eswn_ops.linear_segment_max(*_to([x, w, b, ptr, perm], device))
        want, warg = R.linear_segment_max(x, w, b, ptr, perm)
        assert torch.equal(arg.cpu(), warg), sid
        assert torch.equal(out.cpu(), want), sid


def _edge_sets_agree(got, want, xa, xb, r):
    """Same edges, except those whose distance is within 1e-5 * max(1, r) of r."""
    # compared on the CPU: callers pass a result of any backend and a reference computed
    # on the same (possibly CUDA) inputs
    gs, gd, gdist = (t.cpu() for t in got)
    ws, wd, wdist = (t.cpu() for t in want)
    xa, xb = xa.cpu(), xb.cpu()
    nb = max(xb.shape[0], 1)
    gk, wk = set((gs * nb + gd).tolist()), set((ws * nb + wd).tolist())
    for k in gk ^ wk:
        n, m = divmod(k, nb)
        d = float((xa[n].double() - xb[m].double()).norm())
        assert abs(d - r) <= 1e-5 * max(1.0, r), f"edge ({n},{m}) at distance {d} vs r={r}"
    if gk == wk:
        assert torch.equal(gs, ws) and torch.equal(gd, wd)  # canonical order
        torch.testing.assert_close(gdist, wdist, **_tol(xa.dtype))
    else:  # pragma: no cover - only with near-threshold edges
        order = torch.argsort(gs * nb + gd)
        assert torch.all(order == torch.arange(order.numel()))


@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_radius_edges_matches_reference(device, backend, dtype):
    for sid, xa, xb, pa, pb, r, k, cap in radius_samples(dtype=dtype):
        before = _clone_inputs([xa, xb, pa, pb])
        args = _to([xa, xb, pa, pb], device)
        with eswn_ops.backend(backend):
            got = eswn_ops.radius_edges(*args, r, max_neighbors=k, max_edges=cap)
        _assert_unmodified(before, args)
        want = R.radius_edges(xa, xb, pa, pb, r, k, cap)
        assert got[0].dtype == torch.long and got[1].dtype == torch.long, sid
        assert got[2].dtype == dtype, sid
        _edge_sets_agree(got, want, xa, xb, r if math.isfinite(r) else 1e300)


@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
def test_radius_edges_larger_random(device, backend):
    gen = torch.Generator().manual_seed(3)
    na, nb = [40, 0, 33, 17], [25, 12, 0, 41]
    xa = torch.nn.functional.normalize(torch.randn(sum(na), 8, generator=gen), dim=1)
    xb = torch.nn.functional.normalize(torch.randn(sum(nb), 8, generator=gen), dim=1)
    pa = torch.tensor([0] + na).cumsum(0)
    pb = torch.tensor([0] + nb).cumsum(0)
    for k in (None, 1, 5):
        with eswn_ops.backend(backend):
            got = eswn_ops.radius_edges(xa.to(device), xb.to(device), pa.to(device),
                                        pb.to(device), 1.1, max_neighbors=k)
        _edge_sets_agree(got, R.radius_edges(xa, xb, pa, pb, 1.1, k), xa, xb, 1.1)


@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
def test_radius_edges_max_edges_raises_with_count(device, backend):
    xa = torch.zeros(3, 2, device=device)
    xb = torch.zeros(4, 2, device=device)
    p = lambda n: torch.tensor([0, n], device=device)  # noqa: E731
    with eswn_ops.backend(backend):
        with pytest.raises(ValueError, match=r"12.*max_edges|max_edges.*12"):
            eswn_ops.radius_edges(xa, xb, p(3), p(4), 1.0, max_edges=11)
        src, _, _ = eswn_ops.radius_edges(xa, xb, p(3), p(4), 1.0, max_edges=12)
    assert src.numel() == 12


# ------------------------------------------------------------------ gradients
def _grads(fn, inputs, seed_out):
    outs = fn(*inputs)
    if isinstance(outs, tuple):
        outs = outs[0] if outs[0].is_floating_point() else outs[2]
    diff = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
    return torch.autograd.grad((outs * seed_out(outs)).sum(), diff, allow_unused=True)


def _leaf(t, device):
    return t.detach().clone().to(device).requires_grad_(True)


@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
def test_gradients_match_reference(device, backend):
    gen = torch.Generator().manual_seed(5)

    def weights(o):
        return torch.randn(o.shape, generator=gen, dtype=torch.float64).to(o.device)

    for sid, x, ptr, perm in segment_samples(dtype=torch.float64, channels=(4,)):
        if x.shape[0] == 0:
            continue  # nothing to differentiate
        w = torch.randn(6, 4, generator=gen, dtype=torch.float64)
        b = torch.randn(6, generator=gen, dtype=torch.float64)
        cases = [
            ("segment_max", eswn_ops.segment_max, R.segment_max, [x, ptr, perm]),
            ("mean", eswn_ops.segment_mean_gather, R.segment_mean_gather, [x, ptr, perm]),
            ("softmax", eswn_ops.segment_softmax, R.segment_softmax, [x, ptr, perm]),
            ("log_softmax", eswn_ops.segment_log_softmax, R.segment_log_softmax, [x, ptr, perm]),
            ("linear", eswn_ops.linear_segment_max, R.linear_segment_max, [x, w, b, ptr, perm]),
        ]
        for name, ours, ref, args in cases:
            a_ours = [(_leaf(t, device) if t is not None and t.is_floating_point() else
                       (None if t is None else t.to(device))) for t in args]
            a_ref = [(_leaf(t, "cpu") if t is not None and t.is_floating_point() else t)
                     for t in args]
            gen.manual_seed(11)
            with eswn_ops.backend(backend):
                g1 = _grads(ours, a_ours, weights)
            gen.manual_seed(11)
            g2 = _grads(ref, a_ref, weights)
            for u, v in zip(g1, g2):
                torch.testing.assert_close(u.cpu(), v, rtol=1e-9, atol=1e-9,
                                           msg=f"{name} {sid}")
    for sid, xa, xb, pa, pb, r, k, cap in radius_samples(dtype=torch.float64):
        a1 = [_leaf(xa, device), _leaf(xb, device), pa.to(device), pb.to(device)]
        a2 = [_leaf(xa, "cpu"), _leaf(xb, "cpu"), pa, pb]
        with eswn_ops.backend(backend):
            s1, d1, dist1 = eswn_ops.radius_edges(*a1, r, k, cap)
        s2, d2, dist2 = R.radius_edges(*a2, r, k, cap)
        if not (torch.equal(s1.cpu(), s2) and torch.equal(d1.cpu(), d2)):
            continue  # near-threshold disagreement, allowed by the contract
        wts = torch.randn(dist2.shape, generator=gen, dtype=torch.float64)
        g1 = torch.autograd.grad((dist1 * wts.to(device)).sum(), a1[:2], allow_unused=True)
        g2 = torch.autograd.grad((dist2 * wts).sum(), a2[:2], allow_unused=True)
        for u, v in zip(g1, g2):
            if v is None:
                assert u is None or float(u.abs().sum()) == 0.0
                continue
            torch.testing.assert_close(u.cpu(), v, rtol=1e-9, atol=1e-9, msg=sid)
            assert torch.isfinite(u).all(), sid  # zero-distance edges give 0, not NaN


@needs_compiled
def test_gradcheck_float64():
    """torch.autograd.gradcheck of every differentiable input of every op (compiled CPU)."""
    from torch.autograd import gradcheck

    gen = torch.Generator().manual_seed(7)
    with eswn_ops.backend("compiled"):
        for sid, x, ptr, perm in segment_samples(dtype=torch.float64, channels=(3,))[:12]:
            if x.shape[0] == 0:
                continue
            xr = x.clone().requires_grad_(True)
            w = torch.randn(5, 3, generator=gen, dtype=torch.float64, requires_grad=True)
            b = torch.randn(5, generator=gen, dtype=torch.float64, requires_grad=True)
            assert gradcheck(lambda t: eswn_ops.segment_max(t, ptr, perm)[0], (xr,)), sid
            assert gradcheck(lambda t: eswn_ops.segment_mean_gather(t, ptr, perm), (xr,)), sid
            assert gradcheck(lambda t: eswn_ops.segment_softmax(t, ptr, perm), (xr,)), sid
            assert gradcheck(lambda t: eswn_ops.segment_log_softmax(t, ptr, perm), (xr,)), sid
            assert gradcheck(lambda t, ww, bb: eswn_ops.linear_segment_max(t, ww, bb, ptr,
                                                                           perm)[0],
                             (xr, w, b)), sid
        for sid, xa, xb, pa, pb, r, k, cap in radius_samples(dtype=torch.float64):
            if "r0-" in sid or "ties" in sid or "dup" in sid:
                continue  # a perturbation would move edges across r: not differentiable there
            xa_ = xa.clone().requires_grad_(True)
            xb_ = xb.clone().requires_grad_(True)
            assert gradcheck(lambda u, v: eswn_ops.radius_edges(u, v, pa, pb, r, k, cap)[2],
                             (xa_, xb_)), sid


# ------------------------------------------------------------------ opcheck
def _opcheck_samples():
    gen = torch.Generator().manual_seed(9)
    out = []
    for sid, x, ptr, perm in segment_samples(dtype=torch.float64, channels=(3,)):
        if sid.startswith("no_segments"):
            continue
        xr = x.clone().requires_grad_(True)
        w = torch.randn(4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        b = torch.randn(4, generator=gen, dtype=torch.float64, requires_grad=True)
        out.append(("segment_max", sid, (xr, ptr, perm)))
        out.append(("segment_mean_gather", sid, (xr, ptr, perm)))
        out.append(("segment_softmax", sid, (xr, ptr, perm, False)))
        out.append(("segment_softmax", sid + "-log", (xr, ptr, perm, True)))
        out.append(("linear_segment_max", sid, (xr, w, b, ptr, perm)))
    for sid, xa, xb, pa, pb, r, k, cap in radius_samples(dtype=torch.float64):
        out.append(("radius_edges", sid, (xa.clone().requires_grad_(True),
                                          xb.clone().requires_grad_(True), pa, pb, r,
                                          -1 if k is None else k, -1)))
    return out


@needs_compiled
@pytest.mark.parametrize("name,sid,args", [pytest.param(*s, id=f"{s[0]}-{s[1]}")
                                           for s in _opcheck_samples()])
def test_opcheck(name, sid, args):
    op = getattr(torch.ops.eswn_ops, name).default
    tests = ("test_schema", "test_autograd_registration", "test_faketensor")
    if name != "radius_edges":  # its output size is data-dependent
        tests = tests + ("test_aot_dispatch_dynamic",)
    torch.library.opcheck(op, args, test_utils=tests)


# ------------------------------------------------------------------ determinism
@pytest.mark.parametrize("device,backend", DEVICE_BACKENDS, ids=DEVICE_BACKEND_IDS)
def test_bit_identical_runs(device, backend):
    gen = torch.Generator().manual_seed(13)
    E, S = 5000, 300
    cuts = torch.sort(torch.randint(0, E + 1, (S - 1,), generator=gen)).values
    ptr = torch.cat([torch.tensor([0]), cuts, torch.tensor([E])]).to(device)
    perm = torch.randperm(E, generator=gen).to(device)
    x = torch.randn(E, 16, generator=gen).to(device).requires_grad_(True)
    w = torch.randn(16, 16, generator=gen).to(device).requires_grad_(True)
    b = torch.randn(16, generator=gen).to(device).requires_grad_(True)

    def run():
        with eswn_ops.backend(backend):
            o1, _ = eswn_ops.linear_segment_max(x, w, b, ptr, perm)
            o2 = eswn_ops.segment_mean_gather(x, ptr, perm)
            o3 = eswn_ops.segment_softmax(x, ptr, perm)
            o4, _ = eswn_ops.segment_max(x, ptr)
        loss = (o1.sin().sum() + (o2 * o3).sum() + o4.cos().sum())
        g = torch.autograd.grad(loss, [x, w, b])
        return [o1, o2, o3, o4, *g]

    first, second = run(), run()
    for a, b_ in zip(first, second):
        assert torch.equal(a, b_)
