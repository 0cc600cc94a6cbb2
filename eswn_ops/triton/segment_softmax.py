"""segment_softmax / segment_softmax_backward (Triton).

Forward, grid (S, cdiv(C, BLOCK_C)), three passes over the segment's rows (BLOCK_R per step):
1. mx = max of the segment per channel; if it is not finite or the segment holds a NaN,
   mx = 0 (as the reference: the shift then does not matter, NaN/inf propagate);
2. den = sum exp(x - mx) (tile accumulator, reduced once: fixed order);
3. out = exp(x - mx) / den, or (log) x - mx - log(den).
Backward, same grid, two passes: dot = sum_seg(grad_out * out) (softmax) or sum_seg(grad_out)
(log), then grad_x = out * (grad_out - dot), or grad_out - exp(out) * dot.
Accumulation in fp32 (fp64 for fp64). Outputs start as zeros: rows in no segment get 0.
"""
from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import triton_op, wrap_triton

from eswn_ops.triton._utils import any_zero, block_c, block_rows, check_float, check_segments, seg_bounds, seg_rows


@triton.jit
def _softmax_fwd(x_ptr, ptr_ptr, perm_ptr, out_ptr, E, C,
                 HAS_PERM: tl.constexpr, LOG: tl.constexpr, IS_F64: tl.constexpr,
                 BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    s = tl.program_id(0).to(tl.int64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < C
    start, end = seg_bounds(ptr_ptr, s, E)
    mx = tl.full([BLOCK_C], float("-inf"), ACC)
    nan = tl.zeros([BLOCK_C], tl.int32)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        v = tl.load(x_ptr + row[:, None] * C + cols[None, :], mask=m, other=0.0).to(ACC)
        isn = m & (v != v)
        nan = tl.maximum(nan, tl.max(isn.to(tl.int32), axis=0))
        mx = tl.maximum(mx, tl.max(tl.where(m & (v == v), v, float("-inf")), axis=0))
    finite = (mx == mx) & (mx != float("inf")) & (mx != float("-inf")) & (nan == 0)
    mx = tl.where(finite, mx, 0.0)
    den2 = tl.zeros([BLOCK_R, BLOCK_C], ACC)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        v = tl.load(x_ptr + row[:, None] * C + cols[None, :], mask=m, other=0.0).to(ACC)
        den2 += tl.where(m, tl.exp(v - mx[None, :]), 0.0)
    den = tl.sum(den2, axis=0)
    logden = tl.log(tl.where(cm, den, 1.0))
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        off = row[:, None] * C + cols[None, :]
        v = tl.load(x_ptr + off, mask=m, other=0.0).to(ACC)
        sh = v - mx[None, :]
        if LOG:
            y = sh - logden[None, :]
        else:
            y = tl.exp(sh) / den[None, :]
        tl.store(out_ptr + off, y.to(out_ptr.dtype.element_ty), mask=m)


@triton.jit
def _softmax_bwd(g_ptr, o_ptr, ptr_ptr, perm_ptr, gx_ptr, E, C,
                 HAS_PERM: tl.constexpr, LOG: tl.constexpr, IS_F64: tl.constexpr,
                 BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    s = tl.program_id(0).to(tl.int64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < C
    start, end = seg_bounds(ptr_ptr, s, E)
    acc = tl.zeros([BLOCK_R, BLOCK_C], ACC)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        off = row[:, None] * C + cols[None, :]
        g = tl.load(g_ptr + off, mask=m, other=0.0).to(ACC)
        if LOG:
            acc += g
        else:
            acc += g * tl.load(o_ptr + off, mask=m, other=0.0).to(ACC)
    dot = tl.sum(acc, axis=0)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        off = row[:, None] * C + cols[None, :]
        g = tl.load(g_ptr + off, mask=m, other=0.0).to(ACC)
        o = tl.load(o_ptr + off, mask=m, other=0.0).to(ACC)
        if LOG:
            gx = g - tl.exp(o) * dot[None, :]
        else:
            gx = o * (g - dot[None, :])
        tl.store(gx_ptr + off, gx.to(gx_ptr.dtype.element_ty), mask=m)


def _launch(kernel, tensors, ptr, perm, out, E, C, log, dtype):
    S = ptr.shape[0] - 1
    BC = block_c(C)
    BR = block_rows(BC)
    perm_arg = perm.contiguous() if perm is not None else ptr
    wrap_triton(kernel)[(S, triton.cdiv(C, BC))](
        *tensors, ptr.contiguous(), perm_arg, out, E, C, HAS_PERM=perm is not None, LOG=log,
        IS_F64=dtype == torch.float64, BLOCK_R=BR, BLOCK_C=BC)


@triton_op("eswn_ops::triton_segment_softmax", mutates_args=())
def _softmax_op(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    check_float("x", x, 2)
    check_segments(x, ptr, perm)
    E, C = x.shape
    S = ptr.shape[0] - 1
    out = torch.zeros_like(x, memory_format=torch.contiguous_format)
    if any_zero(S, C):
        return out
    _launch(_softmax_fwd, (x.contiguous(),), ptr, perm, out, E, C, log, x.dtype)
    return out


@_softmax_op.register_fake
def _softmax_fake(x, ptr, perm=None, log=False):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


@triton_op("eswn_ops::triton_segment_softmax_backward", mutates_args=())
def _softmax_backward_op(grad_out: Tensor, out: Tensor, ptr: Tensor,
                         perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    E, C = out.shape
    S = ptr.shape[0] - 1
    grad_x = torch.zeros_like(out, memory_format=torch.contiguous_format)
    if any_zero(S, C):
        return grad_x
    _launch(_softmax_bwd, (grad_out.contiguous(), out.contiguous()), ptr, perm, grad_x, E, C,
            log, out.dtype)
    return grad_x


@_softmax_backward_op.register_fake
def _softmax_backward_fake(grad_out, out, ptr, perm=None, log=False):
    return torch.empty_like(out, memory_format=torch.contiguous_format)


def _setup(ctx, inputs, output):
    x, ptr, perm, log = inputs
    ctx.log = log
    ctx.save_for_backward(output, ptr, perm)


def _backward(ctx, grad):
    out, ptr, perm = ctx.saved_tensors
    if grad is None:
        return None, None, None, None
    return segment_softmax_backward(grad, out, ptr, perm, ctx.log), None, None, None


_softmax_op.register_autograd(_backward, setup_context=_setup)


def segment_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    """Per-segment, per-channel (log-)softmax of x (E, C). A 1-D x is treated as (E, 1)."""
    if x.dim() == 1:
        return torch.ops.eswn_ops.triton_segment_softmax(x[:, None], ptr, perm, log)[:, 0]
    return torch.ops.eswn_ops.triton_segment_softmax(x, ptr, perm, log)


def segment_softmax_backward(grad_out: Tensor, out: Tensor, ptr: Tensor,
                             perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    return torch.ops.eswn_ops.triton_segment_softmax_backward(grad_out, out, ptr, perm, log)
