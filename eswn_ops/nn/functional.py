"""The feature-weaving math of ESWN as functions, over two interchangeable op sets.

``EswnOps`` uses the package's ops (linear_segment_max, segment_mean_gather) on CSR segments;
``TorchOps`` is the same computation composed of plain torch primitives (F.linear +
scatter_reduce, index_add), what users write today: the benchmarks' baseline. Both see a
stream through a :class:`Stream`, the grouping of the edges by one side's nodes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from eswn_ops import _ops
from eswn_ops._validate import trusted_indices


@dataclass
class Stream:
    """Edges grouped by the nodes of one side: stream A by src (row_ptr, no perm), stream B by
    dst (col_ptr, col_perm). ``index`` is each edge's node id on that side."""

    ptr: Tensor
    perm: Optional[Tensor]
    index: Tensor
    num_nodes: int


class EswnOps:
    """Compiled segment ops on CSR segments (deterministic, no (E, Cmid) buffer)."""

    @staticmethod
    def linear_max(z: Tensor, weight: Tensor, bias: Tensor, s: Stream) -> Tensor:
        with trusted_indices():
            return _ops.linear_segment_max(z, weight, bias, s.ptr, s.perm)[0]

    @staticmethod
    def mean_gather(x: Tensor, s: Stream) -> Tensor:
        with trusted_indices():
            return _ops.segment_mean_gather(x, s.ptr, s.perm)


class TorchOps:
    """The same with torch primitives: scatter_reduce('amax') over an index, index_add."""

    @staticmethod
    def linear_max(z: Tensor, weight: Tensor, bias: Tensor, s: Stream) -> Tensor:
        y = F.linear(z, weight, bias)
        idx = s.index[:, None].expand(-1, y.shape[1])
        h = y.new_full((s.num_nodes, y.shape[1]), float("-inf"))
        h = h.scatter_reduce(0, idx, y, "amax", include_self=True)
        return torch.where(torch.isinf(h), torch.zeros_like(h), h)

    @staticmethod
    def mean_gather(x: Tensor, s: Stream) -> Tensor:
        sums = x.new_zeros((s.num_nodes, x.shape[1])).index_add(0, s.index, x)
        counts = torch.bincount(s.index, minlength=s.num_nodes).clamp(min=1).to(x.dtype)
        return (sums / counts[:, None]).index_select(0, s.index)


def local_batch_norm(v: Tensor, bn: torch.nn.BatchNorm1d, weight: Tensor, bias: Tensor,
                     update_stats: bool) -> Tensor:
    """nn.BatchNorm1d's forward over the edge dimension (weight/bias passed explicitly),
    optionally without touching its running statistics: the recomputation in backward must
    not count a batch twice. Statistics of this process only."""
    if bn.training or not bn.track_running_stats:
        if update_stats and bn.track_running_stats:
            bn.num_batches_tracked.add_(1)
            if bn.momentum is None:
                factor = 1.0 / float(bn.num_batches_tracked)
            else:
                factor = bn.momentum
            return F.batch_norm(v, bn.running_mean, bn.running_var, weight, bias, True,
                                factor, bn.eps)
        return F.batch_norm(v, None, None, weight, bias, True, 0.0, bn.eps)
    return F.batch_norm(v, bn.running_mean, bn.running_var, weight, bias, False, 0.0, bn.eps)


def batch_norm(v: Tensor, bn: torch.nn.BatchNorm1d, weight: Tensor, bias: Tensor,
               update_stats: bool) -> Tensor:
    """:func:`local_batch_norm`, except that a BatchNorm flagged by
    ``eswn_ops.nn.sync.convert_sync_batchnorm`` (or an nn.SyncBatchNorm) takes its statistics
    over the edges of every process when a process group is initialised
    (``eswn_ops.nn.sync.sync_batch_norm``)."""
    if _sync.is_sync(bn) and _sync.sync_active():
        return _sync.sync_batch_norm(v, bn, weight, bias, update_stats)
    return local_batch_norm(v, bn, weight, bias, update_stats)


def weave_stream(z: Tensor, s: Stream, w1: Tensor, b1: Tensor, w2: Tensor, b2: Tensor,
                 bn: torch.nn.BatchNorm1d, bn_w: Tensor, bn_b: Tensor, prelu_w: Tensor, ops,
                 update_stats: bool) -> Tensor:
    """g = PReLU(BN(phi2(cat(z, h[node])))) with h = segment max of phi1(z).

    phi2 on cat(z, h[node]) is split into an edge term and a node term: W_z z + (W_h h)[node],
    so the (E, Cin + Cmid) concatenation is never built and W_h h is computed once per node.
    """
    h = ops.linear_max(z, w1, b1, s)
    cin = z.shape[1]
    v = F.linear(z, w2[:, :cin], b2)
    v = v + F.linear(h, w2[:, cin:]).index_select(0, s.index)
    v = batch_norm(v, bn, bn_w, bn_b, update_stats)
    return F.prelu(v, prelu_w)


def cross(g_a: Tensor, g_b: Tensor, sa: Stream, sb: Stream, mode: str, ops):
    """Cross-concatenation to the next layer's inputs (zA', zB')."""
    if mode == "transpose":
        return torch.cat([g_a, g_b], 1), torch.cat([g_b, g_a], 1)
    if mode == "mean":  # DESIGN.md: gB averaged over each B-node's edges (by dst) for zA'
        return (torch.cat([g_a, ops.mean_gather(g_b, sb)], 1),
                torch.cat([g_b, ops.mean_gather(g_a, sa)], 1))
    if mode == "mean_src":  # the paper's equation: gB averaged over the A-node's edges
        return (torch.cat([g_a, ops.mean_gather(g_b, sa)], 1),
                torch.cat([g_b, ops.mean_gather(g_a, sb)], 1))
    raise ValueError(f"cross must be 'mean', 'mean_src' or 'transpose', got {mode!r}")


class _Recompute(torch.autograd.Function):
    """Runs ``fn(*tensors)`` keeping none of its intermediates: only ``tensors`` are saved, and
    backward recomputes ``fn`` on them (with ``update_stats`` off) and backpropagates through
    the recomputation. This is what keeps a weaving layer's saved memory to its inputs."""

    @staticmethod
    def forward(ctx, fn, *tensors):
        ctx.fn = fn
        ctx.save_for_backward(*tensors)
        with torch.no_grad():
            outs = fn(*tensors, update_stats=True)
        return outs

    @staticmethod
    def backward(ctx, *grads):
        saved = ctx.saved_tensors
        inputs = []
        for t, need in zip(saved, ctx.needs_input_grad[1:]):
            inputs.append(t.detach().requires_grad_(True) if need else t.detach())
        with torch.enable_grad():
            outs = ctx.fn(*inputs, update_stats=False)
        wanted = [i for i, t in enumerate(inputs) if t.requires_grad]
        outs = [o for o in outs]
        pairs = [(o, g) for o, g in zip(outs, grads) if g is not None and o.requires_grad]
        result = [None] * len(inputs)
        if wanted and pairs:
            got = torch.autograd.grad([o for o, _ in pairs], [inputs[i] for i in wanted],
                                      [g for _, g in pairs], allow_unused=True)
            for i, g in zip(wanted, got):
                result[i] = g
        return (None, *result)


def recompute(fn, *tensors):
    """Apply ``fn(*tensors, update_stats=...)`` through :class:`_Recompute` when gradients are
    needed; plainly otherwise."""
    compiling = getattr(torch.compiler, "is_compiling", lambda: False)()
    if not compiling and torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return _Recompute.apply(fn, *tensors)
    return fn(*tensors, update_stats=True)


# Last: eswn_ops.nn.sync builds on local_batch_norm above, so it can only be imported once that
# is defined (a module-level import keeps torch.compile from tracing an import per call).
from eswn_ops.nn import sync as _sync  # noqa: E402
