"""A small DGCNN-style point feature extractor (edge convolutions on kNN graphs).

EdgeConv (Wang et al., DGCNN): h_i = max_{j in knn(i)} MLP(cat(x_i, x_j - x_i)). The first
layer's graph is the kNN graph of the 3D points; later layers rebuild it in feature space
("dynamic" graph) when ``dynamic=True``. The per-layer outputs are concatenated and mapped by
a pointwise MLP to ``out_channels``. Input (B, N, 3) -> output (B, N, C).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn


def knn(x: Tensor, k: int) -> Tensor:
    """(B, N, k) indices of each point's k nearest rows of x (B, N, D), itself included."""
    d = torch.cdist(x, x)
    return d.topk(min(k, x.shape[1]), dim=-1, largest=False).indices


def gather_neighbors(x: Tensor, idx: Tensor) -> Tensor:
    """x (B, N, C), idx (B, N, k) -> (B, N, k, C)."""
    b, n, k = idx.shape
    flat = idx.reshape(b, n * k, 1).expand(-1, -1, x.shape[-1])
    return x.gather(1, flat).reshape(b, n, k, x.shape[-1])


class EdgeConv(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * cin, cout), nn.LayerNorm(cout), nn.LeakyReLU(0.2),
                                 nn.Linear(cout, cout))
        self.norm = nn.LayerNorm(cout)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: Tensor, idx: Tensor) -> Tensor:
        nb = gather_neighbors(x, idx)
        xi = x.unsqueeze(2).expand_as(nb)
        h = self.mlp(torch.cat([xi, nb - xi], -1)).max(dim=2).values
        return self.act(self.norm(h))


class DGCNN(nn.Module):
    def __init__(self, out_channels: int = 64, widths: Sequence[int] = (32, 32, 64), k: int = 16,
                 dynamic: bool = False):
        super().__init__()
        self.k = k
        self.dynamic = dynamic
        convs, cin = [], 3
        for w in widths:
            convs.append(EdgeConv(cin, w))
            cin = w
        self.convs = nn.ModuleList(convs)
        tot = sum(widths)
        self.head = nn.Sequential(nn.Linear(tot, 2 * out_channels), nn.LeakyReLU(0.2),
                                  nn.Linear(2 * out_channels, out_channels))
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> Tensor:
        idx = knn(x, self.k)
        feats, h = [], x
        for i, conv in enumerate(self.convs):
            if self.dynamic and i > 0:
                idx = knn(h, self.k)
            h = conv(h, idx)
            feats.append(h)
        return self.head(torch.cat(feats, -1))
