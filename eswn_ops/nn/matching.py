"""Helpers on ESWN's per-edge scores: dense view, argmax matches, dual-softmax probabilities."""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from eswn_ops import _ops
from eswn_ops._validate import trusted_indices
from eswn_ops.edge_set import EdgeSet


def dense_scores(scores: Tensor, edges: EdgeSet, fill: float = 0.0):
    """Per-pair dense score matrices (0, or ``fill``, off the edge set): (B, N, M) when all
    pairs have equal sizes, else a list of (N_b, M_b)."""
    return edges.dense(scores, fill)


def argmax_matches(scores: Tensor, edges: EdgeSet, mutual: bool = False) -> Tuple[Tensor, Tensor]:
    """(match_a (NA,), match_b (NB,)): for each A-node the B-node of its best-scoring edge and
    vice versa; -1 for a node with no edge (ties: the smaller partner id). ``mutual=True``
    keeps only pairs that choose each other."""
    with trusted_indices():
        _, arg_a = _ops.segment_max(scores.detach(), edges.row_ptr)
        _, arg_b = _ops.segment_max(scores.detach(), edges.col_ptr, edges.col_perm)
    if edges.num_edges == 0:
        return (torch.full((edges.num_a,), -1, dtype=torch.long, device=scores.device),
                torch.full((edges.num_b,), -1, dtype=torch.long, device=scores.device))
    match_a = torch.where(arg_a >= 0, edges.dst[arg_a.clamp(min=0)], torch.full_like(arg_a, -1))
    match_b = torch.where(arg_b >= 0, edges.src[arg_b.clamp(min=0)], torch.full_like(arg_b, -1))
    if mutual:
        back = match_b[match_a.clamp(min=0)]
        ok_a = (match_a >= 0) & (back == torch.arange(match_a.numel(), device=match_a.device))
        fwd = match_a[match_b.clamp(min=0)]
        ok_b = (match_b >= 0) & (fwd == torch.arange(match_b.numel(), device=match_b.device))
        match_a = torch.where(ok_a, match_a, torch.full_like(match_a, -1))
        match_b = torch.where(ok_b, match_b, torch.full_like(match_b, -1))
    return match_a, match_b


def dual_softmax(scores: Tensor, edges: EdgeSet, temperature: float = 1.0) -> Tensor:
    """Per-edge probabilities softmax_row(s / t) * softmax_col(s / t) over the edge set."""
    s = scores / temperature
    with trusted_indices():
        row = _ops.segment_softmax(s, edges.row_ptr)
        col = _ops.segment_softmax(s, edges.col_ptr, edges.col_perm)
    return row * col
