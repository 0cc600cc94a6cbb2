"""Synchronised BatchNorm over the edge dimension for data-parallel training.

Under DistributedDataParallel every process holds a different batch of pairs, hence a different
number of edges E_p. ``nn.BatchNorm1d`` semantics over the *whole* batch need the statistics of
all edges of all processes, which is what ``nn.SyncBatchNorm`` does for images; here the same
over edges:

forward   per process: count n_p, sum_p = sum_e v[e], sumsq_p = sum_e v[e]^2 (per channel),
          all-reduced (one collective, float64), then mean = sum / N, var = sumsq / N - mean^2
          (biased, used to normalise) and var * N / (N - 1) (unbiased, for the running
          statistics), exactly as BatchNorm1d over the concatenated batch.
backward  the two gradient sums sum_e g[e] and sum_e g[e] (v[e] - mean) are all-reduced (one
          collective); the input gradient uses the global ones, the weight / bias gradients
          are the local sums (DDP then averages them across processes like any parameter's).

The local sums are formed from a numerically stable per-process mean / variance
(``torch.var_mean``) and accumulated in float64, so float32 inputs with a large mean do not lose
the variance to cancellation.

Usage::

    model = eswn_ops.nn.sync.convert_sync_batchnorm(model)       # flags ESWN's BatchNorms
    model = torch.nn.parallel.DistributedDataParallel(model)

``eswn_ops.nn.functional.batch_norm`` then routes every flagged BatchNorm (and any
``nn.SyncBatchNorm`` placed in an ESWN layer) through :func:`sync_batch_norm` whenever a process
group is initialised; without one it behaves as the plain BatchNorm.

Caveat: the statistics are a collective, so every process must reach every BatchNorm of the
forward (and of the backward). ``ESWN.score_edges`` returns early for an empty edge set (no
BatchNorm runs): a process whose batch selects no edge at all would leave the others waiting.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.distributed as dist
from torch import Tensor, nn

from eswn_ops.nn.functional import local_batch_norm

__all__ = ["sync_batch_norm", "convert_sync_batchnorm", "is_sync", "sync_active"]

_FLAG = "eswn_sync"
_GROUP = "eswn_sync_group"


def sync_active() -> bool:
    """True when a default process group exists (synchronisation is possible)."""
    return dist.is_available() and dist.is_initialized()


def is_sync(bn: nn.Module) -> bool:
    """Whether this BatchNorm asked for synchronised statistics (flag or nn.SyncBatchNorm)."""
    return bool(getattr(bn, _FLAG, False)) or isinstance(bn, nn.SyncBatchNorm)


def group_of(bn: nn.Module):
    g = getattr(bn, _GROUP, None)
    if g is None and isinstance(bn, nn.SyncBatchNorm):
        g = bn.process_group
    return g


def convert_sync_batchnorm(module: nn.Module, process_group=None) -> nn.Module:
    """Flag every BatchNorm of the ESWN layers in ``module`` (WeaveLayer / OutputLayer, which
    the matcher drives through ``eswn_ops.nn.functional.batch_norm``) for synchronised
    statistics over ``process_group`` (None: the default group). Returns ``module`` (changed
    in place; the state dict is unchanged). Other BatchNorms of the model are left alone: use
    ``torch.nn.SyncBatchNorm.convert_sync_batchnorm`` for them."""
    from eswn_ops.nn.eswn import OutputLayer, WeaveLayer

    for m in module.modules():
        if isinstance(m, (WeaveLayer, OutputLayer)):
            for bn in (m.bn_a, m.bn_b):
                setattr(bn, _FLAG, True)
                setattr(bn, _GROUP, process_group)
    return module


# --------------------------------------------------------------------------------------------
def _all_reduce(t: Tensor, group) -> Tensor:
    dist.all_reduce(t, op=dist.ReduceOp.SUM, group=group)
    return t


def _local_sums(v: Tensor) -> Tensor:
    """[count, sum (C), sumsq (C)] of the local rows, float64, from a stable var_mean."""
    n = v.shape[0]
    C = v.shape[1]
    out = torch.zeros(1 + 2 * C, dtype=torch.float64, device=v.device)
    out[0] = n
    if n > 0:
        var, mean = torch.var_mean(v.detach(), dim=0, correction=0)
        mean = mean.double()
        var = var.double()
        out[1:1 + C] = mean * n
        out[1 + C:] = (var + mean * mean) * n
    return out


class _SyncBatchNormFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, v, weight, bias, running_mean, running_var, num_batches_tracked,
                momentum, eps, update_stats, group):
        C = v.shape[1]
        tot = _all_reduce(_local_sums(v), group)
        N = float(tot[0])
        if N < 2:
            # what BatchNorm1d says for the concatenated batch
            raise ValueError(
                f"Expected more than 1 value per channel when training, got {int(N)} edges "
                f"over all processes")
        mean64 = tot[1:1 + C] / N
        var64 = (tot[1 + C:] / N - mean64 * mean64).clamp_(min=0)
        if update_stats and running_mean is not None:
            with torch.no_grad():
                num_batches_tracked.add_(1)
                factor = (1.0 / float(num_batches_tracked)) if momentum is None else momentum
                unbiased = var64 * (N / (N - 1))
                running_mean.mul_(1 - factor).add_(mean64.to(running_mean.dtype), alpha=factor)
                running_var.mul_(1 - factor).add_(unbiased.to(running_var.dtype), alpha=factor)
        cdt = torch.promote_types(v.dtype, torch.float32)
        mean = mean64.to(cdt)
        invstd = (var64 + eps).rsqrt().to(cdt)
        xhat = (v.to(cdt) - mean) * invstd
        y = xhat
        if weight is not None:
            y = y * weight.to(cdt)
        if bias is not None:
            y = y + bias.to(cdt)
        ctx.save_for_backward(v, weight, mean, invstd)
        ctx.has_bias = bias is not None
        ctx.count = N
        ctx.group = group
        return y.to(v.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        v, weight, mean, invstd = ctx.saved_tensors
        cdt = mean.dtype
        C = v.shape[1]
        g = g.to(cdt)
        xmu = v.to(cdt) - mean
        sums = torch.empty(2 * C, dtype=torch.float64, device=v.device)
        sums[:C] = g.sum(0, dtype=torch.float64) if g.shape[0] else 0
        sums[C:] = (g * xmu).sum(0, dtype=torch.float64) if g.shape[0] else 0
        local = sums.clone()
        _all_reduce(sums, ctx.group)
        N = ctx.count
        mean_dy = (sums[:C] / N).to(cdt)
        mean_dy_xmu = (sums[C:] / N).to(cdt)
        scale = invstd if weight is None else invstd * weight.to(cdt)
        gv = None
        if ctx.needs_input_grad[0]:
            gv = ((g - mean_dy - xmu * (invstd * invstd) * mean_dy_xmu) * scale).to(v.dtype)
        gw = gb = None
        if weight is not None and ctx.needs_input_grad[1]:
            gw = (local[C:].to(cdt) * invstd).to(weight.dtype)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = local[:C].to(v.dtype if weight is None else weight.dtype)
        return gv, gw, gb, None, None, None, None, None, None, None


def sync_batch_norm(v: Tensor, bn: nn.Module, weight: Optional[Tensor], bias: Optional[Tensor],
                    update_stats: bool, group=None) -> Tensor:
    """``eswn_ops.nn.functional.batch_norm`` with the statistics taken over the edges of every
    process of ``group`` (None: the BatchNorm's own group if it has one, else the default).

    v is (E_p, C) on this process. In training mode (or without running statistics) the batch
    statistics are synchronised and, with ``update_stats``, the running statistics updated
    once, identically on every process; in eval mode with running statistics no communication
    happens. Without an initialised process group this is the plain batch_norm.
    """
    if not sync_active():
        return local_batch_norm(v, bn, weight, bias, update_stats)
    if not (bn.training or not bn.track_running_stats):
        return local_batch_norm(v, bn, weight, bias, update_stats)
    if v.dim() != 2:
        raise ValueError(f"v must be (E, C), got shape {tuple(v.shape)}")
    if group is None:
        group = group_of(bn)
    track = update_stats and bn.track_running_stats
    return _SyncBatchNormFn.apply(
        v, weight, bias,
        bn.running_mean if track else None,
        bn.running_var if track else None,
        bn.num_batches_tracked if track else None,
        bn.momentum, bn.eps, track, group)
