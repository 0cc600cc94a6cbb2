"""Triton backend (eswn_ops.triton) against eswn_ops.reference.

Runs on CUDA tensors when CUDA is available, else on CPU tensors under the Triton
interpreter (TRITON_INTERPRET=1 must be set before the process starts, because triton.jit
decides at decoration time). Sizes are kept small for the interpreter.
"""
import os
import zlib

import pytest
import torch

pytest.importorskip("triton")

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
if not (INTERPRET or torch.cuda.is_available()):
    pytest.skip("needs CUDA or TRITON_INTERPRET=1", allow_module_level=True)

import eswn_ops  # noqa: E402
import eswn_ops.triton as T  # noqa: E402
from eswn_ops import reference as R  # noqa: E402

assert T.AVAILABLE
DEV = torch.device("cpu") if INTERPRET else torch.device("cuda")
FDTYPES = [torch.float32, torch.float64]
IDTYPES = [torch.int32, torch.int64]
# opcheck's aot_dispatch tests trace into the triton_op body; under the interpreter the
# kernel is an InterpretedFunction that wrap_triton cannot capture, so it would be called
# on fake tensors. Those tests run on CUDA only.
OPCHECK_UTILS = (("test_schema", "test_autograd_registration", "test_faketensor")
                 if INTERPRET else
                 ("test_schema", "test_autograd_registration", "test_faketensor",
                  "test_aot_dispatch_dynamic"))


def seed(*parts):
    # deterministic across processes (str hashes are salted per process)
    return zlib.crc32(repr(parts).encode()) % 100000


def tol(dtype):
    return dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)


def make_ptr(sizes, dtype=torch.int64):
    p = torch.zeros(len(sizes) + 1, dtype=torch.int64)
    p[1:] = torch.tensor(sizes, dtype=torch.int64).cumsum(0)
    return p.to(dtype=dtype, device=DEV)


def segments(gen, S, max_len=7, p_empty=0.25):
    sizes = torch.randint(0, max_len + 1, (S,), generator=gen)
    sizes[torch.rand(S, generator=gen) < p_empty] = 0
    sizes[0] = 0  # always an empty segment ...
    if sizes.sum() == 0:
        sizes[-1] = 3  # ... but E > 0 (E = 0 has its own tests)
    return sizes.tolist()


def make_perm(E, gen, dtype):
    return None if dtype is None else torch.randperm(E, generator=gen).to(dtype=dtype, device=DEV)


def rand_x(gen, shape, dtype, integer=False):
    if integer:
        return torch.randint(-3, 4, shape, generator=gen).to(dtype=dtype).to(DEV)
    return torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype=dtype, device=DEV)


def grad_pair(fn_t, fn_r, inputs, weight_like):
    """Run fn on leaf copies of inputs, backward with fixed random weights; return grads."""
    out = []
    for fn in (fn_t, fn_r):
        leaves = [t.detach().clone().requires_grad_(True) for t in inputs]
        y = fn(*leaves)
        (y * weight_like).sum().backward()
        out.append([leaf.grad for leaf in leaves])
    return out


# ---------------------------------------------------------------------------------------
# segment_max
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", FDTYPES)
@pytest.mark.parametrize("pdt", IDTYPES)
@pytest.mark.parametrize("permdt", [None, torch.int32, torch.int64])
@pytest.mark.parametrize("integer", [False, True])
def test_segment_max(dtype, pdt, permdt, integer):
    gen = torch.Generator().manual_seed(seed(str(dtype), str(pdt), str(permdt), integer))
    sizes = segments(gen, 6, max_len=9)
    E, C = sum(sizes), 5
    x = rand_x(gen, (E, C), dtype, integer)
    ptr = make_ptr(sizes, pdt)
    perm = make_perm(E, gen, permdt)
    out, arg = T.segment_max(x, ptr, perm)
    rout, rarg = R.segment_max(x, ptr, perm)
    assert arg.dtype == torch.int64
    assert torch.equal(arg, rarg)
    assert torch.equal(out, rout)
    w = rand_x(gen, (len(sizes), C), dtype)
    (gt,), (gr,) = grad_pair(lambda a: T.segment_max(a, ptr, perm)[0],
                             lambda a: R.segment_max(a, ptr, perm)[0], [x], w)
    assert torch.equal(gt, gr)


def test_segment_max_nan_inf_ties():
    nan, inf = float("nan"), float("inf")
    x = torch.tensor([[1.0, -inf, inf], [nan, -inf, 2.0], [nan, -inf, inf],
                      [3.0, 1.0, nan], [3.0, 1.0, inf], [-1.0, 1.0, nan]], device=DEV)
    ptr = make_ptr([3, 0, 3])
    for perm in (None, torch.tensor([5, 4, 3, 2, 1, 0], device=DEV)):
        out, arg = T.segment_max(x, ptr, perm)
        rout, rarg = R.segment_max(x, ptr, perm)
        assert torch.equal(arg, rarg), (arg, rarg)
        assert torch.allclose(out, rout, equal_nan=True)
    assert arg[1].tolist() == [-1, -1, -1] and out[1].abs().sum() == 0


def test_segment_max_large_channels_and_rows():
    gen = torch.Generator().manual_seed(3)
    sizes = [70, 0, 33]
    x = rand_x(gen, (sum(sizes), 150), torch.float32)  # > one row tile, > one channel block
    ptr = make_ptr(sizes)
    out, arg = T.segment_max(x, ptr)
    rout, rarg = R.segment_max(x, ptr)
    assert torch.equal(arg, rarg) and torch.equal(out, rout)


@pytest.mark.parametrize("S", [0, 3])
def test_segment_max_empty(S):
    x = torch.zeros((0, 4), device=DEV)
    ptr = torch.zeros(S + 1, dtype=torch.int64, device=DEV)
    out, arg = T.segment_max(x, ptr)
    assert out.shape == (S, 4) and arg.shape == (S, 4)
    assert (arg == -1).all() and (out == 0).all()
    g = T.segment_max_backward(torch.ones(S, 4, device=DEV), arg, 0)
    assert g.shape == (0, 4)


def test_segment_max_backward_direct():
    arg = torch.tensor([[0, -1, 4], [2, 3, -1]], device=DEV)
    g = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], device=DEV)
    gx = T.segment_max_backward(g, arg, 5)
    ref = torch.zeros(5, 3, device=DEV)
    ref[0, 0], ref[4, 2], ref[2, 0], ref[3, 1] = 1.0, 3.0, 4.0, 5.0
    assert torch.equal(gx, ref)


# ---------------------------------------------------------------------------------------
# linear_segment_max
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", FDTYPES)
@pytest.mark.parametrize("pdt", IDTYPES)
@pytest.mark.parametrize("permdt", [None, torch.int32, torch.int64])
@pytest.mark.parametrize("integer", [False, True])
def test_linear_segment_max(dtype, pdt, permdt, integer):
    gen = torch.Generator().manual_seed(7 + seed(str(dtype), str(pdt), str(permdt), integer))
    sizes = segments(gen, 5, max_len=8)
    E, CIN, CMID = sum(sizes), 3, 6
    x = rand_x(gen, (E, CIN), dtype, integer)
    w = rand_x(gen, (CMID, CIN), dtype, integer)
    b = rand_x(gen, (CMID,), dtype, integer)
    ptr = make_ptr(sizes, pdt)
    perm = make_perm(E, gen, permdt)
    out, arg = T.linear_segment_max(x, w, b, ptr, perm)
    rout, rarg = R.linear_segment_max(x, w, b, ptr, perm)
    assert torch.equal(arg, rarg)
    torch.testing.assert_close(out, rout, **tol(dtype))
    gw = rand_x(gen, (len(sizes), CMID), dtype)
    gt, gr = grad_pair(lambda a, ww, bb: T.linear_segment_max(a, ww, bb, ptr, perm)[0],
                       lambda a, ww, bb: R.linear_segment_max(a, ww, bb, ptr, perm)[0],
                       [x, w, b], gw)
    for a, c in zip(gt, gr):
        torch.testing.assert_close(a, c, **tol(dtype))


def test_linear_segment_max_many_segments():
    # more segments than one chunk of the two-stage weight reduction, Cmid > one block
    gen = torch.Generator().manual_seed(11)
    sizes = segments(gen, 20, max_len=4)
    E, CIN, CMID = sum(sizes), 5, 66
    x = rand_x(gen, (E, CIN), torch.float64)
    w = rand_x(gen, (CMID, CIN), torch.float64)
    b = rand_x(gen, (CMID,), torch.float64)
    ptr = make_ptr(sizes)
    out, arg = T.linear_segment_max(x, w, b, ptr)
    rout, rarg = R.linear_segment_max(x, w, b, ptr)
    assert torch.equal(arg, rarg)
    torch.testing.assert_close(out, rout)
    g = rand_x(gen, (len(sizes), CMID), torch.float64)
    gx, gwt, gb = T.linear_segment_max_backward(g, arg, x, w)
    gx2, gw2, gb2 = T.linear_segment_max_backward(g, arg, x, w)
    assert torch.equal(gx, gx2) and torch.equal(gwt, gw2) and torch.equal(gb, gb2)
    y = torch.nn.functional.linear(x, w, b)
    gy = torch.zeros_like(y)
    ok = arg >= 0
    gy[arg[ok], torch.nonzero(ok)[:, 1]] = g[ok]
    torch.testing.assert_close(gx, gy @ w)
    torch.testing.assert_close(gwt, gy.T @ x)
    torch.testing.assert_close(gb, gy.sum(0))


def test_linear_segment_max_empty():
    x = torch.zeros((0, 3), device=DEV)
    w = torch.ones((4, 3), device=DEV)
    b = torch.ones(4, device=DEV)
    ptr = torch.zeros(3, dtype=torch.int32, device=DEV)
    out, arg = T.linear_segment_max(x, w, b, ptr)
    assert out.shape == (2, 4) and (arg == -1).all() and (out == 0).all()
    gx, gw, gb = T.linear_segment_max_backward(torch.ones(2, 4, device=DEV), arg, x, w)
    assert gx.shape == (0, 3) and (gw == 0).all() and (gb == 0).all()


# ---------------------------------------------------------------------------------------
# segment_mean_gather
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", FDTYPES)
@pytest.mark.parametrize("pdt", IDTYPES)
@pytest.mark.parametrize("permdt", [None, torch.int32, torch.int64])
def test_segment_mean_gather(dtype, pdt, permdt):
    gen = torch.Generator().manual_seed(seed(str(dtype), str(pdt), str(permdt)))
    sizes = segments(gen, 6, max_len=9)
    E, C = sum(sizes), 4
    x = rand_x(gen, (E, C), dtype)
    ptr = make_ptr(sizes, pdt)
    perm = make_perm(E, gen, permdt)
    torch.testing.assert_close(T.segment_mean_gather(x, ptr, perm),
                               R.segment_mean_gather(x, ptr, perm), **tol(dtype))
    w = rand_x(gen, (E, C), dtype)
    (gt,), (gr,) = grad_pair(lambda a: T.segment_mean_gather(a, ptr, perm),
                             lambda a: R.segment_mean_gather(a, ptr, perm), [x], w)
    torch.testing.assert_close(gt, gr, **tol(dtype))


def test_segment_mean_gather_empty():
    for S in (0, 2):
        x = torch.zeros((0, 3), device=DEV)
        out = T.segment_mean_gather(x, torch.zeros(S + 1, dtype=torch.int64, device=DEV))
        assert out.shape == (0, 3)


# ---------------------------------------------------------------------------------------
# segment_softmax
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", FDTYPES)
@pytest.mark.parametrize("pdt", IDTYPES)
@pytest.mark.parametrize("permdt", [None, torch.int64, torch.int32])
@pytest.mark.parametrize("log", [False, True])
def test_segment_softmax(dtype, pdt, permdt, log):
    gen = torch.Generator().manual_seed(seed(str(dtype), str(pdt), str(permdt), log))
    sizes = segments(gen, 6, max_len=9)
    E, C = sum(sizes), 3
    x = rand_x(gen, (E, C), dtype) * 3
    ptr = make_ptr(sizes, pdt)
    perm = make_perm(E, gen, permdt)
    ref = R.segment_log_softmax if log else R.segment_softmax
    torch.testing.assert_close(T.segment_softmax(x, ptr, perm, log), ref(x, ptr, perm), **tol(dtype))
    w = rand_x(gen, (E, C), dtype)
    (gt,), (gr,) = grad_pair(lambda a: T.segment_softmax(a, ptr, perm, log),
                             lambda a: ref(a, ptr, perm), [x], w)
    torch.testing.assert_close(gt, gr, **tol(dtype))


def test_segment_softmax_1d_and_special():
    inf = float("inf")
    x = torch.tensor([1.0, 2.0, -inf, -inf, 0.5, inf, 1.0], device=DEV)
    ptr = make_ptr([3, 1, 0, 3])
    for log in (False, True):
        ref = R.segment_log_softmax if log else R.segment_softmax
        torch.testing.assert_close(T.segment_softmax(x, ptr, None, log), ref(x, ptr),
                                   equal_nan=True)
    E0 = torch.zeros((0, 2), device=DEV)
    assert T.segment_softmax(E0, torch.zeros(3, dtype=torch.int64, device=DEV)).shape == (0, 2)


# ---------------------------------------------------------------------------------------
# radius_edges
# ---------------------------------------------------------------------------------------
def radius_case(gen, dtype, pdt, integer, na=(5, 0, 9, 4), nb=(7, 3, 0, 11), D=3):
    NA, NB = sum(na), sum(nb)
    if integer:
        xa = torch.randint(0, 3, (NA, D), generator=gen).to(dtype).to(DEV)
        xb = torch.randint(0, 3, (NB, D), generator=gen).to(dtype).to(DEV)
    else:
        xa = rand_x(gen, (NA, D), dtype)
        xb = rand_x(gen, (NB, D), dtype)
    return xa, xb, make_ptr(list(na), pdt), make_ptr(list(nb), pdt)


@pytest.mark.parametrize("dtype", FDTYPES)
@pytest.mark.parametrize("pdt", IDTYPES)
@pytest.mark.parametrize("integer", [False, True])
@pytest.mark.parametrize("k", [None, 0, 1, 3])
def test_radius_edges(dtype, pdt, integer, k):
    gen = torch.Generator().manual_seed(seed(str(dtype), str(pdt), integer, k))
    xa, xb, pa, pb = radius_case(gen, dtype, pdt, integer)
    r = 1.5 if integer else 1.6
    src, dst, dist = T.radius_edges(xa, xb, pa, pb, r, k)
    rs, rd, rdist = R.radius_edges(xa, xb, pa, pb, r, k)
    assert src.dtype == torch.int64 and dst.dtype == torch.int64 and dist.dtype == dtype
    assert torch.equal(src, rs) and torch.equal(dst, rd)
    torch.testing.assert_close(dist, rdist, **tol(dtype))
    if src.numel() == 0:
        return
    w = rand_x(gen, (src.numel(),), dtype)
    gt, gr = grad_pair(lambda a, b: T.radius_edges(a, b, pa, pb, r, k)[2],
                       lambda a, b: R.edge_distance(a, b, rs, rd), [xa, xb], w)
    for a, c in zip(gt, gr):
        torch.testing.assert_close(a, c, **tol(dtype))


def test_radius_edges_bigger_tiles():
    # more A rows than one row block, more B columns than one column tile, D > 1 block
    gen = torch.Generator().manual_seed(5)
    xa, xb, pa, pb = radius_case(gen, torch.float32, torch.int64, False,
                                 na=(40, 30), nb=(70, 5), D=4)
    for k in (None, 4):
        src, dst, dist = T.radius_edges(xa, xb, pa, pb, 2.0, k)
        rs, rd, rdist = R.radius_edges(xa, xb, pa, pb, 2.0, k)
        assert torch.equal(src, rs) and torch.equal(dst, rd)
        torch.testing.assert_close(dist, rdist)


def test_radius_edges_coincident_points_grad():
    xa = torch.tensor([[0.0, 0.0], [1.0, 0.0]], device=DEV, dtype=torch.float64)
    xb = torch.tensor([[0.0, 0.0], [1.0, 1.0]], device=DEV, dtype=torch.float64)
    pa, pb = make_ptr([2]), make_ptr([2])
    w = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64, device=DEV)
    gt, gr = grad_pair(lambda a, b: T.radius_edges(a, b, pa, pb, 5.0)[2],
                       lambda a, b: R.radius_edges(a, b, pa, pb, 5.0)[2], [xa, xb], w)
    for a, c in zip(gt, gr):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, c)


def test_radius_edges_empty_and_errors():
    gen = torch.Generator().manual_seed(1)
    # all pairs empty on one side / no pairs at all
    xa, xb, pa, pb = radius_case(gen, torch.float32, torch.int64, False, na=(0, 3), nb=(4, 0))
    src, dst, dist = T.radius_edges(xa, xb, pa, pb, 10.0)
    assert src.numel() == dst.numel() == dist.numel() == 0
    z = torch.zeros((0, 3), device=DEV)
    p0 = torch.zeros(1, dtype=torch.int64, device=DEV)
    assert T.radius_edges(z, z, p0, p0, 1.0)[0].numel() == 0
    xa, xb, pa, pb = radius_case(gen, torch.float32, torch.int64, True)
    n = R.radius_edges(xa, xb, pa, pb, 1.5)[0].numel()
    assert n > 2
    assert T.radius_edges(xa, xb, pa, pb, 1.5, max_edges=n)[0].numel() == n
    with pytest.raises(ValueError, match=rf"{n}.*max_edges|max_edges.*{n}"):
        T.radius_edges(xa, xb, pa, pb, 1.5, max_edges=n - 1)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="r"):
            T.radius_edges(xa, xb, pa, pb, bad)
    for name in ("xa", "xb"):
        a, b = xa.clone(), xb.clone()
        (a if name == "xa" else b)[1, 1] = float("inf") if name == "xa" else float("nan")
        with pytest.raises(ValueError, match=name):
            T.radius_edges(a, b, pa, pb, 1.5)


@pytest.mark.parametrize("dtype,k", [(torch.float32, None), (torch.float64, None),
                                     (torch.float32, 2)])
def test_radius_edges_checks_offsets_itself(dtype, k):
    # the op validates ptr_a / ptr_b on its host copy of them (the public wrapper leaves their
    # values to it): the screened path (fp32), the exact one (fp64, k), int32 and int64
    # offsets, called directly and through eswn_ops under trusted_indices
    xa = torch.randn(5, 3, dtype=dtype, device=DEV)
    xb = torch.randn(4, 3, dtype=dtype, device=DEV)
    t = lambda *v, dt=torch.int64: torch.tensor(v, dtype=dt, device=DEV)  # noqa: E731
    cases = [(t(0, 3, 2, 5), t(0, 1, 2, 4), r"ptr_a must be non-decreasing, but ptr_a\[2\]"),
             (t(0, 2, 4), t(0, 1, 4), r"ptr_a must end at the row count of xa \(5\)"),
             (t(0, 2, 5), t(1, 1, 4), "ptr_b must start at 0"),
             (t(0, 2, 5, dt=torch.int32), t(0, 1, 5, dt=torch.int32), "ptr_b must end")]
    for pa, pb, msg in cases:
        with pytest.raises(ValueError, match=msg):
            T.radius_edges(xa, xb, pa, pb, 1.0, max_neighbors=k)
        with eswn_ops.backend("triton"), eswn_ops.trusted_indices():
            with pytest.raises(ValueError, match=msg):
                eswn_ops.radius_edges(xa, xb, pa, pb, 1.0, max_neighbors=k)
    src, dst, _ = T.radius_edges(xa, xb, t(0, 2, 5), t(0, 1, 4), 10.0, max_neighbors=k)
    rs, rd, _ = R.radius_edges(xa, xb, t(0, 2, 5), t(0, 1, 4), 10.0, k)
    assert torch.equal(src, rs) and torch.equal(dst, rd)


def test_radius_edges_backward_direct_unsorted_dst():
    gen = torch.Generator().manual_seed(2)
    xa, xb, pa, pb = radius_case(gen, torch.float64, torch.int64, False)
    src, dst, dist = R.radius_edges(xa, xb, pa, pb, 2.0)
    g = rand_x(gen, (src.numel(),), torch.float64)
    gxa, gxb = T.radius_edges_backward(g, xa, xb, src, dst, dist)
    a, b = xa.clone().requires_grad_(), xb.clone().requires_grad_()
    (R.edge_distance(a, b, src, dst) * g).sum().backward()
    torch.testing.assert_close(gxa, a.grad)
    torch.testing.assert_close(gxb, b.grad)


def test_non_contiguous_inputs():
    gen = torch.Generator().manual_seed(12)
    sizes = [4, 0, 5]
    E = sum(sizes)
    x = rand_x(gen, (3, E), torch.float32).t()  # (E, 3), not contiguous
    ptr = make_ptr(sizes)
    perm = torch.randperm(E, generator=gen).to(DEV).repeat_interleave(2)[::2]  # strided view
    assert not x.is_contiguous() and not perm.is_contiguous()
    assert torch.equal(T.segment_max(x, ptr, perm)[1], R.segment_max(x, ptr, perm)[1])
    torch.testing.assert_close(T.segment_mean_gather(x, ptr, perm), R.segment_mean_gather(x, ptr, perm))
    torch.testing.assert_close(T.segment_softmax(x, ptr, perm), R.segment_softmax(x, ptr, perm))
    w = rand_x(gen, (3, 2), torch.float32).t()
    b = rand_x(gen, (4,), torch.float32)[::2]
    torch.testing.assert_close(T.linear_segment_max(x, w, b, ptr, perm)[0],
                               R.linear_segment_max(x, w, b, ptr, perm)[0])
    xa = rand_x(gen, (2, 6), torch.float32).t()
    xb = rand_x(gen, (2, 7), torch.float32).t()
    s, d, dist = T.radius_edges(xa, xb, make_ptr([6]), make_ptr([7]), 1.0)
    rs, rd, rdist = R.radius_edges(xa, xb, make_ptr([6]), make_ptr([7]), 1.0)
    assert torch.equal(s, rs) and torch.equal(d, rd)


# ---------------------------------------------------------------------------------------
# determinism and opcheck
# ---------------------------------------------------------------------------------------
def test_deterministic():
    gen = torch.Generator().manual_seed(9)
    sizes = segments(gen, 8, max_len=9)
    E = sum(sizes)
    x = rand_x(gen, (E, 4), torch.float32)
    ptr = make_ptr(sizes)
    perm = make_perm(E, gen, torch.int64)
    for fn in (lambda: T.segment_mean_gather(x, ptr, perm),
               lambda: T.segment_softmax(x, ptr, perm),
               lambda: T.segment_max(x, ptr, perm)[0]):
        assert torch.equal(fn(), fn())


def _opcheck_samples():
    gen = torch.Generator().manual_seed(4)
    sizes = [3, 0, 4]
    E = sum(sizes)
    x = rand_x(gen, (E, 3), torch.float32)
    ptr = make_ptr(sizes, torch.int32)
    perm = make_perm(E, gen, torch.int64)
    w = rand_x(gen, (2, 3), torch.float32)
    b = rand_x(gen, (2,), torch.float32)
    ops = torch.ops.eswn_ops
    arg = T.segment_max(x, ptr, perm)[1]
    xa, xb, pa, pb = radius_case(gen, torch.float32, torch.int64, False, na=(3, 2), nb=(2, 4))
    src, dst, dist = T.radius_edges(xa, xb, pa, pb, 2.0)
    out = T.segment_softmax(x, ptr, perm)
    g = rand_x(gen, (3, 3), torch.float32)
    return [
        ("segment_max", ops.triton_segment_max.default, (x, ptr, perm), {}),
        ("segment_max_nograd", ops.triton_segment_max.default, (x.detach(), ptr), {}),
        ("segment_max_backward", ops.triton_segment_max_backward.default, (g, arg, E), {}),
        ("linear_segment_max", ops.triton_linear_segment_max.default, (x, w, b, ptr, perm), {}),
        ("linear_segment_max_backward", ops.triton_linear_segment_max_backward.default,
         (g[:, :2].contiguous(), T.linear_segment_max(x, w, b, ptr)[1], x, w), {}),
        ("segment_mean_gather", ops.triton_segment_mean_gather.default, (x, ptr, perm), {}),
        ("segment_softmax", ops.triton_segment_softmax.default, (x, ptr, perm, True), {}),
        ("segment_softmax_backward", ops.triton_segment_softmax_backward.default,
         (x, out, ptr, perm, False), {}),
        ("radius_edges_backward", ops.triton_radius_edges_backward.default,
         (torch.ones_like(dist), xa, xb, src, dst, dist), {}),
        ("radius_edges", ops.triton_radius_edges.default, (xa, xb, pa, pb, 2.0, 2, -1), {}),
        ("radius_edges_nograd", ops.triton_radius_edges.default, (xa, xb, pa, pb, 2.0), {}),
    ]


_SAMPLES = None


def _sample(i):
    global _SAMPLES
    if _SAMPLES is None:
        _SAMPLES = _opcheck_samples()
    return _SAMPLES[i]


@pytest.mark.parametrize("i", range(11), ids=[
    "segment_max", "segment_max_nograd", "segment_max_backward", "linear_segment_max",
    "linear_segment_max_backward", "segment_mean_gather", "segment_softmax",
    "segment_softmax_backward", "radius_edges_backward", "radius_edges",
    "radius_edges_nograd"])
def test_opcheck(i):
    name, op, args, kwargs = _sample(i)
    grad_ok = name in ("segment_max", "linear_segment_max", "segment_mean_gather",
                       "segment_softmax", "radius_edges")
    args = tuple(a.detach().clone().requires_grad_(grad_ok and j < (3 if name == "linear_segment_max" else 2 if name == "radius_edges" else 1))
                 if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                 for j, a in enumerate(args))
    utils = OPCHECK_UTILS
    if name == "radius_edges":
        # opcheck's aot_dispatch test sums every output into one float accumulator in place,
        # which fails on the int64 src output when grads flow; the no-grad sample covers it.
        utils = tuple(u for u in utils if u != "test_aot_dispatch_dynamic")
    elif name == "radius_edges_nograd":
        # radius_edges stays opaque under functionalization, so the aot test works even
        # under the interpreter
        utils = utils + ("test_aot_dispatch_dynamic",) if INTERPRET else utils
    torch.library.opcheck(op, args, kwargs, test_utils=utils)


# ---------------------------------------------------------------------------------------
# the eager fast path (eswn_ops/triton/_eager.py) against the registered ops
def _eager_cases():
    gen = torch.Generator().manual_seed(seed("eager"))
    sizes = segments(gen, 9)
    E = sum(sizes)
    ptr = make_ptr(sizes)
    perm = make_perm(E, gen, torch.int64)
    x = rand_x(gen, (E, 5), torch.float64)
    w = rand_x(gen, (4, 5), torch.float64)
    b = rand_x(gen, (4,), torch.float64)
    return [
        ("segment_max", lambda x_, *_: T.segment_max(x_, ptr, perm)[0],
         lambda x_, *_: torch.ops.eswn_ops.triton_segment_max(x_, ptr, perm)[0], (x,)),
        ("linear_segment_max", lambda x_, w_, b_: T.linear_segment_max(x_, w_, b_, ptr, perm)[0],
         lambda x_, w_, b_: torch.ops.eswn_ops.triton_linear_segment_max(x_, w_, b_, ptr,
                                                                         perm)[0], (x, w, b)),
        ("segment_mean_gather", lambda x_: T.segment_mean_gather(x_, ptr, perm),
         lambda x_: torch.ops.eswn_ops.triton_segment_mean_gather(x_, ptr, perm), (x,)),
        ("segment_softmax", lambda x_: T.segment_softmax(x_, ptr, perm, True),
         lambda x_: torch.ops.eswn_ops.triton_segment_softmax(x_, ptr, perm, True), (x,)),
    ]


@pytest.mark.parametrize("i", range(4), ids=["segment_max", "linear_segment_max",
                                            "segment_mean_gather", "segment_softmax"])
def test_eager_path_equals_registered_op(i):
    """Outputs and gradients bit-identical through the direct call and through torch.ops,
    and the eager path records its own autograd node (not the op's)."""
    name, eager, op, inputs = _eager_cases()[i]
    leaves = [t.clone().requires_grad_(True) for t in inputs]
    y = eager(*leaves)
    assert type(y.grad_fn).__name__.startswith("_Eager"), type(y.grad_fn).__name__
    wts = torch.linspace(-1, 1, y.numel(), dtype=y.dtype, device=y.device).view_as(y)
    g_e = torch.autograd.grad((y * wts).sum(), leaves)
    leaves2 = [t.clone().requires_grad_(True) for t in inputs]
    y2 = op(*leaves2)
    g_o = torch.autograd.grad((y2 * wts).sum(), leaves2)
    assert torch.equal(y, y2), name
    for a, b in zip(g_e, g_o):
        assert torch.equal(a, b), name


def test_eager_path_not_taken_under_a_dispatch_mode():
    """Under FakeTensorMode the registered op (its fake kernel) answers: no kernel is run on
    fake tensors."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from eswn_ops.triton._eager import eager_ok

    ptr = make_ptr([2, 0, 3])
    x = torch.randn(5, 4, device=DEV)
    assert eager_ok(x, ptr, None)
    assert eager_ok(x, torch.nn.Parameter(torch.randn(3, 4, device=DEV)), ptr)
    with FakeTensorMode() as mode:
        fx = mode.from_tensor(x)
        fptr = mode.from_tensor(ptr)
        assert not eager_ok(fx, fptr, None)
        out, arg = T.segment_max(fx, fptr, None)
        assert out.shape == (3, 4) and arg.dtype == torch.int64
        assert T.segment_softmax(fx, fptr, None, False).shape == (5, 4)


def test_eager_path_launches_kernels_directly(monkeypatch):
    """The direct call launches its kernels straight (wrap_triton's higher-order-op dispatch
    off, as inside triton_op's own eager kernel): with it on, a launch costs more host time
    than the op dispatch the fast path avoids."""
    import importlib

    from torch._library.triton import is_wrap_triton_enabled

    mod = importlib.import_module("eswn_ops.triton.segment_max")
    seen = []
    orig = mod.launcher

    def recording(kernel):
        seen.append(is_wrap_triton_enabled())
        return orig(kernel)

    monkeypatch.setattr(mod, "launcher", recording)
    x = torch.randn(5, 4, device=DEV, requires_grad=True)
    out, _ = T.segment_max(x, make_ptr([2, 0, 3]), None)
    out.sum().backward()
    assert seen and not any(seen), seen


@pytest.mark.parametrize("op", ["segment_max", "linear_segment_max", "segment_mean_gather",
                                "segment_softmax"])
def test_segment_ops_bad_input_direct(op):
    # the package functions check what the kernels need themselves (eswn_ops.<op> checks more
    # before it calls them): the argument is named, nothing is launched
    x = torch.zeros(5, 3, device=DEV)
    w, b = torch.zeros(3, 3, device=DEV), torch.zeros(3, device=DEV)
    fn = getattr(T, op)

    def call(x, ptr, perm=None):
        if op == "linear_segment_max":
            return fn(x, w, b, ptr, perm)
        return fn(x, ptr, perm)

    ptr = make_ptr([2, 3])
    with pytest.raises(ValueError, match=r"perm has 4 entries.*x.size\(0\) = 5"):
        call(x, ptr, torch.arange(4, device=DEV))
    with pytest.raises(TypeError, match="ptr must be int32 or int64"):
        call(x, ptr.float())
    with pytest.raises(TypeError, match="perm must be int32 or int64"):
        call(x, ptr, torch.arange(5, device=DEV).float())
    with pytest.raises(ValueError, match="ptr must be 1-D"):
        call(x, ptr[None])
    with pytest.raises(ValueError, match="ptr must have at least one entry"):
        call(x, ptr[:0])
    with pytest.raises(TypeError, match="x must be a floating tensor"):
        call(x.long(), ptr)
