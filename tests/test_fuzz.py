"""Property-based fuzzing of the public ops (hypothesis).

Every generated call either returns the reference answer (eswn_ops.reference, computed on CPU)
or raises TypeError / ValueError / IndexError whose message names one of the arguments that is
actually invalid. Validity is decided by an independent oracle below, not by the generator's
intent (a "mutation" that happens to leave an argument valid must then give the right answer).

Cases cover shapes (E = 0, S = 0, empty segments, 1-D x), dtypes (float32/64; int32/64 ptr and
perm; wrong dtypes), index values (out of range, negative, unsorted, duplicate perm entries,
wrong length), malformed ptr (not monotone, wrong end, wrong start, empty, 2-D, float), NaN/Inf
features, non-contiguous inputs, r < 0 / NaN / inf, max_neighbors / max_edges, mismatched pair
counts / feature sizes / dtypes.

Reusable on another device: ``segment_cases(device)`` / ``radius_cases(device)`` are hypothesis
strategies of ready-to-run cases on that device and ``check_segment_case`` /
``check_radius_case`` check one; ``run_fuzz(device, segment_examples, radius_examples)`` runs
both with this file's settings (e.g. ``run_fuzz("cuda")`` from the GPU suite).
"""
from __future__ import annotations

import math
import re

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import eswn_ops
from eswn_ops import reference as R

SEGMENT_EXAMPLES = 3000
RADIUS_EXAMPLES = 1500
ERRORS = (TypeError, ValueError, IndexError)
SETTINGS = dict(deadline=None, derandomize=True, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])
SEG_OPS = ("segment_max", "linear_segment_max", "segment_mean_gather", "segment_softmax",
           "segment_log_softmax")
_INDEX = (torch.int32, torch.int64)


# ------------------------------------------------------------------------------- generators
def _ptr_tensor(counts, dtype):
    p = [0]
    for c in counts:
        p.append(p[-1] + c)
    return torch.tensor(p, dtype=dtype)


@st.composite
def _ptr_strategy(draw, counts, rows, ok=10):
    """A ptr for ``counts`` (ending at ``rows`` when valid), maybe malformed."""
    dtype = draw(st.sampled_from(_INDEX))
    p = _ptr_tensor(counts, torch.int64)
    kind = draw(st.sampled_from(["ok"] * ok + ["nonmono", "end+", "end-", "start", "empty",
                                              "float", "2d", "neg"]))
    if kind == "nonmono" and p.numel() >= 3:
        i = draw(st.integers(1, p.numel() - 2))
        p[i] = p[i + 1] + draw(st.integers(1, 3))
    elif kind == "end+":
        p[-1] += draw(st.integers(1, 3))
    elif kind == "end-" and p.numel() >= 2:
        p[-1] -= draw(st.integers(1, 3))
    elif kind == "start":
        p[0] = draw(st.sampled_from([1, -1, 2]))
    elif kind == "neg" and p.numel() >= 2:
        p[draw(st.integers(0, p.numel() - 1))] = -draw(st.integers(1, 4))
    elif kind == "empty":
        p = p[:0]
    p = p.to(dtype)
    if kind == "float":
        p = p.double()
    elif kind == "2d":
        p = p[None, :]
    return p


@st.composite
def _perm_strategy(draw, rows):
    kind = draw(st.sampled_from(["none"] * 3 + ["ok"] * 4 + ["high", "neg", "dup", "len",
                                                             "float", "unsorted_dup"]))
    if kind == "none":
        return None
    dtype = draw(st.sampled_from(_INDEX))
    seed = draw(st.integers(0, 2 ** 16))
    g = torch.Generator().manual_seed(seed)
    p = torch.randperm(rows, generator=g)
    if kind == "high" and rows:
        p[draw(st.integers(0, rows - 1))] = rows + draw(st.integers(0, 5))
    elif kind == "neg" and rows:
        p[draw(st.integers(0, rows - 1))] = -draw(st.integers(1, 5))
    elif kind in ("dup", "unsorted_dup") and rows >= 2:
        i, j = draw(st.integers(0, rows - 1)), draw(st.integers(0, rows - 1))
        p[i] = p[j]
    elif kind == "len":
        p = torch.randperm(rows + draw(st.sampled_from([-1, 1, 2])) if rows else 1, generator=g)
    p = p.to(dtype)
    if kind == "float":
        p = p.float()
    return p


def _features(draw, rows, cols, dtype, one_d=False, finite=5):
    seed = draw(st.integers(0, 2 ** 16))
    g = torch.Generator().manual_seed(seed)
    style = draw(st.sampled_from(["randn", "randn", "ties", "scaled"]))
    if style == "ties":
        x = torch.randint(-2, 3, (rows, cols), generator=g).double()
    elif style == "scaled":
        x = torch.randn(rows, cols, generator=g, dtype=torch.float64) * 1e3
    else:
        x = torch.randn(rows, cols, generator=g, dtype=torch.float64)
    special = draw(st.sampled_from(["none"] * finite + ["nan", "inf", "-inf", "mix"]))
    if special != "none" and x.numel():
        k = draw(st.integers(1, max(1, min(3, x.numel()))))
        idx = torch.randint(0, x.numel(), (k,), generator=g)
        vals = {"nan": [math.nan], "inf": [math.inf], "-inf": [-math.inf],
                "mix": [math.nan, math.inf, -math.inf]}[special]
        flat = x.view(-1)
        for n, i in enumerate(idx.tolist()):
            flat[i] = vals[n % len(vals)]
    if dtype is not None:
        x = x.to(dtype)
    if one_d:
        x = x[:, 0]
    elif draw(st.booleans()) and rows > 0 and cols > 0:
        x = x.t().contiguous().t()  # same values, column-major (non-contiguous)
    return x


@st.composite
def segment_cases(draw, device="cpu"):
    """One call of a segment op, as a dict: op, args (on ``device``)."""
    op = draw(st.sampled_from(SEG_OPS))
    counts = draw(st.lists(st.integers(0, 5), min_size=0, max_size=6))
    E = sum(counts)
    C = draw(st.integers(1, 4))
    one_d = op != "linear_segment_max" and draw(st.integers(0, 5)) == 0
    fdtype = draw(st.sampled_from([torch.float32, torch.float64] * 6 + [torch.int64,
                                                                         torch.int32]))
    x = _features(draw, E, C, fdtype, one_d)
    if draw(st.integers(0, 30)) == 0:
        x = x[..., None] if x.dim() <= 2 else x  # wrong rank
    ptr = draw(_ptr_strategy(counts, E))
    perm = draw(_perm_strategy(E))
    case = dict(op=op, x=x.to(device), ptr=ptr.to(device),
                perm=None if perm is None else perm.to(device))
    if op == "linear_segment_max":
        cmid = draw(st.integers(1, 3))
        wkind = draw(st.sampled_from(["ok"] * 8 + ["cin", "dtype", "bias_len", "bias_2d"]))
        g = torch.Generator().manual_seed(draw(st.integers(0, 2 ** 16)))
        wd = fdtype if fdtype.is_floating_point else torch.float32
        w = torch.randn(cmid, C + (1 if wkind == "cin" else 0), generator=g,
                        dtype=torch.float64).to(wd)
        b = torch.randn(cmid + (1 if wkind == "bias_len" else 0), generator=g,
                        dtype=torch.float64).to(wd)
        if wkind == "dtype":
            w = w.to(torch.float64 if wd == torch.float32 else torch.float32)
        if wkind == "bias_2d":
            b = b[None, :]
        case.update(weight=w.to(device), bias=b.to(device))
    return case


@st.composite
def radius_cases(draw, device="cpu"):
    B = draw(st.integers(0, 3))
    na = draw(st.lists(st.integers(0, 5), min_size=B, max_size=B))
    nb = draw(st.lists(st.integers(0, 5), min_size=B, max_size=B))
    D = draw(st.integers(1, 3))
    fdtype = draw(st.sampled_from([torch.float32, torch.float64] * 8 + [torch.int64]))
    xa = _features(draw, sum(na), D, fdtype, finite=24)
    xb = _features(draw, sum(nb), D, fdtype, finite=24)
    if draw(st.integers(0, 10)) == 0 and xb.shape[0] >= 1 and xa.shape[0] >= 1:
        xb = xb.clone()
        xb[0] = xa[0]  # a distance-0 pair (maybe across pairs: then just another point)
    kind = draw(st.sampled_from(["ok"] * 12 + ["xb_dtype", "xb_dim", "xa_rank"]))
    if kind == "xb_dtype" and xb.is_floating_point():
        xb = xb.to(torch.float64 if xb.dtype == torch.float32 else torch.float32)
    elif kind == "xb_dim":
        xb = torch.zeros(xb.shape[0], D + 1, dtype=xb.dtype)
    elif kind == "xa_rank":
        xa = xa[:, :, None]
    pa = draw(_ptr_strategy(na, sum(na), ok=30))
    pb = draw(_ptr_strategy(nb, sum(nb), ok=30))
    if draw(st.integers(0, 15)) == 0:
        pb = torch.cat([pb, pb[-1:]]) if pb.dim() == 1 and pb.numel() else pb  # pair count
    r = draw(st.sampled_from([0.0, 0.3, 0.8, 1.2, 2.0, 3.0, math.inf, -0.5, math.nan,
                              1.0, 1.5]))
    k = draw(st.sampled_from([None] * 6 + [0, 1, 2, 3, -1, 1.5]))
    cap = draw(st.sampled_from([None] * 6 + [0, 2, 5, 20, -2]))
    return dict(op="radius_edges", xa=xa.to(device), xb=xb.to(device), ptr_a=pa.to(device),
                ptr_b=pb.to(device), r=r, max_neighbors=k, max_edges=cap)


# ------------------------------------------------------------------------------- oracle
def _ptr_problem(p, rows):
    if not isinstance(p, torch.Tensor) or p.dtype not in _INDEX or p.dim() != 1:
        return True
    if p.numel() < 1:
        return True
    q = p.long().cpu()
    return bool(q[0] != 0) or bool((q[1:] < q[:-1]).any()) or int(q[-1]) != rows


def _perm_problem(p, rows):
    if p is None:
        return False
    if p.dtype not in _INDEX or p.dim() != 1 or p.numel() != rows:
        return True
    q = p.long().cpu()
    if rows and (int(q.min()) < 0 or int(q.max()) >= rows):
        return True
    return q.unique().numel() != q.numel()


def _feature_problem(x, dims):
    return not x.is_floating_point() or x.dim() not in dims


def segment_invalid(case):
    """The names of the invalid arguments of a segment case (empty: a valid call)."""
    x, bad = case["x"], []
    dims = (2,) if case["op"] == "linear_segment_max" else (1, 2)
    if _feature_problem(x, dims):
        bad.append("x")
    rows = x.shape[0] if x.dim() >= 1 else 0
    if _ptr_problem(case["ptr"], rows):
        bad.append("ptr")
    if _perm_problem(case["perm"], rows):
        bad.append("perm")
    if case["op"] == "linear_segment_max":
        w, b = case["weight"], case["bias"]
        if w.dim() != 2 or w.dtype != x.dtype or (x.dim() == 2 and w.shape[1] != x.shape[1]):
            bad.append("weight")
        if b.dim() != 1 or b.dtype != x.dtype or (w.dim() == 2 and b.shape[0] != w.shape[0]):
            bad.append("bias")
    return bad


def radius_invalid(case):
    xa, xb, bad = case["xa"], case["xb"], []
    for t, n in ((xa, "xa"), (xb, "xb")):
        if _feature_problem(t, (2,)):
            bad.append(n)
    if not bad:
        if xa.dtype != xb.dtype or xa.shape[1] != xb.shape[1]:
            bad += ["xa", "xb"]
        for t, n in ((xa, "xa"), (xb, "xb")):
            if not bool(torch.isfinite(t).all()):
                bad.append(n)
    if _ptr_problem(case["ptr_a"], xa.shape[0]):
        bad.append("ptr_a")
    if _ptr_problem(case["ptr_b"], xb.shape[0]):
        bad.append("ptr_b")
    pa, pb = case["ptr_a"], case["ptr_b"]
    if pa.dim() == 1 and pb.dim() == 1 and pa.numel() != pb.numel():
        bad += ["ptr_a", "ptr_b"]
    r = case["r"]
    if math.isnan(r) or r < 0:
        bad.append("r")
    for v, n in ((case["max_neighbors"], "max_neighbors"), (case["max_edges"], "max_edges")):
        if v is not None and (not isinstance(v, int) or v < 0):
            bad.append(n)
    return bad


# ------------------------------------------------------------------------------- checks
def _names(msg, names):
    return any(re.search(rf"(?<![A-Za-z0-9_]){re.escape(n)}(?![A-Za-z0-9])", msg)
               for n in names)


def _expect_error(call, bad):
    try:
        call()
    except ERRORS as exc:
        assert _names(str(exc), bad), f"error does not name any of {bad}: {exc!r}"
        return
    except Exception as exc:  # noqa: BLE001
        raise AssertionError(f"expected a TypeError/ValueError/IndexError naming one of "
                             f"{bad}, got {type(exc).__name__}: {exc}") from exc
    raise AssertionError(f"invalid arguments {bad} were accepted")


def _tol(dtype):
    return dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9,
                                                                          atol=1e-9)


def _close(got, want, dtype, what):
    torch.testing.assert_close(got.cpu(), want.cpu(), equal_nan=True, **_tol(dtype), msg=what)


def _cpu(case):
    return {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in case.items()}


def _seg_call(case, mod):
    op = case["op"]
    if op == "linear_segment_max":
        return getattr(mod, op)(case["x"], case["weight"], case["bias"], case["ptr"],
                                case["perm"])
    return getattr(mod, op)(case["x"], case["ptr"], case["perm"])


def _seg_reference(case):
    """The reference answer; a 1-D x is the single-channel 2-D case."""
    if case["x"].dim() == 1:
        c = dict(case)
        c["x"] = case["x"][:, None]
        res = _seg_reference(c)
        return tuple(t[:, 0] for t in res) if isinstance(res, tuple) else res[:, 0]
    if case["op"] in ("segment_softmax", "segment_log_softmax"):
        return R._segment_softmax(case["x"], case["ptr"], case["perm"],
                                  case["op"] == "segment_log_softmax")
    return _seg_call(case, R)


def check_segment_case(case):
    bad = segment_invalid(case)
    if bad:
        _expect_error(lambda: _seg_call(case, eswn_ops), bad)
        return
    x = case["x"]
    special = not bool(torch.isfinite(x).all())
    diff = x.is_floating_point() and not special
    c = dict(case)
    c["x"] = x.detach().clone().requires_grad_(diff)
    got = _seg_call(c, eswn_ops)
    ref_case = _cpu(case)
    ref_case["x"] = ref_case["x"].detach().clone().requires_grad_(diff)
    want = _seg_reference(ref_case)
    dt = x.dtype
    if isinstance(want, tuple):
        _close(got[0], want[0], dt, "out")
        ga, wa = got[1].cpu(), want[1]
        if case["op"] == "linear_segment_max" and not torch.equal(ga, wa):
            # a near tie between two rows' products may resolve differently: the values at the
            # two args must then agree
            y = torch.nn.functional.linear(ref_case["x"].detach(), ref_case["weight"],
                                           ref_case["bias"])
            assert bool(((ga < 0) == (wa < 0)).all()), "empty segments differ"
            col = torch.arange(y.shape[1])[None, :].expand_as(ga)
            yg = y[ga.clamp(min=0), col]
            yw = y[wa.clamp(min=0), col]
            _close(yg, yw, dt, "arg (values at arg)")
        else:
            assert torch.equal(ga, wa), f"arg differs:\n{ga}\n{wa}"
        out_g, out_w = got[0], want[0]
    else:
        _close(got, want, dt, "out")
        out_g, out_w = got, want
    if diff and out_w.numel():
        gen = torch.Generator().manual_seed(out_w.numel())
        up = torch.randn(out_w.shape, generator=gen, dtype=torch.float64).to(dt)
        gx = _grad(out_g, up.to(out_g.device), c["x"])
        wx = _grad(out_w, up, ref_case["x"])
        if case["op"] != "linear_segment_max" or dt == torch.float64:
            _close(gx, wx, dt, "grad x")


def _grad(out, up, x):
    """d(sum(out * up))/dx; zeros where out does not depend on x (e.g. E = 0)."""
    if not out.requires_grad:
        return torch.zeros_like(x)
    g = torch.autograd.grad((out * up).sum(), x, allow_unused=True, retain_graph=True)[0]
    return torch.zeros_like(x) if g is None else g


def _radius_call(case, mod):
    return mod.radius_edges(case["xa"], case["xb"], case["ptr_a"], case["ptr_b"], case["r"],
                            case["max_neighbors"], case["max_edges"])


def _borderline(case):
    """Whether some distance is so close to r (or, with max_neighbors, to another distance of
    its row) that backends may legitimately differ (DESIGN.md: within 1e-5 * max(1, r))."""
    xa, xb = case["xa"].cpu().double(), case["xb"].cpu().double()
    pa, pb = case["ptr_a"].long().cpu().tolist(), case["ptr_b"].long().cpu().tolist()
    r = case["r"]
    eps = 1e-5 * max(1.0, r if math.isfinite(r) else 1.0)
    for b in range(len(pa) - 1):
        d = torch.cdist(xa[pa[b]:pa[b + 1]], xb[pb[b]:pb[b + 1]])
        if d.numel() == 0:
            continue
        if math.isfinite(r) and bool(((d - r).abs() <= eps).any()):
            return True
        if case["max_neighbors"] is not None:
            for row in d:
                v = torch.sort(row[row <= r]).values
                gaps = v[1:] - v[:-1]
                if bool(((gaps > 0) & (gaps <= 1e-4)).any()):
                    return True
    return False


def check_radius_case(case):
    bad = radius_invalid(case)
    if bad:
        _expect_error(lambda: _radius_call(case, eswn_ops), bad)
        return
    ref = _cpu(case)
    diff = True
    ref["xa"] = ref["xa"].clone().requires_grad_(diff)
    ref["xb"] = ref["xb"].clone().requires_grad_(diff)
    border = _borderline(case)
    try:
        want = _radius_call(ref, R)
    except ValueError as exc:
        assert "max_edges" in str(exc)
        if border:
            return
        _expect_error(lambda: _radius_call(case, eswn_ops), ["max_edges"])
        return
    c = dict(case)
    c["xa"] = case["xa"].clone().requires_grad_(diff)
    c["xb"] = case["xb"].clone().requires_grad_(diff)
    try:
        got = _radius_call(c, eswn_ops)
    except ValueError as exc:
        if border and "max_edges" in str(exc):
            return
        raise
    if border:
        return
    assert torch.equal(got[0].cpu(), want[0]), "src differs"
    assert torch.equal(got[1].cpu(), want[1]), "dst differs"
    dt = case["xa"].dtype
    tol = dict(rtol=1e-4, atol=1e-4) if dt == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got[2].detach().cpu(), want[2].detach(), **tol)
    if want[2].numel() and dt == torch.float64:
        up = torch.linspace(-1, 1, want[2].numel(), dtype=dt)
        for xg, xw in ((c["xa"], ref["xa"]), (c["xb"], ref["xb"])):
            torch.testing.assert_close(_grad(got[2], up.to(got[2].device), xg).cpu(),
                                       _grad(want[2], up, xw), **tol)


def run_fuzz(device="cpu", segment_examples=SEGMENT_EXAMPLES, radius_examples=RADIUS_EXAMPLES):
    """Run both fuzzers against ``device`` (e.g. "cuda" from the GPU suite)."""
    settings(max_examples=segment_examples, **SETTINGS)(
        given(segment_cases(device))(check_segment_case))()
    settings(max_examples=radius_examples, **SETTINGS)(
        given(radius_cases(device))(check_radius_case))()


# ------------------------------------------------------------------------------- tests
@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@settings(max_examples=SEGMENT_EXAMPLES, **SETTINGS)
@given(case=segment_cases("cpu"))
def test_fuzz_segment_ops(case):
    check_segment_case(case)


@settings(max_examples=RADIUS_EXAMPLES, **SETTINGS)
@given(case=radius_cases("cpu"))
def test_fuzz_radius_edges(case):
    check_radius_case(case)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("backend", ["compiled", "triton"])
def test_fuzz_cuda(backend):
    """The same generators against the CUDA tensors (GPU suite): every case gives the CPU
    reference's answer or a clear exception, on the compiled CUDA kernels and on Triton."""
    if backend == "compiled" and not eswn_ops.compiled_has_cuda():
        pytest.skip("compiled CUDA kernels not built")
    if backend == "triton" and not eswn_ops.triton_available():
        pytest.skip("triton not available")
    with eswn_ops.backend(backend):
        run_fuzz("cuda")
