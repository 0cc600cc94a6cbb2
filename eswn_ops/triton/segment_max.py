"""segment_max / segment_max_backward (Triton).

Forward: grid (S, cdiv(C, BLOCK_C)); one program per segment and channel block walks the
segment's positions in order, BLOCK_R rows per step, and keeps the running (max, NaN flag,
first position) per channel (see ``_utils.argmax_merge``). ``out`` is re-read from x at the
winning row so it is bit-identical to x[arg] (no -0.0 / +0.0 ambiguity).

Backward: grad_x = zeros(num_rows, C); grid (cdiv(S, BLOCK_S), cdiv(C, BLOCK_C)); every
(s, c) with 0 <= arg[s, c] < num_rows stores grad_out[s, c] into grad_x[arg[s, c], c]. No
atomics: an arg produced by segment_max over disjoint segments (ptr/perm valid, which the
public wrappers check) has distinct rows per channel, so each cell is written at most once
and the result equals the contract's ordered "+=" exactly. (For a hand-made arg that repeats
a row within a channel the result is memory-safe but one of the duplicates wins.)
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import triton_op, wrap_triton

from eswn_ops.triton._utils import (any_zero, argmax_merge, block_c, block_rows, check_float,
                                    check_segments, seg_bounds, seg_rows)


@triton.jit
def _segment_max_fwd(x_ptr, ptr_ptr, perm_ptr, out_ptr, arg_ptr, E, C,
                     HAS_PERM: tl.constexpr, BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    s = tl.program_id(0).to(tl.int64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < C
    start, end = seg_bounds(ptr_ptr, s, E)
    best = tl.full([BLOCK_C], float("-inf"), x_ptr.dtype.element_ty)
    bnan = tl.zeros([BLOCK_C], tl.int32)
    bpos = tl.full([BLOCK_C], -1, tl.int64)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        valid = pm[:, None] & cm[None, :]
        v = tl.load(x_ptr + row[:, None] * C + cols[None, :], mask=valid, other=0.0)
        best, bnan, bpos = argmax_merge(v, valid, pos, best, bnan, bpos)
    has = bpos >= 0
    if HAS_PERM:
        arg = tl.load(perm_ptr + bpos, mask=has & cm, other=-1).to(tl.int64)
    else:
        arg = bpos
    arg = tl.where(has, arg, -1)
    out = tl.load(x_ptr + arg * C + cols, mask=has & cm & (arg >= 0) & (arg < E), other=0.0)
    tl.store(out_ptr + s * C + cols, out, mask=cm)
    tl.store(arg_ptr + s * C + cols, arg, mask=cm)


@triton.jit
def _segment_max_bwd(g_ptr, arg_ptr, gx_ptr, S, C, R,
                     BLOCK_S: tl.constexpr, BLOCK_C: tl.constexpr):
    srow = tl.program_id(0).to(tl.int64) * BLOCK_S + tl.arange(0, BLOCK_S)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    m = (srow[:, None] < S) & (cols[None, :] < C)
    off = srow[:, None] * C + cols[None, :]
    a = tl.load(arg_ptr + off, mask=m, other=-1).to(tl.int64)
    g = tl.load(g_ptr + off, mask=m, other=0.0)
    ok = m & (a >= 0) & (a < R)
    tl.store(gx_ptr + a * C + cols[None, :], g.to(gx_ptr.dtype.element_ty), mask=ok)


@triton_op("eswn_ops::triton_segment_max", mutates_args=())
def _segment_max_op(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    check_float("x", x, 2)
    check_segments(x, ptr, perm)
    E, C = x.shape
    S = ptr.shape[0] - 1
    if any_zero(S, C):
        return (x.new_zeros((S, C)),
                torch.full((S, C), -1, dtype=torch.int64, device=x.device))
    x = x.contiguous()
    ptr = ptr.contiguous()
    perm_arg = perm.contiguous() if perm is not None else ptr
    out = torch.empty((S, C), dtype=x.dtype, device=x.device)
    arg = torch.empty((S, C), dtype=torch.int64, device=x.device)
    BC = block_c(C)
    BR = block_rows(BC)
    wrap_triton(_segment_max_fwd)[(S, triton.cdiv(C, BC))](
        x, ptr, perm_arg, out, arg, E, C,
        HAS_PERM=perm is not None, BLOCK_R=BR, BLOCK_C=BC)
    return out, arg


@_segment_max_op.register_fake
def _segment_max_fake(x, ptr, perm=None):
    S = ptr.shape[0] - 1
    return x.new_empty((S, x.shape[1])), x.new_empty((S, x.shape[1]), dtype=torch.int64)


@triton_op("eswn_ops::triton_segment_max_backward", mutates_args=())
def _segment_max_backward_op(grad_out: Tensor, arg: Tensor, num_rows: int) -> Tensor:
    S, C = grad_out.shape
    grad_x = grad_out.new_zeros((num_rows, C))
    if any_zero(S, C, num_rows):
        return grad_x
    g = grad_out.contiguous()
    a = arg.contiguous()
    BC = block_c(C)
    BS = block_rows(BC, budget=4096, cap=128)
    wrap_triton(_segment_max_bwd)[(triton.cdiv(S, BS), triton.cdiv(C, BC))](
        g, a, grad_x, S, C, num_rows, BLOCK_S=BS, BLOCK_C=BC)
    return grad_x


@_segment_max_backward_op.register_fake
def _segment_max_backward_fake(grad_out, arg, num_rows):
    return grad_out.new_empty((num_rows, grad_out.shape[1]))


def _setup(ctx, inputs, output):
    x, ptr, perm = inputs
    ctx.num_rows = x.shape[0]
    ctx.save_for_backward(output[1])


def _backward(ctx, grad_out, grad_arg):
    (arg,) = ctx.saved_tensors
    if grad_out is None:
        return None, None, None
    return segment_max_backward(grad_out, arg, ctx.num_rows), None, None


_segment_max_op.register_autograd(_backward, setup_context=_setup)


def segment_max(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """(out (S,C), arg (S,C) int64): per-segment max, first in segment order on ties."""
    return torch.ops.eswn_ops.triton_segment_max(x, ptr, perm)


def segment_max_backward(grad_out: Tensor, arg: Tensor, num_rows: int) -> Tensor:
    return torch.ops.eswn_ops.triton_segment_max_backward(grad_out, arg, num_rows)
