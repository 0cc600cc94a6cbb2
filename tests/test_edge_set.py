import pytest
import torch

import eswn_ops
from eswn_ops import EdgeSet, flat_to_pad, pad_to_flat

PA = torch.tensor([0, 3, 5])
PB = torch.tensor([0, 2, 6])


def _check_views(es: EdgeSet):
    nb = es.num_b
    key = es.src * nb + es.dst
    assert torch.all(key[1:] > key[:-1])  # canonical and duplicate free
    assert torch.equal(es.row_ptr, torch.cat([torch.zeros(1, dtype=torch.long),
                                              torch.bincount(es.src, minlength=es.num_a)
                                              .cumsum(0)]))
    d, s = es.dst[es.col_perm], es.src[es.col_perm]
    ck = d * es.num_a + s
    assert torch.all(ck[1:] > ck[:-1])  # col_perm orders by (dst, src)
    assert torch.equal(es.col_ptr[1:] - es.col_ptr[:-1], torch.bincount(es.dst, minlength=nb))


def test_from_coo_sorts_and_derives():
    src = torch.tensor([4, 0, 2, 0, 3], dtype=torch.int32)
    dst = torch.tensor([5, 1, 0, 0, 2], dtype=torch.int32)
    es = EdgeSet.from_coo(src, dst, PA, PB)
    assert es.src.tolist() == [0, 0, 2, 3, 4]
    assert es.dst.tolist() == [0, 1, 0, 2, 5]
    assert es.src.dtype == torch.long
    _check_views(es)
    assert es.pair_of_edge().tolist() == [0, 0, 0, 1, 1]
    assert es.find(torch.tensor([3, 1]), torch.tensor([2, 1])).tolist() == [3, -1]


@pytest.mark.parametrize("src,dst,exc,word", [
    ([0, 0], [1, 1], ValueError, "duplicate"),
    ([0, 3], [1, 0], ValueError, "same pair"),
    ([0, 5], [1, 2], IndexError, "src"),
    ([0, 1], [1, 6], IndexError, "dst"),
    ([0, -1], [1, 1], IndexError, "src"),
    ([0, 1], [1], ValueError, "same length"),
])
def test_from_coo_rejects(src, dst, exc, word):
    with pytest.raises(exc, match=word):
        EdgeSet.from_coo(torch.tensor(src), torch.tensor(dst), PA, PB)


def test_from_coo_rejects_bad_ptr():
    with pytest.raises(ValueError, match="ptr_a"):
        EdgeSet.from_coo(torch.tensor([0]), torch.tensor([0]), torch.tensor([0, 3, 1]), PB[:3])
    with pytest.raises(TypeError, match="src"):
        EdgeSet.from_coo(torch.tensor([0.0]), torch.tensor([0]), PA, PB)


def test_from_radius_and_full():
    xa = torch.randn(5, 4)
    xb = torch.randn(6, 4)
    es = EdgeSet.from_radius(xa, xb, PA, PB, 2.0)
    _check_views(es)
    full = EdgeSet.full(PA, PB)
    _check_views(full)
    assert full.num_edges == 3 * 2 + 2 * 4
    inf = EdgeSet.from_radius(xa, xb, PA, PB, float("inf"))
    assert torch.equal(inf.src, full.src) and torch.equal(inf.dst, full.dst)
    u = es.union(torch.tensor([0, 4]), torch.tensor([1, 5]))
    _check_views(u)
    assert u.find(torch.tensor([0, 4]), torch.tensor([1, 5])).min() >= 0


def test_empty_pair_and_no_edges():
    pa = torch.tensor([0, 0, 2])
    pb = torch.tensor([0, 3, 3])
    es = EdgeSet.from_radius(torch.randn(2, 3), torch.randn(3, 3), pa, pb, 10.0)
    assert es.num_edges == 0
    _check_views(es)
    assert es.row_ptr.tolist() == [0, 0, 0] and es.col_ptr.tolist() == [0, 0, 0, 0]


def test_padding_round_trip():
    x = torch.randn(3, 4, 2)
    flat, ptr = pad_to_flat(x)
    assert ptr.tolist() == [0, 4, 8, 12]
    assert torch.equal(flat_to_pad(flat, ptr), x)
    flat, ptr = pad_to_flat(x, torch.tensor([4, 0, 2]))
    assert ptr.tolist() == [0, 4, 4, 6]
    back = flat_to_pad(flat, ptr)
    assert torch.equal(back[0], x[0]) and torch.equal(back[2, :2], x[2, :2])
    with pytest.raises(ValueError, match="lengths"):
        pad_to_flat(x, torch.tensor([5, 0, 0]))


def test_dense_view():
    es = EdgeSet.from_coo(torch.tensor([0, 1]), torch.tensor([1, 0]), torch.tensor([0, 2]),
                          torch.tensor([0, 2]))
    d = es.dense(torch.tensor([3.0, 4.0]))
    assert d.tolist() == [[[0.0, 3.0], [4.0, 0.0]]]
    assert eswn_ops.nn is not None if hasattr(eswn_ops, "nn") else True
