"""The three matchers compared on top of the same extractor.

Every matcher takes padded features fa (B, N, C), fb (B, M, C) and offers
  loss(fa, fb, gt)   -> (scalar loss, info dict); gt: list of (G_b, 2) int64 (a, b) pairs
  predict(fa, fb)    -> (match_a, mutual_a), both (B, N) int64 local B indices, -1 = none:
                        match_a the per-A-point argmax, mutual_a only mutual argmax pairs.

- DualSoftmax: S = <f^A_n, f^B_m> / t on L2-normalised features with a learned temperature t
  (init 0.1, as in Lepard); P = softmax_row(S) * softmax_col(S); loss: the negative
  log-likelihood of the ground-truth pairs, -1/2 (log softmax_row + log softmax_col), the same
  form as ESWN's matching_nll. Predictions: mutual argmax of P.
- Sinkhorn: log-domain optimal transport WITH a dustbin row/column (SuperGlue's formulation:
  learned dustbin score alpha, marginals 1 for each point and N resp. M for the dustbins),
  ``iters`` iterations on S = <f^A, f^B> / t (normalised features, learned t). Loss: SuperGlue's
  NLL over gt pairs plus A and B points without a partner assigned to the dustbin. Predictions:
  mutual argmax inside the N x M block, dropped when the row's best entry is the dustbin.
- ESWN: eswn_ops.nn.ESWN on the raw features (distance part normalised inside ESWN); training
  adds the gt pairs with extra_edges and uses matching_nll; predictions argmax_matches (no gt
  at test time, so only radius edges can be predicted). ``train_negatives = k`` also adds k
  random partners per A point to the training edges: with the gt alone, every extra edge
  (distance > r) is correct, a shortcut the matcher learns instead of the task (measured: 84 %
  accuracy with the gt edges present at test time, 3 % without).
"""
from __future__ import annotations

import math
from typing import List, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from eswn_ops.nn import ESWN, argmax_matches, matching_nll


def _flat_gt(gt: List[Tensor], n: int, m: int, device=None) -> Tuple[Tensor, Tensor]:
    src = [g[:, 0] + b * n for b, g in enumerate(gt)]
    dst = [g[:, 1] + b * m for b, g in enumerate(gt)]
    if not src:
        z = torch.zeros(0, dtype=torch.long, device=device)
        return z, z
    return torch.cat(src).long(), torch.cat(dst).long()


def _mutual(score: Tensor, valid_a: Tensor = None) -> Tuple[Tensor, Tensor]:
    """score (B, N, M) -> (row argmax (B, N), mutual row argmax with -1 elsewhere)."""
    ra = score.argmax(2)
    cb = score.argmax(1)  # (B, M)
    back = cb.gather(1, ra)
    ok = back == torch.arange(score.shape[1], device=score.device)[None]
    if valid_a is not None:
        ok = ok & valid_a
    return ra, torch.where(ok, ra, torch.full_like(ra, -1))


class DualSoftmax(nn.Module):
    name = "dual_softmax"

    def __init__(self, in_channels: int, temperature: float = 0.1, learn_temperature: bool = True):
        super().__init__()
        t = torch.tensor(math.log(temperature))
        if learn_temperature:
            self.log_t = nn.Parameter(t)
        else:
            self.register_buffer("log_t", t)

    def logits(self, fa, fb):
        fa, fb = F.normalize(fa, dim=-1), F.normalize(fb, dim=-1)
        return torch.einsum("bnc,bmc->bnm", fa, fb) / self.log_t.exp()

    def loss(self, fa, fb, gt):
        s = self.logits(fa, fb)
        lr, lc = s.log_softmax(2), s.log_softmax(1)
        terms = [-(lr[b, g[:, 0], g[:, 1]] + lc[b, g[:, 0], g[:, 1]]) * 0.5
                 for b, g in enumerate(gt) if len(g)]
        loss = torch.cat(terms).mean() if terms else s.sum() * 0
        return loss, {"temperature": self.log_t.exp().item()}

    @torch.no_grad()
    def predict(self, fa, fb):
        s = self.logits(fa, fb)
        p = s.softmax(2) * s.softmax(1)
        return _mutual(p)


def log_sinkhorn_dustbin(s: Tensor, alpha: Tensor, iters: int) -> Tensor:
    """Log-domain Sinkhorn on the (B, N+1, M+1) coupling with a dustbin of score alpha;
    returns the log assignment (SuperGlue's log_optimal_transport)."""
    b, n, m = s.shape
    a = alpha.expand(b, 1, 1)
    z = torch.cat([torch.cat([s, a.expand(b, n, 1)], 2),
                   torch.cat([a.expand(b, 1, m), a], 2)], 1)
    norm = -math.log(n + m)
    log_mu = torch.cat([s.new_full((n,), norm), s.new_full((1,), math.log(m) + norm)])
    log_nu = torch.cat([s.new_full((m,), norm), s.new_full((1,), math.log(n) + norm)])
    u = s.new_zeros(b, n + 1)
    v = s.new_zeros(b, m + 1)
    for _ in range(iters):
        u = log_mu[None] - torch.logsumexp(z + v[:, None, :], dim=2)
        v = log_nu[None] - torch.logsumexp(z + u[:, :, None], dim=1)
    return z + u[:, :, None] + v[:, None, :] - norm


class Sinkhorn(nn.Module):
    name = "sinkhorn"

    def __init__(self, in_channels: int, iters: int = 20, temperature: float = 0.1,
                 dustbin: float = 1.0):
        super().__init__()
        self.iters = iters
        self.log_t = nn.Parameter(torch.tensor(math.log(temperature)))
        self.alpha = nn.Parameter(torch.tensor(float(dustbin)))

    def log_assign(self, fa, fb):
        fa, fb = F.normalize(fa, dim=-1), F.normalize(fb, dim=-1)
        s = torch.einsum("bnc,bmc->bnm", fa, fb) / self.log_t.exp()
        return log_sinkhorn_dustbin(s, self.alpha, self.iters)

    def loss(self, fa, fb, gt):
        z = self.log_assign(fa, fb)
        n, m = fa.shape[1], fb.shape[1]
        terms = []
        for b, g in enumerate(gt):
            ma = torch.ones(n, dtype=torch.bool, device=fa.device)
            mb = torch.ones(m, dtype=torch.bool, device=fa.device)
            if len(g):
                terms.append(-z[b, g[:, 0], g[:, 1]])
                ma[g[:, 0]] = False
                mb[g[:, 1]] = False
            terms.append(-z[b, :n][ma, m])
            terms.append(-z[b, n, :m][mb])
        loss = torch.cat(terms).mean()
        return loss, {"temperature": self.log_t.exp().item(), "alpha": self.alpha.item()}

    @torch.no_grad()
    def predict(self, fa, fb):
        z = self.log_assign(fa, fb)
        n, m = fa.shape[1], fb.shape[1]
        not_bin = z[:, :n, :].argmax(2) < m
        return _mutual(z[:, :n, :m], not_bin)


class ESWNMatcher(nn.Module):
    name = "eswn"

    def __init__(self, in_channels: int, radius: float = 0.5, split: int = 16, layers: int = 10,
                 channels: int = 16, max_neighbors=None, max_edges=None,
                 memory_efficient: bool = False, train_negatives: int = 0):
        super().__init__()
        self.train_negatives = train_negatives
        self.net = ESWN(in_channels, split=split, layers=layers, channels=channels,
                        radius=radius, max_neighbors=max_neighbors, max_edges=max_edges,
                        memory_efficient=memory_efficient)

    @staticmethod
    def _flat(fa, fb):
        b, n, c = fa.shape
        m = fb.shape[1]
        ptr_a = torch.arange(b + 1, device=fa.device) * n
        ptr_b = torch.arange(b + 1, device=fa.device) * m
        return fa.reshape(b * n, c), fb.reshape(b * m, c), ptr_a, ptr_b

    def loss(self, fa, fb, gt):
        n, m = fa.shape[1], fb.shape[1]
        xa, xb, pa, pb = self._flat(fa, fb)
        gs, gd = _flat_gt(gt, n, m, fa.device)
        es, ed = gs, gd
        if self.train_negatives > 0:
            es, ed = self._with_negatives(gs, gd, fa.shape[0], n, m, fa.device)
        scores, edges = self.net(xa, xb, pa, pb, extra_edges=(es, ed))
        loss, info = matching_nll(scores, edges, gs, gd)
        info = {"edges": int(edges.num_edges),
                "edges_per_point": edges.num_edges / max(1, xa.shape[0])}
        return loss, info

    def _with_negatives(self, gs, gd, b, n, m, device):
        """gt pairs plus ``train_negatives`` random partners of every A point (same pair).
        Without them every extra edge beyond r is a gt pair, and the matcher learns the
        shortcut "distance > r means correct", which never occurs at test time."""
        k = self.train_negatives
        src = torch.arange(b * n, device=device).repeat_interleave(k)
        dst = torch.randint(0, m, (b * n * k,), device=device) + (src // n) * m
        return torch.cat([gs, src]), torch.cat([gd, dst])

    @torch.no_grad()
    def predict(self, fa, fb):
        b, n, _ = fa.shape
        m = fb.shape[1]
        xa, xb, pa, pb = self._flat(fa, fb)
        scores, edges = self.net(xa, xb, pa, pb)
        self.last_edges = int(edges.num_edges)
        if edges.num_edges == 0:  # argmax_matches cannot index an empty edge set
            none = torch.full((b, n), -1, dtype=torch.long, device=fa.device)
            return none, none.clone()
        ma, _ = argmax_matches(scores, edges, mutual=False)
        mm, _ = argmax_matches(scores, edges, mutual=True)
        off = (torch.arange(b, device=fa.device) * m)[:, None]

        def local(x):
            x = x.reshape(b, n)
            return torch.where(x >= 0, x - off, x)

        return local(ma), local(mm)


MATCHERS = {"dual_softmax": DualSoftmax, "sinkhorn": Sinkhorn, "eswn": ESWNMatcher}
