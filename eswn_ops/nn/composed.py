"""Edge selection composed of torch primitives (cdist + threshold [+ topk] + nonzero), as a user
would write it without this package: the baseline of ESWN(impl="torch"). It materialises each
pair's N_b x M_b distance matrix, which is what the compiled radius_edges avoids."""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from eswn_ops.reference import edge_distance, pair_edges


def torch_radius_edges(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
                       max_neighbors: Optional[int] = None) -> Tuple[Tensor, Tensor, Tensor]:
    def keep(da: Tensor, db: Tensor) -> Tensor:
        d = torch.cdist(da, db)
        kept = d <= r
        if max_neighbors is not None and max_neighbors < d.shape[1]:
            d = torch.where(kept, d, torch.full_like(d, float("inf")))
            idx = d.topk(max_neighbors, dim=1, largest=False).indices
            kept = kept & torch.zeros_like(kept).scatter_(1, idx, True)
        return kept

    src, dst = pair_edges(xa, xb, ptr_a, ptr_b, keep)
    return src, dst, edge_distance(xa, xb, src, dst)
