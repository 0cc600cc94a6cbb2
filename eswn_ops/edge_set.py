"""EdgeSet: a batch of bipartite graphs as one canonical COO edge list plus its CSR/CSC views.

Built once per forward and shared by every layer and both streams (DESIGN.md section 1):
``src``/``dst`` sorted by (src, dst); ``row_ptr`` (CSR over src), ``col_perm`` (the permutation
ordering edges by (dst, src)) and ``col_ptr`` (CSR over dst); ``ptr_a``/``ptr_b`` the per-pair
node offsets. Building one validates every index (O(E)), so the ops called with its tensors
skip their own value checks.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Tuple

import torch
from torch import Tensor

from eswn_ops import _validate as V

__all__ = ["EdgeSet", "pad_to_flat", "flat_to_pad"]


def _offsets(counts: Tensor) -> Tensor:
    out = torch.zeros(counts.numel() + 1, dtype=torch.long, device=counts.device)
    torch.cumsum(counts, 0, out=out[1:])
    return out


@dataclass(frozen=True)
class EdgeSet:
    src: Tensor
    dst: Tensor
    row_ptr: Tensor
    col_perm: Tensor
    col_ptr: Tensor
    ptr_a: Tensor
    ptr_b: Tensor
    dist: Optional[Tensor] = None

    # ---------------------------------------------------------------- construction
    @staticmethod
    def _derive(src: Tensor, dst: Tensor, ptr_a: Tensor, ptr_b: Tensor, num_a: int, num_b: int,
                dist: Optional[Tensor] = None) -> "EdgeSet":
        """src/dst must already be canonical (sorted by (src, dst)), int64."""
        # src is sorted: row_ptr[n] = first edge with src >= n (static shape, no bincount)
        row_ptr = torch.searchsorted(src, torch.arange(num_a + 1, device=src.device))
        # a stable sort by dst of a list sorted by (src, dst) orders it by (dst, src)
        dst_sorted, col_perm = torch.sort(dst, stable=True)
        col_ptr = torch.searchsorted(dst_sorted, torch.arange(num_b + 1, device=dst.device))
        return EdgeSet(src, dst, row_ptr, col_perm, col_ptr, ptr_a.long(), ptr_b.long(), dist)

    @classmethod
    def from_radius(cls, xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
                    max_neighbors: Optional[int] = None,
                    max_edges: Optional[int] = None) -> "EdgeSet":
        """Radius edge selection (eswn_ops.radius_edges); ``dist`` keeps the distances."""
        from eswn_ops._ops import radius_edges

        src, dst, dist = radius_edges(xa, xb, ptr_a, ptr_b, r, max_neighbors, max_edges)
        return cls._derive(src, dst, ptr_a, ptr_b, xa.shape[0], xb.shape[0], dist)

    @classmethod
    def from_coo(cls, src: Tensor, dst: Tensor, ptr_a: Tensor, ptr_b: Tensor) -> "EdgeSet":
        """From a user's edge list, in any order. Validated: ids in range, both ends in the
        same pair, no duplicates. Sorted into canonical (src, dst) order."""
        V.index(src, "src")
        V.index(dst, "dst")
        V.index(ptr_a, "ptr_a")
        V.index(ptr_b, "ptr_b")
        for t, n in ((dst, "dst"), (ptr_a, "ptr_a"), (ptr_b, "ptr_b")):
            V.same_device(src, "src", t, n)
        if src.numel() != dst.numel():
            raise ValueError(f"src and dst must have the same length, got {src.numel()} and "
                             f"{dst.numel()}")
        if ptr_a.numel() != ptr_b.numel():
            raise ValueError(f"ptr_a and ptr_b must describe the same number of pairs, got "
                             f"{ptr_a.numel() - 1} and {ptr_b.numel() - 1}")
        num_a = int(ptr_a[-1]) if ptr_a.numel() else 0
        num_b = int(ptr_b[-1]) if ptr_b.numel() else 0
        with torch.no_grad():
            # value checks of the offsets themselves (always: EdgeSet is the trust anchor)
            _check_ptr_always(ptr_a, "ptr_a", num_a)
            _check_ptr_always(ptr_b, "ptr_b", num_b)
            src = src.long()
            dst = dst.long()
            if src.numel():
                if int(src.min()) < 0 or int(src.max()) >= num_a:
                    raise IndexError(f"src holds A-node ids out of range [0, {num_a}): min "
                                     f"{int(src.min())}, max {int(src.max())}")
                if int(dst.min()) < 0 or int(dst.max()) >= num_b:
                    raise IndexError(f"dst holds B-node ids out of range [0, {num_b}): min "
                                     f"{int(dst.min())}, max {int(dst.max())}")
                pair_a = torch.searchsorted(ptr_a.long(), src, right=True) - 1
                pair_b = torch.searchsorted(ptr_b.long(), dst, right=True) - 1
                cross = pair_a != pair_b
                if bool(cross.any()):
                    i = int(cross.nonzero()[0, 0])
                    raise ValueError(
                        f"edge {i} joins A-node {int(src[i])} (pair {int(pair_a[i])}) and "
                        f"B-node {int(dst[i])} (pair {int(pair_b[i])}): src and dst must lie "
                        f"in the same pair"
                    )
                key = src * max(num_b, 1) + dst
                key, order = torch.sort(key, stable=True)
                dup = key[1:] == key[:-1]
                if bool(dup.any()):
                    i = int(dup.nonzero()[0, 0])
                    raise ValueError(f"duplicate edge ({int(key[i]) // max(num_b, 1)}, "
                                     f"{int(key[i]) % max(num_b, 1)}) in src/dst")
                src = src.index_select(0, order)
                dst = dst.index_select(0, order)
        return cls._derive(src, dst, ptr_a, ptr_b, num_a, num_b)

    @classmethod
    def full(cls, ptr_a: Tensor, ptr_b: Tensor) -> "EdgeSet":
        """Every (n, m) of each pair (edge selection off)."""
        V.index(ptr_a, "ptr_a")
        V.index(ptr_b, "ptr_b")
        pa = ptr_a.long().tolist()
        pb = ptr_b.long().tolist()
        if len(pa) != len(pb):
            raise ValueError("ptr_a and ptr_b must describe the same number of pairs")
        srcs, dsts = [], []
        dev = ptr_a.device
        for b in range(len(pa) - 1):
            n = torch.arange(pa[b], pa[b + 1], device=dev)
            m = torch.arange(pb[b], pb[b + 1], device=dev)
            srcs.append(n.repeat_interleave(m.numel()))
            dsts.append(m.repeat(n.numel()))
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        src = torch.cat(srcs) if srcs else empty
        dst = torch.cat(dsts) if dsts else empty
        return cls._derive(src, dst, ptr_a, ptr_b, pa[-1], pb[-1])

    # ---------------------------------------------------------------- views and helpers
    @property
    def num_edges(self) -> int:
        return self.src.numel()

    @property
    def num_a(self) -> int:
        return self.row_ptr.numel() - 1

    @property
    def num_b(self) -> int:
        return self.col_ptr.numel() - 1

    @property
    def num_pairs(self) -> int:
        return self.ptr_a.numel() - 1

    def pair_of_edge(self) -> Tensor:
        """The pair index b of every edge."""
        return torch.searchsorted(self.ptr_a, self.src, right=True) - 1

    def with_dist(self, dist: Tensor) -> "EdgeSet":
        return replace(self, dist=dist)

    def union(self, src: Tensor, dst: Tensor) -> "EdgeSet":
        """This edge set plus the given (src, dst) pairs (duplicates of existing edges and among
        the given ones are merged). ``dist`` is dropped: recompute it for the new set."""
        s = torch.cat([self.src, src.long().to(self.src.device)])
        d = torch.cat([self.dst, dst.long().to(self.src.device)])
        nb = max(self.num_b, 1)
        key = torch.unique(s * nb + d)  # sorted, so canonical
        merged = EdgeSet.from_coo(key // nb, key % nb, self.ptr_a, self.ptr_b)
        return merged

    def to(self, device) -> "EdgeSet":
        kw = {f: getattr(self, f).to(device) for f in
              ("src", "dst", "row_ptr", "col_perm", "col_ptr", "ptr_a", "ptr_b")}
        return EdgeSet(dist=None if self.dist is None else self.dist.to(device), **kw)

    def find(self, src: Tensor, dst: Tensor) -> Tensor:
        """Edge index of each (src, dst) pair, or -1 where the pair is not an edge."""
        nb = max(self.num_b, 1)
        keys = self.src * nb + self.dst
        q = src.long() * nb + dst.long()
        pos = torch.searchsorted(keys, q)
        ok = pos < keys.numel()
        posc = pos.clamp(max=max(keys.numel() - 1, 0))
        if keys.numel():
            ok = ok & (keys.index_select(0, posc) == q)
        else:
            ok = torch.zeros_like(q, dtype=torch.bool)
        return torch.where(ok, posc, torch.full_like(posc, -1))

    def dense(self, values: Tensor, fill: float = 0.0):
        """Scatter per-edge values into per-pair dense matrices: a (B, N, M, ...) tensor when
        every pair has the same sizes, else a list of (N_b, M_b, ...) tensors."""
        pa = self.ptr_a.tolist()
        pb = self.ptr_b.tolist()
        pair = self.pair_of_edge()
        mats = []
        for b in range(len(pa) - 1):
            n, m = pa[b + 1] - pa[b], pb[b + 1] - pb[b]
            sel = (pair == b).nonzero()[:, 0]
            mat = values.new_full((n, m) + tuple(values.shape[1:]), fill)
            mat[self.src[sel] - pa[b], self.dst[sel] - pb[b]] = values[sel]
            mats.append(mat)
        sizes = {tuple(t.shape[:2]) for t in mats}
        if len(sizes) <= 1 and mats:
            return torch.stack(mats)
        return mats


def _check_ptr_always(p: Tensor, name: str, rows: int) -> None:
    p64 = p.long()
    if p64.numel() < 1:
        raise ValueError(f"{name} must hold at least one offset")
    if int(p64[0]) != 0:
        raise ValueError(f"{name} must start at 0, got {int(p64[0])}")
    if bool((p64[1:] < p64[:-1]).any()):
        raise ValueError(f"{name} must be non-decreasing")
    if int(p64[-1]) != rows:  # pragma: no cover - rows is ptr[-1] by construction
        raise ValueError(f"{name} must end at {rows}")


def pad_to_flat(x: Tensor, lengths: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """(B, N, C) padded features (+ optional per-pair lengths) -> flat (sum N_b, C) and ptr."""
    V.features(x, "x", (3,))
    B, N = x.shape[0], x.shape[1]
    if lengths is None:
        ptr = torch.arange(B + 1, device=x.device, dtype=torch.long) * N
        return x.reshape(B * N, x.shape[2]), ptr
    V.index(lengths, "lengths")
    if lengths.numel() != B:
        raise ValueError(f"lengths must have B = {B} entries, got {lengths.numel()}")
    lengths = lengths.long().to(x.device)
    if bool(((lengths < 0) | (lengths > N)).any()):
        raise ValueError(f"lengths must lie in [0, {N}]")
    mask = torch.arange(N, device=x.device)[None, :] < lengths[:, None]
    return x[mask], _offsets(lengths)


def flat_to_pad(x: Tensor, ptr: Tensor, fill: float = 0.0) -> Tensor:
    """Flat (sum N_b, ...) rows + ptr -> (B, max N_b, ...) padded with ``fill``."""
    counts = (ptr[1:] - ptr[:-1]).long()
    B = counts.numel()
    N = int(counts.max()) if B else 0
    out = x.new_full((B, N) + tuple(x.shape[1:]), fill)
    mask = torch.arange(N, device=x.device)[None, :] < counts[:, None].to(x.device)
    out[mask] = x
    return out
