"""One set of sample inputs per op, shared by the reference comparison, gradcheck, opcheck and
the backend tests (the extension-cpp pattern). Each sample is (id, args) with args in the op's
argument order; `device` and `dtype` choose where and in what precision."""
from __future__ import annotations

import math

import torch


def _ptr_from_counts(counts, dtype, device):
    ptr = torch.zeros(len(counts) + 1, dtype=torch.long)
    ptr[1:] = torch.tensor(counts, dtype=torch.long).cumsum(0)
    return ptr.to(dtype=dtype, device=device)


def _segment_layouts(gen):
    """(id, counts) covering: random sizes, empty segments, E = 0, S = 0 rows, one segment."""
    rand = torch.randint(0, 6, (9,), generator=gen).tolist()
    return [
        ("random", rand),
        ("empty_segments", [3, 0, 0, 5, 1, 0, 2]),
        ("no_rows", [0, 0, 0]),
        ("single_segment", [7]),
        ("no_segments", []),
    ]


def segment_samples(device="cpu", dtype=torch.float64, channels=(3,), seed=0, ties=False):
    """Samples (id, x, ptr, perm) for the segment ops."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for lid, counts in _segment_layouts(gen):
        E = sum(counts)
        for C in channels:
            for idx_dtype in (torch.int64, torch.int32):
                for use_perm in (False, True):
                    if ties:
                        x = torch.randint(-2, 3, (E, C), generator=gen).to(dtype)
                    else:
                        x = torch.randn(E, C, generator=gen, dtype=torch.float64).to(dtype)
                    ptr = _ptr_from_counts(counts, idx_dtype, device)
                    perm = (torch.randperm(E, generator=gen).to(idx_dtype).to(device)
                            if use_perm else None)
                    sid = f"{lid}-C{C}-{str(idx_dtype)[6:]}-{'perm' if use_perm else 'noperm'}"
                    out.append((sid, x.to(device), ptr, perm))
    return out


def radius_samples(device="cpu", dtype=torch.float64, seed=0):
    """Samples (id, xa, xb, ptr_a, ptr_b, r, max_neighbors, max_edges) for radius_edges."""
    gen = torch.Generator().manual_seed(seed)
    out = []

    def pts(n, d):
        return torch.randn(n, d, generator=gen, dtype=torch.float64).to(dtype).to(device)

    for idx_dtype in (torch.int64, torch.int32):
        t = str(idx_dtype)[6:]
        # three pairs, N != M, one pair with no B points
        na, nb = [5, 3, 4], [4, 0, 6]
        pa, pb = _ptr_from_counts(na, idx_dtype, device), _ptr_from_counts(nb, idx_dtype, device)
        xa, xb = pts(sum(na), 3), pts(sum(nb), 3)
        out.append((f"pairs-{t}", xa, xb, pa, pb, 1.5, None, None))
        out.append((f"pairs-knn2-{t}", xa, xb, pa, pb, 2.5, 2, None))
        out.append((f"pairs-inf-{t}", xa, xb, pa, pb, math.inf, None, None))
        # r = 0 with duplicate points (distance 0 edges)
        xd = pts(4, 2)
        one_a, one_b = (_ptr_from_counts([4], idx_dtype, device),
                        _ptr_from_counts([4], idx_dtype, device))
        out.append((f"dup-r0-{t}", xd, xd.clone(), one_a, one_b, 0.0, None, None))
        out.append((f"dup-r03-{t}", xd, xd.clone(), one_a, one_b, 0.3, None, None))
        # empty side A
        out.append((f"empty-a-{t}", pts(0, 3), pts(3, 3), _ptr_from_counts([0], idx_dtype, device),
                    _ptr_from_counts([3], idx_dtype, device), 1.0, None, None))
        # ties for max_neighbors: grid points equidistant from the A point
        ga = torch.zeros(1, 2, dtype=dtype, device=device)
        gb = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [2.0, 0.0]],
                          dtype=dtype, device=device)
        out.append((f"ties-knn3-{t}", ga, gb, _ptr_from_counts([1], idx_dtype, device),
                    _ptr_from_counts([5], idx_dtype, device), 1.5, 3, None))
    return out
