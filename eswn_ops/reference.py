"""Pure-PyTorch reference of every op: the executable form of ../shared/DESIGN.md section 2.

Every backend (CPU C++, CUDA, Triton) is tested against these functions, and they are the
fallback when the compiled library is missing. They favour clarity over speed and memory (the
radius reference materialises one pair's N_b x M_b distance block, which the real kernels never
do). They do no input validation: the public wrappers in ``eswn_ops._ops`` validate first.

Gradients flow through ordinary torch autograd, arranged so that they match the contract:
segment_max sends each gradient to its ``arg`` row only (a gather, not ``scatter_reduce``'s
even split between ties), and dist's gradient is 0 where dist == 0.
"""
from __future__ import annotations

from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

__all__ = [
    "radius_edges",
    "segment_max",
    "linear_segment_max",
    "segment_mean_gather",
    "segment_softmax",
    "segment_log_softmax",
    "edge_distance",
    "segment_ids",
]


def segment_ids(ptr: Tensor, total: Optional[int] = None) -> Tensor:
    """For each position p in 0..ptr[-1]-1, the segment s with ptr[s] <= p < ptr[s+1]."""
    ptr = ptr.long()
    counts = ptr[1:] - ptr[:-1]
    return torch.repeat_interleave(
        torch.arange(counts.numel(), device=ptr.device), counts, output_size=total
    )


def _rows(x: Tensor, perm: Optional[Tensor]) -> Tensor:
    if perm is None:
        return torch.arange(x.shape[0], device=x.device)
    return perm.long()


def edge_distance(xa: Tensor, xb: Tensor, src: Tensor, dst: Tensor) -> Tensor:
    """||xa[src] - xb[dst]||_2 with gradient 0 where the distance is 0."""
    diff = xa.index_select(0, src.long()) - xb.index_select(0, dst.long())
    sq = (diff * diff).sum(dim=1)
    positive = sq > 0
    safe = torch.where(positive, sq, torch.ones_like(sq))
    return torch.where(positive, safe.sqrt(), torch.zeros_like(sq))


def pair_edges(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor,
               keep: Callable[[Tensor, Tensor], Tensor]) -> Tuple[Tensor, Tensor]:
    """(src, dst), int64 on xa's device, sorted by (src, dst): the pairs (n, m) of the same
    batch item b for which keep(xa[a0:a1], xb[b0:b1]) (an (a1 - a0, b1 - b0) bool mask) is
    true. No gradient flows through keep."""
    pa = ptr_a.long().tolist()
    pb = ptr_b.long().tolist()
    srcs, dsts = [], []
    with torch.no_grad():
        for b in range(len(pa) - 1):
            a0, a1, b0, b1 = pa[b], pa[b + 1], pb[b], pb[b + 1]
            if a1 == a0 or b1 == b0:
                continue
            n, m = keep(xa[a0:a1], xb[b0:b1]).nonzero(as_tuple=True)
            srcs.append(n + a0)
            dsts.append(m + b0)
    if not srcs:
        empty = torch.zeros(0, dtype=torch.long, device=xa.device)
        return empty, empty.clone()
    return torch.cat(srcs).to(xa.device), torch.cat(dsts).to(xa.device)


def radius_edges(
    xa: Tensor,
    xb: Tensor,
    ptr_a: Tensor,
    ptr_b: Tensor,
    r: float,
    max_neighbors: Optional[int] = None,
    max_edges: Optional[int] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """All (n, m) of the same pair with ||xa[n] - xb[m]|| <= r, sorted by (src, dst).

    Distances are compared in float64. With ``max_neighbors = k`` each A-node keeps its k
    nearest (ties: smaller dst). Raises ValueError before building the result when the edge
    count exceeds ``max_edges``.
    """
    def keep(da: Tensor, db: Tensor) -> Tensor:
        da, db = da.double(), db.double()
        d = ((da[:, None, :] - db[None, :, :]) ** 2).sum(-1).sqrt()
        kept = d <= float(r)
        if max_neighbors is not None:
            k = int(max_neighbors)
            # rank within a row by (distance, dst): a stable sort on distance keeps the
            # smaller dst first among equal distances.
            dm = torch.where(kept, d, torch.full_like(d, float("inf")))
            order = torch.sort(dm, dim=1, stable=True).indices
            rank = torch.empty_like(order)
            rank.scatter_(1, order, torch.arange(d.shape[1], device=d.device)
                          .expand_as(order).contiguous())
            kept = kept & (rank < k)
        return kept

    src, dst = pair_edges(xa, xb, ptr_a, ptr_b, keep)
    if max_edges is not None and src.numel() > int(max_edges):
        raise ValueError(
            f"radius_edges would select {src.numel()} edges, more than max_edges={int(max_edges)}"
        )
    return src, dst, edge_distance(xa, xb, src, dst)


def _segment_argmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor]) -> Tensor:
    """arg[s, c]: the row attaining the max of segment s in channel c, the first in segment
    order on ties; NaN counts as larger than any number (so it propagates); -1 if empty."""
    S = ptr.numel() - 1
    rows = _rows(x, perm)
    xs = x.detach().index_select(0, rows)
    C = xs.shape[1]
    seg = segment_ids(ptr, rows.numel())
    key = torch.where(torch.isnan(xs), torch.full_like(xs, float("inf")), xs)
    isnan = torch.isnan(xs)
    # maximum per segment (NaN treated as +inf, and preferred over a real +inf)
    best = torch.full((S, C), float("-inf"), dtype=xs.dtype, device=xs.device)
    best = best.scatter_reduce(0, seg[:, None].expand(-1, C), key, "amax", include_self=True)
    # (int32: CUDA's scatter_reduce has no bool kernel)
    has_nan = torch.zeros((S, C), dtype=torch.int32, device=xs.device)
    has_nan = has_nan.scatter_reduce(0, seg[:, None].expand(-1, C), isnan.int(), "amax") > 0
    hit = key == best.index_select(0, seg)
    hit = hit & (isnan == has_nan.index_select(0, seg))
    pos = torch.arange(rows.numel(), device=xs.device)[:, None].expand(-1, C)
    big = torch.full_like(pos, rows.numel())
    first = torch.full((S, C), rows.numel(), dtype=torch.long, device=xs.device)
    first = first.scatter_reduce(
        0, seg[:, None].expand(-1, C), torch.where(hit, pos, big), "amin", include_self=True
    )
    empty = first >= rows.numel()
    arg = rows.index_select(0, first.clamp(max=max(rows.numel() - 1, 0)).flatten()).view(S, C)
    return torch.where(empty, torch.full_like(arg, -1), arg)


def segment_max(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """out[s, c] = max of x[rows of s, c]; arg = attaining row (first in segment order on
    ties); empty segment: out = 0, arg = -1. The gradient goes to the arg row only."""
    S = ptr.numel() - 1
    if x.shape[0] == 0:
        return x.new_zeros((S,) + tuple(x.shape[1:])), torch.full(
            (S,) + tuple(x.shape[1:]), -1, dtype=torch.long, device=x.device
        )
    arg = _segment_argmax(x, ptr, perm)
    out = x.gather(0, arg.clamp(min=0))
    out = torch.where(arg >= 0, out, torch.zeros_like(out))
    return out, arg


def linear_segment_max(
    x: Tensor, weight: Tensor, bias: Tensor, ptr: Tensor, perm: Optional[Tensor] = None
) -> Tuple[Tensor, Tensor]:
    """segment_max(x @ weight.T + bias, ptr, perm)."""
    return segment_max(torch.nn.functional.linear(x, weight, bias), ptr, perm)


def segment_mean_gather(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """out[perm[p]] = mean of x over the segment holding position p; other rows 0."""
    S = ptr.numel() - 1
    rows = _rows(x, perm)
    seg = segment_ids(ptr, rows.numel())
    xs = x.index_select(0, rows)
    sums = x.new_zeros((S,) + tuple(x.shape[1:])).index_add(0, seg, xs)
    counts = (ptr[1:] - ptr[:-1]).long().clamp(min=1).to(x.dtype)
    mean = sums / counts.view((S,) + (1,) * (x.dim() - 1))
    return torch.zeros_like(x).index_copy(0, rows, mean.index_select(0, seg))


def _segment_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor], log: bool) -> Tensor:
    squeeze = x.dim() == 1
    x2 = x[:, None] if squeeze else x
    S = ptr.numel() - 1
    C = x2.shape[1]
    rows = _rows(x2, perm)
    seg = segment_ids(ptr, rows.numel())
    xs = x2.index_select(0, rows)
    idx = seg[:, None].expand(-1, C)
    mx = x2.new_full((S, C), float("-inf")).scatter_reduce(
        0, idx, xs.detach(), "amax", include_self=True
    )
    mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
    shifted = xs - mx.index_select(0, seg)
    ex = shifted.exp()
    den = x2.new_zeros((S, C)).index_add(0, seg, ex)
    if log:
        ys = shifted - den.index_select(0, seg).log()
    else:
        ys = ex / den.index_select(0, seg)
    out = torch.zeros_like(x2).index_copy(0, rows, ys)
    return out[:, 0] if squeeze else out


def segment_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """Softmax of x within each segment (x is (E,) or (E, C); per channel)."""
    return _segment_softmax(x, ptr, perm, log=False)


def segment_log_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """log of segment_softmax, computed stably."""
    return _segment_softmax(x, ptr, perm, log=True)
