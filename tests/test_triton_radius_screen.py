"""The screened Triton radius_edges (tensor-core screen + exact band, fp32/fp16/bf16 without
max_neighbors) against eswn_ops.reference and against the direct-difference Triton kernels
(CONFIG["screen"] = False), whose src/dst it must reproduce bit for bit.

Under TRITON_INTERPRET=1 tl.dot is an fp32 numpy matmul, so TF32 errors never show; hence
the forced paths: margin_scale huge (every tile through the exact branch), margin_scale 0 (the
screen alone, with an fp32 "ieee" dot so that it also holds on a GPU) and emulate_tf32
(operands truncated to TF32 before tl.dot, the worst case the margin assumes). Tiles are small
here so that small inputs span several row blocks, column tiles, column parts and exact-branch
row steps; check_fill compares the fill pass's hit counts with the count pass's.
"""
import importlib

import pytest
import torch

pytest.importorskip("triton")

from test_ops import _edge_sets_agree  # noqa: E402
from test_triton import DEV, make_ptr  # noqa: E402  (skips the module without CUDA/interpreter)

import eswn_ops.triton as T  # noqa: E402
from eswn_ops import reference as R  # noqa: E402

RE = importlib.import_module("eswn_ops.triton.radius_edges")
SMALL = dict(block_n=32, block_m=32, block_k=16, num_warps=4, num_stages=2, chunk_m=64,
             exact_rows=16, norm_block_r=8, dist_block_e=16, dist_block_d=16, check_fill=True)
HUGE = 1e30


@pytest.fixture(autouse=True, params=[False, True], ids=["tiles", "flat"])
def _small_tiles(request):
    """Every test with the count pass as _screen_pass's per-tile loops and as the flattened
    _screen_count_flat (CONFIG["flat_count"]): the same counts, so the same results."""
    saved = dict(RE.CONFIG)
    RE.CONFIG.update(SMALL, flat_count=request.param)
    yield
    RE.CONFIG.clear()
    RE.CONFIG.update(saved)


def run(xa, xb, pa, pb, r, **cfg):
    saved = dict(RE.CONFIG)
    RE.CONFIG.update(cfg)
    try:
        return T.radius_edges(xa, xb, pa, pb, r)
    finally:
        RE.CONFIG.clear()
        RE.CONFIG.update(saved)


def exact(xa, xb, pa, pb, r):
    """The direct-difference kernels (the path before the screen)."""
    return run(xa, xb, pa, pb, r, screen=False)


def check(xa, xb, pa, pb, r, want=None, same_as_exact=True, **cfg):
    """The screened result; against the reference (fp32: same edges outside the 1e-5 band)
    and, unless same_as_exact=False, bit-identical src/dst to the exact kernels (``want``:
    their result, computed here when not given)."""
    got = run(xa, xb, pa, pb, r, **cfg)
    assert got[0].dtype == torch.int64 and got[1].dtype == torch.int64
    assert got[2].dtype == xa.dtype
    if xa.dtype == torch.float32:
        want_r = R.radius_edges(xa, xb, pa, pb, r)
        _edge_sets_agree(got, want_r, xa, xb, r if r != float("inf") else 1e300)
    if same_as_exact:
        want = exact(xa, xb, pa, pb, r) if want is None else want
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        f32 = xa.dtype == torch.float32
        tol = dict(rtol=2e-6, atol=2e-6) if f32 else dict(rtol=1e-2, atol=1e-3)
        torch.testing.assert_close(got[2], want[2], **tol)
    return got


def pairs_case(gen, na, nb, D, scale=1.0, dtype=torch.float32):
    xa = (scale * torch.randn(sum(na), D, generator=gen, dtype=torch.float64)).to(dtype).to(DEV)
    xb = (scale * torch.randn(sum(nb), D, generator=gen, dtype=torch.float64)).to(dtype).to(DEV)
    return xa, xb, make_ptr(na), make_ptr(nb)


def radius_for(xa, xb, pa, pb, per_row=6.0):
    """A radius giving about per_row neighbours per A row (one of the in-pair distances)."""
    d = torch.cdist(xa.double().cpu(), xb.double().cpu())
    pa_, pb_ = pa.tolist(), pb.tolist()
    vals = [d[pa_[b]:pa_[b + 1], pb_[b]:pb_[b + 1]].flatten() for b in range(len(pa_) - 1)]
    v = torch.cat(vals).sort().values
    n = sum(pa_[b + 1] - pa_[b] for b in range(len(pa_) - 1) if pb_[b + 1] > pb_[b])
    return float(v[min(len(v) - 1, int(per_row * max(n, 1)))])


# several pairs, empty ones on either side, sizes not multiples of the tiles, D not a
# multiple of BLOCK_K, D = 1
@pytest.mark.parametrize("D", [1, 5, 21])
@pytest.mark.parametrize("scale", [2.0, 300.0, HUGE, 0.0],
                         ids=["margin", "wide-margin", "all-exact", "screen-only"])
def test_random_pairs(D, scale):
    # wide-margin: a margin that puts a near element in some rows of a tile and not in
    # others, so that both the screened and the exactly decided rows of one tile are written
    gen = torch.Generator().manual_seed(D)
    na, nb = [45, 0, 70, 9, 33], [50, 8, 0, 21, 140]
    xa, xb, pa, pb = pairs_case(gen, na, nb, D)
    r = radius_for(xa, xb, pa, pb)
    # the screen alone may differ from the exact kernels, but only inside the contract's band
    # (with an fp32 dot: on a GPU, TF32 alone is not accurate enough for that)
    cfg = dict(margin_scale=scale)
    if scale == 0.0:
        cfg["input_precision"] = "ieee"
    got = check(xa, xb, pa, pb, r, same_as_exact=scale != 0.0, **cfg)
    assert got[0].numel() > 50


def test_separate_distance_pass():
    # tiles of more than 8,192 elements (or fuse_dist off) leave src / dist to _row_dist; the
    # fused fill and that pass give the same edges and the same distances (up to the order of
    # the sums)
    gen = torch.Generator().manual_seed(5)
    xa, xb, pa, pb = pairs_case(gen, [45, 0, 70, 9], [50, 8, 0, 21], 21)
    r = radius_for(xa, xb, pa, pb)
    fused = check(xa, xb, pa, pb, r)
    apart = check(xa, xb, pa, pb, r, fuse_dist=False)
    assert torch.equal(fused[0], apart[0]) and torch.equal(fused[1], apart[1])
    torch.testing.assert_close(fused[2], apart[2], rtol=2e-6, atol=2e-6)
    assert fused[0].numel() > 50


def test_one_pair_bigger_than_parts_and_one_part():
    # S = 1 (one part), and a pair far larger than S * chunk_m
    gen = torch.Generator().manual_seed(11)
    xa, xb, pa, pb = pairs_case(gen, [20, 70], [3, 260], 6)
    r = radius_for(xa, xb, pa, pb)
    want = exact(xa, xb, pa, pb, r)
    check(xa, xb, pa, pb, r, want, chunk_m=1024)
    check(xa, xb, pa, pb, r, want, chunk_m=32, max_parts=3)


def test_more_than_63_tiles_in_a_part():
    # tiles 63 and on share tmask bit 63; _screen_count_flat takes them with the per-tile code
    gen = torch.Generator().manual_seed(12)
    xa, xb, pa, pb = pairs_case(gen, [10, 4], [2100, 40], 3)
    r = radius_for(xa, xb, pa, pb, per_row=20.0)
    want = exact(xa, xb, pa, pb, r)
    assert want[1].max() >= 63 * 32  # edges past the 63rd tile of the one part
    check(xa, xb, pa, pb, r, want, chunk_m=4096, max_parts=1)
    check(xa, xb, pa, pb, r, want, chunk_m=4096, max_parts=1, margin_scale=HUGE)


def test_large_norms_emulated_tf32():
    # |x| ~ 30, distances ~ 1: the expansion |a|^2 + |b|^2 - 2 a.b cancels ~3 digits, and
    # TF32 operands lose far more: the margin must send these tiles to the exact branch
    gen = torch.Generator().manual_seed(3)
    D = 24
    na, nb = [40, 25], [36, 50]
    f64 = dict(generator=gen, dtype=torch.float64)
    base = torch.nn.functional.normalize(torch.randn(2, D, **f64), dim=1) * 30
    pair_a = torch.repeat_interleave(torch.arange(2), torch.tensor(na))
    pair_b = torch.repeat_interleave(torch.arange(2), torch.tensor(nb))
    xa = (base[pair_a] + 0.3 * torch.randn(sum(na), D, **f64)).float().to(DEV)
    xb = (base[pair_b] + 0.3 * torch.randn(sum(nb), D, **f64)).float().to(DEV)
    pa, pb = make_ptr(na), make_ptr(nb)
    r = radius_for(xa, xb, pa, pb, per_row=10.0)
    assert 20 < float(xa.norm(dim=1).min()) and r < 3
    want = exact(xa, xb, pa, pb, r)
    check(xa, xb, pa, pb, r, want)
    check(xa, xb, pa, pb, r, want, emulate_tf32=True)
    # the test has teeth: without a margin the emulated TF32 screen gets edges wrong
    s, d, _ = run(xa, xb, pa, pb, r, emulate_tf32=True, margin_scale=0.0)
    assert not (torch.equal(s, want[0]) and torch.equal(d, want[1]))


def test_clustered_unit_vectors_emulated_tf32():
    # the benchmark's kind of data (clustered unit vectors, r ~ the largest in-cluster
    # distance), small
    gen = torch.Generator().manual_seed(4)
    D, n, k = 24, 64, 8
    centres = torch.randn(2, n // k, D, generator=gen).repeat_interleave(k, 1)
    xa = torch.nn.functional.normalize(centres + 0.35 * torch.randn(2, n, D, generator=gen), dim=-1)
    xb = torch.nn.functional.normalize(centres + 0.35 * torch.randn(2, n, D, generator=gen), dim=-1)
    xa, xb = xa.reshape(2 * n, D).to(DEV), xb.reshape(2 * n, D).to(DEV)
    pa = pb = make_ptr([n, n])
    r = radius_for(xa, xb, pa, pb, per_row=k)
    want = exact(xa, xb, pa, pb, r)
    assert want[0].numel() > 4 * n
    for cfg in (dict(), dict(emulate_tf32=True), dict(margin_scale=HUGE)):
        check(xa, xb, pa, pb, r, want, **cfg)


def test_distances_at_r():
    # many distances exactly r (exact in fp32: grid points shifted by r along an axis), within
    # ~1e-7 of r (random directions on the sphere of radius r), and duplicates (distance 0)
    gen = torch.Generator().manual_seed(5)
    D, n = 6, 24
    r = 0.75
    grid = torch.randint(-4, 5, (n, D), generator=gen).double() * 0.5
    axis = torch.eye(D, dtype=torch.float64)[torch.randint(0, D, (n,), generator=gen)]
    sign = torch.where(torch.rand(n, 1, generator=gen) < 0.5, -1.0, 1.0)
    on_r = grid + sign * r * axis
    u = torch.nn.functional.normalize(torch.randn(n, D, generator=gen, dtype=torch.float64), dim=1)
    near_r = grid + r * u
    xa = grid.float().to(DEV)
    xb = torch.cat([on_r, near_r, grid]).float().to(DEV)
    pa, pb = make_ptr([n]), make_ptr([3 * n])
    want, want0 = exact(xa, xb, pa, pb, r), exact(xa, xb, pa, pb, 0.0)
    assert want[0].numel() >= 2 * n and want0[0].numel() >= n
    for cfg in (dict(), dict(emulate_tf32=True)):
        check(xa, xb, pa, pb, r, want, **cfg)
        got = check(xa, xb, pa, pb, 0.0, want0, **cfg)  # r = 0: exactly the duplicates
        assert torch.all(got[2] == 0)
    check(xa, xb, pa, pb, r, same_as_exact=False, margin_scale=0.0, input_precision="ieee")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs(dtype):
    gen = torch.Generator().manual_seed(6)
    xa, xb, pa, pb = pairs_case(gen, [30, 17], [41, 20], 20, dtype=dtype)
    r = radius_for(xa, xb, pa, pb)
    got = check(xa, xb, pa, pb, r)
    rs, rd, _ = R.radius_edges(xa.float(), xb.float(), pa, pb, r)
    assert got[0].numel() > 20
    diff = set(zip(got[0].tolist(), got[1].tolist())) ^ set(zip(rs.tolist(), rd.tolist()))
    for n, m in diff:  # fp32 vs fp64 decisions: only near r
        assert abs(float((xa[n].double() - xb[m].double()).norm()) - r) <= 1e-5 * max(1.0, r)
    ref = R.edge_distance(xa.float(), xb.float(), got[0], got[1])
    torch.testing.assert_close(got[2].float(), ref, rtol=1e-2, atol=1e-3)


def test_empty_r_inf_and_errors():
    gen = torch.Generator().manual_seed(7)
    xa, xb, pa, pb = pairs_case(gen, [0, 6], [5, 0], 3)
    assert all(t.numel() == 0 for t in run(xa, xb, pa, pb, 10.0))
    z = torch.zeros((0, 3), device=DEV)
    p0 = torch.zeros(1, dtype=torch.int64, device=DEV)
    assert run(z, z, p0, p0, 1.0)[0].numel() == 0
    xa, xb, pa, pb = pairs_case(gen, [9, 12], [14, 7], 4)
    got = check(xa, xb, pa, pb, float("inf"))
    assert got[0].numel() == 9 * 14 + 12 * 7
    # r * r overflows fp32 (r2 = inf: the same as r = inf)
    assert check(xa, xb, pa, pb, 1e20, same_as_exact=False)[0].numel() == got[0].numel()
    n = exact(xa, xb, pa, pb, 1.5)[0].numel()
    assert n > 2
    assert T.radius_edges(xa, xb, pa, pb, 1.5, max_edges=n)[0].numel() == n
    with pytest.raises(ValueError, match=rf"{n}.*max_edges"):
        T.radius_edges(xa, xb, pa, pb, 1.5, max_edges=n - 1)
    for name, val in (("xa", float("nan")), ("xb", float("inf")), ("xa", -float("inf"))):
        a, b = xa.clone(), xb.clone()
        (a if name == "xa" else b)[3, 1] = val
        with pytest.raises(ValueError, match=name):
            T.radius_edges(a, b, pa, pb, 1.5)
    # finite but huge: |x|^2 overflows fp32 (the screen's e is NaN/inf): no error, exact result
    a = xa.clone()
    a[2] = 3e19
    check(a, xb, pa, pb, 1.5)
    check(a, xb, pa, pb, float("inf"))


def test_grad_and_determinism():
    gen = torch.Generator().manual_seed(8)
    xa, xb, pa, pb = pairs_case(gen, [12, 9], [10, 15], 5)
    r = radius_for(xa, xb, pa, pb)
    s, d, dist = T.radius_edges(xa, xb, pa, pb, r)
    s2, d2, dist2 = T.radius_edges(xa, xb, pa, pb, r)
    assert torch.equal(s, s2) and torch.equal(d, d2) and torch.equal(dist, dist2)
    w = torch.randn(s.numel(), generator=gen).to(DEV)
    grads = []
    for fn in (lambda a, b: T.radius_edges(a, b, pa, pb, r)[2],
               lambda a, b: R.edge_distance(a, b, s, d)):
        a, b = xa.clone().requires_grad_(), xb.clone().requires_grad_()
        (fn(a, b) * w).sum().backward()
        grads.append((a.grad, b.grad))
    for g, h in zip(*grads):
        torch.testing.assert_close(g, h, rtol=1e-5, atol=1e-5)


def test_margin_constants():
    # margin = K0 + C (na + nb): TF32 is dominated by the operand term 2 * 2^-10; fp16/bf16
    # (exact operands) drop it; scale 0 gives 0
    D = 240
    k_tf, c_tf = RE._margin_consts(D, torch.float32, "tf32", 0.35, 2.0)
    k_h, c_h = RE._margin_consts(D, torch.float16, "tf32", 0.35, 2.0)
    assert 2 * 2 * 2 ** -10 < c_tf < 2 * 2.2 * 2 ** -10
    assert c_h < c_tf / 10 and k_h == k_tf > 0
    assert RE._margin_consts(D, torch.float32, "tf32", 0.35, 0.0) == (0.0, 0.0)
    # unit vectors: ~8.3e-3 in d2 (the docstring's number)
    assert abs((k_tf + 2 * c_tf) - 8.3e-3) < 2e-4


def _table(pa, pb, NA, NB, BN):
    """The block table by _block_table_kernel (on DEV), as a list of rows, and G."""
    B = len(pa) - 1
    G = -(-NA // BN) + B
    tab = torch.full((4 * G + B,), -7, dtype=torch.int64, device=DEV)
    pa_t = torch.tensor(pa, device=DEV)
    pb_t = torch.tensor(pb, device=DEV, dtype=torch.int32)  # int32 offsets too
    RE._block_table_kernel[(1,)](pa_t, pb_t, tab, B, NA, NB, G, BN=BN, CHUNK=4,
                                  LOG=max(1, B.bit_length()))
    return tab[:4 * G].reshape(G, 4).tolist(), G


def test_block_table_rows():
    """The table the count pass reads: BN-row blocks per pair, none for a pair without A or B
    rows, the padding rows past the real blocks empty with no columns (a program there does
    nothing); several chunks of pairs and of blocks (CHUNK = 4 here)."""
    pa = [0, 5, 5, 9, 11]  # pair 1 has no A rows
    pb = [0, 3, 7, 7, 12]  # pair 2 has no B rows
    tab, G = _table(pa, pb, 11, 12, 4)
    assert G == 3 + 4
    assert tab == [[0, 5, 0, 3], [4, 5, 0, 3], [9, 11, 7, 12]] + [[0, 0, 0, 0]] * 4
    pa = [0, 9, 9, 10, 30, 30, 31]
    pb = [0, 2, 4, 6, 8, 10, 12]
    tab, G = _table(pa, pb, 31, 12, 4)
    want = [[0, 9, 0, 2], [4, 9, 0, 2], [8, 9, 0, 2], [9, 10, 4, 6]]
    want += [[r, 30, 6, 8] for r in (10, 14, 18, 22, 26)] + [[30, 31, 10, 12]]
    assert tab == want + [[0, 0, 0, 0]] * (G - len(want))


@pytest.mark.parametrize("pa,pb", [([0, 40, 3, 11], [0, 2, 1, 12]),
                                   ([5, -3, 90, 11], [0, 12, 0, 99]),
                                   ([0, 11, 11, 11], [0, 0, 0, 0])])
def test_block_table_bad_offsets_stay_inside(pa, pb):
    """Unchecked offsets (the host checks them only at the op's host read, after the count
    pass): whatever they hold, every block lies inside xa's rows and its columns inside xb's,
    and the table has its G rows only."""
    NA, NB, BN = 11, 12, 4
    tab, G = _table(pa, pb, NA, NB, BN)
    assert len(tab) == G
    for row0, row1, lo, hi in tab:
        assert 0 <= row0 <= NA and 0 <= row1 <= NA and 0 <= lo <= hi <= NB


def test_strided_offsets():
    # the block table kernel reads the offsets through raw pointers: a strided view must give
    # the result of its contiguous copy
    gen = torch.Generator().manual_seed(4)
    xa, xb, pa, pb = pairs_case(gen, [9, 0, 14], [11, 6, 13], 5)
    r = radius_for(xa, xb, pa, pb)
    pa_s = torch.stack([pa, torch.full_like(pa, 99)], 1)[:, 0]
    pb_s = torch.stack([pb, torch.full_like(pb, 99)], 1)[:, 0]
    assert not pa_s.is_contiguous()
    want = check(xa, xb, pa, pb, r)
    got = run(xa, xb, pa_s, pb_s, r)
    assert all(torch.equal(g, w) for g, w in zip(got, want))


def test_bad_offsets_raise_before_outputs():
    """The screened op reads and checks the offsets with the edge total: the public messages."""
    gen = torch.Generator().manual_seed(3)
    xa, xb, pa, pb = pairs_case(gen, [5, 6], [7, 4], 5)
    bad = pa.clone()
    bad[1] = 9  # 0, 9, 11: still ends at the row count, but pair 0 claims 9 rows
    bad2 = torch.tensor([0, 8, 6], dtype=pa.dtype, device=pa.device)  # decreasing
    with pytest.raises(ValueError, match="ptr_a"):
        T.radius_edges(xa, xb, bad2, pb, 1.0)
    with pytest.raises(ValueError, match="ptr_b"):
        T.radius_edges(xa, xb, pa, torch.tensor([0, 4, 9], device=pb.device), 1.0)
    got = T.radius_edges(xa, xb, bad, pb, 2.0)  # valid offsets: another split of the rows
    want = R.radius_edges(xa, xb, bad, pb, 2.0)
    _edge_sets_agree(got, want, xa, xb, 2.0)