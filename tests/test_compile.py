"""torch.compile: the ops trace without graph breaks (fullgraph) with dynamic edge counts, and a
model with ESWN inside compiles and trains like eager (outputs, gradients, running stats).

Backend: "inductor" (works on CPU here: it needs a C++ compiler); set ESWN_COMPILE_BACKEND to
e.g. "aot_eager" to change it. Known package issues are reported as xfail with the precise
cause (they turn into passes when the proposed fix lands): see each test's docstring.
"""
import copy
import os

import pytest
import torch

import eswn_ops
from eswn_ops import _lib
from eswn_ops.nn import ESWN

BACKEND = os.environ.get("ESWN_COMPILE_BACKEND", "inductor")
pytestmark = pytest.mark.skipif(not hasattr(torch, "compile"), reason="no torch.compile")


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _ops_fn(x, w, b, ptr, perm, xa, xb, pa, pb):
    """Every op on given ptr/perm, and radius_edges; a scalar to differentiate."""
    m, a = eswn_ops.segment_max(x, ptr, perm)
    lm, la = eswn_ops.linear_segment_max(x, w, b, ptr, perm)
    g = eswn_ops.segment_mean_gather(x, ptr, perm)
    s = eswn_ops.segment_softmax(x, ptr, perm)
    ls = eswn_ops.segment_log_softmax(x[:, 0], ptr, None)
    src, dst, dist = eswn_ops.radius_edges(xa, xb, pa, pb, 1.1)
    tot = (m.sin().sum() + (lm * lm).sum() + (g * x).sum() + (s * x).sum() + ls.sum()
           + (dist * dist).sum() + dist.sum())
    # integer outputs feed the result too, so a wrong arg / src / dst changes it
    return tot, a.sum() + la.sum() + src.sum() + 3 * dst.sum() + src.numel()


def _ops_inputs(seed, counts, na, nb, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    E = sum(counts)
    ptr = torch.zeros(len(counts) + 1, dtype=torch.long)
    ptr[1:] = torch.tensor(counts).cumsum(0)
    x = torch.randn(E, 3, generator=g, dtype=dtype).requires_grad_(True)
    w = torch.randn(4, 3, generator=g, dtype=dtype).requires_grad_(True)
    b = torch.randn(4, generator=g, dtype=dtype).requires_grad_(True)
    perm = torch.randperm(E, generator=g)
    xa = torch.randn(sum(na), 2, generator=g, dtype=dtype).requires_grad_(True)
    xb = torch.randn(sum(nb), 2, generator=g, dtype=dtype).requires_grad_(True)
    pa = torch.tensor([0] + list(torch.tensor(na).cumsum(0)))
    pb = torch.tensor([0] + list(torch.tensor(nb).cumsum(0)))
    return x, w, b, ptr, perm, xa, xb, pa, pb


_CASES = [  # different E, S, NA, NB per call: dynamic shapes, including data-dependent E
    (0, [3, 0, 5, 2], [4, 3], [5, 2]),
    (1, [6, 1, 4, 4, 2], [2, 6], [3, 7]),
    (2, [2, 2, 9], [5, 5], [6, 1]),
]


def _check_ops_compiled(fn):
    for seed, counts, na, nb in _CASES:
        args = _ops_inputs(seed, counts, na, nb)
        diff = [args[i] for i in (0, 1, 2, 5, 6)]
        want, want_i = _ops_fn(*args)
        gw = torch.autograd.grad(want, diff)
        got, got_i = fn(*args)
        gg = torch.autograd.grad(got, diff)
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
        assert int(got_i) == int(want_i)
        for u, v in zip(gg, gw):
            torch.testing.assert_close(u, v, rtol=1e-10, atol=1e-10)


def _fullgraph_or_xfail(fn, *args, **kw):
    try:
        return fn(*args, **kw)
    except Exception as exc:  # torch._dynamo.exc.Unsupported / UserError
        msg = str(exc)
        if "_dispatch_has_kernel_for_dispatch_key" in msg:
            pytest.xfail("eswn_ops._lib._has_kernel queries the dispatcher on every call "
                         "(torch._C._dispatch_has_kernel_for_dispatch_key returns a non-Tensor: "
                         "graph break); fix: @torch.compiler.assume_constant_result on "
                         "_has_kernel (or cache the answers at import)")
        if "autograd.grad" in msg:
            pytest.xfail("eswn_ops.nn.functional._Recompute.backward calls torch.autograd.grad, "
                         "which dynamo cannot trace; fix: recompute() calls fn directly (or "
                         "torch.utils.checkpoint non-reentrant) under torch.compile")
        raise


@pytest.mark.skipif(not eswn_ops.compiled_has_cpu(), reason="compiled CPU library not built")
def test_ops_fullgraph_dynamic():
    """All ops in one graph (fullgraph=True, dynamic shapes), outputs and grads == eager."""
    fn = torch.compile(_ops_fn, fullgraph=True, dynamic=True, backend=BACKEND)
    _fullgraph_or_xfail(_check_ops_compiled, fn)


@pytest.mark.skipif(not eswn_ops.compiled_has_cpu(), reason="compiled CPU library not built")
def test_ops_fullgraph_with_kernel_query_cached(monkeypatch):
    """The same with the proposed _lib fix applied (the dispatcher answers are constants):
    shows that nothing else in the op wrappers breaks the graph."""
    orig = _lib._has_kernel
    answers = {(op, k): orig(op, k) for op in _lib.OPS for k in ("CPU", "CUDA")}
    monkeypatch.setattr(_lib, "_has_kernel",
                        torch.compiler.assume_constant_result(lambda op, key: answers[(op, key)]))
    fn = torch.compile(_ops_fn, fullgraph=True, dynamic=True, backend=BACKEND)
    _check_ops_compiled(fn)


@pytest.mark.skipif(not eswn_ops.compiled_has_cpu(), reason="compiled CPU library not built")
def test_compiled_radius_keeps_value_checks():
    """Under compile the Python value checks are off; the kernels still raise on bad values."""
    def f(xa, xb, pa, pb):
        return eswn_ops.radius_edges(xa, xb, pa, pb, 1.0)[2].sum()

    cf = torch.compile(f, dynamic=True, backend=BACKEND)
    xa, xb = torch.randn(4, 2), torch.randn(5, 2)
    pa, pb = torch.tensor([0, 4]), torch.tensor([0, 5])
    torch.testing.assert_close(cf(xa, xb, pa, pb), f(xa, xb, pa, pb))
    bad = xa.clone()
    bad[1, 0] = float("nan")
    with pytest.raises((ValueError, RuntimeError), match="xa"):
        cf(bad, xb, pa, pb)
    with pytest.raises((ValueError, RuntimeError), match="ptr_a"):
        cf(xa, xb, torch.tensor([0, 3, 2, 4]), torch.tensor([0, 1, 2, 5]))


class _Net(torch.nn.Module):
    """A small model with ESWN inside: a feature projection, the matcher, a score head."""

    def __init__(self, memory_efficient, fused="auto"):
        super().__init__()
        self.proj = torch.nn.Linear(24, 24)
        self.eswn = ESWN(24, split=8, layers=2, channels=8, radius=1.2,
                         memory_efficient=memory_efficient, fused=fused)
        self.temp = torch.nn.Parameter(torch.tensor(1.5))

    def forward(self, fa, fb, pa, pb):
        s = self.eswn(self.proj(fa), self.proj(fb), pa, pb).scores * self.temp
        return (s.sin() + s * s).mean()


def _net_inputs(seed, na, nb, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    fa = torch.randn(sum(na), 24, generator=g, dtype=torch.float64)
    fb = torch.randn(sum(nb), 24, generator=g, dtype=torch.float64)
    pa = torch.tensor([0] + list(torch.tensor(na).cumsum(0)))
    pb = torch.tensor([0] + list(torch.tensor(nb).cumsum(0)))
    return tuple(t.to(device) for t in (fa, fb, pa, pb))


_DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                  reason="no CUDA device")),
]


@pytest.mark.parametrize("device", _DEVICES)
@pytest.mark.parametrize("memory_efficient", [True, False], ids=["recompute", "plain"])
def test_eswn_model_compiles_and_trains_like_eager(memory_efficient, device):
    """torch.compile(model) (graph breaks allowed between edge selection and scoring), four SGD
    steps on inputs with different edge counts: losses, every gradient (parameters and input)
    and the BatchNorm running statistics equal eager's. On CUDA the model runs the default
    CUDA path (compiled kernels, the fused Triton weaving layer where it applies)."""
    torch.manual_seed(0)
    eager = _Net(memory_efficient).double().to(device)
    comp_model = copy.deepcopy(eager)
    comp = torch.compile(comp_model, dynamic=True, backend=BACKEND)
    opt_e = torch.optim.SGD(eager.parameters(), lr=0.05)
    opt_c = torch.optim.SGD(comp_model.parameters(), lr=0.05)
    edges = set()
    for step, (na, nb) in enumerate([([7, 9], [9, 9]), ([6, 11], [8, 12]), ([10, 5], [9, 6]),
                                     ([8, 8], [8, 8])]):
        fa, fb, pa, pb = _net_inputs(step, na, nb, device)
        with torch.no_grad():
            edges.add(eager.eswn.select_edges(eager.proj(fa), eager.proj(fb), pa, pb)[0]
                      .num_edges)
        fa.requires_grad_(True)
        le = eager(fa, fb, pa, pb)
        le.backward()
        ga = fa.grad
        fa.grad = None
        lc = comp(fa, fb, pa, pb)
        lc.backward()
        torch.testing.assert_close(lc, le, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(fa.grad, ga, rtol=1e-9, atol=1e-11)
        for (n, pe), pc in zip(eager.named_parameters(), comp_model.parameters()):
            torch.testing.assert_close(pc.grad, pe.grad, rtol=1e-9, atol=1e-11, msg=n)
        opt_e.step()
        opt_c.step()
        opt_e.zero_grad()
        opt_c.zero_grad()
    assert len(edges) >= 3, "the steps should see different edge counts"
    # running statistics: every batch counted once (also with recomputation in backward)
    for (n, be), bc in zip(eager.named_buffers(), comp_model.buffers()):
        torch.testing.assert_close(bc, be, rtol=1e-10, atol=1e-12, msg=n)


@pytest.mark.skipif(not eswn_ops.compiled_has_cpu(), reason="compiled CPU library not built")
@pytest.mark.parametrize("memory_efficient", [True, False], ids=["recompute", "plain"])
def test_score_edges_fullgraph(memory_efficient, monkeypatch):
    """The weaving + output layers on a given EdgeSet trace as one graph. Needs the _lib fix
    (applied here) and, with memory_efficient=True, a recompute() that does not put
    torch.autograd.grad in the graph (xfail until then)."""
    orig = _lib._has_kernel
    answers = {(op, k): orig(op, k) for op in _lib.OPS for k in ("CPU", "CUDA")}
    monkeypatch.setattr(_lib, "_has_kernel",
                        torch.compiler.assume_constant_result(lambda op, key: answers[(op, key)]))
    torch.manual_seed(2)
    m = ESWN(24, split=8, layers=2, channels=8, radius=1.2,
             memory_efficient=memory_efficient).double()
    m2 = copy.deepcopy(m)
    fa, fb, pa, pb = _net_inputs(3, [7, 9], [9, 9])
    fa.requires_grad_(True)
    es, dist, fa_pt, fb_pt = m.select_edges(fa, fb, pa, pb)

    def score(model, es, dist, fa_pt, fb_pt):
        return model.score_edges(es, dist, fa_pt, fb_pt)

    cs = torch.compile(score, fullgraph=True, dynamic=True, backend=BACKEND)
    got = _fullgraph_or_xfail(cs, m2, es, dist, fa_pt, fb_pt)
    want = score(m, es, dist, fa_pt, fb_pt)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    g1 = torch.autograd.grad(want.sin().sum(), [fa, *m.parameters()], retain_graph=True)
    g2 = torch.autograd.grad(got.sin().sum(), [fa, *m2.parameters()])
    for u, v in zip(g2, g1):
        torch.testing.assert_close(u, v, rtol=1e-9, atol=1e-11)


@pytest.mark.skipif(not eswn_ops.triton_available(), reason="triton not available")
@pytest.mark.parametrize("device", _DEVICES)
def test_fused_layer_model_compiles_and_trains_like_eager(device):
    """A compiled model whose weaving layers are the fused Triton layer (which runs eagerly
    between the compiled regions, see eswn_ops.triton.weave._run_fused): losses and every
    gradient equal eager's over steps with different edge counts."""
    torch.manual_seed(0)
    # fused=True: on CPU under the Triton interpreter, on CUDA compiled
    eager = _Net(True, fused=True).double().to(device)
    comp_model = copy.deepcopy(eager)
    comp = torch.compile(comp_model, dynamic=True, backend=BACKEND)
    for step, (na, nb) in enumerate([([7, 9], [9, 9]), ([6, 11], [8, 12])]):
        fa, fb, pa, pb = _net_inputs(step, na, nb, device)
        le = eager(fa, fb, pa, pb)
        le.backward()
        lc = comp(fa, fb, pa, pb)
        lc.backward()
        torch.testing.assert_close(lc, le, rtol=1e-10, atol=1e-12)
        for (n, pe), pc in zip(eager.named_parameters(), comp_model.parameters()):
            torch.testing.assert_close(pc.grad, pe.grad, rtol=1e-9, atol=1e-11, msg=n)
        eager.zero_grad()
        comp_model.zero_grad()
    for (n, be), bc in zip(eager.named_buffers(), comp_model.buffers()):
        torch.testing.assert_close(bc, be, rtol=1e-10, atol=1e-12, msg=n)
