"""Supervised matching loss for ESWN scores with given ground-truth correspondences.

matching_nll: for each ground-truth pair (n, m) that is an edge e of the set, the negative
log-likelihood of e among n's edges (a log-softmax over row n) plus among m's edges (over
column m), averaged over the pairs. True pairs outside the selected edges cannot be scored;
``missing`` says what to do with them:
  "error"  (default) raise ValueError with their count: the caller should have added them,
           e.g. ``ESWN(...)(fa, fb, ptr_a, ptr_b, extra_edges=(gt_src, gt_dst))`` in training,
           which puts every true pair in the edge set (its distance is still computed, so the
           extractor keeps learning to pull it inside r);
  "ignore" leave them out of the loss (their count is returned in the info dict).
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
from torch import Tensor

from eswn_ops import _ops
from eswn_ops._validate import trusted_indices
from eswn_ops.edge_set import EdgeSet


def matching_nll(scores: Tensor, edges: EdgeSet, gt_src: Tensor, gt_dst: Tensor,
                 missing: str = "error") -> Tuple[Tensor, Dict[str, int]]:
    if missing not in ("error", "ignore"):
        raise ValueError(f"missing must be 'error' or 'ignore', got {missing!r}")
    if scores.dim() != 1 or scores.shape[0] != edges.num_edges:
        raise ValueError(f"scores must be (E,) with E = {edges.num_edges}, got "
                         f"{tuple(scores.shape)}")
    e = edges.find(gt_src, gt_dst)
    found = e >= 0
    n_missing = int((~found).sum())
    if n_missing and missing == "error":
        raise ValueError(f"{n_missing} ground-truth pairs are not in the edge set; pass them "
                         f"as extra_edges when scoring, or use missing='ignore'")
    e = e[found]
    info = {"pairs": int(found.numel()), "missing": n_missing}
    if e.numel() == 0:
        return scores.sum() * 0.0, info
    with trusted_indices():
        lr = _ops.segment_log_softmax(scores, edges.row_ptr)
        lc = _ops.segment_log_softmax(scores, edges.col_ptr, edges.col_perm)
    loss = -(lr.index_select(0, e) + lc.index_select(0, e)).mean() * 0.5
    return loss, info
