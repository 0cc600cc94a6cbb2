"""DenseWeaveNet: the original WeaveNet on (B, N, M, C) edge tensors, the memory baseline.

Same parameters as ESWN (WeaveLayer / OutputLayer, same names), so ``load_state_dict`` moves
weights one to one; with ESWN(radius=None, cross="transpose") both compute the same function.
Edge features are kept in one (n, m) layout for both streams: z_ab for stream A and z_ba^T for
stream B; stream A max-pools over the M axis, stream B over the N axis.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from eswn_ops import _validate as V
from eswn_ops.nn.eswn import WeaveLayer, split_features, weave_layers


def _pairwise_distance(a: Tensor, b: Tensor) -> Tensor:
    """(B, N, D), (B, M, D) -> (B, N, M) distances by direct differences, gradient 0 at 0."""
    diff = a[:, :, None, :] - b[:, None, :, :]
    sq = (diff * diff).sum(-1)
    pos = sq > 0
    return torch.where(pos, torch.where(pos, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))


class DenseWeaveNet(nn.Module):
    """WeaveNet on dense edge tensors (every pair an edge, cross-concatenation by transpose).

    Args mirror ESWN: in_channels, split (D_s or None), layers, channels, normalize.
    """

    def __init__(self, in_channels: int, split: Optional[int] = 16, layers: int = 10,
                 channels: int = 16, normalize: bool = True):
        super().__init__()
        self.layers, self.out = weave_layers(in_channels, split, layers, channels)
        self.in_channels = in_channels
        self.split = split
        self.normalize = normalize

    @staticmethod
    def _bn(x: Tensor, bn: nn.BatchNorm1d) -> Tensor:
        shape = x.shape
        return bn(x.reshape(-1, shape[-1])).reshape(shape)

    def _stream(self, layer: WeaveLayer, z: Tensor, axis: int, bn: nn.BatchNorm1d) -> Tensor:
        u = layer.phi1(z)
        h = u.max(dim=axis, keepdim=True).values.expand_as(u)
        v = layer.phi2(torch.cat([z, h], -1))
        return layer.act(self._bn(v, bn))

    def forward(self, fa: Tensor, fb: Tensor) -> Tensor:
        """fa (B, N, C), fb (B, M, C) -> correspondence scores P (B, N, M)."""
        V.features(fa, "fa", (3,))
        V.features(fb, "fb", (3,))
        if fa.shape[0] != fb.shape[0]:
            raise ValueError(f"fa and fb must have the same batch size, got {fa.shape[0]} and "
                             f"{fb.shape[0]}")
        B, N, C = fa.shape
        M = fb.shape[1]
        fa_dis, fa_pt = split_features(fa.reshape(B * N, C), self.split, self.normalize)
        fb_dis, fb_pt = split_features(fb.reshape(B * M, C), self.split, self.normalize)
        fa_dis, fa_pt = fa_dis.reshape(B, N, -1), fa_pt.reshape(B, N, -1)
        fb_dis, fb_pt = fb_dis.reshape(B, M, -1), fb_pt.reshape(B, M, -1)
        d = _pairwise_distance(fa_dis, fb_dis)[..., None]
        a = fa_pt[:, :, None, :].expand(B, N, M, fa_pt.shape[-1])
        b = fb_pt[:, None, :, :].expand(B, N, M, fb_pt.shape[-1])
        z_ab = torch.cat([a, d, b], -1)
        z_ba_t = torch.cat([b, d, a], -1)
        for i, layer in enumerate(self.layers):
            if i > 0:  # CrossConcat: z_ab' = cat(g_ab, g_ba^T), z_ba^T' = cat(g_ba^T, g_ab)
                z_ab = torch.cat([g_ab, g_ba_t], -1)
                z_ba_t = torch.cat([g_ba_t, g_ab], -1)
            g_ab = self._stream(layer, z_ab, 2, layer.bn_a)      # max over the M axis
            g_ba_t = self._stream(layer, z_ba_t, 1, layer.bn_b)  # max over the N axis
        o = self.out
        s_a = self._bn(o.linear(g_ab), o.bn_a)
        s_b = self._bn(o.linear(g_ba_t), o.bn_b)
        return ((s_a + s_b) * 0.5)[..., 0]
