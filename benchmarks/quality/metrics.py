"""Metrics of the paper (section 4.1) and CorrNet3D's Corr (section 4.4), per pair.

Notation: a pair has source points xa (N, 3), target points xb (M, 3), W_gt(p) = flow_a
(N, 3), the noiseless position of every A point on the target side, and ground truth
gt (G, 2) index pairs (points of A and B from the same surface point).

- IR (inlier ratio): over the predicted correspondences K_pred = {(p, q)},
  IR = mean [ ||W_gt(p) - q||_2 < tau ]. A pair with no prediction scores IR = 0.
- NFMR (non-rigid feature matching recall, Lepard / 4DMatch): over the ground-truth matches
  K_gt = {(u, v)} with v = W_gt(u), the predicted flow is interpolated at u from the k = 3
  nearest predicted source points A_i with flows F_i = q_i - p_i by inverse-distance weights,
  Gamma(u) = sum_i F_i / ||u - A_i|| / sum_i 1 / ||u - A_i||, and
  NFMR = mean [ ||u + Gamma(u) - v||_2 < tau ].
  (The paper prints [||Gamma(u) - v|| < sigma] with a typo'd weight ||p - A_i||; Lepard's code
  warps u by the interpolated flow, which is what is implemented.) No prediction: NFMR = 0.
- Corr (CorrNet3D): for every gt pair (n, m), the per-A-point prediction match_a[n] is correct
  at tolerance t when ||xb[match_a[n]] - xb[m]||_2 <= t * dist_max, dist_max = the diameter
  of xa; Corr(t) = fraction of gt pairs correct (t = 0: the exact partner). A point without a
  prediction counts as wrong.
"""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np


def pred_pairs(match: np.ndarray) -> np.ndarray:
    """(P, 2) (a, b) pairs from a (N,) match vector with -1 for none."""
    a = np.nonzero(match >= 0)[0]
    return np.stack([a, match[a]], 1).astype(np.int64)


def inlier_ratio(xb, flow_a, pred: np.ndarray, tau: float) -> float:
    if len(pred) == 0:
        return 0.0
    d = np.linalg.norm(flow_a[pred[:, 0]] - xb[pred[:, 1]], axis=1)
    return float((d < tau).mean())


def nfmr(xa, xb, flow_a, pred: np.ndarray, gt: np.ndarray, tau: float, k: int = 3) -> float:
    if len(gt) == 0:
        return float("nan")
    if len(pred) == 0:
        return 0.0
    u = xa[gt[:, 0]]
    v = flow_a[gt[:, 0]]
    anchors = xa[pred[:, 0]]
    flows = xb[pred[:, 1]] - anchors
    d = np.linalg.norm(u[:, None, :] - anchors[None, :, :], axis=2)  # (G, P)
    kk = min(k, len(pred))
    nn_idx = np.argpartition(d, kk - 1, axis=1)[:, :kk]
    nd = np.take_along_axis(d, nn_idx, 1)
    w = 1.0 / np.maximum(nd, 1e-8)
    gamma = (flows[nn_idx] * w[..., None]).sum(1) / w.sum(1, keepdims=True)
    return float((np.linalg.norm(u + gamma - v, axis=1) < tau).mean())


def diameter(x) -> float:
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    return float(d.max())


def corr(xa, xb, match_a: np.ndarray, gt: np.ndarray, tols: Sequence[float]) -> Dict[float, float]:
    if len(gt) == 0:
        return {t: float("nan") for t in tols}
    dmax = diameter(xa)
    pm = match_a[gt[:, 0]]
    ok = pm >= 0
    err = np.full(len(gt), np.inf)
    err[ok] = np.linalg.norm(xb[pm[ok]] - xb[gt[ok, 1]], axis=1)
    return {t: float((err <= t * dmax).mean()) for t in tols}


def pair_metrics(xa, xb, flow_a, gt, match_a, mutual_a, tau: float, tols: Sequence[float]):
    """All metrics of one pair; predicted correspondences K_pred = the mutual matches."""
    pred = pred_pairs(mutual_a)
    out = {"IR": inlier_ratio(xb, flow_a, pred, tau), "NFMR": nfmr(xa, xb, flow_a, pred, gt, tau),
           "n_pred": float(len(pred))}
    for t, v in corr(xa, xb, match_a, gt, tols).items():
        out[f"Corr@{t:g}"] = v
    return out


def mean_metrics(rows) -> Dict[str, float]:
    keys = rows[0].keys()
    return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
