"""Edge selection composed of torch primitives (cdist + threshold [+ topk] + nonzero), as a user
would write it without this package: the baseline of ESWN(impl="torch"). It materialises each
pair's N_b x M_b distance matrix, which is what the compiled radius_edges avoids."""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from eswn_ops.reference import edge_distance


def torch_radius_edges(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
                       max_neighbors: Optional[int] = None) -> Tuple[Tensor, Tensor, Tensor]:
    pa = ptr_a.tolist()
    pb = ptr_b.tolist()
    srcs, dsts = [], []
    with torch.no_grad():
        for b in range(len(pa) - 1):
            a0, a1, b0, b1 = pa[b], pa[b + 1], pb[b], pb[b + 1]
            if a1 == a0 or b1 == b0:
                continue
            d = torch.cdist(xa[a0:a1], xb[b0:b1])
            keep = d <= r
            if max_neighbors is not None and max_neighbors < d.shape[1]:
                d = torch.where(keep, d, torch.full_like(d, float("inf")))
                idx = d.topk(max_neighbors, dim=1, largest=False).indices
                sel = torch.zeros_like(keep).scatter_(1, idx, True)
                keep = keep & sel
            n, m = keep.nonzero(as_tuple=True)
            srcs.append(n + a0)
            dsts.append(m + b0)
    empty = torch.zeros(0, dtype=torch.long, device=xa.device)
    src = torch.cat(srcs) if srcs else empty
    dst = torch.cat(dsts) if dsts else empty
    return src, dst, edge_distance(xa, xb, src, dst)
