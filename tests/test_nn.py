"""The ESWN matcher: equivalence with dense WeaveNet, recomputation, the torch composition,
saved memory, helpers, loss, and a short training run."""
import pytest
import torch

import eswn_ops
from eswn_ops.nn import (ESWN, DenseWeaveNet, argmax_matches, dense_scores, dual_softmax,
                         matching_nll)
from eswn_ops.edge_set import EdgeSet


def _pair(B=2, N=6, M=5, C=20, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    fa = torch.randn(B, N, C, generator=g, dtype=dtype).requires_grad_(True)
    fb = torch.randn(B, M, C, generator=g, dtype=dtype).requires_grad_(True)
    return fa, fb


@pytest.mark.parametrize("split", [6, None], ids=["split", "nosplit"])
def test_eswn_equals_dense_weavenet_float64(split):
    """ESWN(radius=None, cross='transpose') == DenseWeaveNet with the same weights: outputs and
    every gradient (inputs and parameters), in float64 to 1e-9."""
    torch.manual_seed(0)
    fa, fb = _pair()
    sparse = ESWN(20, split=split, layers=3, channels=8, radius=None, cross="transpose").double()
    dense = DenseWeaveNet(20, split=split, layers=3, channels=8).double()
    dense.load_state_dict(sparse.state_dict())  # one-to-one weight transfer
    scores, edges = sparse(fa, fb)
    P = dense(fa, fb)
    assert edges.num_edges == 2 * 6 * 5
    torch.testing.assert_close(dense_scores(scores, edges), P, rtol=1e-9, atol=1e-9)
    w = torch.randn(P.shape, dtype=torch.float64)
    loss_s = (dense_scores(scores, edges) * w).sum() + (dense_scores(scores, edges) ** 3).sum()
    loss_d = (P * w).sum() + (P ** 3).sum()
    gs = torch.autograd.grad(loss_s, [fa, fb, *sparse.parameters()])
    gd = torch.autograd.grad(loss_d, [fa, fb, *dense.parameters()])
    names = ["fa", "fb"] + [n for n, _ in sparse.named_parameters()]
    for n, a, b in zip(names, gs, gd):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=n)
    # running statistics were updated once, identically
    for (n, a), (_, b) in zip(sparse.named_buffers(), dense.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=n)


@pytest.mark.parametrize("cross", ["mean", "mean_src", "transpose"])
def test_recompute_and_torch_composition_agree(cross):
    """memory_efficient (recompute in backward) and the plain torch composition compute the
    same function and gradients as the straightforward autograd version."""
    fa, fb = _pair(B=3, N=9, M=7, C=24, seed=1)
    kw = dict(split=8, layers=3, channels=8, radius=1.3, cross=cross)
    a = ESWN(24, memory_efficient=True, **kw).double()
    b = ESWN(24, memory_efficient=False, **kw).double()
    c = ESWN(24, memory_efficient=False, impl="torch", **kw).double()
    b.load_state_dict(a.state_dict())
    c.load_state_dict(a.state_dict())
    outs = [m(fa, fb) for m in (a, b, c)]
    assert outs[0].edges.num_edges > 0
    for o in outs[1:]:
        torch.testing.assert_close(o.scores, outs[0].scores, rtol=1e-10, atol=1e-10)
    grads = [torch.autograd.grad(o.scores.sin().sum(), [fa, fb, *m.parameters()])
             for o, m in zip(outs, (a, b, c))]
    for g in grads[1:]:
        for u, v in zip(g, grads[0]):
            torch.testing.assert_close(u, v, rtol=1e-9, atol=1e-9)


def test_flat_and_padded_inputs_agree_and_eval_mode():
    fa, fb = _pair(B=2, N=5, M=5, C=20, dtype=torch.float32, seed=2)
    m = ESWN(20, split=4, layers=2, channels=8, radius=1.4)
    flat_a, flat_b = fa.reshape(10, 20), fb.reshape(10, 20)
    p = torch.tensor([0, 5, 10])
    s1, e1 = m(fa, fb)
    s2, e2 = m(flat_a, flat_b, p, p)
    torch.testing.assert_close(s1, s2)
    m.eval()
    with torch.no_grad():
        s3, _ = m(flat_a, flat_b, p, p)
    assert s3.shape == s1.shape and torch.isfinite(s3).all()
    with pytest.raises(ValueError, match="in_channels"):
        m(flat_a[:, :10], flat_b[:, :10], p, p)
    with pytest.raises(ValueError, match="ptr_a"):
        m(flat_a, flat_b)


@pytest.mark.parametrize("cls", [ESWN, DenseWeaveNet])
@pytest.mark.parametrize("kw, name", [
    (dict(in_channels=0, split=None), "in_channels"),
    (dict(in_channels=8, split=8), "split"),
    (dict(in_channels=8, split=0), "split"),
    (dict(in_channels=8, split=4, layers=0), "layers"),
    (dict(in_channels=8, split=4, channels=0), "channels"),
])
def test_module_sizes_are_checked(cls, kw, name):
    with pytest.raises(ValueError, match=f"^{name} must"):
        cls(**kw)


def _saved_bytes(fn):
    """Bytes of the distinct tensors autograd saves for backward while fn runs."""
    seen = {}

    def pack(t):
        key = (t.data_ptr(), t.numel(), t.dtype, tuple(t.stride()))
        seen[key] = t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return sum(seen.values()), out


def test_saved_memory_per_edge_per_layer_is_small():
    """A weaving layer keeps little more than its (E, channels) outputs per stream."""
    torch.manual_seed(0)
    B, N, C, L = 2, 64, 48, 4
    fa = torch.randn(B * N, C, requires_grad=True)
    fb = torch.randn(B * N, C, requires_grad=True)
    p = torch.tensor([0, N, 2 * N])
    m = ESWN(C, split=16, layers=L, channels=16, radius=10.0, max_neighbors=8)
    saved, out = _saved_bytes(lambda: m(fa, fb, p, p))
    E = out.edges.num_edges
    assert E == B * N * 8
    assert saved / (E * L) <= 300, saved / (E * L)
    base = ESWN(C, split=16, layers=L, channels=16, radius=10.0, max_neighbors=8,
                memory_efficient=False, impl="torch")
    saved_torch, _ = _saved_bytes(lambda: base(fa, fb, p, p))
    assert saved * 2 <= saved_torch


def test_matching_helpers_and_loss():
    es = EdgeSet.from_coo(torch.tensor([0, 0, 1, 1, 2]), torch.tensor([0, 1, 0, 1, 1]),
                          torch.tensor([0, 3]), torch.tensor([0, 2]))
    s = torch.tensor([2.0, 1.0, 3.0, 0.5, 4.0], requires_grad=True)
    ma, mb = argmax_matches(s, es)
    assert ma.tolist() == [0, 0, 1] and mb.tolist() == [1, 2]
    ma, mb = argmax_matches(s, es, mutual=True)
    assert ma.tolist() == [-1, 0, 1] and mb.tolist() == [1, 2]
    p = dual_softmax(s, es)
    assert p.shape == s.shape and float(p.max()) <= 1.0
    loss, info = matching_nll(s, es, torch.tensor([1, 2]), torch.tensor([0, 1]))
    assert info == {"pairs": 2, "missing": 0}
    row = torch.log_softmax(torch.tensor([3.0, 0.5]), 0)[0] + torch.log_softmax(
        torch.tensor([4.0]), 0)[0]
    col = torch.log_softmax(torch.tensor([2.0, 3.0]), 0)[1] + torch.log_softmax(
        torch.tensor([1.0, 0.5, 4.0]), 0)[2]
    torch.testing.assert_close(loss, -(row + col) / 4)
    loss.backward()
    assert s.grad is not None
    with pytest.raises(ValueError, match="not in the edge set"):
        matching_nll(s, es, torch.tensor([2]), torch.tensor([0]))
    _, info = matching_nll(s, es, torch.tensor([2]), torch.tensor([0]), missing="ignore")
    assert info["missing"] == 1


def _synthetic(B, N, C, noise, gen):
    """Pairs of noisy views of the same random features under a random permutation."""
    t = torch.randn(B, N, C, generator=gen)
    perm = torch.stack([torch.randperm(N, generator=gen) for _ in range(B)])
    fa = t + noise * torch.randn(B, N, C, generator=gen)
    fb = torch.gather(t, 1, perm[..., None].expand(-1, -1, C))
    fb = fb + noise * torch.randn(B, N, C, generator=gen)
    inv = torch.argsort(perm, dim=1)  # A-node n is B-node inv[n]
    gt_src = torch.arange(B * N)
    gt_dst = (inv + torch.arange(B)[:, None] * N).reshape(-1)
    return fa, fb, gt_src, gt_dst


def test_training_reaches_90_percent_matches():
    """Trained with the NLL loss (ground truth added to the edge set), ESWN finds >= 90% of
    the true partners by argmax on held-out pairs where the nearest neighbour finds ~84%."""
    torch.manual_seed(0)
    C, N, noise = 24, 48, 0.6
    model = ESWN(C, split=8, layers=4, channels=16, radius=1.25)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    fa_t, fb_t, s_t, d_t = _synthetic(8, N, C, noise, torch.Generator().manual_seed(2))
    for _ in range(250):
        fa, fb, s, d = _synthetic(8, N, C, noise, gen)
        scores, edges = model(fa, fb, extra_edges=(s, d))
        loss, _ = matching_nll(scores, edges, s, d)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        scores, edges = model(fa_t, fb_t)
        match_a, _ = argmax_matches(scores, edges)
    acc = (match_a == d_t).float().mean().item()
    # the nearest neighbour in the distance part, for scale
    da = torch.nn.functional.normalize(fa_t[..., :16], dim=-1)
    db = torch.nn.functional.normalize(fb_t[..., :16], dim=-1)
    nn_ = torch.cdist(da, db).argmin(-1) + torch.arange(8)[:, None] * N
    nn_acc = (nn_.reshape(-1) == d_t).float().mean().item()
    assert acc >= 0.90, (acc, nn_acc)
    assert acc > nn_acc
