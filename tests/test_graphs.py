"""ESWN(cuda_graphs=True): the CUDA-graph replay of the fused weaving stack
(eswn_ops.nn.graphs).

On CPU (Triton interpreter, TRITON_INTERPRET=1 from conftest.py):
  * padding invariance of the fused layers, the property the graphs rely on: the stack run on
    inputs padded to a bucket (NaN in the padded input and gradient rows) equals the unpadded
    run bit for bit on the first E rows (outputs, input and parameter gradients, running
    statistics);
  * the graph machinery itself in its emulated mode (GraphCache(emulate=True): capture
    records the bodies, "replay" re-runs them on the same static buffers), against eager ESWN.
With CUDA the same ESWN tests run on real CUDA graphs (ids contain "cuda"); the emulated
variants skip there (the fused layer needs the interpreter on CPU).
"""
import copy
import os
import pickle
import warnings

import pytest
import torch

pytest.importorskip("triton")
# NaN / garbage in padded rows goes through the interpreter's numpy elementwise ops
pytestmark = pytest.mark.filterwarnings("ignore:.*encountered in:RuntimeWarning")

from eswn_ops.nn import ESWN  # noqa: E402
from eswn_ops.nn import graphs as G  # noqa: E402
from eswn_ops.nn.eswn import WeaveLayer  # noqa: E402
from eswn_ops.triton import weave as W  # noqa: E402

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
HAS_CUDA = torch.cuda.is_available()
NEED_INTERP = pytest.mark.skipif(not INTERPRET, reason="the fused layer runs on CPU only under "
                                 "the Triton interpreter (TRITON_INTERPRET=1)")
NEED_CUDA = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device")
BACKENDS = [pytest.param("emulated", marks=NEED_INTERP, id="emulated-cpu"),
            pytest.param("cuda", marks=NEED_CUDA, id="cuda")]
# padding-invariance device: the interpreter on CPU, or CUDA where it is available
PAD_DEVICES = [pytest.param("cpu", marks=NEED_INTERP, id="interp-cpu"),
               pytest.param("cuda", marks=NEED_CUDA, id="cuda")]


@pytest.fixture(autouse=True)
def _small_programs(monkeypatch):
    """Few nodes per program (multi-node programs, several partials) and no silent fallback
    of the fused layer to the composition."""
    old = dict(W.CONFIG)
    W.CONFIG.update(fwd_programs=5, b1_programs=4, b2_programs=3, node_programs=4)

    def no_fallback(*a, **k):
        raise AssertionError("weave_layer fell back to the unfused composition")

    monkeypatch.setattr(W, "_fallback", no_fallback)
    yield
    W.CONFIG.clear()
    W.CONFIG.update(old)


# ------------------------------------------------------------------ helpers
def _graph(dev, B, N, M, p, seed, dtype=torch.float32, D=4):
    """Random edges per pair (A-node 0 and the last B-node without edges), features, dist."""
    from eswn_ops.edge_set import EdgeSet

    g = torch.Generator().manual_seed(seed)
    src, dst = [], []
    for b in range(B):
        for n in range(N):
            for m in range(M):
                if (b, n) == (0, 0) or (b, m) == (B - 1, M - 1):
                    continue
                if torch.rand((), generator=g) < p:
                    src.append(b * N + n)
                    dst.append(b * M + m)
    es = EdgeSet.from_coo(torch.tensor(src), torch.tensor(dst), torch.arange(B + 1) * N,
                          torch.arange(B + 1) * M).to(dev)
    fa = torch.randn(B * N, D, generator=g, dtype=dtype).to(dev)
    fb = torch.randn(B * M, D, generator=g, dtype=dtype).to(dev)
    dist = torch.rand(es.num_edges, generator=g, dtype=dtype).to(dev)
    return es, fa, fb, dist, g


def _layers(D, C, L, dev, seed, dtype=torch.float32):
    torch.manual_seed(seed)
    mods = torch.nn.ModuleList([WeaveLayer(2 * D + 1 if i == 0 else 2 * C, C, C)
                                for i in range(L)])
    with torch.no_grad():
        for layer in mods:
            for bn in (layer.bn_a, layer.bn_b):
                bn.weight.uniform_(0.5, 1.5)
                bn.bias.uniform_(-0.3, 0.3)
                bn.running_mean.uniform_(-0.5, 0.5)
                bn.running_var.uniform_(0.5, 2.0)
    return mods.to(dtype).to(dev)


def _pad_rows(t, Eb, fill):
    out = torch.full((Eb,) + tuple(t.shape[1:]), fill, dtype=t.dtype, device=t.device)
    out[: t.shape[0]] = t
    return out


def _run_stack(state, idx, layers, cross, wA, wB, Eb=None):
    """weave_stack + backward of sum(gA wA + gB wB); with Eb the inputs are padded through
    StaticInputs (the graphs' own buffers), with NaN in the padded dist and gradient rows."""
    fa, fb, dist = state
    E = dist.shape[0]
    if Eb is not None:
        st = G.StaticInputs(fa.shape[0], fb.shape[0], fa.shape[1], Eb, fa.dtype, fa.device)
        st.load(state, idx)
        fa, fb, dist = st.fa.clone(), st.fb.clone(), st.dist.clone()
        dist[E:] = float("nan")  # must not reach any real row
        idx = st.idx
        wA, wB = _pad_rows(wA, Eb, float("nan")), _pad_rows(wB, Eb, float("nan"))
    leaves = [t.detach().clone().requires_grad_(True) for t in (fa, fb, dist)]
    gA, gB = G.weave_stack(leaves, idx, layers, cross)
    assert gA.shape[0] == (E if Eb is None else Eb)
    torch.autograd.backward([gA, gB], [wA, wB])
    return ([gA[:E].detach(), gB[:E].detach(), leaves[0].grad, leaves[1].grad,
             leaves[2].grad[:E]] + [p.grad for p in layers.parameters()]
            + [b.clone() for b in layers.buffers()])


# ------------------------------------------------------------------ padding (CPU testable)
def test_bucket_edges():
    assert G.bucket_edges(262141) == 262144
    assert G.bucket_edges(262145) == 294912
    prev = 0
    for E in list(range(1, 700)) + [10 ** 5 + 7, 262141, 2 ** 20 + 1, 4194303]:
        Eb = G.bucket_edges(E)
        assert Eb >= E and Eb % 16 == 0 and Eb >= prev
        assert G.bucket_edges(Eb) == Eb
        if E >= 128:
            assert Eb - E < E / 8
        prev = Eb


def test_static_inputs_layout():
    """Padded rows lie in no segment, src = dst = 0, dist = 0, col_perm = identity; restored
    exactly when a later load has fewer edges."""
    es, fa, fb, dist, _ = _graph("cpu", 2, 5, 4, 0.6, 1)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    E = es.num_edges
    st = G.StaticInputs(fa.shape[0], fb.shape[0], fa.shape[1], E + 20, fa.dtype, "cpu")
    es2, fa2, fb2, dist2, _ = _graph("cpu", 2, 5, 4, 0.3, 2)
    assert es2.num_edges < E
    for e, f_a, f_b, d in ((es, fa, fb, dist), (es2, fa2, fb2, dist2)):
        k = e.num_edges
        st.load((f_a, f_b, d), (e.src, e.dst, e.row_ptr, e.col_ptr, e.col_perm))
        assert torch.equal(st.src[:k], e.src) and torch.equal(st.dst[:k], e.dst)
        assert torch.equal(st.col_perm[:k], e.col_perm)
        assert torch.equal(st.row_ptr, e.row_ptr) and torch.equal(st.col_ptr, e.col_ptr)
        assert int(st.row_ptr[-1]) == k and int(st.col_ptr[-1]) == k
        assert torch.equal(st.dist[:k], d) and torch.equal(st.fa, f_a)
        assert not st.src[k:].any() and not st.dst[k:].any() and not st.dist[k:].any()
        assert torch.equal(st.col_perm[k:], torch.arange(k, E + 20))
    assert idx[0].numel() == E
    with pytest.raises(ValueError, match="do not fit"):
        st.load((fa, fb, torch.zeros(E + 21)), (torch.zeros(E + 21, dtype=torch.long),) * 5)


def _assert_same(ref, got, exact, tol=1e-5):
    for i, (a, b) in enumerate(zip(ref, got)):
        assert b is not None, f"item {i} missing"
        if exact:
            assert torch.equal(a, b), f"item {i} differs: {(a - b).abs().max()}"
        else:
            torch.testing.assert_close(b, a, rtol=tol, atol=tol, msg=lambda m: f"{i}: {m}")


@pytest.mark.parametrize("dev", PAD_DEVICES)
def test_padding_invariance_stack(dev):
    """weave_stack (first + cross-mean layer, both streams, BN in training mode) on inputs
    padded to Eb > E with NaN in every padded input / gradient row == the unpadded run:
    outputs, gradients of fa_pt / fb_pt / dist and of every parameter, running statistics
    (bit for bit under the interpreter)."""
    big = dev == "cuda"
    es, fa, fb, dist, g = _graph(dev, 2, 20 if big else 4, 18 if big else 4, 0.9 if big else 0.6,
                                 3)
    E, C = es.num_edges, 8
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    wA = torch.randn(E, C, generator=g).to(dev)
    wB = torch.randn(E, C, generator=g).to(dev)
    base = _layers(fa.shape[1], C, 2, dev, 0)
    ref = _run_stack((fa, fb, dist), idx, copy.deepcopy(base), "mean", wA, wB)
    got = _run_stack((fa, fb, dist), idx, copy.deepcopy(base), "mean", wA, wB,
                     Eb=G.bucket_edges(E) + 16)
    assert all(torch.isfinite(t.float()).all() for t in got)
    _assert_same(ref, got, exact=INTERPRET)


@pytest.mark.parametrize("dev", PAD_DEVICES)
def test_padding_invariance_transpose_layer(dev):
    """The same for one cross="transpose" layer (its elementwise fin_transpose kernel walks
    the padded rows too)."""
    es, fa, fb, dist, g = _graph(dev, 2, 4, 4, 0.6, 4)
    E, C = es.num_edges, 8
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    gA0 = torch.randn(E, C, generator=g).to(dev)
    gB0 = torch.randn(E, C, generator=g).to(dev)
    wA = torch.randn(E, C, generator=g).to(dev)
    wB = torch.randn(E, C, generator=g).to(dev)
    layer = _layers(4, C, 2, dev, 1)[1]  # a later layer: input 2C
    for train in (True,):
        res = []
        for Eb in (None, E + 37):
            mod = copy.deepcopy(layer).train(train)
            st = [gA0, gB0]
            ix = idx
            if Eb is not None:
                stt = G.StaticInputs(fa.shape[0], fb.shape[0], fa.shape[1], Eb, fa.dtype, dev)
                stt.load((fa, fb, dist), idx)
                ix = stt.idx
                st = [_pad_rows(t, Eb, float("nan")) for t in st]
            leaves = [t.clone().requires_grad_(True) for t in st]
            oa, ob = W.weave_layer(leaves, ix, mod.tensors(), mod.bn_a, mod.bn_b, False,
                                   "transpose")
            wa, wb = wA, wB
            if Eb is not None:
                wa, wb = _pad_rows(wA, Eb, float("nan")), _pad_rows(wB, Eb, float("nan"))
            torch.autograd.backward([oa, ob], [wa, wb])
            res.append([oa[:E].detach(), ob[:E].detach(), leaves[0].grad[:E],
                        leaves[1].grad[:E]] + [p.grad for p in mod.parameters()]
                       + [b.clone() for b in mod.buffers()])
        _assert_same(res[0], res[1], exact=INTERPRET)


# ------------------------------------------------------------------ the graphed ESWN
C_IN = 10


def _device(backend):
    return torch.device("cuda") if backend == "cuda" else torch.device("cpu")


def _pair_models(backend, layers=1, cross="mean", seed=0):
    """(eager, graphed) ESWN with the same weights (perturbed BN affine parameters). Under the
    interpreter one program per stream (~25 % faster there; the padding tests above keep
    several programs)."""
    if backend == "emulated":
        W.CONFIG.update(fwd_programs=1, b1_programs=1, b2_programs=1, node_programs=1)
    dev = _device(backend)
    torch.manual_seed(seed)
    kw = dict(split=4, layers=layers, channels=8, radius=1e-6, cross=cross, fused=True)
    eager = ESWN(C_IN, **kw)
    with torch.no_grad():
        for m in eager.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    graphed = ESWN(C_IN, cuda_graphs=True, **kw)
    graphed.load_state_dict(eager.state_dict())
    graphed.graph_cache = G.GraphCache(emulate=backend == "emulated")
    return eager.to(dev), graphed.to(dev)


def _sizes(backend):
    # CUDA: ~13 edges per node at E = 600 of 1056 pairs, some segments longer than one
    # 16-row tile; CPU: tiny (the interpreter is slow)
    return (2, 24, 22) if backend == "cuda" else (1, 5, 4)


def _inputs(backend, E, seed):
    """Flat features and exactly E edges given as extra_edges (radius 1e-6 selects none)."""
    B, N, M = _sizes(backend)
    dev = _device(backend)
    g = torch.Generator().manual_seed(seed)
    fa = torch.randn(B * N, C_IN, generator=g)
    fb = torch.randn(B * M, C_IN, generator=g)
    pairs = torch.stack(torch.meshgrid(torch.arange(N), torch.arange(M), indexing="ij"),
                        -1).reshape(-1, 2)
    allp = torch.cat([pairs + torch.tensor([k * N, k * M]) for k in range(B)])
    sel = allp[torch.randperm(allp.shape[0], generator=g)[:E]]
    pa = torch.arange(B + 1) * N
    pb = torch.arange(B + 1) * M
    return [t.to(dev) for t in (fa, fb, pa, pb, sel[:, 0].contiguous(), sel[:, 1].contiguous())]


def _loss(scores):
    w = torch.linspace(-1, 1, scores.numel(), device=scores.device)
    return (scores * w).sum() + 0.5 * scores.square().sum()


def _forward(model, inp):
    fa, fb, pa, pb, s, d = inp
    xa = fa.clone().requires_grad_(True)
    xb = fb.clone().requires_grad_(True)
    out = model(xa, xb, pa, pb, extra_edges=(s, d))
    return out, xa, xb


def _snapshot(model, out, xa, xb):
    return ([out.scores.detach().clone(), xa.grad.clone(), xb.grad.clone()]
            + [p.grad.clone() for p in model.parameters()]
            + [b.clone() for b in model.buffers()])


def _close(ref, got, backend, tol=1e-5):
    _assert_same(ref, got, exact=backend == "emulated", tol=tol)


@pytest.mark.parametrize("backend", BACKENDS)
def test_graphed_training_steps_match_eager(backend, monkeypatch):
    """Three SGD steps: one edge count of one bucket, then two of another (captured, then
    replayed), the third step accumulating onto the second's gradients (the .grad tensors
    must not alias the graph's gradient buffer): scores, feature and parameter gradients and
    running statistics equal eager mode at every step."""
    if backend == "emulated":
        monkeypatch.setattr(G, "WARMUP_ITERS", 0)
    Es = (19, 10, 14) if backend == "emulated" else (900, 600, 640)
    assert G.bucket_edges(Es[0]) != G.bucket_edges(Es[1]) == G.bucket_edges(Es[2])
    eager, graphed = _pair_models(backend, layers=1 if backend == "emulated" else 3)
    opts = [torch.optim.SGD(m.parameters(), lr=0.05) for m in (eager, graphed)]
    for step, E in enumerate(Es):
        inp = _inputs(backend, E, seed=10 + step)
        snaps = []
        for model, opt in zip((eager, graphed), opts):
            out, xa, xb = _forward(model, inp)
            assert out.edges.num_edges == E
            _loss(out.scores).backward()
            snaps.append(_snapshot(model, out, xa, xb))
            opt.step()
            if step != 1:  # step 3 accumulates onto step 2's gradients
                opt.zero_grad(set_to_none=True)
        # On the card the graphed model runs on the padded bucket: cuBLAS and the fused
        # kernels see other shapes and sum in another order, and each SGD step carries those
        # fp32 roundings into the next step's weights (H100, 2026-12-21: one of 480 feature
        # gradients off by 1.8e-5 relative after three steps), so 1e-4 there.
        _close(snaps[0], snaps[1], backend, tol=1e-4 if backend == "cuda" else 1e-5)
    st = graphed.graph_cache.stats
    assert st.get("captures") == 2 and st.get("replays") == 3, st
    assert graphed.graph_cache.num_sets == 2
    if backend == "cuda":
        sets = [s for v in graphed.graph_cache._buckets.values() for s in v]
        assert all(len(s._graphs) == 2 for s in sets)  # real forward + backward graphs


@pytest.mark.parametrize("backend", BACKENDS)
def test_pending_backward_double_forward(backend, monkeypatch):
    """Two forwards of one bucket before their joint backward: the second gets its own graph
    set (the first one's activations stay intact); a third, with both sets pending, runs
    eagerly (warned once); all three match eager mode. Then backward(retain_graph=True), a
    forward reusing that set and a second backward of the retained graph: its activations
    were overwritten, so it must raise."""
    monkeypatch.setattr(G, "WARMUP_ITERS", 0 if backend == "emulated" else G.WARMUP_ITERS)
    Es = (10, 12, 15) if backend == "emulated" else (600, 610, 630)
    assert len({G.bucket_edges(E) for E in Es}) == 1
    eager, graphed = _pair_models(backend, seed=1)
    inps = [_inputs(backend, E, seed=20 + k) for k, E in enumerate(Es)]
    snaps = []
    for model in (eager, graphed):
        outs = []
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            for inp in inps:
                outs.append(_forward(model, inp))
        if model is graphed:
            assert any("await their backward" in str(w.message) for w in rec)
        sum(_loss(o.scores) for o, _, _ in outs).backward()
        snaps.append([t for o, xa, xb in outs
                      for t in (o.scores.detach(), xa.grad, xb.grad)]
                     + [p.grad.clone() for p in model.parameters()]
                     + [b.clone() for b in model.buffers()])
    _close(snaps[0], snaps[1], backend)
    st = graphed.graph_cache.stats
    assert st.get("captures") == 2 and st.get("eager: pending") == 1, st
    # retain_graph=True, then a forward that reuses the set (both are free: no new capture),
    # then a second backward of the retained graph, whose activations are gone: it must raise
    out, _, _ = _forward(graphed, inps[1])
    loss = _loss(out.scores)
    loss.backward(retain_graph=True)
    _forward(graphed, inps[1])
    assert graphed.graph_cache.stats["captures"] == 2
    assert graphed.graph_cache.num_sets == 2
    with pytest.raises(RuntimeError, match="replayed again"):
        loss.backward()


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_grad_and_eval(backend, monkeypatch):
    """No-grad calls use a forward-only graph: in eval mode the running statistics are read,
    not changed; in training mode under no_grad they are updated once, as eagerly (the
    warm-up before the capture leaves no trace). New parameter storage (a module conversion)
    clears the cache and recaptures."""
    if backend == "emulated":
        monkeypatch.setattr(G, "WARMUP_ITERS", 1)
    eager, graphed = _pair_models(backend, seed=3)
    graphed.graph_cache.size = 1  # the train-mode key evicts the eval one
    inp = _inputs(backend, 12 if backend == "emulated" else 600, seed=40)
    fa, fb, pa, pb, s, d = inp
    for train in (False, True):
        res = []
        for model in (eager, graphed):
            model.train(train)
            before = [b.clone() for b in model.buffers()]
            with torch.no_grad():
                out = model(fa, fb, pa, pb, extra_edges=(s, d))
            after = [b.clone() for b in model.buffers()]
            changed = any(not torch.equal(x, y) for x, y in zip(before, after))
            assert changed == train
            res.append([out.scores] + after)
        _close(res[0], res[1], backend)
    assert graphed.graph_cache.stats["captures"] == 2  # eval and train keys
    assert graphed.graph_cache.num_sets == 1
    with torch.no_grad():
        w = graphed.layers[0].phi1.weight
        w.data = w.data.clone()  # same values, new storage
        again = graphed(fa, fb, pa, pb, extra_edges=(s, d)).scores
    assert graphed.graph_cache.stats["captures"] == 3
    _close([res[0][0]], [again], backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_capture_failure_falls_back(backend, monkeypatch):
    """A capture that raises: warned once, the call and later calls of that bucket run
    eagerly with the eager results, nothing is cached."""
    def broken(self, state, idx):
        raise RuntimeError("simulated capture failure")

    monkeypatch.setattr(G._GraphSet, "capture", broken)
    eager, graphed = _pair_models(backend, seed=4)
    fa, fb, pa, pb, s, d = _inputs(backend, 12 if backend == "emulated" else 600, seed=50)
    with torch.no_grad():
        ref = eager(fa, fb, pa, pb, extra_edges=(s, d)).scores
        with pytest.warns(RuntimeWarning, match="simulated capture failure") as rec:
            got = graphed(fa, fb, pa, pb, extra_edges=(s, d)).scores
        assert rec[0].filename == __file__  # the warning points at the caller's code
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            again = graphed(fa, fb, pa, pb, extra_edges=(s, d)).scores
    _close([ref, ref], [got, again], backend)
    st = graphed.graph_cache.stats
    assert st == {"eager: capture failed": 1, "eager: failed before": 1}, st
    assert graphed.graph_cache.num_sets == 0 and not graphed.graph_cache._buckets


# ------------------------------------------------------------------ cheap CPU checks
def test_flag_validation_and_copies():
    with pytest.raises(ValueError, match="cuda_graphs"):
        ESWN(C_IN, split=4, layers=1, cuda_graphs=True, fused=False)
    with pytest.raises(ValueError, match="cuda_graphs"):
        ESWN(C_IN, split=4, layers=1, cuda_graphs=True, impl="torch")
    with pytest.raises(ValueError, match="cuda_graphs"):
        ESWN(C_IN, split=4, layers=1, cuda_graphs="yes")
    a = ESWN(C_IN, split=4, layers=2)
    b = ESWN(C_IN, split=4, layers=2, cuda_graphs=True)
    assert a.state_dict().keys() == b.state_dict().keys()  # the cache is not state
    b.graph_cache.stats["x"] = 1
    c = copy.deepcopy(b)
    assert c.graph_cache is not b.graph_cache and c.graph_cache.stats == {}
    d = pickle.loads(pickle.dumps(b.graph_cache))
    assert d.num_sets == 0 and d.size == G.CACHE_SIZE


def test_cpu_tensors_run_eagerly():
    """Without emulation a CPU call is declined at once (the caller runs the eager layers)."""
    model = ESWN(C_IN, split=4, layers=1, channels=8, cuda_graphs=True, fused=True)
    es, fa, fb, dist, _ = _graph("cpu", 1, 4, 3, 0.7, 5)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    assert model.graph_cache.run(model, (fa, fb, dist), idx) is None
    assert model.graph_cache.stats == {"eager: device": 1}
    emu = G.GraphCache(emulate=True)
    one = (es.src[:1], es.dst[:1], es.row_ptr.clamp(max=1), es.col_ptr.clamp(max=1),
           es.col_perm[:1])
    assert emu.run(model, (fa, fb, dist[:1]), one) is None  # E = 1: eager (its BN error)
    assert emu.stats == {"eager: edges": 1}


def test_fallback_warnings_and_replicas():
    """Fallbacks for autocast, mixed dtypes and non-affine BatchNorm are warned once per reason
    (pointing at the caller); an nn.DataParallel replica (``_is_replica``) runs eagerly; the
    dtypes of fb_pt and dist are part of the bucket key."""
    model = ESWN(C_IN, split=4, layers=1, channels=8, cuda_graphs=True, fused=True)
    es, fa, fb, dist, _ = _graph("cpu", 1, 4, 3, 0.7, 5)
    idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)
    emu = G.GraphCache(emulate=True)
    with pytest.warns(RuntimeWarning, match="autocast") as rec, torch.autocast("cpu"):
        assert emu.run(model, (fa, fb, dist), idx) is None
    assert len(rec) == 1 and rec[0].filename == __file__
    with warnings.catch_warnings(), torch.autocast("cpu"):
        warnings.simplefilter("error")  # warned once
        assert emu.run(model, (fa, fb, dist), idx) is None
    with pytest.warns(RuntimeWarning, match="one dtype") as rec:
        assert emu.run(model, (fa, fb, dist.double()), idx) is None
    assert rec[0].filename == __file__
    key = next(iter(emu._failed))
    assert torch.float64 in key  # dist's dtype is in the key
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert emu.run(model, (fa, fb, dist.double()), idx) is None  # failed before, silent
    model.layers[0].bn_b.affine = False
    with pytest.warns(RuntimeWarning, match="not affine"):
        assert emu.run(model, (fa, fb, dist), idx) is None
    model.layers[0].bn_b.affine = True
    model._is_replica = True
    assert emu.run(model, (fa, fb, dist), idx) is None
    assert emu.stats == {"eager: autocast": 2, "eager: dtype": 1, "eager: failed before": 1,
                         "eager: affine": 1, "eager: replica": 1}, emu.stats
    assert emu.num_sets == 0


# ------------------------------------------------------------------ review findings
def _step(model, inp):
    """One forward + backward of _loss; (snapshot, loss) (the loss keeps its graph alive)."""
    out, xa, xb = _forward(model, inp)
    loss = _loss(out.scores)
    loss.backward()
    return _snapshot(model, out, xa, xb), loss


@pytest.mark.parametrize("backend", BACKENDS)
def test_param_hooks_and_live_autograd_nodes(backend, monkeypatch):
    """The warm-up and the captures take gradients w.r.t. leaf aliases of the parameters, not
    the nn.Parameters: a parameter hook (g * 2) runs once per real backward, never inside the
    warm-up or the graph (it would double the graphed gradient), and a capture while other
    autograd graphs keep the parameters' AccumulateGrad nodes alive (the previous step's loss,
    here with a hook; on CUDA: the stale capture stream) succeeds. The aliases share the
    parameters' storage, so the optimizer's updates are seen."""
    monkeypatch.setattr(G, "WARMUP_ITERS", 1 if backend == "emulated" else G.WARMUP_ITERS)
    Es = (10, 19) if backend == "emulated" else (600, 900)
    assert G.bucket_edges(Es[0]) != G.bucket_edges(Es[1])
    eager, graphed = _pair_models(backend, seed=5)
    calls = {}
    for name, model in (("eager", eager), ("graphed", graphed)):
        for p in (model.layers[0].phi1.weight, model.layers[0].bn_b.bias):
            def hook(g, name=name):
                calls[name] = calls.get(name, 0) + 1
                return g * 2
            p.register_hook(hook)
    opts = [torch.optim.SGD(m.parameters(), lr=0.05) for m in (eager, graphed)]
    prev = [None, None]
    for step, E in enumerate(Es):
        inp = _inputs(backend, E, seed=60 + step)
        snaps = []
        for k, (model, opt) in enumerate(zip((eager, graphed), opts)):
            snap, loss = _step(model, inp)
            prev[k] = loss  # keeps its autograd graph (and AccumulateGrad nodes) alive
            snaps.append(snap)
            opt.step()
            opt.zero_grad(set_to_none=True)
        _close(snaps[0], snaps[1], backend)
        assert calls["graphed"] == calls["eager"] == 2 * (step + 1), calls
    st = graphed.graph_cache.stats
    assert st.get("captures") == 2 and st.get("replays") == 2, st
    params = list(graphed.layers.parameters())
    for sets in graphed.graph_cache._buckets.values():
        for gs in sets:
            assert len(gs.params) == len(params)
            for a, p in zip(gs.params, params):
                assert a is not p and not isinstance(a, torch.nn.Parameter)
                assert a.data_ptr() == p.data_ptr() and a.requires_grad == p.requires_grad


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_backwards_of_one_forward(backend, monkeypatch):
    """autograd.grad(retain_graph=True), then backward(retain_graph=True), then backward, all
    of the same forward: the captured backward retains its activations, so every pass equals
    eager (gradients accumulate over the two backward calls)."""
    monkeypatch.setattr(G, "WARMUP_ITERS", 0 if backend == "emulated" else G.WARMUP_ITERS)
    eager, graphed = _pair_models(backend, seed=6)
    inp = _inputs(backend, 12 if backend == "emulated" else 600, seed=70)
    snaps = []
    for model in (eager, graphed):
        out, xa, xb = _forward(model, inp)
        loss = _loss(out.scores)
        w = model.layers[0].phi2.weight
        g1 = torch.autograd.grad(loss, [xa, w], retain_graph=True)
        loss.backward(retain_graph=True)
        first = [xa.grad.clone()] + [p.grad.clone() for p in model.parameters()]
        loss.backward()
        snaps.append(list(g1) + first + _snapshot(model, out, xa, xb))
    _close(snaps[0], snaps[1], backend)
    assert graphed.graph_cache.stats.get("replays") == 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_param_changed_between_forward_and_backward(backend, monkeypatch):
    """A parameter modified in place (eager autograd refuses: a saved tensor changed) or given
    new storage between the forward and the backward: the graphed backward raises instead of
    replaying with the new values."""
    monkeypatch.setattr(G, "WARMUP_ITERS", 0 if backend == "emulated" else G.WARMUP_ITERS)
    eager, graphed = _pair_models(backend, seed=7)
    inp = _inputs(backend, 12 if backend == "emulated" else 600, seed=80)
    for model in (eager, graphed):
        out, _, _ = _forward(model, inp)
        with torch.no_grad():
            model.layers[0].phi1.weight.mul_(1.0)
        with pytest.raises(RuntimeError, match="modified by an inplace|modified by an in-place"):
            _loss(out.scores).backward()
    del out
    out, _, _ = _forward(graphed, inp)
    w = graphed.layers[0].bn_a.weight
    w.data = w.data.clone()
    with pytest.raises(RuntimeError, match="new storage"):
        _loss(out.scores).backward()


@pytest.mark.parametrize("backend", BACKENDS)
def test_user_saved_tensor_hooks_stay_outside(backend, monkeypatch):
    """Under the user's saved-tensor hooks (here: offload to the CPU and back, as
    torch.autograd.graph.save_on_cpu does) the warm-up and the capture run with identity hooks:
    the user's pack hook never runs inside the graphed stack (on CUDA its device-to-host copy
    would break the capture); results equal eager under the same hooks."""
    monkeypatch.setattr(G, "WARMUP_ITERS", 1 if backend == "emulated" else G.WARMUP_ITERS)
    inside = [False]
    packed_inside = []
    stack = G.weave_stack

    def wrapped(*a, **k):
        inside[0] = True
        try:
            return stack(*a, **k)
        finally:
            inside[0] = False

    monkeypatch.setattr(G, "weave_stack", wrapped)

    def pack(t):
        if inside[0]:
            packed_inside.append(tuple(t.shape))
        return t.device, t.to("cpu", copy=True)

    def unpack(p):
        return p[1].to(p[0])

    eager, graphed = _pair_models(backend, seed=8)
    inp = _inputs(backend, 12 if backend == "emulated" else 600, seed=90)
    snaps = []
    for model in (eager, graphed):
        with torch.autograd.graph.saved_tensors_hooks(pack, unpack):
            out, xa, xb = _forward(model, inp)
        _loss(out.scores).backward()
        snaps.append(_snapshot(model, out, xa, xb))
    _close(snaps[0], snaps[1], backend)
    st = graphed.graph_cache.stats
    assert st.get("captures") == 1 and "eager: capture failed" not in st, st
    assert not packed_inside, packed_inside


# ------------------------------------------------------------------ CUDA only
@NEED_CUDA
def test_cuda_streams_restored_and_replica(monkeypatch):
    """Capture and replay under a caller's side stream: the caller's stream is current
    afterwards, also when capture_end raises (then: warned, eager results); an
    nn.DataParallel replica runs eagerly."""
    eager, graphed = _pair_models("cuda", seed=9)
    inp = _inputs("cuda", 600, seed=100)
    user = torch.cuda.Stream()
    user.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(user):
        ref, _ = _step(eager, inp)
        got, _ = _step(graphed, inp)
        assert torch.cuda.current_stream() == user
    torch.cuda.synchronize()
    _close(ref, got, "cuda")
    assert graphed.graph_cache.stats.get("captures") == 1

    class BrokenGraph(torch.cuda.CUDAGraph):
        def capture_end(self):
            super().capture_end()
            raise RuntimeError("simulated capture_end failure")

    monkeypatch.setattr(torch.cuda, "CUDAGraph", BrokenGraph)
    inp2 = _inputs("cuda", 900, seed=101)  # another bucket: a new capture
    for m in (eager, graphed):
        m.zero_grad(set_to_none=True)
    with torch.cuda.stream(user):
        ref, _ = _step(eager, inp2)
        with pytest.warns(RuntimeWarning, match="simulated capture_end failure"):
            got, _ = _step(graphed, inp2)
        assert torch.cuda.current_stream() == user
    assert torch.cuda.current_stream() == torch.cuda.default_stream()
    torch.cuda.synchronize()
    _close(ref, got, "cuda")
    monkeypatch.undo()
    rep = torch.nn.parallel.replicate(graphed, [0])[0]
    assert rep._is_replica
    with torch.no_grad():
        a = eager(*inp[:4], extra_edges=tuple(inp[4:])).scores
        b = rep(*inp[:4], extra_edges=tuple(inp[4:])).scores
    _close([a], [b], "cuda")
    assert graphed.graph_cache.stats.get("eager: replica") == 1


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two CUDA devices")
def test_cuda_graphs_on_second_device():
    """A module on cuda:1 while cuda:0 is the current device: capture and replay act on
    cuda:1 (results equal eager, no capture failure), the current device is unchanged."""
    eager, graphed = _pair_models("cuda", seed=10)
    dev = torch.device("cuda", 1)
    eager, graphed = eager.to(dev), graphed.to(dev)
    torch.cuda.set_device(0)
    for E, seed in ((600, 110), (610, 111)):  # capture, then replay
        inp = [t.to(dev) for t in _inputs("cuda", E, seed=seed)]
        ref, _ = _step(eager, inp)
        got, _ = _step(graphed, inp)
        _close(ref, got, "cuda")
        assert torch.cuda.current_device() == 0
    st = graphed.graph_cache.stats
    assert st.get("captures") == 1 and st.get("replays") == 2, st
