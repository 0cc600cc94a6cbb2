"""ESWN, the Edge-Selective WeaveNet matcher (DESIGN.md section 3), over an EdgeSet."""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from eswn_ops import _validate as V
from eswn_ops.edge_set import EdgeSet, pad_to_flat
from eswn_ops.nn.functional import EswnOps, Stream, TorchOps, batch_norm, cross, recompute
from eswn_ops.nn.functional import weave_stream
from eswn_ops.nn.composed import torch_radius_edges
from eswn_ops.nn.graphs import GraphCache
from eswn_ops.reference import edge_distance


class WeaveLayer(nn.Module):
    """Parameters of one feature-weaving layer: phi1, phi2 shared by both streams, one
    BatchNorm per stream, one PReLU parameter. Shared by ESWN and DenseWeaveNet, so their
    state dicts match one to one."""

    def __init__(self, cin: int, cmid: int, cout: int):
        super().__init__()
        self.phi1 = nn.Linear(cin, cmid)
        self.phi2 = nn.Linear(cin + cmid, cout)
        self.bn_a = nn.BatchNorm1d(cout)
        self.bn_b = nn.BatchNorm1d(cout)
        self.act = nn.PReLU()

    def tensors(self):
        return (self.phi1.weight, self.phi1.bias, self.phi2.weight, self.phi2.bias,
                self.bn_a.weight, self.bn_a.bias, self.bn_b.weight, self.bn_b.bias,
                self.act.weight)


class OutputLayer(nn.Module):
    """Linear Cout -> 1 without bias (shared by the streams, as the weaving weights are), then
    one BatchNorm(1) per stream, no activation."""

    def __init__(self, cout: int):
        super().__init__()
        self.linear = nn.Linear(cout, 1, bias=False)
        self.bn_a = nn.BatchNorm1d(1)
        self.bn_b = nn.BatchNorm1d(1)


def weave_layers(in_channels: int, split: Optional[int], layers: int,
                 channels: int) -> Tuple[nn.ModuleList, OutputLayer]:
    """The L weaving layers and the output layer of ESWN and DenseWeaveNet, after checking their
    sizes. Layer 1 takes the edge input [pa, pb, d] (2 D_s + 1 channels, D_s = split, or
    in_channels without splitting), every later layer the 2 * channels of [z, cross(z)]."""
    if in_channels < 1:
        raise ValueError(f"in_channels must be >= 1, got {in_channels}")
    if split is not None and not (0 < split < in_channels):
        raise ValueError(f"split must be in (0, in_channels={in_channels}) or None, "
                         f"got {split}")
    if layers < 1:
        raise ValueError(f"layers must be >= 1, got {layers}")
    if channels < 1:
        raise ValueError(f"channels must be >= 1, got {channels}")
    pt = in_channels if split is None else split
    cin = 2 * pt + 1
    mods = []
    for _ in range(layers):
        mods.append(WeaveLayer(cin, channels, channels))
        cin = 2 * channels
    return nn.ModuleList(mods), OutputLayer(channels)


class MatchResult(NamedTuple):
    scores: Tensor  # (E,) P[e] = (sA[e] + sB[e]) / 2
    edges: EdgeSet


def split_features(f: Tensor, split: Optional[int], normalize: bool) -> Tuple[Tensor, Tensor]:
    """f = [f_dis | f_pt] with the last ``split`` channels the point part. Without splitting
    the whole feature plays both parts."""
    if split is None:
        dis, pt = f, f
    else:
        dis, pt = f[:, : f.shape[1] - split], f[:, f.shape[1] - split:]
    if normalize:
        dis = F.normalize(dis, dim=1)
    return dis, pt


class ESWN(nn.Module):
    """Edge-Selective WeaveNet matcher.

    Args:
        in_channels: C of the input features fa (NA, C), fb (NB, C).
        split: D_s, the point-part channels (the rest is the distance part); None turns
            feature splitting off (the whole features are both parts).
        layers: L feature-weaving layers. channels: their edge feature width.
        radius: r of the edge selection on the distance parts; None keeps every pair.
        cross: "mean" (DESIGN.md, default: zA' = cat(gA, mean of gB over each B-node's edges)),
            "mean_src" (the paper's equation: mean over the A-node's edges) or "transpose"
            (the original WeaveNet; exact since E^A = E^B).
        normalize: L2-normalise the distance part before measuring distances.
        max_neighbors / max_edges: passed to radius_edges.
        memory_efficient: save only each layer's inputs and recompute the layer in backward.
        impl: "eswn" (the package's ops) or "torch" (plain torch composition, the baseline).
        fused: "auto" (default) runs each weaving layer as one fused Triton layer (forward and
            backward, eswn_ops.triton.weave) on CUDA tensors when Triton is available and the
            cross mode is supported; True forces it (also on CPU under TRITON_INTERPRET=1);
            False always uses the composition of ops (with recompute if memory_efficient).
        cuda_graphs: replay the L fused weaving layers (forward and backward) from CUDA graphs,
            one set per edge-count bucket, cached in ``self.graph_cache``
            (eswn_ops.nn.graphs: padding, memory cost, when it runs eagerly instead). Needs the
            fused layer (impl="eswn", fused "auto" or True); off by default.
    """

    def __init__(self, in_channels: int, split: Optional[int] = 16, layers: int = 10,
                 channels: int = 16, radius: Optional[float] = 0.5, cross: str = "mean",
                 normalize: bool = True, max_neighbors: Optional[int] = None,
                 max_edges: Optional[int] = None, memory_efficient: bool = True,
                 impl: str = "eswn", fused="auto", cuda_graphs: bool = False):
        super().__init__()
        self.layers, self.out = weave_layers(in_channels, split, layers, channels)
        if cross not in ("mean", "mean_src", "transpose"):
            raise ValueError(f"cross must be 'mean', 'mean_src' or 'transpose', got {cross!r}")
        if impl not in ("eswn", "torch"):
            raise ValueError(f"impl must be 'eswn' or 'torch', got {impl!r}")
        if radius is not None:
            V.radius(radius)
        self.in_channels = in_channels
        self.split = split
        self.radius = radius
        self.cross = cross
        self.normalize = normalize
        self.max_neighbors = max_neighbors
        self.max_edges = max_edges
        self.memory_efficient = memory_efficient
        self.impl = impl
        if fused not in ("auto", True, False):
            raise ValueError(f"fused must be 'auto', True or False, got {fused!r}")
        self.fused = fused
        if cuda_graphs not in (True, False):
            raise ValueError(f"cuda_graphs must be True or False, got {cuda_graphs!r}")
        if cuda_graphs and (impl != "eswn" or fused is False):
            raise ValueError("cuda_graphs=True needs the fused layer (impl='eswn', fused "
                             "'auto' or True)")
        self.cuda_graphs = bool(cuda_graphs)
        self.graph_cache = GraphCache()  # empty until a graphed call; not in the state dict

    # ------------------------------------------------------------------ edges
    def select_edges(self, fa: Tensor, fb: Tensor, ptr_a: Tensor, ptr_b: Tensor,
                     extra_edges: Optional[Tuple[Tensor, Tensor]] = None):
        """(EdgeSet, dist, fa_pt, fb_pt): the radius edges on the distance parts (plus the
        given extra pairs), with differentiable distances."""
        fa_dis, fa_pt = split_features(fa, self.split, self.normalize)
        fb_dis, fb_pt = split_features(fb, self.split, self.normalize)
        r = math.inf if self.radius is None else self.radius
        if self.impl == "torch":  # the baseline: cdist + threshold + nonzero per pair
            src, dst, dist = torch_radius_edges(fa_dis, fb_dis, ptr_a, ptr_b, r,
                                                self.max_neighbors)
            es = EdgeSet._derive(src, dst, ptr_a, ptr_b, fa.shape[0], fb.shape[0], dist)
        else:
            es = EdgeSet.from_radius(fa_dis, fb_dis, ptr_a, ptr_b, r, self.max_neighbors,
                                     self.max_edges)
        dist = es.dist
        if extra_edges is not None:
            es = es.union(*extra_edges)
            dist = edge_distance(fa_dis, fb_dis, es.src, es.dst)
        return es, dist, fa_pt, fb_pt

    # ------------------------------------------------------------------ forward
    def forward(self, fa: Tensor, fb: Tensor, ptr_a: Optional[Tensor] = None,
                ptr_b: Optional[Tensor] = None,
                extra_edges: Optional[Tuple[Tensor, Tensor]] = None) -> MatchResult:
        """Score the selected edges.

        ``fa`` (NA, C) and ``fb`` (NB, C) with ``ptr_a``/``ptr_b``, or padded (B, N, C) and
        (B, M, C) (then ptr_a/ptr_b, if given, are per-pair lengths). ``extra_edges=(src, dst)``
        adds the given pairs to the edge set (e.g. the ground truth while training).
        Returns ``MatchResult(scores, edges)``.
        """
        V.features(fa, "fa", (2, 3))
        V.features(fb, "fb", (2, 3))
        if fa.dim() == 3 or fb.dim() == 3:
            if fa.dim() != 3 or fb.dim() != 3 or fa.shape[0] != fb.shape[0]:
                raise ValueError("padded input needs fa (B, N, C) and fb (B, M, C) with the same B")
            fa, ptr_a = pad_to_flat(fa, ptr_a)
            fb, ptr_b = pad_to_flat(fb, ptr_b)
        elif ptr_a is None or ptr_b is None:
            raise ValueError("ptr_a and ptr_b are required with flat (N, C) features")
        for f, n in ((fa, "fa"), (fb, "fb")):
            if f.shape[1] != self.in_channels:
                raise ValueError(f"{n} must have in_channels = {self.in_channels} channels, "
                                 f"got {f.shape[1]}")
        es, dist, fa_pt, fb_pt = self.select_edges(fa, fb, ptr_a, ptr_b, extra_edges)
        return MatchResult(self.score_edges(es, dist, fa_pt, fb_pt), es)

    def score_edges(self, es: EdgeSet, dist: Tensor, fa_pt: Tensor, fb_pt: Tensor) -> Tensor:
        """The weaving layers and the output layer on a given edge set."""
        if es.num_edges == 0:
            return dist.new_zeros(0) + 0 * (fa_pt.sum() + fb_pt.sum())
        ops = EswnOps if self.impl == "eswn" else TorchOps
        num_a, num_b = es.num_a, es.num_b
        mode = self.cross
        idx = (es.src, es.dst, es.row_ptr, es.col_ptr, es.col_perm)

        def streams(src, dst, row_ptr, col_ptr, col_perm):
            return (Stream(row_ptr, None, src, num_a), Stream(col_ptr, col_perm, dst, num_b))

        def run_layer(layer, zA, zB, sa, sb, p, update_stats):
            w1, b1, w2, b2, bnaw, bnab, bnbw, bnbb, pw = p
            gA = weave_stream(zA, sa, w1, b1, w2, b2, layer.bn_a, bnaw, bnab, pw, ops,
                              update_stats)
            gB = weave_stream(zB, sb, w1, b1, w2, b2, layer.bn_b, bnbw, bnbb, pw, ops,
                              update_stats)
            return gA, gB

        def first(fa_pt, fb_pt, dist, src, dst, row_ptr, col_ptr, col_perm, *p,
                  update_stats, layer):
            sa, sb = streams(src, dst, row_ptr, col_ptr, col_perm)
            a, b, d = fa_pt.index_select(0, src), fb_pt.index_select(0, dst), dist[:, None]
            zA = torch.cat([a, d, b], 1)
            zB = torch.cat([b, d, a], 1)
            return run_layer(layer, zA, zB, sa, sb, p, update_stats)

        def later(gA, gB, src, dst, row_ptr, col_ptr, col_perm, *p, update_stats, layer):
            sa, sb = streams(src, dst, row_ptr, col_ptr, col_perm)
            zA, zB = cross(gA, gB, sa, sb, mode, ops)
            return run_layer(layer, zA, zB, sa, sb, p, update_stats)

        state = (fa_pt, fb_pt, dist)
        weave_layer = self._fused_layer(dist)
        layers = enumerate(self.layers)
        if weave_layer is not None and self.cuda_graphs:
            graphed = self.graph_cache.run(self, state, idx)  # None: run the layers eagerly
            if graphed is not None:
                state, layers = graphed, ()
        for i, layer in layers:
            if weave_layer is not None:
                state = weave_layer(state, idx, layer.tensors(), layer.bn_a, layer.bn_b,
                                    i == 0, mode)
                continue
            body = first if i == 0 else later
            fn = _bind(body, layer)
            args = (*state, *idx, *layer.tensors())
            if self.memory_efficient:
                state = recompute(fn, *args)
            else:
                state = fn(*args, update_stats=True)
        gA, gB = state
        o = self.out
        sA = batch_norm(o.linear(gA), o.bn_a, o.bn_a.weight, o.bn_a.bias, True)
        sB = batch_norm(o.linear(gB), o.bn_b, o.bn_b.weight, o.bn_b.bias, True)
        return ((sA + sB) * 0.5)[:, 0]


    def _fused_layer(self, like: Tensor):
        """The fused Triton weaving layer when it applies to this call, else None."""
        if self.fused is False or self.impl != "eswn":
            return None
        if self.fused == "auto" and like.device.type != "cuda":
            return None
        from eswn_ops.nn.sync import is_sync, sync_active

        if sync_active() and any(is_sync(layer.bn_a) for layer in self.layers):
            # the fused layer keeps its BatchNorm statistics on the device; synchronised
            # BatchNorm over processes needs the composition (eswn_ops.nn.sync)
            if self.fused is True:
                raise RuntimeError("fused=True cannot synchronise BatchNorm across processes")
            return None
        from eswn_ops._lib import get_backend, triton_available

        if self.fused == "auto" and get_backend() in ("reference", "compiled"):
            return None  # an explicit backend choice keeps the composition of ops
        if not triton_available():
            if self.fused is True:
                raise RuntimeError("fused=True needs triton")
            return None
        from eswn_ops.triton.weave import supported, weave_layer

        if not supported(self.cross, like.device, like.dtype):
            if self.fused is True:
                raise RuntimeError(f"the fused layer does not support cross={self.cross!r} "
                                   f"on {like.device} / {like.dtype}")
            return None
        return weave_layer


def _bind(body, layer):
    def fn(*args, update_stats):
        return body(*args, update_stats=update_stats, layer=layer)

    return fn
