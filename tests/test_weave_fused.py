"""The fused Triton feature-weaving layer (eswn_ops.triton.weave) against the unfused
composition of eswn_ops.nn (values, every gradient, running statistics), determinism, E = 0,
and a whole ESWN forward/backward routed through it.

CUDA tensors when CUDA is available, else CPU tensors under the Triton interpreter
(TRITON_INTERPRET=1, set by conftest.py before triton is imported). Sizes are small.
"""
import copy
import functools
import os

import pytest
import torch

pytest.importorskip("triton")

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
if not (INTERPRET or torch.cuda.is_available()):
    pytest.skip("needs CUDA or TRITON_INTERPRET=1", allow_module_level=True)

from eswn_ops.edge_set import EdgeSet  # noqa: E402
from eswn_ops.nn.eswn import ESWN, WeaveLayer  # noqa: E402
from eswn_ops.nn.functional import EswnOps, Stream, batch_norm, cross, weave_stream  # noqa: E402
from eswn_ops.triton import weave as W  # noqa: E402

DEV = torch.device("cpu") if INTERPRET else torch.device("cuda")
_real_fallback = W._fallback


def tol(dtype):
    # fp32: the fused kernels sum in another order than torch (per-program partials), so long
    # reductions (BN statistics, weight gradients) differ by a few 1e-5
    return dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)


@pytest.fixture(autouse=True)
def _small_programs():
    """Few nodes per program so that multi-node programs and many partials are exercised."""
    old = dict(W.CONFIG)
    W.CONFIG.update(fwd_programs=5, b1_programs=4, b2_programs=3, node_programs=4)
    fallback = W._fallback

    def no_fallback(*a, **k):  # the tests below must run the fused path
        raise AssertionError("weave_layer fell back to the unfused composition")

    W._fallback = no_fallback
    yield
    W._fallback = fallback
    W.CONFIG.clear()
    W.CONFIG.update(old)


def random_graph(seed, dtype, B=2, N=7, M=6, D=4, p=0.45):
    """A batch of B pairs with random edges; A-node 0 and the last B-node have no edge."""
    g = torch.Generator().manual_seed(seed)
    ptr_a = torch.arange(B + 1) * N
    ptr_b = torch.arange(B + 1) * M
    src, dst = [], []
    for b in range(B):
        for n in range(N):
            for m in range(M):
                gn, gm = b * N + n, b * M + m
                if gn == 0 or gm == B * M - 1:
                    continue
                if torch.rand((), generator=g) < p:
                    src.append(gn)
                    dst.append(gm)
    es = EdgeSet.from_coo(torch.tensor(src), torch.tensor(dst), ptr_a, ptr_b).to(DEV)
    E = es.num_edges
    fa = torch.randn(B * N, D, generator=g, dtype=dtype).to(DEV)
    fb = torch.randn(B * M, D, generator=g, dtype=dtype).to(DEV)
    dist = torch.rand(E, generator=g, dtype=dtype).to(DEV)
    return es, fa, fb, dist, g


def reference_layer(state, es, layer, params, first, mode, update_stats=True):
    """eswn_ops.nn.eswn's ``first`` / ``later`` + ``run_layer`` (unfused)."""
    w1, b1, w2, b2, bnaw, bnab, bnbw, bnbb, pw = params
    sa = Stream(es.row_ptr, None, es.src, es.num_a)
    sb = Stream(es.col_ptr, es.col_perm, es.dst, es.num_b)
    if first:
        fa, fb, dist = state
        a, b, d = fa.index_select(0, es.src), fb.index_select(0, es.dst), dist[:, None]
        zA, zB = torch.cat([a, d, b], 1), torch.cat([b, d, a], 1)
    else:
        zA, zB = cross(state[0], state[1], sa, sb, mode, EswnOps)
    gA = weave_stream(zA, sa, w1, b1, w2, b2, layer.bn_a, bnaw, bnab, pw, EswnOps, update_stats)
    gB = weave_stream(zB, sb, w1, b1, w2, b2, layer.bn_b, bnbw, bnbb, pw, EswnOps, update_stats)
    return gA, gB


def make_layer(first, D, C, dtype, seed, cmid=None, cout=None):
    """A layer on D-wide point features (first) or C-wide edge states; phi1 / phi2 C wide
    unless cmid / cout say otherwise."""
    torch.manual_seed(seed)
    layer = WeaveLayer(2 * D + 1 if first else 2 * C, cmid or C, cout or C).to(dtype)
    with torch.no_grad():
        for bn in (layer.bn_a, layer.bn_b):
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.uniform_(-0.3, 0.3)
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
        layer.act.weight.fill_(0.2)
    return layer.to(DEV)


def run_both(first, mode, dtype, train=True, update_stats=True, momentum=0.1, seed=0, C=8,
             **graph):
    es, fa, fb, dist, g = random_graph(seed, dtype, **graph)
    D = fa.shape[1]
    E = es.num_edges
    if first:
        state0 = [fa, fb, dist]
    else:
        state0 = [torch.randn(E, C, generator=g, dtype=dtype).to(DEV) for _ in range(2)]
    wA = torch.randn(E, C, generator=g, dtype=dtype).to(DEV)
    wB = torch.randn(E, C, generator=g, dtype=dtype).to(DEV)
    base = make_layer(first, D, C, dtype, seed)
    for bn in (base.bn_a, base.bn_b):
        bn.momentum = momentum
    base.train(train)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    results = []
    for fused in (False, True):
        layer = copy.deepcopy(base)
        state = [t.clone().requires_grad_(True) for t in state0]
        params = layer.tensors()
        if fused:
            gA, gB = W.weave_layer(state, idx, params, layer.bn_a, layer.bn_b, first, mode,
                                   update_stats)
        else:
            gA, gB = reference_layer(state, es, layer, params, first, mode, update_stats)
        ((gA * wA).sum() + (gB * wB).sum()).backward()
        bufs = [b.clone() for bn in (layer.bn_a, layer.bn_b)
                for b in (bn.running_mean, bn.running_var, bn.num_batches_tracked)]
        results.append(dict(out=[gA.detach(), gB.detach()], dstate=[t.grad for t in state],
                            dparams=[p.grad for p in params], bufs=bufs))
    return results


def assert_same(ref, got, dtype):
    t = tol(dtype)
    names = ["gA", "gB"]
    for n, a, b in zip(names, ref["out"], got["out"]):
        torch.testing.assert_close(b, a, **t, msg=lambda m: f"{n}: {m}")
    for i, (a, b) in enumerate(zip(ref["dstate"], got["dstate"])):
        assert b is not None, f"state grad {i} missing"
        torch.testing.assert_close(b, a, **t, msg=lambda m: f"d state[{i}]: {m}")
    pn = ["W1", "b1", "W2", "b2", "bnA_w", "bnA_b", "bnB_w", "bnB_b", "prelu_w"]
    for n, a, b in zip(pn, ref["dparams"], got["dparams"]):
        assert b is not None, f"grad of {n} missing"
        torch.testing.assert_close(b, a, **t, msg=lambda m: f"d {n}: {m}")
    for i, (a, b) in enumerate(zip(ref["bufs"], got["bufs"])):
        torch.testing.assert_close(b, a, **t, msg=lambda m: f"running buffer {i}: {m}")


CASES = [(True, "mean"), (False, "mean"), (False, "transpose")]
CASE_IDS = ["first", "mean", "transpose"]


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("first,mode", CASES, ids=CASE_IDS)
def test_layer_matches_unfused_fp32(first, mode, train):
    ref, got = run_both(first, mode, torch.float32, train=train)
    assert_same(ref, got, torch.float32)


@pytest.mark.parametrize("first,mode", CASES, ids=CASE_IDS)
def test_layer_matches_unfused_fp64(first, mode):
    ref, got = run_both(first, mode, torch.float64, seed=3)
    assert_same(ref, got, torch.float64)


def test_momentum_none_and_no_update():
    ref, got = run_both(False, "mean", torch.float64, momentum=None, seed=5)
    assert_same(ref, got, torch.float64)
    ref, got = run_both(True, "mean", torch.float32, update_stats=False, seed=6)
    assert_same(ref, got, torch.float32)


def test_deterministic_and_grouping_invariant():
    def once():
        return run_both(False, "mean", torch.float32, seed=7)[1]

    a, b = once(), once()
    flat = lambda r: r["out"] + r["dstate"] + r["dparams"] + r["bufs"]  # noqa: E731
    for x, y in zip(flat(a), flat(b)):
        assert torch.equal(x, y)
    # a different grouping of nodes into programs changes only the rounding
    W.CONFIG.update(fwd_programs=1, b1_programs=64, b2_programs=1, node_programs=64)
    c = once()
    for x, y in zip(flat(a), flat(c)):
        torch.testing.assert_close(y, x, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("first,mode", [(True, "mean"), (False, "transpose")],
                         ids=["first", "transpose"])
def test_segments_longer_than_a_tile(first, mode):
    """Segments spanning several BLOCK_R-row tiles (argmax and BN-statistics merging across
    tiles). Under the interpreter the tile is shrunk to 4 rows; compiled tl.dot needs >= 16
    rows, so on CUDA the graph is made dense instead."""
    if INTERPRET:
        W.CONFIG["block_r"] = 4
        graph = dict(N=6, M=5, p=0.9)
    else:
        graph = dict(N=40, M=36, p=0.9)
    ref, got = run_both(first, mode, torch.float32, seed=9, **graph)
    assert_same(ref, got, torch.float32)


@pytest.mark.parametrize("first", [True, False])
def test_no_edges(first):
    layer = make_layer(first, 4, 8, torch.float32, 0)
    es = EdgeSet.from_coo(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long),
                          torch.tensor([0, 3]), torch.tensor([0, 2])).to(DEV)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    if first:
        state = [torch.randn(3, 4, device=DEV, requires_grad=True),
                 torch.randn(2, 4, device=DEV, requires_grad=True),
                 torch.zeros(0, device=DEV, requires_grad=True)]
    else:
        state = [torch.zeros(0, 8, device=DEV, requires_grad=True) for _ in range(2)]
    gA, gB = W.weave_layer(state, idx, layer.tensors(), layer.bn_a, layer.bn_b, first, "mean")
    assert gA.shape == (0, 8) and gB.shape == (0, 8)
    (gA.sum() + gB.sum()).backward()


@pytest.mark.parametrize("mode", ["mean", "transpose"])
def test_whole_eswn_through_fused_layers(mode):
    """ESWN.forward (unfused, memory-efficient recompute) == the same weights with every
    weaving layer replaced by weave_layer: scores, gradients of the features and of every
    parameter, running statistics."""
    torch.manual_seed(11)
    C, B, N = 10, 2, 7
    ref = ESWN(C, split=4, layers=2, channels=8, radius=1.2, cross=mode).to(DEV)
    fused = copy.deepcopy(ref)
    fa = torch.randn(B, N, C, device=DEV)
    fb = torch.randn(B, N - 1, C, device=DEV)

    res = []
    for k, model in enumerate((ref, fused)):
        xa = fa.clone().requires_grad_(True)
        xb = fb.clone().requires_grad_(True)
        if k == 0:
            scores = model(xa, xb).scores
        else:
            from eswn_ops.edge_set import pad_to_flat

            a, pa = pad_to_flat(xa)
            b, pb = pad_to_flat(xb)
            es, dist, fa_pt, fb_pt = model.select_edges(a, b, pa, pb)
            idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
            state = (fa_pt, fb_pt, dist)
            for i, layer in enumerate(model.layers):
                state = W.weave_layer(state, idx, layer.tensors(), layer.bn_a, layer.bn_b,
                                      i == 0, mode)
            gA, gB = state
            o = model.out
            sA = batch_norm(o.linear(gA), o.bn_a, o.bn_a.weight, o.bn_a.bias, True)
            sB = batch_norm(o.linear(gB), o.bn_b, o.bn_b.weight, o.bn_b.bias, True)
            scores = ((sA + sB) * 0.5)[:, 0]
        wts = torch.linspace(-1, 1, scores.numel(), device=DEV)
        (scores * wts).sum().backward()
        res.append((scores.detach(), xa.grad, xb.grad,
                    [p.grad for p in model.parameters()], [b.clone() for b in model.buffers()]))
    (s0, a0, b0, p0, q0), (s1, a1, b1, p1, q1) = res
    assert s0.numel() > 0
    t = dict(rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(s1, s0, **t)
    torch.testing.assert_close(a1, a0, **t)
    torch.testing.assert_close(b1, b0, **t)
    for x, y in zip(p0, p1):
        torch.testing.assert_close(y, x, **t)
    for x, y in zip(q0, q1):
        torch.testing.assert_close(y, x, **t)


def test_mean_src_falls_back(monkeypatch):
    monkeypatch.setattr(W, "_fallback", _real_fallback)
    es, fa, fb, dist, g = random_graph(1, torch.float64)
    layer = make_layer(False, 4, 8, torch.float64, 1)
    ref_layer = copy.deepcopy(layer)
    E = es.num_edges
    st = [torch.randn(E, 8, generator=g, dtype=torch.float64).to(DEV) for _ in range(2)]
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    got = W.weave_layer(st, idx, layer.tensors(), layer.bn_a, layer.bn_b, False, "mean_src")
    ref = reference_layer(st, es, ref_layer, ref_layer.tensors(), False, "mean_src")
    for a, b in zip(ref, got):
        torch.testing.assert_close(b, a)


def test_supported():
    assert W.supported("mean", DEV, torch.float32)
    assert W.supported("transpose", DEV, torch.float64)
    assert not W.supported("mean_src", DEV, torch.float32)
    assert not W.supported("mean", DEV, torch.float16)


@pytest.mark.parametrize("first,mode", CASES, ids=CASE_IDS)
def test_per_kernel_warps(first, mode):
    """Each kernel's warp count is its own (CONFIG fwd/b1/b2/node_warps): values and gradients
    do not depend on it (on CUDA the kernels compile for each; the interpreter ignores it)."""
    W.CONFIG.update(fwd_warps=1, b1_warps=2, b2_warps=2, node_warps=1)
    ref, got = run_both(first, mode, torch.float32, seed=11)
    assert_same(ref, got, torch.float32)


@pytest.mark.parametrize("first,mode", CASES, ids=CASE_IDS)
def test_nodes_per_step(first, mode):
    """Several nodes per step (CONFIG fwd/b1/b2_nodes): G segments loaded as one tile, with
    segments of different lengths in one group (a 4-row tile under the interpreter, so that
    some segments take several steps while others are done), nodes per program rounded up to
    a multiple of G, and the last group of a stream partly past its end."""
    W.CONFIG.update(fwd_nodes=2, b1_nodes=4, b2_nodes=2)
    if INTERPRET:
        W.CONFIG["block_r"] = 4
    ref, got = run_both(first, mode, torch.float32, seed=13, N=9, M=7, p=0.6)
    assert_same(ref, got, torch.float32)
    ref, got = run_both(first, mode, torch.float64, seed=14, N=9, M=7, p=0.6)
    assert_same(ref, got, torch.float64)


@pytest.mark.parametrize("nodes", [1, 2])
@pytest.mark.parametrize("first,mode", CASES, ids=CASE_IDS)
def test_b2_stacked_products(first, mode, nodes):
    """CONFIG b2_stack = 1 (seg_b2 takes phi1's and phi2's products as one stacked product
    each): the unfused layer's values and gradients, in fp32 and fp64, at one and two nodes a
    step; and the same gradients as the unstacked kernel up to rounding."""
    W.CONFIG.update(b2_nodes=nodes)
    if INTERPRET:
        W.CONFIG["block_r"] = 4
    base = run_both(first, mode, torch.float32, seed=15, N=9, M=7, p=0.6)[1]
    W.CONFIG["b2_stack"] = 1
    ref, got = run_both(first, mode, torch.float32, seed=15, N=9, M=7, p=0.6)
    assert_same(ref, got, torch.float32)
    assert_same(base, got, torch.float32)
    ref, got = run_both(first, mode, torch.float64, seed=16, N=9, M=7, p=0.6)
    assert_same(ref, got, torch.float64)


@pytest.mark.parametrize("cmid,cout", [(8, 24), (24, 8)])
def test_b2_stack_with_unequal_widths(cmid, cout, monkeypatch):
    """phi1 and phi2 of different widths: their blocks differ, where seg_b2 cannot stack
    [dv | dy1]; with b2_stack = 1 it takes them apart and still matches the unfused layer."""
    # run_both builds its layer through make_layer (a later layer's state is cout wide)
    monkeypatch.setitem(globals(), "make_layer",
                        functools.partial(make_layer, cmid=cmid, cout=cout))
    W.CONFIG["b2_stack"] = 1
    for first, mode in CASES:
        ref, got = run_both(first, mode, torch.float32, C=cout, seed=17)
        assert_same(ref, got, torch.float32)


@pytest.mark.parametrize("P,N", [(1, 1), (64, 65), (128, 3), (129, 64), (300, 130)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sum_rows_matches_torch_and_repeats(P, N, dtype, monkeypatch):
    """The weight-gradient reduction (two launches past _SUM_CHUNK rows: chunk sums, then
    their sum) equals the column sums, and is bitwise identical run to run."""
    g = torch.Generator().manual_seed(P * 1000 + N)
    part = torch.randn(P, N, generator=g, dtype=dtype).to(DEV)
    keep = part.clone()
    for chunk in (128, 16):
        monkeypatch.setattr(W, "_SUM_CHUNK", chunk)
        got = W._sum_rows(part, P, N, dtype)
        torch.testing.assert_close(got, part.sum(0), **tol(dtype))
        assert torch.equal(got, W._sum_rows(part, P, N, dtype))
    assert torch.equal(part, keep)


@pytest.mark.parametrize("first,mode", CASES, ids=CASE_IDS)
def test_chunked_weight_sums(first, mode, monkeypatch):
    """The layer with the weight partials summed in chunks of 4 rows (the two-launch path that
    the benchmark size takes: 4096 partials in chunks of 128)."""
    monkeypatch.setattr(W, "_SUM_CHUNK", 4)
    ref, got = run_both(first, mode, torch.float64, seed=17)
    assert_same(ref, got, torch.float64)


def test_dot_precision_setting(monkeypatch):
    from eswn_ops.triton import _weave_kernels as K

    for v in ("tf32x3", "ieee"):
        monkeypatch.setenv("ESWN_FUSED_DOT", v)
        assert K._dot_precision() == v
    monkeypatch.setenv("ESWN_FUSED_DOT", "tf32")
    with pytest.raises(ValueError, match="ESWN_FUSED_DOT"):
        K._dot_precision()


def test_config_from_json(tmp_path, monkeypatch):
    assert W.config_from_json('{"fwd_warps": 1, "b2_programs": 256}') == dict(
        fwd_warps=1, b2_programs=256)
    assert W.config_from_json('{"b2_stack": 0}') == {"b2_stack": 0}
    f = tmp_path / "best.json"
    f.write_text('{"block_r": 32}')
    assert W.config_from_json(str(f)) == {"block_r": 32}
    bad = ['{"seg_warps": 4}', '{"fwd_warps": 3}', '{"fwd_warps": 32}', '{"block_r": 0}',
           '{"b1_programs": 1.5}', '{"b1_programs": true}', '[1, 2]', '{"fwd_warps": ',
           '{"fwd_nodes": 3}', '{"b2_nodes": 128}', '{"b2_stack": 2}', '{"b2_stack": true}',
           str(tmp_path / "missing.json")]
    for text in bad:
        with pytest.raises(ValueError, match="ESWN_FUSED_CONFIG"):
            W.config_from_json(text)
    # the import-time override (the autouse fixture restores CONFIG afterwards)
    monkeypatch.setenv("ESWN_FUSED_CONFIG", str(f))
    W._config_from_env()
    assert W.CONFIG["block_r"] == 32
